"""The Pareto front and the goals against the rule, on hand-made rows and from a tiny evaluate."""

import json

import pytest

from safelane.training.reports.pareto import front, goals, pareto_points
from safelane.training.runtime.records import EvaluationRow


def evaluation_row(**fields) -> EvaluationRow:
    """A row with the fields given and neutral values for the rest."""
    neutral = {"policy": "rule", "traffic": 10, "shield": False, "episodes": 100, "collisions": 0,
               "collision_rate": 0.0, "collision_ci95": (0.0, 0.0), "responsible_collisions": 0,
               "responsible_rate": 0.0, "responsible_ci95": (0.0, 0.0), "collision_causes": {},
               "mean_speed_mps": 25.0, "mean_speed_ci95": (25.0, 25.0), "lane_changes_per_episode": 0.0,
               "rule_violations_per_100_steps": 0.0, "mean_return": 0.0, "mean_return_ci95": (0.0, 0.0),
               "cost_per_episode": 0.0, "overrides_per_episode": 0.0}
    return EvaluationRow(**(neutral | fields))


def row(policy, traffic, collisions, responsible, speed, ret, episodes=600):
    half_speed, half_ret = 0.05, 1.0
    return evaluation_row(policy=policy, traffic=traffic, episodes=episodes, collisions=collisions,
                          collision_rate=collisions / episodes, responsible_collisions=responsible,
                          responsible_rate=responsible / episodes, mean_speed_mps=speed,
                          mean_speed_ci95=(speed - half_speed, speed + half_speed), mean_return=ret,
                          mean_return_ci95=(ret - half_ret, ret + half_ret))


DENSITIES = (5, 10, 15, 20, 25)


def rows_of(policy, collisions, responsible, speed, ret):
    return [row(policy, d, c, r, s, ret) for d, c, r, s in zip(DENSITIES, collisions, responsible, speed,
                                                              strict=True)]


RULE = rows_of("rule", [40, 60, 70, 80, 90], [5, 8, 10, 10, 12], [28, 26, 25, 24, 23], -45.0)


def test_a_safer_family_that_is_not_slower_dominates_the_rule():
    # two seeds that collide far less at every density, as fast, with the same return
    safe = [r for s in (0, 1) for r in rows_of(f"both/seed{s}", [2, 3, 4, 5, 6], [0, 0, 0, 1, 1],
                                                [27.8, 25.9, 24.9, 23.9, 22.9], -44.0)]
    slow = rows_of("handcrafted/seed0", [1, 1, 1, 1, 1], [0, 0, 0, 0, 0], [22.0] * 5, -90.0)
    points = pareto_points(RULE + safe + slow)
    pooled = {p.family: p for p in points if p.traffic == "all"}
    assert pooled["rule"].values["collision_rate"] == pytest.approx(340 / 3000)
    assert pooled["both"].seeds == 2 and pooled["handcrafted"].seeds == 1
    # speed: the rule is the fastest, both safer and a little slower, handcrafted the safest
    assert front(points, "mean_speed_mps") == {"rule", "both", "handcrafted"}
    assert front(points, "mean_return") == {"both", "handcrafted"}  # both beats rule on both axes
    g = goals(points, RULE + safe + slow)
    assert g["dominance"]["both"] == {"fewer_collisions_at": ["5", "10", "15", "20", "25"],
                                      "return_not_lower": True, "met": True}
    assert g["dominance"]["handcrafted"]["met"] is False  # fewer collisions, but a lower return
    assert g["moonshot"]["both/seed0"]["met"] is True  # no responsible collision at 5-15, >= 90 % speed
    assert g["moonshot"]["handcrafted/seed0"]["met"] is False  # 22 m/s is 79 % of the rule's 28
    assert g["moonshot"]["handcrafted/seed0"]["lowest_speed_share"] == pytest.approx(22 / 28)


def test_overlapping_intervals_are_not_fewer_collisions():
    close = rows_of("none/seed0", [36, 55, 66, 76, 86], [4, 8, 9, 9, 11], [28, 26, 25, 24, 23], -45.0)
    g = goals(pareto_points(RULE + close), RULE + close)
    assert g["dominance"]["none"]["fewer_collisions_at"] == [] and not g["dominance"]["none"]["met"]


def test_evaluate_writes_the_pareto_front_with_the_rule(tmp_path, capsys):
    from safelane import cli

    code = cli.main(["evaluate", "--policy", "rule", "--episodes", "20", "--traffic", "5", "15",
                     "--out", str(tmp_path / "ev"), "--no-progress", "--json"])
    assert code == 0
    rows = json.loads(capsys.readouterr().out)
    assert {"responsible_rate", "responsible_ci95", "collision_causes", "mean_return_ci95"} <= set(rows[0])
    for name in ("pareto.png", "pareto.pdf", "pareto.md", "pareto.csv", "pareto.json"):
        assert (tmp_path / "ev" / name).is_file(), name
    data = json.loads((tmp_path / "ev" / "pareto.json").read_text())
    assert [p["traffic"] for p in data["points"]] == ["5", "15", "all"]
