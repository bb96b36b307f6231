"""``record``: videos of greedy episodes of a trained agent (or the rule baseline), as rl-zoo3 does.

Each episode is driven by the agent's greedy policy with its runtime shield (``handcrafted`` and
``both`` agents), rendered by the env's ``rgb_array`` mode (:mod:`safelane.rl.highway.render`) and
written as one MP4 (H.264 through imageio-ffmpeg) or GIF per episode. For a ``both`` agent the
predictor's k-step futures of the ego and the six observed vehicles are drawn as amber tracks: a thin
line from each vehicle through its predicted positions relative to the ego (small marks that fade with
the step), so each frame shows the state the action is chosen in and how the predictor expects the
gaps to change. A caption names the step, the ego's speed, the executed action, what the shield
refused, and the learned module's verdict (its predicted gap margin or ``P(violation within k)``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from safelane.core.checks import check_range, check_seeds
from safelane.core.errors import ConfigError
from safelane.core.fileio import replace_atomically, write_text_atomic
from safelane.core.options import OPTIONS_FILE, Command, Session, dump_config
from safelane.core.rundirs import claim_run_dir
from safelane.training.runtime.agent_runs import NamedPolicy, load_agents

if TYPE_CHECKING:  # pragma: no cover - typing only
    import numpy as np

    from safelane.shield.learned import LearnedSafety


@dataclass(frozen=True)
class RecordOptions:
    """Options of ``safelane record``."""

    agent: str | None = None
    """A train-agent run directory (its final checkpoint)."""
    policy: str = "agent"
    """``rule`` records the scripted baseline instead of an agent; ``module:attribute`` your own policy
    (an object with ``act(obs, states) -> actions``, or a class or factory that makes one from the
    HighwayConfig)."""
    seed_index: int = 0
    """Which agent of a multi-seed run (0 = the first)."""
    episodes: int = 2
    """Episodes to record (one file each)."""
    traffic: int = 15
    """Traffic vehicles in every episode."""
    seed: int = 0
    """Episode i is seeded seed + i."""
    out: str | None = None
    """Directory of the videos (default AGENT/videos, runs/videos-rule, or runs/videos-NAME for your own
    policy)."""
    format: Literal["mp4", "gif"] = "mp4"
    """Video format."""
    fps: float = 4.0
    """Frames per second of the video (one frame per simulator step; 1/dt_s is real time)."""
    ghosts: bool = True
    """Draw the predictor's k-step futures when the agent uses one (``both``)."""
    shield: str | None = None
    """Runtime shield instead of the policy's own: none, handcrafted, SOURCE@TAU or handcrafted+SOURCE@TAU
    (a predictive shield; docs/agent.md)."""
    risk_horizon: int = 5
    """k of a predictive shield's risk source."""

    def __post_init__(self) -> None:
        from safelane.training.runtime.configs import check_policy

        check_policy(self.policy)
        check_range("episodes", self.episodes, at_least=1, at_most=1000)
        check_range("traffic", self.traffic, at_least=0, at_most=200)
        check_seeds("seed", self.seed, self.episodes)
        check_range("seed_index", self.seed_index, at_least=0)
        check_range("fps", self.fps, at_least=0.1, at_most=120.0)
        check_range("risk_horizon", self.risk_horizon, at_least=1)
        if self.shield is not None:
            from safelane.shield.specs import parse_shield

            parse_shield(self.shield)


@dataclass(frozen=True)
class RecordResult:
    """Where the videos are."""

    policy: str
    """The policy recorded (``VARIANT/seedK`` or ``rule``)."""
    files: list[str]
    """One video per episode."""
    steps: list[int]
    """Steps of each episode (frames = steps + 1: the start and every step)."""
    collisions: list[bool]
    """Whether each episode ended in a collision."""


def _policy(options: RecordOptions) -> tuple[NamedPolicy, LearnedSafety | None, str | None]:
    """The policy to record, its learned module (to draw ghosts) and a user policy's source sha256.

    The learned module is that of ``both`` agents (else None); the digest None but for a user's policy.
    """
    from safelane.training.runtime.user_code import named_policy

    chosen = named_policy(options.policy)
    if chosen is not None:
        return chosen[0], None, chosen[1]
    if options.agent is None:
        raise ConfigError("agent is required (a train-agent run directory), or use policy 'rule'")
    policies = load_agents(Path(options.agent))
    if options.seed_index >= len(policies):
        raise ConfigError(f"seed_index {options.seed_index} is out of range: {options.agent} holds "
                          f"{len(policies)} agent(s)")
    from safelane.training.runtime.configs import TrainAgentConfig

    cfg = TrainAgentConfig.read(Path(options.agent))
    named = policies[options.seed_index]
    if cfg.predictor is None or not options.ghosts:
        return named, None, None
    from safelane.shield.learned import load_learned_safety

    learned = load_learned_safety(cfg.predictor, named.highway, 0.0, 1)
    if cfg.predictor_sha256 not in (None, learned.predictor.sha256):
        raise ConfigError(f"{cfg.predictor} is not the predictor {options.agent} was trained with (sha256 "
                          f"{learned.predictor.sha256}, the run recorded {cfg.predictor_sha256}); pass "
                          "--no-ghosts to record without its futures")
    return named, learned, None


def _check_writer(fmt: str) -> None:
    from safelane.core.checks import require_modules

    require_modules(f"recording {fmt}", ["imageio"] + (["imageio_ffmpeg"] if fmt == "mp4" else ["PIL"]),
                    "video")


def write_video(frames: list[np.ndarray], path: Path, fps: float) -> None:
    """Write RGB frames to ``path`` (``.mp4`` or ``.gif``) through a temporary sibling and a rename."""
    import imageio.v2 as imageio

    def write(tmp: str) -> None:
        if path.suffix == ".gif":
            imageio.mimwrite(tmp, frames, format="GIF", duration=1000.0 / fps, loop=0)
            return
        with imageio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=2,
                                pixelformat="yuv420p", ffmpeg_log_level="error") as writer:
            for frame in frames:
                writer.append_data(frame)

    replace_atomically(path, write)


def record_episode(named: NamedPolicy, learned: LearnedSafety | None, seed: int,
                   traffic: int) -> tuple[list[np.ndarray], int, bool]:
    """The frames of one greedy episode, its steps and whether it ended in a collision.

    Args:
        named: the policy (its shield is applied when ``named.shielded``).
        learned: the learned module whose predictions are drawn as ghosts, or None.
        seed: the episode's seed.
        traffic: traffic vehicles.
    """
    import numpy as np

    from safelane.core.scene import future_tracks
    from safelane.rl.highway.env import HighwayEnv
    from safelane.training.stages.evaluation import runtime_shield

    highway = replace(named.highway, traffic=replace(named.highway.traffic, count_min=traffic,
                                                     count_max=traffic))
    env = HighwayEnv(highway, render_mode="rgb_array")
    shield = runtime_shield(named, highway, 1, seed)
    if learned is not None:
        learned.episode_start(np.ones(1, dtype=bool))
    obs, info = env.reset(seed=seed)
    if hasattr(shield, "attach"):  # a predictive shield: the oracle clones the env's simulator
        shield.attach(env.sim, np.array([seed]))
    state, frames, steps, collided = info["state"], [], 0, False
    while True:
        wanted = named.policy.act(obs[None], state[None])
        action, overridden = wanted, False
        if shield is not None:
            verdict = shield.pre_action(state[None], wanted)
            action = np.where(verdict.unsafe, verdict.replacement, wanted)
            overridden = bool(np.asarray(verdict.unsafe)[0])
        risk = ""
        if learned is not None:
            judged = learned.post_action(state[None], action, state[None], np.zeros(1, dtype=bool))
            predicted = learned.last_prediction[0]
            env.ghost_tracks = tuple(future_tracks(predicted, highway.sensing_range_m, state))
            risk = predicted_risk_text(judged, getattr(learned, "last_risk", None))
        refused = int(wanted[0]) if overridden else None
        env.caption = frame_caption(steps, state, int(action[0]), refused, risk)
        frames.append(env.render())
        obs, _, terminated, truncated, info = env.step(int(action[0]))
        state, steps = info["state"], steps + 1
        if terminated or truncated:
            collided = bool(info["collision"])
            env.ghost_tracks = ()
            env.caption = f"step {steps}: {'collision' if collided else 'end of episode'}"
            frames.append(env.render())
            return frames, steps, collided


def frame_caption(step: int, state, action: int, refused: int | None, risk: str) -> str:
    """A frame's overlay: step, ego speed, the executed action, a shield's override and the predicted risk.

    >>> frame_caption(12, [1.8, 24.3] + [0.0] * 18, 2, 1, "")
    'step 12  24.3 m/s  brake  (shield refused accelerate)'
    """
    from safelane.core.definitions import ACTION_NAMES, EGO_V

    parts = [f"step {step}", f"{float(state[EGO_V]):.1f} m/s", ACTION_NAMES[action]]
    if refused is not None:
        parts.append(f"(shield refused {ACTION_NAMES[refused]})")
    if risk:
        parts.append(risk)
    return "  ".join(parts)


def predicted_risk_text(judged, risk) -> str:
    """The learned module's verdict on the step: ``P(violation)`` with a risk head, else the predicted margin.

    Args:
        judged: its :class:`~safelane.rl.agent.safety.PostActionVerdict` (one environment).
        risk: its ``last_risk`` (None without the risk signal).
    """
    flag = "  PREDICTED VIOLATION" if bool(judged.violation[0]) else ""
    if risk is not None:
        return f"P(violation within k) {float(risk[0]):.2f}{flag}"
    return f"predicted gap margin {float(judged.margin_m[0]):+.1f} m{flag}"


def run_command(options: RecordOptions, session: Session) -> RecordResult:
    """``safelane record``: render and write the episodes."""
    _check_writer(options.format)
    named, learned, sha256 = _policy(options)
    if options.shield is not None:
        from safelane.shield.build import check_shields

        check_shields([options.shield], named.highway, options.risk_horizon, named.policy)
        named = replace(named, shield=options.shield, horizon=options.risk_horizon)
    own = options.policy.replace(":", "-")
    default = Path(options.agent) / "videos" if options.policy == "agent" else Path(f"runs/videos-{own}")
    with claim_run_dir(Path(options.out) if options.out else default, "record", "out") as out:
        result = _record_into(out, named, learned, options, session)
        from safelane.training.runtime.user_code import write_policies

        agents = [(named.name, str(options.agent))] if options.policy == "agent" else []
        write_policies(out, agents, options.policy, sha256)
        return result


def _record_into(out: Path, named, learned, options: RecordOptions, session: Session) -> RecordResult:
    """Render the episodes into the claimed directory ``out`` (a bar over the episodes, ``--no-progress``)."""
    from safelane.core.progress import progress_bar

    files, steps, collisions = [], [], []
    with progress_bar(options.episodes, "record", "episode", disable=not session.progress) as bar:
        for i in range(options.episodes):
            frames, n, collided = record_episode(named, learned, options.seed + i, options.traffic)
            stem = f"{named.name.replace('/', '-')}-traffic{options.traffic}-episode{options.seed + i}"
            path = out / f"{stem}.{options.format}"
            write_video(frames, path, options.fps)
            files.append(str(path))
            steps.append(n)
            collisions.append(collided)
            bar.update(1)
    write_text_atomic(out / OPTIONS_FILE, dump_config(options))
    return RecordResult(named.name, files, steps, collisions)


def render(result: RecordResult, options: RecordOptions) -> str:
    """One line per video."""
    return "\n".join(f"{path}  ({n} steps{', collision' if c else ''})"
                     for path, n, c in zip(result.files, result.steps, result.collisions, strict=True))


COMMAND = Command(
    threads=True, kernels=True,
    config=RecordOptions, run=run_command, render=render,
    description="Record greedy episodes of a train-agent run's agent (with its runtime shield) or of "
                "the rule baseline as MP4 or GIF videos, one per episode: a top-down view of the three "
                "lanes, the ego (green), traffic (blue; the six vehicles the agent observes lighter), "
                "the rule's required gap ahead (faint green, red when violated), and for 'both' agents the "
                "predictor's k-step futures as amber tracks relative to the ego (fading with the step); a "
                "caption gives the step, speed, action, the shield's refusals and the predicted risk. Needs "
                "the video extra (pip install 'safelane[video]').",
)
"""``safelane record``."""
