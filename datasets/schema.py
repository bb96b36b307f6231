"""The rollout schema: one row per transition (docs/datasets.md), described without pyarrow.

Physical units throughout (m, m/s). ``state``/``next_state`` are the 20 affordance indicators of
:data:`safelane.core.definitions.FEATURE_NAMES`; ``policy_action`` is what the policy chose and
``action`` what was executed (they differ where the shield overrode it). ``ego_*`` and ``traffic_*``
are the raw kinematics at the time of ``state`` (traffic lists hold ``n_traffic`` entries). ``cost``
is the simulator's per-step cost (``info["cost"]``); ``collision_cause``, ``ego_responsible`` and
``collision_vehicle`` attribute a collision (docs/simulator.md, "Collisions and responsibility").
"""

from __future__ import annotations

from typing import Final

from safelane.core.definitions import COLLISION_CAUSES

SCHEMA_VERSION: Final = "2.2"
"""Major.minor version of the row schema; readers refuse a newer major version. 2.1 added the
optional oracle columns (a 2.1 file without them is a 2.0 file); 2.2 the cost and collision
attribution columns (:data:`ADDED_IN_2_2`), which readers add to older files."""

RENAMED_IN_2: Final = {"obs": "state", "next_obs": "next_state"}
"""Columns schema 1.x named otherwise (``obs`` held the physical state); readers rename them, so
versions written before 2.0 read as they are."""

SCALAR_COLUMNS: Final = (
    ("episode_id", "int64"), ("step", "int32"), ("policy_action", "int8"), ("action", "int8"),
    ("reward", "float32"), ("terminated", "bool"), ("truncated", "bool"), ("collision", "bool"),
    ("override", "bool"), ("rule_violation", "bool"), ("n_traffic", "int16"), ("seed", "int64"),
    ("ego_y", "float32"), ("ego_v", "float32"), ("cost", "float32"), ("ego_responsible", "bool"),
    ("collision_vehicle", "int16"),
)
"""(name, dtype) of every numeric scalar column."""

STRING_COLUMNS: Final = ("collision_cause",)
"""String columns: the collision's class, a name of
:data:`safelane.rl.highway.responsibility.COLLISION_CAUSES` (``"none"`` on rows without one)."""

CAUSE_NAMES: Final = (*COLLISION_CAUSES, "unknown")
"""Values of ``collision_cause``: the classes, and ``unknown`` on collision rows of files written
before schema 2.2."""

def is_missing(value) -> bool:
    """Whether a value of a nullable column is null: None, pandas' NA or a float NaN.

    >>> [is_missing(v) for v in (None, float("nan"), False, True)]
    [True, True, False, False]
    """
    if isinstance(value, float):
        return value != value
    return value is None or type(value).__name__ == "NAType"


NULLABLE_COLUMNS: Final = ("ego_responsible",)
"""Columns that may hold nulls: ``ego_responsible`` is unknown (null) in rows of files written before
schema 2.2."""

ADDED_IN_2_2: Final = ("cost", "collision_cause", "ego_responsible", "collision_vehicle")
"""Columns schema 2.2 added. A reader upgrading an older file fills them as the data allows:
``cost`` = ``rule_violation`` (the default cost, and the only one before 2.2),
``collision_cause`` = ``"unknown"`` on collision rows and ``"none"`` elsewhere, ``ego_responsible``
= null, ``collision_vehicle`` = -1."""

VECTOR_COLUMNS: Final = ("state", "next_state")
"""Fixed-size float32 lists of length 20."""

RAGGED_COLUMNS: Final = ("traffic_dx", "traffic_y", "traffic_v")
"""Variable-length float32 lists (n_traffic entries): raw kinematics for replay."""

COLUMN_ORDER: Final = ("episode_id", "step", "state", "policy_action", "action", "reward", "next_state",
                       "terminated", "truncated", "collision", "override", "rule_violation",
                       "n_traffic", "seed", "ego_y", "ego_v", *RAGGED_COLUMNS, *ADDED_IN_2_2)
"""Column order of the Parquet files."""


ORACLE_COLUMNS: Final = ("oracle_p_within", "oracle_p_step", "oracle_mean_future")
"""Optional columns (``collect --oracle-samples N``), all or none, after :data:`COLUMN_ORDER`:
``oracle_p_within`` float32, the simulator oracle's ``P(rule violation at any of steps t+1..t+k)``;
``oracle_p_step`` float32[k], ``P(violation at step t+j)``; ``oracle_mean_future`` float32[k * 20],
the mean future state ``E[s_{t+j}]`` row-major over (j, feature). Estimated from the full simulator
state at ``state`` with ``action`` executed first (the predictor sees that action), conditioned on
the episode lasting to ``t + k`` (:mod:`safelane.rl.agent.oracle`); the manifest's provenance records
the samples, the horizon and the seed."""


COUNTERFACTUAL_COLUMNS: Final = ("cf_risk", "cf_allowed")
"""Optional columns (``collect --counterfactual oracle:N``), both or neither: ``cf_risk`` float32[8],
each candidate action's ``P(rule violation or collision within k)`` from the simulator oracle with N
samples and common random numbers across the candidates (the candidate executed first, then the
behaviour policy greedy behind the handcrafted shield, as the ``oracle:N`` risk source computes it;
NaN on the rows not labelled: ``--counterfactual-every M`` labels steps 0, M, 2M, ... of each episode);
``cf_allowed`` bool[8], the candidates the handcrafted shield lets through in ``state``. The
manifest's provenance ``counterfactual`` records the samples, the horizon, the stride and the seed."""

PROPENSITY_COLUMNS: Final = ("policy_prob",)
"""Optional column (``collect --propensity``): ``policy_prob`` float32, the probability the behaviour
policy gave ``policy_action`` in ``state`` (epsilon-greedy: ``1 - epsilon + epsilon / 8`` for the
greedy action, ``epsilon / 8`` for another; the policy's choice is taken to be deterministic, as every
built-in policy and agent is). The manifest's provenance ``propensity`` records the epsilon."""

OPTIONAL_GROUPS: Final = {"oracle": ORACLE_COLUMNS, "counterfactual": COUNTERFACTUAL_COLUMNS,
                          "propensity": PROPENSITY_COLUMNS}
"""Optional column groups by the provenance key that records them; a file holds a group's columns
all or none, after :data:`COLUMN_ORDER`, in this order, and every file of a version the same groups."""

N_CANDIDATES: Final = 8
"""Length of the counterfactual columns: one entry per action of the action set."""


LABEL_GROUPS: Final = ("counterfactual", "propensity")
"""The optional groups whose records a child version and a merge compare without their ``seed`` (labels
collected from other seeds are labels of the same kind); the oracle's must match exactly."""


def without_seed(record: dict | None) -> dict | None:
    """A group's provenance record without its ``seed``.

    >>> without_seed({"samples": 4, "seed": 7})
    {'samples': 4}
    """
    return None if record is None else {k: v for k, v in record.items() if k != "seed"}


def groups_of(names) -> tuple[str, ...]:
    """The optional groups whose first column is among ``names`` (in :data:`OPTIONAL_GROUPS` order).

    >>> groups_of(["state", "cf_risk", "cf_allowed"])
    ('counterfactual',)
    """
    names = set(names)
    return tuple(g for g, cols in OPTIONAL_GROUPS.items() if cols[0] in names)


def major(version: str) -> int:
    """Major number of a ``major.minor`` version string."""
    return int(str(version).split(".")[0])


COLUMN_DOCS: Final = {
    "episode_id": ("-", "the episode, unique in the version"),
    "step": ("-", "the step in the episode, 0..T-1"),
    "state": ("m, m/s", "the 20 affordance indicators before the action: ego_y, ego_v, then dx, dv, dy of "
                        "the nearest vehicle in FL, FC, FR, RL, RC, RR (empty slots read the sensing range)"),
    "policy_action": ("-", "the action the policy chose, 0..7"),
    "action": ("-", "the action executed (differs from policy_action where the shield overrode it)"),
    "reward": ("-", "the step's reward"),
    "next_state": ("m, m/s", "the 20 indicators after the action"),
    "terminated": ("-", "the episode ended here by a collision or leaving the road"),
    "truncated": ("-", "the episode ended here by its time limit"),
    "collision": ("-", "the ego collided at this step"),
    "override": ("-", "the shield replaced the policy's action"),
    "rule_violation": ("-", "the state violates the time-gap rule"),
    "n_traffic": ("vehicles", "traffic vehicles in the episode"),
    "seed": ("-", "the environment seed of the episode"),
    "ego_y": ("m", "the ego's lateral position"),
    "ego_v": ("m/s", "the ego's speed"),
    "traffic_dx": ("m", "each traffic vehicle's longitudinal offset from the ego (n_traffic values)"),
    "traffic_y": ("m", "each traffic vehicle's lateral position"),
    "traffic_v": ("m/s", "each traffic vehicle's speed"),
    "cost": ("-", "the simulator's per-step cost (1 for a rule violation by default)"),
    "collision_cause": ("-", "none, or the collision's class: " + ", ".join(COLLISION_CAUSES[1:])),
    "ego_responsible": ("-", "the ego was responsible for the collision by RSS (null: unknown)"),
    "collision_vehicle": ("-", "index into traffic_* of the vehicle hit, -1 without a collision"),
    "oracle_p_within": ("probability", "the simulator oracle's P(rule violation within k steps)"),
    "oracle_p_step": ("probability", "P(violation at step t+j), j = 1..k"),
    "oracle_mean_future": ("m, m/s", "the mean future state E[s_{t+j}], row-major over (j, feature)"),
    "cf_risk": ("probability", "each candidate action's P(violation or collision within k) from the "
                               "oracle (NaN: step not labelled)"),
    "cf_allowed": ("-", "each candidate action passes the handcrafted shield in state"),
    "policy_prob": ("probability", "the behaviour policy's probability of policy_action in state"),
}
"""(unit, meaning) of every column, for dataset cards and Croissant metadata."""
