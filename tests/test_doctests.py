"""Run the examples in the docstrings of the pure helpers."""

import doctest
import importlib

import pytest

MODULES = ["safelane.rl.definitions", "safelane.rl.reward", "safelane.rl.safety_rule",
           "safelane.rl.sim", "safelane.rl.evaluation", "safelane.rl.observation",
           "safelane.rl.qnet", "safelane.rl.rng", "safelane.datasets.ids", "safelane.datasets.windows",
           "safelane.rl.ddqn", "safelane.predictor.features", "safelane.predictor.baselines",
           "safelane.predictor.metrics"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name))
    assert result.attempted > 0
    assert result.failed == 0
