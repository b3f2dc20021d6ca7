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
Each program may let the next kernel launch as it starts (`grid_dependency`). Either kernel may
also make a small product of its own on programs past its grid (`spare_products`): the adaRMS
modulations that the layer's later norms and the next layer's first norm need.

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

from ravel_jax.models import spare_products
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


def _tile(ref, row0, m: int, start, size: int, *, layer=None, dtype=jnp.float32) -> Array:
    """Rows [row0, row0 + 16) of ref[:, start:start + size] (ref [M, C]; or [L, M, C], of
    `layer`) in `dtype` (None: ref's); rows >= m read as 0."""
    valid = (row0 + jnp.arange(ROWS) < m)[:, None]
    index = (pl.ds(row0, ROWS), pl.ds(start, size))
    block = ref.at[index] if layer is None else ref.at[(layer, *index)]
    tile = plgpu.load(block, mask=valid, other=0)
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


def _weight_product(a: Array, w_ref, layer, inner, columns, transposed: bool) -> Array:
    """a [16, block_k] @ the layer's weight tile at rows `inner` and columns `columns`, of
    w_ref [L, K, N], or of its transpose [L, N, K] (each tile row then a contiguous run of K)."""
    if transposed:
        return plgpu.dot(a, w_ref[layer, columns, inner].astype(a.dtype), trans_b=True)
    return plgpu.dot(a, w_ref[layer, inner, columns].astype(a.dtype))


class _Split(NamedTuple):
    """A program's share of a split-K product (static but for the refs): `splits` programs
    per output tile, program id 2 this one's; `column_blocks` the output's (program id 1 runs
    past them in spare programs, `spare_products`); partial_ref [S, R, C] float32 (R the rows
    rounded up to 16), counter_ref [T] int32 (one per output tile, 0 between calls)."""

    splits: int
    interpret: bool
    column_blocks: int = 1
    partial_ref: object = None
    counter_ref: object = None


def _steps(split: _Split, steps: int, ids):
    """(first step, steps) of the share of the inner dimension's `steps` of the program of
    program ids `ids`."""
    share = steps // split.splits
    return (ids[2] * share if split.splits > 1 else 0), share


def _finish(split: _Split, acc, starts, epilogue, ids) -> None:
    """Hands the tile's sums to `epilogue` (which stores them): this program's `acc` (one
    [16, block_n] per column start in `starts`) when it made the whole inner dimension; with
    split-K, every program stores its partial sums and takes a ticket from the counter of its
    tile (row block program_id(0), column block program_id(1)), and the last to arrive adds
    the S partials in the order of their splits (so the sum does not depend on which program
    came last), runs the epilogue and takes the S tickets back (the counter is 0 again).

    The partials reach the last program through L2: each program's stores, then a barrier of
    its threads, then its counter increment (an acquire-release atomic at GPU scope); the last
    program reads them with volatile loads, which L1 does not serve (jax 0.11.2's Triton
    lowering rejects both spellings of the .cg cache modifier). The interpreter runs programs
    one after another and has no barrier to run.
    """
    if split.splits == 1:
        epilogue(acc)
        return
    rows = pl.ds(ids[0] * ROWS, ROWS)
    tile = ids[0] * split.column_blocks + ids[1]
    block_n = acc[0].shape[1]
    for a, first in zip(acc, starts):
        split.partial_ref[ids[2], rows, pl.ds(first, block_n)] = a
    if not split.interpret:
        plgpu.debug_barrier()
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


def _split_refs(split: _Split, refs) -> tuple[_Split, list]:
    """Splits the kernel's trailing refs (..., [counters in], out, [partials, counters out])
    into the split's refs and the rest (..., out)."""
    if split.splits == 1:
        return split, list(refs)
    *rest, _counters_in, out_ref, partial_ref, counter_ref = refs
    return split._replace(partial_ref=partial_ref, counter_ref=counter_ref), [*rest, out_ref]


def _mod_layer(mod_ref, layer):
    """The layer to read mod_ref at: `layer` for a stack [L, M, 3D], None for one layer's rows."""
    return layer if mod_ref.ndim == 3 else None


def _norm_matmul_kernel(
    layer_ref, x_ref, mod_ref, w_ref, *refs, block_n, block_k, epilogue, rope, transposed, split, ids
):
    """One program: rows [16 i, 16 i + 16) by output column block j.

    layer_ref [1] int32; x_ref [M, D]; mod_ref [L, M, 3D] (or [M, 3D], the layer's); w_ref [L, D, C] (transposed:
    [L, C, D]); with RoPE a positions_ref [M] int32; out_ref [M, N]; with split-K, `_Split`'s
    refs around out_ref.
    Columns made per program, by `epilogue`:
      "plain": [block_n j, block_n j + block_n) of C = N;
      "geglu": block j of the gate half and of the up half of C = 2N, out = gelu(gate) * up;
      "rope": block j of the pairs (c, c + H / 2) within each head's H columns, C = N, each
        pair rotated by its row's position (`gemma.apply_rope`) where the head is q or k.
    """
    split, refs = _split_refs(split, refs)
    *positions_ref, out_ref = refs
    row0, j = release_dependents(ids[0], interpret=split.interpret) * ROWS, ids[1]
    layer = layer_ref[0]
    mod_layer = _mod_layer(mod_ref, layer)
    m, width = x_ref.shape
    steps = width // block_k
    first_step, share = _steps(split, steps, ids)
    # The row's squares from all of x's blocks, loaded together (as stored) before any is
    # squared: a loop over them waited on each load in turn, four round trips to L2 at pi0.5.
    blocks = [_tile(x_ref, row0, m, s * block_k, block_k, dtype=None) for s in range(steps)]
    squares = functools.reduce(jnp.add, (jnp.sum(jnp.square(x.astype(jnp.float32)), axis=1) for x in blocks))
    inverse_rms = jax.lax.rsqrt(squares / width + RMS_EPS)[:, None]
    if epilogue == "plain":
        starts = (j * block_n,)
    elif epilogue == "geglu":
        starts = (j * block_n, out_ref.shape[1] + j * block_n)
    else:
        half = rope.head_dim // 2
        head, within = j // (half // block_n), (j % (half // block_n)) * block_n
        starts = (head * rope.head_dim + within, head * rope.head_dim + within + half)
        valid = row0 + jnp.arange(ROWS) < m
        # Loaded before the products, so that the epilogue does not wait on it.
        positions = plgpu.load(positions_ref[0].at[pl.ds(row0, ROWS)], mask=valid, other=0)

    def step(s, acc):
        start = (first_step + s) * block_k
        scale = _tile(mod_ref, row0, m, start, block_k, layer=mod_layer)
        shift = _tile(mod_ref, row0, m, width + start, block_k, layer=mod_layer)
        y = (_tile(x_ref, row0, m, start, block_k) * inverse_rms * (1 + scale) + shift).astype(x_ref.dtype)
        inner = pl.ds(start, block_k)
        return tuple(
            a + _weight_product(y, w_ref, layer, inner, pl.ds(first, block_n), transposed)
            for a, first in zip(acc, starts)
        )

    zeros = tuple(jnp.zeros((ROWS, block_n), jnp.float32) for _ in starts)
    acc = jax.lax.fori_loop(0, share, step, zeros)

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

    _finish(split, acc, starts, finish, ids)


def _matmul_residual_kernel(
    layer_ref, h_ref, w_ref, x_ref, mod_ref, *refs, block_n, block_k, transposed, split, ids
):
    """One program: rows [16 i, 16 i + 16) by columns [block_n j, block_n j + block_n).

    layer_ref [1] int32; h_ref [M, F]; w_ref [L, F, D] (transposed: [L, D, F]); x_ref [M, D];
    mod_ref [L, M, 3D] or [M, 3D] (the gate is its last D columns); out_ref [M, D]; with
    split-K, `_Split`'s refs around out_ref.
    """
    split, (out_ref,) = _split_refs(split, refs)
    row0, j = release_dependents(ids[0], interpret=split.interpret) * ROWS, ids[1]
    layer = layer_ref[0]
    m, inner = h_ref.shape
    width = x_ref.shape[1]
    first_step, share = _steps(split, inner // block_k, ids)

    columns = j * block_n
    # The epilogue's operands, loaded before the products so that it does not wait on them.
    gate = _tile(mod_ref, row0, m, 2 * width + columns, block_n, layer=_mod_layer(mod_ref, layer))
    residual = _tile(x_ref, row0, m, columns, block_n)

    def step(s, acc):
        start = (first_step + s) * block_k
        h = _tile(h_ref, row0, m, start, block_k).astype(x_ref.dtype)
        return acc + _weight_product(h, w_ref, layer, pl.ds(start, block_k), pl.ds(columns, block_n), transposed)

    acc = jax.lax.fori_loop(0, share, step, jnp.zeros((ROWS, block_n), jnp.float32))

    def finish(acc):
        _store_tile(out_ref, row0, m, columns, residual + gate * acc[0])

    _finish(split, (acc,), (columns,), finish, ids)


def _check(name: str, x: Array, modulation: Array, w: Array, inner: int, width: int, transposed: bool) -> int:
    """Checks the operands' shapes; returns w's column count N."""
    if x.ndim != 2:
        raise ValueError(f"{name}: x must be [M, D], found {x.shape}")
    if w.ndim != 3 or w.shape[2 if transposed else 1] != inner:
        form = f"[L, N, {inner}] (transposed)" if transposed else f"[L, {inner}, N]"
        raise ValueError(f"{name}: weights must be {form}, found {w.shape}")
    expected = (w.shape[0], x.shape[0], 3 * width)
    if modulation.shape not in (expected, expected[1:]):
        raise ValueError(
            f"{name}: modulation must be [L, M, 3D] = {expected} or one layer's [M, 3D], found {modulation.shape}"
        )
    return w.shape[1 if transposed else 2]


def _row_blocks(rows: int) -> int:
    return -(-rows // ROWS)


def _layer(layer) -> Array:
    return jnp.reshape(jnp.asarray(layer, jnp.int32), (1,))


def split_counters(size: int = COUNTERS) -> Array:
    """The zeroed tile counters [size] int32 that split-K products take and give back zeroed
    (one array serves a whole cached call's products, one after another)."""
    return jnp.zeros((size,), jnp.int32)


def _launch(
    kernel, operands, out_shape, grid, tiling: Tiling, steps: int, columns: int, counters, interpret, name, spare
):
    """Runs `kernel` over grid (row blocks, column blocks) x tiling.splits, with `spare`'s
    programs past the column blocks (`spare_products`). Returns the output, or (output,
    counters) where `counters` is given (a split-K product needs it: `columns` is then the
    partials' width, the kernel's weight columns), with spare's product last where given."""
    if tiling.splits < 1:
        raise ValueError(f"{name}: splits must be at least 1, got {tiling.splits}")
    splits = math.gcd(tiling.splits, steps)
    kernel = functools.partial(kernel, split=_Split(splits, interpret, grid[1]))
    outputs = [out_shape]
    if splits > 1:
        if counters is None:
            raise ValueError(f"{name}: split-K (splits = {splits}) needs counters (decode_gemms.split_counters())")
        tiles = grid[0] * grid[1]
        if counters.ndim != 1 or counters.dtype != jnp.int32 or counters.shape[0] < tiles:
            raise ValueError(
                f"{name}: counters must be int32 [T] with T >= {tiles} output tiles, "
                f"found {counters.dtype} {counters.shape}"
            )
        outputs += [
            jax.ShapeDtypeStruct((splits, grid[0] * ROWS, columns), jnp.float32),
            jax.ShapeDtypeStruct(counters.shape, counters.dtype),
        ]
        operands = [*operands, counters]
    aliases = {len(operands) - 1: 2} if splits > 1 else {}
    grid, spec, product = spare_products.extend(spare, (*grid, splits), 1, len(outputs), _block)
    if spare is not None:
        operands, outputs = [*operands, *spare_products.operands(spare)], [*outputs, product]
    results = pl.pallas_call(
        spare_products.with_spare(kernel, spec, len(grid)), out_shape=tuple(outputs), input_output_aliases=aliases,
        grid=grid, compiler_params=tiling.compiler_params(), interpret=interpret, name=name,
    )(*operands)
    returned = [results[0]]
    if splits > 1:
        returned.append(results[2])
    elif counters is not None:
        returned.append(counters)
    if spare is not None:
        returned.append(results[-1])
    return returned[0] if len(returned) == 1 else tuple(returned)


def norm_matmul(
    x: Array, modulation: Array, w: Array, layer: Array | int, *, geglu: bool = False,
    rope: Rope | None = None, transposed: bool = False, tiling: Tiling = Tiling(), counters: Array | None = None,
    interpret: bool = False, spare: spare_products.SpareProduct | None = None,
) -> Array | tuple[Array, ...]:
    """norm(x) @ w[layer]; or GeGLU, gelu_tanh(norm(x) @ W_gate) * (norm(x) @ W_up); or the
    q/k/v projection with RoPE applied to q and k and q scaled by H^-0.5.

    Args:
      x: [M, D], the rows of a cached call (B * T; the kernels are for few, 16 a program).
      modulation: [L, M, 3D], each row's (scale, shift, gate), or one layer's [M, 3D];
        norm(x) = rms_normalize(x) * (1 + scale) + shift (the gate is `matmul_residual`'s).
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
      spare: a product for programs past the grid to make (`spare_products.SpareProduct`).

    Returns:
      [M, N] in x's dtype; with counters, ([M, N], the counters, zeroed again); with spare,
      its product after them.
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
        counters, interpret, f"norm_{epilogue}", spare,
    )


def matmul_residual(
    h: Array, w: Array, x: Array, modulation: Array, layer: Array | int, *, transposed: bool = False,
    tiling: Tiling = Tiling(), counters: Array | None = None, interpret: bool = False,
    spare: spare_products.SpareProduct | None = None,
) -> Array | tuple[Array, ...]:
    """x + gate * (h @ w[layer]), the gate the last third of modulation[layer]'s rows.

    Args:
      h: [M, F]; w: [L, F, D] (transposed: [L, D, F]); x: [M, D] (the residual stream);
      modulation [L, M, 3D], or one layer's [M, 3D].
      layer, transposed, tiling, counters, interpret, spare: as `norm_matmul` (block_k divides
        F, block_n D).

    Returns:
      [M, D] in x's dtype; with counters, ([M, D], the counters, zeroed again); with spare,
      its product after them.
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
        "matmul_residual", spare,
    )
