"""decode_gemms, run in Pallas's interpreter: the normed products, the GeGLU and the gated
residuals of a cached call's layers, and the "pallas_layers" model path built on them."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ravel_jax.config import Pi0Config, fixture_config
from ravel_jax.models import gemma
from ravel_jax.models.decode_attention import decode_attention, decode_attention_qkv
from ravel_jax.models.decode_gemms import Rope, Tiling, matmul_residual, norm_matmul, split_counters
from ravel_jax.models.gemma import apply_rope, rms_normalize
from ravel_jax.observation import Observation
from ravel_jax.models.serving import set_attention, to_serving_layout
from ravel_jax.rolling import (
    RollingConfig, RollingPolicy, build_modulation_table, init_rolling_state, rolling_update,
)

LAYERS, WIDTH, INNER = 3, 64, 128


def stored(w, transposed):
    """w [L, K, N] as the kernels take it: as it is, or transposed to [L, N, K]."""
    return jnp.swapaxes(w, 1, 2) if transposed else w


def operands(rows, columns, seed=0, dtype=jnp.float32):
    keys = jax.random.split(jax.random.key(seed), 4)
    x = jax.random.normal(keys[0], (rows, WIDTH)).astype(dtype)
    modulation = (0.3 * jax.random.normal(keys[1], (LAYERS, rows, 3 * WIDTH))).astype(dtype)
    w = (jax.random.normal(keys[2], (LAYERS, WIDTH, columns)) / 8).astype(dtype)
    return x, modulation, w, keys[3]


def normed(x, modulation):
    """gemma.AdaRMSNorm's y for one layer's rows of modulation [M, 3D], in float32."""
    x, modulation = x.astype(jnp.float32), modulation.astype(jnp.float32)
    return rms_normalize(x) * (1 + modulation[:, :WIDTH]) + modulation[:, WIDTH : 2 * WIDTH]


@pytest.mark.parametrize("rows", [10, 16, 20])  # a part of one row block, one, two
@pytest.mark.parametrize("layer", [0, 2])
def test_norm_matmul_is_the_normed_product_of_its_layer(rows, layer):
    x, modulation, w, _ = operands(rows, 160)  # 160 columns: five blocks of 32
    out = norm_matmul(x, modulation, w, layer, interpret=True)
    assert out.shape == (rows, 160) and out.dtype == x.dtype
    # float32 summation order only (outputs of order 1); another layer's weights move them by ~1.
    np.testing.assert_allclose(out, normed(x, modulation[layer]) @ w[layer], rtol=0, atol=1e-5)


@pytest.mark.parametrize("transposed", [False, True])
def test_norm_matmul_geglu_gates_the_up_half_with_the_gate_half(transposed):
    x, modulation, w, _ = operands(10, 2 * INNER)
    out = norm_matmul(x, modulation, stored(w, transposed), 1, geglu=True, transposed=transposed, interpret=True)
    y = normed(x, modulation[1])
    gate, up = y @ w[1, :, :INNER], y @ w[1, :, INNER:]
    assert out.shape == (10, INNER)
    np.testing.assert_allclose(out, jax.nn.gelu(gate, approximate=True) * up, rtol=0, atol=1e-5)


@pytest.mark.parametrize("rows, transposed", [(10, False), (20, False), (10, True)])
def test_matmul_residual_adds_the_gated_product(rows, transposed):
    x, modulation, _, key = operands(rows, WIDTH)
    h = jax.random.normal(key, (rows, INNER))
    w = jax.random.normal(jax.random.key(5), (LAYERS, INNER, WIDTH)) / 8
    out = matmul_residual(h, stored(w, transposed), x, modulation, 2, transposed=transposed, interpret=True)
    expected = x + modulation[2, :, 2 * WIDTH :] * (h @ w[2])
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-5)


@pytest.mark.parametrize("transposed", [False, True])
def test_norm_matmul_rope_rotates_q_and_k_scales_q_and_passes_v(transposed):
    heads, kv_heads, head_dim = 4, 1, 32
    x, modulation, w, _ = operands(10, (heads + 2 * kv_heads) * head_dim)
    positions = jnp.arange(10) + 900  # a suffix after a long prefix: large angles
    rope = Rope(positions, head_dim, heads, kv_heads)
    out = norm_matmul(x, modulation, stored(w, transposed), 2, rope=rope, transposed=transposed, interpret=True)
    y = (normed(x, modulation[2]) @ w[2]).reshape(1, 10, heads + 2 * kv_heads, head_dim)
    q = apply_rope(y[:, :, :heads], positions[None]) * head_dim**-0.5
    k = apply_rope(y[:, :, heads : heads + kv_heads], positions[None])
    expected = jnp.concatenate([q, k, y[:, :, heads + kv_heads :]], axis=2).reshape(10, -1)
    # float32 angles of ~900 rad carry ~5e-5 of rounding; a q head left unscaled or a pair
    # rotated by another position moves outputs of order 1 by ~0.5.
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-4)


def test_decode_attention_reads_q_k_v_in_the_projection_rows():
    b, t, heads, kv_heads, h, cache_len = 2, 10, 4, 2, 32, 100
    keys = jax.random.split(jax.random.key(2), 3)
    qkv = jax.random.normal(keys[0], (b, t, (heads + 2 * kv_heads) * h))
    cache = jax.random.normal(keys[1], (3, b, 2, cache_len, kv_heads, h))
    valid = jax.random.uniform(keys[2], (b, cache_len)) > 0.3
    mask = jnp.concatenate([jnp.broadcast_to(valid[:, None], (b, t, cache_len)), jnp.ones((b, t, t), bool)], -1)
    out = decode_attention_qkv(qkv, cache, 1, mask, heads, interpret=True)
    split = qkv.reshape(b, t, heads + 2 * kv_heads, h)
    q, k, v = split[:, :, :heads], split[:, :, heads : heads + kv_heads], split[:, :, heads + kv_heads :]
    expected = decode_attention(q, cache, 1, k, v, mask, interpret=True)
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match=r"qkv must be \[2, 10, \(N \+ 2K\) H\] = 256 columns for N = 4"):
        decode_attention_qkv(qkv[..., :-h], cache, 1, mask, heads, interpret=True)


def test_bfloat16_weights_stored_in_float32_are_cast_on_chip():
    x, modulation, w, _ = operands(10, 160, seed=3, dtype=jnp.bfloat16)
    out = norm_matmul(x, modulation, w.astype(jnp.float32), 0, interpret=True)
    assert out.dtype == jnp.bfloat16
    y = normed(x, modulation[0]).astype(jnp.bfloat16).astype(jnp.float32)
    expected = y @ w[0].astype(jnp.float32)
    # one bf16 rounding of outputs of order 1
    np.testing.assert_allclose(np.asarray(out, np.float32), expected, rtol=0, atol=2e-2)


def test_shapes_that_disagree_are_named():
    x, modulation, w, _ = operands(10, 160)
    with pytest.raises(ValueError, match=r"modulation must be \[L, M, 3D\] = \(3, 10, 192\)"):
        norm_matmul(x, modulation[:, :4], w, 0, interpret=True)
    with pytest.raises(ValueError, match=r"weights must be \[L, 64, N\]"):
        norm_matmul(x, modulation, w[:, :32], 0, interpret=True)
    with pytest.raises(ValueError, match=r"weights must be \[L, N, 64\] \(transposed\), found \(3, 64, 160\)"):
        norm_matmul(x, modulation, w, 0, transposed=True, interpret=True)
    with pytest.raises(ValueError, match="no power-of-two block of at least 16 that divides it"):
        norm_matmul(x, modulation, w[:, :, :40], 0, interpret=True)
    with pytest.raises(ValueError, match=r"matmul_residual: h \[M, F\], w \[L, F, D\], x \[M, D\] disagree"):
        matmul_residual(jnp.zeros((9, INNER)), jnp.zeros((LAYERS, INNER, WIDTH)), x, modulation, 0, interpret=True)


def test_split_k_adds_the_splits_partials_and_leaves_the_counters_zeroed():
    """Each product with its inner dimension split over 2 to 8 programs: the last to finish a
    tile adds the partials and runs the epilogue; the counters, shared by the calls one after
    another, end at 0. (The interpreter runs the programs in order, so this checks the sums and
    the tickets, not the GPU's memory ordering.)"""
    x, modulation, w, key = operands(10, 256)
    h, w_out = jax.random.normal(key, (10, INNER)), jax.random.normal(jax.random.key(5), (LAYERS, INNER, WIDTH)) / 8
    rope = Rope(jnp.arange(10) + 900, 32, 6, 1)
    whole, split = Tiling(block_k=16), lambda n: Tiling(block_k=16, splits=n)  # noqa: E731
    counters = split_counters(64)
    calls = [
        lambda tiling, c: norm_matmul(x, modulation, w[..., :160], 1, tiling=tiling, counters=c, interpret=True),
        lambda tiling, c: norm_matmul(x, modulation, w, 2, geglu=True, tiling=tiling, counters=c, interpret=True),
        lambda tiling, c: norm_matmul(x, modulation, w, 0, rope=rope, tiling=tiling, counters=c, interpret=True),
        lambda tiling, c: matmul_residual(h, w_out, x, modulation, 1, tiling=tiling, counters=c, interpret=True),
    ]
    for call, splits in zip(calls, [4, 2, 4, 8]):
        expected, _ = call(whole, counters)
        got, counters = call(split(splits), counters)
        assert got.shape == expected.shape
        # float32 partials added in another order; a split left out moves outputs of order 1 by ~0.5
        np.testing.assert_allclose(got, expected, rtol=0, atol=2e-6)
        np.testing.assert_array_equal(counters, 0)


def test_split_k_needs_counters_and_shrinks_to_whole_steps():
    x, modulation, w, _ = operands(10, 160)
    with pytest.raises(ValueError, match=r"norm_plain: split-K \(splits = 2\) needs counters"):
        norm_matmul(x, modulation, w, 0, tiling=Tiling(block_k=16, splits=2), interpret=True)
    # 3 splits of 4 steps shrink to 1: the product runs whole, needing no counters
    np.testing.assert_array_equal(
        norm_matmul(x, modulation, w, 0, tiling=Tiling(block_k=16, splits=3), interpret=True),
        norm_matmul(x, modulation, w, 0, tiling=Tiling(block_k=16), interpret=True),
    )
    with pytest.raises(ValueError, match="splits must be at least 1, got 0"):
        norm_matmul(x, modulation, w, 0, tiling=Tiling(splits=0), interpret=True)
    with pytest.raises(ValueError, match=r"counters must be int32 \[T\] with T >= 5 output tiles, found int32 \(4,\)"):
        norm_matmul(x, modulation, w, 0, tiling=Tiling(block_k=16, splits=2), counters=split_counters(4), interpret=True)
    with pytest.raises(ValueError, match="tiling '32x' is not NxK"):
        Tiling.parse("32x")
    assert Tiling.parse("16x512s4w2k8") == Tiling(16, 512, num_warps=2, num_stages=4, splits=8)


def wide_heads_config():
    """The fixture config with heads of 32 (pallas_layers pairs 16 columns half a head apart)."""
    config = fixture_config(dtype="float32")
    return config.replace(
        vlm=dataclasses.replace(config.vlm, head_dim=32), expert=dataclasses.replace(config.expert, head_dim=32)
    )


@pytest.fixture(scope="module")
def models(random_model):
    """(xla, pallas_layers) fixture-size pi0.5 models (heads of 32) in the serving layout, every
    parameter random (the zero-initialised adaRMS Dense too, so a misplaced modulation would
    show)."""
    model = to_serving_layout(random_model(wide_heads_config(), scale=0.3))
    fused = set_attention(nnx.merge(*nnx.split(model)), "pallas_layers", interpret=True)
    return model, fused


def observation(config, batch=2):
    obs_keys = jax.random.split(jax.random.key(4), 3)
    obs = Observation.zeros(config, batch)
    images = {k: jax.random.uniform(key, v.shape, minval=-1, maxval=1) for key, (k, v) in zip(obs_keys, obs.images.items())}
    tokens = jax.random.randint(jax.random.key(9), obs.tokenized_prompt.shape, 0, config.vocab_size)
    return Observation(images, obs.image_masks, obs.state, tokens, obs.tokenized_prompt_mask)


def cached_outputs(model, time_per_token: bool, robot_state=None):
    """The velocity of a cached call against the prefill of `observation`; robot_state [2, A]
    is pi0's state token (pi0.5 takes none)."""
    config = model.config
    obs = observation(config)
    x = jax.random.normal(jax.random.key(1), (2, config.action_horizon, config.action_dim))
    t = jnp.linspace(0.1, 1.0, config.action_horizon)[None].repeat(2, 0) if time_per_token else jnp.array([0.3, 0.8])

    @nnx.jit
    def run(model):
        context = model.prefill(obs)
        return model.velocity(context, robot_state, x, t)

    return np.asarray(run(model))


@pytest.mark.parametrize("time_per_token", [True, False])
def test_pallas_layers_compute_the_cached_call_of_the_einsum_path(models, monkeypatch, time_per_token):
    """Per-token times (a rolling step's, modulation rows [B, T]) and one time per sample (an
    Euler step's, rows broadcast over the tokens): the velocity agrees with the XLA layers to
    float32 summation order, and the layers ran through the kernels, the q/k/v projection's
    and output projection's spare programs making the adaRMS modulations."""
    calls = []

    def counted(name):
        kernel = getattr(gemma, name)

        def call(*args, **kwargs):
            calls.append((name, kwargs.get("geglu", False), kwargs.get("spare") is not None))
            return kernel(*args, **kwargs)

        monkeypatch.setattr(gemma, name, call)

    counted("norm_matmul")
    counted("matmul_residual")
    model, fused = models
    expected = cached_outputs(model, time_per_token)
    got = cached_outputs(fused, time_per_token)
    # the layer body, traced once (XLA unrolls it)
    assert calls == [
        ("norm_matmul", False, True), ("matmul_residual", False, True), ("norm_matmul", True, False),
        ("matmul_residual", False, False),
    ]
    # velocity values up to ~30 at this weight scale
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


def test_pallas_layers_run_pi0s_plain_norms(random_model):
    """pi0's action expert (RMSNorm, no adaRMS; its state token among the suffix): the plain
    norms enter the kernels as (scale, 0, 1) modulation rows."""
    model = to_serving_layout(random_model(wide_heads_config().replace(pi05=False), scale=0.3))
    fused = set_attention(nnx.merge(*nnx.split(model)), "pallas_layers", interpret=True)
    robot_state = jnp.full((2, model.config.action_dim), 0.1)
    expected, got = (cached_outputs(m, True, robot_state) for m in (model, fused))
    assert np.abs(expected).max() > 1
    # velocity values up to ~10 at this weight scale
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


def test_pallas_layers_with_split_k_products_match_xla(models, monkeypatch):
    """Every product of the layers split over its inner dimension (the counters travel through
    the layers): the cached call still agrees with the XLA layers."""
    split = {"qkv": 4, "out": 8, "gate_up": 2, "down": 4}  # of 4, 16, 4 and 8 steps of 16
    for product, splits in split.items():
        monkeypatch.setitem(gemma.LAYER_TILINGS, product, Tiling(16, 16, splits=splits))
    used = []
    for name in ("norm_matmul", "matmul_residual"):
        kernel = getattr(gemma, name)

        def recorded(*args, kernel=kernel, **kwargs):
            used.append(kwargs["tiling"].splits)
            return kernel(*args, **kwargs)

        monkeypatch.setattr(gemma, name, recorded)
    model, fused = models
    np.testing.assert_allclose(cached_outputs(fused, True), cached_outputs(model, True), rtol=1e-4, atol=1e-4)
    assert used == [4, 8, 2, 4]  # the layer body, traced once


def test_pallas_layers_rolling_updates_from_a_modulation_table_match_xla(random_model):
    """rolling_step_table's path: modulations gathered per slot time plus per offset rows, the
    offsets changing, from a cold start; the pallas_layers actions and buffer track XLA's."""
    config = wide_heads_config().replace(offset_conditioning=True)
    model = to_serving_layout(random_model(config))
    fused = set_attention(nnx.merge(*nnx.split(model)), "pallas_layers", interpret=True)
    rolling = RollingConfig(5, 2)
    table = build_modulation_table(model, rolling, 0.1, 8)
    robot_state = jnp.full((1, config.action_dim), 0.1)

    @nnx.jit
    def steps(model):
        context = model.prefill(observation(config, batch=1))
        state, released = init_rolling_state(jax.random.key(0), 1, rolling, config.action_dim), []
        for p in (0, 3, 1, 4, 2, 0):
            actions, state = rolling_update(model, rolling, state, context, robot_state, jnp.array([p]), table=table)
            released.append(actions)
        return jnp.stack(released), state.x

    (expected, expected_x), (got, got_x) = steps(model), steps(fused)
    assert float(jnp.max(jnp.abs(expected))) > 0.5
    # float32 summation order, compounding over six updates (as the table against the dense
    # step in test_rolling); the pre-ffw norm given the pre-attention rows moves them by 0.03.
    np.testing.assert_allclose(got, expected, rtol=0, atol=2e-5)
    np.testing.assert_allclose(got_x, expected_x, rtol=0, atol=2e-5)


def test_pallas_layers_need_the_serving_layout_and_heads_of_32(random_model):
    model = set_attention(random_model(wide_heads_config()), "pallas_layers", interpret=True)
    with pytest.raises(ValueError, match="'pallas_layers' needs the serving layout"):
        cached_outputs(model, True)
    narrow = to_serving_layout(random_model(fixture_config(dtype="float32")))
    with pytest.raises(ValueError, match="needs a head dim of at least 32 .* found 16"):
        cached_outputs(set_attention(narrow, "pallas_layers", interpret=True), True)


def test_pallas_layers_with_fop_adapters_carry_the_modulation_rows_across_segments(random_model):
    """With FOP the layers run in segments cut after each adapter layer; each segment's last
    layer hands the next layer's pre-attention rows on through the carry, and the released
    actions track the XLA layers'."""
    from ravel_jax.config import FopConfig
    from ravel_jax.models.fop import FopObservation

    fop = FopConfig(widths=(8, 16), depths=(1, 1), image_size=32, layers=(0,), num_heads=4)
    config = wide_heads_config().replace(offset_conditioning=True, fop=fop)
    model = to_serving_layout(random_model(config, scale=0.3))
    fused = set_attention(nnx.merge(*nnx.split(model)), "pallas_layers", interpret=True)
    rolling = RollingConfig(5, 2)
    robot_state = jnp.full((1, config.action_dim), 0.1)
    fop_obs = FopObservation({k: jnp.full((1, 32, 32, 3), 0.25) for k in config.image_keys}, robot_state)

    @nnx.jit
    def step(model):
        context = model.prefill(observation(config, batch=1))
        state = init_rolling_state(jax.random.key(0), 1, rolling, config.action_dim)
        return rolling_update(model, rolling, state, context, robot_state, jnp.array([0.2]), fop_obs)[0]

    expected, got = step(model), step(fused)
    assert float(jnp.max(jnp.abs(expected))) > 0.1
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("pi05", [True, False])
def test_the_pallas_layers_step_lowers_for_an_h100_at_openpis_size(pi05):
    """The rolling step under pallas_layers at openpi's sizes (K = 10, h = 1), lowered for CUDA
    on the CPU under an abstract H100 (Pallas's Triton lowering reads the device's kind): the
    kernels' real tilings and blocks, which the interpreted tests at fixture size do not reach,
    give each of the 18 layers its six Triton kernels."""
    config = Pi0Config(pi05=pi05, action_horizon=10, max_token_len=200 if pi05 else 48, offset_conditioning=True)
    model = nnx.eval_shape(lambda: to_serving_layout(config.create(nnx.Rngs(0))))
    policy = RollingPolicy(model, RollingConfig(10, 1), "stacked", "pallas_layers", prefill_gemms="cublas")
    state = jax.eval_shape(lambda: policy.init_state(jax.random.key(0), 1))
    obs = jax.eval_shape(lambda: Observation.zeros(config, 1))
    context = jax.eval_shape(policy.encode_context, policy.params, obs)
    h100 = jax.sharding.AbstractDevice(device_kind="NVIDIA H100 80GB HBM3", num_cores=132, platform="cuda")
    with jax.sharding.use_abstract_mesh(jax.sharding.AbstractMesh((1,), ("x",), abstract_device=h100)):
        traced = policy.rolling_step.trace(
            policy.params, state, context, jax.ShapeDtypeStruct((1,), jnp.float32), obs.state
        )
        text = traced.lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("__gpu$xla.gpu.triton") == 6 * config.expert.depth
