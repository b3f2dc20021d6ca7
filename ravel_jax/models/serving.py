"""The serving layout: the same weights arranged for batch-1 latency on a GPU.

Checkpoints, training and the openpi fixtures use openpi's layout, run as a `lax.scan` over
stacked layers. The GPU profile of a rolling step in that form (benchmarks/RESULTS.md) showed
per-layer weight transposes for the q and kv einsums, separate GEMMs for q / kv and for the two
MLP branches, and a loop whose every iteration syncs with the host. `to_serving_layout` keeps the
layers stacked (few arguments per call: per-argument dispatch cost dominated a layout with one
array per layer) but

- fuses q and kv into one [L, D, (N + 2K) H] matrix `qkv_proj` and the MLP branches into one
  [L, D, 2F] matrix `gate_up`, each read by one plain GEMM with no transpose in the program;
- fuses SigLIP's query / key / value into one [L, W, 3NH] matrix `qkv` (with its bias) and
  flattens its output projection to [L, NH, W] (`out_proj`), which the GEMM reads as stored
  (the [L, N, H, W] kernel cost one weight transpose per layer per encode);
- computes SigLIP's patch conv as a GEMM over the image cut into patches (`matrix` [p p 3, W]
  for the HWIO kernel);
- runs both layer stacks unrolled (straight-line code, no loop to sync on), and with them the
  K steps of the synchronous paths (`Pi0.denoise`, `RollingPolicy.synchronous_chunk`).

The layer `__call__` is the same code; `Attention._project`, `FeedForward` and SigLIP's
`MultiHeadDotProductAttention` read the fused matrices when present. One way: parameter
paths change, so keep the checkpoint-layout model for saving.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from flax import nnx

from ravel_jax.models.geglu_gemm import Tiling, interleave_gate_up
from ravel_jax.models import prefix_attention


class Weight(nnx.Module):
    """A bare weight `w` and optionally a bias `b` (a fused q/k/v projection)."""

    def __init__(self, w, b=None):
        self.w = nnx.Param(w)
        if b is not None:
            self.b = nnx.Param(b)


def fuse_projections(layers: nnx.Module) -> nnx.Module:
    """Rearranges a stacked Gemma `Layers` module for serving, in place, and returns it.

    Per expert: q_einsum [L, N, D, H] and kv_einsum [L, 2, K, D, H] become qkv_proj
    [L, D, (N + 2K) H] (columns: q heads, then k, then v); gating_einsum [L, 2, D, F] becomes
    gate_up [L, D, 2F] (columns: gate, then up).
    """
    attn = layers.attn
    for i in range(attn.num_experts):
        suffix = "" if i == 0 else f"_{i}"
        q = getattr(attn, f"q_einsum{suffix}").w[...]
        kv = getattr(attn, f"kv_einsum{suffix}").w[...]
        depth, _, width, _ = q.shape
        qkv = jnp.concatenate(
            [
                q.transpose(0, 2, 1, 3).reshape(depth, width, -1),
                kv.transpose(0, 3, 1, 2, 4).reshape(depth, width, -1),
            ],
            axis=2,
        )
        delattr(attn, f"q_einsum{suffix}")
        delattr(attn, f"kv_einsum{suffix}")
        setattr(attn, f"qkv_proj{suffix}", Weight(qkv))
        mlp = getattr(layers, f"mlp{suffix}")
        gating = mlp.gating_einsum[...]
        mlp.gate_up = nnx.Param(gating.transpose(0, 2, 1, 3).reshape(depth, width, -1))
        del mlp.gating_einsum
    return layers


def fuse_siglip_projections(block: nnx.Module) -> nnx.Module:
    """Rearranges a stacked SigLIP `EncoderBlock` for serving, in place, and returns it.

    query / key / value (kernel [L, W, N, H], bias [L, N, H]) become `qkv` with w [L, W, 3NH]
    and b [L, 3NH] (columns: q, then k, then v); out (kernel [L, N, H, W], bias [L, W]) becomes
    `out_proj` with w [L, NH, W] (rows: heads, then head dims) and the same bias.
    """
    attn = block.MultiHeadDotProductAttention_0
    parts = [attn.query, attn.key, attn.value]
    depth, width = parts[0].kernel.shape[:2]
    w = jnp.concatenate([p.kernel[...].reshape(depth, width, -1) for p in parts], axis=2)
    b = jnp.concatenate([p.bias[...].reshape(depth, -1) for p in parts], axis=1)
    for name in ("query", "key", "value"):
        delattr(attn, name)
    attn.qkv = Weight(w, b)
    out = attn.out
    attn.out_proj = Weight(out.kernel[...].reshape(depth, -1, width), out.bias[...])
    del attn.out
    return block


ATTENTION_IMPLEMENTATIONS = ("xla", "cudnn", "pallas", "pallas_layers")


def set_attention(model, implementation: str, *, interpret: bool = False) -> Any:
    """Sets how every attention of a Pi0 (Gemma's and SigLIP's) is computed, in place; returns
    the model.

    "xla" is openpi's numerics (einsums, float32 softmax in Gemma, activation-dtype softmax in
    SigLIP), the only form that reproduces openpi bit for bit; "cudnn" runs cuDNN's fused
    attention (`jax.nn.dot_product_attention(implementation="cudnn")`, float32 softmax inside
    the kernel, masks as an additive bias), which needs an NVIDIA GPU and rounds differently;
    "pallas" runs Gemma's cached calls (the action expert's rolling and Euler steps) through
    `ravel_jax.models.decode_attention`, two Triton kernels per layer (one split over the keys,
    one joining the splits) that read the prefix cache in place, and everything else as "xla";
    "pallas_layers" runs those cached calls' whole layers as six Pallas kernels each (the same
    attention, and the matrix products with their norms and gated residuals fused in,
    `ravel_jax.models.decode_gemms`; the serving layout only).
    Pallas's Triton backend needs an NVIDIA GPU unless `interpret` runs its interpreter (any
    backend, slow: for checking on the CPU); jax 0.11 marks that backend deprecated.
    """
    if implementation not in ATTENTION_IMPLEMENTATIONS:
        raise ValueError(
            f"attention must be one of {ATTENTION_IMPLEMENTATIONS}, got {implementation!r}"
        )
    model.PaliGemma.llm.layers.attn.implementation = implementation
    model.PaliGemma.llm.layers.attn.interpret = interpret
    siglip_attention = model.PaliGemma.img.Transformer.encoderblock.MultiHeadDotProductAttention_0
    siglip_attention.implementation = implementation
    return model


def set_bias_apart(model, apart: bool) -> Any:
    """Sets whether SigLIP's dense layers add their biases apart from the GEMM
    (`ravel_jax.models.linear.dense`), in place; returns the model. For a prefill compiled with
    cuBLAS GEMMs: at pi0.5 size, folded into cuBLASLt epilogues, the biases cost 216 copies of
    the layers' weight slices per encode (0.70 ms of an H100's 9.9, benchmarks/RESULTS.md)."""
    block = model.PaliGemma.img.Transformer.encoderblock
    block.MultiHeadDotProductAttention_0.bias_apart = apart
    block.MlpBlock_0.Dense_0.bias_apart = apart
    block.MlpBlock_0.Dense_1.bias_apart = apart
    return model


def use_geglu_kernel(model, tiling: Tiling = Tiling()) -> Any:
    """Runs the prefill expert's (expert 0's) gate/up product and GeGLU as one Mosaic GPU
    kernel (`ravel_jax.models.geglu_gemm`; Hopper GPUs) in calls without a cache, in place;
    returns the model. Needs the serving layout: interleaves that expert's `gate_up` columns
    in blocks of `tiling.block` (once; the action expert's stay [gate | up])."""
    mlp = model.PaliGemma.llm.layers.mlp
    if not hasattr(mlp, "gate_up"):
        raise ValueError("use_geglu_kernel needs the serving layout (to_serving_layout) first")
    if mlp.geglu_tiling is not None:
        raise ValueError(f"use_geglu_kernel: the model already runs it, with {mlp.geglu_tiling}")
    mlp.gate_up = nnx.Param(interleave_gate_up(mlp.gate_up[...], tiling.block))
    mlp.geglu_tiling = tiling
    return model


def use_prefix_attention(model, tiling: prefix_attention.Tiling | None = None) -> Any:
    """Runs the prefill's attention (calls without a cache over a `gemma.PrefixMask`) as one
    Mosaic GPU kernel (`ravel_jax.models.prefix_attention`; Hopper GPUs) with `tiling`
    (`prefix_attention.TILING` where None), in place; returns the model. The VLM needs one KV
    head (Gemma 2B's) and a head dim that is a multiple of 64."""
    attn = model.PaliGemma.llm.layers.attn
    vlm = model.config.vlm
    if vlm.num_kv_heads != 1 or vlm.head_dim % 64:
        raise ValueError(
            f"use_prefix_attention: the kernel takes one KV head and a head dim that is a multiple of "
            f"64; the VLM has {vlm.num_kv_heads} KV heads of dim {vlm.head_dim}"
        )
    if attn.prefix_tiling is not None:
        raise ValueError(f"use_prefix_attention: the model already runs it, with {attn.prefix_tiling}")
    attn.prefix_tiling = prefix_attention.TILING if tiling is None else tiling
    return model


def to_serving_layout(model) -> Any:
    """Puts a Pi0's Gemma and SigLIP tower in the serving layout, in place; returns the model.

    The fused matrices are new arrays; the model holds the q / kv / gating weights twice only
    until the caller drops the checkpoint-layout arrays it replaced.
    """
    llm = model.PaliGemma.llm
    if not llm.unroll:
        fuse_projections(llm.layers)
        llm.unroll = True
    tower = model.PaliGemma.img.Transformer
    if not tower.unroll:
        fuse_siglip_projections(tower.encoderblock)
        tower.unroll = True
    embedding = model.PaliGemma.img.embedding
    if not hasattr(embedding, "matrix"):
        kernel = embedding.kernel[...]
        embedding.matrix = nnx.Param(kernel.reshape(-1, kernel.shape[-1]))
        del embedding.kernel
    return model
