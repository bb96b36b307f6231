"""Opening a dataset store from a command, without importing the store (pyarrow) before it runs."""

from __future__ import annotations


def open_store(root: str | None, existing: bool = True):
    """The store at ``root`` (:func:`safelane.datasets.store.open_store`, imported when a command runs)."""
    from safelane.datasets.store import open_store as _open

    return _open(root, existing)
