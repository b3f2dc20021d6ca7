"""The matrix products of a cached call's layers with their norms, RoPE and residuals fused in,
as Pallas kernels: the action expert's rolling and Euler steps, M = B * T rows (10 at pi0.5's
batch 1), where every product reads a whole weight matrix to make a few rows.

XLA runs each such product as a split-K GEMM whose float32 partials a separate fusion reduces,
and the norms, RoPE, the GeGLU and the gated residuals as fusions of their own: 11 kernels a
layer with the Pallas decode attention (benchmarks/RESULTS.md, "Kernel launches per call").
With these a layer is 6 (`gemma.Layers.cached_layer`), each reading the stacked weights in
place ([L, ...] and the layer's index, as `decode_attention` reads the cache):

- `norm_matmul`: adaRMS (or RMS) norm of x, then x @ W; with `Rope`, the q/k/v projection with
  RoPE applied to q and k and q scaled by H^-0.5; with geglu, GeGLU of the two halves of
  x @ [W_gate | W_up] (the MLP's first product);
- `matmul_residual`: x + gate * (h @ W) (the attention output projection, the MLP's second
  product).

Each program makes a [16, block_n] tile of the output (two, for the GeGLU's halves and RoPE's
column pairs) over the inner dimension in block_k steps: the whole of it, or with split-K
(`Tiling.splits`) a share, the tile's last program adding the shares' float32 partials in a
fixed order (`_finish`). At M = 10 the kernels are bound by latency and by the SMs they
occupy, not by bandwidth, so split-K pays where a product has few column blocks (the 1,024
columns of the output and down products). The norm is recomputed by every program from x (M
rows, read from L2), its blocks loaded together. Rows past M are masked, never read or written.
Each program may let the next kernel launch as it starts (`grid_dependency`).

Weights may be stored in another dtype than the activations: each tile is cast to x's dtype on
chip, as the einsum path casts its slice. Modulations are one stack per norm [L, M, 3D]
(scale, shift, gate), `Modulation`'s pre_attention / pre_ffw with the leading axes flattened
to rows; a plain RMSNorm is the stack (its scale, 0, 1). Numerics: the norm in float32 as
`gemma.rms_normalize`, its output rounded to x's dtype, products accumulated in float32, RoPE,
the GeGLU and the residual formed in float32 and rounded once (XLA rounds each product's
output first), so results agree with the einsum path to the activation dtype's rounding, not
bit for bit.
"""

from __future__ import annotations

import functools
import math
import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from ravel_jax.models.grid_dependency import release_dependents

Array = jax.Array

ROWS = 16  # output rows per program; Triton's smallest dot tile
COUNTERS = 1024  # split-K tile counters of `split_counters` (pi0.5's products have at most 256 tiles)
# openpi's RMSNorm epsilon and RoPE base, which `gemma` takes from here (this module cannot import
# gemma, which imports it).
RMS_EPS = 1e-6
ROPE_MAX_WAVELENGTH = 10_000


def _block(size: int, limit: int, what: str) -> int:
    """The largest power of two <= limit that divides size, at least 16."""
    block = 1 << (min(size, limit).bit_length() - 1)
    while block >= 16 and size % block:
        block //= 2
    if block < 16:
        raise ValueError(f"{what} {size} has no power-of-two block of at least 16 that divides it")
    return block


def _tile(ref, row0, m: int, start, size: int, *, layer=None, dtype=jnp.float32, volatile=False) -> Array:
    """Rows [row0, row0 + 16) of ref[:, start:start + size] (ref [M, C]; or [L, M, C], of
    `layer`) in `dtype` (None: ref's); rows >= m read as 0; volatile: past L1 (`_Phase`)."""
    valid = (row0 + jnp.arange(ROWS) < m)[:, None]
    index = (pl.ds(row0, ROWS), pl.ds(start, size))
    block = ref.at[index] if layer is None else ref.at[(layer, *index)]
    tile = plgpu.load(block, mask=valid, other=0, volatile=volatile)
    return tile if dtype is None else tile.astype(dtype)


def _store_tile(ref, row0, m: int, start, value: Array) -> None:
    valid = (row0 + jnp.arange(ROWS) < m)[:, None]
    plgpu.store(ref.at[pl.ds(row0, ROWS), pl.ds(start, value.shape[1])], value.astype(ref.dtype), mask=valid)


class Tiling(NamedTuple):
    """How a product's programs are cut: block_n output columns per program (with RoPE, per
    half of a column pair), block_k inner elements per pipelined step, Triton's warps and
    pipeline stages per program, and `splits`, the programs that share one output tile's inner
    dimension (split-K, see `_finish`). block_n and block_k shrink to the largest powers of two
    that divide their dimensions, splits to its greatest common divisor with the inner
    dimension's steps (a small model's products run whole)."""

    block_n: int = 32
    block_k: int = 256
    num_warps: int = 4
    num_stages: int = 3
    splits: int = 1

    def compiler_params(self):
        return plgpu.CompilerParams(num_warps=self.num_warps, num_stages=self.num_stages)

    @classmethod
    def parse(cls, text: str) -> Tiling:
        """'NxK[sS][wW][kP]': N x K blocks, S stages, W warps, P splits (the defaults where left
        out); '16x256k4' is Tiling(16, 256, splits=4)."""
        match = re.fullmatch(r"(\d+)x(\d+)(?:s(\d+))?(?:w(\d+))?(?:k(\d+))?", text)
        if match is None:
            raise ValueError(f"tiling {text!r} is not NxK[sS][wW][kP] (e.g. 32x256, 16x512s4w2, 32x256k4)")
        n, k, stages, warps, splits = match.groups()
        default = cls()
        return cls(
            int(n), int(k), int(warps or default.num_warps), int(stages or default.num_stages),
            int(splits or default.splits),
        )


# Each product's tiling in `gemma.Layers.cached_layer`, by the names of
# benchmarks/bench_decode_gemms.py (whose --layer-tilings, as the other benchmarks', replaces
# entries through `parse_layer_tilings`). The best of five in the step on the H200 (bc48b2e,
# "tiling C", 0.93x the unsplit step): 80, 64, 128 and 128 programs at pi0.5 size.
LAYER_TILINGS = {
    "qkv": Tiling(splits=2), "out": Tiling(splits=2), "gate_up": Tiling(), "down": Tiling(splits=4),
}


# Whether `gemma.Layers.cached_layer` runs the output projection and the MLP as one chained
# kernel (`output_mlp`) instead of three; read when the layers are traced (the benchmarks'
# --chain-output-mlp), off until the step is measured faster with it.
CHAIN_OUTPUT_MLP = False


def parse_layer_tilings(text: str) -> dict[str, Tiling]:
    """'qkv=32x256k4,down=16x256k8' -> {"qkv": Tiling(32, 256, splits=4), "down": ...}."""
    tilings = {}
    for item in filter(None, text.split(",")):
        product, _, tiling = item.partition("=")
        if product not in LAYER_TILINGS:
            raise ValueError(f"layer tilings: unknown product {product!r}; known: {', '.join(LAYER_TILINGS)}")
        tilings[product] = Tiling.parse(tiling)
    return tilings


class Rope(NamedTuple):
    """What `norm_matmul` needs to apply RoPE to q/k/v columns: positions [M] int32 (each
    row's), the head dim H, and the leading heads of the columns that are q (rotated and scaled
    by H^-0.5, as `gemma.Attention`) and k (rotated); the heads after them (v) pass as they are."""

    positions: Array
    head_dim: int
    q_heads: int
    k_heads: int


def _weight_tile(w_ref, layer, inner, columns, transposed: bool) -> Array:
    """The layer's weight tile at rows `inner` and columns `columns` of w_ref [L, K, N], or of
    its transpose [L, N, K] (each tile row then a contiguous run of K), as stored."""
    return w_ref[layer, columns, inner] if transposed else w_ref[layer, inner, columns]


def _dot_weight(a: Array, tile: Array, transposed: bool) -> Array:
    """a [16, block_k] @ a `_weight_tile`, cast to a's dtype on chip."""
    return plgpu.dot(a, tile.astype(a.dtype), trans_b=transposed)


class _Ids(NamedTuple):
    """The tile a program makes: its row block, column block and split-K share (traced
    scalars), of `column_blocks` column blocks a row block."""

    row_block: Array
    column_block: Array
    share: Array
    column_blocks: object


def _program_ids(interpret: bool) -> _Ids:
    """A standalone kernel's tile: grid (row blocks, column blocks, splits)."""
    row_block = release_dependents(pl.program_id(0), interpret=interpret)
    return _Ids(row_block, pl.program_id(1), pl.program_id(2), pl.num_programs(1))


class _Split(NamedTuple):
    """A program's share of a split-K product (static but for the refs): `splits` programs
    per output tile; partial_ref [S, R, C] float32 (R the rows rounded up to 16), counter_ref
    [T] int32 (0 between calls), whose entry counter_offset + t counts tile t's arrivals."""

    splits: int
    interpret: bool
    partial_ref: object = None
    counter_ref: object = None
    counter_offset: int = 0


class _Phase(NamedTuple):
    """How a tile body runs within its kernel. Standalone (the default), it reads its operands
    as loaded. As a phase of a chained kernel (`output_mlp`), its activations are written by
    the phases before in the same kernel: `volatile` loads them past L1 (which is not coherent
    between programs), `ready()` waits for the phase before, and `done()` tells the next phase
    that this tile is stored. Step 0's weight tiles and modulations (which no phase writes)
    are loaded before `ready`, so their latency passes during the wait."""

    volatile: bool = False
    ready: object = None
    done: object = None


STANDALONE = _Phase()


def _steps(split: _Split, ids: _Ids, steps: int):
    """(first step, steps) of this program's share of the inner dimension's `steps`."""
    share = steps // split.splits
    return (ids.share * share if split.splits > 1 else 0), share


def _barrier(interpret: bool) -> None:
    """The program's threads wait for each other (their stores made before its next atomic);
    the interpreter runs programs one after another and has none to run."""
    if not interpret:
        plgpu.debug_barrier()


def _finish(split: _Split, ids: _Ids, acc, starts, epilogue, phase: _Phase) -> None:
    """Hands the tile's sums to `epilogue` (which stores them): this program's `acc` (one
    [16, block_n] per column start in `starts`) when it made the whole inner dimension; with
    split-K, every program stores its partial sums and takes a ticket from the counter of its
    tile, and the last to arrive adds the S partials in the order of their splits (so the sum
    does not depend on which program came last), runs the epilogue and takes the S tickets
    back (the counter is 0 again). Whoever ran the epilogue then calls `phase.done`.

    The partials reach the last program through L2: each program's stores, then a barrier of
    its threads, then its counter increment (an acquire-release atomic at GPU scope); the last
    program reads them with volatile loads, which L1 does not serve (jax 0.11.2's Triton
    lowering rejects both spellings of the .cg cache modifier).
    """
    done = phase.done or (lambda: None)
    if split.splits == 1:
        epilogue(acc)
        done()
        return
    rows = pl.ds(ids.row_block * ROWS, ROWS)
    tile = split.counter_offset + ids.row_block * ids.column_blocks + ids.column_block
    block_n = acc[0].shape[1]
    for a, first in zip(acc, starts):
        split.partial_ref[ids.share, rows, pl.ds(first, block_n)] = a
    _barrier(split.interpret)
    arrived = plgpu.atomic_add(split.counter_ref, (tile,), jnp.ones((), jnp.int32))

    @pl.when(arrived == split.splits - 1)
    def _last():
        def total(first):
            parts = (
                plgpu.load(split.partial_ref.at[jnp.int32(t), rows, pl.ds(first, block_n)], volatile=True)
                for t in range(split.splits)
            )
            return functools.reduce(jnp.add, parts)

        epilogue(tuple(total(first) for first in starts))
        plgpu.atomic_add(split.counter_ref, (tile,), jnp.full((), -split.splits, jnp.int32))
        done()


def _split_refs(split: _Split, refs) -> tuple[_Split, list]:
    """Splits the kernel's trailing refs (..., [counters in], out, [partials, counters out])
    into the split's refs and the rest (..., out)."""
    if split.splits == 1:
        return split, list(refs)
    *rest, _counters_in, out_ref, partial_ref, counter_ref = refs
    return split._replace(partial_ref=partial_ref, counter_ref=counter_ref), [*rest, out_ref]


def _accumulate(step, share: int, starts, block_n: int, first_inputs):
    """fori_loop of `step(s, acc, loaded=None)` over the share's steps from zero sums; with
    `first_inputs` (step 0's operands, loaded early) step 0 runs before the loop on them."""
    zeros = tuple(jnp.zeros((ROWS, block_n), jnp.float32) for _ in starts)
    if first_inputs is None:
        return jax.lax.fori_loop(0, share, step, zeros)
    return jax.lax.fori_loop(1, share, step, step(0, zeros, first_inputs))


def _norm_matmul_tile(
    ids: _Ids, phase: _Phase, layer, x_ref, mod_ref, w_ref, positions_ref, out_ref, split: _Split,
    *, block_n, block_k, epilogue, rope, transposed,
):
    """One tile of `norm_matmul`: rows [16 i, 16 i + 16) by output column block j (ids).

    x_ref [M, D]; mod_ref [L, M, 3D]; w_ref [L, D, C] (transposed: [L, C, D]); with RoPE
    positions_ref [[M] int32], else []; out_ref [M, N].
    Columns made per program, by `epilogue`:
      "plain": [block_n j, block_n j + block_n) of C = N;
      "geglu": block j of the gate half and of the up half of C = 2N, out = gelu(gate) * up;
      "rope": block j of the pairs (c, c + H / 2) within each head's H columns, C = N, each
        pair rotated by its row's position (`gemma.apply_rope`) where the head is q or k.
    """
    j = ids.column_block
    m, width = x_ref.shape
    steps = width // block_k
    first_step, share = _steps(split, ids, steps)
    if epilogue == "plain":
        starts = (j * block_n,)
    elif epilogue == "geglu":
        starts = (j * block_n, out_ref.shape[1] + j * block_n)
    else:
        half = rope.head_dim // 2
        head, within = j // (half // block_n), (j % (half // block_n)) * block_n
        starts = (head * rope.head_dim + within, head * rope.head_dim + within + half)

    row0 = ids.row_block * ROWS

    def inputs(s):  # step s's operands that no phase of a chained kernel writes
        start = (first_step + s) * block_k
        scale = _tile(mod_ref, row0, m, start, block_k, layer=layer)
        shift = _tile(mod_ref, row0, m, width + start, block_k, layer=layer)
        inner = pl.ds(start, block_k)
        return scale, shift, *(_weight_tile(w_ref, layer, inner, pl.ds(first, block_n), transposed) for first in starts)

    first_inputs = None if phase.ready is None else inputs(0)
    if phase.ready is not None:
        phase.ready()
    # The row's squares from all of x's blocks, loaded together (as stored) before any is
    # squared: a loop over them waited on each load in turn, four round trips to L2 at pi0.5.
    blocks = [_tile(x_ref, row0, m, s * block_k, block_k, dtype=None, volatile=phase.volatile) for s in range(steps)]
    squares = functools.reduce(jnp.add, (jnp.sum(jnp.square(x.astype(jnp.float32)), axis=1) for x in blocks))
    inverse_rms = jax.lax.rsqrt(squares / width + RMS_EPS)[:, None]
    if epilogue == "rope":
        valid = row0 + jnp.arange(ROWS) < m
        # Loaded before the products, so that the epilogue does not wait on it.
        positions = plgpu.load(positions_ref[0].at[pl.ds(row0, ROWS)], mask=valid, other=0)

    def step(s, acc, loaded=None):
        scale, shift, *tiles = inputs(s) if loaded is None else loaded
        x = _tile(x_ref, row0, m, (first_step + s) * block_k, block_k, volatile=phase.volatile)
        y = (x * inverse_rms * (1 + scale) + shift).astype(x_ref.dtype)
        return tuple(a + _dot_weight(y, tile, transposed) for a, tile in zip(acc, tiles))

    acc = _accumulate(step, share, starts, block_n, first_inputs)

    def finish(acc):
        if epilogue == "plain":
            _store_tile(out_ref, row0, m, starts[0], acc[0])
        elif epilogue == "geglu":
            _store_tile(out_ref, row0, m, starts[0], jax.nn.gelu(acc[0], approximate=True) * acc[1])
        else:
            exponents = (2.0 / rope.head_dim) * (within + jnp.arange(block_n)).astype(jnp.float32)
            radians = positions.astype(jnp.float32)[:, None] / jnp.power(ROPE_MAX_WAVELENGTH, exponents)[None, :]
            sin, cos = jnp.sin(radians), jnp.cos(radians)

            def store(first, second, scale=1.0):
                _store_tile(out_ref, row0, m, starts[0], first * scale)
                _store_tile(out_ref, row0, m, starts[1], second * scale)

            rotated = (acc[0] * cos - acc[1] * sin, acc[1] * cos + acc[0] * sin)
            pl.when(head < rope.q_heads)(lambda: store(*rotated, rope.head_dim**-0.5))
            pl.when((head >= rope.q_heads) & (head < rope.q_heads + rope.k_heads))(lambda: store(*rotated))
            pl.when(head >= rope.q_heads + rope.k_heads)(lambda: store(*acc))

    _finish(split, ids, acc, starts, finish, phase)


def _norm_matmul_kernel(layer_ref, x_ref, mod_ref, w_ref, *refs, split, **static):
    """A standalone `norm_matmul`: grid (row blocks, column blocks, splits).

    layer_ref [1] int32; x_ref, mod_ref, w_ref as `_norm_matmul_tile`; with RoPE a
    positions_ref [M] int32; out_ref [M, N]; with split-K, `_Split`'s refs around out_ref.
    """
    split, refs = _split_refs(split, refs)
    *positions_ref, out_ref = refs
    ids = _program_ids(split.interpret)
    _norm_matmul_tile(ids, STANDALONE, layer_ref[0], x_ref, mod_ref, w_ref, positions_ref, out_ref, split, **static)


def _matmul_residual_tile(
    ids: _Ids, phase: _Phase, layer, h_ref, w_ref, x_ref, mod_ref, out_ref, split: _Split, *, block_n, block_k,
    transposed,
):
    """One tile of `matmul_residual`: rows [16 i, 16 i + 16) by columns [block_n j, block_n j
    + block_n) (ids).

    h_ref [M, F]; w_ref [L, F, D] (transposed: [L, D, F]); x_ref [M, D]; mod_ref [L, M, 3D]
    (the gate is its last D columns); out_ref [M, D].
    """
    m, inner = h_ref.shape
    width = x_ref.shape[1]
    first_step, share = _steps(split, ids, inner // block_k)
    columns = ids.column_block * block_n

    def inputs(s):  # step s's weight tile (which no phase of a chained kernel writes)
        return _weight_tile(w_ref, layer, pl.ds((first_step + s) * block_k, block_k), pl.ds(columns, block_n), transposed)

    first_inputs = None if phase.ready is None else inputs(0)
    row0 = ids.row_block * ROWS
    # The epilogue's operands, loaded before the products so that it does not wait on them.
    gate = _tile(mod_ref, row0, m, 2 * width + columns, block_n, layer=layer)
    if phase.ready is not None:
        phase.ready()
    residual = _tile(x_ref, row0, m, columns, block_n, volatile=phase.volatile)

    def step(s, acc, loaded=None):
        h = _tile(h_ref, row0, m, (first_step + s) * block_k, block_k, volatile=phase.volatile).astype(x_ref.dtype)
        tile = inputs(s) if loaded is None else loaded
        return (acc[0] + _dot_weight(h, tile, transposed),)

    acc = _accumulate(step, share, (columns,), block_n, first_inputs)

    def finish(acc):
        _store_tile(out_ref, row0, m, columns, residual + gate * acc[0])

    _finish(split, ids, acc, (columns,), finish, phase)


def _matmul_residual_kernel(layer_ref, h_ref, w_ref, x_ref, mod_ref, *refs, split, **static):
    """A standalone `matmul_residual`: grid (row blocks, column blocks, splits).

    layer_ref [1] int32; h_ref, w_ref, x_ref, mod_ref as `_matmul_residual_tile`; out_ref
    [M, D]; with split-K, `_Split`'s refs around out_ref.
    """
    split, (out_ref,) = _split_refs(split, refs)
    ids = _program_ids(split.interpret)
    _matmul_residual_tile(ids, STANDALONE, layer_ref[0], h_ref, w_ref, x_ref, mod_ref, out_ref, split, **static)


def _check(name: str, x: Array, modulation: Array, w: Array, inner: int, width: int, transposed: bool) -> int:
    """Checks the operands' shapes; returns w's column count N."""
    if x.ndim != 2:
        raise ValueError(f"{name}: x must be [M, D], found {x.shape}")
    if w.ndim != 3 or w.shape[2 if transposed else 1] != inner:
        form = f"[L, N, {inner}] (transposed)" if transposed else f"[L, {inner}, N]"
        raise ValueError(f"{name}: weights must be {form}, found {w.shape}")
    expected = (w.shape[0], x.shape[0], 3 * width)
    if modulation.shape != expected:
        raise ValueError(f"{name}: modulation must be [L, M, 3D] = {expected}, found {modulation.shape}")
    return w.shape[1 if transposed else 2]


def _row_blocks(rows: int) -> int:
    return -(-rows // ROWS)


def _layer(layer) -> Array:
    return jnp.reshape(jnp.asarray(layer, jnp.int32), (1,))


def split_counters(size: int = COUNTERS) -> Array:
    """The zeroed tile counters [size] int32 that split-K products take and give back zeroed
    (one array serves a whole cached call's products, one after another)."""
    return jnp.zeros((size,), jnp.int32)


def _launch(kernel, operands, out_shape, grid, tiling: Tiling, steps: int, columns: int, counters, interpret, name):
    """Runs `kernel` over grid (row blocks, column blocks) x tiling.splits. Returns the output,
    or (output, counters) where `counters` is given (a split-K product needs it: `columns` is
    then the partials' width, the kernel's weight columns)."""
    if tiling.splits < 1:
        raise ValueError(f"{name}: splits must be at least 1, got {tiling.splits}")
    splits = math.gcd(tiling.splits, steps)
    kernel = functools.partial(kernel, split=_Split(splits, interpret))
    params = dict(grid=(*grid, splits), compiler_params=tiling.compiler_params(), interpret=interpret, name=name)
    if splits == 1:
        out = pl.pallas_call(kernel, out_shape=out_shape, **params)(*operands)
        return out if counters is None else (out, counters)
    if counters is None:
        raise ValueError(f"{name}: split-K (splits = {splits}) needs counters (decode_gemms.split_counters())")
    tiles = grid[0] * grid[1]
    if counters.ndim != 1 or counters.dtype != jnp.int32 or counters.shape[0] < tiles:
        raise ValueError(
            f"{name}: counters must be int32 [T] with T >= {tiles} output tiles, "
            f"found {counters.dtype} {counters.shape}"
        )
    partials = jax.ShapeDtypeStruct((splits, grid[0] * ROWS, columns), jnp.float32)
    counter_shape = jax.ShapeDtypeStruct(counters.shape, counters.dtype)
    out, _, counters = pl.pallas_call(
        kernel, out_shape=(out_shape, partials, counter_shape), input_output_aliases={len(operands): 2}, **params
    )(*operands, counters)
    return out, counters


def norm_matmul(
    x: Array, modulation: Array, w: Array, layer: Array | int, *, geglu: bool = False,
    rope: Rope | None = None, transposed: bool = False, tiling: Tiling = Tiling(), counters: Array | None = None,
    interpret: bool = False,
) -> Array | tuple[Array, Array]:
    """norm(x) @ w[layer]; or GeGLU, gelu_tanh(norm(x) @ W_gate) * (norm(x) @ W_up); or the
    q/k/v projection with RoPE applied to q and k and q scaled by H^-0.5.

    Args:
      x: [M, D], the rows of a cached call (B * T; the kernels are for few, 16 a program).
      modulation: [L, M, 3D], each row's (scale, shift, gate); norm(x) = rms_normalize(x) *
        (1 + scale) + shift (the gate is `matmul_residual`'s).
      w: [L, D, N], or [L, D, 2N] with geglu ([gate | up], the serving layout's `gate_up`);
        with rope, N = heads x H (the serving layout's `qkv_proj`: q heads, k heads, v heads).
      layer: the layer of `w` and `modulation`, an int or an int32 scalar (traced in a scan).
      geglu, rope: the epilogue (at most one).
      transposed: w is stored [L, N, D] (or [L, 2N, D]), each output column's weights one
        contiguous run.
      tiling: the programs' blocks (block_n divides N, with rope H / 2; block_k divides D),
        warps, pipeline stages and split-K factor.
      counters: `split_counters()` (or what the last product gave back); needed with
        tiling.splits > 1.
      interpret: run in Pallas's interpreter (any backend, slow), for checking on the CPU.

    Returns:
      [M, N] in x's dtype; with counters, ([M, N], the counters, zeroed again).
    """
    rows, width = x.shape[-2:]
    columns = _check("norm_matmul", x, modulation, w, width, width, transposed)
    if geglu and rope is not None:
        raise ValueError("norm_matmul: GeGLU or RoPE, not both")
    if geglu and columns % 2:
        raise ValueError(f"norm_matmul: GeGLU weights need an even column count, found {w.shape}")
    columns = columns // 2 if geglu else columns
    operands = [_layer(layer), x, modulation, w]
    if rope is not None:
        if columns % rope.head_dim or rope.head_dim % 2:
            raise ValueError(f"norm_matmul: {columns} columns are not whole heads of {rope.head_dim}")
        if rope.positions.shape != (rows,):
            raise ValueError(f"norm_matmul: RoPE positions must be [M] = [{rows}], found {rope.positions.shape}")
        block_n = _block(rope.head_dim // 2, tiling.block_n, "norm_matmul: half head dim")
        blocks = columns // (2 * block_n)
        operands.append(rope.positions.astype(jnp.int32))
        rope = rope._replace(positions=None)
    else:
        block_n = _block(columns, tiling.block_n, "norm_matmul: output columns")
        blocks = columns // block_n
    block_k = _block(width, tiling.block_k, "norm_matmul: width")
    epilogue = "geglu" if geglu else "plain" if rope is None else "rope"
    kernel = functools.partial(
        _norm_matmul_kernel, block_n=block_n, block_k=block_k, epilogue=epilogue, rope=rope, transposed=transposed
    )
    out_shape = jax.ShapeDtypeStruct((rows, columns), x.dtype)
    weight_columns = 2 * columns if geglu else columns
    return _launch(
        kernel, operands, out_shape, (_row_blocks(rows), blocks), tiling, width // block_k, weight_columns,
        counters, interpret, f"norm_{epilogue}",
    )


def matmul_residual(
    h: Array, w: Array, x: Array, modulation: Array, layer: Array | int, *, transposed: bool = False,
    tiling: Tiling = Tiling(), counters: Array | None = None, interpret: bool = False,
) -> Array | tuple[Array, Array]:
    """x + gate * (h @ w[layer]), the gate the last third of modulation[layer]'s rows.

    Args:
      h: [M, F]; w: [L, F, D] (transposed: [L, D, F]); x: [M, D] (the residual stream);
      modulation [L, M, 3D].
      layer, transposed, tiling, counters, interpret: as `norm_matmul` (block_k divides F,
        block_n D).

    Returns:
      [M, D] in x's dtype; with counters, ([M, D], the counters, zeroed again).
    """
    rows, width = x.shape
    columns = _check("matmul_residual", x, modulation, w, h.shape[-1], width, transposed)
    if h.shape[0] != rows or columns != width:
        raise ValueError(
            f"matmul_residual: h [M, F], w [L, F, D], x [M, D] disagree: {h.shape}, {w.shape}, {x.shape}"
            + (" (w transposed)" if transposed else "")
        )
    block_n = _block(width, tiling.block_n, "matmul_residual: width")
    block_k = _block(h.shape[1], tiling.block_k, "matmul_residual: inner dimension")
    kernel = functools.partial(_matmul_residual_kernel, block_n=block_n, block_k=block_k, transposed=transposed)
    return _launch(
        kernel, (_layer(layer), h, w, x, modulation), jax.ShapeDtypeStruct((rows, width), x.dtype),
        (_row_blocks(rows), width // block_n), tiling, h.shape[1] // block_k, width, counters, interpret,
        "matmul_residual",
    )


# The chained kernel's counters (`output_mlp`): its programs' ticket, each phase's finished
# tiles, then each split-K phase's tile counters.
_TICKET = 0
_FINISHED = 1
_TILE_COUNTERS = 8


class _Plan(NamedTuple):
    """One phase of a chained kernel: its grid (row blocks, column blocks, splits), its
    first ticket and where its tile counters start."""

    grid: tuple[int, int, int]
    first: int
    counter_offset: int

    @property
    def programs(self) -> int:
        return math.prod(self.grid)

    @property
    def tiles(self) -> int:
        return self.grid[0] * self.grid[1]


def _spin_until(counter_ref, index: int, target: int) -> None:
    """Waits until counter_ref[index] >= target, reading it with acquire-release atomics (each
    a no-op add, which neither the compiler drops nor the loads after it pass)."""
    def unmet(carry):
        return carry[0] < target

    def read(carry):
        _, at, zero = carry
        return plgpu.atomic_add(counter_ref, (at,), zero), at, zero

    # Index and increment ride in the carry: as constants of the body they would break the
    # interpreter's discharge of the loop.
    jax.lax.while_loop(unmet, read, (jnp.int32(0), jnp.int32(index), jnp.zeros((), jnp.int32)))


def _chain(ticket, counter_ref, plans, bodies, partial_refs, interpret: bool) -> None:
    """Runs the phase whose tickets hold `ticket`: phase p's tile body, on the tile its ticket
    names (split fastest, then column block), once every tile of phase p - 1 is stored. The
    program that stores the last phase's last tile zeroes the ticket and the phases' counters
    (every program has taken its ticket by then, and every wait is past)."""
    last = len(plans) - 1

    def finished(p):
        def done():
            _barrier(interpret)
            count = plgpu.atomic_add(counter_ref, (jnp.int32(_FINISHED + p),), jnp.ones((), jnp.int32))
            if p == last:
                @pl.when(count == plans[p].tiles - 1)
                def _reset():  # each counter's final value taken back
                    totals = [(_TICKET, sum(plan.programs for plan in plans))]
                    totals += [(_FINISHED + q, plan.tiles) for q, plan in enumerate(plans)]
                    for index, total in totals:
                        plgpu.atomic_add(counter_ref, (jnp.int32(index),), jnp.full((), -total, jnp.int32))
        return done

    def ready(p):
        return lambda: _spin_until(counter_ref, _FINISHED + p - 1, plans[p - 1].tiles)

    for p, (plan, body, partial_ref) in enumerate(zip(plans, bodies, partial_refs)):
        _, columns, splits = plan.grid

        @pl.when((ticket >= plan.first) & (ticket < plan.first + plan.programs))
        def _phase():
            tile, share = divmod(ticket - plan.first, splits)
            ids = _Ids(tile // columns, tile % columns, share, columns)
            phase = _Phase(volatile=p > 0, ready=ready(p) if p > 0 else None, done=finished(p))
            body(ids, phase, _Split(splits, interpret, partial_ref, counter_ref, plan.counter_offset))


def _output_mlp_kernel(
    layer_ref, encoded_ref, out_w_ref, x_ref, attention_mod_ref, gate_up_ref, linear_ref, ffw_mod_ref,
    _counters_in, attended_ref, hidden_ref, out_ref, *partials_and_counters, plans, statics, interpret,
):
    """The three phases of `output_mlp`, one program a ticket.

    layer_ref [1] int32; encoded_ref [M, NH]; out_w_ref [L, NH, D]; x_ref [M, D];
    attention_mod_ref, ffw_mod_ref [L, M, 3D]; gate_up_ref [L, D, 2F]; linear_ref [L, F, D];
    attended_ref [M, D] (x after attention), hidden_ref [M, F], out_ref [M, D]; then each
    phase's split-K partials [S, R, C] float32 and the counters.
    """
    *partial_refs, counter_ref = partials_and_counters
    layer = layer_ref[0]
    ticket = plgpu.atomic_add(counter_ref, (jnp.int32(_TICKET),), jnp.ones((), jnp.int32))
    ticket = release_dependents(ticket, interpret=interpret)
    output, gate_up, down = statics
    bodies = (
        lambda ids, phase, split: _matmul_residual_tile(
            ids, phase, layer, encoded_ref, out_w_ref, x_ref, attention_mod_ref, attended_ref, split, **output
        ),
        lambda ids, phase, split: _norm_matmul_tile(
            ids, phase, layer, attended_ref, ffw_mod_ref, gate_up_ref, [], hidden_ref, split, **gate_up
        ),
        lambda ids, phase, split: _matmul_residual_tile(
            ids, phase, layer, hidden_ref, linear_ref, attended_ref, ffw_mod_ref, out_ref, split, **down
        ),
    )
    _chain(ticket, counter_ref, plans, bodies, partial_refs, interpret)


def output_mlp(
    encoded: Array, out_w: Array, x: Array, attention_modulation: Array, gate_up: Array, linear: Array,
    ffw_modulation: Array, layer: Array | int, *, counters: Array, tilings: dict[str, Tiling] | None = None,
    interpret: bool = False,
) -> tuple[Array, Array]:
    """The rest of a layer after its attention, as one kernel of three phases:
    `matmul_residual(encoded, out_w, x, attention_modulation)`, then the normed GeGLU of that
    by gate_up (`norm_matmul`), then `matmul_residual` of the hidden rows by linear onto it.

    The kernel's programs take tickets in the order they start; tickets [0, P0) make the output
    projection's tiles, the next P1 the GeGLU's, the last P2 the MLP's second product's. A
    program of a later phase loads its first weight tiles, then waits until every tile of the
    phase before it is stored (which only earlier tickets, all started, make: nothing waits on
    a program that may not run). The phases between kernels are what this saves: their
    launches, and the first weight loads after each wait. The interpreter runs the tickets in
    order, each phase after the one before.

    Args:
      encoded: [M, NH], the attention's rows; out_w: [L, NH, D]; x: [M, D], the residual
        stream; attention_modulation, ffw_modulation: [L, M, 3D] (`norm_matmul`);
        gate_up: [L, D, 2F] ([gate | up]); linear: [L, F, D]; layer: as `norm_matmul`.
      counters: `split_counters()` (or what the last product gave back).
      tilings: the phases' tilings by LAYER_TILINGS' names "out", "gate_up" and "down"
        (default LAYER_TILINGS'); their warps and stages must agree (one kernel).
      interpret: run in Pallas's interpreter.

    Returns:
      ([M, D] the layer's output in x's dtype, the counters, zeroed again).
    """
    tilings = {**LAYER_TILINGS, **(tilings or {})}
    rows, width = x.shape
    heads_width = encoded.shape[-1]
    _check("output_mlp (output)", x, attention_modulation, out_w, heads_width, width, False)
    hidden_width = _check("output_mlp (gate_up)", x, ffw_modulation, gate_up, width, width, False) // 2
    _check("output_mlp (down)", x, ffw_modulation, linear, hidden_width, width, False)
    if encoded.shape[0] != rows or out_w.shape[-1] != width or linear.shape[-1] != width:
        raise ValueError(
            f"output_mlp: encoded [M, NH], out_w [L, NH, D], x [M, D] and linear [L, F, D] disagree: "
            f"{encoded.shape}, {out_w.shape}, {x.shape}, {linear.shape}"
        )
    used = [tilings[name] for name in ("out", "gate_up", "down")]
    if len({(t.num_warps, t.num_stages) for t in used}) > 1:
        raise ValueError(
            f"output_mlp: one kernel runs the three products, so their tilings' warps and stages must "
            f"agree, found {[(t.num_warps, t.num_stages) for t in used]}"
        )
    row_blocks = _row_blocks(rows)
    products = (  # (inner dimension, output columns, weight columns) of each phase
        (heads_width, width, width), (width, hidden_width, 2 * hidden_width), (hidden_width, width, width),
    )
    plans, statics, partials, first, offset = [], [], [], 0, _TILE_COUNTERS
    for (inner, columns, weight_columns), tiling, what in zip(products, used, ("output", "gate_up", "down")):
        block_n = _block(columns, tiling.block_n, f"output_mlp ({what}): output columns")
        block_k = _block(inner, tiling.block_k, f"output_mlp ({what}): inner dimension")
        if tiling.splits < 1:
            raise ValueError(f"output_mlp ({what}): splits must be at least 1, got {tiling.splits}")
        splits = math.gcd(tiling.splits, inner // block_k)
        plan = _Plan((row_blocks, columns // block_n, splits), first, offset)
        plans.append(plan)
        statics.append(dict(block_n=block_n, block_k=block_k, transposed=False))
        partials.append(jax.ShapeDtypeStruct((splits, row_blocks * ROWS, weight_columns), jnp.float32))
        first += plan.programs
        offset += plan.tiles if splits > 1 else 0
    statics[1].update(epilogue="geglu", rope=None)
    if counters.ndim != 1 or counters.dtype != jnp.int32 or counters.shape[0] < offset:
        raise ValueError(
            f"output_mlp: counters must be int32 [T] with T >= {offset}, found {counters.dtype} {counters.shape}"
        )
    kernel = functools.partial(_output_mlp_kernel, plans=tuple(plans), statics=tuple(statics), interpret=interpret)
    operands = (_layer(layer), encoded, out_w, x, attention_modulation, gate_up, linear, ffw_modulation, counters)
    out_shape = (
        jax.ShapeDtypeStruct((rows, width), x.dtype), jax.ShapeDtypeStruct((rows, hidden_width), x.dtype),
        jax.ShapeDtypeStruct((rows, width), x.dtype), *partials, jax.ShapeDtypeStruct(counters.shape, counters.dtype),
    )
    _, _, out, *_, counters = pl.pallas_call(
        kernel, out_shape=out_shape, grid=(first,), input_output_aliases={len(operands) - 1: len(out_shape) - 1},
        compiler_params=used[0].compiler_params(), interpret=interpret, name="output_mlp",
    )(*operands)
    return out, counters
