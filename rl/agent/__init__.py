"""safelane.rl.agent: the DDQN agent (Q-network, replay, trainer), safety modules, evaluation, recording."""
