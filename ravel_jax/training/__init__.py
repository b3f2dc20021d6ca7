"""Streaming-aligned training (paper section 3.3): objective, train state, step, sharding, data,
checkpoints. The library side of the `ravel-train` program (`train/cli.py`)."""
