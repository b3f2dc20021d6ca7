"""`ravel-convert`: weight conversion between openpi JAX checkpoints and PyTorch (openpi / LeRobot)."""
