"""Command-line shortcuts shared by several commands (one option that sets several fields)."""

from __future__ import annotations

from safelane.core.options import Shortcut


def _traffic_range(text: str) -> tuple[int, int]:
    try:
        lo, hi = (int(part) for part in text.split(":"))
    except ValueError:
        raise ValueError(f"expected LO:HI vehicle counts, got {text!r}") from None
    if lo < 0 or hi < lo:
        raise ValueError(f"need 0 <= LO <= HI, got {text!r}")
    return lo, hi


def traffic_range(group: str) -> Shortcut:
    """``--traffic LO:HI``: the traffic count range of the highway config at ``group``."""
    return Shortcut((f"{group}.count_min", f"{group}.count_max"), _traffic_range, "LO:HI",
                    f"traffic vehicles per episode, drawn uniformly (sets {group}.count-min and "
                    f"{group}.count-max)")
