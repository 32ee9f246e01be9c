"""Torch models, datasets, annotation, training and metrics (no Drake imports here)."""
