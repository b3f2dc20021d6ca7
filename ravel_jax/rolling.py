"""RAVEL's rolling buffer and its update: one offset-conditioned action-expert pass per control step.

Axis letters: B batch, K slots, h actions per slot, A action dim (32), E expert width.

The buffer (paper section 3.1, in the paper's clock tau, 0 = noise, 1 = clean): slot k = 1..K holds
the h actions executed at control step t_a + k, at flow time tau_k = 1 - k / K. One update moves
every slot k to tau_{k-1}; slot 1 reaches tau_0 = 1 and is released; the others shift down; a fresh
Gaussian slot enters at k = K with tau_K = 0. The code runs on openpi's clock (`ravel_jax.flow`):
t = 1 - tau, so slot k sits at t_k = k / K and moves to t_{k-1} = (k - 1) / K.

Every slot's current time is kept in the state, and every update steps slot k by
`t_{k-1} - t_current`. Cold start (all slots noise, t = 1) and steady state are then one code path:
from a cold start the first update moves slot k straight from t = 1 to (k - 1) / K, so the action
released j steps after a cold start has received exactly j updates, and in steady state every
released action has received K.

Relative actions (paper appendix A). Where the model predicts actions relative to the current
state, the buffer's noisy actions are kept relative to `ref_state`, the state of the previous
update. Before each update they are re-expressed against the newest state s: the clean component
of a slot at time t is (1 - t) of x, so x <- x - (1 - t) * mask * (s - ref_state). This is the
paper's "absolute targets in the clean buffer, noise in model coordinates": the implied absolute
clean target is unchanged by a state change, the noise is untouched, and when the state does
not move the shift is exactly zero. The released slot (t = 0) is the relative action against
the newest state s; it leaves as the absolute target x + mask * s, so every action the buffer
(and the full-denoising baseline) returns is an absolute, normalised action whatever the model
predicts. Absolute-action models (relative_dims None) skip both conversions.

`rolling_step`, `encode_context`, `synchronous_chunk` and `full_denoise_chunk` are pure
functions of (params, ...) made by `RollingPolicy`; all shapes are fixed, so each is traced once.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ravel_jax.models.serving import set_attention, to_serving_layout
from ravel_jax.models.pi0 import Pi0, PrefixContext

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class RollingConfig:
    """Static settings of a rolling buffer.

    num_slots: K. actions_per_slot: h (H = K * h must equal the model's action_horizon).
    relative_dims: per action dim, True where the model predicts actions relative to the
      (normalised) state (appendix A, `TrainConfig.relative_dims`); None for a model of absolute
      actions. Released actions are absolute either way.
    """

    num_slots: int = 10
    actions_per_slot: int = 1
    relative_dims: tuple[bool, ...] | None = None

    def __post_init__(self):
        if self.num_slots < 1 or self.actions_per_slot < 1:
            raise ValueError(
                f"num_slots and actions_per_slot must be >= 1, got {self.num_slots}, "
                f"{self.actions_per_slot}"
            )

    @property
    def horizon(self) -> int:
        return self.num_slots * self.actions_per_slot

    def slot_targets(self) -> np.ndarray:
        """t_{k-1} = (k - 1) / K for k = 1..K: where each slot lands after an update, [K] f32."""
        return np.arange(self.num_slots, dtype=np.float32) / np.float32(self.num_slots)

    def steady_times(self) -> np.ndarray:
        """t_k = k / K for k = 1..K: each slot's time just before a steady-state update, [K]."""
        return np.arange(1, self.num_slots + 1, dtype=np.float32) / np.float32(self.num_slots)


def temporal_offset(p, num_slots: int, delta0=0.0) -> Array:
    """delta = p / K + delta0: the normalised context age the action expert is conditioned on.

    p: control steps between the observation of the context in use and the current step (>= 0).
    """
    return jnp.asarray(p, jnp.float32) / num_slots + jnp.asarray(delta0, jnp.float32)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RollingState:
    """The rolling buffer of a batch of B robots.

    x: [B, K, h, A] float32 noisy actions in model coordinates (relative dims against ref_state).
    time: [B, K] float32 current flow time of each slot, openpi's clock (1 = noise).
    ref_state: [B, A] float32 normalised state that x's relative dims are expressed against.
    updates: [B, K] int32 updates each slot has received (the cold-start ramp is visible here).
    rng: PRNG key for the noise of entering slots.
    """

    x: Array
    time: Array
    ref_state: Array
    updates: Array
    rng: Array


def init_rolling_state(
    rng: Array, batch: int, config: RollingConfig, action_dim: int, state: Array | None = None
) -> RollingState:
    """A cold buffer: every slot Gaussian noise at t = 1 (tau = 0), no updates yet."""
    noise_rng, rng = jax.random.split(rng)
    shape = (batch, config.num_slots, config.actions_per_slot, action_dim)
    return RollingState(
        x=jax.random.normal(noise_rng, shape, jnp.float32),
        time=jnp.ones((batch, config.num_slots), jnp.float32),
        ref_state=(
            jnp.zeros((batch, action_dim), jnp.float32)
            if state is None
            else jax.lax.convert_element_type(state, jnp.float32)
        ),
        updates=jnp.zeros((batch, config.num_slots), jnp.int32),
        rng=rng,
    )


def relative_mask(relative_dims: tuple[bool, ...] | None, action_dim: int) -> Array:
    """[A] float32, 1 on relative dims (padded with 0 up to action_dim)."""
    dims = relative_dims or ()
    if len(dims) > action_dim:
        raise ValueError(f"relative_dims has {len(dims)} entries but action_dim is {action_dim}")
    return jnp.asarray(list(dims) + [False] * (action_dim - len(dims)), jnp.float32)


def rebase(x: Array, time: Array, mask: Array, ref_state: Array, state: Array) -> Array:
    """Re-expresses the relative dims of x [B, K, h, A] (times [B, K]) from ref_state to state."""
    shift = (mask * (state - ref_state))[:, None, None, :]
    return x - (1.0 - time)[:, :, None, None] * shift


def rolling_update(
    model: Pi0,
    config: RollingConfig,
    state: RollingState,
    context: PrefixContext,
    robot_state: Array,
    delta: Array | None,
    fop_obs: Any = None,
) -> tuple[Array, RollingState]:
    """One rolling update: returns (released actions [B, h, A], the next state).

    robot_state: [B, A] the newest normalised state (pi0's state token; relative dims).
    delta: [B] temporal offset (`temporal_offset`), or None for a model without offset encoder.
    The released actions are absolute and normalised (relative dims: plus robot_state).
    """
    batch, k, h, a = state.x.shape
    # Strong float32, so a weakly typed input (jnp.full(..., 0.5)) cannot change the state's
    # types and retrace the next call.
    robot_state = jax.lax.convert_element_type(robot_state, jnp.float32)
    if delta is not None:
        delta = jax.lax.convert_element_type(delta, jnp.float32)
    mask = relative_mask(config.relative_dims, a)
    x = rebase(state.x, state.time, mask, state.ref_state, robot_state)
    token_time = jnp.repeat(state.time, h, axis=1)
    kwargs = {} if fop_obs is None else {"fop_obs": fop_obs}
    v = model.velocity(context, robot_state, x.reshape(batch, k * h, a), token_time, delta, **kwargs)
    target = jnp.broadcast_to(jnp.asarray(config.slot_targets()), (batch, k))
    x = x + (target - state.time)[:, :, None, None] * v.reshape(batch, k, h, a)
    noise_rng, rng = jax.random.split(state.rng)
    fresh = jax.random.normal(noise_rng, (batch, 1, h, a), jnp.float32)
    new_state = RollingState(
        x=jnp.concatenate([x[:, 1:], fresh], axis=1),
        time=jnp.concatenate([target[:, 1:], jnp.ones((batch, 1), jnp.float32)], axis=1),
        ref_state=robot_state,
        updates=jnp.concatenate(
            [state.updates[:, 1:] + 1, jnp.zeros((batch, 1), jnp.int32)], axis=1
        ),
        rng=rng,
    )
    return to_absolute(config.relative_dims, x[:, 0], robot_state), new_state


def to_absolute(relative_dims: tuple[bool, ...] | None, actions: Array, state: Array) -> Array:
    """actions [B, ..., A] in the model's coordinates -> absolute: + state [B, A] on the
    relative dims (unchanged, bit for bit, for a model of absolute actions: None)."""
    if relative_dims is None:
        return actions
    mask = relative_mask(relative_dims, actions.shape[-1])
    shift = (mask * state).reshape(state.shape[0], *([1] * (actions.ndim - 2)), -1)
    return actions + shift


class RollingPolicy:
    """The jitted entry points of rolling inference for one model and one RollingConfig.

    All functions take the parameters explicitly (`policy.params`: openpi's nested dict of
    arrays, in the policy's layout) so they stay pure and vmappable; `rolling_step` donates its
    RollingState. A plain dict crosses the jit boundary in C++; an nnx.State is flattened in
    Python on every call, which cost about 0.15 ms per call on a 2-core CPU host.

      encode_context(params, obs) -> PrefixContext
      rolling_step(params, state, context, delta, robot_state, fop_obs=None)
          -> (actions [B, h, A], new_state)
      synchronous_chunk(params, state, obs, delta0=0.0) -> (actions [B, K, h, A], new_state)
      full_denoise_chunk(params, obs, noise) -> actions [B, H, A]

    `delta` is [B] float32 (`temporal_offset`) for a model with offset conditioning and must be
    None for one without.
    """

    def __init__(
        self, model: Pi0, config: RollingConfig, layout: str = "stacked", attention: str = "xla"
    ):
        """`layout`: "stacked" runs the model's own arrays as a layer scan (openpi's numerics,
        bit for bit); "serving" fuses the projection weights and unrolls the layers
        (`ravel_jax.models.serving`), the faster form on a GPU (H200: rolling step 1.38 against
        2.09 ms, encode_context 16.8 against 18.2 ms, benchmarks/RESULTS.md); it holds a second
        copy of the attention and MLP weights while the caller keeps `model`.
        `attention`: "xla" (openpi's numerics) or "cudnn" (fused kernels, NVIDIA GPUs only;
        `ravel_jax.models.serving.set_attention`). The caller's `model` is left as it is."""
        if layout not in ("serving", "stacked"):
            raise ValueError(f"layout must be 'serving' or 'stacked', got {layout!r}")
        if layout == "serving" or attention != "xla":
            model = set_attention(nnx.merge(*nnx.split(model)), attention)
        if layout == "serving":
            model = to_serving_layout(model)
        model_config = model.config
        if config.horizon != model_config.action_horizon:
            raise ValueError(
                f"num_slots * actions_per_slot = {config.horizon} must equal the model's "
                f"action_horizon = {model_config.action_horizon}"
            )
        self.config = config
        self.model_config = model_config
        self.graphdef, state = nnx.split(model)
        self.params = nnx.to_pure_dict(state)
        # merge() rebuilds the State from the dict's leaves, so both must list them in one order.
        self._state_treedef = jax.tree.structure(state)
        self._params_treedef = jax.tree.structure(self.params)
        if any(a is not b for a, b in zip(jax.tree.leaves(self.params), jax.tree.leaves(state), strict=True)):
            raise ValueError("RollingPolicy: the model's state does not flatten like its pure dict")
        uses_offset = model_config.offset_conditioning
        merge = self.merge

        def encode_context(params, obs) -> PrefixContext:
            return merge(params).prefill(obs)

        def rolling_step(params, state, context, delta, robot_state, fop_obs=None):
            return rolling_update(merge(params), config, state, context, robot_state, delta, fop_obs)

        def synchronous_chunk(params, state, obs, delta0=0.0):
            """The paper's synchronous protocol: one prefill, then K updates with p = 0..K-1."""
            model = merge(params)
            context = model.prefill(obs)
            batch = obs.state.shape[0]

            def update(state, p):
                delta = (
                    jnp.broadcast_to(temporal_offset(p, config.num_slots, delta0), (batch,))
                    if uses_offset
                    else None
                )
                actions, state = rolling_update(model, config, state, context, obs.state, delta)
                return state, actions

            state, actions = jax.lax.scan(update, state, jnp.arange(config.num_slots))
            return jnp.moveaxis(actions, 0, 1), state

        def full_denoise_chunk(params, obs, noise):
            """The baseline with the same budget: one prefill, K full-chunk Euler steps."""
            actions = merge(params).sample_actions(None, obs, num_steps=config.num_slots, noise=noise)
            state = jax.lax.convert_element_type(obs.state, jnp.float32)
            return to_absolute(config.relative_dims, actions, state)

        self.encode_context = jax.jit(encode_context)
        self.rolling_step = jax.jit(rolling_step, donate_argnums=1)
        self.synchronous_chunk = jax.jit(synchronous_chunk, donate_argnums=1)
        self.full_denoise_chunk = jax.jit(full_denoise_chunk)

    def merge(self, params: dict) -> Pi0:
        """The model (in the policy's layout) over `params`, a tree like `policy.params`."""
        leaves, treedef = jax.tree.flatten(params)
        if treedef != self._params_treedef:
            raise ValueError(
                "params does not have the structure of this policy's params (policy.params, "
                f"{self._params_treedef.num_leaves} arrays); got {treedef.num_leaves} arrays"
            )
        return nnx.merge(self.graphdef, jax.tree.unflatten(self._state_treedef, leaves))

    def init_state(self, rng: Array, batch: int, state: Array | None = None) -> RollingState:
        return init_rolling_state(rng, batch, self.config, self.model_config.action_dim, state)
