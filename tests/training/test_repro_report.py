"""The logic that writes the paper's verdicts: pooling over seeds, the comparison, the learning curve."""

from __future__ import annotations

import csv

import pytest

from safelane.training.repro_report import block_returns, compare, episodes_to_reach, pooled_collisions


def row(policy, traffic, episodes, collisions, ret=0.0):
    return {"policy": policy, "traffic": traffic, "episodes": episodes, "collisions": collisions,
            "mean_return": ret, "mean_speed_mps": 25.0, "lane_changes_per_episode": 1.0}


def test_pooling_adds_seeds_and_weights_means_by_episodes():
    pooled = pooled_collisions([row("both/seed0", 5, 100, 10, ret=-10.0),
                                row("both/seed1", 5, 300, 30, ret=-30.0),
                                row("handcrafted/seed0", 5, 100, 1)])
    both = next(r for r in pooled if r["policy"] == "both")
    assert (both["episodes"], both["collisions"], both["collision_rate"]) == (400, 40, 0.1)
    assert both["mean_return"] == pytest.approx(-25.0)  # (100 * -10 + 300 * -30) / 400
    lo, hi = both["collision_ci95"]
    assert lo < 0.1 < hi and hi - lo < 0.07
    assert [r["policy"] for r in pooled] == ["handcrafted", "both"]  # variants in the paper's order


@pytest.mark.parametrize("a, b, verdict", [
    ((1000, 10), (1000, 100), "fewer (intervals separate)"),
    ((1000, 100), (1000, 10), "more (intervals separate)"),
    ((100, 9), (100, 10), "fewer (intervals overlap)"),
    ((100, 10), (100, 10), "not fewer (intervals overlap)"),
    ((100, 11), (100, 10), "not fewer (intervals overlap)"),
])
def test_a_verdict_says_separate_only_when_the_intervals_do(a, b, verdict):
    pooled = pooled_collisions([row("both/seed0", 10, *a), row("handcrafted/seed0", 10, *b)])
    (out,) = compare(pooled, "both", "handcrafted")
    assert out["verdict"] == verdict and out["traffic"] == 10


def test_compare_skips_densities_one_policy_lacks():
    pooled = pooled_collisions([row("both/seed0", 5, 10, 1), row("both/seed0", 10, 10, 1),
                                row("handcrafted/seed0", 10, 10, 2)])
    assert [r["traffic"] for r in compare(pooled, "both", "handcrafted")] == [10]


def test_episodes_to_reach_uses_the_mean_over_seeds():
    curve = [{"episode": 100, "mean_return": -50.0}, {"episode": 100, "mean_return": -10.0},
             {"episode": 200, "mean_return": -20.0}, {"episode": 200, "mean_return": -20.0}]
    assert episodes_to_reach(curve, -30.0) == 100   # mean -30 at episode 100
    assert episodes_to_reach(curve, -25.0) == 200
    assert episodes_to_reach(curve, 0.0) is None


def test_block_returns_average_whole_blocks_per_seed(tmp_path):
    path = tmp_path / "metrics.csv"
    fields = ["agent", "seed", "variant", "episode", "env_steps", "total_reward", "length", "collision",
              "epsilon", "mean_loss"]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for seed in (0, 1):
            for ep in range(1, 6):  # 5 episodes: two whole blocks of 2, the last one dropped
                w.writerow({"agent": seed, "seed": seed, "variant": "both", "episode": ep, "env_steps": ep,
                            "total_reward": float(ep + 10 * seed), "length": 1, "collision": ep == 2,
                            "epsilon": 0.5, "mean_loss": "nan"})
    rows = block_returns(path, 2)
    assert [(r["seed"], r["episode"], r["mean_return"], r["collisions"]) for r in rows] == [
        (0, 2, 1.5, 1), (0, 4, 3.5, 0), (1, 2, 11.5, 1), (1, 4, 13.5, 0)]


def _rows_and_curves(seeds, rate, blocks=3):
    from safelane.training.repro_report import VARIANTS

    rows, curves = [], {v: [] for v in VARIANTS}
    for v in VARIANTS:
        for s in range(seeds):
            for traffic in (5, 15, 25):
                collisions = int(round(200 * rate[v] * (1 + 0.2 * s) * traffic / 15))
                rows.append(row(f"{v}/seed{s}", traffic, 200, collisions))
            for k in range(blocks):
                curves[v].append({"variant": v, "seed": s, "episode": 100 * (k + 1),
                                  "mean_return": -100.0 + 30 * k + (20 if v == "both" else 0) + s,
                                  "collisions": 0})
    return rows, curves


def test_seed_level_claims_pair_seeds_and_word_the_verdicts():
    from safelane.training.repro_report import seed_level_claims

    rows, curves = _rows_and_curves(6, {"none": 0.12, "handcrafted": 0.06, "both": 0.03})
    level = seed_level_claims(rows, curves)
    c = level["comparisons"]
    assert level["seeds"] == 6
    assert c["collision_rate: both vs handcrafted"]["words"] == "fewer"
    assert c["collision_rate: both vs handcrafted"]["estimate"] == pytest.approx(-0.5, abs=0.02)
    assert c["collision_rate: handcrafted vs none"]["words"] == "fewer"
    assert c["learning_auc: both vs handcrafted"]["words"] == "faster"
    assert c["learning_auc: handcrafted vs none"]["words"] == "tie"   # identical curves
    p = level["power"]
    assert p["baseline"] == pytest.approx(0.06 * 1.5, abs=0.005)  # seeds scale the rate by 1 + 0.2 s
    assert p["seeds_for_80_percent"] >= 2 and 0 < p["power_with_these_seeds"] <= 1


def test_one_seed_gives_no_seed_level_verdict():
    from safelane.training.repro_report import seed_level_claims

    rows, curves = _rows_and_curves(1, {"none": 0.12, "handcrafted": 0.06, "both": 0.03})
    level = seed_level_claims(rows, curves)
    assert level["comparisons"] == {} and "no seed-level verdict" in level["note"]
