"""``record``: videos of greedy episodes (rule and a ``both`` agent with the predictor's ghosts)."""

import imageio.v2 as imageio
import pytest

from safelane.core.scene import GHOST, ROLE_COLORS

from ..conftest import run_cli


def frames_of(path):
    return [f for f in imageio.get_reader(path)]


@pytest.mark.parametrize("fmt", ["mp4", "gif"])
def test_rule_episodes_become_one_video_each(tmp_path, fmt):
    out = tmp_path / "videos"
    r = run_cli("record", "--policy", "rule", "--episodes", "2", "--traffic", "10", "--out", out,
                "--format", fmt, "--json")
    assert r.returncode == 0, r.stderr
    import json

    result = json.loads(r.stdout)
    assert len(result["files"]) == 2 and result["policy"] == "rule"
    for path, steps in zip(result["files"], result["steps"], strict=True):
        frames = frames_of(path)
        assert len(frames) == steps + 1 and frames[0].shape[:2] == (150, 600)
    assert (out / "config.yaml").exists()


@pytest.fixture(scope="module")
def both_agent(tmp_path_factory, point_fit):
    run = tmp_path_factory.mktemp("both") / "agent"
    r = run_cli("train-agent", "--safety", "both", "--predictor", point_fit.artifact, "--episodes", "1",
                "--eval-every", "1", "--eval-episodes", "1", "--run-dir", run)
    assert r.returncode == 0, r.stderr
    return run


def amber_pixels(frame):
    """Pixels blended toward the ghost colour (the road is grey, so red > blue only under a ghost)."""
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return int(((r - b > 25) & (g - b > 15)).sum())


def test_a_both_agent_s_video_draws_the_predictor_s_futures(both_agent, tmp_path):
    assert ROLE_COLORS[GHOST][0] > ROLE_COLORS[GHOST][2]
    with_ghosts, without = tmp_path / "a", tmp_path / "b"
    for out, extra in ((with_ghosts, ()), (without, ("--no-ghosts",))):
        r = run_cli("record", "--agent", both_agent, "--episodes", "1", "--out", out, "--format", "gif",
                    *extra)
        assert r.returncode == 0, r.stderr
    a, b = (frames_of(next(d.glob("*.gif"))) for d in (with_ghosts, without))
    assert len(a) == len(b)
    assert sum(amber_pixels(f) for f in a[:-1]) > 50 * (len(a) - 1)       # ghosts on every decision frame
    assert sum(amber_pixels(f) for f in b) < sum(amber_pixels(f) for f in a) / 10


@pytest.mark.parametrize(("args", "message"), [
    (("--episodes", "0"), "episodes must be in 1..1000"),
    (("--fps", "0"), "fps must be in"),
    ((), "agent is required"),
])
def test_bad_record_options_are_one_line(tmp_path, args, message):
    r = run_cli("record", "--out", tmp_path / "v", *args)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "v").exists()


def test_a_seed_index_beyond_the_run_is_refused(both_agent, tmp_path):
    r = run_cli("record", "--agent", both_agent, "--seed-index", "3", "--out", tmp_path / "v")
    assert r.returncode == 2 and "out of range" in r.stderr
    assert not (tmp_path / "v").exists()


def test_a_predictor_other_than_the_run_s_is_refused_for_ghosts(both_agent, tmp_path):
    import json
    import shutil

    run = tmp_path / "agent"
    shutil.copytree(both_agent, run)
    cfg = json.loads((run / "config.json").read_text())
    cfg["predictor_sha256"] = "0" * 64
    (run / "config.json").write_text(json.dumps(cfg))
    r = run_cli("record", "--agent", run, "--out", tmp_path / "v")
    assert r.returncode == 2 and "is not the predictor" in r.stderr and not (tmp_path / "v").exists()
    assert run_cli("record", "--agent", run, "--out", tmp_path / "v", "--no-ghosts").returncode == 0


def test_a_frame_is_readable_without_a_legend(both_agent):
    """Each frame carries its caption (step, speed, action, the learned module's verdict), and the
    predicted futures are small marks tied to their vehicles, not car-sized boxes."""
    from safelane.core.scene import future_tracks
    from safelane.training.record import RecordOptions, _policy, record_episode

    named, learned, _ = _policy(RecordOptions(agent=str(both_agent)))
    frames, steps, _ = record_episode(named, learned, seed=0, traffic=15)
    band = frames[3][2:12, 2:200].astype(int)
    assert (band > 200).all(axis=-1).sum() > 30              # light text on the caption's dark band
    assert ((band < 40).all(axis=-1)).sum() > 300
    state = learned.states[0, -1]
    tracks = future_tracks(learned.last_prediction[0], named.highway.sensing_range_m, state)
    from safelane.predictor.features import DX_COLUMNS

    present = sum(abs(state[c]) < named.highway.sensing_range_m for c in DX_COLUMNS)
    assert len(tracks) == 1 + present and all(t[0, 2] == 0 for t in tracks)   # one per vehicle, from it
