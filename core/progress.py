"""Progress of long work: a tqdm bar on a terminal, one line every N seconds anywhere else.

Under ``nohup``, slurm or CI a progress bar either vanishes or floods the log with carriage returns;
:func:`progress_bar` then gives a :class:`LineProgress` instead, which prints a line such as
``train handcrafted: 1,200/10,500 ep (11 %), 14.2 ep/s, ETA 10m55s, ret=-61.2`` to stderr at most every
:data:`EVERY_S` seconds (``SAFELANE_PROGRESS_EVERY_S`` overrides it) and once at the end.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any, Final

EVERY_S: Final = 30.0
"""Seconds between two progress lines when stderr is not a terminal (``SAFELANE_PROGRESS_EVERY_S``)."""


def _every_s() -> float:
    try:
        value = float(os.environ.get("SAFELANE_PROGRESS_EVERY_S", EVERY_S))
    except ValueError:
        return EVERY_S
    return value if value >= 0 else EVERY_S


def duration(seconds: float) -> str:
    """``seconds`` as ``1h02m``, ``10m55s`` or ``42s``.

    >>> duration(3725), duration(655), duration(42.4)
    ('1h02m', '10m55s', '42s')
    """
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


class LineProgress:
    """A tqdm-like counter that prints a line with rate and ETA every few seconds (not a terminal)."""

    def __init__(self, total: int | None, desc: str, unit: str = "it", initial: int = 0,
                 every_s: float | None = None, stream: Any = None) -> None:
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.every_s = _every_s() if every_s is None else every_s
        self.stream = stream if stream is not None else sys.stderr
        self.start = self.last = time.monotonic()
        self.initial, self.postfix, self.closed = initial, "", False
        self.first: tuple[float, int] | None = None
        """When the first item finished, and the count then: the rate counts from there, so a slow
        start (compiling kernels, loading data) does not inflate the ETA."""

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        """Count ``n`` more; print a line if :attr:`every_s` has passed since the last."""
        self.n += n
        now = time.monotonic()
        if self.first is None:
            self.first = (now, self.n)
        if now - self.last >= self.every_s:
            self.last = now
            self._print(now)

    def set_postfix(self, refresh: bool = False, **values: Any) -> None:
        """Values shown at the end of the next line (as tqdm's postfix)."""
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def line(self, now: float | None = None) -> str:
        """The progress line for now."""
        now = time.monotonic() if now is None else now
        elapsed = max(now - self.start, 1e-9)
        since, counted = self.first if self.first is not None and self.first[1] < self.n \
            else (self.start, self.initial)   # until a second item finishes, the rate since the start
        rate = (self.n - counted) / max(now - since, 1e-9)
        parts = [f"{self.desc}: {self.n:,}" + (f"/{self.total:,}" if self.total else "") + f" {self.unit}"]
        if self.total:
            parts[0] += f" ({100 * self.n / self.total:.0f} %)"
        parts.append(f"{rate:,.1f} {self.unit}/s")
        if self.total and rate > 0 and self.n < self.total:
            parts.append(f"ETA {duration((self.total - self.n) / rate)}")
        parts.append(f"elapsed {duration(elapsed)}")
        if self.postfix:
            parts.append(self.postfix)
        return ", ".join(parts)

    def _print(self, now: float) -> None:
        print(self.line(now), file=self.stream, flush=True)

    def close(self) -> None:
        """Print the final line once, if the work took long enough to have printed any."""
        if not self.closed:
            self.closed = True
            if time.monotonic() - self.start >= self.every_s:
                self._print(time.monotonic())


def progress_bar(total: int | None, desc: str, unit: str = "it", disable: bool = False, initial: int = 0,
                 **tqdm_kwargs: Any) -> Any:
    """A progress counter: tqdm on a terminal, :class:`LineProgress` otherwise, or a silent tqdm.

    Args:
        total: the amount of work (None if unknown).
        desc: what is progressing.
        unit: its unit.
        disable: no progress at all.
        initial: work already done (a resumed run).
        **tqdm_kwargs: passed to tqdm on a terminal.
    """
    from tqdm.auto import tqdm

    if disable:
        return tqdm(total=total, disable=True)
    if sys.stderr.isatty():
        return tqdm(total=total, desc=desc, unit=unit, initial=initial, **tqdm_kwargs)
    return LineProgress(total, desc, unit, initial)
