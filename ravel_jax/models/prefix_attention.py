"""The prefill's attention as one Mosaic GPU kernel (Hopper): flash attention over the prefix's
tokens with one KV head (Gemma 2B's), in openpi's masking semantics.

XLA runs a prefill layer's attention as three kernels: the logits GEMM writing float32 logits
[N, T, S] (30 MB a layer at pi0.5 size), the softmax reading them back, and the PV GEMM (0.71 ms
a prefill on an H100, benchmarks/RESULTS.md). Here each program keeps its query rows' logits on
chip: with one KV head the queries are the token-major rows [T * N, H] of q (row t * N + n is
token t, head n), every row attends over the same keys, and a block of 64 rows is one warpgroup's
accumulator. A memory warpgroup streams the keys and the values [block_kv, H] through TMA,
`stages` steps ahead; the compute warpgroup reads each step's key validity from global memory a
step ahead, and runs QK^T, the online softmax and PV with warpgroup MMAs, step j + 1's QK^T on
the tensor cores while step j's softmax runs (`_pipelined_steps`). All programs read the same
keys, so each starts its walk at another key block (`Tiling.stagger`).

Masking: a prefix attends bidirectionally, so openpi's mask is valid[t] & valid[s] for the
tokens' validity `valid` [B, T] (`gemma.PrefixMask`). Its logits are where(mask, q.k,
MASK_VALUE) in float32, and its softmax then gives a padding query (every logit MASK_VALUE) the
mean of all values; the kernel does the same (the logit is MASK_VALUE where the mask is off, and
the online softmax runs over all S keys).

Rows and keys: a last row block (or key block) that would run past the end starts early, at
rows - 64 (keys - block_kv); its rows shared with the block before are written again with the
same values, and its keys already counted are left out of the softmax. A TMA copy into the
swizzled shared-memory tiles must start at a multiple of their 8 rows (`geglu_gemm.TILE_ROWS`),
so rows and keys are padded to a multiple of 8 (pi0.5's 968 tokens of 8 heads need none), and
to one block where there are fewer; the padded keys are left out the same way.

Numerics: logits accumulate in float32 from the bf16 products, the softmax runs in float32 (in
base 2: the logits scaled by log2(e) before the mask), the probabilities are rounded to bf16 for
PV relative to the running maximum, and the output is divided by the sum at the end: it agrees
with openpi's einsums (`gemma.einsum_attention`) to bf16 rounding, not bit for bit (on an H100
its error against float32 was 0.0011 where openpi's bf16 einsums' was 0.0016).
"""

from __future__ import annotations

import functools
import math
import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

from ravel_jax.models.decode_attention import MASK_VALUE
from ravel_jax.models.geglu_gemm import padding, swizzled

Array = jax.Array

BLOCK_ROWS = 64  # query rows of one compute warpgroup (a warpgroup MMA's M)
LOG2E = math.log2(math.e)


class Tiling(NamedTuple):
    """`block_kv` keys per pipeline step, `stages` steps of keys and values in shared memory,
    `warpgroups` compute warpgroups per program (64 query rows each, sharing the stream), and
    `stagger`: each program starts its walk over the key blocks at another block. At head dim
    256 a stage is 64 KB (bf16 keys and values of 64 keys) and a warpgroup's query rows 32 KB,
    so 3 stages of one warpgroup (224 KB) is the most that fits an H100's 227 KB."""

    block_kv: int = 64
    stages: int = 2
    warpgroups: int = 1
    stagger: bool = True

    @classmethod
    def parse(cls, text: str) -> Tiling:
        """'KxS[wW][u]': K keys a step, S stages, W compute warpgroups (1 where left out), u for
        unstaggered walks; '64x3' is Tiling(64, 3), '64x2w2u' Tiling(64, 2, 2, stagger=False)."""
        match = re.fullmatch(r"(\d+)x(\d+)(?:w(\d+))?(u?)", text)
        if match is None:
            raise ValueError(f"prefix attention tiling {text!r} is not KxS[wW][u] (e.g. 64x2, 64x3, 64x2w2, 64x2u)")
        keys, stages, warpgroups, unstaggered = match.groups()
        return cls(int(keys), int(stages), int(warpgroups or 1), stagger=not unstaggered)


# The tiling `serving.use_prefix_attention` gives a model where it is given none (the benchmarks'
# --prefix-tiling sets another before they build their policies).
TILING = Tiling()


def _kernel(
    q_gmem, k_gmem, v_gmem, row_ok_gmem, key_ok_gmem, out_gmem, scoped, *, tiling: Tiling, keys: int,
    registers: bool,
):
    """q_gmem, out_gmem [B, R, H] (R >= 64 query rows, token-major: T * N, then padding);
    k_gmem, v_gmem [B, S', H] (S' >= block_kv: `keys` real keys, then padding), R and S'
    multiples of 8 (`geglu_gemm.padding`); row_ok_gmem [B, R] and key_ok_gmem [B, S'] float32, 1 where the
    row's (key's) token is valid. `registers`: see `prefix_attention`."""
    (q_smem, k_smem, v_smem, *p_smem), (k_ready, v_ready, q_ready), (k_free, v_free) = scoped
    block_kv, stages = tiling.block_kv, tiling.stages
    batch = lax.axis_index("batch")
    wg = lax.axis_index("wg")
    rows, h = q_gmem.shape[1:]
    steps = pl.cdiv(keys, block_kv)
    last_start = k_gmem.shape[1] - block_kv  # where a key block that would run past S' starts

    # Step j reads key block (j + program) mod steps where `tiling.stagger`, so that the
    # programs, which all read the same keys, read different blocks at a time.
    offset = lax.axis_index("rows") if tiling.stagger else 0

    def key_block(step):
        return lax.rem(step + offset, steps)

    def key_start(step):
        return jnp.minimum(key_block(step) * block_kv, last_start)

    @pl.when(wg < tiling.warpgroups)
    def _compute():
        plgpu.set_max_registers(232, action="increase")
        first = jnp.minimum((lax.axis_index("rows") * tiling.warpgroups + wg) * BLOCK_ROWS, rows - BLOCK_ROWS)
        q_tile = q_smem.at[wg]
        plgpu.copy_gmem_to_smem(q_gmem.at[batch, pl.ds(first, BLOCK_ROWS)], q_tile, q_ready.at[wg])
        row_ok = plgpu.load(
            row_ok_gmem.at[batch, pl.ds(first, BLOCK_ROWS)], layout=plgpu.Layout.WGMMA.reduce(1), optimized=False
        )
        row_ok = lax.broadcast_in_dim(row_ok > 0, (BLOCK_ROWS, block_kv), [0])
        plgpu.barrier_wait(q_ready.at[wg])

        def keys_of(slot):  # the slot's keys as QK^T's B operand [H, block_kv]
            return k_smem.at[slot].transpose((1, 0))

        def key_validity(step):
            """The validity [block_kv] (1 where valid) of the step's keys, from global memory:
            the loops load it a step ahead, so that its latency is off the step's path."""
            block = pl.ds(key_start(step), block_kv)
            return plgpu.load(key_ok_gmem.at[batch, block], layout=plgpu.Layout.WGMMA.reduce(0), optimized=False)

        def probabilities(s, key_ok, step, m, l):
            """The step's probabilities [64, block_kv] (relative to the new running maximum),
            the factor rescaling what came before, the new maximum and sum, of its logits s and
            its keys' validity key_ok [block_kv] (`key_validity`)."""
            key_ok = lax.broadcast_in_dim(key_ok > 0, (BLOCK_ROWS, block_kv), [1])
            # Keys of this step not counted before (a last block starting early) and not padding.
            key = plgpu.broadcasted_iota(jnp.int32, (BLOCK_ROWS, block_kv), 1, layout=plgpu.Layout.WGMMA)
            key = key + key_start(step)
            fresh = (key >= key_block(step) * block_kv) & (key < keys)
            s = jnp.where(row_ok & key_ok, s * LOG2E, MASK_VALUE)
            s = jnp.where(fresh, s, -jnp.inf)
            m_new = jnp.maximum(m, s.max(axis=1))
            alpha = jnp.exp2(m - m_new)
            p = jnp.exp2(s - lax.broadcast_in_dim(m_new, s.shape, [0]))
            rescale = lax.broadcast_in_dim(alpha, (BLOCK_ROWS, h), [0])
            return p.astype(v_smem.dtype), rescale, m_new, l * alpha + p.sum(axis=1)

        loop = (keys_of, v_smem, key_validity, probabilities, (k_ready, v_ready, k_free, v_free), steps, stages)
        if registers:
            acc, l = _pipelined_steps(q_tile, *loop)
        else:
            acc, l = _serial_steps(q_tile, *loop, p_smem[0].at[wg])
        q_tile[...] = (acc / lax.broadcast_in_dim(l, acc.shape, [0])).astype(q_tile.dtype)
        plgpu.commit_smem()
        plgpu.copy_smem_to_gmem(q_tile, out_gmem.at[batch, pl.ds(first, BLOCK_ROWS)])
        plgpu.wait_smem_to_gmem(0)

    @pl.when(wg == tiling.warpgroups)
    def _memory():
        plgpu.set_max_registers(40, action="decrease")

        def fetch(step, slot, wait: bool):
            """The step's keys, then its values, into `slot`, each once the slot's last keys
            (values) are consumed where `wait`."""
            block = pl.ds(key_start(step), block_kv)
            if wait:
                plgpu.barrier_wait(k_free.at[slot])
            plgpu.copy_gmem_to_smem(k_gmem.at[batch, block], k_smem.at[slot], k_ready.at[slot])
            if wait:
                plgpu.barrier_wait(v_free.at[slot])
            plgpu.copy_gmem_to_smem(v_gmem.at[batch, block], v_smem.at[slot], v_ready.at[slot])

        for step in range(min(stages, steps)):
            fetch(step, step, wait=False)

        @pl.loop(stages, steps)
        def _(step):
            fetch(step, lax.rem(step, stages), wait=True)


def _running_softmax() -> tuple[Array, Array]:
    """The online softmax's maximum (-inf) and sum (0) of 64 rows, in the accumulator's rows'
    layout."""
    reduced = plgpu.Layout.WGMMA.reduce(1)
    return (
        plgpu.layout_cast(jnp.full((BLOCK_ROWS,), -jnp.inf, jnp.float32), reduced),
        plgpu.layout_cast(jnp.zeros((BLOCK_ROWS,), jnp.float32), reduced),
    )


def _release(free, step, steps, stages):
    """Marks step's slot free in `free` (its keys' or values' barriers) where the memory
    warpgroup waits for it: where a later step, step + stages, reuses the slot."""

    @pl.when(step + stages < steps)
    def _():
        plgpu.barrier_arrive(free.at[lax.rem(step, stages)])


def _serial_steps(q_tile, keys_of, v_smem, key_validity, probabilities, barriers, steps, stages, p_tile):
    """The interpreter's step loop: each step's QK^T, then its softmax, then its PV from the
    probabilities in shared memory (p_tile [64, block_kv]), one after another. Returns the
    accumulator [64, H] and the softmax's sums [64]."""
    k_ready, v_ready, k_free, v_free = barriers
    h = v_smem.shape[-1]

    def step_fn(step, carry):
        acc, m, l, key_ok = carry
        slot = lax.rem(step, stages)
        following_ok = key_validity(step + 1)  # past the last step: a block read and not used
        plgpu.barrier_wait(k_ready.at[slot])

        def logits(acc_ref):
            plgpu.wgmma(acc_ref, q_tile, keys_of(slot))
            plgpu.wgmma_wait(0)
            return acc_ref[...]

        s = pl.run_scoped(logits, plgpu.ACC((BLOCK_ROWS, p_tile.shape[1]), jnp.float32))
        _release(k_free, step, steps, stages)
        p, alpha, m, l = probabilities(s, key_ok, step, m, l)
        p_tile[...] = p
        plgpu.commit_smem()
        plgpu.barrier_wait(v_ready.at[slot])

        def values(acc_ref):
            plgpu.wgmma(acc_ref, p_tile, v_smem.at[slot])
            plgpu.wgmma_wait(0)
            return acc_ref[...]

        acc = acc * alpha + pl.run_scoped(values, plgpu.ACC((BLOCK_ROWS, h), jnp.float32))
        _release(v_free, step, steps, stages)
        return acc, m, l, following_ok

    acc0 = plgpu.layout_cast(jnp.zeros((BLOCK_ROWS, h), jnp.float32), plgpu.Layout.WGMMA)
    acc, _, l, _ = lax.fori_loop(0, steps, step_fn, (acc0, *_running_softmax(), key_validity(0)))
    return acc, l


def _pipelined_steps(q_tile, keys_of, v_smem, key_validity, probabilities, barriers, steps, stages):
    """The GPU's step loop: step j + 1's QK^T runs on the tensor cores while step j's softmax
    runs, and step j's PV (its probabilities in registers as the A operand) accumulates in place
    while step j + 1's logits are read. In flight at step j's start, oldest first: QK^T of j,
    PV of j - 1. Returns the accumulator [64, H] and the softmax's sums [64]."""
    k_ready, v_ready, k_free, v_free = barriers
    block_kv, h = keys_of(0).shape[1], v_smem.shape[-1]
    zeros = plgpu.layout_cast(jnp.zeros((BLOCK_ROWS, block_kv), jnp.float32), plgpu.Layout.WGMMA)

    def wait_all():
        plgpu.wgmma_wait(0)

    @functools.partial(
        pl.run_scoped,
        s_ref=plgpu.ACC((BLOCK_ROWS, block_kv), jnp.float32),
        acc_ref=plgpu.ACC((BLOCK_ROWS, h), jnp.float32),
    )
    def result(s_ref, acc_ref):
        plgpu.barrier_wait(k_ready.at[0])
        plgpu.wgmma(s_ref, q_tile, keys_of(0))

        def step_fn(step, carry):
            m, l, key_ok = carry
            slot = lax.rem(step, stages)
            following_ok = key_validity(step + 1)  # past the last step: a block read and not used
            pl.when(step == 0)(wait_all)  # no PV in flight yet
            s = plgpu.wgmma_accumulator_load(s_ref, wait_n=1)  # this step's QK^T done
            _release(k_free, step, steps, stages)

            @pl.when(step + 1 < steps)
            def _():
                following = lax.rem(step + 1, stages)
                plgpu.barrier_wait(k_ready.at[following])
                s_ref[...] = zeros
                plgpu.wgmma(s_ref, q_tile, keys_of(following))

            pl.when(step + 1 == steps)(wait_all)  # the PV before it, nothing issued after
            p, alpha, m, l = probabilities(s, key_ok, step, m, l)
            acc = plgpu.wgmma_accumulator_load(acc_ref, wait_n=1)  # the step before's PV done
            pl.when(step > 0)(lambda: _release(v_free, step - 1, steps, stages))
            acc_ref[...] = acc * alpha
            plgpu.barrier_wait(v_ready.at[slot])
            plgpu.wgmma(acc_ref, p, v_smem.at[slot])
            return m, l, following_ok

        _, l, _ = lax.fori_loop(0, steps, step_fn, (*_running_softmax(), key_validity(0)))
        return plgpu.wgmma_accumulator_load(acc_ref, wait_n=0), l

    return result


def prefix_attention(
    q: Array, k: Array, v: Array, valid: Array, *, tiling: Tiling = Tiling(), registers: bool = True
) -> Array:
    """openpi's prefix attention with mask valid[t] & valid[s]: q [B, T, N, H] (RoPE applied,
    scaled), k and v [B, T, 1, H], valid [B, T] bool -> [B, T, N, H] in q's dtype. Needs a
    Hopper GPU (its warpgroup MMA: H100, H200).

    `registers` (the GPU's form) keeps each step's probabilities in registers as PV's operand
    and accumulates PV in place. Pallas's GPU interpret mode (`plgpu.force_gpu_interpret_mode`,
    which runs the kernel on the CPU) runs neither, so registers=False writes the probabilities
    to shared memory and adds each step's PV to the accumulator: the same products, with the
    accumulator's additions rounded in another order."""
    b, t, n, h = q.shape
    if k.shape != (b, t, 1, h) or v.shape != k.shape:
        raise ValueError(
            f"prefix_attention: k and v must be [B, T, 1, H] = {(b, t, 1, h)} (one KV head, the prefix's "
            f"own tokens); found {k.shape} and {v.shape}"
        )
    if valid.shape != (b, t):
        raise ValueError(f"prefix_attention: valid must be [B, T] = {(b, t)}; found {valid.shape}")
    if h % 64 or q.dtype != k.dtype or q.dtype != v.dtype or q.dtype not in (jnp.bfloat16, jnp.float16):
        raise ValueError(
            f"prefix_attention: q, k and v must share a 16-bit dtype with H a multiple of 64; "
            f"found {q.dtype}, {k.dtype}, {v.dtype} and H = {h}"
        )
    block_kv = tiling.block_kv
    rows = jnp.repeat(valid, n, axis=1).astype(jnp.float32)  # row t * N + n is token t
    keys = valid.astype(jnp.float32)
    q_rows = q.reshape(b, t * n, h)
    k_rows, v_rows = k.reshape(b, t, h), v.reshape(b, t, h)
    if (row_pad := padding(t * n, BLOCK_ROWS)) > 0:  # zero rows, dropped below
        q_rows = jnp.pad(q_rows, ((0, 0), (0, row_pad), (0, 0)))
        rows = jnp.pad(rows, ((0, 0), (0, row_pad)))
    if (key_pad := padding(t, block_kv)) > 0:  # keys the kernel leaves out
        pad = ((0, 0), (0, key_pad), (0, 0))
        k_rows, v_rows, keys = jnp.pad(k_rows, pad), jnp.pad(v_rows, pad), jnp.pad(keys, pad[:2])
    total_rows = q_rows.shape[1]
    programs = pl.cdiv(pl.cdiv(total_rows, BLOCK_ROWS), tiling.warpgroups)
    transforms = swizzled(h, q.dtype)

    def entry(*refs):
        pl.run_scoped(
            lambda *scoped: _kernel(*refs, scoped, tiling=tiling, keys=t, registers=registers),
            (
                plgpu.SMEM((tiling.warpgroups, BLOCK_ROWS, h), q.dtype, transforms=transforms),
                plgpu.SMEM((tiling.stages, block_kv, h), q.dtype, transforms=transforms),
                plgpu.SMEM((tiling.stages, block_kv, h), q.dtype, transforms=transforms),
                *(() if registers else [
                    plgpu.SMEM(
                        (tiling.warpgroups, BLOCK_ROWS, block_kv), q.dtype, transforms=swizzled(block_kv, q.dtype)
                    )
                ]),
            ),
            (
                plgpu.Barrier(num_barriers=tiling.stages),
                plgpu.Barrier(num_barriers=tiling.stages),
                plgpu.Barrier(num_barriers=tiling.warpgroups),
            ),
            (
                plgpu.Barrier(num_arrivals=tiling.warpgroups, num_barriers=tiling.stages),
                plgpu.Barrier(num_arrivals=tiling.warpgroups, num_barriers=tiling.stages),
            ),
            collective_axes="wg",
        )

    out = plgpu.kernel(
        entry,
        out_type=jax.ShapeDtypeStruct(q_rows.shape, q.dtype),
        grid=(programs, b),
        grid_names=("rows", "batch"),
        num_threads=tiling.warpgroups + 1,
        thread_name="wg",
        compiler_params=plgpu.CompilerParams(approx_math=True),
    )(q_rows, k_rows, v_rows, rows, keys)
    return out[:, : t * n].reshape(b, t, n, h)
