"""Named crash points for the fault suite: real kills at exact places, off unless asked for.

``SAFELANE_CRASH_AT=NAME`` (or ``NAME:N``) sends SIGKILL to the process the first (N-th) time it
passes ``crash_point(NAME)``. Names are listed where they are passed (``before-replace:FILE``,
``after-replace:FILE``, ``store:...``, ``train:step``, ``stage:...``); without the variable the call
costs one dictionary lookup. The tests use it to prove that a run killed at any of these points
recovers on its rerun to what an uninterrupted run produces.

``SAFELANE_STOP_AT=NAME[:N]`` stops the process there instead (SIGSTOP), for a test that changes the
world under a live process (fills its disk, runs ``datasets gc`` beside it) and then lets it go on
with SIGCONT.

With ``SAFELANE_CRASH_ONCE=FILE`` as well, the kill happens only in the first process to create
``FILE``: a Ray worker killed at a crash point is restarted and must then get past it.
"""

from __future__ import annotations

import os
import signal

_passes: dict[str, int] = {}


def crash_point(name: str) -> None:
    """Kill (or stop) this process if ``SAFELANE_CRASH_AT`` (``SAFELANE_STOP_AT``) names this pass."""
    for variable, sig in (("SAFELANE_CRASH_AT", signal.SIGKILL), ("SAFELANE_STOP_AT", signal.SIGSTOP)):
        spec = os.environ.get(variable)
        if not spec:
            continue
        target, _, nth = spec.rpartition(":") if spec.rpartition(":")[2].isdigit() else (spec, "", "1")
        if target != name:
            continue
        key = f"{variable}:{name}"
        _passes[key] = _passes.get(key, 0) + 1
        if _passes[key] == int(nth) and _first_to_claim(os.environ.get("SAFELANE_CRASH_ONCE")):
            os.kill(os.getpid(), sig)


def _first_to_claim(marker: str | None) -> bool:
    """True without a marker file, else whether this process created it (exclusively)."""
    if not marker:
        return True
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True
