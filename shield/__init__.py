"""The shield room: every runtime safety check beyond the handcrafted rule, in one package.

- :mod:`~safelane.shield.specs`: the registry of built-in risk sources and the shield grammar
  (``none``, ``handcrafted``, ``SOURCE@TAU``, ``handcrafted+SOURCE@TAU``), parsed and checked without
  loading anything;
- :mod:`~safelane.shield.build`: a spec to a runtime module (the one walk from the command line);
- :mod:`~safelane.shield.query`: the risk-source protocol and the window a source sees;
- :mod:`~safelane.shield.sources`: the built-in sources, one module each, and a user's own;
- :mod:`~safelane.shield.predictive`: the predictive shield (least-risk replacement);
- :mod:`~safelane.shield.learned`: the paper's dynamically-learned safety module (training);
- :mod:`~safelane.shield.oracle_signal`, :mod:`~safelane.shield.scoring`, :mod:`~safelane.shield.user_module`,
  :mod:`~safelane.shield.wrappers`: the oracle's training signal, scoring sources on visited states, a
  user's safety module, and the gymnasium wrapper.

It sits between ``predictor`` and ``training``: it needs the simulator and the predictor; the trainer
(``rl.agent``) sees only the ``SafetyModule`` protocol of :mod:`safelane.rl.agent.safety`, where the
paper's handcrafted rule also stays (docs/architecture.md).
"""
