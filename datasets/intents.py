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
import hashlib
import json
import os
import re
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

import pyarrow.fs as pafs

from safelane.core.errors import SafelaneError, first_line
from safelane.core.fileio import pid_alive

from .errors import StoreError

INTENT_DIR = "publishing"
"""Sub-directory of a dataset holding the intents of publishes in progress."""
ASIDE_DIR = "gc"
"""Sub-directory of a dataset holding files a running gc has set aside."""
RENEW_S = 20.0
"""How often a writer renews its intent while it publishes (a thread does, beside the work)."""
INTENT_TTL_S = 6 * RENEW_S
"""How long an intent written elsewhere stands after its last renewal, whatever ``gc --older-than``
says: a shorter grace would let a gc delete the files of a publisher that renews on time."""


def _identity() -> str:
    """What tells this process's host and process-id space from others': 8 hex digits.

    The hostname alone does not: containers with host networking share it while each has its own
    process ids, and so does a publisher in its own pid namespace. So the tag also hashes the boot id
    (another machine, or this one rebooted) and the pid namespace; writers that differ in either are
    judged by the age of their intents, not by a process id that means nothing here.
    """
    parts = []
    for read in (lambda: open("/proc/sys/kernel/random/boot_id").read().strip(),
                 lambda: os.readlink("/proc/self/ns/pid")):
        try:
            parts.append(read())
        except OSError:
            parts.append("")
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:8]


HOST_TAG = (re.sub(r"[^A-Za-z0-9]", "", socket.gethostname())[:54] or "host") + _identity()
"""This host's (and pid namespace's) name in temporaries and intents (letters and digits only)."""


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
    """Whether an intent still stands: its writer runs here, or, written elsewhere, it is young.

    Young is younger than the grace period and never less than :data:`INTENT_TTL_S`, the time renewal
    guarantees; ``age_s`` is measured on the store's clock (:meth:`PublishIntents.store_now`).
    """
    here = alive_here(base_name)
    return here if here is not None else age_s < max(grace_s, INTENT_TTL_S)


def aside_name(sub: str, base_name: str) -> str:
    """The name in :data:`ASIDE_DIR` of ``<sub>/<base_name>`` set aside by this process."""
    return owned_name(f"~{sub}~{base_name}")


def set_aside_origin(aside: str) -> str | None:
    """``<sub>/<base_name>`` a set-aside file came from (None for another name)."""
    parts = aside.split("~")
    if len(parts) != 3 or parts[1] not in ("files", "index", "tmp") or "/" in parts[2] or not parts[2]:
        return None
    return f"{parts[1]}/{parts[2]}"


@dataclass
class _Held:
    """This process's intent in one dataset."""

    path: str
    """The intent file."""
    store: PublishIntents
    """The store it lives in (the renewer writes through it)."""
    record: bytes
    """What the file holds (an object store's renewal writes it again)."""
    renewed: float = field(default_factory=time.monotonic)
    """When it was last written or touched (monotonic seconds)."""
    lock: threading.Lock = field(default_factory=threading.Lock)
    """Held while the file is written or removed: the renewer never writes an ended intent again."""
    ended: bool = False
    """Set by :meth:`PublishIntents.end_publish` (under ``lock``) once the file is removed."""


_INTENTS: dict[tuple[str, str], _Held] = {}
"""(store location, dataset) -> this process's intent there: one per process, whichever store object
wrote the files or commits the version. The dict is guarded by :data:`_LOCK`, each file by its
``_Held.lock``. The renewer holds only the latter while it writes, so a renewal that waits out an object
store's deadline (a server gone away) never stalls a publish into another store."""
_LOCK = threading.RLock()
_STOP = threading.Event()
_RENEWER: list[threading.Thread] = []


def _renew_held() -> None:
    """The renewer thread: every ``RENEW_S / 2``, renew each intent not renewed for ``RENEW_S / 2``.

    An intent written on another host stands for :data:`INTENT_TTL_S` after its last renewal, so a
    publisher that is busy with one long file, or computing statistics before its manifest, keeps it.
    """
    while not _STOP.wait(RENEW_S / 2):
        with _LOCK:
            held_now = list(_INTENTS.values())
        for held in held_now:
            if time.monotonic() - held.renewed >= RENEW_S / 2 and not _STOP.is_set():
                with held.lock, contextlib.suppress(OSError, SafelaneError):   # a slow store: next round
                    if not held.ended:
                        held.store._renew(held)


def _fresh_locks_in_child() -> None:
    """After a fork, new locks: one held by a parent's thread at the fork would never be released here."""
    global _LOCK
    _LOCK = threading.RLock()
    for held in _INTENTS.values():
        held.lock = threading.Lock()


os.register_at_fork(after_in_child=_fresh_locks_in_child)


def _start_renewer() -> None:
    if not any(t.is_alive() for t in _RENEWER):   # a forked child starts its own
        _RENEWER[:] = [threading.Thread(target=_renew_held, name="safelane-intents", daemon=True)]
        _RENEWER[0].start()


@atexit.register
def _end_abandoned_publishes() -> None:
    """At exit, stop the renewer and remove the intents of publishes never committed (a failure).

    Local stores only: at interpreter shutdown an object store's client may be gone already, and an
    intent left there goes stale after :data:`INTENT_TTL_S` anyway.
    """
    _STOP.set()
    if not _LOCK.acquire(timeout=5.0):   # a publish is inside a slow store call: leave the rest stale
        return
    try:
        for held in list(_INTENTS.values()):
            if os.path.isabs(held.path):
                with contextlib.suppress(OSError):
                    os.unlink(held.path)
        _INTENTS.clear()
    finally:
        _LOCK.release()


class PublishIntents:
    """The intent and set-aside operations of :class:`~safelane.datasets.store.DatasetStore`."""

    def begin_publish(self, name: str) -> None:
        """Leave (or renew) this process's intent to publish in dataset ``name``, before writing a file.

        While it is held, a thread renews it every ``RENEW_S / 2`` (:func:`_renew_held`).
        """
        with _LOCK:
            held = _INTENTS.get((self.location, name))
            if held is not None:
                with held.lock:
                    if time.monotonic() - held.renewed >= RENEW_S / 2 or (self.local and
                                                                         not os.path.exists(held.path)):
                        self._renew(held)
                return
            record = json.dumps({"pid": os.getpid(), "host": HOST_TAG, "started_at": time.time()}).encode()
            held = _Held(f"{self._dir(name)}/{INTENT_DIR}/{owned_name('.json')}", self, record)
            self._local_dirs(name, INTENT_DIR, "tmp")
            self._write_durably(held.path, record)
            _INTENTS[(self.location, name)] = held
            _start_renewer()

    def _renew(self, held: _Held) -> None:
        """Renew an intent: touch it (local), or write it again (an object store sets a new time)."""
        if self.local:
            try:
                os.utime(held.path)
            except FileNotFoundError:   # removed by hand: leave it again
                self._write_durably(held.path, held.record)
        else:
            self._write_durably(held.path, held.record)
        held.renewed = time.monotonic()

    def mark_commit(self, name: str, ident: str, content: str) -> None:
        """Record in this process's intent the version it is about to create and its content key.

        Written just before the manifest's exclusive create (it renews the intent too): a rerun of a
        publish that died after the create, or whose reply was lost, finds here what it had committed
        (:meth:`~safelane.datasets.store.DatasetStore.publish`).
        """
        with _LOCK:
            self.begin_publish(name)
            held = _INTENTS[(self.location, name)]
            with held.lock:
                held.record = json.dumps({"pid": os.getpid(), "host": HOST_TAG, "started_at": time.time(),
                                          "commit": ident, "content": content}).encode()
                self._write_durably(held.path, held.record)
                held.renewed = time.monotonic()

    def recorded_commits(self, name: str) -> list[tuple[str, str, str]]:
        """``(intent path, version id, content key)`` of other intents in ``name`` that record a commit."""
        where = f"{self._dir(name)}/{INTENT_DIR}"
        if not self._exists(where):
            return []
        with _LOCK:
            ours = {held.path for held in _INTENTS.values()}
        found = []
        for info in self._list(where):
            if info.type != pafs.FileType.File or info.path in ours or not 0 < (info.size or 0) <= 4096:
                continue
            try:
                with self.io.open_input_file(info.path) as fh:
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
        with _LOCK:
            held = _INTENTS.pop((self.location, name), None)
            if held is None:
                return
            with held.lock:   # not while the renewer writes it again
                held.ended = True
                try:
                    self.remove(held.path)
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
        now = self.store_now()
        for info in self._list(where):
            age = now - info.mtime.timestamp() if info.mtime is not None else 0.0
            if is_live(info.base_name, age, grace_s):
                live.append(info.base_name)
            elif remove_stale and info.type == pafs.FileType.File:
                self.remove(info.path)
        return live

    def store_now(self) -> float:
        """The store's clock now (POSIX seconds): the time it gives a file written at this moment.

        Ages of files and intents are measured on the clock that stamped them, not on this host's,
        which may run hours off the object store's (or the file server's). The offset is read once per
        store object, by writing and removing a probe at the root.
        """
        if getattr(self, "_clock_offset_s", None) is None:
            self._clock_offset_s = self._clock_offset()
        return time.time() + self._clock_offset_s

    def _clock_offset(self) -> float:
        """Seconds the store's clock runs ahead of this host's (0 where no probe can be written)."""
        probe = f"{self.root}/.safelane-clock-{owned_name()}"
        before = time.time()
        try:
            if self.local:
                os.close(os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
                stamped = os.stat(probe).st_mtime
            else:
                with self.io.open_output_stream(probe) as fh:
                    fh.write(b"")
                info = self.io.get_file_info(probe)
                stamped = None if info.mtime is None else info.mtime.timestamp()
        except OSError:   # a read-only store: its files were stamped by the clock of whoever wrote them
            return 0.0
        finally:
            with contextlib.suppress(OSError, StoreError):
                self.remove(probe)
        after = time.time()
        return 0.0 if stamped is None else stamped - (before + after) / 2

    def set_aside(self, name: str, path: str, relative: str) -> str | None:
        """Move a file gc would delete into ``<name>/gc/`` (None if it is gone already)."""
        self._local_dirs(name, ASIDE_DIR)
        aside = f"{self._dir(name)}/{ASIDE_DIR}/{aside_name(*relative.split('/', 1))}"
        try:
            self.io.move(path, aside)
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
                self.io.delete_file(aside)
            else:
                self.io.move(aside, target)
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
