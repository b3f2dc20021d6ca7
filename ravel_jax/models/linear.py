"""Dense layers with openpi's dtype rules, and the initialisers the models share.

Two rules occur in openpi and both are needed to reproduce its numbers:

- `dtype=None` (openpi's `nnx.Linear`, used by the action heads and time MLPs): input, kernel and
  bias are promoted to their common dtype, so an f32 input against bf16 weights computes in f32.
- `dtype=<activation dtype>` (flax `nn.Dense(dtype=...)`, used inside SigLIP and adaRMS): input,
  kernel and bias are cast to that dtype first.

Parameters may carry leading stacked-layer axes; `Dense.__call__` then runs on the slice that
`lax.scan` hands it (see `ravel_jax.models.scan`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

Array = jax.Array


def lecun_normal(rngs: nnx.Rngs, shape: tuple[int, ...], fan_in: int) -> Array:
    """Truncation-free LeCun normal over an arbitrary (possibly stacked) shape."""
    return jax.random.normal(rngs.params(), shape, jnp.float32) * (1.0 / fan_in) ** 0.5


def zeros(shape: tuple[int, ...]) -> Array:
    return jnp.zeros(shape, jnp.float32)


def compute_dtype(dtype, *arrays: Array):
    """The dtype a layer computes in: `dtype` if given, else the promotion of its operands."""
    return jnp.dtype(dtype) if dtype is not None else jnp.result_type(*arrays)


def dense(x: Array, kernel: Array, bias: Array, dtype=None, *, bias_apart: bool = False) -> Array:
    """`x @ kernel + bias` under openpi's dtype rules (module docstring): x [..., in], kernel
    [in, out], bias [out]; `dtype` the compute dtype, or None to promote.

    `bias_apart` puts an optimization barrier between the product and the bias, so that XLA's
    GPU compiler cannot fold the bias (and a following GELU) into a cuBLASLt epilogue: a cuBLAS
    GEMM with an epilogue has its slice of a stacked kernel copied out first, one without reads
    the slice in place (dynamic-slice fusion), and the bias joins the next elementwise kernel.
    The product is then rounded to `dtype` before the bias is added, as the expression says.
    """
    dtype = compute_dtype(dtype, x, kernel, bias)
    y = jnp.dot(x.astype(dtype), kernel.astype(dtype))
    if bias_apart:
        y = jax.lax.optimization_barrier(y)
    return y + bias.astype(dtype)


class Dense(nnx.Module):
    """`y = x @ kernel + bias`; kernel [*stack, in, out], bias [*stack, out].

    Args:
      dtype: the compute dtype, or None to promote (see the module docstring).
      zero_init: start kernel and bias at zero (openpi's SigLIP head, adaRMS, our new layers).
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        rngs: nnx.Rngs,
        stack: tuple[int, ...] = (),
        dtype=None,
        zero_init: bool = False,
    ):
        shape = (*stack, in_features, out_features)
        self.kernel = nnx.Param(zeros(shape) if zero_init else lecun_normal(rngs, shape, in_features))
        self.bias = nnx.Param(zeros((*stack, out_features)))
        self.dtype = dtype
        self.bias_apart = False  # see `dense`; `ravel_jax.models.serving.set_bias_apart`

    def __call__(self, x: Array, dtype=None) -> Array:
        """x [..., in] -> [..., out]; `dtype` overrides the layer's compute dtype for this call."""
        return dense(x, self.kernel[...], self.bias[...], dtype or self.dtype, bias_apart=self.bias_apart)
