"""pi0.5 against openpi's own outputs on the dummy-size fixture, and pi0 / pi0.5 at real sizes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ravel_jax.checkpoints.openpi import read_params
from ravel_jax.config import Pi0Config, fixture_config
from ravel_jax.errors import CheckpointError, CheckpointMismatchError
from ravel_jax.models.gemma import KVCache
from ravel_jax.models.pi0 import model_from_params, param_shapes
from ravel_jax.observation import Observation

F32_TOL = 1e-4
BF16_TOL = 5e-2
# The VLM side of the prefill (prefix_out, the final-normed output, and the KV cache) reaches
# |x| = 4-5, where one bfloat16 step is 0.03125. XLA 0.11 and openpi's XLA 0.5.3, and XLA's CPU
# code on different processors (AMD EPYC here, Intel Xeon before), round SigLIP's and Gemma's
# bf16 blocks differently, which leaves a few elements of each (of 104,448) two bf16 steps from
# openpi's arrays: measured on this machine, prefix_out 0.0625, kv_cache_v 0.051, kv_cache_k 0.047.
BF16_TOL_PREFIX = 2 * 0.03125
PREFIX_KEYS = ("prefix_out", "kv_cache_k", "kv_cache_v")


def fixture_observation(reference, config) -> Observation:
    return Observation.from_dict(
        {
            "image": {k: reference[f"image_{k}"] for k in config.image_keys},
            "image_mask": {k: reference[f"image_mask_{k}"] for k in config.image_keys},
            "state": reference["state"],
            "tokenized_prompt": reference["tokenized_prompt"],
            "tokenized_prompt_mask": reference["tokenized_prompt_mask"],
        }
    )


def model_outputs(model, obs, reference):
    """Every quantity reference.npz records, from one jitted call."""
    x_t, t = jnp.asarray(reference["vt_x_t"]), jnp.asarray(reference["vt_time"])
    actions = jnp.asarray(reference["actions"])
    noise = jnp.asarray(reference["sample_noise"])

    @nnx.jit
    def run(model):
        prefix_tokens, _, _ = model.embed_prefix(obs)
        context, prefix_out = model.encode_prefix(obs)
        suffix_tokens, _, _, cond = model.embed_suffix(obs.state, x_t, t)
        return {
            "prefix_tokens": prefix_tokens,
            "prefix_out": prefix_out,
            "kv_cache_k": context.kv_cache.k,
            "kv_cache_v": context.kv_cache.v,
            "suffix_tokens": suffix_tokens,
            "adarms_cond": cond,
            "v_t_cached": model.velocity(context, obs.state, x_t, t),
            "v_t_joint": model.velocity_joint(obs, x_t, t),
            "loss": model.compute_loss(jax.random.key(4000), obs, actions),
            "loss_recomputed": model.loss_at(
                obs, actions, jnp.asarray(reference["loss_noise"]), jnp.asarray(reference["loss_time"])
            ),
            "actions_10steps": model.sample_actions(None, obs, num_steps=10, noise=noise),
            "actions_1step": model.sample_actions(None, obs, num_steps=1, noise=noise),
        }

    return {k: np.asarray(v, np.float32) for k, v in run(model).items()}


@pytest.fixture(scope="module")
def params_f32(fixture_dir):
    """The fixture's training-form checkpoint; tests/test_checkpoints_openpi.py shows that the
    pure-dict form reads to a bitwise-identical tree."""
    return read_params(fixture_dir / "checkpoint" / "params", progress=False)


@pytest.fixture(scope="module")
def outputs_f32(params_f32, reference):
    config = fixture_config(dtype="float32")
    return model_outputs(model_from_params(config, params_f32), fixture_observation(reference, config), reference)


@pytest.fixture(scope="module")
def outputs_bf16(fixture_dir, reference):
    config = fixture_config(dtype="bfloat16")
    params = read_params(fixture_dir / "checkpoint" / "params", progress=False)
    return model_outputs(model_from_params(config, params), fixture_observation(reference, config), reference)


KEYS = [
    "prefix_tokens",
    "prefix_out",
    "kv_cache_k",
    "kv_cache_v",
    "suffix_tokens",
    "adarms_cond",
    "v_t_cached",
    "v_t_joint",
    "loss",
    "loss_recomputed",
    "actions_10steps",
    "actions_1step",
]


@pytest.mark.parametrize("key", KEYS)
def test_float32_matches_openpi(outputs_f32, reference, key):
    np.testing.assert_allclose(outputs_f32[key], reference[f"f32_{key}"], rtol=0, atol=F32_TOL)


@pytest.mark.parametrize("key", KEYS)
def test_bfloat16_matches_openpi(outputs_bf16, reference, key):
    tol = BF16_TOL_PREFIX if key in PREFIX_KEYS else BF16_TOL
    np.testing.assert_allclose(outputs_bf16[key], reference[key], rtol=0, atol=tol)


def test_float32_trajectory_endpoint(outputs_f32, reference):
    np.testing.assert_allclose(
        outputs_f32["actions_10steps"], reference["f32_trajectory_10steps"][-1], rtol=0, atol=F32_TOL
    )


def test_bf16_params_as_openpi_serves(fixture_dir, reference):
    """Every leaf cast to bf16 on restore, as openpi's policy loader does."""
    config = fixture_config(dtype="bfloat16")
    params = read_params(fixture_dir / "checkpoint" / "params", dtype=jnp.bfloat16, progress=False)
    assert {leaf.dtype for leaf in jax.tree.leaves(params)} == {jnp.dtype(jnp.bfloat16)}
    model = model_from_params(config, params)
    obs = fixture_observation(reference, config)
    noise = jnp.asarray(reference["sample_noise"])
    actions = nnx.jit(lambda m: m.sample_actions(None, obs, noise=noise))(model)
    np.testing.assert_allclose(
        np.asarray(actions), reference["policy_bf16params_actions_10steps"], rtol=0, atol=BF16_TOL
    )


def test_kv_cache_stacks_keys_then_values_with_or_without_a_layer_axis():
    # k, v [*L, B, S, K, H] with distinct values, so that any mix-up of the stacked axis shows.
    for lead in [(3,), ()]:
        shape = (*lead, 2, 5, 1, 4)
        k = jnp.arange(np.prod(shape), dtype=jnp.float32).reshape(shape)
        v = -1 - k
        cache = KVCache.stack(k, v)
        assert cache.kv.shape == (*lead, 2, 2, 5, 1, 4)
        np.testing.assert_array_equal(cache.k, k)
        np.testing.assert_array_equal(cache.v, v)
        np.testing.assert_array_equal(cache.kv[..., 0, :, :, :], k)


def test_per_token_time_equals_per_sample_time(params_f32, reference):
    """A [B, H] time with equal entries is the same computation as openpi's [B] time."""
    config = fixture_config(dtype="float32")
    model = model_from_params(config, params_f32)
    obs = fixture_observation(reference, config)
    x_t, t = jnp.asarray(reference["vt_x_t"]), jnp.asarray(reference["vt_time"])
    per_token = jnp.broadcast_to(t[:, None], x_t.shape[:2])

    @nnx.jit
    def both(model):
        context = model.prefill(obs)
        return model.velocity(context, obs.state, x_t, t), model.velocity(context, obs.state, x_t, per_token)

    v_sample, v_token = both(model)
    np.testing.assert_array_equal(np.asarray(v_sample), np.asarray(v_token))


def _count(tree) -> int:
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(tree))


@pytest.mark.parametrize("pi05, expected", [(True, 3_353_433_872), (False, 3_238_048_528)])
def test_parameter_count_at_openpi_sizes(pi05, expected):
    assert _count(param_shapes(Pi0Config(pi05=pi05))) == expected


def _reference_listing(fixture_dir, title_fragment: str) -> dict[str, tuple[int, ...]]:
    """One section of params_openpi_reference_sizes.txt as {path: shape}."""
    sections: dict[str, dict[str, tuple[int, ...]]] = {}
    current = None
    for line in (fixture_dir / "params_openpi_reference_sizes.txt").read_text().splitlines():
        if line.startswith("## ") and "total parameters" not in line:
            current = sections.setdefault(line, {})
        elif current is not None and line and not line.startswith("#"):
            path, shape, _ = line.split("\t")
            current[path] = tuple(int(x) for x in shape.strip("()").split(",") if x.strip())
    (match,) = [v for k, v in sections.items() if title_fragment in k]
    return match


def _flat_shapes(tree, prefix=""):
    out = {}
    for key, value in tree.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flat_shapes(value, path + "/"))
        else:
            out[path] = tuple(value.shape)
    return out


def test_parameter_tree_equals_openpi_listing_at_real_sizes(fixture_dir):
    listing = _reference_listing(fixture_dir, "production size")
    ours = _flat_shapes(param_shapes(Pi0Config(pi05=True)))
    assert ours == listing


def test_parameter_tree_equals_openpi_listing_dummy_full_siglip(fixture_dir):
    listing = _reference_listing(fixture_dir, "WITHOUT the fixture's size reductions")
    config = Pi0Config.from_variants("dummy", "dummy", "So400m/14", action_horizon=10, max_token_len=48)
    assert _flat_shapes(param_shapes(config)) == listing


def test_wrong_shape_names_path_and_both_shapes(params_f32):
    config = fixture_config(dtype="float32")
    bad = jax.tree.map(lambda x: x, params_f32)
    bad["PaliGemma"]["llm"]["layers"]["attn"]["q_einsum"]["w"] = jnp.zeros((4, 8, 32, 16))
    with pytest.raises(CheckpointMismatchError) as error:
        model_from_params(config, bad)
    assert "PaliGemma/llm/layers/attn/q_einsum/w: expected (4, 8, 64, 16), found (4, 8, 32, 16)" in str(error.value)


def test_pi0_checkpoint_into_pi05_model_is_refused(params_f32):
    config = fixture_config(dtype="float32", pi05=False)
    with pytest.raises(CheckpointError, match="pi0"):
        model_from_params(config, params_f32)


def test_pi0_kind_runs_and_state_token_matters():
    """pi0: a state token in its own attention block; its outputs depend on the state."""
    config = fixture_config(dtype="float32", pi05=False, vision=fixture_config().vision)
    model = config.create(nnx.Rngs(1))
    obs = Observation.zeros(config, 2)
    noise = jax.random.normal(jax.random.key(0), (2, config.action_horizon, config.action_dim))

    @nnx.jit
    def run(model, state):
        context = model.prefill(obs)
        t = jnp.full((2,), 0.7)
        per_token = jnp.full((2, config.action_horizon), 0.7)
        return (
            model.velocity(context, state, noise, t),
            model.velocity(context, state, noise, per_token),
            model.denoise(context, state, noise, num_steps=3),
        )

    v_sample, v_token, actions = run(model, obs.state)
    v_moved, _, _ = run(model, obs.state + 1.0)
    assert actions.shape == (2, config.action_horizon, config.action_dim)
    np.testing.assert_array_equal(np.asarray(v_sample), np.asarray(v_token))
    assert float(jnp.max(jnp.abs(v_moved - v_sample))) > 1e-3
    loss = nnx.jit(lambda m: m.compute_loss(jax.random.key(0), obs, noise))(model)
    assert loss.shape == (2, config.action_horizon) and bool(jnp.all(jnp.isfinite(loss)))
