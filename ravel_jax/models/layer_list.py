"""The serving layout of a layer stack: one module per layer instead of parameters stacked on axis 0.

Checkpoints, training and the openpi fixtures use the stacked layout, run as a `lax.scan`. On a
GPU a scan over stacked weights costs, per layer, a dynamic slice (a device copy) of every weight
and a host round trip for the loop condition; at batch 1 a rolling step is dominated by exactly
that. `to_serving_layout` splits each stack into a `LayerList` of per-layer modules, once, so the
layers run as straight-line code reading each weight where it lies. The maths is the same layer
`__call__`; only the program around it changes.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import nnx


class LayerList(nnx.Module):
    """A stack's layers as separate modules (`layers[i]` holds layer i's unstacked parameters)."""

    def __init__(self, layers: list[nnx.Module]):
        self.layers = nnx.List(layers)

    def __len__(self) -> int:
        return len(self.layers)


def unstack(layer_stack: nnx.Module) -> LayerList:
    """Copies a stacked-parameter module into a LayerList (the stack itself is left unchanged)."""
    graphdef, state = nnx.split(layer_stack)
    depth = jax.tree.leaves(state)[0].shape[0]
    return LayerList(
        [nnx.merge(graphdef, jax.tree.map(lambda a, i=i: a[i], state)) for i in range(depth)]
    )


def run_unrolled(
    layer_list: LayerList,
    body: Callable[[nnx.Module, Any, Any], tuple[Any, Any]],
    carry: Any,
    xs: Any = None,
) -> tuple[Any, Any]:
    """`scan_layers`' contract on a LayerList: a Python loop, ys stacked on a new axis 0."""
    ys = []
    for i, layer in enumerate(layer_list.layers):
        x = None if xs is None else jax.tree.map(lambda a, i=i: a[i], xs)
        carry, y = body(layer, carry, x)
        ys.append(y)
    return carry, jax.tree.map(lambda *leaves: jnp.stack(leaves), *ys)


def to_serving_layout(model) -> Any:
    """Puts a Pi0's Gemma layers and SigLIP blocks in the serving layout, in place; returns it.

    The per-layer weights are copies, so the model holds both layouts only until the stacked
    arrays it replaced are dropped. Parameter paths change (`layers/layers/<i>/...`): convert
    back with `to_stacked_layout` before saving a checkpoint.
    """
    llm, vision = model.PaliGemma.llm, model.PaliGemma.img.Transformer
    if not isinstance(llm.layers, LayerList):
        llm.layers = unstack(llm.layers)
    if not isinstance(vision.encoderblock, LayerList):
        vision.encoderblock = unstack(vision.encoderblock)
    return model


def restack(layer_list: LayerList) -> nnx.Module:
    """The inverse of `unstack`: one module with parameters stacked on axis 0."""
    graphdef, _ = nnx.split(layer_list.layers[0])
    states = [nnx.split(layer)[1] for layer in layer_list.layers]
    return nnx.merge(graphdef, jax.tree.map(lambda *a: jnp.stack(a), *states))


def to_stacked_layout(model) -> Any:
    """Puts a model in serving layout back into the checkpoint (stacked) layout, in place."""
    llm, vision = model.PaliGemma.llm, model.PaliGemma.img.Transformer
    if isinstance(llm.layers, LayerList):
        llm.layers = restack(llm.layers)
    if isinstance(vision.encoderblock, LayerList):
        vision.encoderblock = restack(vision.encoderblock)
    return model
