"""Where a command's store is, and opening it: light to import.

The store itself (and pyarrow) loads only when a store is opened, so every command imports this at
the top and ``--help`` stays fast.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from .errors import StoreError

if TYPE_CHECKING:  # pragma: no cover - typing only
    from .store import DatasetStore

DEFAULT_STORE = "data"
"""Store root when neither --store nor SAFELANE_STORE is given."""


def store_root(store: str | None) -> str:
    """``store``, else $SAFELANE_STORE, else ./data."""
    return store or os.environ.get("SAFELANE_STORE") or DEFAULT_STORE


def open_store(root: str | None, existing: bool = True) -> DatasetStore:
    """The store at ``root`` (a directory or ``s3://bucket/prefix``; none: $SAFELANE_STORE or ./data).

    With ``existing``, a local store that does not exist is an error: a mistyped path would otherwise
    read as an empty store.
    """
    from .store import DatasetStore

    path = store_root(root)
    if existing and "://" not in path and not os.path.isdir(path):
        where = "" if root else " (the default: --store or $SAFELANE_STORE name another)"
        raise StoreError(f"no dataset store at {path}{where}; collect, reproduce and iterate create one "
                         "(reproduce and iterate keep theirs in OUT/store and RUN_DIR/store)")
    return DatasetStore(path)
