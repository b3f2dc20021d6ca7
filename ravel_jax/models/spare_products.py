"""A small matrix product made by a Pallas kernel's spare programs, past the kernel's own grid:
the pallas_layers path's adaRMS modulations, each made by a kernel that runs before its norm.

pi0.5's action expert reads 226 MB of adaRMS weights a rolling step at pi0.5 size (a Dense of
the conditioning, 1,024 -> 3 x 1,024, for each of the 36 norms). XLA ran that as two GEMMs ahead
of the layers, 80 us of the step's 0.82 ms of GPU time on an H100, while the layers' own
kernels leave HBM idle most of the time: each is bound by latency, not bandwidth (a layer reads
34.6 MB in about 39 us, 0.9 TB/s of 3.35), and the q/k/v projection runs 80 programs, the
output projection 64, on 132 SMs. A kernel's spare programs loading another 8.4 MB added
0.4 us to the output projection (benchmarks/RESULTS.md, "parts V and W"). So here a layer's
kernels make the modulations their layer and the next one need, on programs past their grid:
the q/k/v projection of layer l makes layer l's pre-ffw modulation, and the output projection
of layer l makes layer l + 1's pre-attention modulation (`gemma.Layers.cached_layer`).

`SpareProduct` is rows [M, C] @ w[layer + offset] + b[layer + offset] -> [M, N] (w [L, C, N]
and b [L, N] stacks read in place, layer the kernel's own weight layer). It is cut into tiles
of 16 rows by BLOCK_N columns, each one program's, over the whole inner dimension in block_k
steps; where layer + offset is past the stack (the last layer's next), the programs store
nothing and the output's values mean nothing. Numerics are those of `gemma.AdaRMSNorm
.modulation` as XLA runs it: the product accumulated in float32 and rounded to the output's
dtype, then the bias (in the output's dtype) added and rounded again; w's tiles are cast to
rows' dtype on chip.

A kernel's grid is extended along one axis (`extend`); programs whose index on it is past the
kernel's own extent make the tiles, in order of their index over the other axes
(`with_spare`). The kernel's body gets its program ids passed in, as Pallas's interpreter
cannot read them inside a branch.
"""

from __future__ import annotations

import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

Array = jax.Array

ROWS = 16  # rows per tile; Triton's smallest dot tile
# Output columns per tile and inner elements per pipelined step, read when the kernels are traced
# (as decode_gemms.LAYER_TILINGS; the benchmarks' --spare-tiles). 64 columns, 128 KB of bf16
# weights a tile at C = 1,024: the rolling step 0.925-0.931 ms against 0.931-0.936 with 32
# columns, 0.993-0.994 with 16, 0.952-0.954 with 128 and 0.945-0.949 with 64 by 512 (H100, one
# lease, benchmarks/RESULTS.md).
BLOCK_N = 64
BLOCK_K = 256


def parse_tiles(text: str) -> tuple[int, int]:
    """'64x256' -> (64, 256): a tile's output columns and inner elements a step, powers of two
    of at least 16."""
    match = re.fullmatch(r"(\d+)x(\d+)", text)
    sizes = None if match is None else (int(match.group(1)), int(match.group(2)))
    if sizes is None or any(size < 16 or size & (size - 1) for size in sizes):
        raise ValueError(f"spare tiles {text!r} are not NxK with N, K powers of two >= 16 (e.g. 64x256)")
    return sizes


class SpareProduct(NamedTuple):
    """rows [M, C] @ w[layer + offset] + b[layer + offset] -> [M, N] in rows' dtype, where
    layer is the kernel's own weight layer; w [L, C, N] and b [L, N] (a stacked Dense)."""

    rows: Array
    w: Array
    b: Array
    offset: int = 0


class SpareSpec(NamedTuple):
    """What the extended kernel needs to know (static): the extended `axis`, its own extent
    `blocks` and the `extra` steps added to it, the grid, the kernel's output count (the
    product's not included), the product's layer offset, stack depth and tile counts."""

    axis: int
    blocks: int
    extra: int
    grid: tuple[int, ...]
    outputs: int
    offset: int
    layers: int
    row_blocks: int
    column_blocks: int
    block_n: int
    block_k: int


def check(spare: SpareProduct) -> None:
    """Raises ValueError naming the operand whose shape disagrees."""
    rows, w, b = spare.rows, spare.w, spare.b
    if rows.ndim != 2 or w.ndim != 3 or w.shape[1] != rows.shape[1]:
        raise ValueError(f"spare product: rows [M, C] and w [L, C, N] disagree: {rows.shape}, {w.shape}")
    if b.shape != (w.shape[0], w.shape[2]):
        raise ValueError(f"spare product: bias must be [L, N] = {(w.shape[0], w.shape[2])}, found {b.shape}")
    if spare.offset not in (0, 1):
        raise ValueError(f"spare product: offset must be 0 or 1, got {spare.offset}")


def extend(spare: SpareProduct | None, grid: tuple[int, ...], axis: int, outputs: int, block):
    """(grid, spec, output shape): `grid` with `axis` extended by the steps that give a program
    to every tile of the product; (grid, None, None) without one. `block(size, limit, what)`
    is the largest power-of-two block <= limit that divides size (`decode_gemms`' rule)."""
    if spare is None:
        return grid, None, None
    check(spare)
    m, c = spare.rows.shape
    n = spare.w.shape[2]
    block_n = block(n, BLOCK_N, "spare product: output columns")
    block_k = block(c, BLOCK_K, "spare product: inner dimension")
    row_blocks, column_blocks = -(-m // ROWS), n // block_n
    others = 1
    for i, size in enumerate(grid):
        others *= 1 if i == axis else size
    extra = -(-(row_blocks * column_blocks) // others)
    extended = tuple(size + extra if i == axis else size for i, size in enumerate(grid))
    spec = SpareSpec(
        axis, grid[axis], extra, extended, outputs, spare.offset, spare.w.shape[0], row_blocks, column_blocks,
        block_n, block_k,
    )
    return extended, spec, jax.ShapeDtypeStruct((m, n), spare.rows.dtype)


def operands(spare: SpareProduct | None) -> list[Array]:
    """The product's operands as the extended kernel takes them, after the kernel's inputs."""
    return [] if spare is None else [spare.rows, spare.w, spare.b]


def with_spare(body, spec: SpareSpec | None, rank: int):
    """The kernel over the (extended) grid of `rank` axes: `body(layer_ref, *refs, ids=...)`
    for the kernel's own programs, the product's tiles for the others. Its refs are body's,
    with the product's three operands after the last input and its output after the last."""

    def kernel(layer_ref, *refs):
        ids = tuple(pl.program_id(axis) for axis in range(rank))
        if spec is None:
            body(layer_ref, *refs, ids=ids)
            return
        inputs, outputs, product_ref = refs[: -spec.outputs - 1], refs[-spec.outputs - 1 : -1], refs[-1]
        *inputs, rows_ref, w_ref, b_ref = inputs
        own = ids[spec.axis] < spec.blocks

        @pl.when(own)
        def _own():
            body(layer_ref, *inputs, *outputs, ids=ids)

        @pl.when(jnp.logical_not(own))
        def _spare():
            index = jnp.int32(0)
            for axis, (step, size) in enumerate(zip(ids, spec.grid)):
                if axis == spec.axis:
                    step, size = step - spec.blocks, spec.extra
                index = index * size + step
            layer = layer_ref[0] + spec.offset

            @pl.when((index < spec.row_blocks * spec.column_blocks) & (layer < spec.layers))
            def _tile():
                _product_tile(rows_ref, w_ref, b_ref, product_ref, layer, index, spec)

    return kernel


def _product_tile(rows_ref, w_ref, b_ref, out_ref, layer, index, spec: SpareSpec) -> None:
    """Tile `index` (row block index // column blocks, column block the rest) of
    rows @ w[layer] + b[layer] into out_ref [M, N]."""
    m, inner = rows_ref.shape
    row0 = (index // spec.column_blocks) * ROWS
    columns = pl.ds((index % spec.column_blocks) * spec.block_n, spec.block_n)
    valid = (row0 + jnp.arange(ROWS) < m)[:, None]

    def step(s, acc):
        start = s * spec.block_k
        a = plgpu.load(rows_ref.at[pl.ds(row0, ROWS), pl.ds(start, spec.block_k)], mask=valid, other=0)
        w = w_ref[layer, pl.ds(start, spec.block_k), columns].astype(a.dtype)
        return acc + plgpu.dot(a, w)

    acc = jax.lax.fori_loop(0, inner // spec.block_k, step, jnp.zeros((ROWS, spec.block_n), jnp.float32))
    bias = b_ref[layer, columns].astype(out_ref.dtype).astype(jnp.float32)
    out = acc.astype(out_ref.dtype).astype(jnp.float32) + bias[None, :]
    plgpu.store(out_ref.at[pl.ds(row0, ROWS), columns], out.astype(out_ref.dtype), mask=valid)
