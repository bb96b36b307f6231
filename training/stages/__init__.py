"""The pipeline's stages.

One module each (train an agent, collect, evaluate, fit a predictor) with its typed config: what a command
runs and what ``reproduce`` and ``iterate`` compose. Imports no command module.
"""
