"""Services the commands share.

Backends (inline, Ray), checkpoints, the stage runner, TensorBoard and the agent run-directory format.
Imports no command module, no stage and no report.
"""
