"""The rollout schema: one row per transition (docs/datasets.md), described without pyarrow.

Physical units throughout (m, m/s). ``state``/``next_state`` are the 20 affordance indicators of
:data:`safelane.core.definitions.FEATURE_NAMES`; ``policy_action`` is what the policy chose and
``action`` what was executed (they differ where the shield overrode it). ``ego_*`` and ``traffic_*``
are the raw kinematics at the time of ``state`` (traffic lists hold ``n_traffic`` entries).
"""

from __future__ import annotations

from typing import Final

SCHEMA_VERSION: Final = "2.1"
"""Major.minor version of the row schema; readers refuse a newer major version. 2.1 added the
optional oracle columns; a 2.1 file without them is a 2.0 file."""

RENAMED_IN_2: Final = {"obs": "state", "next_obs": "next_state"}
"""Columns schema 1.x named otherwise (``obs`` held the physical state); readers rename them, so
versions written before 2.0 read as they are."""

SCALAR_COLUMNS: Final = (
    ("episode_id", "int64"), ("step", "int32"), ("policy_action", "int8"), ("action", "int8"),
    ("reward", "float32"), ("terminated", "bool"), ("truncated", "bool"), ("collision", "bool"),
    ("override", "bool"), ("rule_violation", "bool"), ("n_traffic", "int16"), ("seed", "int64"),
    ("ego_y", "float32"), ("ego_v", "float32"),
)
"""(name, dtype) of every scalar column."""

VECTOR_COLUMNS: Final = ("state", "next_state")
"""Fixed-size float32 lists of length 20."""

RAGGED_COLUMNS: Final = ("traffic_dx", "traffic_y", "traffic_v")
"""Variable-length float32 lists (n_traffic entries): raw kinematics for replay."""

COLUMN_ORDER: Final = ("episode_id", "step", "state", "policy_action", "action", "reward", "next_state",
                       "terminated", "truncated", "collision", "override", "rule_violation",
                       "n_traffic", "seed", "ego_y", "ego_v", *RAGGED_COLUMNS)
"""Column order of the Parquet files."""


ORACLE_COLUMNS: Final = ("oracle_p_within", "oracle_p_step", "oracle_mean_future")
"""Optional columns (``collect --oracle-samples N``), all or none, after :data:`COLUMN_ORDER`:
``oracle_p_within`` float32, the simulator oracle's ``P(rule violation at any of steps t+1..t+k)``;
``oracle_p_step`` float32[k], ``P(violation at step t+j)``; ``oracle_mean_future`` float32[k * 20],
the mean future state ``E[s_{t+j}]`` row-major over (j, feature). Estimated from the full simulator
state at ``state`` with ``action`` executed first (the predictor sees that action), conditioned on
the episode lasting to ``t + k`` (:mod:`safelane.rl.agent.oracle`); the manifest's provenance records
the samples, the horizon and the seed."""


def major(version: str) -> int:
    """Major number of a ``major.minor`` version string."""
    return int(str(version).split(".")[0])
