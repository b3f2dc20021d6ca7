"""The streaming-aligned objective (ravel_jax/training/objective.py) on a tiny pi0.5."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from ravel_jax.config import FopConfig, fixture_config
from ravel_jax.models.fop import FopObservation
from ravel_jax.policy import bundled_checkpoint
from ravel_jax.observation import Observation
from ravel_jax.rolling import temporal_offset
from ravel_jax.training.objective import (
    ObjectiveConfig,
    StreamingBatch,
    offset_velocities,
    profile_times,
    streaming_loss_at,
)
from ravel_jax.training.checkpoint import initial_params
from ravel_jax.training.state import ModelBinder, split_params

B, P, K, SLOT, A = 2, 3, 5, 2, 32


@pytest.fixture(scope="module")
def model():
    config = fixture_config(offset_conditioning=True, dtype="float32", image_keys=("base_0_rgb",))
    params = initial_params(config, bundled_checkpoint())
    flat = traverse_util.flatten_dict(params, sep="/")
    # The offset MLP's last layer starts at zero; perturb it so the offset changes the output.
    kernel = flat["offset_mlp_out/kernel"]
    flat["offset_mlp_out/kernel"] = 0.5 * jax.random.normal(jax.random.key(7), kernel.shape)
    return ModelBinder(config).bind(traverse_util.unflatten_dict(flat, sep="/"))


@pytest.fixture(scope="module")
def jitted(model):
    """Jitted prefill and velocity, shared by the tests (one compile each)."""
    return jax.jit(model.prefill), jax.jit(model.velocity)


def _batch(config, mask):
    keys = jax.random.split(jax.random.key(3), 3)
    obs = Observation.zeros(config, B)
    images = {k: jax.random.uniform(keys[0], v.shape, minval=-1, maxval=1) for k, v in obs.images.items()}
    obs = dataclasses.replace(obs, images=images, state=jax.random.normal(keys[1], (B, A)))
    return StreamingBatch(
        obs=obs,
        actions=jax.random.normal(keys[2], (B, P, K * SLOT, A)),
        action_mask=jnp.asarray(mask),
        offsets=jnp.asarray([[0, 2, 4], [1, 3, 9]], jnp.int32),
    )


def test_profile_is_the_rolling_slot_profile():
    config = ObjectiveConfig(num_slots=K, actions_per_slot=SLOT)
    times = np.asarray(profile_times(jax.random.key(0), config, B, P))
    expected = np.repeat(np.arange(1, K + 1) / K, SLOT)
    assert times.shape == (B, P, K * SLOT)
    np.testing.assert_allclose(times, np.broadcast_to(expected, times.shape), rtol=0, atol=1e-7)
    cold = ObjectiveConfig(num_slots=K, actions_per_slot=SLOT, cold_start_prob=0.5)
    times = np.asarray(profile_times(jax.random.key(1), cold, 400, P))
    is_cold = np.all(times == 1.0, axis=-1)
    assert 0.4 < is_cold.mean() < 0.6
    np.testing.assert_allclose(times[~is_cold][0], expected, atol=1e-7)


def test_offsets_through_vmap_equal_separate_calls(model, jitted):
    prefill, velocity = jitted
    batch = _batch(model.config, np.ones((B, P, K * SLOT), bool))
    context = prefill(batch.obs)
    rng = jax.random.split(jax.random.key(5), 2)
    x_t = jax.random.normal(rng[0], batch.actions.shape)
    time = jax.random.uniform(rng[1], (B, P, K * SLOT))
    delta = temporal_offset(batch.offsets, K)
    v = np.asarray(jax.jit(lambda *a: offset_velocities(model, *a))(context, batch.obs.state, x_t, time, delta))
    separate = np.stack(
        [
            np.asarray(velocity(context, batch.obs.state, x_t[:, j], time[:, j], delta[:, j]))
            for j in range(P)
        ],
        axis=1,
    )
    np.testing.assert_allclose(v, separate, rtol=1e-5, atol=1e-5)
    # The offsets differ, so do the outputs: the vmap did not collapse the offset axis.
    assert np.abs(separate[:, 0] - separate[:, 1]).max() > 1e-3


def test_loss_equals_hand_computed_reference(model, jitted):
    mask = np.ones((B, P, K * SLOT), bool)
    mask[0, 2, 6:] = False  # an offset running past the episode's end
    mask[1, 1, 1:] = False
    batch = _batch(model.config, mask)
    config = ObjectiveConfig(num_slots=K, actions_per_slot=SLOT)
    noise = jax.random.normal(jax.random.key(11), batch.actions.shape)
    time = profile_times(jax.random.key(0), config, B, P)
    loss_at = jax.jit(lambda b, n, t: streaming_loss_at(model, b, n, t, config))
    loss, aux = loss_at(batch, noise, time)

    prefill, velocity = jitted
    a, eps, t = np.asarray(batch.actions), np.asarray(noise), np.asarray(time)
    total, count = 0.0, 0
    for b in range(B):
        for j in range(P):
            x = t[b, j, :, None] * eps[b, j] + (1 - t[b, j, :, None]) * a[b, j]
            context = prefill(jax.tree.map(lambda leaf: leaf[b : b + 1], batch.obs))
            delta = jnp.asarray([batch.offsets[b, j] / K], jnp.float32)
            v = np.asarray(
                velocity(context, batch.obs.state[b : b + 1], x[None], t[b, j][None], delta)
            )[0].astype(np.float64)
            err = np.mean((v - (eps[b, j] - a[b, j])) ** 2, axis=-1)
            total += float(np.sum(err[mask[b, j]]))
            count += int(mask[b, j].sum())
    np.testing.assert_allclose(float(loss), total / count, rtol=2e-5)
    np.testing.assert_allclose(float(aux["valid_fraction"]), count / mask.size, rtol=1e-6)
    # The masked tokens are really left out: the unmasked mean differs.
    full, _ = loss_at(
        dataclasses.replace(batch, action_mask=jnp.ones_like(batch.action_mask)), noise, time
    )
    assert abs(float(full) - float(loss)) > 1e-4


def test_wrong_horizon_is_an_error(model):
    batch = _batch(model.config, np.ones((B, P, K * SLOT), bool))
    config = ObjectiveConfig(num_slots=K, actions_per_slot=1)
    with pytest.raises(ValueError, match="horizon 10"):
        streaming_loss_at(model, batch, batch.actions, jnp.ones((B, P, K * SLOT)), config)


def test_fop_offsets_each_see_their_own_observation():
    fop = FopConfig(layers=(1, 3), widths=(16, 32), depths=(1, 1), image_size=32, num_heads=4)
    config = fixture_config(offset_conditioning=True, dtype="float32", image_keys=("base_0_rgb",), fop=fop)
    params = initial_params(config, bundled_checkpoint())
    trained, _ = split_params(params, "fop")
    trained = traverse_util.flatten_dict(trained, sep="/")
    assert len(trained) == 40 and all(path.startswith("fop/") for path in trained)
    flat = traverse_util.flatten_dict(params, sep="/")
    flat["fop/adapters/gate"] = jnp.ones_like(flat["fop/adapters/gate"])  # open the zero gates
    model = ModelBinder(config).bind(traverse_util.unflatten_dict(flat, sep="/"))
    batch = _batch(config, np.ones((B, P, K * SLOT), bool))
    keys = jax.random.split(jax.random.key(9), 4)
    fop_obs = FopObservation(
        images={"base_0_rgb": jax.random.uniform(keys[0], (B, P, 32, 32, 3), minval=-1, maxval=1)},
        state=jax.random.normal(keys[1], (B, P, A)),
    )
    x_t = jax.random.normal(keys[2], batch.actions.shape)
    time = jax.random.uniform(keys[3], (B, P, K * SLOT))
    delta = temporal_offset(batch.offsets, K)

    @jax.jit
    def both(fop_obs):
        context = model.prefill(batch.obs)
        v = offset_velocities(model, context, batch.obs.state, x_t, time, delta, fop_obs)
        separate = [
            model.velocity(
                context, batch.obs.state, x_t[:, j], time[:, j], delta[:, j],
                fop_obs=jax.tree.map(lambda leaf: leaf[:, j], fop_obs),
            )
            for j in range(P)
        ]
        return v, jnp.stack(separate, axis=1)

    v, separate = map(np.asarray, both(fop_obs))
    np.testing.assert_allclose(v, separate, rtol=1e-5, atol=1e-5)
    swapped = FopObservation(images=fop_obs.images, state=fop_obs.state[:, ::-1])
    v_swapped = np.asarray(both(swapped)[0])
    assert np.abs(v_swapped[:, 0] - v[:, 0]).max() > 1e-4  # offset 0 reads its own t_a state
    np.testing.assert_allclose(v_swapped[:, 1], v[:, 1], rtol=1e-5, atol=1e-5)  # middle unchanged
