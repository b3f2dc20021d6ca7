"""The streaming-aligned training objective (paper eq. training-objective), on openpi's clock.

Axis letters: B batch, P offsets per example, K slots, h actions per slot, H = K * h action
horizon, A action dim.

Flow time follows `ravel_jax.flow`: t = 1 is noise, t = 0 clean, x_t = t * eps + (1 - t) * a,
velocity target u = eps - a. The paper's slot profile tau_k = 1 - k / K is t_k = k / K here: slot
k = 1..K (its h tokens) sits at t_k, exactly the times a steady-state rolling update sees
(`RollingConfig.steady_times`). The cold-start variant (all slots at t = 1, what the first update
after a cold start sees) can be mixed in with `cold_start_prob`.

Per example: one observation at t_o (its VLM prefill is computed once, under
`jax.lax.stop_gradient`: the VLM is frozen) and P offsets p = t_a - t_o. For every offset the
targets are the dataset actions a_{t_a + 1 .. t_a + H} of the paper, which in a LeRobot dataset
(where row t holds the action commanded after observation t) are rows t_a .. t_a + H - 1; at p = 0
that is openpi's own action chunk. Rows past the episode's end are padded (by the data loader)
and masked here: they are excluded from the loss, never taken from the next episode. The P
action-expert passes share the prefix context through `jax.vmap`, so the KV cache is neither
copied nor recomputed per offset.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ravel_jax.models.fop import FopObservation
from ravel_jax.models.pi0 import Pi0, PrefixContext
from ravel_jax.observation import Observation
from ravel_jax.rolling import RollingConfig, temporal_offset

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
    """num_slots K, actions_per_slot h (K * h must be the model's action horizon), and the
    fraction of (example, offset) pairs trained on the cold-start profile instead of the
    steady-state one."""

    num_slots: int = 10
    actions_per_slot: int = 1
    cold_start_prob: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.cold_start_prob <= 1.0:
            raise ValueError(f"cold_start_prob must lie in [0, 1], got {self.cold_start_prob}")
        RollingConfig(self.num_slots, self.actions_per_slot)

    @property
    def horizon(self) -> int:
        return self.num_slots * self.actions_per_slot

    def token_times(self) -> Array:
        """[H] float32: t_k = k / K for every token of slot k (h tokens per slot)."""
        slots = RollingConfig(self.num_slots, self.actions_per_slot).steady_times()
        return jnp.repeat(jnp.asarray(slots), self.actions_per_slot)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StreamingBatch:
    """One training batch.

    obs: the observation at t_o (`Observation`, batch B).
    actions: [B, P, H, A] float32 normalised, padded targets; actions[b, j] are dataset rows
      t_a .. t_a + H - 1 with t_a = t_o + offsets[b, j].
    action_mask: [B, P, H] bool, False on rows past the episode's end.
    offsets: [B, P] int32, p = t_a - t_o >= 0.
    fop_obs: None, or the observation at each t_a for a model with FOP (`FopObservation` whose
      leaves carry [B, P] leading axes).
    """

    obs: Observation
    actions: Array
    action_mask: Array
    offsets: Array
    fop_obs: FopObservation | None = None


def profile_times(rng: Array, config: ObjectiveConfig, batch: int, num_offsets: int) -> Array:
    """[B, P, H] flow times: the slot profile, or all ones for the cold-start pairs."""
    times = jnp.broadcast_to(config.token_times(), (batch, num_offsets, config.horizon))
    if config.cold_start_prob == 0.0:
        return times
    cold = jax.random.bernoulli(rng, config.cold_start_prob, (batch, num_offsets))
    return jnp.where(cold[..., None], 1.0, times)


def offset_velocities(
    model: Pi0,
    context: PrefixContext,
    state: Array | None,
    x_t: Array,
    time: Array,
    delta: Array | None,
    fop_obs: FopObservation | None = None,
) -> Array:
    """P action-expert passes against one shared prefix context, vmapped over the offset axis.

    x_t [B, P, H, A], time [B, P, H], delta [B, P] (None for a model without offset encoder),
    fop_obs with [B, P] leading axes or None; state [B, A] (pi0's state token) is shared.
    Returns v_t [B, P, H, A] float32 (openpi's clock), equal to P separate `model.velocity`
    calls.
    """

    def one(x, t, d, fop):
        kwargs = {} if fop is None else {"fop_obs": fop}
        return model.velocity(context, state, x, t, d, **kwargs)

    v = jax.vmap(one, in_axes=(1, 1, 1, 1), out_axes=1)(x_t, time, delta, fop_obs)
    return v.astype(jnp.float32)


def streaming_loss(
    model: Pi0, batch: StreamingBatch, rng: Array, config: ObjectiveConfig
) -> tuple[Array, dict[str, Array]]:
    """The masked streaming-aligned loss with eps ~ N(0, I) per token and the slot profile
    (`profile_times`) drawn from `rng`; see `streaming_loss_at`."""
    b, p = batch.offsets.shape
    noise_rng, time_rng = jax.random.split(rng)
    noise = jax.random.normal(noise_rng, batch.actions.shape, jnp.float32)
    return streaming_loss_at(model, batch, noise, profile_times(time_rng, config, b, p), config)


def streaming_loss_at(
    model: Pi0, batch: StreamingBatch, noise: Array, time: Array, config: ObjectiveConfig
) -> tuple[Array, dict[str, Array]]:
    """The loss for given noise [B, P, H, A] and times [B, P, H]: a scalar and
    {"valid_fraction"}.

    x_t = t * eps + (1 - t) * a; per (example b, offset j, token i) the error is the mean over
    A of (v - (eps - a))^2; the loss averages it over the valid (unmasked) tokens of the batch.
    """
    horizon = batch.actions.shape[2]
    if horizon != config.horizon or horizon != model.config.action_horizon:
        raise ValueError(
            f"targets have horizon {horizon}; the objective has K * h = {config.horizon} and the "
            f"model action_horizon = {model.config.action_horizon}"
        )
    context = jax.lax.stop_gradient(model.prefill(batch.obs))
    actions = batch.actions.astype(jnp.float32)
    x_t = time[..., None] * noise + (1.0 - time[..., None]) * actions
    delta = (
        temporal_offset(batch.offsets, config.num_slots)
        if model.config.offset_conditioning
        else None
    )
    v = offset_velocities(model, context, batch.obs.state, x_t, time, delta, batch.fop_obs)
    per_token = jnp.mean(jnp.square(v - (noise - actions)), axis=-1)
    mask = batch.action_mask.astype(jnp.float32)
    count = jnp.sum(mask)
    loss = jnp.sum(per_token * mask) / jnp.maximum(count, 1.0)
    return loss, {"valid_fraction": count / mask.size}
