"""Progress lines count the rate from the first finished item."""

import io

from safelane.core import progress
from safelane.core.progress import LineProgress


def test_a_slow_start_does_not_inflate_the_eta(monkeypatch):
    clock = iter([0.0, 60.0, 61.0, 62.0])   # 60 s of compiling before the first episode
    monkeypatch.setattr(progress.time, "monotonic", lambda: next(clock))
    bar = LineProgress(100, "train none", "ep", every_s=1e9, stream=io.StringIO())
    for _ in range(3):
        bar.update(1)    # at 60, 61 and 62 s: one episode a second since the first
    assert bar.line(62.0).split(", ")[1:3] == ["1.0 ep/s", "ETA 1m37s"]   # not 0.05 ep/s, ETA 34 min
