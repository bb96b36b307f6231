"""safelane.training: pipelines that join the stages (see docs/architecture.md)."""
