"""Publishes in progress and files set aside, as ``datasets gc`` sees them.

A file a version will name (a data file, an episode index, a file shared from another dataset or
copied from another store) exists before the manifest that names it: until the commit it looks
unreferenced. Its modification time alone cannot say that it is wanted (a hard link keeps its
source's old time; a process stopped for an hour is still publishing), so every process that writes
such a file first leaves an **intent** in the dataset, ``<name>/publishing/<PID>-<HOST>-<RANDOM>.json``,
and removes it once its manifest is committed. An intent is *live* while its writer runs: on this
host, while the process id is alive; written on another host (a shared filesystem, an object
store), while it is younger than the grace period (a writer renews it as it writes).

``datasets gc`` lists a dataset's files, then its intents, then its manifests, and deletes nothing
of a dataset with a live intent. A file it would delete is first **set aside** (renamed into
``<name>/gc/``), then the intents and manifests are read again, and the file is restored if a
publish began or a manifest naming it appeared meanwhile; a publisher checks that its files are
there just before it commits. A file set aside by a gc that died is put back by the next one.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import re
import socket
import sys
import time

import pyarrow.fs as pafs

from safelane.core.errors import first_line
from safelane.core.fileio import pid_alive

from .errors import StoreError

INTENT_DIR = "publishing"
"""Sub-directory of a dataset holding the intents of publishes in progress."""
ASIDE_DIR = "gc"
"""Sub-directory of a dataset holding files a running gc has set aside."""
RENEW_S = 60.0
"""How often a writer on an object store renews its intent (a local one renews it at every file)."""

HOST_TAG = re.sub(r"[^A-Za-z0-9]", "", socket.gethostname())[:63] or "host"
"""This host's name in temporaries and intents (letters and digits only)."""


def owned_name(suffix: str = "") -> str:
    """A fresh file name owned by this process: ``PID-HOST-RANDOM`` and ``suffix``."""
    return f"{os.getpid()}-{HOST_TAG}-{os.urandom(4).hex()}{suffix}"


def owner(base_name: str) -> tuple[int | None, str | None]:
    """The process id and host a :func:`owned_name` names (None, None for another name)."""
    pid, _, rest = base_name.partition("-")
    host = rest.split("-", 1)[0] if "-" in rest else None
    return (int(pid), host) if pid.isdigit() and host else (None, None)


def alive_here(base_name: str) -> bool | None:
    """Whether the writer of an owned name runs: True/False on this host, None if written elsewhere."""
    pid, host = owner(base_name)
    if pid is None or host != HOST_TAG:
        return None
    return pid_alive(pid)


def is_live(base_name: str, age_s: float, grace_s: float) -> bool:
    """Whether an intent still stands: its writer runs here, or, written elsewhere, it is young."""
    here = alive_here(base_name)
    return here if here is not None else age_s < grace_s


def aside_name(sub: str, base_name: str) -> str:
    """The name in :data:`ASIDE_DIR` of ``<sub>/<base_name>`` set aside by this process."""
    return owned_name(f"~{sub}~{base_name}")


def set_aside_origin(aside: str) -> str | None:
    """``<sub>/<base_name>`` a set-aside file came from (None for another name)."""
    parts = aside.split("~")
    if len(parts) != 3 or parts[1] not in ("files", "index", "tmp") or "/" in parts[2] or not parts[2]:
        return None
    return f"{parts[1]}/{parts[2]}"


_INTENTS: dict[tuple[str, str], tuple[str, float]] = {}
"""(store location, dataset) -> (this process's intent file, when it was last renewed): one per
process, whichever store object wrote the files or commits the version (:mod:`.intents`)."""


@atexit.register
def _end_abandoned_publishes() -> None:
    """At exit, remove the intents of publishes this process began and never committed (a failure).

    Local stores only: at interpreter shutdown an object store's client may be gone already, and an
    intent left there goes stale after the grace period anyway.
    """
    for path, _ in list(_INTENTS.values()):
        if os.path.isabs(path):
            with contextlib.suppress(OSError):
                os.unlink(path)
    _INTENTS.clear()


class PublishIntents:
    """The intent and set-aside operations of :class:`~safelane.datasets.store.DatasetStore`."""

    def begin_publish(self, name: str) -> None:
        """Leave (or renew) this process's intent to publish in dataset ``name``, before writing a file."""
        now = time.monotonic()
        held = _INTENTS.get((self.location, name))
        if held is not None:
            path, renewed = held
            if self.local:
                try:
                    os.utime(path)
                    return
                except FileNotFoundError:   # removed by hand: leave it again
                    pass
            elif now - renewed < RENEW_S:
                return
        else:
            path = f"{self._dir(name)}/{INTENT_DIR}/{owned_name('.json')}"
        self._local_dirs(name, INTENT_DIR, "tmp")
        record = {"pid": os.getpid(), "host": HOST_TAG, "started_at": time.time()}
        self._write_durably(path, json.dumps(record).encode())
        _INTENTS[(self.location, name)] = (path, now)

    def mark_commit(self, name: str, ident: str, content: str) -> None:
        """Record in this process's intent the version it is about to create and its content key.

        Written just before the manifest's exclusive create (it renews the intent too): a rerun of a
        publish that died after the create, or whose reply was lost, finds here what it had committed
        (:meth:`~safelane.datasets.store.DatasetStore.publish`).
        """
        self.begin_publish(name)
        path, _ = _INTENTS[(self.location, name)]
        record = {"pid": os.getpid(), "host": HOST_TAG, "started_at": time.time(), "commit": ident,
                  "content": content}
        self._write_durably(path, json.dumps(record).encode())
        _INTENTS[(self.location, name)] = (path, time.monotonic())

    def recorded_commits(self, name: str) -> list[tuple[str, str, str]]:
        """``(intent path, version id, content key)`` of the other intents in ``name`` that record a commit."""
        where = f"{self._dir(name)}/{INTENT_DIR}"
        if not self._exists(where):
            return []
        ours = {path for path, _ in _INTENTS.values()}
        found = []
        for info in self._list(where):
            if info.type != pafs.FileType.File or info.path in ours or not 0 < (info.size or 0) <= 4096:
                continue
            try:
                with self.fs.open_input_file(info.path) as fh:
                    record = json.loads(fh.read().decode("utf-8"))
            except (OSError, ValueError):   # gone meanwhile, or not an intent we wrote: not a commit
                continue
            ident, content = (record.get(k) for k in ("commit", "content")) if isinstance(record, dict) \
                else (None, None)
            if isinstance(ident, str) and isinstance(content, str) and ident.startswith(f"{name}@v") and \
                    ident[len(name) + 2:].isdigit() and re.fullmatch(r"[0-9a-f]{64}", content):
                found.append((info.path, ident, content))
        return found

    def drop_intent(self, path: str) -> None:
        """Remove another process's intent whose publish is complete, if its writer ran here and is gone.

        A writer that still runs (here, or on another host: its process id means nothing here) may
        reuse its intent for a later publish into the same dataset; gc drops it once it is stale.
        """
        if alive_here(path.rsplit("/", 1)[-1]) is False:
            with contextlib.suppress(StoreError):
                self.remove(path)

    def end_publish(self, name: str) -> None:
        """Remove this process's intent in ``name`` (after its commit, or to abandon its files).

        One intent stands for every file this process wrote into ``name`` since it was left: a
        process that publishes into one dataset from several threads at once must end it only after
        the last commit.
        """
        held = _INTENTS.pop((self.location, name), None)
        if held is not None:
            try:
                self.remove(held[0])
            except StoreError as exc:   # a stale intent is harmless: gc drops it once its writer is gone
                sys.stderr.write(f"warning: {first_line(exc)}\n")

    def live_publishes(self, name: str, grace_s: float, remove_stale: bool = True) -> list[str]:
        """Intents in ``name`` that still stand (:func:`is_live`).

        Stale ones are removed, unless ``remove_stale`` is False (a dry run removes nothing).
        """
        where = f"{self._dir(name)}/{INTENT_DIR}"
        if not self._exists(where):
            return []
        live = []
        for info in self._list(where):
            age = time.time() - info.mtime.timestamp() if info.mtime is not None else 0.0
            if is_live(info.base_name, age, grace_s):
                live.append(info.base_name)
            elif remove_stale and info.type == pafs.FileType.File:
                self.remove(info.path)
        return live

    def set_aside(self, name: str, path: str, relative: str) -> str | None:
        """Move a file gc would delete into ``<name>/gc/`` (None if it is gone already)."""
        self._local_dirs(name, ASIDE_DIR)
        aside = f"{self._dir(name)}/{ASIDE_DIR}/{aside_name(*relative.split('/', 1))}"
        try:
            self.fs.move(path, aside)
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise StoreError(f"store {self.uri}: cannot move {path} aside ({first_line(exc)})") from None
        return aside

    def put_back(self, name: str, aside: str, relative: str) -> None:
        """Return a set-aside file to ``<name>/<relative>`` (dropped if that place holds a file again)."""
        target = f"{self._dir(name)}/{relative}"
        try:
            if self._exists(target):
                self.fs.delete_file(aside)
            else:
                self.fs.move(aside, target)
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise StoreError(f"store {self.uri}: cannot put {target} back from {aside} "
                             f"({first_line(exc)}); move it back by hand") from None

    def put_back_abandoned(self, name: str) -> int:
        """Put back every file a gc that no longer runs set aside (it died before its second look)."""
        where = f"{self._dir(name)}/{ASIDE_DIR}"
        if not self._exists(where):
            return 0
        count = 0
        for info in self._list(where):
            origin = set_aside_origin(info.base_name)
            if origin is not None and alive_here(info.base_name) is not True:
                self.put_back(name, info.path, origin)
                count += 1
        return count
