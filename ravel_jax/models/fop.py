"""RAVEL's Fast Observation Pathway (FOP): current-observation tokens for the action expert.

The VLM context is computed from an older observation; FOP gives the action expert the current
one (paper section 3.2, z = F(o, s)). A ConvNeXt encoder, shared by the FOP cameras, turns each
image into a grid of feature tokens; a Dense projects them to the expert width and a learned
per-camera embedding marks their camera; the normalised robot state becomes one more token with
its own embedding. Gated cross-attention adapters after chosen action-expert layers let the
expert's tokens attend to the FOP tokens. Their tanh gates start at zero, so a model with FOP at
init gives the base model's outputs bit for bit (the adapter adds 0 * finite = 0).

Axis letters: B batch, h w image / feature-map height and width, C encoder channels (per
stage), M FOP tokens (cameras x tokens per camera + 1 state token), T expert tokens, E expert
width, N adapter heads, H adapter head dim (E / N), A action dim, L adapters.

Parameters (under `fop/` of `Pi0`): `encoder/...` (the ConvNeXt: `stem`, `stage_<i>` with
`downsample` for i > 0 and `blocks` stacked over the stage's depth, `norm`), `image_proj`,
`camera_embedding` [cameras, E], `state_proj`, `state_embedding` [E], and `adapters/...`
stacked over the L adapter layers. The image projection sits outside `encoder`, so a pretrained
ConvNeXt loads into `encoder` and can be frozen while the projections, embeddings and adapters
train (the paper's DOM recipe). Parameters are float32; everything computes in the model's
activation dtype, with LayerNorm / RMSNorm statistics and attention softmax in float32.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
import jax.numpy as jnp
from flax import nnx

from ravel_jax.config import Pi0Config
from ravel_jax.errors import ObservationError
from ravel_jax.image_tools import resize_with_pad_jax
from ravel_jax.models.gemma import Einsum, RMSNorm
from ravel_jax.models.linear import Dense, lecun_normal, zeros
from ravel_jax.models.scan import scan_layers, take_layers
from ravel_jax.models.siglip import LayerNorm

Array = jax.Array
LAYER_SCALE_INIT = 1e-6
EMBEDDING_INIT_STD = 0.02


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FopObservation:
    """The current observation FOP encodes.

    images: camera name -> [B, h, w, 3] float in [-1, 1] (every FOP camera; resized-with-pad to
      the FOP image size when h, w differ from it).
    state: [B, A] normalised robot state.
    """

    images: dict[str, Array]
    state: Array


class Conv(nnx.Module):
    """2-D convolution, NHWC, SAME padding: kernel [*stack, k, k, I / groups, O], bias [*stack, O].

    With stride = k (patchify) SAME adds no padding; with stride 1 it keeps h, w.
    """

    def __init__(
        self,
        size: int,
        in_features: int,
        out_features: int,
        *,
        rngs: nnx.Rngs,
        dtype,
        stride: int = 1,
        groups: int = 1,
        stack: tuple[int, ...] = (),
    ):
        fan_in = size * size * in_features // groups
        shape = (*stack, size, size, in_features // groups, out_features)
        self.kernel = nnx.Param(lecun_normal(rngs, shape, fan_in))
        self.bias = nnx.Param(zeros((*stack, out_features)))
        self.stride = stride
        self.groups = groups
        self.dtype = dtype

    def __call__(self, x: Array) -> Array:
        """x [B, h, w, I] -> [B, h / stride, w / stride, O] in the layer's dtype."""
        dtype = self.dtype
        out = jax.lax.conv_general_dilated(
            x.astype(dtype),
            self.kernel[...].astype(dtype),
            window_strides=(self.stride, self.stride),
            padding="SAME",
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
            feature_group_count=self.groups,
        )
        return out + self.bias[...].astype(dtype)


class Stem(nnx.Module):
    """Patchify conv 4x4 stride 4, then LayerNorm: [B, h, w, 3] -> [B, h/4, w/4, C]."""

    def __init__(self, width: int, *, rngs: nnx.Rngs, dtype):
        self.conv = Conv(4, 3, width, stride=4, rngs=rngs, dtype=dtype)
        self.norm = LayerNorm(width)
        self.dtype = dtype

    def __call__(self, images: Array) -> Array:
        return self.norm(self.conv(images)).astype(self.dtype)


class Downsample(nnx.Module):
    """LayerNorm, then conv 2x2 stride 2: [B, h, w, C_in] -> [B, h/2, w/2, C_out]."""

    def __init__(self, in_width: int, width: int, *, rngs: nnx.Rngs, dtype):
        self.norm = LayerNorm(in_width)
        self.conv = Conv(2, in_width, width, stride=2, rngs=rngs, dtype=dtype)

    def __call__(self, x: Array) -> Array:
        return self.conv(self.norm(x))


class ConvNeXtBlock(nnx.Module):
    """x + layer_scale * mlp_out(gelu(mlp_in(norm(dwconv7x7(x))))); parameters stacked [depth, ...].

    Run by `scan_layers`, so `__call__` sees one block: x [B, h, w, C] -> [B, h, w, C].
    """

    def __init__(self, width: int, depth: int, *, rngs: nnx.Rngs, dtype):
        stack = (depth,)
        self.dwconv = Conv(7, width, width, groups=width, rngs=rngs, dtype=dtype, stack=stack)
        self.norm = LayerNorm(width, stack)
        self.mlp_in = Dense(width, 4 * width, rngs=rngs, stack=stack, dtype=dtype)
        self.mlp_out = Dense(4 * width, width, rngs=rngs, stack=stack, dtype=dtype)
        self.layer_scale = nnx.Param(jnp.full((*stack, width), LAYER_SCALE_INIT, jnp.float32))
        self.dtype = dtype

    def __call__(self, x: Array) -> Array:
        hidden = jax.nn.gelu(self.mlp_in(self.norm(self.dwconv(x))), approximate=False)
        y = self.mlp_out(hidden)
        return x + self.layer_scale[...].astype(self.dtype) * y


class ConvNeXtStage(nnx.Module):
    """An optional Downsample, then `depth` ConvNeXt blocks at width C."""

    def __init__(self, in_width: int | None, width: int, depth: int, *, rngs: nnx.Rngs, dtype):
        self.downsample = (
            None if in_width is None else Downsample(in_width, width, rngs=rngs, dtype=dtype)
        )
        self.blocks = ConvNeXtBlock(width, depth, rngs=rngs, dtype=dtype)

    def __call__(self, x: Array) -> Array:
        """x [B, h, w, C_in] -> [B, h', w', C] (h' = h / 2 with a Downsample, else h)."""
        if self.downsample is not None:
            x = self.downsample(x)
        x, _ = scan_layers(self.blocks, lambda block, x, _: (block(x), None), x)
        return x


class ConvNeXtEncoder(nnx.Module):
    """ConvNeXt (Liu et al. 2022) without pooling or head: images -> feature tokens.

    images [B, S, S, 3] in [-1, 1] (S = `image_size`) -> tokens [B, M_cam, C_last] in the
    activation dtype, M_cam = (S / stride)^2, the last stage's feature map row-major, after a
    final LayerNorm.
    """

    def __init__(self, widths: tuple[int, ...], depths: tuple[int, ...], *, rngs: nnx.Rngs, dtype):
        self.stem = Stem(widths[0], rngs=rngs, dtype=dtype)
        in_widths = (None, *widths[:-1])
        for i, (in_width, width, depth) in enumerate(zip(in_widths, widths, depths)):
            setattr(self, f"stage_{i}", ConvNeXtStage(in_width, width, depth, rngs=rngs, dtype=dtype))
        self.norm = LayerNorm(widths[-1])
        self.num_stages = len(widths)
        self.dtype = dtype

    def __call__(self, images: Array) -> Array:
        # x: [B, S/4, S/4, C_0]
        x = self.stem(images)
        for i in range(self.num_stages):
            x = getattr(self, f"stage_{i}")(x)
        b, h, w, c = x.shape
        return self.norm(x.reshape(b, h * w, c)).astype(self.dtype)


class GatedCrossAttention(nnx.Module):
    """L stacked adapters: x + tanh(gate) * out(attend(query(norm(x)), key/value(fop_tokens))).

    `norm` is Gemma's RMSNorm; `query`, `key`, `value` [L, N, E, H] and `out` [L, N, H, E] have
    no bias; `gate` [L] is one scalar per adapter, zero at init. Take one adapter with
    `take_layers(adapters, i)` before calling it.
    """

    def __init__(self, width: int, num_heads: int, count: int, *, rngs: nnx.Rngs):
        stack = (count,)
        head_dim = width // num_heads
        self.norm = RMSNorm(width, stack)
        self.query = Einsum((*stack, num_heads, width, head_dim), width, rngs=rngs)
        self.key = Einsum((*stack, num_heads, width, head_dim), width, rngs=rngs)
        self.value = Einsum((*stack, num_heads, width, head_dim), width, rngs=rngs)
        self.out = Einsum((*stack, num_heads, head_dim, width), width, rngs=rngs)
        self.gate = nnx.Param(zeros(stack))
        self.head_dim = head_dim

    def __call__(self, x: Array, fop_tokens: Array) -> Array:
        """x [B, T, E] (the action expert's stream), fop_tokens [B, M, E] -> [B, T, E], x's dtype."""
        y, _ = self.norm(x)
        kv = fop_tokens.astype(x.dtype)
        # q: [B, T, N, H]; k, v: [B, M, N, H]
        q = self.query("BTE,NEH->BTNH", y) * jnp.asarray(self.head_dim**-0.5, x.dtype)
        k = self.key("BME,NEH->BMNH", kv)
        v = self.value("BME,NEH->BMNH", kv)
        # logits, probs: [B, N, T, M]
        logits = jnp.einsum("BTNH,BMNH->BNTM", q, k, preferred_element_type=jnp.float32)
        probs = jax.nn.softmax(logits, axis=-1).astype(x.dtype)
        out = self.out("BTNH,NHE->BTE", jnp.einsum("BNTM,BMNH->BTNH", probs, v))
        return x + jnp.tanh(self.gate[...]).astype(x.dtype) * out


class FastObservationPathway(nnx.Module):
    """FOP tokens from the current observation, and the adapters that inject them."""

    def __init__(self, config: Pi0Config, *, rngs: nnx.Rngs):
        fop = config.fop
        if fop is None:
            raise ValueError("FastObservationPathway needs config.fop (a FopConfig)")
        e = config.expert.width
        dtype = jnp.dtype(config.dtype)
        self.image_keys = config.fop_image_keys
        self.encoder = ConvNeXtEncoder(fop.widths, fop.depths, rngs=rngs, dtype=dtype)
        self.image_proj = Dense(fop.widths[-1], e, rngs=rngs, dtype=dtype)
        self.camera_embedding = nnx.Param(
            EMBEDDING_INIT_STD * jax.random.normal(rngs.params(), (len(self.image_keys), e))
        )
        self.state_proj = Dense(config.action_dim, e, rngs=rngs, dtype=dtype)
        self.state_embedding = nnx.Param(
            EMBEDDING_INIT_STD * jax.random.normal(rngs.params(), (e,))
        )
        self.adapters = GatedCrossAttention(e, fop.num_heads, len(fop.layers), rngs=rngs)
        self.layers = fop.layers
        self.image_size = fop.image_size
        self.dtype = dtype

    def __call__(self, obs: FopObservation) -> Array:
        """FOP tokens [B, M, E] in the activation dtype: each camera's tokens in `image_keys`
        order (M_cam each), then the state token; M = cameras x M_cam + 1."""
        missing = [key for key in self.image_keys if key not in obs.images]
        if missing:
            raise ObservationError(
                f"FOP observation lacks cameras {missing}; it has {sorted(obs.images)}"
            )
        batch = obs.state.shape[0]
        for key in self.image_keys:
            image = obs.images[key]
            if image.ndim != 4 or image.shape[0] != batch or image.shape[-1] != 3:
                raise ObservationError(
                    f"FOP image {key!r}: expected [{batch}, h, w, 3] (the state's batch), "
                    f"found {image.shape}"
                )
            if not jnp.issubdtype(image.dtype, jnp.floating):
                raise ObservationError(f"FOP image {key!r}: expected float in [-1, 1], found {image.dtype}")
        size, cameras = self.image_size, len(self.image_keys)
        images = [resize_with_pad_jax(obs.images[key], size, size) for key in self.image_keys]
        # One encoder pass over all cameras; features: [cameras * B, M_cam, C]
        features = self.encoder(jnp.concatenate(images, axis=0))
        # image_tokens: [cameras, B, M_cam, E]
        image_tokens = self.image_proj(features).reshape(cameras, batch, features.shape[1], -1)
        camera_embedding = self.camera_embedding[...].astype(self.dtype)
        image_tokens = image_tokens + camera_embedding[:, None, None, :]
        # image_tokens: [B, cameras * M_cam, E]; state_token: [B, 1, E]
        image_tokens = jnp.moveaxis(image_tokens, 0, 1).reshape(batch, -1, image_tokens.shape[-1])
        state_token = self.state_proj(obs.state)[:, None, :]
        state_token = state_token + self.state_embedding[...].astype(self.dtype)
        return jnp.concatenate([image_tokens, state_token], axis=1)

    def layer_adapters(self, obs: FopObservation) -> list[tuple[int, Callable[[Array], Array]]]:
        """(expert layer, x [B, T, E] -> x [B, T, E]) pairs for `Gemma(adapters=...)`, all
        attending to the FOP tokens of `obs`."""
        tokens = self(obs)
        return [
            (layer, functools.partial(take_layers(self.adapters, i), fop_tokens=tokens))
            for i, layer in enumerate(self.layers)
        ]
