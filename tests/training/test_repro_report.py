"""The reproduce report: pooling, the pre-stated seed-level endpoints, their words, and the files."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import pytest

from safelane.training.reports import endpoints as ep
from safelane.training.reports.reproduce import block_returns, pooled_collisions, write_reproduce_report
from safelane.training.reproduce import Scale

from .test_pareto import evaluation_row


def row(policy, traffic, episodes, collisions, ret=0.0):
    return evaluation_row(policy=policy, traffic=traffic, episodes=episodes, collisions=collisions,
                          mean_return=ret, mean_speed_mps=25.0, lane_changes_per_episode=1.0)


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


def test_block_returns_average_whole_blocks_per_seed(tmp_path):
    path = tmp_path / "metrics.csv"
    fields = ["agent", "seed", "variant", "episode", "env_steps", "total_reward", "length", "collision",
              "epsilon", "mean_loss"]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for seed in (0, 1):
            for e in range(1, 6):  # 5 episodes: two whole blocks of 2, the last one dropped
                w.writerow({"agent": seed, "seed": seed, "variant": "both", "episode": e, "env_steps": e,
                            "total_reward": float(e + 10 * seed), "length": 1, "collision": e == 2,
                            "epsilon": 0.5, "mean_loss": "nan"})
    rows = block_returns(path, 2)
    assert [(r["seed"], r["episode"], r["mean_return"], r["collisions"]) for r in rows] == [
        (0, 2, 1.5, 1), (0, 4, 3.5, 0), (1, 2, 11.5, 1), (1, 4, 13.5, 0)]


def _rows_and_curves(seeds, rate, blocks=3, slow=()):
    """Evaluation rows and block curves: rates scale with the seed (pairing), ``both`` learns faster."""
    rows, curves = [], {v: [] for v in ep.VARIANTS}
    for v in ep.VARIANTS:
        for s in range(seeds):
            for traffic in (5, 15, 25):
                collisions = int(round(200 * rate[v] * (1 + 0.2 * s) * traffic / 15))
                rows.append(row(f"{v}/seed{s}", traffic, 200, collisions, ret=-50.0 - s))
            for k in range(blocks):
                lead = 30 + 3 * (s % 2) if v == "both" else 0     # both leads by 30-33 per block
                ret = -160.0 + 40 * k + lead + s - (100 if v in slow else 0)
                curves[v].append({"variant": v, "seed": s, "episode": 100 * (k + 1), "mean_return": ret,
                                  "collisions": 1})
    return rows, curves


def claims_of(rows, curves, episodes=300, block=100):
    return ep.endpoint_claims(*ep.seed_tables(rows, curves, episodes, block))


def by_name(claims, endpoint, a="both", b="handcrafted", stratum=None):
    found = [c for c in claims["primary"] + claims["secondary"] if c["endpoint"] == endpoint
             and (c["a"], c["b"]) == (a, b) and (stratum is None or c["stratum"] == stratum)]
    assert len(found) == 1, (endpoint, a, b, stratum, found)
    return found[0]


def test_the_primary_endpoint_pairs_seeds_and_words_the_verdict_from_its_interval():
    rows, curves = _rows_and_curves(6, {"none": 0.12, "handcrafted": 0.06, "both": 0.03})
    claims = claims_of(rows, curves)
    assert claims["seeds"] == list(range(6))
    first, second = claims["primary"]
    assert [(c["a"], c["b"]) for c in (first, second)] == [("both", "handcrafted"), ("handcrafted", "none")]
    assert first["words"] == "fewer" and first["difference_ci95"][1] < 0
    assert first["estimate"] == pytest.approx(-0.5, abs=0.02) and second["words"] == "fewer"
    p = claims["power"]
    assert p["baseline"] == pytest.approx(0.06 * 1.5, abs=0.005)  # seeds scale the rate by 1 + 0.2 s
    assert p["seeds_for_80_percent"] >= 2 and 0 < p["power_with_these_seeds"] <= 1


def test_identical_variants_are_undecided_on_every_endpoint_with_the_reason():
    """Every seed of the two variants is the same, so their differences have no spread at all: no interval
    can be made (a zero-width one would be a certain verdict), and the report says why."""
    rows, curves = _rows_and_curves(5, {"none": 0.05, "handcrafted": 0.05, "both": 0.05})
    claims = claims_of(rows, curves)
    found = [c for c in claims["primary"] + claims["secondary"]
             if (c["a"], c["b"]) == ("handcrafted", "none")]
    assert {c["words"] for c in found} == {"undecided"} and len(found) == 1 + len(ep.SECONDARY)
    assert all("no spread" in c["reason"] for c in found)
    assert claims["primary"][1]["holm_words"] == "undecided"


def test_a_tie_where_the_seeds_scatter_around_no_difference():
    rows, curves = _rows_and_curves(5, {"none": 0.05, "handcrafted": 0.05, "both": 0.05})
    jitter = {0: 1, 1: -1, 2: 2, 3: -2, 4: 0}   # handcrafted's collisions move by a few per seed
    rows = [r if not r.policy.startswith("handcrafted") else
            replace(r, collisions=r.collisions + jitter[int(r.policy[-1])],
                    collision_rate=(r.collisions + jitter[int(r.policy[-1])]) / r.episodes) for r in rows]
    c = by_name(claims_of(rows, curves), "collision_rate", a="handcrafted", b="none")
    assert c["words"] == "tie" and c["holm_words"] == "tie" and c["reason"] is None


def test_secondary_endpoints_per_density_and_learning_speed():
    rows, curves = _rows_and_curves(4, {"none": 0.12, "handcrafted": 0.06, "both": 0.03}, slow=("none",))
    claims = claims_of(rows, curves)
    assert [c["stratum"] for c in claims["secondary"][:3]] == ["5 vehicles", "15 vehicles", "25 vehicles"]
    assert by_name(claims, "collision_rate", stratum="25 vehicles")["words"] == "fewer"
    assert by_name(claims, "learning_auc")["words"] == "faster"
    # both crosses -100 at episode 200 (-90 + s), handcrafted at 300 (-80 + s): fewer episodes = faster
    threshold = by_name(claims, "episodes_to_threshold")
    # every seed crosses exactly one block earlier: no spread between seeds, so no interval and no verdict
    assert (threshold["a_value"], threshold["b_value"], threshold["words"]) == (200.0, 300.0, "undecided")
    assert "no spread" in threshold["reason"]
    # none never reaches -100 within 300 episodes: it counts 300 + one block
    late = by_name(claims, "episodes_to_threshold", "handcrafted", "none")
    assert late["b_value"] == 400.0 and late["words"] == "undecided"
    assert ep._word(ep.SECONDARY[1], "lower") == "faster"   # fewer episodes to the threshold, with spread
    assert by_name(claims, "final_return")["words"] == "higher"
    assert by_name(claims, "eval_return")["words"] == "undecided"   # every variant one return: no spread


def test_one_seed_gives_no_verdict_and_a_missing_cell_is_refused():
    rows, curves = _rows_and_curves(1, {"none": 0.12, "handcrafted": 0.06, "both": 0.03})
    claims = claims_of(rows, curves)
    assert claims["primary"] == [] and "no verdict" in claims["note"]
    rows, curves = _rows_and_curves(3, {"none": 0.12, "handcrafted": 0.06, "both": 0.03})
    with pytest.raises(ValueError, match="no evaluation of seed 2"):
        claims_of(rows[:-1], curves)


def write_run(out, seeds, rate, blocks=3):
    rows, _ = _rows_and_curves(seeds, rate, blocks)
    (out / "eval").mkdir(parents=True)
    (out / "eval" / "rows.json").write_text(json.dumps([r.to_dict() for r in rows]))
    for v in ep.VARIANTS:
        (out / "agents" / v).mkdir(parents=True)
        with open(out / "agents" / v / "metrics.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=["agent", "seed", "variant", "episode", "env_steps",
                                               "total_reward", "length", "collision", "epsilon", "mean_loss"])
            w.writeheader()
            for s in range(seeds):
                for e in range(1, 100 * blocks + 1):
                    ret = -160.0 + 40 * ((e - 1) // 100) + (30 if v == "both" else 0) + s + (e % 7)
                    w.writerow({"agent": s, "seed": s, "variant": v, "episode": e, "env_steps": e,
                                "total_reward": ret, "length": 10, "collision": e % 50 == 0,
                                "epsilon": 0.1, "mean_loss": 0.0})


PREDICTOR = {"artifact": "p.safetensors", "sha256": "0" * 64, "epochs": 1, "windows": {"train": 10},
             "summary": {"model_ade_m": 1.0, "constant_velocity_ade_m": 2.0, "model_auprc_within_k": 0.5,
                         "constant_velocity_auprc_within_k": 0.2}}


@pytest.mark.slow  # end to end (seconds each): `make test-slow` and CI run it
def test_the_report_states_the_endpoints_and_rewrites_byte_for_byte(tmp_path):
    write_run(tmp_path, 4, {"none": 0.12, "handcrafted": 0.06, "both": 0.03})
    scale = Scale(episodes=300, seeds=4, collect_episodes=1, fit_max_epochs=1, eval_episodes=600)
    write_reproduce_report(tmp_path, scale, "rollouts@v1", PREDICTOR)
    files = ("report.md", "claims.json", "fig4_learning_curves.png", "fig5_collisions.png")
    first = {name: (tmp_path / name).read_bytes() for name in files}
    write_reproduce_report(tmp_path, scale, "rollouts@v1", PREDICTOR)
    assert {name: (tmp_path / name).read_bytes() for name in files} == first
    report, claims = first["report.md"].decode(), json.loads(first["claims.json"])
    assert "## Endpoints (stated before the run" in report and "**Primary**" in report
    primary = claims["primary"][0]
    assert f"| both vs handcrafted | {primary['a_value']:.4f}" in report
    assert f"**{primary['words']}**" in report and primary["words"] == "fewer"
    assert "80 % needs" in report and claims["protocol"]["return_threshold"] == ep.RETURN_THRESHOLD
    assert all(r["collision_ci95"][0] <= r["collision_rate"] <= r["collision_ci95"][1]
               for r in claims["per_density"])
    assert "wall" not in report and "intervals separate" not in report


def test_a_variants_runs_are_one_run_or_one_per_seed_in_seed_order(tmp_path):
    from safelane.training.reports.reproduce import variant_runs

    (tmp_path / "none").mkdir()
    (tmp_path / "none" / "config.json").write_text("{}")
    for seed in (10, 2, 0):
        (tmp_path / "both" / f"seed{seed}").mkdir(parents=True)
    (tmp_path / "both" / "seedx").mkdir()
    assert variant_runs(tmp_path, "none") == [tmp_path / "none"]
    assert variant_runs(tmp_path, "both") == [tmp_path / "both" / f"seed{s}" for s in (0, 2, 10)]
    assert variant_runs(tmp_path, "handcrafted") == [tmp_path / "handcrafted"]  # not started
