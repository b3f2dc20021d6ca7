"""decode_attention, run in Pallas's interpreter, computes openpi's cached attention."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ravel_jax.models.decode_attention import decode_attention
from ravel_jax.models.gemma import MASK_VALUE


def reference(q, k_cache, v_cache, k_new, v_new, mask):
    """openpi's form: keys joined, float32 logits, softmax rounded to the value dtype."""
    k = jnp.concatenate([k_cache, k_new], axis=1)
    v = jnp.concatenate([v_cache, v_new], axis=1)
    b, t, n, h = q.shape
    kv_heads = k.shape[2]
    q = q.reshape(b, t, kv_heads, n // kv_heads, h)
    logits = jnp.einsum("BTKGH,BSKH->BKGTS", q, k, preferred_element_type=jnp.float32)
    logits = jnp.where(mask[:, None, None], logits, MASK_VALUE)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("BKGTS,BSKH->BTKGH", probs, v).reshape(b, t, n, h)


def inputs(b, t, n, kv_heads, h, cache_len, dtype, seed=0):
    """Random q / k / v with a third of the prefix masked out (as missing cameras and prompt
    padding are); every query attends to the prefix's valid keys and to all new keys.
    Returns q, one layer's k_cache and v_cache, k_new, v_new, mask."""
    keys = jax.random.split(jax.random.key(seed), 6)
    q = jax.random.normal(keys[0], (b, t, n, h)).astype(dtype)
    k_cache, v_cache = (jax.random.normal(k, (b, cache_len, kv_heads, h)).astype(dtype) for k in keys[1:3])
    k_new, v_new = (jax.random.normal(k, (b, t, kv_heads, h)).astype(dtype) for k in keys[3:5])
    prefix_valid = jax.random.uniform(keys[5], (b, cache_len)) > 0.3
    mask = jnp.concatenate(
        [jnp.broadcast_to(prefix_valid[:, None], (b, t, cache_len)), jnp.ones((b, t, t), bool)], axis=-1
    )
    return q, k_cache, v_cache, k_new, v_new, mask


def stacked(k_cache, v_cache, layers=1, layer=0, seed=7):
    """A cache stack [L, B, 2, P, K, H] holding k_cache, v_cache at `layer`, noise elsewhere."""
    stack = jax.random.normal(jax.random.key(seed), (layers, *k_cache.shape[:1], 2, *k_cache.shape[1:]))
    return stack.astype(k_cache.dtype).at[layer].set(jnp.stack([k_cache, v_cache], axis=1))


def attend(q, k_cache, v_cache, k_new, v_new, mask):
    """decode_attention of one layer's cache, in the interpreter."""
    return decode_attention(q, stacked(k_cache, v_cache), 0, k_new, v_new, mask, interpret=True)


@pytest.mark.parametrize(
    "b, t, n, kv_heads, h, cache_len",
    [
        (1, 10, 8, 1, 64, 968),  # pi0.5's shape (head dim cut to 64): 80 rows, a ragged last block
        (2, 10, 8, 1, 32, 128),  # batch 2, the cache a whole number of key blocks
        (1, 3, 4, 2, 16, 40),  # two KV heads, 6 rows per head padded to 16, a cache under 64
    ],
)
def test_matches_the_joined_einsum_form(b, t, n, kv_heads, h, cache_len):
    args = inputs(b, t, n, kv_heads, h, cache_len, jnp.float32)
    out = attend(*args)
    assert out.shape == (b, t, n, h) and out.dtype == jnp.float32
    # float32 summation order only (outputs of order 1); counting the last block's overlap
    # twice moves them by 0.27 to 0.62.
    np.testing.assert_allclose(out, reference(*args), rtol=0, atol=1e-5)


def test_bfloat16_within_its_rounding():
    args = inputs(1, 10, 8, 1, 64, 300, jnp.bfloat16, seed=1)
    out = attend(*args)
    assert out.dtype == jnp.bfloat16
    # The kernel rounds the unnormalised probabilities to bf16, openpi the normalised ones.
    np.testing.assert_allclose(
        np.asarray(out, np.float32), np.asarray(reference(*args), np.float32), rtol=0, atol=2e-2
    )


def test_masked_keys_do_not_count():
    q, k_cache, v_cache, k_new, v_new, mask = inputs(1, 10, 8, 1, 32, 200, jnp.float32)
    out = attend(q, k_cache, v_cache, k_new, v_new, mask)
    noisy = jnp.where(mask[0, 0, :200][None, :, None, None], v_cache, 1e3)
    moved = attend(q, k_cache, noisy, k_new, v_new, mask)
    np.testing.assert_array_equal(out, moved)


def test_any_key_block_size_gives_the_same_attention():
    q, k_cache, v_cache, k_new, v_new, mask = inputs(1, 10, 8, 1, 32, 300, jnp.float32, seed=3)
    expected = reference(q, k_cache, v_cache, k_new, v_new, mask)
    cache = stacked(k_cache, v_cache)
    for keys in (16, 128, 512):  # 512 > 300: the cache is cut into blocks of 16
        out = decode_attention(q, cache, 0, k_new, v_new, mask, keys_per_block=keys, interpret=True)
        np.testing.assert_allclose(out, expected, rtol=0, atol=1e-5, err_msg=f"keys_per_block={keys}")
    with pytest.raises(ValueError, match="keys_per_block must be a power of two >= 16, got 48"):
        decode_attention(q, cache, 0, k_new, v_new, mask, keys_per_block=48, interpret=True)


def test_reads_the_layer_it_is_given_traced_or_not():
    q, k_cache, v_cache, k_new, v_new, mask = inputs(1, 10, 8, 1, 32, 100, jnp.float32, seed=2)
    cache = stacked(k_cache, v_cache, layers=3, layer=2)
    expected = reference(q, k_cache, v_cache, k_new, v_new, mask)
    at_two = decode_attention(q, cache, 2, k_new, v_new, mask, interpret=True)
    np.testing.assert_allclose(at_two, expected, rtol=0, atol=1e-5)
    traced = jax.jit(
        lambda layer: decode_attention(q, cache, layer, k_new, v_new, mask, interpret=True)
    )
    np.testing.assert_array_equal(traced(jnp.int32(2)), at_two)
    assert np.abs(np.asarray(traced(jnp.int32(1)) - at_two)).max() > 0.1


def test_shapes_are_checked():
    q, k_cache, v_cache, k_new, v_new, mask = inputs(1, 10, 8, 1, 32, 100, jnp.float32)
    cache = stacked(k_cache, v_cache)
    with pytest.raises(ValueError, match=r"mask: expected \(1, 10, 110\), found \(1, 10, 100\)"):
        decode_attention(q, cache, 0, k_new, v_new, mask[..., :100], interpret=True)
    with pytest.raises(ValueError, match="at least 16 keys, found 8"):
        decode_attention(q, cache[:, :, :, :8], 0, k_new, v_new, mask[..., 92:], interpret=True)
    with pytest.raises(ValueError, match=r"cache: expected \[L, 1, 2, P, K, 32\], found \(1, 2, 100, 1, 32\)"):
        decode_attention(q, cache[0], 0, k_new, v_new, mask, interpret=True)
