"""The rolling buffer: cold start, steady state, Euler equivalence, offsets, relative mode, tracing."""

import dataclasses
import types
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ravel_jax import flow
from ravel_jax.config import GEMMA_VARIANTS, fixture_config
from ravel_jax.models.pi0 import PrefixContext
from ravel_jax.models.prefix_attention import Tiling as PrefixTiling
from ravel_jax.observation import Observation
from ravel_jax.rolling import (
    RollingConfig,
    RollingPolicy,
    default_prefill_gemms,
    init_rolling_state,
    rebase,
    rolling_update,
    temporal_offset,
)

A = 4


class FieldModel:
    """A stand-in action expert with a known, per-token velocity field v(x, t)."""

    def __init__(self):
        self.calls = []

    @staticmethod
    def field(x, t):
        return np.sin(3.0 * x) + 0.5 * t[..., None] - 0.2

    def velocity(self, context, state, x_t, time, offset=None):
        self.calls.append(np.asarray(time))
        return jnp.sin(3.0 * x_t) + 0.5 * time[..., None] - 0.2


def run_buffer(config, steps, state_fn=lambda step: jnp.zeros((1, A)), model=None):
    model = model or FieldModel()
    state = init_rolling_state(jax.random.key(0), 1, config, A, state_fn(0))
    initial = np.asarray(state.x)
    released, counts, fresh = [], [], [initial[0]]
    for step in range(steps):
        counts.append(int(state.updates[0, 0]) + 1)
        actions, state = rolling_update(model, config, state, None, state_fn(step), None)
        released.append(np.asarray(actions[0]))
        fresh.append(np.asarray(state.x[0, -1]))
    return released, counts, fresh, state, model


def test_cold_start_ramp_and_steady_state_update_counts():
    config = RollingConfig(num_slots=5, actions_per_slot=2)
    _, counts, _, state, _ = run_buffer(config, 9)
    assert counts == [1, 2, 3, 4, 5, 5, 5, 5, 5]
    np.testing.assert_array_equal(np.asarray(state.updates[0]), [4, 3, 2, 1, 0])


def test_slot_profile_is_the_papers_mapped_to_openpi_time():
    """Slot k sits at tau_k = 1 - k/K, i.e. openpi t_k = k/K, and moves to t_{k-1}."""
    config = RollingConfig(num_slots=4)
    _, _, _, state, model = run_buffer(config, 3)
    tau = 1.0 - np.arange(1, 5) / 4
    np.testing.assert_allclose(np.asarray(state.time[0]), flow.paper_tau_to_t(tau), rtol=0, atol=0)
    np.testing.assert_array_equal(model.calls[0][0], np.ones(4))  # cold start: all noise
    np.testing.assert_array_equal(model.calls[2][0], config.steady_times())


def test_buffer_equals_explicit_per_slot_euler_integration():
    """Each action, integrated alone with the times it visits, lands where the buffer releases it."""
    k, h = 4, 2
    config = RollingConfig(num_slots=k, actions_per_slot=h)
    released, _, fresh, _, _ = run_buffer(config, 10)
    targets = config.slot_targets()
    for step, actions in enumerate(released):
        # The action released at `step` entered as slot `step` (cold start) or at slot K later.
        entered = 0 if step < k else step - k + 1
        x = (fresh[0][step] if step < k else fresh[entered]).astype(np.float64)
        t = 1.0
        slot = step if step < k else k - 1
        for landing in targets[: slot + 1][::-1]:
            x = x + (landing - t) * FieldModel.field(x, np.full(h, t))
            t = landing
        np.testing.assert_allclose(actions, x, rtol=0, atol=2e-6)


def test_relative_mode_with_still_state_releases_the_absolute_targets():
    """A still state: the buffer runs exactly as in absolute mode (no rebase shift), and each
    released relative action leaves as the absolute target, plus the state on relative dims."""
    still = lambda step: jnp.full((1, A), 0.37)
    absolute = run_buffer(RollingConfig(num_slots=3), 7, still)[0]
    relative = run_buffer(RollingConfig(num_slots=3, relative_dims=(True, True, False)), 7, still)[0]
    shift = np.array([0.37, 0.37, 0.0, 0.0], np.float32)
    for a, b in zip(absolute, relative):
        np.testing.assert_array_equal(b, a + shift)


def test_rebase_keeps_absolute_clean_target_and_noise():
    """x = t eps + (1 - t)(a_abs - s): rebasing from s_old to s_new changes only the s term."""
    rng = np.random.default_rng(0)
    eps, a_abs = rng.normal(size=(1, 3, 1, A)), rng.normal(size=(1, 3, 1, A))
    t = np.array([[1 / 3, 2 / 3, 1.0]])
    s_old, s_new = rng.normal(size=(1, A)), rng.normal(size=(1, A))
    mask = np.array([1.0, 1.0, 0.0, 0.0])
    def noisy(s):
        rel = a_abs - (mask * s)[:, None, None, :]
        return t[..., None, None] * eps + (1 - t[..., None, None]) * rel
    moved = rebase(jnp.asarray(noisy(s_old)), jnp.asarray(t), jnp.asarray(mask), jnp.asarray(s_old), jnp.asarray(s_new))
    np.testing.assert_allclose(np.asarray(moved), noisy(s_new), rtol=0, atol=1e-6)


def test_temporal_offset():
    np.testing.assert_allclose(np.asarray(temporal_offset(jnp.arange(3), 10, 0.05)), [0.05, 0.15, 0.25])


# -- with the tiny pi0.5 --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def models():
    """The fixture-size pi0.5 (random weights) and the same weights with an offset encoder."""
    base_config = fixture_config(dtype="float32")
    offset_config = base_config.replace(offset_conditioning=True)
    offset_model = offset_config.create(nnx.Rngs(3))
    params = nnx.to_pure_dict(nnx.state(offset_model, nnx.Param))
    base_params = {k: v for k, v in params.items() if not k.startswith("offset_")}
    base_model = nnx.eval_shape(lambda: base_config.create(nnx.Rngs(0)))
    state = nnx.state(base_model, nnx.Param)
    nnx.replace_by_pure_dict(state, base_params)
    nnx.update(base_model, state)
    return base_model, offset_model


def random_observation(config, seed):
    obs = Observation.zeros(config, 1)
    keys = jax.random.split(jax.random.key(seed), len(config.image_keys) + 1)
    images = {
        k: jax.random.uniform(r, v.shape, minval=-1, maxval=1)
        for (k, v), r in zip(obs.images.items(), keys)
    }
    tokens = jax.random.randint(keys[-1], obs.tokenized_prompt.shape, 0, config.vocab_size)
    state = jax.random.uniform(jax.random.fold_in(keys[-1], 1), obs.state.shape, minval=-1, maxval=1)
    return Observation(images, obs.image_masks, state, tokens, obs.tokenized_prompt_mask)


def test_offset_encoder_at_init_changes_nothing_bitwise(models):
    base, with_offset = models
    config = base.config
    obs = random_observation(config, 1)
    x = jax.random.normal(jax.random.key(2), (1, config.action_horizon, config.action_dim))
    t = jnp.linspace(0.1, 1.0, config.action_horizon)[None]

    @nnx.jit
    def velocities(base, with_offset):
        context = base.prefill(obs)
        return (
            base.velocity(context, None, x, t),
            with_offset.velocity(context, None, x, t, jnp.array([0.3])),
        )

    v_base, v_offset = velocities(base, with_offset)
    np.testing.assert_array_equal(np.asarray(v_base), np.asarray(v_offset))


def test_one_offset_per_sample_conditions_every_token_alike(random_model):
    """An offset [B] with a time per token [B, H] adds the sample's offset embedding to every
    token's conditioning, as the offset given per token does."""
    config = dataclasses.replace(fixture_config(dtype="float32"), offset_conditioning=True)
    model = random_model(config, scale=0.3)
    x = jax.random.normal(jax.random.key(2), (2, config.action_horizon, config.action_dim))
    t = jax.random.uniform(jax.random.key(3), (2, config.action_horizon))
    offset = jnp.array([0.3, -0.7])

    @nnx.jit
    def conds(model):
        per_sample = model.embed_suffix(None, x, t, offset)[3]
        per_token = model.embed_suffix(None, x, t, jnp.broadcast_to(offset[:, None], t.shape))[3]
        expected = model.time_conditioning(t) + model.offset_embedding(offset)[:, None, :]
        return per_sample, per_token, expected, model.time_conditioning(t)

    per_sample, per_token, expected, time_only = (np.asarray(a) for a in conds(model))
    np.testing.assert_array_equal(per_sample, per_token)
    np.testing.assert_allclose(per_sample, expected, rtol=0, atol=1e-5)
    assert np.abs(per_sample - time_only).max() > 0.1  # the offset moves the conditioning


def test_rolling_step_traces_once_over_100_steps(models):
    _, model = models
    config = model.config
    policy = RollingPolicy(model, RollingConfig(num_slots=5, actions_per_slot=2))
    state = policy.init_state(jax.random.key(0), 1)
    contexts = [policy.encode_context(policy.params, random_observation(config, s)) for s in range(3)]
    for step in range(100):
        context = contexts[(step // 7) % 3]
        delta = temporal_offset(jnp.array([step % 7]), 5, 0.1)
        robot_state = jnp.full((1, config.action_dim), step * 0.01)
        actions, state = policy.rolling_step(policy.params, state, context, delta, robot_state)
    assert actions.shape == (1, 2, config.action_dim)
    assert policy.rolling_step._cache_size() == 1
    assert policy.encode_context._cache_size() == 1
    np.testing.assert_array_equal(np.asarray(state.updates[0]), [4, 3, 2, 1, 0])


def test_encode_context_is_two_executables_with_the_one_program_prefills_values(models):
    """From Python the prefill runs SigLIP's executable, then the LLM's over its image tokens:
    the context is the one-program prefill's bit for bit, each stage compiles once, SigLIP's
    reads its own parameters and the images alone, and the LLM stage refuses image tokens that
    do not match the cameras."""
    _, model = models
    policy = RollingPolicy(model, RollingConfig(num_slots=5, actions_per_slot=2))
    prefill = policy.encode_context
    for seed in range(2):
        obs = random_observation(model.config, seed)
        for got, expected in zip(jax.tree.leaves(prefill(policy.params, obs)), jax.tree.leaves(prefill.whole(policy.params, obs)), strict=True):
            np.testing.assert_array_equal(np.asarray(got), np.asarray(expected))
    assert prefill.images._cache_size() == 1 and prefill.layers._cache_size() == 1
    tokens = prefill.image_tokens(policy.params, obs)
    assert len(tokens) == len(model.config.image_keys)
    # The images stage's arguments: SigLIP's parameters and the cameras' images, nothing else.
    siglip_params, images = prefill.image_inputs(policy.params, obs)
    expected = jax.tree.leaves(policy.params["PaliGemma"]["img"])
    assert all(a is b for a, b in zip(jax.tree.leaves(siglip_params), expected, strict=True))
    assert len(images) == len(model.config.image_keys)
    with pytest.raises(ValueError, match=r"SigLIP's parameters \(params\['PaliGemma'\]\['img'\]\) must have \d+ arrays"):
        prefill.images({"only": siglip_params["embedding"]}, images)
    renamed = {f"leaf_{i}": leaf for i, leaf in enumerate(jax.tree.leaves(siglip_params))}  # as many arrays
    with pytest.raises(ValueError, match=r"in the structure of this policy's; got a tree of \d+"):
        prefill.images(renamed, images)
    with pytest.raises(ValueError, match=r"image_tokens: expected one array per camera \('base_0_rgb'.*found 2"):
        prefill.layers(policy.params, obs, tokens[:2])


def test_synchronous_chunk_is_k_rolling_steps_with_offsets_0_to_k_minus_1(random_model):
    """The chunk's updates (modulations from a table built in the call) are the dense rolling
    steps at delta = p / K + delta0, p = 0..K-1 (every parameter random, the offset encoder too,
    so a wrong offset or slot row would show)."""
    config = fixture_config(dtype="float32", offset_conditioning=True)
    policy = RollingPolicy(random_model(config), RollingConfig(num_slots=5, actions_per_slot=2))
    obs = random_observation(config, 4)
    chunk, after = policy.synchronous_chunk(policy.params, policy.init_state(jax.random.key(1), 1), obs, 0.1)
    assert chunk.shape == (1, 5, 2, config.action_dim)

    state = policy.init_state(jax.random.key(1), 1)
    context = policy.encode_context(policy.params, obs)
    for p in range(5):
        delta = temporal_offset(jnp.array([p]), 5, 0.1)
        actions, state = policy.rolling_step(policy.params, state, context, delta, obs.state)
        assert float(jnp.max(jnp.abs(actions))) > 0.5
        np.testing.assert_allclose(np.asarray(chunk[:, p]), np.asarray(actions), rtol=0, atol=2e-5)
    np.testing.assert_allclose(np.asarray(after.x), np.asarray(state.x), rtol=0, atol=2e-5)


def test_denoise_is_euler_steps_of_the_dense_velocity(random_model):
    """pi0.5's denoise (every step's modulations from one batched GEMM) equals Euler steps of
    velocity computing each step's modulation itself."""
    config = fixture_config(dtype="float32")
    model = random_model(config)
    obs = random_observation(config, 2)
    noise = jax.random.normal(jax.random.key(3), (1, config.action_horizon, config.action_dim))

    @nnx.jit
    def both(model):
        context = model.prefill(obs)
        x = noise
        for t in flow.euler_times(4):
            x = x - 0.25 * model.velocity(context, obs.state, x, jnp.full((1,), t))
        return model.denoise(context, obs.state, noise, num_steps=4), x

    ours, expected = both(model)
    assert float(jnp.max(jnp.abs(expected - noise))) > 0.5
    np.testing.assert_allclose(np.asarray(ours), np.asarray(expected), rtol=0, atol=2e-5)


def test_full_denoise_baseline_is_k_euler_steps(models):
    base, _ = models
    policy = RollingPolicy(base, RollingConfig(num_slots=10))
    obs = random_observation(base.config, 5)
    noise = jax.random.normal(jax.random.key(6), (1, 10, base.config.action_dim))
    expected = nnx.jit(lambda m: m.sample_actions(None, obs, num_steps=10, noise=noise))(base)
    np.testing.assert_allclose(
        np.asarray(policy.full_denoise_chunk(policy.params, obs, noise)), np.asarray(expected), rtol=0, atol=1e-6
    )
    # A model of relative actions: the same chunk, returned as absolute targets.
    relative = RollingPolicy(base, RollingConfig(num_slots=10, relative_dims=(True, False, True)))
    mask = np.zeros(base.config.action_dim)
    mask[[0, 2]] = 1.0
    shift = np.asarray(obs.state) * mask
    assert np.abs(shift).max() > 0.1
    np.testing.assert_allclose(
        np.asarray(relative.full_denoise_chunk(relative.params, obs, noise)),
        np.asarray(expected) + shift[:, None, :], rtol=0, atol=1e-6,
    )


def test_params_of_another_structure_are_refused(models):
    base, _ = models
    policy = RollingPolicy(base, RollingConfig(num_slots=10))
    params = dict(policy.params)
    del params["action_out_proj"]
    with pytest.raises(ValueError, match=r"structure of this policy's params .* got \d+ arrays"):
        policy.full_denoise_chunk(params, random_observation(base.config, 0), None)


class _FakeGpu(NamedTuple):
    device_kind: str
    compute_capability: str
    platform: str = "gpu"


def test_prefill_gemms_is_checked_and_defaults_by_layout_card_and_widths(models):
    base, _ = models
    with pytest.raises(ValueError, match=r"prefill_gemms must be one of \('cublas', 'autotuned', 'cublas_geglu'\), got 'triton'"):
        RollingPolicy(base, RollingConfig(num_slots=10), prefill_gemms="triton")
    vlm = GEMMA_VARIANTS["gemma_2b"]
    h100, a100 = _FakeGpu("NVIDIA H100 80GB HBM3", "9.0"), _FakeGpu("NVIDIA A100-SXM4-80GB", "8.0")
    b200, cpu = _FakeGpu("NVIDIA B200", "10.0"), jax.devices("cpu")[0]
    defaults = [default_prefill_gemms("serving", vlm, d) for d in (h100, a100, b200, cpu)]
    assert defaults == ["cublas_geglu", "cublas", "cublas", "cublas"]
    assert default_prefill_gemms("stacked", vlm, h100) == "autotuned"
    # A width the kernel's tiling does not divide keeps cuBLAS's GEMM and XLA's GeGLU.
    assert default_prefill_gemms("serving", dataclasses.replace(vlm, mlp_dim=16400), h100) == "cublas"
    assert RollingPolicy(base, RollingConfig(num_slots=10)).prefill_gemms == "autotuned"
    assert RollingPolicy(base, RollingConfig(num_slots=10), "serving").prefill_gemms == "cublas"  # on the CPU


def test_prefill_attention_is_checked_and_xla_unless_asked(models):
    base, _ = models
    with pytest.raises(ValueError, match=r"prefill_attention must be one of \('xla', 'mosaic'\), got 'flash'"):
        RollingPolicy(base, RollingConfig(num_slots=10), prefill_attention="flash")
    assert RollingPolicy(base, RollingConfig(num_slots=10), "serving").prefill_attention == "xla"
    assert base.PaliGemma.llm.layers.attn.prefix_tiling is None
    with pytest.raises(ValueError, match="1 KV heads of dim 16"):  # the fixture's VLM
        RollingPolicy(base, RollingConfig(num_slots=10), "serving", prefill_attention="mosaic")
    given = nnx.merge(*nnx.split(base))
    given.PaliGemma.llm.layers.attn.prefix_tiling = PrefixTiling()  # as use_prefix_attention sets it
    with pytest.raises(ValueError, match="already runs the prefill's attention kernel"):
        RollingPolicy(given, RollingConfig(num_slots=10), "serving")


def test_prefill_with_compiler_options_inlines_into_an_enclosing_jit(models):
    """jax refuses compiler options on a nested jit; encode_context traced inside another jit
    runs as plain code and gives what the Python call (its own executable, compiled with the
    cuBLAS options, which change nothing on the CPU) gives."""
    base, _ = models
    policy = RollingPolicy(base, RollingConfig(num_slots=10), prefill_gemms="cublas")
    obs = random_observation(base.config, 2)
    direct = policy.encode_context(policy.params, obs)
    inlined = jax.jit(policy.encode_context)(policy.params, obs)
    assert jax.tree.structure(direct) == jax.tree.structure(inlined)
    for a, b in zip(jax.tree.leaves(direct), jax.tree.leaves(inlined)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_horizon_mismatch_is_refused(models):
    base, _ = models
    with pytest.raises(ValueError, match="must equal the model's action_horizon = 10"):
        RollingPolicy(base, RollingConfig(num_slots=4, actions_per_slot=2))


def test_rolling_step_reads_the_current_observation_through_fop():
    """With FOP on, rolling_step takes the current observation; with the gates opened, a
    different current image changes the released action (and nothing retraces)."""
    from ravel_jax.config import FopConfig
    from ravel_jax.errors import ObservationError
    from ravel_jax.models.fop import FopObservation

    fop = FopConfig(widths=(8, 16), depths=(1, 1), image_size=32, layers=(1,), num_heads=4)
    config = fixture_config(dtype="float32", offset_conditioning=True, fop=fop)
    policy = RollingPolicy(config.create(nnx.Rngs(7)), RollingConfig(num_slots=5, actions_per_slot=2))
    gate = policy.params["fop"]["adapters"]["gate"]
    policy.params["fop"]["adapters"]["gate"] = jnp.full_like(gate, 0.5)
    context = policy.encode_context(policy.params, random_observation(config, 1))
    delta, robot_state = temporal_offset(jnp.array([2]), 5), jnp.zeros((1, config.action_dim))

    def step(image_value):
        images = {k: jnp.full((1, 32, 32, 3), image_value) for k in config.image_keys}
        fop_obs = FopObservation(images, robot_state)
        state = policy.init_state(jax.random.key(0), 1)
        return policy.rolling_step(policy.params, state, context, delta, robot_state, fop_obs)[0]

    a, b = step(-0.5), step(0.5)
    assert float(jnp.max(jnp.abs(a - b))) > 1e-4
    assert policy.rolling_step._cache_size() == 1
    with pytest.raises(ObservationError):
        policy.rolling_step(policy.params, policy.init_state(jax.random.key(0), 1), context, delta, robot_state)


@pytest.mark.parametrize("layout", ["stacked", "serving"])
def test_modulation_table_step_equals_the_dense_step(layout, random_model):
    """From a cold start through steady state, with changing offsets and contexts, the table
    step releases the dense step's actions (f32: the Dense split into its time and offset
    parts sums in another order) and traces once."""
    config = fixture_config(dtype="float32", offset_conditioning=True)
    policy = RollingPolicy(random_model(config), RollingConfig(5, 2), layout)
    contexts = [policy.encode_context(policy.params, random_observation(config, s)) for s in range(2)]
    table = policy.modulation_table(policy.params, 0.1, 8)
    assert table.max_offset == 8
    assert table.by_time.pre_attention.shape == (config.expert.depth, 5, 3 * config.expert.width)
    dense = policy.init_state(jax.random.key(0), 1)
    tabled = policy.init_state(jax.random.key(0), 1)
    for step in range(12):
        p, context = step % 9, contexts[(step // 4) % 2]
        robot_state = jnp.full((1, config.action_dim), 0.02 * step)
        a, dense = policy.rolling_step(policy.params, dense, context, temporal_offset(jnp.array([p]), 5, 0.1), robot_state)
        b, tabled = policy.rolling_step_table(policy.params, table, tabled, context, jnp.array([p], jnp.int32), robot_state)
        assert float(jnp.max(jnp.abs(a))) > 0.5
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=2e-5)
    np.testing.assert_allclose(np.asarray(tabled.x), np.asarray(dense.x), rtol=0, atol=2e-5)
    assert policy.rolling_step_table._cache_size() == 1
    # Another delta0 is another table, not a retrace; its rows are the offsets it names.
    other = policy.modulation_table(policy.params, 0.3, 8)
    assert policy.modulation_table._cache_size() == 1
    np.testing.assert_allclose(
        np.asarray(other.by_offset.final[0]), np.asarray(table.by_offset.final[1]), rtol=0, atol=1e-6
    )


def test_modulation_table_without_offsets_and_its_nan_for_what_it_lacks(random_model):
    config = fixture_config(dtype="float32")
    policy = RollingPolicy(random_model(config), RollingConfig(5, 2))
    context = policy.encode_context(policy.params, random_observation(config, 3))
    table = policy.modulation_table(policy.params, 0.0, 8)
    assert table.by_offset is None and table.max_offset is None
    robot_state = jnp.zeros((1, config.action_dim))
    a, _ = policy.rolling_step(policy.params, policy.init_state(jax.random.key(1), 1), context, None, robot_state)
    b, state = policy.rolling_step_table(policy.params, table, policy.init_state(jax.random.key(1), 1), context, None, robot_state)
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=2e-5)
    # A slot time off the grid k / K has no row: NaN, not a neighbour's row.
    off_grid = dataclasses.replace(state, time=state.time.at[0, 1].set(0.45))
    c, _ = policy.rolling_step_table(policy.params, table, off_grid, context, None, robot_state)
    assert np.isnan(np.asarray(c)).all()
    with pytest.raises(ValueError, match="no offset rows"):
        policy.rolling_step_table(policy.params, table, state, context, jnp.array([1]), robot_state)


def test_modulation_table_offsets_outside_its_rows_give_nan(random_model):
    config = fixture_config(dtype="float32", offset_conditioning=True)
    policy = RollingPolicy(random_model(config), RollingConfig(5, 2))
    context = policy.encode_context(policy.params, random_observation(config, 3))
    table = policy.modulation_table(policy.params, 0.0, 4)
    robot_state = jnp.zeros((1, config.action_dim))
    for p, finite in ((4, True), (5, False), (-1, False)):
        state = policy.init_state(jax.random.key(1), 1)
        actions, _ = policy.rolling_step_table(policy.params, table, state, context, jnp.array([p], jnp.int32), robot_state)
        assert np.isfinite(np.asarray(actions)).all() == finite, p
    with pytest.raises(ValueError, match="give the whole-step offset p"):
        policy.rolling_step_table(policy.params, table, policy.init_state(jax.random.key(1), 1), context, None, robot_state)


def test_modulation_table_needs_pi05_and_max_offset_with_offsets(models):
    from ravel_jax.rolling import build_modulation_table

    pi0 = fixture_config(dtype="float32", pi05=False).create(nnx.Rngs(0))
    with pytest.raises(ValueError, match="needs pi0.5"):
        build_modulation_table(pi0, RollingConfig(5, 2))
    base, with_offset = models
    with pytest.raises(ValueError, match="max_offset is needed exactly when"):
        build_modulation_table(with_offset, RollingConfig(5, 2))
    with pytest.raises(ValueError, match="max_offset is needed exactly when"):
        build_modulation_table(base, RollingConfig(5, 2), max_offset=3)


@pytest.mark.parametrize(
    "variant,layout", [("pi05", "serving"), ("pi0", "serving"), ("fop", "stacked")]
)
def test_step_params_run_every_function_after_the_prefill_as_the_whole_params_do(variant, layout, random_model):
    """step_params leaves out SigLIP, the embedding and the VLM expert (here pi0.5 with
    offsets, pi0 with its state token, and FOP), and each function after the prefill gives
    bit for bit what the whole params give; the prefill refuses it."""
    from ravel_jax.config import FopConfig
    from ravel_jax.models.fop import FopObservation

    fop = FopConfig(widths=(8, 16), depths=(1, 1), image_size=32, layers=(1,), num_heads=4)
    config = {
        "pi05": fixture_config(dtype="float32", offset_conditioning=True),
        "pi0": fixture_config(dtype="float32").replace(pi05=False),
        "fop": fixture_config(dtype="float32", offset_conditioning=True, fop=fop),
    }[variant]
    policy = RollingPolicy(random_model(config), RollingConfig(num_slots=5, actions_per_slot=2), layout)
    params = policy.params
    step_params = policy.step_params(params)
    kept = {jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_flatten_with_path(step_params)[0]}
    assert not any("'img'" in p or "'embedder'" in p or "_1'" not in p and "'llm'" in p for p in kept)
    assert any("'fop'" in p for p in kept) == (variant == "fop")
    assert 0 < len(kept) < len(jax.tree.leaves(params))
    obs = random_observation(config, 1)
    context = policy.encode_context(params, obs)
    offset = temporal_offset(jnp.array([2]), 5) if config.offset_conditioning else None
    fop_obs = None
    if variant == "fop":
        images = {k: jnp.full((1, 32, 32, 3), 0.25) for k in config.image_keys}
        fop_obs = FopObservation(images, obs.state)
    state = policy.init_state(jax.random.key(0), 1)
    noise = jax.random.normal(jax.random.key(5), (1, config.action_horizon, config.action_dim))
    runs = {}
    for name, tree in (("whole", params), ("step", step_params)):
        step = policy.rolling_step(tree, jax.tree.map(jnp.copy, state), context, offset, obs.state, fop_obs)
        runs[name] = list(step)
        if variant != "fop":  # (the chunks take no current observation)
            runs[name].append(policy.denoise_chunk(tree, context, obs.state, noise))
            runs[name].append(policy.synchronous_updates(tree, jax.tree.map(jnp.copy, state), context, obs.state, 0.0))
        if config.pi05:
            table = policy.modulation_table(tree, 0.0, 4)
            p = jnp.array([2]) if config.offset_conditioning else None
            runs[name].append(policy.rolling_step_table(tree, table, jax.tree.map(jnp.copy, state), context, p, obs.state, fop_obs))
    whole, part = (jax.tree.leaves(runs[name]) for name in ("whole", "step"))
    assert len(whole) == len(part) > 3
    for a, b in zip(whole, part):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):  # the states' noise keys
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match=rf"structure of this policy's params .* got {len(kept)} arrays"):
        policy.encode_context(step_params, obs)


def test_a_cached_call_that_read_a_left_out_leaf_fails_its_trace(models, monkeypatch):
    """The leaves step_params leaves out enter the model as stand-ins: were the rule to leave
    out a leaf that the step reads, the step would fail naming it, not run on something else."""
    import ravel_jax.rolling as rolling_module

    base, _ = models
    rule = rolling_module.prefill_only
    monkeypatch.setattr(rolling_module, "prefill_only", lambda path: rule(path) or path[0] == "action_in_proj")
    policy = RollingPolicy(base, RollingConfig(num_slots=10))
    obs = random_observation(base.config, 0)
    context = policy.encode_context(policy.params, obs)
    with pytest.raises(ValueError, match=r"parameter \['action_in_proj'\]\['(kernel|bias)'\] is not in step_params"):
        policy.rolling_step(policy.step_params(policy.params), policy.init_state(jax.random.key(0), 1), context, None, obs.state)
    with pytest.raises(ValueError, match=r"or of its step_params \(\d+ arrays\); got 3 arrays"):
        policy.rolling_step({"a": 1, "b": 2, "c": 3}, policy.init_state(jax.random.key(0), 1), context, None, obs.state)
