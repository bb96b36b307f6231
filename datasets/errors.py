"""The error of the dataset store (raised by :mod:`.store` and the modules beside it)."""

from __future__ import annotations

from safelane.core.errors import SafelaneError


class StoreError(SafelaneError):
    """A dataset is unknown, corrupt, or the store cannot do what was asked."""
