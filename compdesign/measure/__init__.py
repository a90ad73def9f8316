"""Time-domain virtual experiments and the estimators that turn logs into frequency responses."""
