"""patch_attention, run in Pallas's interpreter, computes SigLIP's attention as openpi does."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ravel_jax.config import fixture_config
from ravel_jax.models.patch_attention import patch_attention
from ravel_jax.models.serving import set_attention, to_serving_layout


def reference(product, bias, heads):
    """The serving layout's "xla" path over the fused product: bias, q scaled, einsum logits,
    softmax and PV product, each in the product's dtype."""
    b, p, width = product.shape
    h = width // (3 * heads)
    y = (product + bias.astype(product.dtype)).reshape(b, p, 3, heads, h)
    q, k, v = y[:, :, 0], y[:, :, 1], y[:, :, 2]
    q = q / jnp.sqrt(h).astype(q.dtype)
    probs = jax.nn.softmax(jnp.einsum("BQNH,BKNH->BNQK", q, k), axis=-1)
    return jnp.einsum("BNQK,BKNH->BQNH", probs, v).reshape(b, p, heads * h)


def product_and_bias(b, p, heads, h, dtype):
    k1, k2 = jax.random.split(jax.random.key(0))
    return (
        (2 * jax.random.normal(k1, (b, p, 3 * heads * h))).astype(dtype),
        jax.random.normal(k2, (3 * heads * h,)).astype(dtype),
    )


@pytest.mark.parametrize(
    "b, p, heads, h, dtype, atol",
    [
        # Patches and head dims that are not powers of two (both padded, masked), in bf16:
        # within one rounding of values up to ~10 (bf16's step there is 0.0625).
        (2, 40, 2, 24, jnp.bfloat16, 0.0625),
        # 256 patches (224 px at 14) and the fixture's head dim, in float32: summation order only.
        (1, 256, 3, 16, jnp.float32, 1e-5),
    ],
)
def test_patch_attention_matches_the_einsum_path(b, p, heads, h, dtype, atol):
    product, bias = product_and_bias(b, p, heads, h, dtype)
    got = np.asarray(patch_attention(product, bias, heads, interpret=True), np.float32)
    expected = np.asarray(reference(product, bias, heads), np.float32)
    assert got.shape == (b, p, heads * h)
    np.testing.assert_allclose(got, expected, rtol=0, atol=atol)
    # Most outputs round to the same value: a misplaced head or patch would move them all.
    if dtype == jnp.bfloat16:
        assert np.mean(got == expected) > 0.5
    assert np.abs(got - expected).mean() < atol / 20


def test_siglip_vision_pallas_runs_the_kernel_and_keeps_its_outputs(random_model):
    """In the serving layout, vision="pallas" sends SigLIP's attention through patch_attention
    (a pallas_call in the layers' trace) and the tower's tokens stay the "xla" path's; in
    openpi's layout it is refused, naming what it needs."""
    stacked = random_model(fixture_config(dtype="bfloat16"), scale=0.3)
    model = to_serving_layout(nnx.merge(*nnx.split(stacked)))
    images = [jax.random.uniform(jax.random.key(i), (2, 224, 224, 3), minval=-1, maxval=1) for i in range(3)]
    fused = set_attention(nnx.merge(*nnx.split(model)), "pallas_layers", vision="pallas", interpret=True)
    traced = lambda m: str(jax.make_jaxpr(lambda: m.embed_images(images))())  # noqa: E731
    assert "pallas_call" in traced(fused) and "pallas_call" not in traced(model)
    expected = [np.asarray(x, np.float32) for x in jax.jit(lambda: model.embed_images(images))()]
    got = [np.asarray(x, np.float32) for x in jax.jit(lambda: fused.embed_images(images))()]
    for a, e in zip(got, expected, strict=True):
        np.testing.assert_allclose(a, e, rtol=0.02, atol=0.02)
    refused = set_attention(nnx.merge(*nnx.split(stacked)), "xla", vision="pallas", interpret=True)
    with pytest.raises(ValueError, match="SigLIP attention 'pallas' reads the serving layout's fused q/k/v"):
        refused.embed_images(images)
    with pytest.raises(ValueError, match=r"vision attention must be one of \('xla', 'cudnn', 'pallas'\), got 'flash'"):
        set_attention(nnx.merge(*nnx.split(model)), "xla", vision="flash")


def test_patch_attention_names_a_bad_product():
    product, bias = product_and_bias(1, 16, 2, 8, jnp.float32)
    with pytest.raises(ValueError, match=r"product must be \[B, P, 3 N H\] with N = 5 .* found \(1, 16, 48\)"):
        patch_attention(product, bias, 5, interpret=True)
