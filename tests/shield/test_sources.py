"""Risk sources and the predictive shield: hand-built scenes, the oracle's determinism, the replacement
rule, stacking on the handcrafted shield, pairing, and the gymnasium wrapper."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from safelane.core.definitions import N_ACTIONS, Action
from safelane.core.errors import ConfigError
from safelane.rl.agent.evaluation import run_episodes
from safelane.rl.agent.safety import HandcraftedSafety
from safelane.rl.highway.policies import RulePolicy
from safelane.rl.highway.sim import HighwaySim, Scene
from safelane.shield.predictive import PredictiveShield
from safelane.shield.query import History, RiskQuery, all_candidates, margin_probability
from safelane.shield.scoring import score_visited
from safelane.shield.sources import physics as point
from safelane.shield.sources.artifact import HeadRisk
from safelane.shield.sources.oracle import OracleRisk
from safelane.shield.wrappers import SafetyShield

from ..rl.agent.test_oracle import CFG, CLOSING, EMPTY, scene_sim  # the oracle's hand-built scenes


def scene_query(sim: HighwaySim, history: int = 1) -> RiskQuery:
    """The windows of the sim's current states (each state its own whole history)."""
    states = sim.current()[1]
    n = len(states)
    return RiskQuery(np.repeat(states[:, None].astype(np.float32), history, axis=1),
                     np.zeros((n, history), np.int64), sim, np.arange(n), np.arange(n), np.zeros(n, np.int64))


def sources():
    oracle = OracleRisk(RulePolicy(CFG), samples=32, horizon=5, shield=HandcraftedSafety(CFG, 0.0))
    return [point.persistence(CFG, 5), point.constant_velocity(CFG, 5), point.idm(CFG, 5), oracle]


@pytest.mark.parametrize("source", sources(), ids=lambda s: s.name)
def test_a_certain_violation_is_risk_one_and_an_empty_road_zero(source):
    sim = scene_sim(CLOSING, EMPTY)
    risk = source.risk(scene_query(sim), all_candidates(2))
    assert risk.shape == (2, N_ACTIONS) and ((risk >= 0) & (risk <= 1)).all()
    assert risk[0].min() > 0.99, risk[0]
    assert risk[1].max() < 1e-6, risk[1]


# a vehicle 12 m ahead, 6 m/s slower, a third of the way through its lane change into the ego's lane
CUT_IN = Scene(3.6, 30.0, ((12.0, 1.2, 24.0, 3.6),))


def test_a_certain_cut_in_is_risk_one_for_the_oracle_and_invisible_to_the_indicator_baselines():
    """The indicators hold the vehicle in the side lane's slot, not its lane-change target: the hidden
    state a shield's cut-in collisions come down to (benchmarks/RESULTS.md, issue 28)."""
    sim = scene_sim(CUT_IN)
    oracle, *baselines = sources()[::-1]
    assert (oracle.risk(scene_query(sim), all_candidates(1)) == 1.0).all()
    for source in baselines:
        assert source.risk(scene_query(sim), all_candidates(1)).max() < 1e-6, source.name


def test_a_point_source_turns_the_least_predicted_margin_into_a_probability():
    assert margin_probability(np.array([0.0]))[0] == 0.5
    assert margin_probability(np.array([-4.0]))[0] > 0.85 > margin_probability(np.array([4.0]))[0]


def test_the_candidate_changes_what_cv_and_idm_predict_but_not_persistence():
    """Behind a slower car just outside the rule's gap: accelerating breaks it within k, hard braking not."""
    sim = scene_sim(Scene(3.6, 25.0, ((60.0, 3.6, 22.0),)))
    query = scene_query(sim)
    for source in (point.constant_velocity(CFG, 5), point.idm(CFG, 5)):
        r = source.risk(query, np.array([[Action.ACCELERATE, Action.HARD_BRAKE]]))[0]
        assert r[0] > r[1], (source.name, r)
    r = point.persistence(CFG, 5).risk(query, np.array([[Action.ACCELERATE, Action.HARD_BRAKE]]))[0]
    assert r[0] == r[1]


class ByLastAction:
    """A fake risk-head artifact: the risk of a window is its last action / 7 (checks the windows)."""

    metadata = {"history": 3, "horizon": 5}

    def predict_risk(self, states, actions):
        assert states.shape == (len(actions), 3, 20)
        p = actions[:, -1] / 7.0
        return np.stack([p] * 6, axis=1)


def test_the_risk_head_scores_each_candidate_as_the_window_s_last_action():
    head = HeadRisk(ByLastAction(), "risk:fake")
    q = RiskQuery(np.zeros((2, 3, 20), np.float32), np.array([[4, 4, 0], [1, 2, 0]]))
    assert np.allclose(head.risk(q, np.array([[0, 7], [3, 5]])), [[0.0, 1.0], [3 / 7, 5 / 7]])
    assert q.actions[:, -1].tolist() == [0, 0]   # the query itself is left alone


def test_the_oracle_is_deterministic_for_a_seed():
    """(That its seed changes the copies' streams is tests/rl/agent/test_oracle.py's.)"""
    sim = HighwaySim(4, CFG)
    sim.reset(seeds=[11, 12, 13, 14])
    for _ in range(8):
        sim.step(np.zeros(4, dtype=np.int64))
    q = scene_query(sim)

    def risk(seed):
        oracle = OracleRisk(RulePolicy(CFG), 16, 5, seed, HandcraftedSafety(CFG, 0.0))
        return oracle.risk(q, all_candidates(4))

    a, b = risk(0), risk(0)
    assert np.array_equal(a, b)
    # the padded batch and a smaller one give every row the same estimate (its streams are its own)
    one = OracleRisk(RulePolicy(CFG), 16, 5, 0, HandcraftedSafety(CFG, 0.0)).risk(
        q._replace(envs=q.envs[:3], keys=q.keys[:3], steps=q.steps[:3]), all_candidates(3))
    assert np.array_equal(one, a[:3])


def test_the_oracle_needs_the_simulator():
    q = RiskQuery(np.zeros((1, 1, 20), np.float32), np.zeros((1, 1), np.int64))
    with pytest.raises(ConfigError, match="needs the simulator"):
        OracleRisk(RulePolicy(CFG), 4, 5).risk(q, np.zeros((1, 1), np.int64))


class Table:
    """A fake source with a fixed risk per action (every environment alike); counts its calls."""

    name, horizon, history = "table", 5, 1

    def __init__(self, risk):
        self.table, self.calls = np.asarray(risk, dtype=np.float64), []

    def risk(self, query, candidates):
        self.calls.append(np.asarray(candidates).shape)
        return self.table[candidates]


STATES = np.zeros((1, 20)) + np.r_[3.6, 25.0, [200.0, 0.0, 0.0] * 6]  # an empty road


def test_below_the_threshold_the_action_is_kept_and_only_it_is_scored():
    source = Table([0.1] * 8)
    shield = PredictiveShield(source, 0.5, 1)
    v = shield.pre_action(STATES, np.array([Action.ACCELERATE]))
    assert not v.unsafe[0] and v.replacement[0] == Action.ACCELERATE and source.calls == [(1, 1)]


def test_at_the_threshold_the_allowed_action_of_least_risk_is_executed():
    risk = [0.9, 0.5, 0.2, 0.8, 0.2, 0.6, 0.7, 0.95]
    shield = PredictiveShield(Table(risk), 0.5, 1)
    v = shield.pre_action(STATES, np.array([1]))        # risk 0.5 >= τ: flagged
    assert v.unsafe[0] and v.replacement[0] == 2            # 2 and 4 tie at 0.2: the lower index
    by_index = lambda s, rows: np.arange(8.0)[None] * np.ones((len(s), 1))  # noqa: E731
    prefer = PredictiveShield(Table(risk), 0.5, 1, preference=by_index)
    assert prefer.pre_action(STATES, np.array([1])).replacement[0] == 4   # ties by the agent's Q order
    keep = PredictiveShield(Table([0.9] * 8), 0.5, 1)
    v = keep.pre_action(STATES, np.array([6]))               # all tie: the action about to be executed stays
    assert not v.unsafe[0] and v.replacement[0] == 6


def test_stacked_on_the_handcrafted_shield_it_scores_its_choice_and_keeps_to_what_it_allows():
    sim = scene_sim(Scene(3.6, 30.0, ((12.0, 3.6, 22.0),)))   # closing fast: the rule fails for most actions
    states = sim.current()[1]
    hand = HandcraftedSafety(CFG, 0.0)
    base = hand.pre_action(states, np.array([Action.ACCELERATE]))
    assert base.unsafe[0]
    allowed = ~hand.pre_action(np.repeat(states, 8, axis=0), np.arange(8)).unsafe
    # every action but the one the handcrafted shield picked is riskier, so a flag keeps its choice ...
    risk = np.where(np.arange(8) == base.replacement[0], 0.6, 0.9)
    source = Table(risk)
    v = PredictiveShield(source, 0.5, 1, base=HandcraftedSafety(CFG, 0.0)).pre_action(
        states, np.array([Action.ACCELERATE]))
    assert v.replacement[0] == base.replacement[0] and v.unsafe[0]
    assert source.calls[0] == (1, 1)                       # the base's replacement is what was scored
    # ... and an action the handcrafted shield refuses is never chosen, however low its risk
    refused = int(np.flatnonzero(~allowed)[0])
    low = np.full(8, 0.9)
    low[refused] = 0.0
    v = PredictiveShield(Table(low), 0.5, 1, base=HandcraftedSafety(CFG, 0.0)).pre_action(
        states, np.array([Action.ACCELERATE]))
    assert v.replacement[0] != refused and allowed[v.replacement[0]]


def test_the_threshold_must_be_a_probability():
    for tau in (-0.1, 1.5):
        with pytest.raises(ConfigError, match="risk threshold"):
            PredictiveShield(Table([0.0] * 8), tau, 1)


def test_history_pads_a_new_episode_with_its_first_pair():
    h = History(2, 3)
    h.push_state(np.ones((2, 20)))
    h.set_action(np.array([4, 5]))
    h.push_state(np.full((2, 20), 2.0))
    h.set_action(np.array([1, 1]))
    assert h.states[:, :, 0].tolist() == [[1, 1, 2], [1, 1, 2]]
    assert h.actions.tolist() == [[4, 4, 1], [5, 5, 1]]
    h.reset(np.array([True, False]))
    h.push_state(np.full((2, 20), 3.0))
    assert h.states[0, :, 0].tolist() == [3, 3, 3] and h.states[1, :, 0].tolist() == [1, 2, 3]


def test_shields_are_compared_on_the_same_episodes():
    """Pairing: every shield drives the same seeds, so the episodes' traffic matches one for one."""
    def run(shield):
        return run_episodes(RulePolicy(CFG), 12, CFG, 4, 100, shield=shield).episodes

    base = run(HandcraftedSafety(CFG, 0.0))
    shielded = run(PredictiveShield(point.constant_velocity(CFG, 5), 0.3, 4, HandcraftedSafety(CFG, 0.0)))
    assert len(base) == len(shielded) == 12
    assert sorted(e.n_traffic for e in base) == sorted(e.n_traffic for e in shielded)
    again = run(PredictiveShield(point.constant_velocity(CFG, 5), 0.3, 4, HandcraftedSafety(CFG, 0.0)))
    assert again == shielded                     # and a shield's run is reproducible


def test_the_oracle_shield_runs_inside_a_rollout_deterministically():
    def run():
        oracle = OracleRisk(RulePolicy(CFG), 4, 5, 0, HandcraftedSafety(CFG, 0.0))
        shield = PredictiveShield(oracle, 0.3, 3, HandcraftedSafety(CFG, 0.0))
        return run_episodes(RulePolicy(CFG), 3, CFG, 3, 7, shield=shield).episodes, shield.flagged

    (a, flagged), (b, _) = run(), run()
    assert a == b and flagged > 0


def test_visited_states_are_scored_with_labels_of_what_followed():
    scores = score_visited(RulePolicy(CFG), [point.persistence(CFG, 5), point.constant_velocity(CFG, 5)], 6,
                           CFG, 3, 40, 5, HandcraftedSafety(CFG, 0.0))
    n = len(scores.labels)
    assert n > 100 and set(scores.scores) == {"persistence", "cv"}
    assert all(len(v) == n for v in scores.scores.values())
    assert 0 < scores.labels.mean() < 1 and (scores.labels | ~scores.collision_labels).all()


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped")
def test_the_wrapper_shields_a_gymnasium_env_with_a_predictive_shield():
    from gymnasium.utils.env_checker import check_env

    import safelane  # noqa: F401  (registers the env)

    def make(source):
        env = gym.make("safelane/Highway-v0")
        base = HandcraftedSafety(env.unwrapped.config, 0.0)
        return SafetyShield(env, PredictiveShield(source, 0.3, 1, base))

    check_env(make(point.constant_velocity(CFG, 5)), skip_render_check=True)
    env = make(OracleRisk(RulePolicy(CFG), 4, 5, 0, HandcraftedSafety(CFG, 0.0)))
    env.reset(seed=3)
    flagged = 0
    for _ in range(60):
        _, _, term, trunc, info = env.step(int(Action.ACCELERATE))
        flagged += env.module.last_flagged[0]
        if term or trunc:
            env.reset()
    assert flagged > 0 and "override" in info
