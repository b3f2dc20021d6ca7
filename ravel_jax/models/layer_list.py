"""The serving layout of a layer stack: one module per layer instead of parameters stacked on axis 0.

Checkpoints, training and the openpi fixtures use the stacked layout, run as a `lax.scan`. On a
GPU a scan over stacked weights costs, per layer, a dynamic slice (a device copy) of every weight
and a host round trip for the loop condition; at batch 1 a rolling step is dominated by exactly
that. `to_serving_layout` splits each stack into a `LayerList` of per-layer modules, once, so the
layers run as straight-line code reading each weight where it lies. The maths is the same layer
`__call__`; only the program around it and the layout of the projection weights change.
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


def fuse_projections(layer: nnx.Module) -> nnx.Module:
    """Rearranges one Gemma layer (unstacked) for serving, in place: per expert, q and kv become
    one [D, (N + 2K) H] matrix `qkv_proj`, the MLP's two branches one [D, 2F] matrix `gate_up`.

    The same numbers, laid out so that each projection is one plain GEMM with no weight
    transpose in the program (the GPU profile showed a transpose of q's and kv's weights in
    every layer of every step).
    """
    attn = layer.attn
    for i in range(attn.num_experts):
        suffix = "" if i == 0 else f"_{i}"
        q = getattr(attn, f"q_einsum{suffix}").w[...]
        kv = getattr(attn, f"kv_einsum{suffix}").w[...]
        n, d, h = q.shape
        qkv = jnp.concatenate(
            [q.transpose(1, 0, 2).reshape(d, -1), kv.transpose(2, 0, 1, 3).reshape(d, -1)], axis=1
        )
        delattr(attn, f"q_einsum{suffix}")
        delattr(attn, f"kv_einsum{suffix}")
        setattr(attn, f"qkv_proj{suffix}", _Weight(qkv))
        mlp = getattr(layer, f"mlp{suffix}")
        gating = mlp.gating_einsum[...]
        mlp.gate_up = nnx.Param(gating.transpose(1, 0, 2).reshape(gating.shape[1], -1))
        del mlp.gating_einsum
    return layer


class _Weight(nnx.Module):
    def __init__(self, w):
        self.w = nnx.Param(w)


def to_serving_layout(model) -> Any:
    """Puts a Pi0 in the serving layout, in place, and returns it: Gemma layers and SigLIP blocks
    as LayerLists, each Gemma layer's projections fused (`fuse_projections`).

    One way: the arrays are rearranged copies, and parameter paths change (`layers/layers/<i>/
    attn/qkv_proj/w`, ...), so keep the checkpoint-layout model for saving. It holds the layer
    weights twice only until the caller drops the original.
    """
    llm, vision = model.PaliGemma.llm, model.PaliGemma.img.Transformer
    if not isinstance(llm.layers, LayerList):
        llm.layers = unstack(llm.layers)
        for layer in llm.layers.layers:
            fuse_projections(layer)
    if not isinstance(vision.encoderblock, LayerList):
        vision.encoderblock = unstack(vision.encoderblock)
    return model
