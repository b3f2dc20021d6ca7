"""l2_warm, run in Pallas's interpreter: the warming programs load each row of their layer once
and the kernels they join compute what they computed without them."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.experimental import pallas as pl

from ravel_jax.models import l2_warm
from ravel_jax.models.decode_attention import decode_attention_qkv
from ravel_jax.models.decode_gemms import Tiling, matmul_residual, norm_matmul, split_counters
from ravel_jax.models.l2_warm import Warm
from ravel_jax.models.serving import set_attention, to_serving_layout
from test_decode_gemms import cached_outputs, wide_heads_config

LAYERS, WIDTH = 3, 64


def sinks(stack, layer, offset, programs, grid, axis):
    """The sink of a copy kernel over `grid` whose programs past grid[axis] warm stack's layer
    `layer` + offset."""
    grid, spec, sink = l2_warm.extend(Warm(stack, offset, programs), grid, axis, 1)

    def copy(layer_ref, x_ref, out_ref, *, ids):
        out_ref[...] = x_ref[...] + layer_ref[0].astype(jnp.float32)

    x = jnp.ones((16,), jnp.float32)
    kernel = l2_warm.warming(copy, spec, len(grid))
    out, sums = pl.pallas_call(kernel, out_shape=(jax.ShapeDtypeStruct(x.shape, x.dtype), sink), grid=grid, interpret=True)(
        jnp.array([layer], jnp.int32), x, l2_warm.rows_view(stack)
    )
    np.testing.assert_array_equal(out, x + layer)  # the kernel's own programs ran
    return np.asarray(sums)


@pytest.mark.parametrize("rows", [200, 256, 37])  # uneven shares, whole ones, fewer rows than programs
def test_warming_programs_share_the_layers_rows_once_each(rows):
    # Small integers: every sum is exact, so each program's slot is the sum of its own rows.
    stack = (jnp.arange(LAYERS * rows * l2_warm.COLUMNS) % 5).astype(jnp.float32).reshape(LAYERS, rows, l2_warm.COLUMNS)
    got = sinks(stack, 1, 0, 6, (2, 3), 1)  # 6 warming programs: one step more of axis 1
    assert got.shape == (6,)
    share = -(-rows // (6 * l2_warm.TILE_ROWS)) * l2_warm.TILE_ROWS
    expected = [float(stack[1, p * share : (p + 1) * share].sum()) for p in range(6)]
    np.testing.assert_array_equal(got, expected)
    assert got.sum() == float(stack[1].sum())


def test_warming_takes_its_layer_offset_and_clamps_to_the_last():
    stack = jnp.arange(LAYERS, dtype=jnp.float32)[:, None, None] + jnp.zeros((LAYERS, 8, l2_warm.COLUMNS))
    per_layer = 8 * l2_warm.COLUMNS
    assert sinks(stack, 0, 1, 1, (4,), 0).tolist() == [1.0 * per_layer]
    assert sinks(stack, 2, 1, 1, (4,), 0).tolist() == [2.0 * per_layer]


def operands(seed=0):
    keys = jax.random.split(jax.random.key(seed), 4)
    x = jax.random.normal(keys[0], (10, WIDTH))
    modulation = 0.3 * jax.random.normal(keys[1], (LAYERS, 10, 3 * WIDTH))
    w = jax.random.normal(keys[2], (LAYERS, WIDTH, 160)) / 8
    other = jax.random.normal(keys[3], (LAYERS, 2 * WIDTH, 4 * WIDTH))  # 32 rows of 1,024 a layer
    return x, modulation, w, other


@pytest.mark.parametrize("tiling", [Tiling(), Tiling(16, 16, splits=2)])
def test_products_with_warming_programs_are_unchanged(tiling):
    """norm_matmul and matmul_residual, unsplit and split-K (whose tile counters must not count
    the warming programs' column blocks): bit for bit the same outputs, the counters zeroed."""
    x, modulation, w, other = operands()
    counters = split_counters() if tiling.splits > 1 else None
    warm = Warm(other, 1, 5)
    for product in (
        lambda **kw: norm_matmul(x, modulation, w, 2, tiling=tiling, counters=counters, interpret=True, **kw),
        lambda **kw: matmul_residual(
            jnp.tanh(w[0, :10]), jnp.swapaxes(w, 1, 2), x, modulation, 1, tiling=tiling, counters=counters,
            interpret=True, **kw,
        ),
    ):
        base, warmed = product(), product(warm=warm)
        if counters is None:
            np.testing.assert_array_equal(warmed, base)
        else:
            np.testing.assert_array_equal(warmed[0], base[0])
            assert int(jnp.abs(warmed[1]).sum()) == 0


def test_decode_attention_with_warming_programs_is_unchanged():
    b, t, heads, kv_heads, h, cache_len = 1, 10, 4, 1, 32, 100
    keys = jax.random.split(jax.random.key(2), 3)
    qkv = jax.random.normal(keys[0], (b, t, (heads + 2 * kv_heads) * h))
    cache = jax.random.normal(keys[1], (LAYERS, b, 2, cache_len, kv_heads, h))
    mask = jnp.ones((b, t, cache_len + t), bool)
    base = decode_attention_qkv(qkv, cache, 1, mask, heads, interpret=True)
    warmed = decode_attention_qkv(qkv, cache, 1, mask, heads, interpret=True, warm=Warm(operands()[3], 0, 7))
    np.testing.assert_array_equal(warmed, base)


def test_pallas_layers_with_warming_compute_the_same_cached_call(random_model, monkeypatch):
    """Every kernel that can warm does, of the same layer and of the next: the cached call is
    bit for bit the one without warming."""
    model = to_serving_layout(random_model(wide_heads_config(), scale=0.3))
    fused = set_attention(nnx.merge(*nnx.split(model)), "pallas_layers", interpret=True)
    expected = cached_outputs(fused, True)
    for kernel, product in {"qkv": "gate_up", "attention": "out", "out": "down", "gate_up": "qkv", "down": "out"}.items():
        monkeypatch.setitem(l2_warm.LAYER_WARMING, kernel, (product, 3))
    np.testing.assert_array_equal(cached_outputs(fused, True), expected)


def test_layer_warming_is_parsed_and_its_errors_name_the_item():
    assert l2_warm.parse_layer_warming("qkv=gate_up:48,out=down:64") == {"qkv": ("gate_up", 48), "out": ("down", 64)}
    assert l2_warm.parse_layer_warming("") == {}
    with pytest.raises(ValueError, match="'qkv=gate_up' is not KERNEL=PRODUCT:PROGRAMS"):
        l2_warm.parse_layer_warming("qkv=gate_up")
    with pytest.raises(ValueError, match="unknown kernel 'join'"):
        l2_warm.parse_layer_warming("join=out:4")
    with pytest.raises(ValueError, match="unknown product 'kv'"):
        l2_warm.parse_layer_warming("qkv=kv:4")
    with pytest.raises(ValueError, match="at least one program"):
        l2_warm.parse_layer_warming("qkv=out:0")
    assert [l2_warm.layer_offset("out", p) for p in ("down", "qkv", "out")] == [0, 1, 1]


def test_a_layer_that_is_not_whole_rows_is_named():
    with pytest.raises(ValueError, match="a layer's 96 weights are not whole rows of 1024"):
        l2_warm.rows_view(jnp.zeros((2, 8, 12)))
