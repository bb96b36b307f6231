"""Where rollout work runs: inline in this process, or on Ray actors (``--backend ray``).

Rollouts are cut into fixed shards of episodes (:func:`plan_shards`) whose layout depends only on the
episodes asked for, ``episodes_per_shard``, ``num_envs`` and the seed, never on the worker count; each
shard is one batched simulator of its own seeds and exploration stream. A shard's result therefore
depends only on the shard, and :func:`map_shards` returns the results in shard order whichever worker
ran which shard: a dataset collected with 1, 2 or 64 Ray workers has the bytes of the inline one.

Ray is imported only when the Ray backend runs (``safelane[scale]``).
"""

from __future__ import annotations

import socket
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any, TypeVar

from safelane.core.errors import ConfigError
from safelane.training.runtime.configs import BackendConfig, check_shard_size

T = TypeVar("T")
R = TypeVar("R")

@dataclass(frozen=True)
class Shard:
    """A fixed slice of a rollout's episodes."""

    index: int
    """Position of the shard (its results come at this place)."""
    first_episode: int
    """Episodes of the rollout before this shard."""
    episodes: int
    """Episodes in the shard."""
    seed: int
    """Environment ``b`` of the shard's batch is seeded ``seed + b`` (the rollout's seed plus
    ``index x num_envs``: no two shards share an environment seed)."""


def plan_shards(episodes: int, episodes_per_shard: int, num_envs: int, seed: int) -> list[Shard]:
    """The shards of ``episodes`` episodes: ``episodes_per_shard`` each, the last one the rest.

    >>> [(s.first_episode, s.episodes, s.seed) for s in plan_shards(10, 4, 2, 100)]
    [(0, 4, 100), (4, 4, 102), (8, 2, 104)]
    """
    check_shard_size(episodes_per_shard)
    return [Shard(i, lo, min(episodes_per_shard, episodes - lo), seed + i * num_envs)
            for i, lo in enumerate(range(0, episodes, episodes_per_shard))]


@dataclass(frozen=True)
class ShardProgress:
    """How a sharded run reports progress: per episode inline, per finished shard on Ray workers."""

    on_episode: Callable[[Any], None]
    """Called in this process with each episode as it ends (inline: the worker state's hook)."""
    on_shard: Callable[[Any, Any], None]
    """Called with ``(task, result)`` as each remote shard returns (Ray: no per-episode hook there)."""


def map_shards(backend: BackendConfig, setup: Callable[..., Any], work: Callable[[Any, T], R],
               tasks: Sequence[T], on_result: Callable[[int, R], None] | None = None,
               forward_env: Sequence[str] = (), progress: ShardProgress | None = None) -> list[R]:
    """``[work(setup(), task) for task in tasks]``, inline or on Ray, in task order.

    Args:
        backend: where to run.
        setup: builds a worker's state (the policies, a store handle), once per worker. With
            ``progress`` it takes one argument: the per-episode hook (inline) or None (Ray workers).
        work: runs one task with that state; must not depend on which worker runs it.
        tasks: the tasks (shards).
        on_result: called with ``(task index, result)`` as each shard finishes, on either backend.
        forward_env: names of environment variables the Ray workers get from this process (those set).
        progress: the progress hooks, if any (the one place that knows which backend reports how).
    """
    inline_setup = remote_setup = setup
    per_shard = [on_result] if on_result is not None else []
    if progress is not None:
        inline_setup, remote_setup = partial(setup, progress.on_episode), partial(setup, None)
        if backend.backend == "ray":
            per_shard.append(lambda i, result: progress.on_shard(tasks[i], result))

    def finished(i: int, result: R) -> None:
        for hook in per_shard:
            hook(i, result)

    if backend.backend == "ray":
        if backend.ray_address is not None:
            check_ray_address(backend.ray_address)   # before importing Ray: it would wait minutes
        try:
            from safelane.training.runtime.ray_backend import run_on_ray
        except ImportError as exc:
            if exc.name != "ray":
                raise
            raise ConfigError("--backend ray needs Ray: pip install 'safelane[scale]'") from None
        return run_on_ray(backend, remote_setup, work, tasks, finished if per_shard else None, forward_env)
    state, results = inline_setup(), []
    for i, task in enumerate(tasks):
        results.append(work(state, task))
        finished(i, results[-1])
    return results


def check_ray_address(address: str, timeout_s: float = 5.0) -> None:
    """Refuse a ``HOST:PORT`` Ray address that nothing listens on (Ray itself waits minutes)."""
    if address == "auto":
        return
    target = address.removeprefix("ray://")
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise ConfigError(f"ray address {address!r} is not HOST:PORT, ray://HOST:PORT or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ConfigError(f"cannot reach the Ray cluster at {address} ({exc.strerror or exc})") from None
