"""The stages' typed configs, light to import.

A command builds its options (and ``--help``) from them without loading the simulator's kernels, torch or
Arrow; the stage modules import them from here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from safelane.core.checks import (
    MAX_BATCH,
    MAX_NUM_ENVS,
    check_fields,
    check_object_spec,
    check_range,
    check_seeds,
)
from safelane.core.errors import ConfigError
from safelane.datasets.ids import check_name
from safelane.predictor.config import PredictorConfig
from safelane.training.runtime.backend import (
    DEFAULT_EPISODES_PER_SHARD,
    check_shard_size,
)

MAX_ORACLE_SAMPLES = 4096
"""Most oracle copies per recorded step."""


MAX_ORACLE_HORIZON = 50
"""Longest oracle horizon (steps)."""


BUILTIN_POLICIES = ("agent", "rule")
"""The policies safelane ships; any other is a user's ``module:attribute``."""


def check_policy(policy: str) -> None:
    """ConfigError unless ``policy`` is built in or a ``module:attribute``."""
    check_object_spec(policy, "policy", BUILTIN_POLICIES)


@dataclass(frozen=True)
class CollectConfig:
    """What is recorded, and into which dataset."""

    dataset: str
    """Dataset name to publish a new version of."""
    episodes: int = 1000
    """Episodes to record."""
    agent: str | None = None
    """train-agent run directory of the behaviour policy (its first seed); none with policy rule."""
    policy: str = "agent"
    """``agent`` (greedy, shield active for safe variants), ``rule``, or ``module:attribute`` of your
    own policy: an object with ``act(obs, states) -> actions`` (normalized observations and physical
    states, ``(B, 20)`` each), or a class or factory that makes one from the HighwayConfig."""
    parent: str | None = None
    """A version of the same dataset this one extends (its files are referenced, not copied)."""
    epsilon: float = 0.0
    """Probability of a random action per step (exploration in the data)."""
    seed: int = 0
    """Environment b is seeded seed + b."""
    num_envs: int = 256
    """Environments per batch (per shard)."""
    episodes_per_shard: int = DEFAULT_EPISODES_PER_SHARD
    """Episodes per shard: one batched simulator and one data file each; shard i's environments are
    seeded ``seed + i x num_envs + b``. The version's bytes depend on this, not on the backend or the
    number of workers."""
    oracle_samples: int = 0
    """Simulator copies per recorded step for the oracle columns (``oracle_p_within``, ``oracle_p_step``,
    ``oracle_mean_future``; docs/datasets.md); 0 records none. Each step then costs ``samples x
    horizon`` extra simulator steps: 64 is the usual choice (its Monte-Carlo error in RESULTS.md)."""
    oracle_horizon: int = 5
    """Steps ahead k of the oracle columns (match the predictor's horizon to score it)."""
    new_lineage: bool = False
    """Allow a version without a parent whose policy differs from the dataset's latest version (by
    default that is refused: ``--dataset NAME`` would then silently resolve to another policy's data)."""
    publish_key: str | None = None
    """Idempotency key of a pipeline stage: if a version of the dataset was already published with
    this key, it is returned instead of collecting again (a stage killed after publishing but before
    recording it does not publish twice)."""

    def __post_init__(self) -> None:
        check_name(self.dataset)
        check_range("num_envs", self.num_envs, at_least=1, at_most=MAX_NUM_ENVS)
        check_range("episodes", self.episodes, above=0)
        check_seeds("seed", self.seed, self.episodes)
        check_shard_size(self.episodes_per_shard)
        check_policy(self.policy)
        if self.policy == "agent" and self.agent is None:
            raise ConfigError("agent is required (a train-agent run directory), or use policy 'rule'")
        check_range("epsilon", self.epsilon, at_least=0.0, at_most=1.0)
        check_range("oracle_samples", self.oracle_samples, at_least=0, at_most=MAX_ORACLE_SAMPLES)
        check_range("oracle_horizon", self.oracle_horizon, at_least=1, at_most=MAX_ORACLE_HORIZON)

    def oracle_provenance(self) -> dict[str, int] | None:
        """What the manifest records of the oracle columns (None without them)."""
        if self.oracle_samples == 0:
            return None
        return {"samples": self.oracle_samples, "horizon": self.oracle_horizon, "seed": self.seed}


@dataclass(frozen=True)
class EvaluateConfig:
    """How policies are evaluated."""

    episodes: int = 3000
    """Episodes per policy in total, split evenly over the traffic densities."""
    traffic: tuple[int, ...] = (5, 10, 15, 20, 25)
    """Traffic vehicle counts to evaluate at (each episode has exactly that many)."""
    seed: int = 0
    """Episode b at a density is seeded seed + b (the same traffic for every policy)."""
    num_envs: int = 256
    """Environments per batch (per shard)."""
    episodes_per_shard: int = DEFAULT_EPISODES_PER_SHARD
    """Episodes per shard of each density: shard i's environments are seeded ``seed + i x num_envs
    + b``. The rows depend on this, not on the backend or the number of workers."""

    def __post_init__(self) -> None:
        check_shard_size(self.episodes_per_shard)
        if self.episodes < len(self.traffic) or self.episodes <= 0:
            raise ConfigError(f"episodes must be >= the number of densities ({len(self.traffic)}), "
                              f"got {self.episodes}")
        if not self.traffic or min(self.traffic) < 0:
            raise ConfigError("traffic needs non-negative vehicle counts")
        check_range("num_envs", self.num_envs, at_least=1, at_most=MAX_NUM_ENVS)
        check_seeds("seed", self.seed, self.episodes)


ARTIFACT_NAME = "predictor.safetensors"
"""File name of the frozen predictor inside a fit's run directory."""


ACCELERATORS = ("cpu", "gpu", "cuda", "mps", "auto")
"""Lightning accelerators a fit accepts."""


@dataclass(frozen=True)
class FitConfig:
    """A fit: data, architecture and training settings (recorded in the artifact's metadata)."""

    dataset: str
    """Dataset version to train on (``NAME`` means its latest version)."""
    cell: Literal["gru", "lstm"] | None = None
    """Recurrent cell; none means gru, or the init-from artifact's."""
    hidden: int | None = None
    """Hidden units per recurrent layer; none means 64, or the init-from artifact's."""
    layers: int | None = None
    """Stacked recurrent layers; none means 1, or the init-from artifact's."""
    history: int = 10
    """History steps h."""
    horizon: int = 5
    """Predicted steps k."""
    max_epochs: int = 10
    """Most training epochs at a constant learning rate (EarlyStopping usually ends sooner)."""
    patience: int = 3
    """Epochs without a better validation loss before stopping."""
    batch_size: int = 512
    """Windows per optimizer step."""
    lr: float = 2e-3
    """Adam learning rate."""
    seed: int = 0
    """Seed of the episode split, the weight initialisation and the batch order."""
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    """Train/validation/test fractions of the episodes."""
    val_dataset: str | None = None
    """A validation version (with ``test_dataset``): train on every episode of ``dataset``, select on
    this one and report on ``test_dataset`` instead of splitting ``dataset`` (e.g. the versions
    ``datasets split`` made). The three must share an ancestor and the same highway, and no episode
    may be in two of them."""
    test_dataset: str | None = None
    """The test version that goes with ``val_dataset``."""
    init_from: str | None = None
    """An artifact to fine-tune from (its architecture and normalization are kept)."""
    accelerator: Literal["cpu", "gpu", "cuda", "mps", "auto"] = "cpu"
    """Lightning accelerator (``cpu``, ``gpu``, ``cuda``, ``mps``, ``auto``)."""
    strategy: Literal["auto", "ddp"] = "auto"
    """auto: one process; ddp: DistributedDataParallel over devices x num_nodes processes (gloo on CPU,
    NCCL on GPU), the training windows sharded by episode; only rank 0 writes (docs/scale.md)."""
    devices: int = 1
    """Processes (CPU) or GPUs per node; more than 1 needs strategy ddp."""
    num_nodes: int = 1
    """Machines of a ddp fit (each runs the same command; Lightning's MASTER_ADDR/NODE_RANK)."""
    fast_dev_run: bool = False
    """One batch of training and validation only: a smoke test that writes nothing to the run dir."""
    extra_metadata: dict[str, Any] = field(default_factory=dict)
    """Written into the artifact's metadata as well (lineage from ``iterate``)."""
    new_from_episode: int | None = None
    """Fine-tuning on fresh data: episodes with ids >= this are new; older ones are replayed."""
    replay_fraction: float = 0.3
    """With ``new_from_episode``: share of the training windows drawn from the older episodes."""
    risk_head: bool = False
    """Also train a risk head: ``P(rule violation at step j)`` and ``P(violation within k)`` from the
    encoder, on the labels of the true future (docs/predictor.md)."""
    risk_weight: float = 1.0
    """Weight of the risk head's cross-entropy beside the state loss."""
    modes: int = 1
    """Future trajectories K: with K > 1 the head predicts K trajectories with probabilities and gap
    scales (winner-takes-all training); the report adds minADE@K, minFDE@K, brier-minFDE, the miss
    rate and the NLL per step. The point prediction is the most probable trajectory."""
    risk_precision: float = 0.8
    """With a risk head: the precision its flag threshold on ``P(violation within k)`` is chosen for, on
    the validation split (the lowest threshold that reaches it; recorded as ``risk_threshold``)."""
    memory_mb: float | None = None
    """A memory cap, MB: a version whose windows would exceed it in memory is streamed from its row
    groups instead (cache and scored sample within the cap; docs/datasets.md). none: in memory."""

    def __post_init__(self) -> None:
        PredictorConfig(*self.architecture(), self.history, self.horizon, modes=self.modes)
        check_fields(self, ("max_epochs", "patience"), at_least=1)
        check_range("batch_size", self.batch_size, at_least=1, at_most=MAX_BATCH)
        check_range("lr", self.lr, above=0.0, at_most=1.0)
        check_seeds("seed", self.seed)
        if self.accelerator not in ACCELERATORS:
            raise ConfigError(f"accelerator must be one of {', '.join(ACCELERATORS)}, got "
                              f"{self.accelerator!r}")
        if len(self.split) != 3 or not all(0 <= f <= 1 for f in self.split) \
                or abs(sum(self.split) - 1) > 1e-6:

            raise ConfigError(f"split must be three fractions summing to 1, got {self.split}")
        if self.devices < 1 or self.num_nodes < 1:
            raise ConfigError(f"devices and num_nodes must be >= 1, got {self.devices} and {self.num_nodes}")
        if self.strategy not in ("auto", "ddp"):
            raise ConfigError(f"strategy must be auto or ddp, got {self.strategy!r}")
        if self.strategy == "auto" and (self.devices > 1 or self.num_nodes > 1):
            raise ConfigError("several devices or nodes need strategy ddp (--strategy ddp)")
        check_range("replay_fraction", self.replay_fraction, at_least=0.0, below=1.0)
        if not 0.0 < self.risk_weight < float("inf"):
            raise ConfigError(f"risk_weight must be > 0 and finite, got {self.risk_weight}")
        check_range("risk_precision", self.risk_precision, above=0.0, at_most=1.0)
        if self.memory_mb is not None:
            check_range("memory_mb", self.memory_mb, at_least=4)
        if (self.val_dataset is None) != (self.test_dataset is None):
            raise ConfigError("val_dataset and test_dataset go together (--val-dataset and --test-dataset)")
        if self.val_dataset is not None and self.new_from_episode is not None:
            raise ConfigError("new_from_episode mixes episodes of one version; with val_dataset and "
                              "test_dataset the splits are versions of their own")

    def architecture(self, parent: PredictorConfig | None = None) -> tuple[str, int, int]:
        """(cell, hidden, layers): the given ones, else ``parent``'s, else gru, 64, 1."""
        base = (parent.cell, parent.hidden, parent.layers) if parent is not None else ("gru", 64, 1)
        return tuple(b if v is None else v for v, b in zip((self.cell, self.hidden, self.layers), base,
                                                            strict=True))  # type: ignore[return-value]
