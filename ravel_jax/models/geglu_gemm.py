"""The prefill's gate/up product and GeGLU as one Mosaic GPU kernel (Hopper): gelu_tanh(x Wg) *
(x Wu), with the activation made from the accumulators before anything is written.

XLA runs a prefill layer's MLP input as a cuBLAS GEMM writing the gate and up halves [T, 2F]
(63 MB a layer at pi0.5 size) and a GeGLU kernel reading them back (0.52 ms a prefill on an
H100, benchmarks/RESULTS.md). Here each output tile's gate and up columns are one warpgroup
accumulator: the weight comes with its gate and up columns interleaved in blocks of `block`
(`interleave_gate_up`), so that columns [2 j b, 2 j b + 2b) of the interleaved product are gate
block j and then up block j, and the kernel writes only the [T, F] activations.

Kernel: `programs` persistent programs (CTAs), each looping over output tiles of
`warpgroups` x 128 rows by `block` columns, the row tiles of one column block in turn (so that
programs running together read each weight block from HBM once). In each program a memory
warpgroup streams x and weight tiles into shared memory through TMA, `stages` steps ahead, and
the compute warpgroups (128 rows each) run warpgroup MMAs into float32 accumulators [128, 2b].
Programs run in clusters of `cluster` (Hopper's thread-block clusters) whose tiles share rows
and take neighbouring column blocks: each x tile is read from L2 once for the cluster and
multicast into every program's shared memory (a 256 x 128 tile of 64-deep steps reads 48 KB a
step from L2 alone, 32 KB in a cluster of 2). Clusters of 2 measured no faster on an H100
(1.01x-1.03x the kernel's time): at 190 us a layer the programs read about 7.9 TB/s from L2,
and L2 gives that (benchmarks/RESULTS.md), so the default has none.
The epilogue rounds gate and up to x's dtype (what the GEMM would have written), applies GeGLU
in float32, and stores the tile through shared memory with TMA while the next tile starts.

Rows: the last row tile, where T is not a multiple of the program's rows, starts early (at
T - rows) and writes the rows it shares with the tile before with the same values, so that no
copy pads x or slices the output (a prefill shorter than one tile is padded with zero rows).
Numerics: the products accumulate in float32 as cuBLAS's do, rounded once to the weight dtype
before the activation: the result matches XLA's GEMM and GeGLU to the products' summation order
and the activation's rounding (at most one bf16 unit on an H100).
"""

from __future__ import annotations

import functools
import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

Array = jax.Array

WARPGROUP_ROWS = 128  # rows of one compute warpgroup's accumulator
GELU_C = 0.7978845608028654  # sqrt(2 / pi)


class Tiling(NamedTuple):
    """`block` output columns per program (its accumulators hold 2 * block: gate, then up),
    `depth` of x's columns per pipeline step, `stages` steps in flight, `warpgroups`
    compute warpgroups of 128 rows each per program, `cluster` programs per thread-block
    cluster sharing their x tiles (1: none shared), and `delay`: warpgroup MMAs a compute
    warpgroup leaves in flight as it issues the next step's (0: it waits for each step's
    before the next; 1: the step before's, whose shared-memory slot is released a step late)."""

    block: int = 64
    depth: int = 64
    stages: int = 4
    warpgroups: int = 2
    # 0: one program per output tile; else that many, each looping over tiles (persistent):
    # 132, an H100 SXM's or H200's SMs, was 0.85x cuBLAS and GeGLU on an H100, where one
    # program per tile was 1.12x (benchmarks/RESULTS.md). `tiling_for` sets the device's count.
    programs: int = 132
    cluster: int = 1
    delay: int = 0

    @classmethod
    def parse(cls, text: str) -> Tiling:
        """'BxDxS[wW][cC][dN][pP]': block B, depth D, S stages, W compute warpgroups (2), clusters
        of C (1), N MMAs left in flight (0) and P programs (Tiling()'s 132 where left out; 0: one
        per tile); '64x64x4c2' is Tiling(64, 64, 4, cluster=2), '64x64x4d1' Tiling(..., delay=1)."""
        match = re.fullmatch(r"(\d+)x(\d+)x(\d+)(?:w(\d+))?(?:c(\d+))?(?:d(\d+))?(?:p(\d+))?", text)
        if match is None:
            raise ValueError(
                f"GeGLU kernel tiling {text!r} is not BxDxS[wW][cC][dN][pP] (e.g. 64x64x4, 64x64x4c2, 64x64x4d1)"
            )
        block, depth, stages, warpgroups, cluster, delay, programs = match.groups()
        default = cls()
        return cls(
            int(block), int(depth), int(stages), int(warpgroups or default.warpgroups),
            default.programs if programs is None else int(programs), int(cluster or default.cluster),
            int(delay or default.delay),
        )


# The tiling `tiling_for` gives a device, less its program count (the benchmarks' --geglu-tiling
# sets another before they build their policies).
TILING = Tiling()


def tiling_for(device, tiling: Tiling | None = None) -> Tiling:
    """`tiling` (TILING where None) with one persistent program per SM of `device` (`core_count`: 132 on an H100
    SXM or H200, 114 on an H100 PCIe, 78 on an H20). With more programs than SMs the extra ones
    would start only as others finish and then run their share of tiles alone, about twice the
    kernel's time. A device that reports no SM count (the CPU, where the kernel runs only
    interpreted), or a tiling of one program per tile, keeps the tiling's. The count is rounded
    down to whole clusters of the tiling's `cluster`."""
    tiling = TILING if tiling is None else tiling
    count = getattr(device, "core_count", None)
    if not count or not tiling.programs:
        return tiling
    return tiling._replace(programs=count - count % tiling.cluster)


def interleave_gate_up(gate_up: Array, block: int) -> Array:
    """[..., D, 2F] with columns gate then up -> [..., D, 2F] with gate block j and up block j
    side by side: columns [2 j b, 2 j b + b) are gate [j b, j b + b), the next b are up's."""
    *lead, d, width = gate_up.shape
    f = width // 2
    if width % 2 or f % block:
        raise ValueError(f"interleave_gate_up: 2F = {width} columns, F not a multiple of {block}")
    halves = gate_up.reshape(*lead, d, 2, f // block, block)
    return jnp.swapaxes(halves, -3, -2).reshape(*lead, d, width)


TILE_ROWS = 8  # rows of `swizzled`'s shared-memory tiles: a TMA copy into them starts at a multiple


def padding(count: int, block: int) -> int:
    """Rows to add to `count` rows (or keys) that a kernel reads in blocks of `block` through
    TMA into `swizzled` tiles: up to one block where there are fewer, else up to a multiple of
    TILE_ROWS (a last block starts at count - block, and a copy at a multiple of TILE_ROWS)."""
    return max(block, -(-count // TILE_ROWS) * TILE_ROWS) - count


def swizzled(columns: int, dtype) -> tuple:
    """Shared-memory transforms of a tile `columns` wide: TILE_ROWS-row tiles, the widest
    swizzle (the Mosaic GPU kernels' TMA and warpgroup MMA operands, here and in
    `prefix_attention`)."""
    swizzle = plgpu.find_swizzle(columns * jnp.dtype(dtype).itemsize * 8)
    return (
        plgpu.TilingTransform((TILE_ROWS, swizzle // jnp.dtype(dtype).itemsize)),
        plgpu.SwizzleTransform(swizzle),
    )


def _kernel(layer_gmem, x_gmem, stack_gmem, out_gmem, out_smem, *, tiling: Tiling):
    """layer_gmem [1] int32; x_gmem [M, D]; stack_gmem [L, D, 2F], interleaved; out_gmem
    [M, F]; out_smem [wg, 128, block]."""
    w_gmem = stack_gmem.at[layer_gmem[0]]
    block, depth, cluster = tiling.block, tiling.depth, tiling.cluster
    rows = tiling.warpgroups * WARPGROUP_ROWS
    steps = x_gmem.shape[1] // depth
    transforms = swizzled(depth, x_gmem.dtype)

    def pipeline(step, compute):
        return plgpu.emit_pipeline_warp_specialized(
            step,
            grid=(steps,),
            memory_registers=40,
            in_specs=[
                plgpu.BlockSpec(
                    (rows, depth), lambda k: (0, k), transforms=transforms, memory_space=plgpu.SMEM,
                    collective_axes=("cluster",) if cluster > 1 else (), delay_release=tiling.delay,
                ),
                plgpu.BlockSpec(
                    (depth, 2 * block), lambda k: (k, 0), transforms=transforms, memory_space=plgpu.SMEM,
                    delay_release=tiling.delay,
                ),
            ],
            wg_axis="wg",
            num_compute_wgs=tiling.warpgroups,
            max_concurrent_steps=tiling.stages,
            compute_context=compute,
        )

    def tile(m, n, allocations=None):
        """Output rows [m R, m R + R) and columns [n b, n b + b); a last row tile that would
        run past M starts at M - R instead, and writes the rows it shares with the tile before
        with the same values."""
        first = jnp.minimum(m * rows, x_gmem.shape[0] - rows)

        def compute(run_pipeline):
            wg = lax.axis_index("wg")

            @functools.partial(pl.run_scoped, acc=plgpu.ACC((WARPGROUP_ROWS, 2 * block), jnp.float32))
            def _(acc):
                run_pipeline(acc)
                plgpu.wgmma_wait(0)  # the MMAs `tiling.delay` left in flight
                both = acc[...].astype(x_gmem.dtype).astype(jnp.float32)
                gate, up = both[:, :block], both[:, block:]
                gelu = 0.5 * gate * (1.0 + jnp.tanh(GELU_C * (gate + 0.044715 * gate * gate * gate)))
                # The last tile's store must have read out_smem before it is written again.
                plgpu.wait_smem_to_gmem(0, wait_read_only=True)
                out_smem[wg] = (gelu * up).astype(out_gmem.dtype)
                plgpu.commit_smem()
                plgpu.copy_smem_to_gmem(
                    out_smem.at[wg],
                    out_gmem.at[pl.ds(first + wg * WARPGROUP_ROWS, WARPGROUP_ROWS), pl.ds(n * block, block)],
                )

        def step(_, x_smem, w_smem, acc):
            wg = lax.axis_index("wg")
            plgpu.wgmma(acc, x_smem.at[pl.ds(wg * WARPGROUP_ROWS, WARPGROUP_ROWS)], w_smem)
            plgpu.wgmma_wait(tiling.delay)
            return acc

        pipeline(step, compute)(
            x_gmem.at[pl.ds(first, rows), :],
            w_gmem.at[:, pl.ds(n * 2 * block, 2 * block)],
            allocations=allocations,
        )

    # A cluster's programs take the same rows and neighbouring column blocks.
    def column_block(n_of_cluster):
        return n_of_cluster * cluster + lax.axis_index("cluster")

    if not tiling.programs:
        tile(lax.axis_index("m"), column_block(lax.axis_index("n")))
    else:
        ignore = lambda *_, **__: None  # noqa: E731
        # The pipeline's buffers, allocated once for all of a program's tiles.
        @functools.partial(
            pl.run_scoped,
            allocations=pipeline(ignore, ignore).get_allocations(x_gmem, stack_gmem.at[0]),
            collective_axes="wg",
        )
        def _(allocations):
            # Consecutive tiles share weight columns (rows vary fastest): programs working at
            # the same time read each weight block from HBM once for all row tiles.
            @plgpu.nd_loop(
                (out_gmem.shape[1] // (block * cluster), pl.cdiv(x_gmem.shape[0], rows)), collective_axes="sm"
            )
            def _(info):
                n, m = info.index
                tile(m, column_block(n), allocations)

    plgpu.wait_smem_to_gmem(0, wait_read_only=True)


def geglu_gemm(x: Array, stack: Array, layer: Array | int, *, tiling: Tiling = Tiling()) -> Array:
    """gelu_tanh(x Wg) * (x Wu) for rows x [M, D] and layer `layer` of the interleaved stack
    [L, D, 2F] (`interleave_gate_up` with tiling.block), read in place (a layer's slice would
    be copied out for the kernel) -> [M, F] in the stack's dtype. Needs a Hopper GPU (its
    warpgroup MMA: H100, H200), or
    Pallas's GPU interpret mode (`plgpu.force_gpu_interpret_mode`), which runs it on the CPU."""
    m, d = x.shape
    depth, width = stack.shape[0], stack.shape[-1]
    if stack.shape != (depth, d, width) or width % (2 * tiling.block):
        raise ValueError(
            f"geglu_gemm: the stack must be [L, {d}, 2F] with F a multiple of {tiling.block}; "
            f"found {stack.shape}"
        )
    if d % tiling.depth:
        raise ValueError(f"geglu_gemm: D = {d} is not a multiple of the tiling's depth {tiling.depth}")
    cluster = tiling.cluster
    if not 0 <= tiling.delay < tiling.stages:
        raise ValueError(f"geglu_gemm: delay {tiling.delay} must be at least 0 and under the {tiling.stages} stages")
    if cluster < 1 or (width // 2) % (tiling.block * cluster) or (tiling.programs % cluster):
        raise ValueError(
            f"geglu_gemm: clusters of {cluster} need F = {width // 2} a multiple of {cluster} blocks of "
            f"{tiling.block} and {tiling.programs} programs a multiple of {cluster}"
        )
    tile_rows = tiling.warpgroups * WARPGROUP_ROWS
    # Zero rows (`padding`), whose activations (zeros) are dropped.
    rows = jnp.pad(x.astype(stack.dtype), ((0, padding(m, tile_rows)), (0, 0)))
    f = width // 2
    out = plgpu.kernel(
        functools.partial(_kernel, tiling=tiling),
        out_type=jax.ShapeDtypeStruct((rows.shape[0], f), stack.dtype),
        scratch_types=[
            plgpu.SMEM(
                (tiling.warpgroups, WARPGROUP_ROWS, tiling.block), stack.dtype,
                transforms=swizzled(tiling.block, stack.dtype),
            )
        ],
        grid=(
            (tiling.programs // cluster,) if tiling.programs
            else (pl.cdiv(rows.shape[0], tile_rows), f // (tiling.block * cluster))
        ),
        grid_names=("sm",) if tiling.programs else ("m", "n"),
        cluster=(cluster,),
        cluster_names=("cluster",),
        num_threads=tiling.warpgroups + 1,
        thread_name="wg",
        compiler_params=plgpu.CompilerParams(lowering_semantics=plgpu.LoweringSemantics.Warpgroup),
    )(jnp.reshape(jnp.asarray(layer, jnp.int32), (1,)), rows, stack)
    return out[:m]


def split_interleaved(product: Array, block: int) -> tuple[Array, Array]:
    """(gate, up) [..., F] of a product [..., 2F] with an interleaved weight's columns."""
    *lead, width = product.shape
    blocks = product.reshape(*lead, width // (2 * block), 2, block)
    return blocks[..., 0, :].reshape(*lead, -1), blocks[..., 1, :].reshape(*lead, -1)
