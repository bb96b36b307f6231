"""safelane.rl.highway: the three-lane highway (simulator, kernels, env, observation, reward, rule).

Importing this package imports nothing heavy; :mod:`safelane.rl.highway.env` registers the gymnasium
env ``safelane/Highway-v0`` when it is imported.
"""
