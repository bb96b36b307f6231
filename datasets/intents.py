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

import os
import re
import socket

from safelane.core.fileio import pid_alive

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
