"""The PID Lagrangian: worked numbers, a problem with a known answer, and the trainer's use of it."""

import numpy as np
import pytest

from safelane.core.errors import ConfigError
from safelane.rl.agent.config import LagrangianConfig
from safelane.rl.agent.lagrangian import PIDLagrangian


def test_the_first_update_worked_out():
    # cost 20 against a limit of 5: delta 15; I = 0.001 + 0.01 * 15 = 0.151; P = 0.05 * 15 = 0.75;
    # D_cost = 0.05 * 20 = 1, D = 1 - 0 = 1; lambda = 0.1 * 0.75 + 0.151 + 0.01 * 1 = 0.236
    pid = PIDLagrangian(2, LagrangianConfig(cost_limit=5.0), np.array([True, False]))
    pid.update(np.array([True, True]), np.array([20.0, 20.0]))
    assert pid.multiplier[0] == pytest.approx(0.236)
    assert pid.multiplier[1] == 0.0  # an agent without the constraint keeps lambda = 0


def test_the_derivative_compares_with_the_smoothed_cost_d_delay_updates_ago():
    # OmniSafe keeps a deque (maxlen d_delay) that starts as [0.0]: with d_delay 2 the second
    # update still compares with 0, the third with the first update's smoothed cost
    cfg = LagrangianConfig(cost_limit=0.0, kp=0.0, ki=0.0, kd=1.0, d_delay=2, multiplier_init=0.0,
                           d_ema_alpha=0.5)
    pid = PIDLagrangian(1, cfg, np.array([True]))
    lam = []
    for cost in (4.0, 4.0, 4.0):
        pid.update(np.array([True]), np.array([cost]))
        lam.append(float(pid.multiplier[0]))
    # smoothed costs 2, 3, 3.5; derivatives 2 - 0, 3 - 0, 3.5 - 2
    assert lam == pytest.approx([2.0, 3.0, 1.5])


def test_the_multiplier_settles_where_the_constraint_holds_with_equality():
    # a learner whose episodic cost falls linearly with lambda: J_c(lambda) = max(0, 30 - 10 lambda).
    # With a limit of 10 the constraint binds at lambda* = 2, where J_c = 10.
    pid = PIDLagrangian(1, LagrangianConfig(cost_limit=10.0), np.array([True]))
    for _ in range(3000):
        cost = max(0.0, 30.0 - 10.0 * pid.multiplier[0])
        pid.update(np.array([True]), np.array([cost]))
    assert pid.multiplier[0] == pytest.approx(2.0, abs=0.02)
    # a constraint that never binds drives lambda to 0 and keeps it there
    slack = PIDLagrangian(1, LagrangianConfig(cost_limit=50.0), np.array([True]))
    for _ in range(200):
        slack.update(np.array([True]), np.array([max(0.0, 30.0 - 10.0 * slack.multiplier[0])]))
    assert slack.multiplier[0] == 0.0


def test_the_multiplier_is_clipped_and_the_config_is_checked():
    pid = PIDLagrangian(1, LagrangianConfig(cost_limit=0.0, ki=1.0, multiplier_max=3.0), np.array([True]))
    for _ in range(10):
        pid.update(np.array([True]), np.array([100.0]))
    assert pid.multiplier[0] == 3.0
    with pytest.raises(ConfigError, match="cost_limit"):
        LagrangianConfig(cost_limit=-1.0)
    with pytest.raises(ConfigError, match="p_ema_alpha"):
        LagrangianConfig(p_ema_alpha=1.0)


def test_lagrangian_agents_learn_from_the_penalised_reward_and_log_the_multiplier():
    from safelane.rl.agent.config import AgentSpec, DDQNConfig, SafetyConfig
    from safelane.rl.agent.trainer import DDQNTrainer
    from safelane.rl.highway.config import HighwayConfig

    ddqn = DDQNConfig(learning_starts=50, buffer_size=2000, collision_buffer_size=200)
    trainer = DDQNTrainer([AgentSpec(0, "lagrangian"), AgentSpec(0, "none")], HighwayConfig(), ddqn,
                          SafetyConfig(), episodes=6, eval_every=100, eval_episodes=2,
                          lagrangian=LagrangianConfig(cost_limit=0.0))
    logs = []
    while not trainer.done:
        logs += trainer.step()[0]
    lag = [e for e in logs if e.variant == "lagrangian"]
    none = [e for e in logs if e.variant == "none"]
    assert sum(e.cost for e in lag) > 0 and lag[-1].lagrange_multiplier > 0
    assert all(e.lagrange_multiplier == 0.0 for e in none)
    assert not trainer.dual.any()  # neither is shielded
    # the same seed, traffic and (nearly random) actions: the losses differ once lambda > 0 enters the
    # lagrangian's targets
    lag_loss, none_loss = ([e.mean_loss for e in x if np.isfinite(e.mean_loss)] for x in (lag, none))
    assert lag_loss and lag_loss != none_loss
    arrays = trainer.arrays()
    assert arrays["lagrange.multiplier"][0] == lag[-1].lagrange_multiplier


def test_train_agent_lagrangian_reports_like_omnisafe_and_plots_the_constraint(tmp_path, capsys):
    import json

    from safelane import cli

    run = tmp_path / "lag"
    code = cli.main(["train-agent", "--safety", "lagrangian", "--cost-limit", "1.5", "--episodes", "6",
                     "--eval-every", "3", "--eval-episodes", "2", "--run-dir", str(run), "--no-progress",
                     "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    c = summary["constraint"]
    assert c["cost_limit"] == 1.5 and c["last_episodes"] == 6
    rows = (run / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    costs = [float(r.split(",")[header.index("cost")]) for r in rows[1:]]
    lengths = [int(r.split(",")[header.index("length")]) for r in rows[1:]]
    assert c["cost_rate"] == pytest.approx(sum(costs) / sum(lengths))
    assert (run / "constraint.png").stat().st_size > 0
    config = json.loads((run / "config.json").read_text())
    assert config["lagrangian"]["cost_limit"] == 1.5
    # the constraint's options belong to lagrangian only
    assert cli.main(["train-agent", "--safety", "none", "--cost-limit", "3", "--episodes", "2",
                     "--run-dir", str(tmp_path / "x"), "--no-progress"]) == 2
    assert "only used with safety 'lagrangian'" in capsys.readouterr().err
