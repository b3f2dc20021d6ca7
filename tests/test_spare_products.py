"""spare_products, run in Pallas's interpreter: the product that programs past a kernel's grid
make (the pallas_layers path's adaRMS modulations), and the kernels' own outputs beside it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ravel_jax.config import fixture_config
from ravel_jax.models import spare_products
from ravel_jax.models.decode_gemms import Rope, Tiling, matmul_residual, norm_matmul, split_counters
from ravel_jax.models.serving import to_serving_layout
from ravel_jax.models.spare_products import SpareProduct

LAYERS, WIDTH, COND = 3, 64, 32


def kernel_operands(rows, seed=0):
    keys = jax.random.split(jax.random.key(seed), 4)
    x = jax.random.normal(keys[0], (rows, WIDTH))
    modulation = 0.3 * jax.random.normal(keys[1], (LAYERS, rows, 3 * WIDTH))
    w = jax.random.normal(keys[2], (LAYERS, WIDTH, 2 * WIDTH)) / 8
    return x, modulation, w


def spare_product(rows, offset, seed=1):
    """A bfloat16 product as the modulations are: a bias stored in float32, cast on chip."""
    keys = jax.random.split(jax.random.key(seed), 3)
    cond = jax.random.normal(keys[0], (rows, COND)).astype(jnp.bfloat16)
    w = (jax.random.normal(keys[1], (LAYERS, COND, 3 * WIDTH)) / 4).astype(jnp.bfloat16)
    b = jax.random.normal(keys[2], (LAYERS, 3 * WIDTH))
    return SpareProduct(cond, w, b, offset)


def reference(spare, layer):
    """`gemma.AdaRMSNorm.modulation`'s numerics: the product rounded, then the bias (cast to
    the output's dtype) added and rounded."""
    product = jnp.dot(spare.rows, spare.w[layer], preferred_element_type=jnp.float32).astype(jnp.bfloat16)
    return np.asarray((product + spare.b[layer].astype(jnp.bfloat16)).astype(jnp.float32))


@pytest.mark.parametrize("rows", [10, 20])  # part of one row block, two
@pytest.mark.parametrize("layer,offset", [(0, 0), (1, 1), (2, 0)])
@pytest.mark.parametrize("splits", [1, 2])
def test_spare_programs_make_the_product_and_leave_the_kernel_as_it_was(rows, layer, offset, splits):
    x, modulation, w = kernel_operands(rows)
    spare = spare_product(rows, offset)
    tiling = Tiling(16, 16, splits=splits)
    out, counters, made = norm_matmul(
        x, modulation, w, layer, tiling=tiling, counters=split_counters(), interpret=True, spare=spare
    )
    alone, _ = norm_matmul(x, modulation, w, layer, tiling=tiling, counters=split_counters(), interpret=True)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(alone))
    np.testing.assert_array_equal(np.asarray(counters), 0)
    assert made.shape == (rows, 3 * WIDTH) and made.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(made.astype(jnp.float32)), reference(spare, layer + offset), rtol=0, atol=0)


def test_the_spare_product_rides_the_residual_and_rope_kernels_too(monkeypatch):
    """matmul_residual (one layer's modulation rows [M, 3D]) and the q/k/v projection with RoPE
    each make it beside their own output; tiles narrower than the product's columns."""
    monkeypatch.setattr(spare_products, "BLOCK_N", 32)
    rows, layer = 10, 1
    x, modulation, w = kernel_operands(rows)
    spare = spare_product(rows, 1)
    h = jax.random.normal(jax.random.key(5), (rows, 2 * WIDTH))
    w_out = jax.random.normal(jax.random.key(6), (LAYERS, 2 * WIDTH, WIDTH)) / 8
    out, made = matmul_residual(h, w_out, x, modulation[layer], layer, interpret=True, spare=spare)
    np.testing.assert_array_equal(
        np.asarray(out), np.asarray(matmul_residual(h, w_out, x, modulation, layer, interpret=True))
    )
    np.testing.assert_array_equal(np.asarray(made.astype(jnp.float32)), reference(spare, layer + 1))
    rope = Rope(jnp.arange(rows), 32, 2, 1)
    w_qkv = jax.random.normal(jax.random.key(7), (LAYERS, WIDTH, 4 * 32)) / 8
    out, made = norm_matmul(x, modulation, w_qkv, layer, rope=rope, interpret=True, spare=spare)
    np.testing.assert_array_equal(
        np.asarray(out), np.asarray(norm_matmul(x, modulation, w_qkv, layer, rope=rope, interpret=True))
    )
    np.testing.assert_array_equal(np.asarray(made.astype(jnp.float32)), reference(spare, layer + 1))


def test_past_the_last_layer_the_spare_programs_store_nothing_and_the_kernel_runs():
    x, modulation, w = kernel_operands(10)
    spare = spare_product(10, 1)
    out, made = norm_matmul(x, modulation, w, LAYERS - 1, interpret=True, spare=spare)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(norm_matmul(x, modulation, w, LAYERS - 1, interpret=True)))
    assert made.shape == (10, 3 * WIDTH)


def test_operands_that_disagree_are_named():
    x, modulation, w = kernel_operands(10)
    spare = spare_product(10, 0)
    with pytest.raises(ValueError, match=r"bias must be \[L, N\] = \(3, 192\), found \(3, 191\)"):
        norm_matmul(x, modulation, w, 0, interpret=True, spare=spare._replace(b=spare.b[:, :-1]))
    with pytest.raises(ValueError, match=r"rows \[M, C\] and w \[L, C, N\] disagree: \(10, 31\), \(3, 32, 192\)"):
        norm_matmul(x, modulation, w, 0, interpret=True, spare=spare._replace(rows=spare.rows[:, :-1]))
    with pytest.raises(ValueError, match="offset must be 0 or 1, got 2"):
        norm_matmul(x, modulation, w, 0, interpret=True, spare=spare._replace(offset=2))
    with pytest.raises(ValueError, match=r"modulation must be \[L, M, 3D\] = \(3, 10, 192\) or one layer's \[M, 3D\]"):
        norm_matmul(x, modulation[:, :9], w, 0, interpret=True)
    with pytest.raises(ValueError, match="spare tiles '48x256' are not NxK"):
        spare_products.parse_tiles("48x256")
    assert spare_products.parse_tiles("128x512") == (128, 512)


def test_an_expert_of_plain_norms_has_no_ahead_modulations():
    config = fixture_config(dtype="float32").replace(pi05=False)
    model = nnx.eval_shape(lambda: to_serving_layout(config.create(nnx.Rngs(0))))
    with pytest.raises(ValueError, match="expert 1 has plain RMSNorms: it takes no conditioning"):
        model.PaliGemma.llm.layers.ahead_modulations(1, 10, jnp.zeros((1, 10, 64)), jnp.float32)
