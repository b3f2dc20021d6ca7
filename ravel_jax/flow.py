"""Flow matching: the time convention, the time embedding, the Euler schedule and the loss target.

Convention (used by all code in ravel_jax): openpi's clock. `t = 1` is pure noise, `t = 0` is
clean; `x_t = t * eps + (1 - t) * a`; the velocity target is `u = eps - a`; sampling integrates
`x <- x + dt * v` from `t = 1` with `dt = -1 / num_steps`. The openpi weights were trained with this
clock, so it is the one the model sees.

The RAVEL paper uses the opposite clock, `tau = 1 - t` (tau = 0 noise, tau = 1 clean, velocity
`a - eps`, update `a += dtau * v`). `paper_tau_to_t` and `paper_velocity_to_openpi` are the only
conversions; the rolling buffer states its slot profile in paper terms and converts once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


def paper_tau_to_t(tau):
    """Paper flow time tau (0 = noise) -> openpi time t (1 = noise)."""
    return 1.0 - tau


def t_to_paper_tau(t):
    return 1.0 - t


def paper_velocity_to_openpi(v_paper):
    """d x / d tau = -(d x / d t): the paper's velocity is the negated openpi velocity."""
    return -v_paper


def posemb_sincos(t: Array, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> Array:
    """Sine-cosine embedding of scalar times. t [...] -> [..., dim], sine half first, float32."""
    if dim % 2:
        raise ValueError(f"embedding dim must be even, got {dim}")
    fraction = jnp.linspace(0.0, 1.0, dim // 2)
    period = min_period * (max_period / min_period) ** fraction
    angle = jnp.einsum(
        "...,j->...j",
        jnp.asarray(t, jnp.float32),
        1.0 / period * 2 * jnp.pi,
        precision=jax.lax.Precision.HIGHEST,
    )
    return jnp.concatenate([jnp.sin(angle), jnp.cos(angle)], axis=-1)


def euler_times(num_steps: int) -> np.ndarray:
    """The float32 times openpi's sampler evaluates: t = 1, then t += dt in float32.

    openpi loops while `t >= -dt / 2`; accumulating in float32 gives exactly `num_steps` values
    (1.0, 0.9, 0.79999995, ... for 10 steps), not exactly 1 - k / num_steps.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    dt = np.float32(-1.0 / num_steps)
    times, t = [], np.float32(1.0)
    while t >= -dt / 2:
        times.append(t)
        t = np.float32(t + dt)
    return np.asarray(times, np.float32)


def noisy_actions(actions: Array, noise: Array, t: Array) -> Array:
    """x_t = t * eps + (1 - t) * a. t broadcasts from the left: [B] or [B, H] against [B, H, A]."""
    t = t.reshape(t.shape + (1,) * (actions.ndim - t.ndim))
    return t * noise + (1 - t) * actions


def velocity_target(actions: Array, noise: Array) -> Array:
    """u = eps - a (openpi's clock)."""
    return noise - actions


def sample_train_time(rng: Array, shape) -> Array:
    """openpi's training time distribution, Beta(1.5, 1) * 0.999 + 0.001 (never exactly 0 or 1)."""
    return jax.random.beta(rng, 1.5, 1.0, shape) * 0.999 + 0.001
