"""safelane.rl: the highway and the agent that drives it.

- :mod:`safelane.rl.highway` — the batched simulator and its kernels, the gymnasium envs, the
  observation, reward and safety rule, and the scripted policies.
- :mod:`safelane.rl.agent` — the DDQN, its Q-network and replay buffers, the trainer, the safety
  modules, evaluation and episode recording.

Importing this package (or :mod:`safelane.rl.highway`) has no side effects: it imports neither
gymnasium nor the simulator. The env is registered as ``safelane/Highway-v0`` by
``import safelane.rl.highway.env``, or with nothing imported by naming the module in the id::

    env = gymnasium.make("safelane.rl.highway.env:safelane/Highway-v0")
"""
