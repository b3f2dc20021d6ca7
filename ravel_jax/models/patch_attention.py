"""SigLIP's attention over an image's patches as one Pallas kernel that reads q, k and v in the
fused q/k/v projection's rows and writes its output where the output projection reads it.

In the serving layout (`ravel_jax.models.serving`) SigLIP's q, k and v are one product
[B P, 3 N H] (columns: q heads, then k, then v). XLA runs the attention over it as six kernels
a layer at pi0.5 size (3 cameras of P = 256 patches, N = 16 heads of H = 72; count_kernels.py's
HLO): two transposes that sort the product into per-head q, k and v (adding the bias and
scaling q), the logits GEMM, the softmax, the PV GEMM and a transpose back to [B P, N H];
cuDNN's fused kernel (`attention="cudnn"`) was no faster in the prefill (benchmarks/RESULTS.md,
"SigLIP's attention on cuDNN"). Here one kernel does all of it.

Grid: (image b and head n, block of 64 query patches). Each program loads its queries and all P
keys and values of its head from the product's rows (P and H padded to powers of two with
masked loads, so no transposed copy exists), adds the bias, scales q, takes the logits, the
softmax and the PV product on chip, and stores its [64, H] output tile at columns [n H, n H + H)
of the output rows. At pi0.5 size: 48 x 4 = 192 programs.

Numerics follow openpi's activation-dtype path step by step: the product rounded to the
activation dtype (the GEMM's output), the bias added and q divided by sqrt(H) in that dtype, the
logits rounded to it (the einsum's output), exp of the logits less their row maximum rounded to
it, the sum in float32 rounded to it, the probabilities divided and rounded, and the PV product
accumulated in float32 and rounded. XLA's own reduction order differs, so outputs agree with
the "xla" path to the activation dtype's rounding, not bit for bit.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from ravel_jax.models.grid_dependency import release_dependents

Array = jax.Array

QUERIES = 64  # query patches per program


def _pow2(n: int) -> int:
    return 1 << (n - 1).bit_length()


def _kernel(
    product_ref, bias_ref, out_ref, *, patches: int, heads: int, head_dim: int, block: int,
    scale: float, interpret: bool,
):
    """One program: query patches [64 i, 64 i + 64) of head n of image b.

    product_ref [B P, 3 N H] (the q/k/v product before its bias); bias_ref [3 N H];
    out_ref [B P, N H].
    """
    b, n = pl.program_id(0) // heads, pl.program_id(0) % heads
    i = release_dependents(pl.program_id(1), interpret=interpret)
    dtype = out_ref.dtype
    width = product_ref.shape[1]
    dims = jnp.arange(_pow2(head_dim))
    dim_valid = dims < head_dim

    def load(which: int, first, count: int) -> Array:
        """[count, Hp] of q (which 0), k (1) or v (2) for patches [first, first + count), the
        bias added in the activation dtype; padded patches and head dims load as 0."""
        patch = first + jnp.arange(count)
        valid = (patch < patches)[:, None] & dim_valid[None, :]
        column = jnp.minimum((which * heads + n) * head_dim + dims, width - 1)
        row = b * patches + jnp.minimum(patch, patches - 1)
        x = plgpu.load(product_ref.at[row[:, None] + 0 * column[None, :], column[None, :] + 0 * row[:, None]],
                       mask=valid, other=0)
        bias = plgpu.load(bias_ref.at[column], mask=dim_valid, other=0)
        return jnp.where(valid, (x.astype(jnp.float32) + bias.astype(jnp.float32)[None, :]).astype(dtype), 0)

    keys = _pow2(patches)
    q = (load(0, i * block, block).astype(jnp.float32) / scale).astype(dtype)  # [64, Hp]
    k = load(1, 0, keys)  # [Pp, Hp]
    v = load(2, 0, keys)
    logits = plgpu.dot(q, k, trans_b=True).astype(dtype).astype(jnp.float32)  # [64, Pp]
    logits = jnp.where((jnp.arange(keys) < patches)[None, :], logits, -jnp.inf)
    top = jnp.max(logits, axis=1)
    e = jnp.exp((logits - top[:, None]).astype(dtype).astype(jnp.float32)).astype(dtype).astype(jnp.float32)
    total = jnp.sum(e, axis=1).astype(dtype).astype(jnp.float32)
    probs = (e / total[:, None]).astype(dtype)
    out = plgpu.dot(probs, v).astype(dtype)  # [64, Hp]
    # Padded patches and head dims store nowhere: their indices lie past the array's end (the
    # interpreter drops those; an index inside it, even masked, would be written there).
    patch = i * block + jnp.arange(block)
    row = jnp.where(patch < patches, b * patches, out_ref.shape[0]) + patch
    column = jnp.where(dim_valid, n * head_dim, out_ref.shape[1]) + dims
    valid = (patch < patches)[:, None] & dim_valid[None, :]
    plgpu.store(out_ref.at[row[:, None] + 0 * column[None, :], column[None, :] + 0 * row[:, None]], out, mask=valid)


def patch_attention(product: Array, bias: Array, heads: int, *, interpret: bool = False) -> Array:
    """Multi-head softmax attention of every patch to every patch of its image, from the fused
    q/k/v product: softmax(q k^T / sqrt(H)) v per head, q, k, v = product + bias.

    Args:
      product: [B, P, 3 N H], x @ qkv.w in the activation dtype, without its bias (columns: q
        heads, then k, then v; `ravel_jax.models.serving.fuse_siglip_projections`).
      bias: [3 N H], qkv.b.
      heads: N.
      interpret: run in Pallas's interpreter (any backend, slow), for checking on the CPU;
        otherwise Triton compiles the kernel for an NVIDIA GPU.

    Returns:
      [B, P, N H] in product's dtype, heads then head dims (what out_proj.w [N H, W] reads).
    """
    b, p, width = product.shape
    if width % (3 * heads) or bias.shape != (width,):
        raise ValueError(
            f"patch_attention: product must be [B, P, 3 N H] with N = {heads} and bias [3 N H]; "
            f"found {product.shape} and {bias.shape}"
        )
    head_dim = width // (3 * heads)
    block = min(QUERIES, _pow2(p))
    out = pl.pallas_call(
        functools.partial(
            _kernel, patches=p, heads=heads, head_dim=head_dim, block=block,
            scale=float(np.asarray(math.sqrt(head_dim)).astype(product.dtype)), interpret=interpret,
        ),
        out_shape=jax.ShapeDtypeStruct((b * p, heads * head_dim), product.dtype),
        grid=(b * heads, pl.cdiv(p, block)),
        compiler_params=plgpu.CompilerParams(num_warps=4, num_stages=1),
        interpret=interpret,
        name="patch_attention",
    )(product.reshape(b * p, width), bias.astype(product.dtype))
    return out.reshape(b, p, heads * head_dim)
