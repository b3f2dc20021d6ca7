"""Attention of a few suffix tokens to a cached prefix and to themselves, as one Pallas kernel.

The action expert's cached calls (a rolling step, an Euler step) have T = 10 query tokens and
P = 968 cached keys. XLA runs that attention as eight kernels per layer: the new k and v joined
to copies of the cache, the logits GEMM, the softmax, both GEMM operands padded to 1,024 keys,
the PV GEMM and its split-K reduction (benchmarks/RESULTS.md, "Kernel launches per call"). This
kernel reads the cache where it lies, keeps the softmax on chip (online, in float32) and writes
the output: one launch.

Grid: (batch, KV head, block of 16 query rows). The rows of KV head k are its G = N / K query
heads at each of the T tokens, row r = t * G + g, so the G heads that share k's keys read them
once per row block. Each program walks the P cached keys in blocks of 64 (the last block starts
at P - 64 and masks the keys an earlier block took, so no read leaves the array), then the T new
keys, padded to a multiple of 16 with masked keys.

Numerics: logits and softmax in float32, as openpi; the unnormalised probabilities are rounded
to the value dtype for the PV product (openpi rounds the normalised ones), so outputs agree
with the einsum path to the value dtype's rounding, not bit for bit.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

Array = jax.Array

ROWS = 16  # query rows per program; Triton's smallest dot tile
KEYS = 64  # cached keys per step of a program's walk
MASK_VALUE = -2.3819763e38  # openpi's mask value, finite so that a fully masked block stays finite


def _round_up(n: int, m: int) -> int:
    return -(-n // m) * m


def _kernel(q_ref, kc_ref, vc_ref, kn_ref, vn_ref, bias_ref, out_ref, *, cache_len: int, block: int):
    """One program: rows [16 r, 16 r + 16) of KV head k of batch b.

    q_ref [B, K, R, H]; kc_ref, vc_ref [B, P, K, H]; kn_ref, vn_ref [B, Tn, K, H];
    bias_ref [B, R, P + Tn] float32 (0 where a row may attend, MASK_VALUE elsewhere);
    out_ref [B, K, R, H].
    """
    b, k, r = pl.program_id(0), pl.program_id(1), pl.program_id(2)
    rows = pl.ds(r * ROWS, ROWS)
    q = q_ref[b, k, rows, :]  # [16, H]
    head_dim = q.shape[-1]

    def attend(carry, k_block, v_block, bias):
        """Online-softmax update with k_block, v_block [n, H] and bias [16, n]."""
        m, l, acc = carry
        logits = plgpu.dot(q, k_block, trans_b=True) + bias  # [16, n] float32
        m_new = jnp.maximum(m, jnp.max(logits, axis=1))
        scale = jnp.exp(m - m_new)
        p = jnp.exp(logits - m_new[:, None])
        l = l * scale + jnp.sum(p, axis=1)
        acc = acc * scale[:, None] + plgpu.dot(p.astype(v_block.dtype), v_block)
        return m_new, l, acc

    def cached_block(j, carry):
        start = jnp.minimum(j * block, cache_len - block)
        span = pl.ds(start, block)
        bias = bias_ref[b, rows, span]
        # The last block starts early; the keys before j * block belong to block j - 1.
        fresh = (start + jnp.arange(block)) >= j * block
        bias = jnp.where(fresh[None, :], bias, MASK_VALUE)
        return attend(carry, kc_ref[b, span, k, :], vc_ref[b, span, k, :], bias)

    carry = (
        jnp.full((ROWS,), MASK_VALUE, jnp.float32),
        jnp.zeros((ROWS,), jnp.float32),
        jnp.zeros((ROWS, head_dim), jnp.float32),
    )
    carry = jax.lax.fori_loop(0, pl.cdiv(cache_len, block), cached_block, carry)
    new_len = kn_ref.shape[1]
    new = pl.ds(0, new_len)
    carry = attend(
        carry, kn_ref[b, new, k, :], vn_ref[b, new, k, :], bias_ref[b, rows, pl.ds(cache_len, new_len)]
    )
    _, l, acc = carry
    out_ref[b, k, rows, :] = (acc / l[:, None]).astype(out_ref.dtype)


def decode_attention(
    q: Array, k_cache: Array, v_cache: Array, k_new: Array, v_new: Array, mask: Array,
    *, interpret: bool = False,
) -> Array:
    """softmax(q [cache k ; new k]^T + mask) [cache v ; new v], without joining the arrays.

    Args:
      q: [B, T, N, H], RoPE applied and scaled by H^-0.5.
      k_cache, v_cache: [B, P, K, H], the prefix (k after RoPE); P >= 16.
      k_new, v_new: [B, T, K, H], the queries' own keys and values (k after RoPE).
      mask: [B, T, P + T] bool, which keys each query may attend; every query must attend to
        at least one key (the suffix tokens of a cached call attend at least to themselves).
      interpret: run in Pallas's interpreter (any backend, slow), for checking on the CPU;
        otherwise the kernel is compiled by Triton and needs an NVIDIA GPU.

    Returns:
      [B, T, N, H] in q's dtype.
    """
    b, t, n, h = q.shape
    _, cache_len, kv_heads, _ = k_cache.shape
    if mask.shape != (b, t, cache_len + t):
        raise ValueError(f"decode_attention mask: expected {(b, t, cache_len + t)}, found {mask.shape}")
    if k_new.shape != (b, t, kv_heads, h) or v_new.shape != k_new.shape or v_cache.shape != k_cache.shape:
        raise ValueError(
            f"decode_attention: k_new / v_new must be {(b, t, kv_heads, h)} and v_cache "
            f"{k_cache.shape}; found {k_new.shape}, {v_new.shape}, {v_cache.shape}"
        )
    if cache_len < ROWS:
        raise ValueError(f"decode_attention needs a cached prefix of at least {ROWS} keys, found {cache_len}")
    groups = n // kv_heads
    rows, rows_padded = t * groups, _round_up(t * groups, ROWS)
    new_padded = _round_up(t, ROWS)
    block = KEYS if cache_len >= KEYS else ROWS

    # Query rows r = t * G + g per KV head: [B, K, R, H] (a view for one KV head).
    q_rows = q.reshape(b, t, kv_heads, groups, h).transpose(0, 2, 1, 3, 4).reshape(b, kv_heads, rows, h)
    q_rows = jnp.pad(q_rows, ((0, 0), (0, 0), (0, rows_padded - rows), (0, 0)))
    pad_new = ((0, 0), (0, new_padded - t), (0, 0), (0, 0))
    k_new, v_new = jnp.pad(k_new, pad_new), jnp.pad(v_new, pad_new)
    # bias [B, R, P + Tn]: each query's mask row, repeated for its G heads; padding masked.
    bias = jnp.where(mask, 0.0, MASK_VALUE).astype(jnp.float32)
    bias = jnp.pad(bias, ((0, 0), (0, 0), (0, new_padded - t)), constant_values=MASK_VALUE)
    bias = jnp.repeat(bias, groups, axis=1)
    bias = jnp.pad(bias, ((0, 0), (0, rows_padded - rows), (0, 0)), constant_values=MASK_VALUE)

    out = pl.pallas_call(
        functools.partial(_kernel, cache_len=cache_len, block=block),
        out_shape=jax.ShapeDtypeStruct((b, kv_heads, rows_padded, h), q.dtype),
        grid=(b, kv_heads, rows_padded // ROWS),
        compiler_params=plgpu.CompilerParams(num_warps=4, num_stages=2),
        interpret=interpret,
        name="decode_attention",
    )(q_rows, k_cache, v_cache, k_new, v_new, bias)
    out = out[:, :, :rows].reshape(b, kv_heads, t, groups, h).transpose(0, 2, 1, 3, 4)
    return out.reshape(b, t, n, h)
