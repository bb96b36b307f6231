"""The training layer's typed configs, light to import: the run, where its shards run, and the stages.

:class:`TrainAgentConfig` is a train-agent run (``config.json`` in its run directory),
:class:`BackendConfig` where shards of rollouts run, :class:`CollectConfig`, :class:`EvaluateConfig`
and :class:`FitConfig` what the collect, evaluate and fit stages do. A command builds its options (and
``--help``) from them without loading the simulator's kernels, torch or Arrow. The layers below keep
theirs in one module each (``rl.highway.config``, ``rl.agent.config``, ``predictor.config``); a
command's own options (``ReproduceConfig``, ``ShieldReportOptions``, …) live in its module.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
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
from safelane.core.records import parse_record, read_json_file
from safelane.datasets.ids import check_name
from safelane.predictor.config import PredictorConfig
from safelane.rl.agent.config import (
    SHIELDED_VARIANTS,
    VARIANTS,
    AgentSpec,
    DDQNConfig,
    LagrangianConfig,
    LearnedSafetyConfig,
    SafetyConfig,
    oracle_samples,
)
from safelane.rl.highway.config import HighwayConfig
from safelane.training.runtime.checkpoint import CheckpointError

DEFAULT_EPISODES_PER_SHARD = 1024
"""Episodes per shard unless a command sets it (a collection or evaluation up to this size is one
batch, as before sharding)."""


@dataclass(frozen=True)
class BackendConfig:
    """Where shards of rollouts run (results are the same for every choice)."""

    backend: Literal["inline", "ray"] = "inline"
    """``inline`` (this process, one shard after the other) or ``ray`` (Ray actors, one shard each at
    a time; needs ``pip install 'safelane[scale]'``)."""
    workers: int = 2
    """Ray actors (one CPU each) with ``--backend ray``."""
    ray_address: str | None = None
    """Ray cluster to join (``HOST:PORT`` of its head, ``ray://HOST:PORT`` or ``auto``); default: a
    local Ray runtime with ``workers`` CPUs, started for this command and stopped after it."""

    def __post_init__(self) -> None:
        check_range("workers", self.workers, at_least=1)
        if self.backend == "inline" and self.ray_address is not None:
            raise ConfigError("ray_address needs backend 'ray'")


INLINE = BackendConfig()
"""The default backend: this process."""


def check_shard_size(episodes_per_shard: int) -> None:
    """Refuse a shard size below one episode (the check of every config with ``episodes_per_shard``)."""
    check_range("episodes_per_shard", episodes_per_shard, at_least=1)


CONFIG_FILE = "config.json"
"""The run config a train-agent run directory holds (:class:`TrainAgentConfig`, checked on resume)."""


MAX_SEEDS = 4096
"""Most agents one run trains together."""


REPLAY_BYTES_PER_TRANSITION = 2 * 20 * 4 + 8 + 4 + 1
"""Bytes of one stored transition (obs, next_obs, action, reward, terminal)."""


@dataclass(frozen=True)
class TrainAgentConfig:
    """The run: what is trained and how (saved as config.json in the run directory)."""

    safety: Literal["none", "handcrafted", "both", "lagrangian"] = "handcrafted"
    """Safety variant: none, handcrafted, both (handcrafted + the learned module; needs predictor), or
    lagrangian (no shield: DDQN on ``r - lambda * cost`` with a PID multiplier on the episodic cost)."""
    episodes: int = 3500
    """Training episodes per agent (the paper's Table I)."""
    seed: int = 0
    """Seed of the first agent; agent i uses seed + i."""
    num_seeds: int = 1
    """Independent agents trained together in one batched computation."""
    eval_every: int = 100
    """Greedy evaluation every this many episodes (the paper's Fig. 4)."""
    eval_episodes: int = 20
    """Episodes per greedy evaluation (fixed seeds)."""
    eval_seed: int = 1_000_000
    """First seed of the evaluation episodes."""
    checkpoint_every_steps: int = 20_000
    """Lockstep steps between checkpoints (and one at the end)."""
    time_limit_s: float | None = None
    """Stop this invocation after about this many seconds of training (checked after each lockstep
    step), with a checkpoint; ``--resume`` continues it to what one uninterrupted run gives (none: no
    limit). A resume may change it."""
    highway: HighwayConfig = field(default_factory=HighwayConfig)
    """The simulator."""
    ddqn: DDQNConfig = field(default_factory=DDQNConfig)
    """Learner hyperparameters."""
    penalties: SafetyConfig = field(default_factory=SafetyConfig)
    """Safety module penalties."""
    predictor: str | None = None
    """Frozen predictor artifact of the learned module (``both`` only), or ``module:attribute`` of your
    own k-step predictor: ``predict(states (n, h, 20), actions (n, h)) -> (n, k, 20)`` physical states
    and ``metadata`` with ``history`` and ``horizon`` (or a class or factory that makes one). Its
    source's sha256 is recorded as ``predictor_sha256``."""
    predictor_sha256: str | None = None
    """Its expected sha256 (none: any); the loaded file's is recorded, and a resume with another file
    is refused."""
    learned: LearnedSafetyConfig = field(default_factory=LearnedSafetyConfig)
    """What the learned module of ``both`` flags (the point prediction, or the risk head)."""
    lagrangian: LagrangianConfig = field(default_factory=LagrangianConfig)
    """The cost limit and PID gains of ``lagrangian`` (the cost itself is ``highway.cost``)."""
    safety_module: str | None = None
    """``module:attribute`` of your own safety module, applied in training beside the variant's modules
    (handcrafted and both only): an object with ``name``, ``penalty`` and the methods of
    ``safelane.rl.agent.safety.SafetyModule`` (docs/agent.md, examples/safety.py), or a class or factory
    that makes one from the highway config. Its source's sha256 is recorded as ``safety_module_sha256``."""
    safety_module_sha256: str | None = None
    """Its expected sha256 (none: any); the loaded source's is recorded, and a resume with another source
    is refused."""
    shield: str | None = None
    """A predictive shield during training, ``SOURCE@TAU`` (e.g. ``oracle:16@0.3``, ``risk:PATH@0.5``;
    docs/agent.md): after the handcrafted module of the shielded variants, an action whose risk is at or
    above τ is replaced by the allowed one of least risk and stored as a ``-R_handcraft`` sample, as the
    handcrafted module's are (Algorithm 1). Greedy evaluations keep the handcrafted shield only."""
    shield_sha256: str | None = None
    """The sha256 of what the shield's source loads (a source that loads an artifact: the artifact;
    ``module:attribute``: its source file; none for the sources that load nothing): the loaded file's is
    recorded, and a resume with another file (swapped at the same path) is refused."""

    def __post_init__(self) -> None:
        if self.safety not in VARIANTS:
            raise ConfigError(f"unknown safety variant {self.safety!r} (choose {', '.join(VARIANTS)})")
        oracle = oracle_samples(self.learned.signal) is not None
        if self.safety == "both" and self.predictor is None and not oracle:
            raise ConfigError("safety 'both' needs predictor (a fit-rnn predictor.safetensors), or learned "
                              "signal oracle:N")
        if oracle and self.predictor is not None:
            raise ConfigError(f"learned signal {self.learned.signal} needs no predictor (the simulator "
                              "oracle replaces it)")
        if self.safety != "both" and self.predictor is not None:
            raise ConfigError(f"predictor is only used with safety 'both' (not {self.safety!r})")
        if self.safety != "both" and self.learned != LearnedSafetyConfig():
            raise ConfigError(f"the learned options are only used with safety 'both' (not {self.safety!r})")
        if self.safety != "lagrangian" and self.lagrangian != LagrangianConfig():
            raise ConfigError("the cost limit and PID gains are only used with safety 'lagrangian' "
                              f"(not {self.safety!r})")
        if self.shield is not None:
            from safelane.shield.specs import parse_shield

            parsed = parse_shield(self.shield)
            if parsed.source is None or parsed.handcrafted:
                raise ConfigError(f"shield {self.shield!r} must be SOURCE@TAU (it stacks on the handcrafted "
                                  "module)")
            if self.safety not in SHIELDED_VARIANTS:
                shielded = " or ".join(SHIELDED_VARIANTS)
                raise ConfigError(f"a training shield needs a shielded variant ({shielded}), "
                                  f"not {self.safety!r}")
        if self.safety_module is not None:
            check_object_spec(self.safety_module, "safety module", ())
            if self.safety not in SHIELDED_VARIANTS:
                shielded = " or ".join(SHIELDED_VARIANTS)
                raise ConfigError(f"a safety module needs a shielded variant ({shielded}), "
                                  f"not {self.safety!r}")
        check_fields(self, ("episodes", "num_seeds", "eval_every", "eval_episodes", "checkpoint_every_steps"),
                     at_least=1)
        check_range("num_seeds", self.num_seeds, at_most=MAX_SEEDS)
        check_seeds("seed", self.seed, self.num_seeds)
        check_seeds("eval_seed", self.eval_seed, self.eval_episodes)
        if self.time_limit_s is not None:
            check_range("time_limit_s", self.time_limit_s, at_least=0.0)

    def to_dict(self) -> dict:
        """JSON form (nested configs as dicts)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict, where: str = "run config") -> TrainAgentConfig:
        """Inverse of :meth:`to_dict`, validated strictly; unknown keys are an error."""
        return parse_record(cls, data, where, ConfigError)

    @classmethod
    def read(cls, run_dir: Path) -> TrainAgentConfig:
        """The config.json of a run directory."""
        path = Path(run_dir) / CONFIG_FILE
        if not path.exists():
            raise ConfigError(f"{run_dir} is not a train-agent run ({CONFIG_FILE} missing)")
        return cls.from_dict(read_json_file(path, CheckpointError, "run config"), str(path))

    def replay_bytes(self) -> int:
        """Memory of the replay buffers of every agent."""
        capacity = self.ddqn.buffer_size + self.ddqn.collision_buffer_size
        return self.num_seeds * capacity * REPLAY_BYTES_PER_TRANSITION

    def specs(self) -> list[AgentSpec]:
        """The agents of this run."""
        return [AgentSpec(self.seed + i, self.safety) for i in range(self.num_seeds)]


MAX_ORACLE_SAMPLES = 4096
"""Most oracle copies per recorded step."""


MAX_ORACLE_HORIZON = 50
"""Longest oracle horizon (steps)."""


BUILTIN_POLICIES = ("agent", "rule")
"""The policies safelane ships; any other is a user's ``module:attribute``."""


COLLECT_POLICIES = (*BUILTIN_POLICIES, "random")
"""What ``collect --policy`` takes besides ``module:attribute``: ``random`` is every action uniformly at
random (the exploration of ``--epsilon 1``), data of the widest coverage for offline RL."""


def check_policy(policy: str, builtin: tuple[str, ...] = BUILTIN_POLICIES) -> None:
    """ConfigError unless ``policy`` is built in (one of ``builtin``) or a ``module:attribute``."""
    check_object_spec(policy, "policy", builtin)


def counterfactual_samples(spec: str) -> int:
    """N of a ``collect --counterfactual oracle:N``, or one ConfigError line.

    >>> counterfactual_samples("oracle:4")
    4
    """
    prefix, _, value = str(spec).partition(":")
    if prefix != "oracle" or not value.isdigit() or not 1 <= int(value) <= MAX_ORACLE_SAMPLES:
        raise ConfigError(f"counterfactual labels must be oracle:N with N in 1..{MAX_ORACLE_SAMPLES} "
                          f"(simulator copies per candidate), got {spec!r}")
    return int(value)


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
    """``agent`` (greedy, shield active for safe variants), ``rule``, ``random`` (uniform actions), or
    ``module:attribute`` of your own policy: an object with ``act(obs, states) -> actions`` (normalized
    observations and physical states, ``(B, 20)`` each), or a class or factory that makes one from the
    HighwayConfig."""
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
    """Steps ahead k of the oracle and counterfactual columns (match the predictor's horizon)."""
    counterfactual: str | None = None
    """``oracle:N``: also record, for every labelled step, each of the 8 candidate actions'
    ``P(violation or collision within k)`` from the simulator oracle with N samples and common random
    numbers across the candidates (``cf_risk``), and which candidates the handcrafted shield allows
    (``cf_allowed``; docs/datasets.md). Each labelled step costs ``8 x N x k`` extra simulator steps."""
    counterfactual_every: int = 1
    """With counterfactual: label steps 0, M, 2M, ... of each episode (the others' ``cf_risk`` is NaN)."""
    propensity: bool = False
    """Also record ``policy_prob``, the behaviour's probability of each ``policy_action`` (with
    ``epsilon``, the coverage offline-RL estimators need)."""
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
        check_policy(self.policy, COLLECT_POLICIES)
        if self.policy == "agent" and self.agent is None:
            raise ConfigError("agent is required (a train-agent run directory), or use policy 'rule'")
        check_range("epsilon", self.epsilon, at_least=0.0, at_most=1.0)
        if self.policy == "random" and (self.epsilon > 0 or self.counterfactual is not None):
            raise ConfigError("policy random takes every action uniformly at random: --epsilon mixes "
                              "another policy with it, and --counterfactual rolls a greedy policy it has not")
        check_range("oracle_samples", self.oracle_samples, at_least=0, at_most=MAX_ORACLE_SAMPLES)
        check_range("oracle_horizon", self.oracle_horizon, at_least=1, at_most=MAX_ORACLE_HORIZON)
        if self.counterfactual is not None:
            counterfactual_samples(self.counterfactual)
        check_range("counterfactual_every", self.counterfactual_every, at_least=1)

    @property
    def exploration(self) -> float:
        """The probability of a uniformly random action per step: ``epsilon``, or 1 for ``random``."""
        return 1.0 if self.policy == "random" else self.epsilon

    def counterfactual_provenance(self) -> dict[str, Any] | None:
        """What the manifest records of the counterfactual columns (None without them)."""
        if self.counterfactual is None:
            return None
        return {"samples": counterfactual_samples(self.counterfactual), "horizon": self.oracle_horizon,
                "every": self.counterfactual_every, "seed": self.seed,
                "target": "rule violation or collision within k",
                "rollout": "the candidate, then the greedy policy behind the handcrafted shield"}

    def propensity_provenance(self) -> dict[str, float] | None:
        """What the manifest records of the propensity column (None without it)."""
        return {"epsilon": self.exploration} if self.propensity else None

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
    """Weight of the risk head's (and the per-action head's) cross-entropy beside the state loss."""
    per_action_risk: bool = False
    """Also train a per-action risk head: from one encoding of the history without the current action,
    every candidate's ``P(violation or collision within k)`` at once; on the version's counterfactual
    labels (``collect --counterfactual``) where a window's last step has them, on the executed
    action's outcome elsewhere (docs/predictor.md). Its flag threshold is chosen on the validation
    split by the ``risk_precision`` rule and recorded (``risk:PATH@recorded``)."""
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
