"""Shields compared paired by episode (one policy): the intervals keep their coverage, and a one-policy
``evaluate`` gets verdicts instead of ``undecided``."""

import json
import math

import numpy as np
import pytest

from safelane.training.reports.episode_pairs import paired_strata
from safelane.training.reports.seed_stats import p_value, paired_t
from safelane.training.runtime.records import read_episodes_csv

from ..conftest import run_cli


def correlated_binary(rng, pa, pb, n, rho=0.5):
    """Paired 0/1 outcomes of rates ``pa``, ``pb`` sharing a latent draw with probability ``rho``."""
    u = rng.random(n)
    v = np.where(rng.random(n) < rho, u, rng.random(n))
    return (u < pa).astype(float), (v < pb).astype(float)


def coverage_binary(rng, pa, pb, n, reps, naive=False):
    hits = 0
    for _ in range(reps):
        pairs = [correlated_binary(rng, x, y, n) for x, y in zip(pa, pb, strict=True)]
        a, b = [p[0] for p in pairs], [p[1] for p in pairs]
        if naive:  # the plain t-interval over all episodes, strata ignored
            lo, hi = paired_t(np.concatenate(a), np.concatenate(b)).ci95
        else:
            lo, hi = paired_strata(a, b, binary=True).ci95
        truth = float(np.mean(np.subtract(pa, pb)))
        hits += bool(lo <= truth <= hi)  # NaN bounds (no spread) miss
    return hits / reps


@pytest.mark.parametrize(("pa", "pb", "n"), [
    ((0.03, 0.05, 0.08), (0.06, 0.09, 0.12), 100),   # the shield halves collisions
    ((0.01, 0.01, 0.02), (0.02, 0.02, 0.03), 100),   # rare collisions: few discordant pairs
    ((0.1, 0.2, 0.3), (0.1, 0.2, 0.3), 30),          # no effect, few episodes per density
])
def test_the_collision_interval_keeps_its_coverage_by_simulation(pa, pb, n):
    assert coverage_binary(np.random.default_rng(0), pa, pb, n, reps=2000) >= 0.94


def test_where_collisions_are_rare_the_plain_interval_undercovers_and_this_one_does_not():
    rng = np.random.default_rng(1)
    rare = ((0.005, 0.01, 0.01), (0.01, 0.02, 0.02), 60)
    assert coverage_binary(rng, *rare, reps=1000, naive=True) < 0.93  # nominal 0.95; its SE here 0.007
    assert coverage_binary(rng, *rare, reps=1000) >= 0.94


def test_the_continuous_interval_keeps_its_coverage_with_heavy_tails_and_unequal_strata():
    rng = np.random.default_rng(2)
    hits = 0
    for _ in range(2000):
        a, b = [], []
        for k in range(3):  # strata of different spread; t(3) noise
            base = rng.standard_normal(8) * (k + 1)
            a.append(base + 0.3 + rng.standard_t(3, 8) * (k + 1))
            b.append(base)
        lo, hi = paired_strata(a, b, binary=False).ci95
        hits += lo <= 0.3 <= hi
    assert hits / 2000 >= 0.94


def test_a_known_table_and_the_p_value_that_holm_reads():
    # one stratum: 10 pairs shield-only collisions, 2 base-only, 188 neither (n = 200)
    a = np.r_[np.ones(10), np.zeros(2), np.zeros(188)]
    b = np.r_[np.zeros(10), np.ones(2), np.zeros(188)]
    d = paired_strata([a], [b], binary=True)
    n = 202.0
    p10, p01 = 10.5 / n, 2.5 / n
    se = math.sqrt((p10 + p01 - (p10 - p01) ** 2) / n)
    assert d.mean == pytest.approx(0.04) and d.centre == pytest.approx(p10 - p01)
    assert d.ci95 == pytest.approx((p10 - p01 - 1.959964 * se, p10 - p01 + 1.959964 * se))
    assert d.verdict == "higher" and p_value(d) < 0.05 and d.to_dict()["strata"] == 1
    tie = paired_strata([np.r_[np.ones(3), np.zeros(197)]], [np.r_[np.zeros(3), np.ones(2), np.zeros(195)]],
                        binary=True)  # 3 against 2 collisions of 200
    assert tie.verdict == "tie" and p_value(tie) > 0.05


def test_one_policy_gets_verdicts_paired_by_episode(tmp_path):
    out = tmp_path / "one"
    r = run_cli("evaluate", "--policy", "rule", "--shield", "handcrafted", "--shield", "cv@0.3",
                "--episodes", "60", "--traffic", "10", "20", "--out", out, "--no-progress")
    assert r.returncode == 0, r.stderr
    report = json.loads((out / "shields.json").read_text())
    assert report["paired_by"] == "episode" and report["agents"] == 1
    assert report["intervals"]["conditioning"].startswith("conditional on the policy")
    line = report["shields"][0]
    for endpoint, entry in line["differences"].items():
        assert entry["verdict"] in ("lower", "higher", "tie"), (endpoint, entry)
        assert all(math.isfinite(x) for x in entry["ci95"]) and entry["strata"] == 2
    assert "paired by episode" in (out / "shields.md").read_text()
    text = (out / "shields.md").read_text()
    assert "undecided:" not in text and "+nan" not in text
    rows = read_episodes_csv(out / "episodes.csv")
    assert len(rows) == 2 * 60 and {r.shield for r in rows} == {"handcrafted", "cv@0.3"}
    keys = {s: sorted(r.key for r in rows if r.shield == s) for s in ("handcrafted", "cv@0.3")}
    assert keys["handcrafted"] == keys["cv@0.3"] and len(set(keys["cv@0.3"])) == 60
    firsts = {s: [(r.traffic, r.env_seed) for r in rows if r.shield == s and r.index == 0] for s in keys}
    assert sorted(firsts["handcrafted"]) == sorted(firsts["cv@0.3"])  # the same resets


def test_shield_report_on_one_policy_of_your_own(tmp_path):
    out = tmp_path / "sr"
    r = run_cli("shield-report", "--policy", "rule", "--source", "cv", "--threshold", "0.3", "--episodes",
                "40", "--traffic", "15", "--out", out, "--no-progress", "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["paired_by"] == "episode" and report["agents"] == 1
    (line,) = report["shields"]
    assert line["differences"]["collision_rate"]["verdict"] in ("lower", "higher", "tie")
    assert json.loads((out / "policies.json").read_text()) == [{"policy": "rule"}]
    assert (out / "episodes.csv").is_file() and (out / "curve.png").is_file()
    r = run_cli("shield-report", "--source", "cv", "--out", tmp_path / "none")
    assert r.returncode == 2 and "agent is required" in r.stderr


def test_collisions_avoided_keep_the_episode_interval_s_kind():
    from safelane.training.reports.shields import compare_by_episode
    from safelane.training.runtime.records import EpisodeRow

    def row(shield, seed, collided):
        cause = "cut_in" if collided else "none"
        return EpisodeRow("mine", shield, 10, seed, 0, 200, collided, collided, cause, 25.0, -40.0, 0, 0.0)

    episodes = [row("handcrafted", s, s % 5 == 0) for s in range(100)] + \
        [row("cv@0.3", s, s % 10 == 0) for s in range(100)]
    (line,) = compare_by_episode(episodes, "handcrafted")
    avoided = line.avoided_per_1000
    assert avoided.mean == pytest.approx(100.0)
    assert avoided.to_dict()["method"].startswith("paired by episode")
    assert avoided.verdict == "higher" and line.differences["collision_rate"].verdict == "lower"
