"""safelane.predictor: k-step state predictors (see DESIGN.md section 6)."""
