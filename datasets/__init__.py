"""safelane.datasets: versioned rollout datasets (see DESIGN.md section 5)."""
