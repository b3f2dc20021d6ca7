"""Attention of a few suffix tokens to a cached prefix and to themselves, as two Pallas kernels:
one split over the keys (flash-decoding), one that joins the splits.

The action expert's cached calls (a rolling step, an Euler step) have T = 10 query tokens and
P = 968 cached keys. XLA runs that attention as eight kernels per layer: the new k and v joined
to copies of the cache, the logits GEMM, the softmax, both GEMM operands padded to 1,024 keys,
the PV GEMM and its split-K reduction (benchmarks/RESULTS.md, "Kernel launches per call"). Here
the cache is read where it lies, in the whole stack of layers (a slice of one layer would be
copied out for the kernel), and the softmax stays on chip.

Grid: (batch, KV head, block of 16 query rows, block of keys). The rows of KV head k are its
G = N / K query heads at each of the T tokens, row r = t * G + g, so the G heads that share k's
keys read them together. With `keys_per_block` 64 (the default), key block j < ceil(P / 64) is
cached keys [64 j, 64 j + 64) (the last starts at P - 64 and masks the keys block j - 1 took, so
no read leaves the array); the last block is the T new keys, padded to a multiple of 16 with
masked keys. At pi0.5 size that is
1 x 1 x 5 x 17 = 85 programs, each one [16, 64] tile of logits: an earlier form walked the keys
in 5 programs and made the rolling step 1.27x slower (H200, 31e6ced). Each program writes its
block's unnormalised output and its row maxima and sums; the join (one program per row block
and 32 head-dim columns, loading every block's partials at once: a loop over the 17 blocks took
14 us a layer on the H100, fa20800) rescales them to the rows' global maximum (a block whose
keys are all masked gets weight exp(MASK_VALUE - max) = 0) and writes the output. Each program
may let the next kernel launch as it starts (`grid_dependency`).

Numerics: logits and softmax in float32, as openpi; the unnormalised probabilities are rounded
to the value dtype for the PV product (openpi rounds the normalised ones), so outputs agree
with the einsum path to the value dtype's rounding, not bit for bit.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from ravel_jax.models.grid_dependency import release_dependents

Array = jax.Array

ROWS = 16  # query rows per program; Triton's smallest dot tile
KEYS = 64  # cached keys per program (the default; a power of two, at least ROWS)
MASK_VALUE = -2.3819763e38  # openpi's mask value, finite so that a fully masked block stays finite
JOIN_COLUMNS = 32  # head-dim columns per program of the join (fewer where the head dim is)


def _round_up(n: int, m: int) -> int:
    return -(-n // m) * m


class _Rows(NamedTuple):
    """A KV head's query rows, R = T * G (row t * G + g), and R and the T new keys each padded
    to whole blocks of 16."""

    rows: int
    rows_padded: int
    new_padded: int


def _rows(tokens: int, heads: int, kv_heads: int) -> _Rows:
    rows = tokens * (heads // kv_heads)
    return _Rows(rows, _round_up(rows, ROWS), _round_up(tokens, ROWS))


class QkvRows(NamedTuple):
    """Where the kernel finds q and the new keys and values when they come as the q/k/v
    projection's rows [B * T, (N + 2K) H] (RoPE applied, q scaled: `decode_gemms.norm_matmul`
    with `Rope`) instead of packed per KV head: T tokens per batch row, N query heads."""

    tokens: int
    heads: int


def _kernel(
    layer_ref, new_ref, kv_ref, bias_ref, acc_ref, max_ref, sum_ref,
    *, cache_len: int, block: int, new_len: int, qkv_rows: QkvRows | None, interpret: bool,
):
    """One program: rows [16 r, 16 r + 16) of KV head k of batch b against key block j.

    layer_ref [1] int32; new_ref [B, K, R + 2 Tn, H], per KV head its R query rows, then its
    Tn new keys and Tn new values (or, with qkv_rows, the projection's rows [B T, (N + 2K) H]);
    kv_ref [L, B, 2, P, K, H] (the cache stack); bias_ref [B, R, P + Tn] float32 (0 where a row
    may attend, MASK_VALUE elsewhere); acc_ref [B, K, J, R, H], max_ref and sum_ref
    [B, K, J, R], float32.
    """
    b, k, j = pl.program_id(0), pl.program_id(1), pl.program_id(3)
    r = release_dependents(pl.program_id(2), interpret=interpret)
    rows = pl.ds(r * ROWS, ROWS)
    head_dim = kv_ref.shape[-1]
    if qkv_rows is None:
        q = new_ref[b, k, rows, :]  # [16, H]
        keys = new_ref.shape[2] - 2 * new_len

        def new_block(which):  # 0: the new keys, 1: the new values
            return new_ref[b, k, pl.ds(keys + which * new_len, new_len), :]
    else:
        # Query row r = t G + g is head k G + g of token t: a gather from the projection's rows.
        tokens, heads = qkv_rows
        groups = heads // kv_ref.shape[4]
        row = r * ROWS + jnp.arange(ROWS)
        token = jnp.minimum(row // groups, tokens - 1)
        columns = (k * groups + row % groups)[:, None] * head_dim + jnp.arange(head_dim)[None, :]
        q = plgpu.load(new_ref.at[(b * tokens + token)[:, None] + 0 * columns, columns])
        first = b * tokens
        valid = (jnp.arange(new_len) < tokens)[:, None]

        def new_block(which):
            head = heads + which * kv_ref.shape[4] + k
            tile = new_ref.at[pl.ds(first, new_len), pl.ds(head * head_dim, head_dim)]
            return plgpu.load(tile, mask=valid, other=0)
    cached_blocks = pl.cdiv(cache_len, block)

    def attend(k_block, v_block, bias):
        """Writes the block's partial softmax of k_block, v_block [n, H] and bias [16, n]."""
        logits = plgpu.dot(q, k_block, trans_b=True) + bias  # [16, n] float32
        top = jnp.max(logits, axis=1)
        p = jnp.exp(logits - top[:, None])
        max_ref[b, k, j, rows] = top
        sum_ref[b, k, j, rows] = jnp.sum(p, axis=1)
        acc_ref[b, k, j, rows, :] = plgpu.dot(p.astype(v_block.dtype), v_block)

    @pl.when(j < cached_blocks)
    def _cached():
        layer = layer_ref[0]
        start = jnp.minimum(j * block, cache_len - block)
        span = pl.ds(start, block)
        # The last block starts early; the keys before j * block belong to block j - 1.
        fresh = (start + jnp.arange(block)) >= j * block
        bias = jnp.where(fresh[None, :], bias_ref[b, rows, span], MASK_VALUE)
        attend(kv_ref[layer, b, 0, span, k, :], kv_ref[layer, b, 1, span, k, :], bias)

    @pl.when(j == cached_blocks)
    def _new():
        bias = bias_ref[b, rows, pl.ds(cache_len, new_len)]
        attend(new_block(0), new_block(1), bias)


def _join_kernel(acc_ref, max_ref, sum_ref, out_ref, *, blocks: int, columns: int, interpret: bool):
    """One program: rows [16 r, 16 r + 16) of KV head k of batch b, columns [c C, c C + C) of
    the head dim (C = `columns`), joined over the `blocks` key blocks in one pass: every
    block's partials are loaded at once (no loop over the blocks, whose loads would wait on
    each other).

    acc_ref [B, K, Jp, R, H], max_ref and sum_ref [B, K, Jp, R] (float32; Jp >= blocks a power
    of two, the rows past `blocks` never written nor read); out_ref [B, K, R, H].
    """
    b, k, c = pl.program_id(0), pl.program_id(1), pl.program_id(3)
    r = release_dependents(pl.program_id(2), interpret=interpret)
    rows = pl.ds(r * ROWS, ROWS)
    valid = jnp.arange(max_ref.shape[2]) < blocks
    maxima = plgpu.load(max_ref.at[b, k, :, rows], mask=valid[:, None], other=MASK_VALUE)  # [Jp, 16]
    sums = plgpu.load(sum_ref.at[b, k, :, rows], mask=valid[:, None], other=0)
    span = pl.ds(c * columns, columns)
    acc = plgpu.load(acc_ref.at[b, k, :, rows, span], mask=valid[:, None, None], other=0)
    # A masked block (or a padded one) has weight exp(MASK_VALUE - top) = 0.
    weight = jnp.exp(maxima - jnp.max(maxima, axis=0)[None, :])
    numerator = jnp.sum(weight[:, :, None] * acc, axis=0)
    out_ref[b, k, rows, span] = (numerator / jnp.sum(weight * sums, axis=0)[:, None]).astype(out_ref.dtype)


def _check_cache(cache: Array, b: int, t: int, h: int, mask: Array, keys_per_block: int) -> None:
    if cache.ndim != 6 or cache.shape[1:3] != (b, 2) or cache.shape[-1] != h:
        raise ValueError(f"decode_attention cache: expected [L, {b}, 2, P, K, {h}], found {cache.shape}")
    cache_len = cache.shape[3]
    if mask.shape != (b, t, cache_len + t):
        raise ValueError(f"decode_attention mask: expected {(b, t, cache_len + t)}, found {mask.shape}")
    if keys_per_block < ROWS or keys_per_block & (keys_per_block - 1):
        raise ValueError(f"keys_per_block must be a power of two >= {ROWS}, got {keys_per_block}")
    if cache_len < ROWS:
        raise ValueError(f"decode_attention needs a cached prefix of at least {ROWS} keys, found {cache_len}")


def _attend(new, cache, layer, mask, heads, out_dtype, keys_per_block, interpret, qkv_rows):
    """The two kernels over `new` (packed, or the projection's rows with `qkv_rows`) ->
    [B, T, N, H] in out_dtype."""
    b, t = mask.shape[:2]
    cache_len, kv_heads, h = cache.shape[3:]
    groups = heads // kv_heads
    rows, rows_padded, new_padded = _rows(t, heads, kv_heads)
    block = keys_per_block if cache_len >= keys_per_block else ROWS
    key_blocks = -(-cache_len // block) + 1
    # bias [B, R, P + Tn]: each query's mask row, repeated for its G heads; padding masked.
    bias = jnp.where(mask, 0.0, MASK_VALUE).astype(jnp.float32)
    bias = jnp.pad(bias, ((0, 0), (0, 0), (0, new_padded - t)), constant_values=MASK_VALUE)
    bias = jnp.repeat(bias, groups, axis=1)
    bias = jnp.pad(bias, ((0, 0), (0, rows_padded - rows), (0, 0)), constant_values=MASK_VALUE)
    layer = jnp.reshape(jnp.asarray(layer, jnp.int32), (1,))

    # The partials' block axis padded to a power of two, for the join's one-pass loads.
    blocks_padded = 1 << (key_blocks - 1).bit_length()
    join_columns = math.gcd(JOIN_COLUMNS, h)  # heads of 16 (the fixtures') take 16
    partial = jax.ShapeDtypeStruct((b, kv_heads, blocks_padded, rows_padded), jnp.float32)
    partials = pl.pallas_call(
        functools.partial(
            _kernel, cache_len=cache_len, block=block, new_len=new_padded, qkv_rows=qkv_rows,
            interpret=interpret,
        ),
        out_shape=(
            jax.ShapeDtypeStruct((b, kv_heads, blocks_padded, rows_padded, h), jnp.float32),
            partial,
            partial,
        ),
        grid=(b, kv_heads, rows_padded // ROWS, key_blocks),
        compiler_params=plgpu.CompilerParams(num_warps=4, num_stages=1),
        interpret=interpret,
        name="decode_attention",
    )(layer, new, cache, bias)
    out = pl.pallas_call(
        functools.partial(_join_kernel, blocks=key_blocks, columns=join_columns, interpret=interpret),
        out_shape=jax.ShapeDtypeStruct((b, kv_heads, rows_padded, h), out_dtype),
        grid=(b, kv_heads, rows_padded // ROWS, h // join_columns),
        compiler_params=plgpu.CompilerParams(num_warps=8, num_stages=1),
        interpret=interpret,
        name="decode_attention_join",
    )(*partials)
    out = out[:, :, :rows].reshape(b, kv_heads, t, groups, h).transpose(0, 2, 1, 3, 4)
    return out.reshape(b, t, heads, h)


def decode_attention(
    q: Array, cache: Array, layer: Array | int, k_new: Array, v_new: Array, mask: Array,
    *, keys_per_block: int = KEYS, interpret: bool = False,
) -> Array:
    """softmax(q [cache k ; new k]^T + mask) [cache v ; new v], without joining the arrays.

    Args:
      q: [B, T, N, H], RoPE applied and scaled by H^-0.5.
      cache: [L, B, 2, P, K, H], the prefix's keys (after RoPE) and values of every layer
        (`ravel_jax.models.gemma.KVCache`'s layout); P >= 16.
      layer: which layer of `cache` to attend to, an int or an int32 scalar (traced in a scan).
      k_new, v_new: [B, T, K, H], the queries' own keys and values (k after RoPE).
      mask: [B, T, P + T] bool, which keys each query may attend; every query must attend to
        at least one key (the suffix tokens of a cached call attend at least to themselves).
      keys_per_block: cached keys per program, a power of two >= 16 (a cache shorter than
        that takes blocks of 16).
      interpret: run in Pallas's interpreter (any backend, slow), for checking on the CPU;
        otherwise the kernels are compiled by Triton and need an NVIDIA GPU.

    Returns:
      [B, T, N, H] in q's dtype.
    """
    b, t, n, h = q.shape
    _check_cache(cache, b, t, h, mask, keys_per_block)
    kv_heads = cache.shape[4]
    if k_new.shape != (b, t, kv_heads, h) or v_new.shape != k_new.shape:
        raise ValueError(
            f"decode_attention: k_new and v_new must be {(b, t, kv_heads, h)}; found "
            f"{k_new.shape}, {v_new.shape}"
        )
    groups = n // kv_heads
    rows, rows_padded, new_padded = _rows(t, n, kv_heads)
    # Per KV head: its query rows r = t * G + g, then its new keys and values, each padded, in
    # one array [B, K, R + 2 Tn, H] (one XLA fusion makes it, where three arrays take three).
    q_rows = q.reshape(b, t, kv_heads, groups, h).transpose(0, 2, 1, 3, 4).reshape(b, kv_heads, rows, h)
    pad = lambda x, n: jnp.pad(x.astype(cache.dtype), ((0, 0), (0, 0), (0, n), (0, 0)))  # noqa: E731
    new = jnp.concatenate(
        [
            pad(q_rows, rows_padded - rows),
            pad(k_new.transpose(0, 2, 1, 3), new_padded - t),
            pad(v_new.transpose(0, 2, 1, 3), new_padded - t),
        ],
        axis=2,
    )
    return _attend(new, cache, layer, mask, n, q.dtype, keys_per_block, interpret, None)


def decode_attention_qkv(
    qkv: Array, cache: Array, layer: Array | int, mask: Array, heads: int,
    *, keys_per_block: int = KEYS, interpret: bool = False,
) -> Array:
    """`decode_attention` of q and the new keys and values as one projection's rows, read in
    place: qkv [B, T, (N + 2K) H] (q heads, then k, then v; RoPE applied, q scaled by H^-0.5,
    as `ravel_jax.models.decode_gemms.norm_matmul` with `Rope` makes them), heads = N; the
    other arguments and the result as `decode_attention`'s, in qkv's dtype."""
    b, t, width = qkv.shape
    kv_heads, h = cache.shape[4:]
    _check_cache(cache, b, t, h, mask, keys_per_block)
    if width != (heads + 2 * kv_heads) * h:
        raise ValueError(
            f"decode_attention_qkv: qkv must be [{b}, {t}, (N + 2K) H] = {(heads + 2 * kv_heads) * h} "
            f"columns for N = {heads} query heads, found {qkv.shape}"
        )
    rows = qkv.reshape(b * t, width).astype(cache.dtype)
    return _attend(rows, cache, layer, mask, heads, qkv.dtype, keys_per_block, interpret, QkvRows(t, heads))
