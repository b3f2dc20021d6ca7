"""The flow-time convention, the time embedding and openpi's Euler schedule."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ravel_jax import flow


def test_euler_times_are_openpis_float32_accumulation(reference):
    np.testing.assert_array_equal(flow.euler_times(10), reference["sample_times_10steps"])
    assert flow.euler_times(10).dtype == np.float32
    assert len(flow.euler_times(3)) == 3 and len(flow.euler_times(1)) == 1


def test_euler_times_rejects_zero_steps():
    with pytest.raises(ValueError, match="num_steps must be >= 1"):
        flow.euler_times(0)


def test_posemb_matches_openpi_reference_values():
    emb = np.asarray(flow.posemb_sincos(jnp.array([1.0]), 1024))[0]
    np.testing.assert_allclose(
        emb[[0, 1, 511, 512, 1023]],
        [-6.214646e-05, -7.831888e-01, 1.0, 1.0, -4.371139e-08],
        rtol=1e-5,
        atol=1e-7,
    )


def test_posemb_per_token_equals_per_sample():
    t = jnp.array([0.3, 0.9])
    per_sample = flow.posemb_sincos(t, 64)
    per_token = flow.posemb_sincos(jnp.broadcast_to(t[:, None], (2, 5)), 64)
    np.testing.assert_array_equal(np.asarray(per_token), np.repeat(np.asarray(per_sample)[:, None], 5, 1))


def test_paper_and_openpi_clocks_are_mirror_images():
    """x at paper time tau equals x at openpi time 1 - tau, and the velocities are negatives."""
    actions, noise = jnp.array([[[2.0]]]), jnp.array([[[-1.0]]])
    tau = jnp.array([0.3])
    x_paper = (1 - tau) * noise + tau * actions
    x_openpi = flow.noisy_actions(actions, noise, flow.paper_tau_to_t(tau))
    np.testing.assert_allclose(x_paper, x_openpi, rtol=0, atol=1e-7)
    v_paper = actions - noise
    np.testing.assert_array_equal(flow.paper_velocity_to_openpi(v_paper), flow.velocity_target(actions, noise))
    assert float(flow.t_to_paper_tau(flow.paper_tau_to_t(0.25))) == 0.25


def test_noisy_actions_reproduce_fixture(reference):
    x_t = flow.noisy_actions(
        jnp.asarray(reference["actions"]), jnp.asarray(reference["sample_noise"]), jnp.asarray(reference["vt_time"])
    )
    np.testing.assert_allclose(np.asarray(x_t), reference["vt_x_t"], rtol=0, atol=1e-6)


def test_train_time_matches_openpi_draw(reference):
    _, _, time_rng = jax.random.split(jax.random.key(4000), 3)
    t = flow.sample_train_time(time_rng, (2,))
    np.testing.assert_allclose(np.asarray(t), reference["loss_time"], rtol=0, atol=1e-6)
