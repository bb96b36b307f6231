"""safelane.training: pipelines that join the stages (see DESIGN.md section 7)."""
