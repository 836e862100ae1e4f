"""Training scripts of mpskills: one CLI per experiment, sharing `train.common`."""
