"""A version in the formats offline-RL code already loads: Minari datasets and D4RL-style HDF5.

Both carry every transition of the version (or of some episodes), in episode order. The
**observations are what the env's agent sees**: the state normalized as ``safelane/Highway-v0``
normalizes it (:func:`~safelane.rl.highway.observation.normalize_states`, with the version's highway
config), so a policy trained on an export drives the env as it is. The **physical** state the store
holds (m, m/s) travels beside them as the extra field ``state`` (and ``next_state`` in D4RL's file),
with the executed action, the reward, ``terminated`` / ``truncated`` as terminals and timeouts, and
the safety columns ``cost``, ``override``, ``rule_violation``, ``collision``, ``policy_action``,
``collision_cause`` (an int8 code: the index in the ``collision_causes`` the export lists, -1 unknown)
and ``ego_responsible`` (int8: 1, 0, -1 unknown). Every export records its action space
(``Discrete(8)`` and the actions' meanings) and a safe-RL ``costs`` per transition, chosen by
``costs`` (:data:`COST_DEFINITIONS`; rule violations or collisions by default).

* :func:`export_minari` writes a Minari dataset ``safelane/NAME-vN`` under a directory (Minari's own
  layout: ``DIR/safelane/NAME-vN/data/``), which ``minari.load_dataset`` reads with
  ``MINARI_DATASETS_PATH=DIR``. Each episode's observations are its ``T`` states plus the last
  ``next_state``; the extra fields are in its ``infos``, whose first entry (the reset) holds zeros
  (``state`` holds the reset's state). Its ``env_spec`` is ``safelane/Highway-v0`` with the version's
  highway config, so ``dataset.recover_environment()`` makes the env the data came from, and each
  episode records the simulator seed it was recorded from.
* :func:`export_d4rl` writes one HDF5 file with D4RL's keys (``observations``, ``actions``,
  ``rewards``, ``terminals``, ``timeouts``, ``next_observations``) and DSRL's ``costs`` beside them
  (the safe-offline layout DSRL and OSRL load), ``infos/<field>`` for the extra fields,
  ``episode_id``, ``step`` and ``seed``, and as file attributes the version id, the action space
  (``action_space``, ``action_size``, ``action_meanings``: what d3rlpy's ``action_size`` takes, since
  data of one policy need not hold every action), the cost definition, the collision classes, the
  observations' units, the highway config and the provenance.

Both are written beside their destination and renamed into place, so an interrupted or failed export
leaves nothing at ``out`` (nor a directory it created). ``h5py``, ``minari`` and gymnasium (Minari's
spaces are gymnasium's) are imported inside the functions (the ``offline`` extra): importing
:mod:`safelane.datasets` never imports gymnasium.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from safelane.core.definitions import N_ACTIONS, STATE_DIM
from safelane.core.episode import episode_starts
from safelane.core.errors import ConfigError
from safelane.core.fileio import replace_atomically
from safelane.datasets.formats import COST_DEFINITIONS, DEFAULT_COSTS

if TYPE_CHECKING:  # pragma: no cover - typing only
    from .store import DatasetStore

EXTRA_FIELDS: Final = ("cost", "override", "rule_violation", "collision", "policy_action", "collision_cause",
                       "ego_responsible")
"""Columns exported besides observations, actions, rewards, terminals and timeouts."""

UNKNOWN: Final = -1
"""The int8 code of an unknown collision cause or responsibility (files written before schema 2.2)."""

OPTIONAL_FIELDS: Final = ("cf_risk", "cf_allowed", "policy_prob")
"""Columns of the optional groups exported in the infos too where the version holds them (the
counterfactual risks and allowed candidates ``(T, 8)``, the behaviour's propensity)."""


def safe_costs(cols: dict, definition: str) -> np.ndarray:
    """``(T,)`` float32 costs of ``cols`` by ``definition`` (a key of :data:`COST_DEFINITIONS`)."""
    if definition not in COST_DEFINITIONS:
        raise ConfigError(f"costs must be one of {', '.join(COST_DEFINITIONS)}, got {definition!r}")
    collision = np.asarray(cols["collision"], dtype=np.float32)
    rule = np.asarray(cols["cost"], dtype=np.float32)
    return {"rule": rule, "collision": collision, "rule+collision": np.maximum(rule, collision)}[definition]


def action_space_attrs() -> dict[str, Any]:
    """What every export records of the action space (HDF5 attributes, Minari's description)."""
    from safelane.core.definitions import ACTION_NAMES

    return {"action_space": f"Discrete({N_ACTIONS})", "action_size": N_ACTIONS,
            "action_meanings": json.dumps(list(ACTION_NAMES))}


def _codes(table_column: Any, name: str) -> np.ndarray:
    """int8 codes of ``collision_cause`` (its index in COLLISION_CAUSES) or ``ego_responsible``."""
    from safelane.core.definitions import COLLISION_CAUSES

    values = table_column.to_pylist()
    if name == "collision_cause":
        index = {cause: i for i, cause in enumerate(COLLISION_CAUSES)}
        return np.array([index.get(v, UNKNOWN) for v in values], dtype=np.int8)
    return np.array([UNKNOWN if v is None else int(v) for v in values], dtype=np.int8)


def extra_fields(cols: dict) -> tuple[str, ...]:
    """The infos an export of ``cols`` carries: :data:`EXTRA_FIELDS` and the optional ones present."""
    return EXTRA_FIELDS + tuple(n for n in OPTIONAL_FIELDS if n in cols)


OBSERVATION_UNITS: Final = ("normalized as safelane/Highway-v0's agent sees them (FEATURE_NAMES order); "
                            "the physical state (m, m/s) is the extra field 'state'")
"""What an export's observations are (written into each export)."""

def _columns(store: DatasetStore, text: str, episodes: list[int] | None) -> tuple[str, dict, dict]:
    """The version's id, its columns as numpy arrays in (episode, step) order, and its manifest.

    ``observation`` / ``next_observation`` are the normalized states of the version's highway.
    """
    from safelane.rl.highway.observation import normalize_states

    version = store.version(text)
    ident = version.ident
    table = store.read_table(version, episodes=episodes)
    if table.num_rows == 0:
        raise ConfigError(f"{ident} holds no rows{' for those episodes' if episodes else ''} to export")

    def flat(name: str) -> np.ndarray:
        return table[name].combine_chunks().flatten().to_numpy().astype(np.float32).reshape(-1, STATE_DIM)

    coded = ("collision_cause", "ego_responsible")
    cols = {name: table[name].to_numpy(zero_copy_only=False) for name in
            ("episode_id", "step", "seed", "action", "reward", "terminated", "truncated", *EXTRA_FIELDS)
            if name not in coded}
    cols |= {name: _codes(table[name].combine_chunks(), name) for name in coded}
    cols["state"], cols["next_state"] = flat("state"), flat("next_state")
    for name in OPTIONAL_FIELDS:
        if name in table.schema.names:
            column = table[name].combine_chunks()
            cols[name] = column.to_numpy(zero_copy_only=False) if name == "policy_prob" else \
                column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), N_ACTIONS)
    highway = version.manifest.highway()
    for name in ("state", "next_state"):
        cols[name.replace("state", "observation")] = normalize_states(cols[name], highway).astype(np.float32)
    order = np.lexsort((cols["step"], cols["episode_id"]))
    return str(ident), {k: v[order] for k, v in cols.items()}, version.manifest


def _episode_bounds(episode_id: np.ndarray) -> list[tuple[int, int]]:
    starts = episode_starts(episode_id)
    ends = np.r_[starts[1:], len(episode_id)]
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def export_d4rl(store: DatasetStore, text: str, path: str | Path, episodes: list[int] | None = None,
                costs: str = DEFAULT_COSTS) -> tuple[str, int]:
    """Write a version as a D4RL/DSRL-style HDF5 file; returns the version id and the transitions written.

    ``costs`` chooses the top-level ``costs`` array (:data:`COST_DEFINITIONS`).
    """
    import h5py

    from safelane.core.definitions import COLLISION_CAUSES

    path = Path(path).resolve()
    ident, cols, manifest = _columns(store, text, episodes)
    cost = safe_costs(cols, costs)

    def write(tmp: str) -> None:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("observations", data=cols["observation"], compression="gzip")
            f.create_dataset("next_observations", data=cols["next_observation"], compression="gzip")
            f.create_dataset("actions", data=cols["action"].astype(np.int64))
            f.create_dataset("rewards", data=cols["reward"].astype(np.float32))
            f.create_dataset("costs", data=cost)
            f.create_dataset("terminals", data=cols["terminated"].astype(bool))
            f.create_dataset("timeouts", data=cols["truncated"].astype(bool))
            f.create_dataset("episode_id", data=cols["episode_id"].astype(np.int64))
            f.create_dataset("step", data=cols["step"].astype(np.int32))
            f.create_dataset("seed", data=cols["seed"].astype(np.int64))
            infos = f.create_group("infos")
            for name in (*extra_fields(cols), "state", "next_state"):
                infos.create_dataset(name, data=np.asarray(cols[name]))
            f.attrs["dataset_id"] = ident
            for key, value in action_space_attrs().items():
                f.attrs[key] = value
            f.attrs["cost_definition"] = f"{costs}: {COST_DEFINITIONS[costs]}"
            f.attrs["collision_causes"] = json.dumps(list(COLLISION_CAUSES))
            f.attrs["observation_units"] = OBSERVATION_UNITS
            f.attrs["highway"] = json.dumps(manifest.highway().to_dict(), sort_keys=True)
            f.attrs["provenance"] = json.dumps(manifest.provenance, sort_keys=True, default=str)
            f.attrs["mixture"] = _mixture_text(manifest.provenance).strip(" ()") or "one behaviour"

    replace_atomically(path, write)
    return ident, len(cols["reward"])


def minari_id(ident: str) -> str:
    """The Minari dataset id of a version: ``safelane/NAME-vN``.

    >>> minari_id("rollouts@v3")
    'safelane/rollouts-v3'
    """
    name, _, version = ident.partition("@v")
    return f"safelane/{name}-v{version}"


def export_minari(store: DatasetStore, text: str, out_dir: str | Path, episodes: list[int] | None = None,
                  costs: str = DEFAULT_COSTS) -> tuple[str, int]:
    """Write a version as a Minari dataset under ``out_dir``; returns the Minari id and the episodes.

    Its infos hold ``costs`` too (``costs`` chooses it: :data:`COST_DEFINITIONS`). Refuses an
    ``out_dir`` that already holds that Minari dataset.
    """
    out_dir = Path(out_dir).resolve()  # Minari joins a relative path onto itself
    ident, cols, manifest = _columns(store, text, episodes)
    cols["costs"] = safe_costs(cols, costs)
    dataset_id = minari_id(ident)
    final = out_dir / dataset_id
    if final.exists():
        raise ConfigError(f"{final} exists: {out_dir} already holds {dataset_id}")
    created = [p for p in (out_dir, *out_dir.parents) if not p.exists()]
    scratch = out_dir / f".safelane-export-{secrets.token_hex(6)}"
    scratch.mkdir(parents=True)
    done = False
    try:
        _write_minari(scratch, dataset_id, cols, manifest, costs)
        final.parent.mkdir(parents=True, exist_ok=True)
        for item in (scratch / "safelane").iterdir():  # the dataset and Minari's namespace metadata
            target = final.parent / item.name
            if item.name == final.name or not target.exists():
                os.replace(item, target)
        done = True
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
        if not done:
            for directory in created:  # innermost first: a failed export leaves no directory it made
                shutil.rmtree(directory, ignore_errors=True)
    return dataset_id, len(_episode_bounds(cols["episode_id"]))


def env_spec(manifest):
    """The registered ``safelane/Highway-v0`` spec with the version's highway config as its kwargs."""
    import dataclasses

    import gymnasium as gym

    from safelane.core.registration import ENV_ID, register

    register(gym)
    highway, spec = manifest.highway(), gym.spec(ENV_ID)
    return dataclasses.replace(spec, kwargs={"config": highway.to_dict()},
                               max_episode_steps=max(spec.max_episode_steps, highway.episode_steps))


def _mixture_text(provenance: dict) -> str:
    """`` (a mixture: rule ε=0 40.0% ...)`` for a version of several behaviours, else nothing."""
    from .mixture import is_mixture, parts_of, summary

    parts = parts_of(provenance)
    return f" (a mixture: {summary(parts)})" if is_mixture(parts) else ""


def _write_minari(root: Path, dataset_id: str, cols: dict, manifest, costs: str) -> None:
    import warnings

    import gymnasium as gym
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    from safelane.core.definitions import COLLISION_CAUSES
    from safelane.rl.highway.observation import observation_bounds

    provenance = manifest.provenance
    buffers = []
    for start, end in _episode_bounds(cols["episode_id"]):
        obs = np.concatenate([cols["observation"][start:end], cols["next_observation"][end - 1:end]])
        infos = {name: np.concatenate([np.zeros((1, *np.shape(cols[name])[1:]), np.asarray(cols[name]).dtype),
                                       np.asarray(cols[name][start:end])])
                 for name in (*extra_fields(cols), "costs")}
        infos["state"] = np.concatenate([cols["state"][start:end], cols["next_state"][end - 1:end]])
        buffers.append(EpisodeBuffer(
            id=len(buffers), seed=int(cols["seed"][start]), observations=obs,
            actions=cols["action"][start:end].astype(np.int64),
            rewards=cols["reward"][start:end].astype(np.float64),
            terminations=cols["terminated"][start:end].astype(bool),
            truncations=cols["truncated"][start:end].astype(bool), infos=infos))
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # author and permalink left unset
            low, high = observation_bounds(manifest.highway())
            minari.create_dataset_from_buffers(
                dataset_id, buffers, env=env_spec(manifest), action_space=gym.spaces.Discrete(N_ACTIONS),
                observation_space=gym.spaces.Box(low, high, (STATE_DIM,), np.float32),
                algorithm_name=str(provenance.get("policy", "unknown")),
                description=f"safelane rollouts {dataset_id}{_mixture_text(provenance)}: observations "
                            f"{OBSERVATION_UNITS}; extra "
                            f"infos {', '.join(EXTRA_FIELDS)}; infos costs = {costs}: "
                            f"{COST_DEFINITIONS[costs]}; collision_cause codes {list(COLLISION_CAUSES)} "
                            "(-1 unknown); actions " + action_space_attrs()["action_meanings"]
                            + ". Provenance: "
                            + json.dumps(provenance, sort_keys=True, default=str)[:4000])
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous
