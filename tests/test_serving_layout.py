"""The serving layout (fused projections, unrolled layers) computes what openpi's layout does."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ravel_jax.config import fixture_config
from ravel_jax.models import gemma
from ravel_jax.models.linear import dense
from ravel_jax.models.serving import set_attention, set_bias_apart, to_serving_layout
from ravel_jax.rolling import RollingConfig, RollingPolicy
from ravel_jax.models.pi0 import model_params
from ravel_jax.observation import Observation


@pytest.fixture(scope="module")
def model(random_model):
    """The fixture-size model with every parameter random (biases and zero-initialised layers
    too, so that a misplaced bias column or modulation would show)."""
    return random_model(fixture_config(dtype="float32"), scale=0.3)


def observation(config):
    obs = Observation.zeros(config, 2)
    images = {k: jax.random.uniform(jax.random.key(i), v.shape, minval=-1, maxval=1) for i, (k, v) in enumerate(obs.images.items())}
    tokens = jax.random.randint(jax.random.key(9), obs.tokenized_prompt.shape, 0, config.vocab_size)
    return Observation(images, obs.image_masks, obs.state, tokens, obs.tokenized_prompt_mask)


def outputs(model, obs):
    x = jax.random.normal(jax.random.key(1), (2, model.config.action_horizon, model.config.action_dim))
    t = jnp.linspace(0.1, 1.0, model.config.action_horizon)[None].repeat(2, 0)

    @nnx.jit
    def run(model):
        context, prefix_out = model.encode_prefix(obs)
        return prefix_out, context.kv_cache.k, model.velocity(context, None, x, t)

    return [np.asarray(a) for a in run(model)]


def test_serving_layout_matches_stacked(model):
    obs = observation(model.config)
    stacked = outputs(model, obs)
    serving_model = to_serving_layout(nnx.merge(*nnx.split(model)))
    assert serving_model.PaliGemma.llm.unroll and not model.PaliGemma.llm.unroll
    assert serving_model.PaliGemma.img.Transformer.unroll
    siglip_attention = serving_model.PaliGemma.img.Transformer.encoderblock.MultiHeadDotProductAttention_0
    assert hasattr(siglip_attention, "qkv") and hasattr(siglip_attention, "out_proj")
    assert not hasattr(siglip_attention, "out")
    embedding = serving_model.PaliGemma.img.embedding
    assert hasattr(embedding, "matrix") and not hasattr(embedding, "kernel")
    for a, b in zip(stacked, outputs(serving_model, obs)):
        # f32 summation order only (values up to ~10 at this weight scale); a misplaced
        # projection column moves them by ~1.
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)


def test_serving_layout_holds_the_same_weights_rearranged(model):
    serving = to_serving_layout(nnx.merge(*nnx.split(model)))
    count = lambda m: sum(int(np.prod(x.shape)) for x in jax.tree.leaves(model_params(m)))
    assert count(serving) == count(model)
    layers = serving.PaliGemma.llm.layers
    q = np.asarray(model.PaliGemma.llm.layers.attn.q_einsum_1.w[0])  # [N, D, H]
    fused = np.asarray(layers.attn.qkv_proj_1.w[0])  # [D, (N + 2K) H]
    n, d, h = q.shape
    np.testing.assert_array_equal(fused[:, : n * h].reshape(d, n, h), q.transpose(1, 0, 2))
    gating = np.asarray(model.PaliGemma.llm.layers.mlp.gating_einsum[0])  # [2, D, F]
    np.testing.assert_array_equal(np.asarray(layers.mlp.gate_up[0]), np.concatenate([gating[0], gating[1]], 1))
    attn = model.PaliGemma.img.Transformer.encoderblock.MultiHeadDotProductAttention_0
    fused = serving.PaliGemma.img.Transformer.encoderblock.MultiHeadDotProductAttention_0.qkv
    width = attn.key.kernel.shape[1]
    np.testing.assert_array_equal(np.asarray(fused.w[3]).reshape(width, 3, -1)[:, 1], np.asarray(attn.key.kernel[3]).reshape(width, -1))
    np.testing.assert_array_equal(np.asarray(fused.b[3]).reshape(3, -1)[2], np.asarray(attn.value.bias[3]).reshape(-1))
    out = serving.PaliGemma.img.Transformer.encoderblock.MultiHeadDotProductAttention_0.out_proj
    np.testing.assert_array_equal(np.asarray(out.w[3]), np.asarray(attn.out.kernel[3]).reshape(-1, width))
    np.testing.assert_array_equal(np.asarray(out.b[3]), np.asarray(attn.out.bias[3]))
    kernel = np.asarray(model.PaliGemma.img.embedding.kernel[...])  # [p, p, 3, W]
    matrix = np.asarray(serving.PaliGemma.img.embedding.matrix[...])  # [p p 3, W]
    np.testing.assert_array_equal(matrix[(2 * kernel.shape[1] + 5) * 3 + 1], kernel[2, 5, 1])


def test_attention_choice_is_checked_and_leaves_the_callers_model(model):
    with pytest.raises(ValueError, match="attention must be one of .*'flash'"):
        set_attention(nnx.merge(*nnx.split(model)), "flash")
    policy = RollingPolicy(model, RollingConfig(model.config.action_horizon, 1), "stacked", "cudnn")
    served = policy.merge(policy.params)
    assert served.PaliGemma.llm.layers.attn.implementation == "cudnn"
    assert served.PaliGemma.img.Transformer.encoderblock.MultiHeadDotProductAttention_0.implementation == "cudnn"
    assert model.PaliGemma.llm.layers.attn.implementation == "xla"
    with pytest.raises(ValueError, match="'pallas_layers' reads the serving layout's fused weights"):
        RollingPolicy(model, RollingConfig(model.config.action_horizon, 1), "stacked", "pallas_layers")
    # A model already in the serving layout passes as it is (benchmarks/count_kernels.py's way).
    converted = to_serving_layout(nnx.merge(*nnx.split(model)))
    policy = RollingPolicy(converted, RollingConfig(model.config.action_horizon, 1), "stacked", "pallas_layers")
    assert policy.merge(policy.params).PaliGemma.llm.layers.attn.implementation == "pallas_layers"


def test_bias_apart_rounds_the_product_then_adds_the_bias_behind_a_barrier():
    x, kernel, bias = (jax.random.normal(jax.random.key(i), shape) for i, shape in enumerate([(6, 16), (16, 24), (24,)]))
    apart = lambda: dense(x, kernel, bias, jnp.bfloat16, bias_apart=True)  # noqa: E731
    primitives = [eqn.primitive.name for eqn in jax.make_jaxpr(apart)().eqns]
    assert primitives.index("dot_general") < primitives.index("optimization_barrier") < primitives.index("add")
    product = jnp.dot(x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16))
    np.testing.assert_array_equal(np.asarray(jax.jit(apart)()), np.asarray(product + bias.astype(jnp.bfloat16)))


def test_policy_adds_siglip_biases_apart_for_the_cublas_prefill_only(model):
    """SigLIP's dense layers add their biases apart exactly when the prefill compiles with cuBLAS
    GEMMs; the caller's model is left as it is, and the outputs stay the stacked layout's."""
    config = RollingConfig(model.config.action_horizon, 1)
    flags = lambda m: [  # noqa: E731
        m.PaliGemma.img.Transformer.encoderblock.MultiHeadDotProductAttention_0.bias_apart,
        m.PaliGemma.img.Transformer.encoderblock.MlpBlock_0.Dense_0.bias_apart,
        m.PaliGemma.img.Transformer.encoderblock.MlpBlock_0.Dense_1.bias_apart,
    ]
    for layout, gemms, expected in [("serving", None, True), ("serving", "autotuned", False), ("stacked", None, False)]:
        policy = RollingPolicy(model, config, layout, prefill_gemms=gemms)
        assert flags(policy.merge(policy.params)) == [expected] * 3, (layout, gemms)
    assert flags(model) == [False] * 3
    obs = observation(model.config)
    apart = set_bias_apart(to_serving_layout(nnx.merge(*nnx.split(model))), True)
    for a, b in zip(outputs(model, obs), outputs(apart, obs)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)


def test_cudnn_call_computes_openpis_attention(model, monkeypatch):
    """The "cudnn" path's call (mask as [B, 1, T, S], grouped KV heads, pre-scaled q) checked
    on the CPU through jax's own XLA implementation of the same function, made to return NaN
    for queries with nothing to attend to (a kernel convention the path must survive): the
    prompt's padding tokens are such queries, and the valid outputs match openpi's numerics."""
    calls = []
    reference = jax.nn.dot_product_attention

    def emulated(query, key, value, *, mask=None, scale=None, implementation=None, **kwargs):
        calls.append(implementation)
        out = reference(query, key, value, mask=mask, scale=scale, implementation="xla", **kwargs)
        if mask is None:
            return out
        attends = jnp.moveaxis(jnp.any(mask, axis=-1), 1, 2)[..., None]  # [B, T, 1, 1]
        return jnp.where(attends, out, jnp.nan)

    obs = observation(model.config)
    valid = jnp.arange(obs.tokenized_prompt.shape[1]) < 20
    obs = Observation(obs.images, obs.image_masks, obs.state, obs.tokenized_prompt, jnp.broadcast_to(valid, obs.tokenized_prompt.shape))
    expected = outputs(model, obs)
    monkeypatch.setattr(jax.nn, "dot_product_attention", emulated)
    fused = outputs(set_attention(nnx.merge(*nnx.split(model)), "cudnn"), obs)
    assert set(calls) == {"cudnn"} and len(calls) >= 2  # the Gemma and the SigLIP attention
    image_tokens = len(model.config.image_keys) * model.config.vision.num_patches
    prefix_valid = np.concatenate([np.ones((2, image_tokens), bool), np.asarray(obs.tokenized_prompt_mask)], axis=1)
    prefix_out, k, velocity = fused
    assert np.isfinite(prefix_out).all() and np.isfinite(k).all() and np.isfinite(velocity).all()
    # f32 summation order only (values up to ~30 at this weight scale).
    close = dict(rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(prefix_out[prefix_valid], expected[0][prefix_valid], **close)
    np.testing.assert_allclose(k[:, prefix_valid], expected[1][:, prefix_valid], **close)
    np.testing.assert_allclose(velocity, expected[2], **close)


def test_pallas_attention_computes_openpis_cached_attention(model, monkeypatch):
    """The "pallas" choice sends Gemma's cached calls (the action expert's) through
    decode_attention, here in Pallas's interpreter, and leaves the prefill to XLA: the prefix
    outputs and cache are openpi's exactly, the velocity within float32 summation order."""
    calls = []
    kernel = gemma.decode_attention

    def counted(*args, **kwargs):
        calls.append(kwargs["interpret"])
        return kernel(*args, **kwargs)

    monkeypatch.setattr(gemma, "decode_attention", counted)
    obs = observation(model.config)
    expected = outputs(model, obs)
    got = outputs(set_attention(nnx.merge(*nnx.split(model)), "pallas", interpret=True), obs)
    assert calls == [True]  # the cached call only, traced once (the layers are a scan here)
    np.testing.assert_array_equal(got[0], expected[0])
    np.testing.assert_array_equal(got[1], expected[1])
    # velocity values up to ~30 at this weight scale
    np.testing.assert_allclose(got[2], expected[2], rtol=1e-4, atol=1e-4)


def scans(jaxpr, length: int) -> list:
    """The `unroll` parameter of every scan of `length` steps in a closed jaxpr, nested ones too."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan" and eqn.params["length"] == length:
            found.append(eqn.params["unroll"])
        for value in eqn.params.values():
            if hasattr(value, "jaxpr") and hasattr(value.jaxpr, "eqns"):
                found += scans(value.jaxpr, length)
            elif hasattr(value, "eqns"):
                found += scans(value, length)
    return found


def test_serving_layout_unrolls_the_synchronous_steps(random_model):
    """The serving layout runs the K Euler steps of full_denoise_chunk and the K rolling updates
    of synchronous_chunk as straight-line code, as it does the layers (no loop left to sync on),
    and they compute what the scanned steps of openpi's layout do. K = 5 keeps the unrolled
    compiles short (no layer stack of the fixture has 5 layers)."""
    model = random_model(fixture_config(dtype="float32", action_horizon=5), scale=0.3)
    obs = observation(model.config)
    noise = jax.random.normal(jax.random.key(3), (2, model.config.action_horizon, model.config.action_dim))
    steps = model.config.action_horizon
    rolling_config = RollingConfig(steps, 1)
    results = {}
    for layout in ("stacked", "serving"):
        policy = RollingPolicy(model, rolling_config, layout)
        state = policy.init_state(jax.random.key(4), 2)
        calls = {
            "full_denoise_chunk": (policy.full_denoise_chunk, (policy.params, obs, noise)),
            "synchronous_chunk": (policy.synchronous_chunk, (policy.params, state, obs, 0.1)),
        }
        for name, (fn, args) in calls.items():
            unrolls = scans(jax.make_jaxpr(fn)(*args).jaxpr, steps)
            # stacked: one scan of K steps, a loop; serving: the same scan, fully unrolled.
            assert unrolls == ([steps] if layout == "serving" else [1]), (layout, name, unrolls)
            out = fn(*args)
            results[layout, name] = np.asarray(out[0] if isinstance(out, tuple) else out)
    for name in ("full_denoise_chunk", "synchronous_chunk"):
        # f32 summation order of the fused projections, compounded over the steps (at K = 10
        # actions reach ~40 at this weight scale and the layouts differ by up to 3.8e-3, as
        # much with the steps scanned); a step out of order moves them by ~1.
        np.testing.assert_allclose(results["serving", name], results["stacked", name], rtol=0, atol=1e-2)


@pytest.mark.parametrize("kv_heads", [1, 2])
def test_token_major_einsum_attention_is_openpis_attention(kv_heads):
    """The serving layout's attention (query rows token-major) gives openpi's einsum attention,
    with one KV head (Gemma 2B's, where XLA needs no transpose) and with grouped heads (where
    the output's KV-head axis moves back), masked keys and a fully masked query row alike."""
    b, t, s, n, h = 2, 5, 7, 4, 8
    keys = jax.random.split(jax.random.key(3), 4)
    q = jax.random.normal(keys[0], (b, t, n, h))
    k = jax.random.normal(keys[1], (b, s, kv_heads, h))
    v = jax.random.normal(keys[2], (b, s, kv_heads, h))
    mask = jax.random.bernoulli(keys[3], 0.7, (b, t, s)).at[0, 2].set(False)
    got = gemma.einsum_attention(q, k, v, mask, token_major=True)
    assert got.shape == (b, t, n, h)
    np.testing.assert_allclose(got, gemma.einsum_attention(q, k, v, mask), rtol=1e-5, atol=1e-6)
