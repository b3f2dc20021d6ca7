"""The VLM prefill cut into fixed pieces, for the interleaved design of DESIGN.md section 4.

Axis letters: B batch, P prefix length, D VLM width, L VLM layers, K kv heads, Hd head dim.

The prefill (`Pi0.encode_prefix`) is a sequence of units: one SigLIP pass per camera, then the
L Gemma layers over the whole prefix. `plan_pieces` groups the units, in order, into N
contiguous pieces of about equal cost (FLOPs, or times measured on the device); each control
tick then runs one piece next to one rolling step, so a context is refreshed every N ticks at a
near-constant cost per tick.

Between pieces the work in progress is a `PrefillCarry` of fixed shape: the prefix token stream
(embedded tokens before the first layer, then the residual after the last layer run) and the
K/V buffers that the layer pieces fill. `finish` turns a complete carry into the same
`PrefixContext` that `Pi0.prefill` returns.

The layer pieces run `scan_layer_range`, so they work on either layout of the layer weights
(stacked, as checkpoints hold them, or the serving layout `RollingPolicy` uses), unrolled where
the model's layers are (the serving layout: as a loop its layer piece compiled to 442 kernels
for an H100 against 255, and the pieces' prefill took about 3 ms more GPU work on an H200).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ravel_jax.config import Pi0Config
from ravel_jax.models.gemma import KVCache, PrefixMask
from ravel_jax.models.pi0 import Pi0, PrefixContext
from ravel_jax.models.scan import scan_layer_range

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class Piece:
    """cameras: the SigLIP passes of this piece (camera keys); layers: the Gemma layer range
    [start, stop) it runs after them, or None."""

    cameras: tuple[str, ...]
    layers: tuple[int, int] | None


def unit_flops(config: Pi0Config) -> tuple[float, float]:
    """(FLOPs of one SigLIP pass, FLOPs of one Gemma layer over the prefix), matmuls only."""
    v = config.vision
    n = v.num_patches
    siglip = v.depth * (2 * n * (4 * v.width**2 + 2 * v.width * v.mlp_dim) + 4 * n * n * v.width)
    g = config.vlm
    p = config.prefix_len
    proj = g.width * g.head_dim * (2 * g.num_heads + 2 * g.num_kv_heads) + 3 * g.width * g.mlp_dim
    layer = 2 * p * proj + 4 * p * p * g.num_heads * g.head_dim
    return float(siglip), float(layer)


def plan_pieces(
    config: Pi0Config, num_pieces: int, unit_costs: tuple[float, float] | None = None
) -> tuple[Piece, ...]:
    """The prefill's units (cameras, then layers) in `num_pieces` contiguous groups of about
    equal cost; every piece has at least one unit.

    unit_costs: (cost of one SigLIP pass, cost of one Gemma layer) in any one unit, e.g. the
    seconds `ravel_jax.runtime.kernels.measure_unit_costs` finds on the device; None: FLOPs
    (`unit_flops`), which undercounts SigLIP where its smaller matmuls run less efficiently.
    """
    cameras, depth = config.image_keys, config.vlm.depth
    units = len(cameras) + depth
    if not 1 <= num_pieces <= units:
        raise ValueError(f"pieces must be in 1..{units} (cameras + layers), got {num_pieces}")
    siglip, layer = unit_flops(config) if unit_costs is None else unit_costs
    if not (siglip > 0 and layer > 0):
        raise ValueError(f"unit costs must be positive, got {(siglip, layer)}")
    cost = np.cumsum([siglip] * len(cameras) + [layer] * depth)
    bounds = [0]
    for i in range(1, num_pieces):
        cut = int(np.argmin(np.abs(cost - cost[-1] * i / num_pieces))) + 1
        bounds.append(min(max(cut, bounds[-1] + 1), units - (num_pieces - i)))
    bounds.append(units)
    pieces = []
    for start, stop in zip(bounds[:-1], bounds[1:]):
        cams = tuple(cameras[start : min(stop, len(cameras))])
        first, last = max(start - len(cameras), 0), stop - len(cameras)
        pieces.append(Piece(cams, (first, last) if last > first else None))
    return tuple(pieces)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PrefillCarry:
    """A prefill in progress.

    tokens: [B, P, D] the prefix stream in the LLM's dtype: embedded tokens until the first
      layer piece, then the residual after the last layer run.
    input_mask: [B, P] bool, valid prefix tokens.
    kv: [L, B, 2, P, K, Hd] the keys and values of the layers run so far (zeros elsewhere;
      `KVCache`'s layout).
    """

    tokens: Array
    input_mask: Array
    kv: Array


def start_carry(model: Pi0, obs) -> PrefillCarry:
    """The empty carry of `obs`: text embedded, image slots zero, masks as `embed_prefix`'s."""
    config = model.config
    llm = model.PaliGemma.llm
    batch = obs.tokenized_prompt.shape[0]
    n = config.vision.num_patches
    image_part = len(config.image_keys) * n
    text = llm.embed(obs.tokenized_prompt)
    tokens = jnp.concatenate(
        [jnp.zeros((batch, image_part, text.shape[-1]), llm.dtype), text.astype(llm.dtype)], axis=1
    )
    masks = [jnp.repeat(obs.image_masks[key][:, None], n, axis=1) for key in config.image_keys]
    input_mask = jnp.concatenate([*masks, obs.tokenized_prompt_mask], axis=1)
    g = config.vlm
    cache_shape = (g.depth, batch, 2, tokens.shape[1], g.num_kv_heads, g.head_dim)
    return PrefillCarry(tokens, input_mask, jnp.zeros(cache_shape, llm.dtype))


def run_piece(model: Pi0, piece: Piece, carry: PrefillCarry, obs) -> PrefillCarry:
    """Runs one piece on `carry` (the cameras read `obs.images`)."""
    config = model.config
    llm = model.PaliGemma.llm
    n = config.vision.num_patches
    tokens = carry.tokens
    if piece.cameras:
        per_camera = model.embed_images([obs.images[key] for key in piece.cameras])
        for key, image_tokens in zip(piece.cameras, per_camera):
            offset = config.image_keys.index(key) * n
            tokens = jax.lax.dynamic_update_slice_in_dim(
                tokens, image_tokens.astype(llm.dtype), offset, axis=1
            )
    kv = carry.kv
    if piece.layers is not None:
        start, stop = piece.layers
        input_mask = carry.input_mask
        mask = PrefixMask(input_mask)  # the prefix attends bidirectionally
        positions = jnp.cumsum(input_mask.astype(jnp.int32), axis=1) - 1

        def body(layer, xs, _):
            return layer(xs, positions, mask, [None, None], None)

        (tokens, _), piece_kv = scan_layer_range(
            llm.layers, body, [tokens, None], None, start, stop, unroll=llm.unroll
        )
        kv = jax.lax.dynamic_update_slice_in_dim(kv, piece_kv.kv, start, axis=0)
    return PrefillCarry(tokens, carry.input_mask, kv)


def finish(carry: PrefillCarry) -> PrefixContext:
    """The context of a carry whose every piece has run."""
    return PrefixContext(kv_cache=KVCache(carry.kv), prefix_mask=carry.input_mask)
