"""Run a stack of identical layers, stored with a leading layer axis, as one `lax.scan`.

openpi stores every per-layer parameter stacked along axis 0 (18 Gemma layers, 27 SigLIP blocks)
and runs them with a scan; a scan also reproduces its bf16 numbers bit for bit where an unrolled
loop does not. A layer module here holds the stacked parameters; `scan_layers` splits it into its
graph and state, scans over the state's leading axis and merges one slice back into a module for
each step, so the layer's `__call__` sees the parameters of one layer. `scan_layer_range`
scans a sub-range of the layers, to run a stack in segments; `take_layers` cuts one layer (or a
sub-range) out of a stack. Both take `unroll=True` to emit the layers as
straight-line code (the serving layout, `ravel_jax.models.serving`).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import nnx


def _maybe_remat(body, remat: bool):
    return jax.checkpoint(body, policy=jax.checkpoint_policies.nothing_saveable) if remat else body


def scan_layers(
    layer_stack: nnx.Module,
    body: Callable[[nnx.Module, Any, Any], tuple[Any, Any]],
    carry: Any,
    xs: Any = None,
    *,
    remat: bool = False,
    unroll: bool = False,
) -> tuple[Any, Any]:
    """`lax.scan` of `body(layer, carry, x) -> (carry, y)` over the layers of `layer_stack`.

    Args:
      layer_stack: a module whose every parameter has the layer axis first.
      body: runs one layer; gets that layer as a module with unstacked parameters.
      carry: the scan carry (e.g. the residual streams).
      xs: per-layer inputs with the layer axis first (e.g. one layer's KV cache), or None.
      remat: rematerialise each layer in the backward pass (saves activation memory in training).
      unroll: emit every layer as straight-line code instead of a loop.
    """
    graphdef, state = nnx.split(layer_stack)

    def step(carry, inputs):
        layer_state, x = inputs
        return body(nnx.merge(graphdef, layer_state), carry, x)

    step = _maybe_remat(step, remat)
    return jax.lax.scan(step, carry, (state, xs), unroll=unroll)


def scan_layer_range(
    layer_stack: nnx.Module,
    body: Callable[[nnx.Module, Any, Any], tuple[Any, Any]],
    carry: Any,
    xs: Any,
    start: int,
    stop: int,
    *,
    remat: bool = False,
    unroll: bool = False,
) -> tuple[Any, Any]:
    """`scan_layers` over layers start..stop-1 of `layer_stack` (and of `xs`) only.

    Each step reads its layer from the whole stack in place, as `scan_layers` does, so no copy
    of the sub-range is made. The carry passes an optimisation barrier on the way in and out:
    XLA inlines a one-step loop, and without the barrier would fuse that layer with its
    neighbours and round differently from the same layer inside a longer scan.
    """
    graphdef, state = nnx.split(layer_stack)

    def step(carry, index):
        def at(leaf):
            return jax.lax.dynamic_index_in_dim(leaf, index, keepdims=False)

        x = None if xs is None else jax.tree.map(at, xs)
        return body(nnx.merge(graphdef, jax.tree.map(at, state)), carry, x)

    step = _maybe_remat(step, remat)
    carry = jax.lax.optimization_barrier(carry)
    carry, ys = jax.lax.scan(step, carry, jnp.arange(start, stop), unroll=unroll)
    return jax.lax.optimization_barrier(carry), ys


def take_layers(layer_stack: nnx.Module, index: int | slice) -> nnx.Module:
    """The layers `index` of `layer_stack`: a slice keeps the layer axis, an int drops it."""
    graphdef, state = nnx.split(layer_stack)
    return nnx.merge(graphdef, jax.tree.map(lambda leaf: leaf[index], state))
