"""Collect: roll a policy out in shards and publish the rollouts as a new immutable dataset version."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from functools import partial
from pathlib import Path

import numpy as np

from safelane.core.episode import EpisodeData
from safelane.core.errors import ConfigError
from safelane.core.failpoints import crash_point
from safelane.core.progress import progress_bar
from safelane.core.provenance import code_version
from safelane.datasets.errors import StoreError
from safelane.datasets.ids import parse_id
from safelane.datasets.rollouts import episodes_to_columns, merge_statistics, statistics
from safelane.datasets.schema import without_seed
from safelane.datasets.store import DatasetStore, FileEntry
from safelane.rl.agent.oracle import Oracle
from safelane.rl.agent.rollout import CounterfactualLabeller, record_episodes
from safelane.rl.agent.safety import HandcraftedSafety
from safelane.training.runtime.agent_runs import CHECKPOINT_STEM, NamedPolicy, load_agents, random_policy
from safelane.training.runtime.backend import Shard, ShardProgress, map_shards, plan_shards
from safelane.training.runtime.checkpoint import checkpoint_sha256
from safelane.training.runtime.configs import (
    COLLECT_POLICIES,
    INLINE,
    BackendConfig,
    CollectConfig,
    counterfactual_samples,
)
from safelane.training.runtime.user_code import named_policy


def collect(cfg: CollectConfig, store: DatasetStore, command: str = "", progress: bool = True,
            backend: BackendConfig = INLINE) -> str:
    """Record the episodes shard by shard and publish them; returns the new version id.

    The parent (a bare name means its latest version) is resolved once, at the start: the new
    version's episode ids, statistics and parent link all refer to that exact version, whatever is
    published meanwhile. Each shard (:func:`~safelane.training.runtime.backend.plan_shards`) is written as
    one data file as soon as it is recorded, inline or by a Ray worker; the manifest naming them all
    is written last, by this process, so the version's bytes do not depend on the backend.
    """
    if cfg.publish_key is not None:
        done = store.find_published(cfg.dataset, cfg.publish_key)
        if done is not None:
            return done
    parent_id, parent_manifest = None, None
    if cfg.parent is not None:
        if parse_id(cfg.parent).name != cfg.dataset:
            raise StoreError(f"parent {cfg.parent} is not a version of {cfg.dataset}")
        parent_id = store.resolve(cfg.parent)
        parent_manifest = store.manifest(parent_id)
        _check_oracle_matches(cfg, parent_id, parent_manifest.provenance.get("oracle"))
        _check_groups_match(cfg, parent_id, parent_manifest.provenance)
    chosen = (random_policy(), None) if cfg.policy == "random" else named_policy(cfg.policy)
    if chosen is None:  # the agent of a train-agent run
        named, code_sha = load_agents(Path(cfg.agent))[0], None
        checkpoint_sha = checkpoint_sha256(Path(cfg.agent), CHECKPOINT_STEM)
    else:  # the rule, or a user's policy (with its source's sha256)
        (named, code_sha), checkpoint_sha = chosen, None
    if parent_id is None and not cfg.new_lineage:
        _check_same_policy(store, cfg.dataset, named.name, checkpoint_sha, code_sha)
    first_id = parent_manifest.episodes if parent_manifest is not None else 0
    parts = _record_shards(cfg, named, store, first_id, backend, progress)
    crash_point("collect:recorded")
    provenance = {
        "command": command, "config": asdict(cfg), "policy": named.name, "seed": cfg.seed,
        "policy_checkpoint_sha256": checkpoint_sha, "highway": named.highway.to_dict(),
        "code_version": code_version(),
    }
    if cfg.policy not in COLLECT_POLICIES:
        provenance["policy_code_sha256"] = code_sha  # a user's policy: its module's source
    if cfg.oracle_samples:
        provenance["oracle"] = cfg.oracle_provenance()
    for key, recorded in (("counterfactual", cfg.counterfactual_provenance()),
                          ("propensity", cfg.propensity_provenance())):
        if recorded is not None:
            provenance[key] = recorded
    if cfg.publish_key is not None:
        provenance["publish_key"] = cfg.publish_key
    created = datetime.now(UTC).isoformat(timespec="seconds")
    parents = [str(parent_id)] if parent_id is not None else []
    # statistics describe the whole version, inherited rows included: merged from each part's, so no
    # shard's rows are held until the manifest (memory bounded by a shard, whatever the episodes)
    merged = [(parent_manifest.rows, parent_manifest.statistics)] if parent_manifest is not None else []
    merged += [(part.entry.rows, part.statistics) for part in parts]
    return store.publish(cfg.dataset, [part.entry for part in parts], parents, merge_statistics(merged),
                         provenance, created)


STATS_COLUMNS = ("state", "reward", "action", "override", "collision", "truncated", "collision_cause",
                 "ego_responsible")
"""The columns a version's statistics are computed from."""


@dataclass(frozen=True)
class ShardPart:
    """What recording one shard returns to the publisher."""

    entry: FileEntry
    """Its data file, already in the store."""
    statistics: dict
    """The statistics of its rows (merged into the version's by the publisher)."""


@dataclass(frozen=True)
class _Recorder:
    """A worker's state for recording shards (built once per worker)."""

    cfg: CollectConfig
    named: NamedPolicy
    store: DatasetStore
    first_id: int
    shield: HandcraftedSafety | None
    oracle: Oracle | None
    labeller: CounterfactualLabeller | None
    on_episode: Callable[[EpisodeData], None] | None


def shard_recorder(location: str, named: NamedPolicy, cfg: CollectConfig, first_id: int,
                   on_episode: Callable[[EpisodeData], None] | None = None) -> _Recorder:
    """The state a worker records shards with; opens the store at ``location`` itself."""
    shield = HandcraftedSafety(named.highway, penalty=0.0) if named.shielded else None
    oracle = None if cfg.oracle_samples == 0 else Oracle(
        named.policy, cfg.oracle_samples, cfg.oracle_horizon, cfg.seed, shield, cfg.exploration)
    labeller = None
    if cfg.counterfactual is not None:
        rule = HandcraftedSafety(named.highway, penalty=0.0)
        oracle_copies = Oracle(named.policy, counterfactual_samples(cfg.counterfactual), cfg.oracle_horizon,
                               cfg.seed, rule)
        labeller = CounterfactualLabeller(oracle_copies, rule, cfg.counterfactual_every)
    return _Recorder(cfg, named, DatasetStore(location), first_id, shield, oracle, labeller, on_episode)


def record_shard(rec: _Recorder, shard: Shard) -> ShardPart:
    """Record one shard's episodes and write them as one data file."""
    cfg = rec.cfg
    episodes = record_episodes(rec.named.policy, shard.episodes, rec.named.highway, cfg.num_envs,
                               shard.seed, shield=rec.shield, epsilon=cfg.exploration,
                               on_episode=rec.on_episode, oracle=rec.oracle, counterfactual=rec.labeller,
                               propensity=cfg.propensity)
    crash_point("collect:shard")
    columns, bounds = episodes_to_columns(episodes, rec.first_id + shard.first_episode)
    entry = rec.store.write_file(cfg.dataset, columns, bounds)
    return ShardPart(entry, statistics({n: np.asarray(columns[n]) for n in STATS_COLUMNS}))


def _record_shards(cfg: CollectConfig, named: NamedPolicy, store: DatasetStore, first_id: int,
                   backend: BackendConfig, progress: bool) -> list[ShardPart]:
    """Every shard's part, in shard order, with a progress bar of episodes and transitions/s."""
    shards = plan_shards(cfg.episodes, cfg.episodes_per_shard, cfg.num_envs, cfg.seed)
    with progress_bar(cfg.episodes, f"collect {cfg.dataset}", "ep", disable=not progress,
                      leave=False) as bar:
        start, transitions = time.perf_counter(), 0

        def advance(episodes: int, steps: int) -> None:
            nonlocal transitions
            transitions += steps
            bar.update(episodes)
            rate = transitions / max(time.perf_counter() - start, 1e-9)
            bar.set_postfix(transitions_s=f"{rate:,.0f}", refresh=False)

        hooks = ShardProgress(on_episode=lambda e: advance(1, len(e.reward)),
                              on_shard=lambda shard, part: advance(shard.episodes, part.entry.rows))
        setup = partial(shard_recorder, store.location, named, cfg, first_id)
        return map_shards(backend, setup, record_shard, shards, forward_env=FORWARDED_ENV, progress=hooks)


FORWARDED_ENV = ("AWS_ENDPOINT_URL", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN",
                 "AWS_REGION", "AWS_DEFAULT_REGION", "AWS_PROFILE", "SAFELANE_CRASH_AT",
                 "SAFELANE_CRASH_ONCE")
"""Environment variables a Ray worker gets from the command that started it (if set there): where
the store is and how to sign in to it, and the fault suite's crash points."""


def _check_same_policy(store: DatasetStore, dataset: str, policy: str, checkpoint_sha: str | None,
                       code_sha: str | None = None) -> None:
    """Refuse a parentless version of another policy than the dataset's latest (see ``new_lineage``).

    The same policy is the same name and the same checkpoint (an agent) or source (a user's policy).
    """
    versions = store.versions(dataset)
    if not versions:
        return
    latest = f"{dataset}@v{versions[-1]}"
    recorded = store.manifest(latest).provenance
    theirs = (recorded.get("policy"), recorded.get("policy_checkpoint_sha256"),
              recorded.get("policy_code_sha256"))
    if theirs != (policy, checkpoint_sha, code_sha):
        other = "checkpoint" if checkpoint_sha is not None else "source"
        which = policy if theirs[0] != policy else f"{policy} of another {other}"
        raise ConfigError(f"{latest}, the latest version of {dataset}, holds rollouts of {theirs[0]}, "
                          f"these would be of {which}: pass --parent {latest} to extend it, "
                          "--new-lineage for an unrelated version, or another --dataset name")


def _check_oracle_matches(cfg: CollectConfig, parent: object, recorded: object) -> None:
    """A child version has the oracle columns of its parent: both or neither, of one horizon."""
    ours = cfg.oracle_provenance()
    if (ours is None) != (recorded is None):
        has = "has" if recorded is not None else "has no"
        raise ConfigError(f"parent {parent} {has} oracle columns; collect its child "
                          f"{'with' if recorded is not None else 'without'} --oracle-samples")
    if ours is not None and isinstance(recorded, dict) and recorded.get("horizon") != ours["horizon"]:
        raise ConfigError(f"parent {parent} has oracle horizon {recorded.get('horizon')}, not "
                          f"{ours['horizon']}")


def _check_groups_match(cfg: CollectConfig, parent: object, recorded: dict) -> None:
    """A child version records the counterfactual and propensity columns its parent does, alike."""
    for key, ours, flag in (("counterfactual", cfg.counterfactual_provenance(), "--counterfactual"),
                            ("propensity", cfg.propensity_provenance(), "--propensity")):
        theirs = recorded.get(key)
        if (ours is None) != (theirs is None):
            raise ConfigError(f"parent {parent} {'has' if theirs is not None else 'has no'} {key} columns; "
                              f"collect its child {'with' if theirs is not None else 'without'} {flag}")
        if ours is not None and without_seed(ours) != without_seed(theirs):
            raise ConfigError(f"parent {parent} records {key} {theirs}, this collect would record {ours}")
