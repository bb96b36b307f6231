"""Run the examples in the docstrings of the pure helpers."""

import doctest
import importlib

import pytest

MODULES = ["safelane.core.definitions", "safelane.rl.highway.reward", "safelane.rl.highway.safety_rule",
           "safelane.rl.highway.sim", "safelane.rl.agent.evaluation", "safelane.rl.highway.observation",
           "safelane.rl.agent.qnet", "safelane.rl.highway.rng", "safelane.datasets.ids",
           "safelane.datasets.windows", "safelane.rl.agent.ddqn", "safelane.predictor.features",
           "safelane.predictor.baselines", "safelane.predictor.metrics",
           "safelane.training.reports.seed_stats",
           "safelane.core.records", "safelane.core.episode", "safelane.core.checks",
           "safelane.datasets.lifecycle"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name))
    assert result.attempted > 0
    assert result.failed == 0
