"""Ray actors for :func:`safelane.training.runtime.backend.map_shards` (imported only with ``--backend ray``).

Each actor builds its worker state once (the policies, a store handle, a simulator per shard) and then
runs one shard at a time; the driver hands the next shard to whichever actor finishes first and puts
every result at its shard's place. An actor whose process dies is restarted by Ray and the shard it
was running is run again (``max_restarts`` / ``max_task_retries``): a shard writes only
content-addressed files, so a repeat writes the same bytes, and nothing is published until the
driver has every shard.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from functools import partial
from typing import TYPE_CHECKING, Any

import ray
from ray.exceptions import RayActorError, RayError, RayTaskError

from safelane.core.errors import SafelaneError

if TYPE_CHECKING:  # pragma: no cover - typing only (backend imports this module, not the reverse)
    from safelane.training.runtime.configs import BackendConfig

MAX_RESTARTS = 3
"""Times a dead worker is restarted (and its shard retried) before the command fails."""
PINNED_THREADS = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                  "NUMBA_NUM_THREADS": "1"}
"""One thread per worker (BLAS, OpenMP and so torch, numba): Ray gives each actor one CPU."""


class RayBackendError(SafelaneError):
    """The Ray backend could not run a shard (a worker died too often, the runtime failed)."""


class _Worker:
    """Builds one worker's state on its first shard and runs shards with it."""

    def __init__(self, cwd: str) -> None:
        # torch, if a shard needs it, reads its thread count from OMP_NUM_THREADS (PINNED_THREADS):
        # not importing it here saves a worker a second or two of start-up.
        if os.path.isdir(cwd):  # relative paths mean what they mean to the command (shared filesystems)
            os.chdir(cwd)
        self.state: Any = None
        self.built = False

    def run(self, setup: list, work: Callable[[Any, Any], Any], task: Any) -> Any:
        if not self.built:  # also after a restart: a restarted actor starts from __init__
            self.state, self.built = ray.get(setup[0])(), True
        return work(self.state, task)


def run_on_ray(backend: BackendConfig, setup: Callable[[], Any], work: Callable[[Any, Any], Any],
               tasks: Sequence[Any], on_result: Callable[[int, Any], None] | None,
               forward_env: Sequence[str]) -> list[Any]:
    """Run ``work(state, task)`` for every task on ``backend.workers`` actors; results in task order.

    While Ray runs, this process's standard output goes to standard error: Ray prints its own lines
    (a worker that died, a task retried, a worker's prints) to standard output, where scripts read a
    command's result (``collect`` prints the version id there, and only it).
    """
    with _stdout_to_stderr():
        return _run_on_ray(backend, setup, work, tasks, on_result, forward_env)


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """Send file descriptor 1 and ``sys.stdout`` to standard error (Ray's processes inherit it)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _run_on_ray(backend: BackendConfig, setup: Callable[[], Any], work: Callable[[Any, Any], Any],
                tasks: Sequence[Any], on_result: Callable[[int, Any], None] | None,
                forward_env: Sequence[str]) -> list[Any]:
    started = connect(backend)
    env = {**PINNED_THREADS, **{k: os.environ[k] for k in forward_env if k in os.environ}}
    worker = ray.remote(num_cpus=1, max_restarts=MAX_RESTARTS, max_task_retries=MAX_RESTARTS)(_Worker)
    actors: list = []
    try:
        # The setup goes to the object store once; each shard gets its reference inside a list (Ray
        # passes it as it is, and the worker fetches it on its first shard), held here until the end.
        setup_ref = [ray.put(setup)]
        actors += [worker.options(runtime_env={"env_vars": env}).remote(os.getcwd())
                   for _ in range(min(backend.workers, len(tasks)))]
        return _schedule(actors, partial(_call, setup_ref, work), tasks, on_result)
    finally:
        for actor in actors:
            ray.kill(actor)
        if started:
            ray.shutdown()


def _call(setup: list, work: Callable, actor, task: Any):
    """Start ``work`` on ``task`` in ``actor``; its result's reference."""
    return actor.run.remote(setup, work, task)


def _schedule(actors: list, submit_to: Callable, tasks: Sequence[Any],
              on_result: Callable[[int, Any], None] | None) -> list[Any]:
    """Keep every actor busy with the next task (``submit_to(actor, task)``) until all are done."""
    results: list[Any] = [None] * len(tasks)
    waiting = list(range(len(tasks)))[::-1]
    running: dict[Any, tuple[int, Any]] = {}

    def submit(actor) -> None:
        i = waiting.pop()
        running[submit_to(actor, tasks[i])] = (i, actor)

    for actor in actors[:len(waiting)]:
        submit(actor)
    while running:
        (ref,), _ = ray.wait(list(running), num_returns=1)
        i, actor = running.pop(ref)
        results[i] = _get(ref, i)
        if on_result is not None:
            on_result(i, results[i])
        if waiting:
            submit(actor)
    return results


def _get(ref, index: int) -> Any:
    """A task's result; a safelane error raised in the worker is raised here as itself (one line)."""
    try:
        return ray.get(ref)
    except RayTaskError as exc:
        if isinstance(exc.cause, SafelaneError):
            raise exc.cause from None
        raise RayBackendError(f"shard {index} failed in its Ray worker: "
                              f"{type(exc.cause).__name__}: {exc.cause}") from None
    except RayActorError:
        raise RayBackendError(f"shard {index}: its Ray worker died {MAX_RESTARTS + 1} times") from None
    except RayError as exc:
        raise RayBackendError(f"shard {index}: Ray failed ({str(exc).strip().splitlines()[0]})") from None


def connect(backend: BackendConfig) -> bool:
    """Join the configured Ray cluster, or start a local runtime; True if this call started it.

    A runtime already initialised in this process (a test session's, a notebook's) is used as it is.
    The address was checked to answer before (:func:`~safelane.training.runtime.backend.map_shards`).
    """
    address = backend.ray_address
    if ray.is_initialized():
        current = ray.get_runtime_context().gcs_address
        if address not in (None, "auto", current, f"ray://{current}"):
            raise RayBackendError(f"this process is already connected to the Ray cluster at {current}, "
                                  f"not {address}")
        return False
    if address is not None:
        try:
            ray.init(address=address, logging_level="ERROR")
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise RayBackendError(f"cannot join the Ray cluster at {address} "
                                  f"({str(exc).strip().splitlines()[0]})") from None
        return True
    ray.init(num_cpus=backend.workers, include_dashboard=False, logging_level="ERROR")
    return True
