"""The shield walk, from a spec to the executed action: entered once from outside, and never back up.

A call from one shield module into another never goes to a module that imports the caller (one above
it); the builder reaches a source through the registry, and the shield a source through its protocol.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.sim import HighwaySim
from safelane.shield.build import build_shield
from safelane.shield.specs import parse_shield

from ..test_layering import imported_modules

ROOT = Path(__file__).resolve().parents[2]


def calls(fn):
    """``fn()`` and every call from one ``safelane`` module into another: ``(caller, callee)``."""
    seen: list[tuple[str, str]] = []

    def profile(frame, event, arg):
        if event != "call" or frame.f_back is None:
            return
        callee, caller = frame.f_globals.get("__name__", ""), frame.f_back.f_globals.get("__name__", "")
        if callee != caller and callee.startswith("safelane."):
            seen.append((caller, callee))

    sys.setprofile(profile)
    try:
        out = fn()
    finally:
        sys.setprofile(None)
    return out, seen


def _imports(module: str) -> set[str]:
    path = ROOT.joinpath(*module.split(".")[1:]).with_suffix(".py")
    return imported_modules(path, at_run_time=True)


def _check_walk(seen: list[tuple[str, str]], entry: str) -> None:
    inside = [(a, b) for a, b in seen if a.startswith("safelane.shield") and b.startswith("safelane.shield")]
    for caller, callee in inside:
        assert caller not in _imports(callee), f"{caller} calls back up into {callee}, which imports it"
    from_outside = [b for a, b in seen if not a.startswith("safelane.") and b.startswith("safelane.shield")]
    assert from_outside == [entry], from_outside


@pytest.mark.parametrize("spec", ["handcrafted+ttc@0.3", "cv@0.5", "handcrafted+persistence@0.2"])
def test_building_and_stepping_a_shield_walks_down_only(spec):
    cfg = HighwayConfig()
    parsed = parse_shield(spec)                       # the command's config checks it first
    shield, seen = calls(lambda: build_shield(parsed, cfg, 2, 5))
    _check_walk(seen, "safelane.shield.build")
    sim = HighwaySim(2, cfg)
    sim.reset(seeds=[0, 1])
    states = sim.current()[1]
    verdict, seen = calls(lambda: shield.pre_action(states, np.zeros(2, np.int64)))
    _check_walk(seen, "safelane.shield.predictive")
    assert verdict.replacement.shape == (2,)
