"""Turn recorded episodes into the column arrays of a rollout file, and summarise them."""

from __future__ import annotations

from typing import Any

import numpy as np

from safelane.core.definitions import FEATURE_NAMES, N_ACTIONS, STATE_DIM, collision_cause_names
from safelane.core.episode import EpisodeData, episode_starts

from .schema import COUNTERFACTUAL_COLUMNS, ORACLE_COLUMNS


def episodes_to_columns(episodes: list[EpisodeData], first_episode_id: int
                        ) -> tuple[dict[str, Any], list[int]]:
    """Column arrays (ragged columns as ``(values, offsets)``) and the episode start rows + end."""
    lengths = [len(e.reward) for e in episodes]
    bounds = np.concatenate([[0], np.cumsum(lengths)]).astype(int).tolist()
    cat = lambda name: np.concatenate([getattr(e, name) for e in episodes])  # noqa: E731
    columns: dict[str, Any] = {
        "episode_id": np.repeat(np.arange(first_episode_id, first_episode_id + len(episodes)), lengths),
        "step": np.concatenate([np.arange(n) for n in lengths]),
        "seed": np.repeat([e.seed for e in episodes], lengths),
        "n_traffic": np.repeat([e.n_traffic for e in episodes], lengths),
    }
    for name in ("state", "next_state", "policy_action", "action", "reward", "terminated", "truncated",
                 "collision", "override", "rule_violation", "ego_y", "ego_v", "cost", "ego_responsible",
                 "collision_vehicle"):
        columns[name] = cat(name)
    columns["collision_cause"] = collision_cause_names(cat("collision_cause")) if episodes \
        else np.zeros(0, object)
    if episodes and episodes[0].oracle_p_within is not None:
        for name in ORACLE_COLUMNS:
            columns[name] = cat(name).astype(np.float32).reshape(sum(lengths), -1)
        columns[ORACLE_COLUMNS[0]] = columns[ORACLE_COLUMNS[0]][:, 0]
    if episodes and episodes[0].cf_risk is not None:
        columns["cf_risk"] = cat("cf_risk").astype(np.float32).reshape(sum(lengths), N_ACTIONS)
        columns["cf_allowed"] = cat("cf_allowed").astype(bool).reshape(sum(lengths), N_ACTIONS)
    if episodes and episodes[0].policy_prob is not None:
        columns["policy_prob"] = cat("policy_prob").astype(np.float32)
    # every row of an episode has its n_traffic vehicles, so each episode is one (T, n) block
    sizes = np.repeat([e.n_traffic for e in episodes], lengths)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    for name in ("traffic_dx", "traffic_y", "traffic_v"):
        blocks = [getattr(e, name).astype(np.float32).ravel() for e in episodes]
        columns[name] = (np.concatenate(blocks) if blocks else np.zeros(0, np.float32), offsets)
    return columns, bounds


def statistics(columns: dict[str, Any]) -> dict[str, Any]:
    """Per-feature mean/std/min/max of ``state`` and reward, action counts and episode outcomes."""
    state = np.asarray(columns["state"], dtype=np.float64)
    stats: dict[str, Any] = {"features": {}}
    for k, name in enumerate(FEATURE_NAMES):
        x = state[:, k]
        stats["features"][name] = {"mean": float(x.mean()), "std": float(x.std()),
                                   "min": float(x.min()), "max": float(x.max())}
    reward = np.asarray(columns["reward"], dtype=np.float64)
    stats["reward"] = {"mean": float(reward.mean()), "std": float(reward.std()),
                       "min": float(reward.min()), "max": float(reward.max())}
    stats["action_counts"] = np.bincount(np.asarray(columns["action"], int), minlength=N_ACTIONS).tolist()
    stats["overrides"] = int(np.sum(columns["override"]))
    stats["collisions"] = int(np.sum(columns["collision"]))
    if "collision_cause" in columns:
        collided = np.asarray(columns["collision"], dtype=bool)
        causes, counts = np.unique(np.asarray(columns["collision_cause"], dtype=object)[collided].astype(str),
                                   return_counts=True)
        stats["collision_causes"] = {str(c): int(n) for c, n in zip(causes, counts, strict=True)}
        responsible = np.asarray(columns["ego_responsible"], dtype=object)[collided]
        stats["responsible_collisions"] = int(sum(v is True or v is np.True_ for v in responsible))
    stats["truncations"] = int(np.sum(columns["truncated"]))
    return stats


def table_statistics(table) -> dict[str, Any]:
    """:func:`statistics` of an Arrow table of the rollout schema (one data file)."""
    columns: dict[str, Any] = {}
    for name in ("reward", "action", "override", "collision", "truncated"):
        columns[name] = table.column(name).to_numpy(zero_copy_only=False)
    columns["state"] = table.column("state").combine_chunks().flatten().to_numpy(zero_copy_only=False) \
        .reshape(-1, STATE_DIM)
    columns["collision_cause"] = np.asarray(table.column("collision_cause").to_pylist(), dtype=object)
    columns["ego_responsible"] = np.asarray(table.column("ego_responsible").to_pylist(), dtype=object)
    return statistics(columns)


def merge_statistics(parts: list[tuple[int, dict[str, Any]]]) -> dict[str, Any]:
    """The :func:`statistics` of rows made of several parts, from ``(rows, statistics)`` of each.

    Means are weighted by rows, standard deviations pooled (``E[x^2] - E[x]^2``), counts summed; equal
    to the statistics of the concatenated rows up to floating-point rounding.
    """
    parts = [(n, s) for n, s in parts if n > 0]
    if len(parts) == 1:
        return parts[0][1]
    rows = sum(n for n, _ in parts)

    def moments(get) -> dict[str, float]:
        mean = sum(n * get(s)["mean"] for n, s in parts) / rows
        square = sum(n * (get(s)["std"] ** 2 + get(s)["mean"] ** 2) for n, s in parts) / rows
        return {"mean": mean, "std": float(np.sqrt(max(square - mean ** 2, 0.0))),
                "min": min(get(s)["min"] for _, s in parts), "max": max(get(s)["max"] for _, s in parts)}

    out: dict[str, Any] = {"features": {name: moments(lambda s, name=name: s["features"][name])
                                        for name in FEATURE_NAMES},
                           "reward": moments(lambda s: s["reward"])}
    out["action_counts"] = np.sum([s["action_counts"] for _, s in parts], axis=0).astype(int).tolist()
    for key in ("overrides", "collisions", "truncations", "responsible_collisions"):
        out[key] = int(sum(s.get(key, 0) for _, s in parts))
    causes: dict[str, int] = {}
    for _, s in parts:
        for cause, n in s.get("collision_causes", {}).items():
            causes[cause] = causes.get(cause, 0) + int(n)
    out["collision_causes"] = dict(sorted(causes.items()))
    return out


def frame_to_columns(frame) -> tuple[dict[str, Any], list[int]]:
    """Column arrays and episode bounds of a transitions DataFrame (as read or imported)."""
    columns: dict[str, Any] = {}
    for name in frame.columns:
        if name in ("state", "next_state"):
            columns[name] = np.stack(frame[name].to_numpy()) if len(frame) else np.zeros((0, STATE_DIM))
        elif name in ORACLE_COLUMNS[1:] + COUNTERFACTUAL_COLUMNS:
            dtype = bool if name == "cf_allowed" else np.float32
            columns[name] = np.stack([np.asarray(v, dtype) for v in frame[name]]) if len(frame) \
                else np.zeros((0, N_ACTIONS if name in COUNTERFACTUAL_COLUMNS else 1), dtype)
        elif name.startswith("traffic_"):
            rows = [np.asarray(v, dtype=np.float32) for v in frame[name]]
            offsets = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int64)
            values = np.concatenate(rows) if rows and offsets[-1] else np.zeros(0, np.float32)
            columns[name] = (values, offsets)
        else:
            columns[name] = frame[name].to_numpy()
    episode = columns["episode_id"]
    return columns, [*episode_starts(episode).tolist(), len(episode)]
