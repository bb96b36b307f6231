"""safelane.datasets: versioned rollout datasets (see docs/datasets.md)."""
