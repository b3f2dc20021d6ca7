"""ravel-jax: RAVEL rolling asynchronous inference on openpi-compatible pi0 / pi0.5 (JAX, Flax NNX).

The top-level names load lazily, so `import ravel_jax.rolling` (say, on an inference host) does
not import the checkpoint stack (orbax, tensorstore) or the tokenizer.
"""

import importlib

_EXPORTS = {
    "Pi0Config": "ravel_jax.config",
    "fixture_config": "ravel_jax.config",
    "Policy": "ravel_jax.policy",
    "bundled_checkpoint": "ravel_jax.policy",
    "load_policy": "ravel_jax.policy",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'ravel_jax' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
