"""SigLIP ViT image tower as openpi runs it: learned position embedding, no pooling, a head Dense.

Axis letters: B batch, P patches (tokens), W tower width, N heads, H head dim, F MLP width,
D LLM width. Parameter names and layouts are openpi's (`PaliGemma/img/...`), so the state tree of
`Siglip` is the checkpoint's subtree unchanged.

Numerics (openpi's `siglip.py` through flax): the patch conv and the position embedding run in
float32; the blocks and the head run in the activation dtype; LayerNorm statistics are float32
with the fast variance E[x^2] - E[x]^2 clipped at zero; attention scales q by 1/sqrt(H) in the
activation dtype and takes the softmax in the activation dtype.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from ravel_jax.config import SiglipConfig
from ravel_jax.models.linear import Dense, compute_dtype, dense, lecun_normal, zeros
from ravel_jax.models.scan import scan_layers

Array = jax.Array
LAYER_NORM_EPS = 1e-6


class LayerNorm(nnx.Module):
    """flax LayerNorm semantics: f32 statistics, output in the promoted dtype of x and params."""

    def __init__(self, width: int, stack: tuple[int, ...] = ()):
        self.scale = nnx.Param(jnp.ones((*stack, width), jnp.float32))
        self.bias = nnx.Param(zeros((*stack, width)))

    def __call__(self, x: Array) -> Array:
        scale, bias = self.scale[...], self.bias[...]
        x32 = x.astype(jnp.float32)
        mean = jnp.mean(x32, axis=-1, keepdims=True)
        mean_sq = jnp.mean(jnp.square(x32), axis=-1, keepdims=True)
        var = jnp.maximum(mean_sq - jnp.square(mean), 0.0)
        mul = jax.lax.rsqrt(var + LAYER_NORM_EPS) * scale
        y = (x32 - mean) * mul + bias
        return y.astype(jnp.result_type(x, scale, bias))


class HeadsDense(nnx.Module):
    """Dense to heads: kernel [W, N, H], bias [N, H] (flax DenseGeneral, features=(N, H))."""

    def __init__(self, width: int, num_heads: int, head_dim: int, *, rngs, stack, dtype):
        self.kernel = nnx.Param(lecun_normal(rngs, (*stack, width, num_heads, head_dim), width))
        self.bias = nnx.Param(zeros((*stack, num_heads, head_dim)))
        self.dtype = dtype

    def __call__(self, x: Array) -> Array:
        # x: [B, P, W] -> [B, P, N, H]
        dtype = compute_dtype(self.dtype)
        kernel = self.kernel[...].astype(dtype)
        return jnp.einsum("BPW,WNH->BPNH", x.astype(dtype), kernel) + self.bias[...].astype(dtype)


class HeadsOut(nnx.Module):
    """Dense from heads back to width: kernel [N, H, W], bias [W]."""

    def __init__(self, width: int, num_heads: int, head_dim: int, *, rngs, stack, dtype):
        fan_in = num_heads * head_dim
        self.kernel = nnx.Param(lecun_normal(rngs, (*stack, num_heads, head_dim, width), fan_in))
        self.bias = nnx.Param(zeros((*stack, width)))
        self.dtype = dtype

    def __call__(self, x: Array) -> Array:
        dtype = compute_dtype(self.dtype)
        kernel = self.kernel[...].astype(dtype)
        return jnp.einsum("BPNH,NHW->BPW", x.astype(dtype), kernel) + self.bias[...].astype(dtype)


class MultiHeadDotProductAttention(nnx.Module):
    def __init__(self, config: SiglipConfig, *, rngs, stack, dtype):
        args = (config.width, config.num_heads, config.head_dim)
        self.query = HeadsDense(*args, rngs=rngs, stack=stack, dtype=dtype)
        self.key = HeadsDense(*args, rngs=rngs, stack=stack, dtype=dtype)
        self.value = HeadsDense(*args, rngs=rngs, stack=stack, dtype=dtype)
        self.out = HeadsOut(*args, rngs=rngs, stack=stack, dtype=dtype)
        self.head_dim = config.head_dim
        self.dtype = dtype
        # "xla": openpi's einsum-and-softmax numerics; "cudnn": cuDNN's fused attention kernel
        # (GPU only; `ravel_jax.models.serving.set_attention`); "pallas" and "pallas_layers"
        # compute as "xla" here (their kernels are for Gemma's cached calls).
        self.implementation = "xla"
        # The serving layout's fused projections add their biases apart (`linear.dense`).
        self.bias_apart = False

    def _project(self, x: Array) -> tuple[Array, Array, Array]:
        """q / sqrt(H), k, v [B, P, N, H] of x [B, P, W]; the division in the activation dtype.

        In the serving layout (`ravel_jax.models.serving`) the three projections are one
        matrix `qkv.w` [W, 3NH] (columns: q, k, v; heads within each) with bias `qkv.b` [3NH].
        Its product goes through [3, B, N, P, H], heads-major as the attention's batched GEMMs
        read it, and back: the values are the same, but XLA then moves the product once per
        layer (one transpose with the bias, k and v read in place), where slices of
        [B, P, 3, N, H] made it transpose all of it twice (deviceless H100 compile). q's
        division is that transpose's too: the product is divided by [sqrt(H), 1, 1] along its
        q/k/v axis (k and v divided by one, exactly), where dividing the slice q was a kernel
        of its own in every layer (26 a call, about 60 us of an H200's prefill).
        """
        root = jnp.sqrt(self.head_dim)
        if hasattr(self, "qkv"):
            b, p, _ = x.shape
            y = dense(x, self.qkv.w[...], self.qkv.b[...], self.dtype, bias_apart=self.bias_apart)
            y = y.reshape(b, p, 3, -1, self.head_dim)
            divisor = jnp.stack([root, 1.0, 1.0]).astype(y.dtype)
            heads_major = (y / divisor[:, None, None]).transpose(2, 0, 3, 1, 4)
            q, k, v = (part.transpose(0, 2, 1, 3) for part in heads_major)
            return q, k, v
        q = self.query(x)
        return q / root.astype(q.dtype), self.key(x), self.value(x)

    def __call__(self, x: Array) -> Array:
        # q, k, v: [B, P, N, H]; q is scaled.
        q, k, v = self._project(x)
        if self.implementation == "cudnn":
            # encoded: [B, P, N, H].
            encoded = jax.nn.dot_product_attention(q, k, v, scale=1.0, implementation="cudnn")
        else:
            # logits, probs: [B, N, P, P]
            logits = jnp.einsum("BQNH,BKNH->BNQK", q, k)
            probs = jax.nn.softmax(logits, axis=-1)
            encoded = jnp.einsum("BNQK,BKNH->BQNH", probs, v)
        # encoded: [B, P, N, H]; the serving layout's out_proj.w is the out kernel as [NH, W].
        if hasattr(self, "out_proj"):
            flat = encoded.reshape(*encoded.shape[:2], -1)
            return dense(flat, self.out_proj.w[...], self.out_proj.b[...], self.dtype, bias_apart=self.bias_apart)
        return self.out(encoded)


class MlpBlock(nnx.Module):
    def __init__(self, config: SiglipConfig, *, rngs, stack, dtype):
        self.Dense_0 = Dense(config.width, config.mlp_dim, rngs=rngs, stack=stack, dtype=dtype)
        self.Dense_1 = Dense(config.mlp_dim, config.width, rngs=rngs, stack=stack, dtype=dtype)

    def __call__(self, x: Array) -> Array:
        return self.Dense_1(jax.nn.gelu(self.Dense_0(x), approximate=True))


class EncoderBlock(nnx.Module):
    """Pre-LN ViT block; parameters stacked over `depth` blocks (run by `scan_layers`)."""

    def __init__(self, config: SiglipConfig, *, rngs, dtype):
        stack = (config.depth,)
        self.LayerNorm_0 = LayerNorm(config.width, stack)
        self.MultiHeadDotProductAttention_0 = MultiHeadDotProductAttention(
            config, rngs=rngs, stack=stack, dtype=dtype
        )
        self.LayerNorm_1 = LayerNorm(config.width, stack)
        self.MlpBlock_0 = MlpBlock(config, rngs=rngs, stack=stack, dtype=dtype)

    def __call__(self, x: Array) -> Array:
        x = x + self.MultiHeadDotProductAttention_0(self.LayerNorm_0(x))
        return x + self.MlpBlock_0(self.LayerNorm_1(x))


class Transformer(nnx.Module):
    def __init__(self, config: SiglipConfig, *, rngs, dtype):
        self.encoderblock = EncoderBlock(config, rngs=rngs, dtype=dtype)
        self.encoder_norm = LayerNorm(config.width)
        # Straight-line blocks instead of a scan (the serving layout, ravel_jax.models.serving).
        self.unroll = False

    def __call__(self, x: Array) -> Array:
        def body(block, x, _):
            return block(x), None

        x, _ = scan_layers(self.encoderblock, body, x, unroll=self.unroll)
        return self.encoder_norm(x)


class PatchEmbedding(nnx.Module):
    """Patch conv, kernel [p, p, 3, W] (HWIO), stride p, VALID; computed in float32.

    In the serving layout (`ravel_jax.models.serving`) the kernel is `matrix` [p p 3, W] (rows
    in the kernel's (dy, dx, channel) order) and the conv is a GEMM over the image cut into
    patches: the same products, summed in another order. On a GPU the conv was a cuDNN
    implicit GEMM with a layout conversion beside it.
    """

    def __init__(self, config: SiglipConfig, *, rngs):
        p = config.patch_size
        self.kernel = nnx.Param(lecun_normal(rngs, (p, p, 3, config.width), p * p * 3))
        self.bias = nnx.Param(zeros((config.width,)))
        self.patch_size = p

    def __call__(self, images: Array) -> Array:
        # images: [B, 224, 224, 3] -> [B, 16, 16, W]
        p = self.patch_size
        images = images.astype(jnp.float32)
        if hasattr(self, "matrix"):
            b, h, w, c = images.shape
            rows, cols = h // p, w // p
            # VALID: pixels past the last whole patch are left out, as the conv leaves them.
            patches = images[:, : rows * p, : cols * p].reshape(b, rows, p, cols, p, c)
            patches = patches.transpose(0, 1, 3, 2, 4, 5).reshape(b, rows, cols, p * p * c)
            out = jnp.dot(patches, self.matrix[...].astype(jnp.float32))
        else:
            out = jax.lax.conv_general_dilated(
                images,
                self.kernel[...].astype(jnp.float32),
                window_strides=(p, p),
                padding="VALID",
                dimension_numbers=("NHWC", "HWIO", "NHWC"),
            )
        return out + self.bias[...].astype(jnp.float32)


class Siglip(nnx.Module):
    """images [B, 224, 224, 3] in [-1, 1] -> tokens [B, P, D] (P = 256 at 224 / patch 14)."""

    def __init__(self, config: SiglipConfig, out_width: int, *, rngs: nnx.Rngs, dtype):
        self.embedding = PatchEmbedding(config, rngs=rngs)
        self.pos_embedding = nnx.Param(
            jax.random.normal(rngs.params(), (1, config.num_patches, config.width)) / config.width**0.5
        )
        self.Transformer = Transformer(config, rngs=rngs, dtype=dtype)
        self.head = Dense(config.width, out_width, rngs=rngs, dtype=dtype, zero_init=True)
        self.dtype = dtype

    def __call__(self, images: Array) -> Array:
        x = self.embedding(images)
        b, h, w, c = x.shape
        # x: [B, P, W]
        x = x.reshape(b, h * w, c) + self.pos_embedding[...].astype(jnp.float32)
        x = self.Transformer(x.astype(self.dtype))
        return self.head(x)
