"""Weights pulled into L2 by a Pallas kernel's spare programs, ahead of the kernel that reads
them.

A cached call's layer is six kernels in a row (`gemma.Layers.cached_layer`), and none of them
keeps HBM busy: at pi0.5 size a layer reads 34.6 MB in about 39 us on an H100, 0.9 TB/s of
3.35. Each kernel is bound by how many bytes its programs keep in flight and by its own ramp
up and tail, and several leave SMs idle: the q/k/v projection runs 80 programs, the decode
attention 85, the output projection 64, on 132 SMs. The same products read 8-31% faster when
their weights are already in L2 (benchmarks/RESULTS.md, "Weights from L2"). So a kernel may
run extra programs that load another product's weights of the same or the next layer and
throw them away: the loads leave the weights in L2 (50 MB on an H100) for the kernel that
reads them next, and the warming programs run on SMs the kernel's own programs leave idle.

A kernel's warming programs are its grid extended along one axis: programs whose index on
that axis is past the kernel's own extent (`WarmSpec.blocks`) warm, the others run the kernel
as before. Program q of the P warming programs loads rows [q S, q S + S) of the layer's slice
seen as [R, 1024] elements (S = R / P rounded up to whole tiles; the stack is reshaped, not
copied) and stores their sum to its slot of a sink output, so that no load is dead code. The
sink's values mean nothing; XLA keeps the kernel for its real outputs.

`LAYER_WARMING` says which kernel warms which product's weights, read when the kernels are
traced (as `decode_gemms.LAYER_TILINGS`).
"""

from __future__ import annotations

import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

Array = jax.Array

COLUMNS = 1024  # elements per row of a slice's [R, COLUMNS] view
TILE_ROWS = 8  # rows per load: 16 KiB of bf16
TILES_PER_STEP = 4  # loads issued together before they are summed: 64 KiB in flight a program

# The kernels of a layer in the order they run, and the products whose weights they read.
KERNELS = ("qkv", "attention", "out", "gate_up", "down")
PRODUCTS = ("qkv", "out", "gate_up", "down")

# kernel -> (product whose weights it warms, warming programs). Empty: no kernel warms.
LAYER_WARMING: dict[str, tuple[str, int]] = {}


def parse_layer_warming(text: str) -> dict[str, tuple[str, int]]:
    """'qkv=gate_up:48,out=down:64' -> {"qkv": ("gate_up", 48), "out": ("down", 64)}."""
    warming = {}
    for item in filter(None, text.split(",")):
        match = re.fullmatch(r"(\w+)=(\w+):(\d+)", item)
        if match is None:
            raise ValueError(f"layer warming {item!r} is not KERNEL=PRODUCT:PROGRAMS (e.g. out=down:64)")
        kernel, product, programs = match.group(1), match.group(2), int(match.group(3))
        if kernel not in KERNELS:
            raise ValueError(f"layer warming: unknown kernel {kernel!r}; known: {', '.join(KERNELS)}")
        if product not in PRODUCTS:
            raise ValueError(f"layer warming: unknown product {product!r}; known: {', '.join(PRODUCTS)}")
        if programs < 1:
            raise ValueError(f"layer warming {item!r}: at least one program")
        warming[kernel] = (product, programs)
    return warming


def layer_offset(kernel: str, product: str) -> int:
    """0 where `product` runs after `kernel` in a layer, 1 where it runs in the next layer."""
    return int(KERNELS.index(product) <= KERNELS.index(kernel))


class Warm(NamedTuple):
    """A kernel's warming: `stack` [L, ...] (a weight stack, read in place), its layer
    `offset` after the kernel's own (clamped to the last layer), by about `programs` programs
    (rounded up to whole steps of the extended axis)."""

    stack: Array
    offset: int
    programs: int


class WarmSpec(NamedTuple):
    """What the extended kernel needs to know (static): the extended `axis`, its own extent
    `blocks` and the `extra` steps added to it, the grid, the kernel's output count (the sink
    not included), the layer offset and the stack's layer count."""

    axis: int
    blocks: int
    extra: int
    grid: tuple[int, ...]
    outputs: int
    offset: int
    layers: int


def rows_view(stack: Array) -> Array:
    """stack [L, ...] as [L, R, COLUMNS] (a reshape of the contiguous stack, no copy)."""
    per_layer = stack[0].size
    if per_layer % COLUMNS:
        raise ValueError(f"warming: a layer's {per_layer} weights are not whole rows of {COLUMNS}")
    return stack.reshape(stack.shape[0], per_layer // COLUMNS, COLUMNS)


def extend(warm: Warm | None, grid: tuple[int, ...], axis: int, outputs: int):
    """(grid, spec, sink shape): `grid` with `axis` extended by the steps that give at least
    warm.programs warming programs; (grid, None, None) without warming."""
    if warm is None:
        return grid, None, None
    others = 1
    for i, size in enumerate(grid):
        others *= 1 if i == axis else size
    extra = -(-warm.programs // others)
    extended = tuple(size + extra if i == axis else size for i, size in enumerate(grid))
    spec = WarmSpec(axis, grid[axis], extra, extended, outputs, warm.offset, warm.stack.shape[0])
    return extended, spec, jax.ShapeDtypeStruct((extra * others,), jnp.float32)


def warming(body, spec: WarmSpec | None, rank: int):
    """The kernel over the (extended) grid of `rank` axes: `body(layer_ref, *refs, ids=...)`
    for the kernel's own programs, ids their program ids (read here: Pallas's interpreter
    cannot read them inside a branch), `warm_share` for the others. Its refs are body's, with
    the rows view of the warmed stack after the last input and the sink after the last
    output."""

    def kernel(layer_ref, *refs):
        ids = tuple(pl.program_id(axis) for axis in range(rank))
        if spec is None:
            body(layer_ref, *refs, ids=ids)
            return
        inputs, outputs, sink_ref = refs[: -spec.outputs - 1], refs[-spec.outputs - 1 : -1], refs[-1]
        *inputs, stack_ref = inputs
        own = ids[spec.axis] < spec.blocks

        @pl.when(own)
        def _own():
            body(layer_ref, *inputs, *outputs, ids=ids)

        @pl.when(jnp.logical_not(own))
        def _warm():
            index = jnp.int32(0)
            for axis, (step, size) in enumerate(zip(ids, spec.grid)):
                if axis == spec.axis:
                    step, size = step - spec.blocks, spec.extra
                index = index * size + step
            layer = jnp.minimum(layer_ref[0] + spec.offset, spec.layers - 1)
            warm_share(stack_ref, layer, index, sink_ref.shape[0], sink_ref)

    return kernel


def warm_share(stack_ref, layer, program, programs: int, sink_ref) -> None:
    """Loads program `program`'s share of stack_ref[layer] ([R, COLUMNS] rows; the last share
    may be short, rows past R are masked) and stores their sum to sink_ref[program]."""
    rows = stack_ref.shape[1]
    tiles = -(-rows // (programs * TILE_ROWS))
    steps = -(-tiles // TILES_PER_STEP)
    first = program * tiles * TILE_ROWS
    end = jnp.minimum(first + tiles * TILE_ROWS, rows)

    def step(s, acc):
        for t in range(TILES_PER_STEP):
            start = first + (s * TILES_PER_STEP + t) * TILE_ROWS
            valid = (start + jnp.arange(TILE_ROWS) < end)[:, None]
            tile = plgpu.load(stack_ref.at[layer, pl.ds(start, TILE_ROWS), :], mask=valid, other=0)
            acc = acc + tile
        return acc

    # Summed in the stack's dtype: the sums are thrown away, and a float32 sum would hold twice
    # the registers that the loads in flight need.
    acc = jax.lax.fori_loop(0, steps, step, jnp.zeros((TILE_ROWS, COLUMNS), stack_ref.dtype))
    sink_ref[pl.ds(program, 1)] = jnp.full((1,), jnp.sum(acc.astype(jnp.float32)), jnp.float32)
