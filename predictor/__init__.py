"""safelane.predictor: k-step state predictors (see docs/predictor.md)."""
