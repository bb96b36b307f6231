"""TensorBoard logs of ``train-agent`` (and so of ``iterate``): the rows of metrics.csv and evals.csv.

One event directory per agent, ``RUN_DIR/tensorboard/VARIANT-seedK`` (TensorBoard shows each as a run),
with the episode number as the step: every numeric column of metrics.csv per episode (``train/return``,
``train/collision``, ``train/length``, ``train/epsilon``, ``train/loss``, ``train/cost``,
``train/overrides_<module>``, ``train/violations_<module>``, ``train/env_steps`` and, for a Lagrangian
run, ``train/lagrange_multiplier``), and every numeric column of evals.csv per greedy evaluation
(``eval/return``, ``eval/collision_rate``, ``eval/speed_mps``, ``eval/overrides_per_episode``). A
loss that is not defined yet (before learning starts) is left out. Events are written when a
checkpoint is saved, just before it; a resumed run opens its writers with ``purge_step`` at the
checkpoint's episodes, so events written after that checkpoint by the interrupted process are hidden
and every episode shows once. CSV files are always written.

    tensorboard --logdir RUN_DIR/tensorboard
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import Any, Final

from safelane.core.errors import ConfigError

BOARD_DIR: Final = "tensorboard"
"""The run's TensorBoard event directories (``--logger tensorboard``)."""

TRAIN_TAGS: Final = {"total_reward": "train/return", "collision": "train/collision",
                     "length": "train/length", "epsilon": "train/epsilon", "mean_loss": "train/loss",
                     "cost": "train/cost"}
"""metrics.csv columns with a shorter tag (any other numeric column is ``train/<column>``)."""

EVAL_TAGS: Final = {"mean_return": "eval/return", "collision_rate": "eval/collision_rate",
                    "mean_speed_mps": "eval/speed_mps",
                    "overrides_per_episode": "eval/overrides_per_episode"}
"""evals.csv columns with a shorter tag (any other numeric column is ``eval/<column>``)."""
ROW_KEYS: Final = frozenset({"agent", "seed", "variant", "episode"})
"""Columns that say whose row it is (not logged)."""


def require_tensorboard() -> None:
    """Refuse in one line when the ``tensorboard`` package is not installed."""
    if importlib.util.find_spec("tensorboard") is None:
        raise ConfigError("logger 'tensorboard' needs the tensorboard package: "
                          "pip install 'safelane[tensorboard]'")


class AgentBoards:
    """One TensorBoard writer per agent of a train-agent run."""

    def __init__(self, run_dir: Path, names: list[str], resumed_episodes: list[int]) -> None:
        require_tensorboard()
        from torch.utils.tensorboard import SummaryWriter

        self.writers = [SummaryWriter(str(Path(run_dir) / BOARD_DIR / name.replace("/", "-")),
                                      purge_step=(done + 1) if done else None, flush_secs=3600)
                        for name, done in zip(names, resumed_episodes, strict=True)]

    def write(self, episodes: list[dict[str, Any]], evals: list[dict[str, Any]]) -> None:
        """Add the rows' scalars and flush."""
        for rows, tags, prefix in ((episodes, TRAIN_TAGS, "train"), (evals, EVAL_TAGS, "eval")):
            for row in rows:
                writer = self.writers[int(row["agent"])]
                for column, value in row.items():
                    if column in ROW_KEYS or isinstance(value, str) or value is None:
                        continue
                    value = float(value)
                    if math.isfinite(value):
                        writer.add_scalar(tags.get(column, f"{prefix}/{column}"), value, int(row["episode"]))
        for writer in self.writers:
            writer.flush()

    def close(self) -> None:
        """Close every writer."""
        for writer in self.writers:
            writer.close()
