"""ravel-jax: RAVEL rolling asynchronous inference on openpi-compatible pi0 / pi0.5 (JAX, Flax NNX)."""

from ravel_jax.config import Pi0Config, fixture_config
from ravel_jax.policy import Policy, bundled_checkpoint, load_policy

__all__ = ["Pi0Config", "Policy", "bundled_checkpoint", "fixture_config", "load_policy"]
