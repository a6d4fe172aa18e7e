"""Hyperparameter files of `coalenv train`, one per algorithm, keyed by env id."""
