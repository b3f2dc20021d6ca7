"""The prefill's attention kernel (`ravel_jax.models.prefix_attention`) run in Pallas's GPU
interpret mode on the CPU, in the form the interpreter runs (registers=False): against openpi's
einsum attention in float32, within the error of openpi's own bfloat16 einsums, under the
prefix's masks; its errors; and the prefill through it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from mosaic_checks import interpreted
from test_rolling import random_observation

from ravel_jax.config import GemmaConfig, SiglipConfig, fixture_config
from ravel_jax.models.gemma import PrefixMask, einsum_attention
from ravel_jax.models.prefix_attention import Tiling, prefix_attention
from ravel_jax.models.serving import to_serving_layout, use_prefix_attention
from ravel_jax.observation import Observation
from ravel_jax.rolling import RollingConfig, RollingPolicy


def _inputs(batch, tokens, heads, head_dim, seed=0):
    keys = jax.random.split(jax.random.key(seed), 3)
    q = (jax.random.normal(keys[0], (batch, tokens, heads, head_dim)) * 0.1).astype(jnp.bfloat16)
    k = jax.random.normal(keys[1], (batch, tokens, 1, head_dim)).astype(jnp.bfloat16)
    v = jax.random.normal(keys[2], (batch, tokens, 1, head_dim)).astype(jnp.bfloat16)
    return q, k, v


def _openpi(q, k, v, valid, dtype):
    """openpi's attention over the dense prefix mask, its operands in `dtype`."""
    q, k, v = (a.astype(dtype) for a in (q, k, v))
    return np.asarray(einsum_attention(q, k, v, PrefixMask(valid).dense(), token_major=True).astype(jnp.float32))


@pytest.mark.parametrize(
    "tokens, heads, head_dim, invalid, tiling",
    [
        # 100 tokens x 8 heads: the last row block starts early; 2 key steps, the last early too.
        (100, 8, 64, [(10, 20), (93, 100)], Tiling()),
        (100, 8, 64, [(10, 20), (93, 100)], Tiling(stagger=False)),
        (100, 8, 64, [(0, 5)], Tiling(warpgroups=2)),
        # Fewer keys than a step (padded keys left out) and fewer rows than a block (padded rows).
        (40, 1, 128, [(30, 40)], Tiling()),
        # Three key steps over 2 stages: the slots are reused.
        (150, 2, 64, [(140, 150)], Tiling()),
        # Five key steps over 3 stages (the most an H100 fits at head dim 256), invalid keys
        # across a step boundary.
        (260, 1, 64, [(100, 130), (250, 260)], Tiling(stages=3)),
    ],
)
def test_kernel_is_openpis_attention_within_its_own_bf16_error(tokens, heads, head_dim, invalid, tiling):
    """Batch 2: row 0 with the given invalid token ranges, row 1 all valid. The kernel's error
    against float32 stays within 1.25x openpi's bf16 error (what a wrong mask, a key counted
    twice or a lost block would exceed by far: dropping the key mask gives 100x)."""
    q, k, v = _inputs(2, tokens, heads, head_dim)
    valid = np.ones((2, tokens), bool)
    for start, stop in invalid:
        valid[0, start:stop] = False
    valid = jnp.asarray(valid)
    exact = _openpi(q, k, v, valid, jnp.float32)
    openpi_error = np.abs(_openpi(q, k, v, valid, jnp.bfloat16) - exact).max()
    with interpreted():
        out = jax.jit(lambda *a: prefix_attention(*a, tiling=tiling, registers=False))(q, k, v, valid)
    assert out.shape == q.shape and out.dtype == q.dtype
    error = np.abs(np.asarray(out.astype(jnp.float32)) - exact).max()
    assert error <= 1.25 * openpi_error, (error, openpi_error)


@pytest.mark.parametrize(
    "tokens, heads, tiling",
    [
        (968, 8, Tiling()),  # pi0.5's prefix: 3 cameras and 200 text tokens
        (968, 8, Tiling(stages=3)),  # the most stages that fit at head dim 256
        (968, 8, Tiling(warpgroups=2)),
        (969, 8, Tiling()),  # keys not a multiple of 8: failed Mosaic's layout inference unpadded
        (37, 3, Tiling(stages=3)),  # fewer keys than a step, rows not a multiple of 8
    ],
)
def test_the_gpu_form_lowers_for_hopper(tokens, heads, tiling):
    """The GPU's form (registers=True, which the interpreter cannot run), lowered for CUDA on the
    CPU: Mosaic GPU's layout inference and shared-memory budget accept it at head dim 256."""
    q = jax.ShapeDtypeStruct((1, tokens, heads, 256), jnp.bfloat16)
    k = jax.ShapeDtypeStruct((1, tokens, 1, 256), jnp.bfloat16)
    valid = jax.ShapeDtypeStruct((1, tokens), jnp.bool_)
    lowered = jax.jit(lambda *a: prefix_attention(*a, tiling=tiling)).trace(q, k, k, valid)
    assert "mosaic_gpu" in lowered.lower(lowering_platforms=("cuda",)).as_text()


def test_a_padding_query_gets_the_mean_of_all_values_as_in_openpi():
    """A query whose token is invalid sees every logit at the mask value, so openpi's softmax
    is uniform over all S keys, valid or not: its output is the mean of v."""
    q, k, v = _inputs(1, 70, 1, 64, seed=3)
    valid = jnp.ones((1, 70), bool).at[0, 60:].set(False)
    with interpreted():
        out = np.asarray(prefix_attention(q, k, v, valid, registers=False).astype(jnp.float32))
    mean = np.asarray(v.astype(jnp.float32)).mean(axis=1)[0, 0]
    np.testing.assert_allclose(out[0, 60:, 0], np.broadcast_to(mean, (10, 64)), atol=4e-3)
    assert np.abs(out[0, :60, 0] - mean).max() > 0.1  # the valid queries attend as they should


def test_tilings_parse_from_their_names():
    assert Tiling.parse("64x3") == Tiling(64, 3)
    assert Tiling.parse("64x2w2u") == Tiling(64, 2, 2, stagger=False)
    with pytest.raises(ValueError, match="'64' is not KxS"):
        Tiling.parse("64")


def test_kernel_inputs_are_checked():
    q, k, v = _inputs(1, 64, 2, 64)
    valid = jnp.ones((1, 64), bool)
    with pytest.raises(ValueError, match=r"k and v must be \[B, T, 1, H\] = \(1, 64, 1, 64\)"):
        prefix_attention(q, jnp.concatenate([k, k], axis=2), v, valid)
    with pytest.raises(ValueError, match=r"valid must be \[B, T\] = \(1, 64\); found \(1, 63\)"):
        prefix_attention(q, k, v, valid[:, :63])
    with pytest.raises(ValueError, match="16-bit dtype with H a multiple of 64; found float32"):
        prefix_attention(q.astype(jnp.float32), k.astype(jnp.float32), v.astype(jnp.float32), valid)
    with pytest.raises(ValueError, match="H = 32"):
        prefix_attention(q[..., :32], k[..., :32], v[..., :32], valid)


def _config():
    """A small pi0.5 whose attention has one KV head of dim 64 (the kernel's least) and 56-pixel
    images (16 tokens a camera): 48 image and 48 text tokens."""
    vlm = GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=2, num_kv_heads=1, head_dim=64)
    expert = GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=64)
    vision = SiglipConfig(width=48, depth=1, mlp_dim=96, num_heads=3, patch_size=14, image_size=56)
    return dataclasses.replace(fixture_config(), vlm=vlm, expert=expert, vision=vision)


def test_the_prefill_through_the_kernel_is_the_einsum_prefill_within_bf16_drift():
    """The serving model's prefill with the kernel (interpreted) against the same model's with
    XLA's einsums, one camera masked out: the KV cache within bf16 drift, the masked camera's
    keys and values included (its queries get openpi's mean of all values)."""
    model = to_serving_layout(_config().create(nnx.Rngs(0)))
    obs = random_observation(model.config, 0)
    obs = dataclasses.replace(obs, image_masks={**obs.image_masks, "left_wrist_0_rgb": jnp.zeros((1,), bool)})
    einsum_kv = np.asarray(model.prefill(obs).kv_cache.kv.astype(jnp.float32))
    kernel_model = use_prefix_attention(nnx.merge(*nnx.split(model)))
    kernel_model.PaliGemma.llm.layers.attn.interpret = True
    with interpreted():
        kernel_kv = np.asarray(kernel_model.prefill(obs).kv_cache.kv.astype(jnp.float32))
    # Layer 0's keys and values come before any attention: the same bit for bit.
    np.testing.assert_array_equal(kernel_kv[0], einsum_kv[0])
    drift = np.abs(kernel_kv - einsum_kv).max()
    assert 0 < drift <= 0.05 * np.abs(einsum_kv).max(), drift
    with pytest.raises(ValueError, match="already runs it"):
        use_prefix_attention(kernel_model)


def test_the_hopper_serving_prefill_lowers_for_cuda_where_no_count_is_a_multiple_of_8():
    """The serving policy's prefill with both Mosaic GPU kernels (the GeGLU product, Hopper's
    default, and the attention), lowered for CUDA on the CPU at 93 tokens of batch 3 (279 rows
    for the GeGLU kernel): both failed Mosaic's layout inference there before they padded their
    rows and keys to a multiple of 8."""
    config = dataclasses.replace(_config(), max_token_len=45)
    policy = RollingPolicy(
        config.create(nnx.Rngs(0)), RollingConfig(config.action_horizon, 1), "serving", "xla",
        prefill_gemms="cublas_geglu", prefill_attention="mosaic",
    )
    obs = Observation.zeros(config, 3)
    assert obs.tokenized_prompt.shape[1] + 3 * 16 == 93
    lowered = policy.encode_context.trace(policy.params, obs).lower(lowering_platforms=("cuda",))
    # Each layer's GeGLU and attention, before XLA drops the last layer's unused ones.
    assert lowered.as_text().count("stablehlo.custom_call @mosaic_gpu") == 2 * config.vlm.depth


def test_use_prefix_attention_needs_one_kv_head_of_a_multiple_of_64():
    model = nnx.eval_shape(lambda: fixture_config().create(nnx.Rngs(0)))  # head dim 16
    with pytest.raises(ValueError, match="1 KV heads of dim 16"):
        use_prefix_attention(model)
