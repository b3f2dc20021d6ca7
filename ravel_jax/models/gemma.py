"""Gemma with two experts sharing one attention: the VLM (expert 0) and the action expert (expert 1).

Axis letters: B batch, T query length, S key length, N query heads, K kv heads, G = N / K query
heads per kv head, H head dim, D model width (per expert), F MLP width, L layers.

Each expert has its own weights (openpi names the action expert's with a `_1` suffix) and sees
its own tokens; in every layer the q, k and v of both experts are concatenated along the sequence
and attend together under one mask. Parameter names and stacked layouts are openpi's
(`PaliGemma/llm/...`).

Numerics follow openpi's `gemma.py`: RMSNorm variance in float32, eps 1e-6, multiplier
(1 + scale); adaRMS (pi0.5's action expert) modulates with (scale, shift, gate) from a Dense of
the conditioning, which may be one vector per sequence [B, C] or one per token [B, T, C]; RoPE
(split halves, base 10000) in float32 before caching k; q scaled by H^-0.5 after RoPE; logits in
float32, masked with -2.3819763e38, softmax in float32, probabilities cast back.

The KV cache is `KVCache(kv)`, keys and values stacked in one array [L, B, 2, S, K, H] in the
activation dtype, k after RoPE.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ravel_jax.config import GemmaConfig
from ravel_jax.models.decode_attention import MASK_VALUE, decode_attention, decode_attention_qkv
from ravel_jax.models.geglu_gemm import geglu_gemm, split_interleaved
from ravel_jax.models.decode_gemms import (
    LAYER_TILINGS, RMS_EPS, ROPE_MAX_WAVELENGTH, Rope, matmul_residual, norm_matmul, split_counters,
)
from ravel_jax.models.linear import Dense, lecun_normal, zeros
from ravel_jax.models.prefix_attention import prefix_attention
from ravel_jax.models.scan import scan_layer_range, scan_layers, take_layers
from ravel_jax.models.spare_products import SpareProduct

Array = jax.Array


class KVCache(NamedTuple):
    """Keys and values stacked: kv [*L, B, 2, S, K, H] (index 0 of the 2: k, after RoPE; 1: v),
    with a leading layer axis L for a whole stack and none inside one layer.

    One array rather than two because a cached call joins its own keys and values to the cache,
    and XLA joins a stacked pair in one kernel (a multi-output fusion whose halves cuDNN reads as
    they are), where two arrays take two kernels: 18 launches fewer per rolling step at pi0.5
    size with cuDNN attention (benchmarks/RESULTS.md).
    """

    kv: Array

    @classmethod
    def stack(cls, k: Array, v: Array) -> "KVCache":
        """The cache of k, v [*L, B, S, K, H]."""
        return cls(jnp.stack([k, v], axis=-4))

    @property
    def k(self) -> Array:
        """[*L, B, S, K, H], after RoPE."""
        return self.kv[..., 0, :, :, :]

    @property
    def v(self) -> Array:
        """[*L, B, S, K, H]."""
        return self.kv[..., 1, :, :, :]


class PrefixMask(NamedTuple):
    """The attention mask of a prefix that attends bidirectionally (openpi's prefix-LM prefix,
    every ar flag off): query t sees key s iff valid[t] and valid[s], kept as the tokens'
    validity valid [B, T] so that the prefill's attention kernel (`prefix_attention`) can read
    it. `dense()` is the [B, T, T] mask of `pi0.make_attn_mask`."""

    valid: Array

    def dense(self) -> Array:
        return self.valid[:, :, None] & self.valid[:, None, :]


class LayerCache(NamedTuple):
    """One layer's view of a stacked cache: `stack` [L, B, 2, S, K, H] (a `KVCache`'s kv) and
    `layer`, the index of the layer (an int32 scalar, traced inside a layer scan).

    The layers get the whole stack and their index rather than their slice, so that a kernel
    can read its layer in place: XLA copies a slice out for a custom call's operand (18 copies
    of 1 MB per rolling step at pi0.5 size with the Pallas decode attention).
    """

    stack: Array
    layer: Array

    def at_layer(self) -> KVCache:
        """The layer's KVCache, kv [B, 2, S, K, H] (a slice XLA reads in place for its own ops)."""
        return KVCache(jax.lax.dynamic_index_in_dim(self.stack, self.layer, keepdims=False))


class Modulation(NamedTuple):
    """One expert's adaRMS modulations (scale, shift, gate concatenated, 3D wide): its layers'
    pre_attention and pre_ffw [L, *lead, 3D] and its final norm's final [*lead, 3D], where lead
    is the conditioning's leading axes ([B], [B, T], or the rows of a precomputed table)."""

    pre_attention: Array
    pre_ffw: Array
    final: Array


class AheadModulations(NamedTuple):
    """An adaRMS expert's modulations as the pallas_layers layers make them, on their kernels'
    spare programs (`ravel_jax.models.spare_products`): `rows` the conditioning [B * T, C] in
    the activation dtype, and the pre-attention and pre-ffw norms' Dense stacks (kernel
    [L, C, 3D], bias [L, 3D]). Layer l's q/k/v projection makes its pre-ffw modulation, its
    output projection layer l + 1's pre-attention one (`Layers.cached_layer`)."""

    rows: Array
    attention_kernel: Array
    attention_bias: Array
    ffw_kernel: Array
    ffw_bias: Array


class CachedModulation(NamedTuple):
    """A pallas_layers layer's modulation rows: the (pre-attention, pre-ffw) stacks [L, B * T,
    3D] with `ahead` None; or, with `ahead`, this layer's pre-attention rows [B * T, 3D] (its
    pre-ffw rows None, made by its q/k/v projection)."""

    attention: Array
    ffw: Array | None
    ahead: AheadModulations | None = None


def rms_normalize(x: Array) -> Array:
    """x / sqrt(mean(x^2) + eps), computed in float32; returns float32."""
    var = jnp.mean(jnp.square(x.astype(jnp.float32)), axis=-1, keepdims=True)
    return x * jax.lax.reciprocal(jnp.sqrt(var + RMS_EPS))


class RMSNorm(nnx.Module):
    """Plain RMSNorm with multiplier (1 + scale); scale [*stack, D]. Returns (y, gate=None)."""

    def __init__(self, width: int, stack: tuple[int, ...] = ()):
        self.scale = nnx.Param(zeros((*stack, width)))

    def modulation(self, cond: Array | None, dtype, *, bias: bool = True) -> None:
        if cond is not None:
            raise ValueError("RMSNorm takes no conditioning; this expert was built without adaRMS")
        return None

    def __call__(self, x: Array, modulation: None = None) -> tuple[Array, None]:
        return (rms_normalize(x) * (1 + self.scale[...])).astype(x.dtype), None


class AdaRMSNorm(nnx.Module):
    """Adaptive RMSNorm: (scale, shift, gate) = Dense_0(cond); y = n * (1 + scale) + shift.

    `cond` is [B, C] (one vector per sequence, openpi's form) or [B, T, C] (one per token, the
    rolling buffer's form). The modulation Dense runs in x's dtype; y is formed in float32 and
    cast to x's dtype; the gate [B, 1 or T, D] multiplies the residual branch.

    The modulation depends on the conditioning only, so `Gemma` computes it for every layer of
    a stack in one batched GEMM before the layers run (`modulation`), and each layer's norm
    takes its slice (`__call__`). A cached call of the pallas_layers layers instead has each
    layer's kernels make it on their spare programs (`AheadModulations`).
    """

    def __init__(self, width: int, cond_width: int, *, rngs: nnx.Rngs, stack: tuple[int, ...] = ()):
        self.Dense_0 = Dense(cond_width, 3 * width, rngs=rngs, stack=stack, zero_init=True)

    def modulation(self, cond: Array | None, dtype, *, bias: bool = True) -> Array:
        """Dense_0(cond) in `dtype`: [*stack, *cond.shape[:-1], 3D] (all layers of a stack at once).

        bias=False leaves out Dense_0's bias: the Dense is then linear in cond, which is what
        lets a precomputed table hold the time and offset parts apart
        (`ravel_jax.rolling.ModulationTable`)."""
        if cond is None:
            raise ValueError("adaRMS needs a conditioning vector (the flow-time embedding)")
        kernel = self.Dense_0.kernel[...].astype(dtype)
        cond = cond.astype(dtype)
        if kernel.ndim == 2:
            out = jnp.dot(cond, kernel)
        else:
            # Stacked [L, C, 3D]: a GEMM batched over layers reads the stack in place.
            depth, width = kernel.shape[0], cond.shape[-1]
            rows = jnp.broadcast_to(cond.reshape(1, -1, width), (depth, cond.size // width, width))
            out = jax.lax.dot_general(rows, kernel, (((2,), (1,)), ((0,), (0,))))
            out = out.reshape(depth, *cond.shape[:-1], kernel.shape[-1])
        if not bias:
            return out
        b = self.Dense_0.bias[...].astype(dtype)
        return out + b.reshape(b.shape[:-1] + (1,) * (cond.ndim - 1) + b.shape[-1:])

    def __call__(self, x: Array, modulation: Array | None) -> tuple[Array, Array]:
        """x [B, T, D], modulation [B, 3D] or [B, T, 3D] (one layer's) -> (y, gate)."""
        if modulation is None:
            raise ValueError("adaRMS needs a conditioning vector (the flow-time embedding)")
        if modulation.ndim == 2:
            modulation = modulation[:, None, :]
        scale, shift, gate = jnp.split(modulation, 3, axis=-1)
        y = rms_normalize(x) * (1 + scale) + shift
        return y.astype(x.dtype), gate


def make_norm(width: int, adaptive: bool, cond_width: int, rngs, stack=()):
    return AdaRMSNorm(width, cond_width, rngs=rngs, stack=stack) if adaptive else RMSNorm(width, stack)


class Einsum(nnx.Module):
    """A weight `w` applied with a fixed einsum equation, cast to the input's dtype."""

    def __init__(self, shape: tuple[int, ...], fan_in: int, *, rngs: nnx.Rngs):
        self.w = nnx.Param(lecun_normal(rngs, shape, fan_in))

    def __call__(self, equation: str, x: Array) -> Array:
        return jnp.einsum(equation, x, self.w[...].astype(x.dtype))


def apply_rope(x: Array, positions: Array) -> Array:
    """Rotary embedding, split-halves form. x [B, T, N, H], positions [B, T] int."""
    head_dim = x.shape[-1]
    exponents = (2.0 / head_dim) * jnp.arange(head_dim // 2, dtype=jnp.float32)
    timescale = ROPE_MAX_WAVELENGTH**exponents
    # radians: [B, T, 1, H/2]
    radians = (positions[..., None] / timescale)[..., None, :]
    sin, cos = jnp.sin(radians), jnp.cos(radians)
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)


def einsum_attention(q: Array, k: Array, v: Array, mask: Array, *, token_major: bool = False) -> Array:
    """openpi's attention: q [B, T, N, H] (RoPE applied, scaled), k and v [B, S, K, H], mask
    [B, T, S] -> [B, T, N, H]; logits and softmax in float32, probabilities cast to k's dtype.

    `token_major` (the serving layout's) orders each KV head's query rows (T, G), as q stores
    them, instead of openpi's (G, T): the same products and softmax. With one KV head (Gemma
    2B's) both products are then plain GEMMs over [T * G, H] rows, the softmax runs along
    contiguous keys, and the output is already [B, T, N, H]: the deviceless H100 compile of a
    prefill layer has no transpose left (openpi's order made XLA write the PV product as
    [H, G * T] and transpose it, 4 MB each way)."""
    b, t, n, h = q.shape
    q = q.reshape(b, t, k.shape[2], n // k.shape[2], h)
    # logits, probs: [B, K, G, T, S], or [B, K, T, G, S] token-major
    rows = "TG" if token_major else "GT"
    logits = jnp.einsum(f"BTKGH,BSKH->BK{rows}S", q, k, preferred_element_type=jnp.float32)
    row_mask = mask[:, None, :, None, :] if token_major else mask[:, None, None, :, :]
    logits = jnp.where(row_mask, logits, MASK_VALUE)
    probs = jax.nn.softmax(logits, axis=-1).astype(k.dtype)
    if token_major:
        encoded = jnp.moveaxis(jnp.einsum("BKTGS,BSKH->BKTGH", probs, v), 1, 2)
    else:
        encoded = jnp.einsum("BKGTS,BSKH->BTKGH", probs, v)
    return encoded.reshape(b, t, n, h)


class Attention(nnx.Module):
    """The shared attention; `q_einsum`/`kv_einsum`/`attn_vec_einsum` per expert (`_1`: expert 1)."""

    def __init__(self, configs: Sequence[GemmaConfig], *, rngs: nnx.Rngs):
        for i, c in enumerate(configs):
            suffix = "" if i == 0 else f"_{i}"
            stack = (c.depth,)
            q = Einsum((*stack, c.num_heads, c.width, c.head_dim), c.width, rngs=rngs)
            kv = Einsum((*stack, 2, c.num_kv_heads, c.width, c.head_dim), c.width, rngs=rngs)
            out = Einsum(
                (*stack, c.num_heads, c.head_dim, c.width), c.num_heads * c.head_dim, rngs=rngs
            )
            setattr(self, f"q_einsum{suffix}", q)
            setattr(self, f"kv_einsum{suffix}", kv)
            setattr(self, f"attn_vec_einsum{suffix}", out)
        self.num_experts = len(configs)
        self.num_kv_heads = configs[0].num_kv_heads
        self.head_dim = configs[0].head_dim
        # "xla": openpi's einsum-and-softmax numerics; "cudnn": cuDNN's fused attention kernel;
        # "pallas": cached calls through `decode_attention`; "pallas_layers": cached calls'
        # whole layers as Pallas kernels (`Layers.cached_layer`) (all GPU only;
        # `ravel_jax.models.serving.set_attention`). `interpret` runs Pallas's interpreter.
        self.implementation = "xla"
        self.interpret = False
        # A `prefix_attention.Tiling`: calls without a cache given a `PrefixMask` run their
        # attention as that Mosaic GPU kernel (`serving.use_prefix_attention`; with `interpret`,
        # in the form Pallas's GPU interpreter runs); None: as above.
        self.prefix_tiling = None

    def _project(self, i: int, x: Array) -> tuple[Array, Array, Array]:
        """q [B, T, N, H], k and v [B, T, K, H] of expert i's tokens x [B, T, D].

        In the serving layout (`ravel_jax.models.serving`) the three projections are one
        matrix `qkv_proj` [D, (N + 2K) H]; in openpi's layout they are `q_einsum` [N, D, H] and
        `kv_einsum` [2, K, D, H].
        """
        suffix = "" if i == 0 else f"_{i}"
        if hasattr(self, f"qkv_proj{suffix}"):
            b, t, _ = x.shape
            qkv = getattr(self, f"qkv_proj{suffix}")
            y = jnp.dot(x, qkv.w[...].astype(x.dtype)).reshape(b, t, -1, self.head_dim)
            n = y.shape[2] - 2 * self.num_kv_heads
            return y[:, :, :n], *jnp.split(y[:, :, n:], 2, axis=2)
        q = getattr(self, f"q_einsum{suffix}")("BTD,NDH->BTNH", x)
        k, v = getattr(self, f"kv_einsum{suffix}")("BSD,CKDH->CBSKH", x)
        return q, k, v

    def _out(self, i: int):
        return getattr(self, "attn_vec_einsum" if i == 0 else f"attn_vec_einsum_{i}")

    def __call__(
        self,
        xs: Sequence[Array | None],
        positions: Array,
        mask: Array,
        cache: LayerCache | None,
    ) -> tuple[list[Array | None], KVCache]:
        """xs[i]: [B, T_i, D_i] or None; positions [B, T]; mask [B, T, S] with S = cache + T.

        Returns the per-expert outputs and this call's own k, v [B, T, K, H] (before the cache is
        prepended), which is what a prefill stores.
        """
        qs, ks, vs = [], [], []
        for i, x in enumerate(xs):
            if x is None:
                continue
            q, k, v = self._project(i, x)
            qs.append(q)
            ks.append(k)
            vs.append(v)
        # q: [B, T, N, H]; k, v: [B, T, K, H]
        q = apply_rope(jnp.concatenate(qs, axis=1), positions)
        q = q * jnp.asarray(self.head_dim**-0.5, q.dtype)
        k = apply_rope(jnp.concatenate(ks, axis=1), positions)
        v = jnp.concatenate(vs, axis=1)
        new_kv = KVCache.stack(k, v)
        b, t, n, h = q.shape
        if isinstance(mask, PrefixMask):
            if cache is not None:
                raise ValueError(
                    "attention: a PrefixMask is a prefix's own mask; a cached call takes the dense [B, T, S] mask"
                )
            if mask.valid.shape != (b, t):
                raise ValueError(f"attention PrefixMask: expected valid {(b, t)}, found {mask.valid.shape}")
            if self.prefix_tiling is not None:
                encoded = prefix_attention(
                    q, k, v, mask.valid, tiling=self.prefix_tiling, registers=not self.interpret
                )
                return self._outputs(xs, encoded), new_kv
            mask = mask.dense()
        if cache is not None and self.implementation in ("pallas", "pallas_layers"):
            # The kernels read the layer in the cache stack (the prefill keeps XLA's einsums).
            encoded = decode_attention(
                q, cache.stack, cache.layer, k, v, mask, interpret=self.interpret
            )
            return self._outputs(xs, encoded), new_kv
        if cache is not None:
            cache = cache.at_layer()
        if cache is not None and self.implementation == "cudnn":
            # One fusion joins both halves, and cuDNN reads them where it wrote them.
            joined = KVCache(jnp.concatenate([cache.kv.astype(k.dtype), new_kv.kv], axis=-3))
            k, v = joined.k, joined.v
        elif cache is not None:
            # The einsums pad v apart from k, so a joint join saves nothing here; joined apart,
            # a cache made in the same program (the synchronous chunks) is never stacked.
            k = jnp.concatenate([cache.k.astype(k.dtype), k], axis=1)
            v = jnp.concatenate([cache.v.astype(v.dtype), v], axis=1)

        if mask.shape != (b, t, k.shape[1]):
            raise ValueError(f"attention mask: expected {(b, t, k.shape[1])}, found {mask.shape}")
        if self.implementation == "cudnn":
            # encoded: [B, T, N, H]; q is already scaled. A query with no key to attend to (a
            # padding token of the prefix) is left to the kernel's convention, which may be NaN;
            # zeroing it keeps its K/V in the next layer finite, where every valid query masks
            # them out (openpi's softmax gives it the mean of V instead; no valid output moves).
            # With a cache the queries are suffix tokens, each attending at least to itself, so
            # the zeroing (one kernel per layer) is left out there.
            encoded = jax.nn.dot_product_attention(
                q, k, v, mask=mask[:, None], scale=1.0, implementation="cudnn"
            )
            if cache is None:
                attends = jnp.any(mask, axis=-1)[:, :, None, None]
                encoded = jnp.where(attends, encoded, jnp.zeros((), encoded.dtype))
        else:
            # Token-major rows in the serving layout, whose fused projections it holds.
            encoded = einsum_attention(q, k, v, mask, token_major=hasattr(self, "qkv_proj"))
        return self._outputs(xs, encoded), new_kv

    def _outputs(self, xs: Sequence[Array | None], encoded: Array) -> list[Array | None]:
        """Each expert's output projection of its tokens' rows of encoded [B, T, N, H]."""
        outs: list[Array | None] = []
        start = 0
        for i, x in enumerate(xs):
            if x is None:
                outs.append(None)
                continue
            end = start + x.shape[1]
            outs.append(self._out(i)("BTNH,NHD->BTD", encoded[:, start:end]))
            start = end
        return outs


class FeedForward(nnx.Module):
    """GeGLU MLP: gelu_tanh(x W[0]) * (x W[1]) then `linear`; gating_einsum [2, D, F].

    In the serving layout (`ravel_jax.models.serving`) the two branches are one matrix
    `gate_up` [D, 2F] ([gate | up]), read by one GEMM. With `geglu_tiling` set
    (`serving.use_geglu_kernel`), `gate_up`'s columns are interleaved in blocks of the tiling's
    block (`geglu_gemm.interleave_gate_up`), and a call given its layer's place in the stack
    runs the product and GeGLU as one Mosaic GPU kernel (`geglu_gemm`); other calls split the
    interleaved product, the same values.
    """

    def __init__(self, config: GemmaConfig, *, rngs: nnx.Rngs):
        stack = (config.depth,)
        self.gating_einsum = nnx.Param(
            lecun_normal(rngs, (*stack, 2, config.width, config.mlp_dim), config.width)
        )
        self.linear = nnx.Param(lecun_normal(rngs, (*stack, config.mlp_dim, config.width), config.mlp_dim))
        self.geglu_tiling = None

    def __call__(self, x: Array, stack: tuple[Array, Array] | None = None) -> Array:
        """x [..., D] -> [..., D]; `stack`: (the whole gate_up stack [L, D, 2F], this layer's
        index) for the kernel, which reads the layer in place."""
        down = self.linear[...].astype(x.dtype)
        if stack is not None and self.geglu_tiling is not None:
            weights, index = stack
            if weights.dtype != x.dtype:  # the whole stack converted would be a second copy of it
                weights, index = weights[index][None].astype(x.dtype), 0
            rows = x.reshape(-1, x.shape[-1])
            hidden = geglu_gemm(rows, weights, index, tiling=self.geglu_tiling)
            return jnp.dot(hidden, down).reshape(*x.shape[:-1], -1)
        if hasattr(self, "gate_up"):
            product = jnp.dot(x, self.gate_up[...].astype(x.dtype))
            if self.geglu_tiling is None:
                gate, up = jnp.split(product, 2, axis=-1)
            else:
                gate, up = split_interleaved(product, self.geglu_tiling.block)
        else:
            w = self.gating_einsum[...].astype(x.dtype)
            gate, up = jnp.dot(x, w[0]), jnp.dot(x, w[1])
        hidden = jax.nn.gelu(gate, approximate=True) * up
        return jnp.dot(hidden, down)


def gated_residual(x: Array, y: Array, gate: Array | None) -> Array:
    return x + y if gate is None else x + y * gate


class Layers(nnx.Module):
    """All L decoder layers of both experts, parameters stacked on axis 0 (openpi's `layers`)."""

    def __init__(self, configs: Sequence[GemmaConfig], adarms: Sequence[bool], *, rngs: nnx.Rngs):
        self.attn = Attention(configs, rngs=rngs)
        for i, (c, adaptive) in enumerate(zip(configs, adarms)):
            suffix = "" if i == 0 else f"_{i}"
            stack = (c.depth,)
            setattr(self, f"pre_attention_norm{suffix}", make_norm(c.width, adaptive, c.width, rngs, stack))
            setattr(self, f"pre_ffw_norm{suffix}", make_norm(c.width, adaptive, c.width, rngs, stack))
            setattr(self, f"mlp{suffix}", FeedForward(c, rngs=rngs))
        self.num_experts = len(configs)

    def _part(self, name: str, i: int):
        return getattr(self, name if i == 0 else f"{name}_{i}")

    def __call__(self, xs, positions, mask, modulations, cache: LayerCache | None, mlp_stack=None):
        """One layer (called on a slice by `scan_layers`). Returns (new xs, this layer's k, v).

        modulations: per expert, this layer's (pre-attention, pre-ffw) adaRMS modulation
        (the `Modulation` layer fields sliced at the layer) or None. mlp_stack: expert 0's
        (gate_up stack, layer index), for its `FeedForward` kernel, or None.
        """
        normed, gates = [], []
        for i, x in enumerate(xs):
            if x is None:
                normed.append(None)
                gates.append(None)
                continue
            mod = modulations[i]
            y, gate = self._part("pre_attention_norm", i)(x, None if mod is None else mod[0])
            normed.append(y)
            gates.append(gate)
        attn_outs, kv = self.attn(normed, positions, mask, cache)
        out = []
        for i, x in enumerate(xs):
            if x is None:
                out.append(None)
                continue
            x = gated_residual(x, attn_outs[i], gates[i])
            mod = modulations[i]
            y, gate = self._part("pre_ffw_norm", i)(x, None if mod is None else mod[1])
            mlp = self._part("mlp", i)
            out.append(gated_residual(x, mlp(y, mlp_stack) if i == 0 else mlp(y), gate))
        return out, kv

    def cached_layer(self, index, xs, positions, mask, modulation: CachedModulation, cache: LayerCache, counters):
        """Layer `index` of a cached call with one expert present, as six Pallas kernels: the
        normed q/k/v projection with RoPE, `decode_attention_qkv`'s two (reading q, k and v in
        the projection's rows), the output projection with its gated residual, the normed GeGLU
        product and the MLP's second product with its residual (`ravel_jax.models.decode_gemms`).
        Called on the whole stack (not a slice), so that the kernels read the layer's weights in
        place.

        xs: per expert, [B, T, D] for the one present, None for the others; modulation: that
        expert's modulation stacks (`cached_modulation_rows`), or this layer's pre-attention
        rows with `AheadModulations`, whose pre-ffw rows the q/k/v projection then makes and
        whose next layer's pre-attention rows the output projection makes; counters: the split-K
        products' tile counters (`decode_gemms.split_counters`). Returns (new xs, this layer's
        k, v, counters, the next layer's pre-attention rows [B * T, 3D] or None without ahead;
        past the last layer their values mean nothing).
        """
        (i,) = [i for i, x in enumerate(xs) if x is not None]
        suffix = "" if i == 0 else f"_{i}"
        attn, mlp = self.attn, self._part("mlp", i)
        qkv_proj = getattr(attn, f"qkv_proj{suffix}", None)
        if qkv_proj is None:
            raise ValueError(
                "attention 'pallas_layers' needs the serving layout's fused weights "
                "(ravel_jax.models.serving.to_serving_layout)"
            )
        if attn.head_dim < 32:
            raise ValueError(
                f"attention 'pallas_layers' needs a head dim of at least 32 (RoPE pairs a program's "
                f"16 columns with the 16 half a head away), found {attn.head_dim}"
            )
        x = xs[i]
        b, t, width = x.shape
        rows = x.reshape(b * t, width)
        attention_rows, ffw_rows, ahead = modulation
        qkv_spare = out_spare = None
        if ahead is not None:
            qkv_spare = SpareProduct(ahead.rows, ahead.ffw_kernel, ahead.ffw_bias, offset=0)
            out_spare = SpareProduct(ahead.rows, ahead.attention_kernel, ahead.attention_bias, offset=1)
        heads = qkv_proj.w.shape[-1] // attn.head_dim - 2 * attn.num_kv_heads
        rope = Rope(positions.reshape(b * t), attn.head_dim, heads, attn.num_kv_heads)

        def kernel(product):  # the product's tiling (decode_gemms.LAYER_TILINGS) and the mode
            return dict(tiling=LAYER_TILINGS[product], counters=counters, interpret=attn.interpret)

        projected, counters, *made = norm_matmul(
            rows, attention_rows, qkv_proj.w[...], index, rope=rope, spare=qkv_spare, **kernel("qkv")
        )
        if ahead is not None:
            (ffw_rows,) = made
        projected = projected.reshape(b, t, -1)
        encoded = decode_attention_qkv(projected, cache.stack, cache.layer, mask, heads, interpret=attn.interpret)
        k, v = jnp.split(projected.reshape(b, t, -1, attn.head_dim)[:, :, heads:], 2, axis=2)
        out_w = attn._out(i).w[...]
        out_w = out_w.reshape(out_w.shape[0], -1, out_w.shape[-1])  # [L, N H, D]
        encoded = encoded.reshape(b * t, -1)
        rows, counters, *made = matmul_residual(
            encoded, out_w, rows, attention_rows, index, spare=out_spare, **kernel("out")
        )
        next_attention_rows = made[0] if ahead is not None else None
        hidden, counters = norm_matmul(rows, ffw_rows, mlp.gate_up[...], index, geglu=True, **kernel("gate_up"))
        rows, counters = matmul_residual(hidden, mlp.linear[...], rows, ffw_rows, index, **kernel("down"))
        out = list(xs)
        out[i] = rows.reshape(b, t, width)
        return out, KVCache.stack(k, v), counters, next_attention_rows

    def ahead_modulations(self, i: int, rows: int, cond: Array, dtype) -> tuple[AheadModulations, Array]:
        """Expert i's `AheadModulations` for conditioning cond [B, C] (broadcast over the
        tokens) or [B, T, C] flattened to `rows` = B * T, and layer 0's pre-attention rows
        [B * T, 3D], which XLA makes (`AdaRMSNorm.modulation` of that layer)."""
        attention, ffw = self._part("pre_attention_norm", i), self._part("pre_ffw_norm", i)
        if not isinstance(attention, AdaRMSNorm):
            raise ValueError(f"expert {i} has plain RMSNorms: it takes no conditioning")
        cond = cond.astype(dtype)
        if cond.ndim == 2:
            cond = jnp.broadcast_to(cond[:, None], (cond.shape[0], rows // cond.shape[0], cond.shape[1]))
        cond = cond.reshape(rows, cond.shape[-1])
        ahead = AheadModulations(
            cond, attention.Dense_0.kernel[...], attention.Dense_0.bias[...], ffw.Dense_0.kernel[...],
            ffw.Dense_0.bias[...],
        )
        return ahead, take_layers(attention, 0).modulation(cond, dtype)

    def cached_modulation_rows(self, i: int, rows: int, modulation: Modulation | None):
        """Expert i's (pre-attention, pre-ffw) norms as `decode_gemms` stacks [L, rows, 3D]:
        adaRMS modulations with leading axes [B] (broadcast over the tokens) or [B, T]
        flattened to rows; a plain RMSNorm as (scale, 0, 1)."""
        def stack(m):
            depth, width = m.shape[0], m.shape[-1]
            per_row = m.reshape(depth, -1, width)
            if per_row.shape[1] != rows:
                per_row = jnp.repeat(per_row, rows // per_row.shape[1], axis=1)
            return per_row

        if modulation is not None:
            return stack(modulation.pre_attention), stack(modulation.pre_ffw)

        def plain(norm):
            scale = norm.scale[...]
            modulation = jnp.concatenate([scale, jnp.zeros_like(scale), jnp.ones_like(scale)], axis=-1)
            return jnp.broadcast_to(modulation[:, None], (scale.shape[0], rows, modulation.shape[-1]))

        return plain(self._part("pre_attention_norm", i)), plain(self._part("pre_ffw_norm", i))


class Embedder(nnx.Module):
    """Token embedding of expert 0, `input_embedding` [V, D]; multiplied by sqrt(D)."""

    def __init__(self, vocab_size: int, width: int, *, rngs: nnx.Rngs):
        self.input_embedding = nnx.Param(jax.random.normal(rngs.params(), (vocab_size, width)))

    def __call__(self, tokens: Array, dtype) -> Array:
        # tokens: [B, T] -> [B, T, D]
        table = self.input_embedding[...]
        x = table[tokens]
        # openpi casts sqrt(D) to the table's dtype before multiplying (45.25 for D=2048 in bf16).
        x = x * jnp.asarray(np.sqrt(table.shape[1]), table.dtype)
        return x.astype(dtype)


class Gemma(nnx.Module):
    """The two-expert Gemma (openpi's `PaliGemma/llm`)."""

    def __init__(
        self,
        configs: Sequence[GemmaConfig],
        vocab_size: int,
        adarms: Sequence[bool],
        *,
        rngs: nnx.Rngs,
        dtype,
    ):
        self.embedder = Embedder(vocab_size, configs[0].width, rngs=rngs)
        self.layers = Layers(configs, adarms, rngs=rngs)
        for i, (c, adaptive) in enumerate(zip(configs, adarms)):
            suffix = "" if i == 0 else f"_{i}"
            setattr(self, f"final_norm{suffix}", make_norm(c.width, adaptive, c.width, rngs))
        self.depth = configs[0].depth
        self.dtype = dtype
        # Straight-line layers instead of a scan (the serving layout, ravel_jax.models.serving).
        self.unroll = False

    def embed(self, tokens: Array) -> Array:
        return self.embedder(tokens, self.dtype)

    def __call__(
        self,
        xs: Sequence[Array | None],
        positions: Array,
        mask: Array,
        conds: Sequence[Array | None] | None = None,
        cache: KVCache | None = None,
        *,
        modulations: Sequence[Modulation | None] | None = None,
        remat: bool = False,
        adapters: Sequence[tuple[int, Callable[[Array], Array]]] = (),
    ) -> tuple[list[Array | None], KVCache]:
        """Runs the layers over each expert's tokens and final-norms the outputs.

        Args:
          xs: per expert, embedded tokens [B, T_i, D_i] or None (expert absent from this call).
          positions: [B, T] RoPE positions of the concatenated tokens (T = sum T_i).
          mask: [B, T, S] which keys each query may attend; S = cache length + T; or, for a
            bidirectional prefix without a cache, its `PrefixMask`, which the attention's
            prefix kernel reads where set (`Attention.prefix_tiling`) and which is made dense
            here otherwise.
          conds: per expert, the adaRMS conditioning [B, C] or [B, T_i, C], or None.
          modulations: per expert, its adaRMS modulations already computed (`Gemma.modulation`,
            or rows of a precomputed table), leading axes [B] or [B, T_i]; None where `conds`
            gives the conditioning instead.
          cache: the prefix KVCache to attend to, or None.
          adapters: (l, f) pairs, l increasing: after layer l, the action expert's (expert 1)
            stream becomes f(stream) [B, T_1, D_1] (RAVEL's FOP adapters). The layers then run
            as one scan per segment between adapters; with none, as one scan.

        Returns:
          (outputs, kv): final-normed outputs per expert (None where absent) and the KVCache of
          this call's own tokens, [L, B, T, K, H].
        """
        if cache is not None and cache.kv.shape[0] != self.depth:
            raise ValueError(
                f"KV cache: expected {self.depth} layers (kv [L, B, 2, S, K, H]), found kv "
                f"{cache.kv.shape}"
            )
        if isinstance(mask, PrefixMask) and (cache is not None or self.layers.attn.prefix_tiling is None):
            mask = mask.dense()  # once, not in every layer of a scan (`Attention` would per call)
        xs = [None if x is None else x.astype(self.dtype) for x in xs]
        modulations = list(modulations) if modulations is not None else [None] * len(xs)
        conds = list(conds) if conds is not None else [None] * len(xs)
        present = [i for i, x in enumerate(xs) if x is not None]
        fused = cache is not None and self.layers.attn.implementation == "pallas_layers"
        if fused and len(present) != 1:
            raise ValueError(f"attention 'pallas_layers': a cached call runs one expert, found {len(present)}")
        ahead = first_rows = None
        for i, (x, cond, modulation) in enumerate(zip(xs, conds, modulations)):
            if cond is not None and modulation is not None:
                raise ValueError(f"expert {i}: give its conditioning or its modulation, not both")
            if x is not None and modulation is None and cond is not None:
                if fused:
                    # The layers' kernels make their norms' modulations; XLA the final norm's.
                    b, t = x.shape[:2]
                    ahead, first_rows = self.layers.ahead_modulations(i, b * t, cond, self.dtype)
                    final = self._final_norm(i).modulation(cond, self.dtype)
                    modulations[i] = Modulation(None, None, final)
                else:
                    # Every layer's modulation up front, one batched GEMM per norm.
                    modulations[i] = self.modulation(i, cond)
        # The per-layer slices travel with the cache as scan inputs.
        layer_modulations = [
            None if x is None or m is None else (m.pre_attention, m.pre_ffw)
            for x, m in zip(xs, modulations)
        ]

        fused_rows = None
        if fused:
            (i,) = present
            b, t = xs[i].shape[:2]
            # The split-K products' tile counters ride in the carry, zeroed once a call; with
            # `ahead`, then the layer's pre-attention rows, each layer making the next's.
            if ahead is not None:
                xs = [*xs, split_counters(), first_rows]
            else:
                fused_rows = self.layers.cached_modulation_rows(i, b * t, modulations[i])
                xs = [*xs, split_counters()]
        carried = 2 if ahead is not None else 1  # the carry's entries after the streams, when fused

        def body(layer, carry, per_layer):
            index, layer_modulations = per_layer
            layer_cache = None if cache is None else LayerCache(cache.kv, index)
            if fused:
                # The whole stack, closed over: the kernels index it by layer.
                streams, (counters, *rows) = carry[:-carried], carry[-carried:]
                modulation = (
                    CachedModulation(rows[0], None, ahead) if ahead is not None else CachedModulation(*fused_rows)
                )
                streams, kv, counters, next_rows = self.layers.cached_layer(
                    index, streams, positions, mask, modulation, layer_cache, counters
                )
                return [*streams, counters, *([next_rows] if ahead is not None else [])], kv
            # Expert 0's MLP kernel reads the layer in the whole stack (its slice goes unused).
            mlp = self.layers.mlp
            mlp_stack = None if mlp.geglu_tiling is None else (mlp.gate_up[...], index)
            return layer(carry, positions, mask, layer_modulations, layer_cache, mlp_stack)

        # A NumPy constant, not an iota: XLA folds a constant's slices, and each layer's index
        # would otherwise be a kernel of its own in the unrolled layers.
        per_layer = (np.arange(self.depth, dtype=np.int32), layer_modulations)
        if adapters:
            xs, kv = self._scan_with_adapters(body, xs, per_layer, adapters, remat)
        else:
            xs, kv = scan_layers(self.layers, body, xs, per_layer, remat=remat, unroll=self.unroll)
        if fused:
            xs = xs[:-carried]
        outs = []
        for i, x in enumerate(xs):
            if x is None:
                outs.append(None)
                continue
            outs.append(self._final_norm(i)(x, None if modulations[i] is None else modulations[i].final)[0])
        return outs, kv

    def _final_norm(self, i: int):
        return getattr(self, "final_norm" if i == 0 else f"final_norm_{i}")

    def modulation(self, i: int, cond: Array, dtype=None, *, bias: bool = True) -> Modulation:
        """Expert i's adaRMS modulations for conditioning cond [*lead, C], in `dtype` (default:
        the activation dtype); bias=False leaves out the Dense biases (see
        `AdaRMSNorm.modulation`)."""
        dtype = dtype or self.dtype
        suffix = "" if i == 0 else f"_{i}"
        norms = [
            getattr(self.layers, f"pre_attention_norm{suffix}"),
            getattr(self.layers, f"pre_ffw_norm{suffix}"),
            self._final_norm(i),
        ]
        return Modulation(*(norm.modulation(cond, dtype, bias=bias) for norm in norms))

    def _scan_with_adapters(self, body, xs, per_layer, adapters, remat):
        """The layer scan cut after every adapter layer, the adapter applied to expert 1 there."""
        layers = [layer for layer, _ in adapters]
        if layers != sorted(set(layers)) or layers[0] < 0 or layers[-1] >= self.depth:
            raise ValueError(
                f"adapter layers {layers} must be strictly increasing within 0..{self.depth - 1}"
            )
        after = dict(adapters)
        kvs, start = [], 0
        for stop in sorted({*(layer + 1 for layer in layers), self.depth}):
            xs, kv = scan_layer_range(
                self.layers, body, xs, per_layer, start, stop, remat=remat, unroll=self.unroll
            )
            kvs.append(kv)
            if stop - 1 in after:
                xs = [xs[0], after[stop - 1](xs[1]), *xs[2:]]
            start = stop
        return xs, jax.tree.map(lambda *parts: jnp.concatenate(parts, axis=0), *kvs)
