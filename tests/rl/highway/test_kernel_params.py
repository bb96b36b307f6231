"""The kernels' named parameters: built from the config in one place, and what the kernels read."""

import dataclasses
import math
import typing
from typing import NamedTuple

import numpy as np
import pytest

from safelane.core.definitions import Action, slot_index
from safelane.core.errors import ConfigError
from safelane.rl.agent.safety import PreActionParams
from safelane.rl.highway.config import HighwayConfig
from safelane.rl.highway.kernel import KernelParams, as_record_array
from safelane.rl.highway.sim import HighwaySim, Scene

FC_DX = slot_index("FC", "dx")
SECTIONS = ("traffic", "reward", "rule", "rss", "cost")

# Which config fields each parameter is computed from (written out independently of from_config, so a
# parameter read from the wrong field, or a new field left out here, fails the mapping tests below).
_SAME_NAME = ("dt_s", "episode_steps", "n_lanes", "lane_width_m", "ego_speed_min_mps", "ego_speed_max_mps",
              "accel_mps2", "brake_mps2", "hard_brake_mps2", "lateral_step_m", "collision_length_m",
              "collision_width_m", "sensing_range_m", "wrap_m")
_TRAFFIC_SAME_NAME = ("idm_accel_mps2", "idm_comfort_decel_mps2", "idm_time_headway_s", "idm_min_gap_m",
                      "aggressive_share", "aggressive_time_headway_s", "aggressive_min_gap_m",
                      "front_gap_accept_m", "rear_gap_accept_m", "aggressive_gap_accept_m",
                      "gap_accept_time_s", "aggressive_gap_accept_time_s", "spawn_cell_m",
                      "spawn_ego_clearance_m")
KERNEL_SOURCES = {
    **{name: (name,) for name in _SAME_NAME},
    **{name: (f"traffic.{name}",) for name in _TRAFFIC_SAME_NAME},
    "traffic_count_min": ("traffic.count_min",),
    "traffic_count_max": ("traffic.count_max",),
    "traffic_speed_min_mps": ("traffic.speed_min_mps",),
    "traffic_max_decel_mps2": ("traffic.max_decel_mps2",),
    "traffic_hard_brake_decel_mps2": ("traffic.hard_brake_decel_mps2",),
    "lane_change_prob_per_step": ("traffic.lane_change_rate_per_s", "dt_s"),
    "blocked_lane_change_prob_per_step": ("traffic.blocked_lane_change_rate_per_s", "dt_s"),
    "traffic_hard_brake_prob_per_step": ("traffic.hard_brake_rate_per_s", "dt_s"),
    "traffic_hard_brake_steps": ("traffic.hard_brake_duration_s", "dt_s"),
    "reward_lead_lookahead_m": ("reward.lead_lookahead_m",),
    "reward_gap_min_m": ("reward.gap_min_m",),
    "reward_gap_time_s": ("reward.gap_time_s",),
    "collision_penalty": ("reward.collision_penalty",),
    "rule_front_time_s": ("rule.front_time_s",),
    "rule_front_gap_m": ("rule.front_gap_m",),
    **{f"rss_{name}": (f"rss.{name}",) for name in ("response_time_s", "accel_max_mps2", "brake_min_mps2",
                                                     "brake_max_mps2")},
    # the lower of the two minimum speeds; the perturbation raises traffic's above the ego's (22 m/s),
    # so only the ego's shows here: test_the_speed_floor_is_the_lower_minimum_speed covers both
    "speed_floor_mps": ("ego_speed_min_mps",),
    "cost_violation": ("cost.violation",),
    "cost_collision": ("cost.collision",),
}
PRE_ACTION_SOURCES = {
    **{name: (name,) for name in ("sensing_range_m", "dt_s", "ego_speed_min_mps", "ego_speed_max_mps",
                                  "accel_mps2", "brake_mps2", "hard_brake_mps2", "collision_length_m")},
    **{name: (f"rule.{name}",) for name in ("front_time_s", "front_gap_m", "rear_time_s", "rear_gap_m",
                                            "hard_brake_ttc_s", "brake_ttc_s")},
}


def config_leaves():
    """Dotted paths of every scalar config field (the speed choices tuple is not a parameter)."""
    cfg = HighwayConfig()
    paths = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name in SECTIONS:
            paths += [f"{f.name}.{g.name}" for g in dataclasses.fields(value)
                      if isinstance(getattr(value, g.name), int | float)]
        elif isinstance(value, int | float):
            paths.append(f.name)
    return paths


def with_value(cfg, path, value):
    if "." not in path:
        return dataclasses.replace(cfg, **{path: value})
    section, name = path.split(".")
    return dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **{name: value})})


def perturbed(path):
    """The default config with one field changed (up if valid, else down) and the new value."""
    cfg = HighwayConfig()
    old = getattr(getattr(cfg, path.split(".")[0]), path.split(".")[1]) if "." in path else getattr(cfg, path)
    candidates = (old + 1, old - 1) if isinstance(old, int) or old == 0 else (old * 1.5, old * 0.6)
    for new in candidates:
        try:
            return with_value(cfg, path, new), new
        except ConfigError:
            continue
    raise AssertionError(f"no valid perturbation of {path}")


def changed_fields(before: NamedTuple, after: NamedTuple) -> set[str]:
    return {name for name in before._fields if getattr(before, name) != getattr(after, name)}


def test_the_speed_floor_is_the_lower_minimum_speed():
    cfg = HighwayConfig()
    slow = with_value(cfg, "traffic.speed_min_mps", 18.0)
    assert KernelParams.from_config(cfg).speed_floor_mps == 22.0
    assert KernelParams.from_config(slow).speed_floor_mps == 18.0
    assert KernelParams.from_config(with_value(cfg, "ego_speed_min_mps", 20.0)).speed_floor_mps == 20.0


def test_the_source_tables_list_every_field():
    assert set(KERNEL_SOURCES) == set(KernelParams._fields)
    assert set(PRE_ACTION_SOURCES) == set(PreActionParams._fields)
    leaves = set(config_leaves())
    for sources in (*KERNEL_SOURCES.values(), *PRE_ACTION_SOURCES.values()):
        assert set(sources) <= leaves


@pytest.mark.parametrize("path", config_leaves())
@pytest.mark.parametrize("params_type", [KernelParams, PreActionParams], ids=["kernel", "pre_action"])
def test_one_config_field_changes_exactly_its_parameters(params_type, path):
    sources = KERNEL_SOURCES if params_type is KernelParams else PRE_ACTION_SOURCES
    cfg, new = perturbed(path)
    before, after = params_type.from_config(HighwayConfig()), params_type.from_config(cfg)
    expected = {name for name, paths in sources.items() if path in paths}
    assert changed_fields(before, after) == expected
    for name in expected:
        if sources[name] == (path,):  # read as is, not derived
            assert getattr(after, name) == new


def test_defaults_are_the_documented_ones():
    p = KernelParams.from_config(HighwayConfig())
    assert p.rule_front_gap_m == 15.0 and p.rule_front_time_s == 3.0
    assert p.sensing_range_m == 120.0 and p.wrap_m == 240.0
    assert p.hard_brake_mps2 == 4.0 and p.traffic_hard_brake_decel_mps2 == 4.0
    assert p.n_lanes == 3 and type(p.n_lanes) is int
    assert p.episode_steps == 200 and p.traffic_count_min == 5 and p.traffic_count_max == 25
    assert p.lane_change_prob_per_step == 0.02 and p.traffic_hard_brake_prob_per_step == 0.002
    assert p.traffic_hard_brake_steps == 2 and p.collision_penalty == 100.0
    q = PreActionParams.from_config(HighwayConfig())
    assert (q.front_time_s, q.front_gap_m, q.rear_time_s, q.rear_gap_m) == (3.0, 15.0, 1.5, 15.0)
    assert (q.hard_brake_ttc_s, q.brake_ttc_s, q.collision_length_m) == (2.0, 4.0, 8.0)


def test_rates_become_per_step_probabilities():
    p = KernelParams.from_config(HighwayConfig(dt_s=0.5))
    assert p.dt_s == 0.5
    assert p.lane_change_prob_per_step == pytest.approx(0.01)
    assert p.blocked_lane_change_prob_per_step == pytest.approx(0.125)
    assert p.traffic_hard_brake_steps == 4  # 2 s of braking at 0.5 s per step


@pytest.mark.parametrize("cfg", [HighwayConfig(), HighwayConfig(dt_s=0.25, n_lanes=4, sensing_range_m=90.0)])
@pytest.mark.parametrize("params_type", [KernelParams, PreActionParams])
def test_every_field_is_finite_and_of_its_annotated_kind(params_type, cfg):
    p = params_type.from_config(cfg)
    hints = typing.get_type_hints(params_type)
    record = as_record_array(p)
    assert record.shape == (1,) and record.dtype.names == p._fields
    for name, value in zip(p._fields, p, strict=True):
        assert math.isfinite(value), name
        assert type(value) is hints[name], name
        assert record[0][name] == value, name
        assert record.dtype[name] == (np.int64 if hints[name] is int else np.float64), name


def test_record_arrays_of_one_class_share_one_dtype_object():
    # numba's dispatcher compares an equal but distinct structured dtype field by field on every call
    a = KernelParams.from_config(HighwayConfig()).to_array()
    b = KernelParams.from_config(HighwayConfig(dt_s=0.5)).to_array()
    assert a.dtype is b.dtype
    assert HighwaySim(1)._params.dtype is HighwaySim(2)._params.dtype is a.dtype
    q = as_record_array(PreActionParams.from_config(HighwayConfig()))
    assert q.dtype is as_record_array(PreActionParams.from_config(HighwayConfig(dt_s=0.5))).dtype
    assert q.dtype is not a.dtype


def test_record_array_refuses_values_of_the_wrong_kind():
    p = KernelParams.from_config(HighwayConfig())
    np.testing.assert_array_equal(p.to_array(), as_record_array(p))
    with pytest.raises(TypeError, match="n_lanes"):
        as_record_array(p._replace(n_lanes=2.5))
    with pytest.raises(TypeError, match="dt_s"):
        as_record_array(p._replace(dt_s="1.0"))


# --- the kernels see a changed value -----------------------------------------------------------
def one_step(cfg, scene, action=Action.MAINTAIN, steps=1):
    sim = HighwaySim(1, cfg, autoreset=False)
    sim.load_scene(0, scene)
    for _ in range(steps):
        result = sim.step(np.array([int(action)]))
    return sim, result


def test_rule_front_gap_decides_the_violation_flag(quiet_config):
    # a car 30 m ahead at the ego's speed: margin 30 - 15 = 15 m by default, 30 - 35 < 0 with d_min = 35
    scene = Scene(3.6, 27.0, ((30.0, 3.6, 27.0),))
    strict = with_value(quiet_config, "rule.front_gap_m", 35.0)
    sim_default, default = one_step(quiet_config, scene)
    sim_strict, changed = one_step(strict, scene)
    assert sim_strict.kernel_params.rule_front_gap_m == 35.0
    assert sim_default.kernel_params.rule_front_gap_m == 15.0
    assert default.states[0, FC_DX] == pytest.approx(30.0)
    assert not default.rule_violations[0]
    assert changed.rule_violations[0]
    np.testing.assert_array_equal(default.states, changed.states)  # the rule changes only the verdict


@pytest.mark.parametrize("decel", [4.0, 5.5])
def test_traffic_hard_brake_deceleration_sets_the_braking(quiet_config, decel):
    # every step starts a hard-braking event; a car at its desired speed on a free road brakes by decel
    traffic = dataclasses.replace(quiet_config.traffic, hard_brake_rate_per_s=1.0,
                                  hard_brake_decel_mps2=decel)
    cfg = dataclasses.replace(quiet_config, traffic=traffic)
    scene = Scene(3.6, 27.0, ((40.0, 7.2, 30.0),))
    sim, _ = one_step(cfg, scene)
    assert sim.kernel_params.traffic_hard_brake_decel_mps2 == decel
    assert sim.kinematics().v_mps[0, 0] == pytest.approx(30.0 - decel)
    sim.step(np.array([int(Action.MAINTAIN)]))
    # positions advance with the old speeds: 40 + (30 - 27) + (30 - decel - 27)
    assert sim.kinematics().dx_m[0, 0] == pytest.approx(46.0 - decel)


def test_sensing_range_hides_a_far_vehicle():
    scene = Scene(3.6, 27.0, ((100.0, 3.6, 27.0),))
    near = HighwayConfig(sensing_range_m=90.0)
    seen = HighwaySim(1, HighwayConfig(), autoreset=False).load_scene(0, scene)[1]
    sim = HighwaySim(1, near, autoreset=False)
    hidden = sim.load_scene(0, scene)[1]
    assert sim.kernel_params.sensing_range_m == 90.0
    assert seen[FC_DX] == 100.0
    assert hidden[FC_DX] == 90.0  # the empty-slot sentinel
