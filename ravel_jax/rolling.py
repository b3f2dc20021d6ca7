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
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ravel_jax.config import GemmaConfig
from ravel_jax.models.geglu_gemm import Tiling, tiling_for
from ravel_jax.models.gemma import Modulation
from ravel_jax.models.serving import (
    set_attention, set_bias_apart, to_serving_layout, use_geglu_kernel, use_prefix_attention,
)
from ravel_jax.models.pi0 import Pi0, PrefixContext, siglip_tokens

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


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ModulationTable:
    """pi0.5's adaRMS modulations of the action expert, precomputed for rolling inference.

    A rolling step's modulations are one Dense (116.5 M parameters at pi0.5 size, 233 MB in
    bf16: a quarter of what the step reads) of cond = c(t) + o(delta), the flow-time and offset
    embeddings. The Dense is linear, so it splits into a part per slot time and a part per
    offset, and a buffer meets only a few of each: its slots hold the times t_k = k / K
    (`RollingConfig.steady_times`; a cold buffer's t = 1 is t_K), and the runtime's offsets are
    delta = p / K + delta0 for whole control steps p. A step then gathers K + 1 rows of this
    table instead of reading the weights (../shared/reference/latency-anchors.md, 3.7).

    by_time: rows [K]: Dense(c(t_k)) with the Dense biases, row k - 1 for t_k.
    by_offset: rows [P + 1]: Dense(o(p / K + delta0)) without biases, row p for p = 0..P; None
      for a model without offset conditioning.
    Each is a `Modulation` in float32 (layer fields [L, rows, 3E], final [rows, 3E]).
    """

    by_time: Modulation
    by_offset: Modulation | None

    @property
    def max_offset(self) -> int | None:
        """P, the largest whole-step offset p the table holds (None without offsets)."""
        return None if self.by_offset is None else self.by_offset.final.shape[0] - 1


def build_modulation_table(
    model: Pi0, config: RollingConfig, delta0=0.0, max_offset: int | None = None
) -> ModulationTable:
    """The ModulationTable of `model` (pi0.5) for `config`'s slot times and offsets p = 0..max_offset
    at bias delta0 (max_offset must be given exactly when the model has offset conditioning)."""
    model_config = model.config
    if not model_config.pi05:
        raise ValueError("a modulation table needs pi0.5 (adaRMS); this model is pi0")
    if model_config.offset_conditioning != (max_offset is not None):
        raise ValueError(
            "max_offset is needed exactly when the model has offset conditioning "
            f"(offset_conditioning={model_config.offset_conditioning}, max_offset={max_offset})"
        )
    times = jnp.asarray(config.steady_times())
    by_time = model.expert_modulation(model.time_conditioning(times))
    by_offset = None
    if max_offset is not None:
        if max_offset < 0:
            raise ValueError(f"max_offset must be >= 0, got {max_offset}")
        deltas = temporal_offset(jnp.arange(max_offset + 1), config.num_slots, delta0)
        by_offset = model.expert_modulation(model.offset_embedding(deltas), bias=False)
    return ModulationTable(by_time, by_offset)


def gather_modulation(
    table: ModulationTable, config: RollingConfig, time: Array, p: Array | None, dtype
) -> Modulation:
    """The modulations of one rolling update, leading axes [B, K * h], in `dtype`.

    time: [B, K] the slots' current flow times; p: [B] int whole-step offsets (None without
    offsets). A time off the slot grid k / K, or a p outside 0..P, has no row: its modulation
    is NaN (and so are the actions it yields), never a neighbouring row's.
    """
    k = config.num_slots
    scaled = time * k
    nearest = jnp.round(scaled)
    level = nearest.astype(jnp.int32) - 1
    on_grid = (jnp.abs(scaled - nearest) <= 1e-4) & (level >= 0)
    # An index past the end is filled with NaN (a negative one would wrap).
    level = jnp.repeat(jnp.where(on_grid, level, k), config.actions_per_slot, axis=1)

    def rows(part, index, axis):
        return jnp.take(part, index, axis=axis, mode="fill", fill_value=jnp.nan)

    by_time = table.by_time
    pre_attention = rows(by_time.pre_attention, level, 1)
    pre_ffw = rows(by_time.pre_ffw, level, 1)
    final = rows(by_time.final, level, 0)
    if table.by_offset is not None:
        if p is None:
            raise ValueError("this table has offset rows: give the whole-step offset p")
        p = jnp.asarray(p, jnp.int32)
        p = jnp.where(p >= 0, p, table.max_offset + 1)
        by_offset = table.by_offset
        pre_attention = pre_attention + rows(by_offset.pre_attention, p, 1)[:, :, None]
        pre_ffw = pre_ffw + rows(by_offset.pre_ffw, p, 1)[:, :, None]
        final = final + rows(by_offset.final, p, 0)[:, None]
    elif p is not None:
        raise ValueError("an offset p was given, but the table (and model) has no offset rows")
    return Modulation(pre_attention.astype(dtype), pre_ffw.astype(dtype), final.astype(dtype))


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
    table: ModulationTable | None = None,
) -> tuple[Array, RollingState]:
    """One rolling update: returns (released actions [B, h, A], the next state).

    robot_state: [B, A] the newest normalised state (pi0's state token; relative dims).
    delta: [B] temporal offset (`temporal_offset`), or None for a model without offset encoder;
      with a `table`, the whole-step offset p [B] int32 instead (None without offset rows).
    table: the model's ModulationTable, read instead of the adaRMS weights.
    The released actions are absolute and normalised (relative dims: plus robot_state).
    """
    batch, k, h, a = state.x.shape
    # Strong float32, so a weakly typed input (jnp.full(..., 0.5)) cannot change the state's
    # types and retrace the next call.
    robot_state = jax.lax.convert_element_type(robot_state, jnp.float32)
    kwargs = {} if fop_obs is None else {"fop_obs": fop_obs}
    if table is not None:
        dtype = jnp.dtype(model.config.dtype)
        kwargs["modulation"] = gather_modulation(table, config, state.time, delta, dtype)
        delta = None
    elif delta is not None:
        delta = jax.lax.convert_element_type(delta, jnp.float32)
    mask = relative_mask(config.relative_dims, a)
    x = rebase(state.x, state.time, mask, state.ref_state, robot_state)
    token_time = jnp.repeat(state.time, h, axis=1)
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


PREFILL_GEMMS = ("cublas", "autotuned", "cublas_geglu")
# The prefill's attention: openpi's einsums, or one Mosaic GPU kernel (`RollingPolicy`).
PREFILL_ATTENTIONS = ("xla", "mosaic")
# The XLA options `RollingPolicy.encode_context` is compiled with, per PREFILL_GEMMS entry.
# "cublas_geglu" (serving layout, Hopper GPUs) compiles as "cublas" and runs the LLM's gate/up
# product with its GeGLU as one Mosaic GPU kernel (`ravel_jax.models.geglu_gemm`).
# "cublas" turns XLA's Triton GEMMs off for the prefill alone. In the serving layout, GEMMs that
# autotuning moves from Triton to cuBLAS had their layer's slice of the stacked weights copied
# out first (61 memcpys, 2.35 of 12.1 ms of GPU time on an H100), while GEMMs that are cuBLAS from
# the start read the slices in place. On an H200 at 31e6ced: encode_context 10.19 ms against
# 11.90 autotuned, while the same option made the rolling step 1.19x slower, so the step keeps
# Triton (benchmarks/RESULTS.md). The options mean nothing to other backends.
_CUBLAS_OPTIONS = {"xla_gpu_enable_triton_gemm": False}
PREFILL_COMPILER_OPTIONS = {"cublas": _CUBLAS_OPTIONS, "autotuned": None, "cublas_geglu": _CUBLAS_OPTIONS}


def _traced(tree) -> bool:
    """Whether any leaf of `tree` is a tracer (the call is inside another transformation)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(tree))


class JitWithOptions:
    """`fn` jitted twice: with XLA `compiler_options` for calls from Python, and plain for calls
    traced inside another transformation (jax refuses compiler options on a nested jit; there
    the enclosing program's compilation applies). Both give the same function; only the GEMM
    backends, and with them the rounding, may differ. `lower` and `_cache_size` are the
    Python-call executable's, as is `trace` (whose `lower(lowering_platforms=...)` lowers for
    another backend than this host's)."""

    def __init__(self, fn, compiler_options: dict | None, **jit_kwargs):
        self.traced = jax.jit(fn, **jit_kwargs)
        self.called = (
            jax.jit(fn, compiler_options=compiler_options, **jit_kwargs) if compiler_options else self.traced
        )

    def __call__(self, *args):
        if _traced(args):
            return self.traced(*args)
        return self.called(*args)

    def lower(self, *args):
        return self.called.lower(*args)

    def trace(self, *args):
        return self.called.trace(*args)

    def _cache_size(self) -> int:
        return self.called._cache_size()


class TwoStagePrefill:
    """The prefill, called from Python, as two executables dispatched back to back: SigLIP's
    image tokens (`images`, over what `image_inputs(params, obs)` picks out: SigLIP's own
    parameters and the cameras' images; `image_tokens`), then the LLM over them (`layers`).
    Traced inside another transformation, and lowered or traced for analysis (`lower`,
    `trace`), it is one program (`whole`, a JitWithOptions of the same function); all three
    compute the same values.

    On a GPU each executable runs as CUDA graphs. The host's launch of a large graph holds back
    its first kernel: at pi0.5 size the first of the one-program prefill's 708 kernels started
    1.33 ms after the call (H200), with SigLIP's 444 in a graph of their own 0.92 ms after it,
    the LLM's graph launched while SigLIP ran. And a graph whose buffers moved is recorded again
    on the host before it runs; the LLM's is recorded while SigLIP runs. With each call's context
    held through the next (as a caller that keeps its last context), the prefill took 9.91 ms
    against 12.80 as one program (0.77x); with contexts freed, 0.97x and 1.01x in two leases
    (benchmarks/RESULTS.md, "The prefill in two executables").
    """

    def __init__(self, whole: JitWithOptions, images, layers, image_inputs):
        self.whole, self.images, self.layers, self.image_inputs = whole, images, layers, image_inputs

    def image_tokens(self, params, obs) -> list:
        """The images stage: one [B, P_img, D] array of SigLIP tokens per camera."""
        return self.images(*self.image_inputs(params, obs))

    def __call__(self, params, obs, *rest):
        if _traced((params, obs, rest)):
            return self.whole(params, obs, *rest)
        return self.layers(params, obs, self.image_tokens(params, obs), *rest)

    def lower(self, *args):
        return self.whole.lower(*args)

    def trace(self, *args):
        return self.whole.trace(*args)

    def _cache_size(self) -> int:
        """The most executables either stage holds (1 once every call has the same shapes)."""
        return max(self.images._cache_size(), self.layers._cache_size())


def prefill_only(path: tuple[str, ...]) -> bool:
    """Whether the parameter at `path` (keys of `policy.params`) is read by the prefill alone:
    SigLIP, the token embedding, and the VLM expert's layers and final norm (the LLM's leaves
    without the action expert's `_1` suffix anywhere on their path). A cached call runs the
    action expert alone."""
    if path[:2] == ("PaliGemma", "img") or path[:3] == ("PaliGemma", "llm", "embedder"):
        return True
    return path[:2] == ("PaliGemma", "llm") and not any(key.endswith("_1") for key in path[2:])


def without_prefill_only(tree: dict, path: tuple[str, ...] = ()) -> dict | None:
    """`tree` (a nested dict like `policy.params`) without the leaves `prefill_only` names, and
    without the dicts that leaves empty (None where nothing is left)."""
    if not isinstance(tree, dict):
        return None if prefill_only(path) else tree
    kept = {key: without_prefill_only(value, (*path, str(key))) for key, value in tree.items()}
    kept = {key: value for key, value in kept.items() if value is not None}
    return kept or None


class LeftOutParam(jax.ShapeDtypeStruct):
    """What stands in for a parameter that `RollingPolicy.step_params` leaves out, in the model a
    cached call traces: its shape and dtype (jax traces a ShapeDtypeStruct as an abstract
    value, which the unused layers of a scan pass through), and a ValueError naming it where
    it is read (the model reads its parameters as `variable[...]`)."""

    __slots__ = ("path",)

    def __init__(self, path: str, shape: tuple[int, ...], dtype):
        super().__init__(shape, dtype)
        self.path = path

    def __getitem__(self, key):
        raise ValueError(
            f"parameter {self.path} is not in step_params, but this call read it "
            "(ravel_jax.rolling.prefill_only's rule leaves it out): pass the whole params"
        )


def _compute_capability(device) -> float | None:
    """An NVIDIA GPU's compute capability (a compile-only target's too), None for other devices."""
    capability = getattr(device, "compute_capability", None)
    return float(capability) if device.platform == "gpu" and capability is not None else None


def _is_hopper(capability: float | None) -> bool:
    """Whether a compute capability is Hopper's (9.x: H100, H200), whose warpgroup MMA
    instructions the Mosaic GPU kernels use; Blackwell (10.0 and up) has other MMA instructions."""
    return capability is not None and 9.0 <= capability < 10.0


def _check_hopper(what: str) -> None:
    """Raises where the default device is an NVIDIA GPU other than Hopper, which the Mosaic GPU
    kernels need; other backends (the CPU, where they run only interpreted) are left to the
    compiler."""
    device = jax.devices()[0]
    capability = _compute_capability(device)
    if capability is not None and not _is_hopper(capability):
        raise ValueError(
            f"{what} needs a Hopper GPU (H100 or H200: compute capability 9.x, for its warpgroup MMA); "
            f"{device.device_kind} has {capability}"
        )


def default_prefill_gemms(layout: str, vlm: GemmaConfig, device=None) -> str:
    """The prefill's GEMMs of a policy not told (`RollingPolicy(prefill_gemms=None)`). The
    stacked layout keeps XLA's own choice, "autotuned" (openpi's compilation). The serving
    layout takes "cublas_geglu" on a Hopper GPU (compute capability 9.x; `device`, default
    jax.devices()[0]) where the VLM's width and mlp_dim fit the GeGLU kernel's tiling, and
    "cublas" elsewhere (the CPU, other GPUs, other widths). On one H100, in turns
    (benchmarks/RESULTS.md, part V): encode_context 9.75 and 10.00 ms against cublas's 10.73
    and 10.67."""
    if layout != "serving":
        return "autotuned"
    capability = _compute_capability(jax.devices()[0] if device is None else device)
    tiling = Tiling()
    fits = vlm.width % tiling.depth == 0 and vlm.mlp_dim % tiling.block == 0
    return "cublas_geglu" if fits and _is_hopper(capability) else "cublas"


class RollingPolicy:
    """The jitted entry points of rolling inference for one model and one RollingConfig.

    All functions take the parameters explicitly (`policy.params`: openpi's nested dict of
    arrays, in the policy's layout) so they stay pure and vmappable; `rolling_step` donates its
    RollingState. A plain dict crosses the jit boundary in C++; an nnx.State is flattened in
    Python on every call, which cost about 0.15 ms per call on a 2-core CPU host.

      encode_context(params, obs) -> PrefixContext
      encode_context_into(params, obs, spare) -> PrefixContext in spare's buffers (donated)
      copy_context(context) -> the same PrefixContext in new buffers
      rolling_step(params, state, context, delta, robot_state, fop_obs=None)
          -> (actions [B, h, A], new_state)
      synchronous_chunk(params, state, obs, delta0=0.0) -> (actions [B, K, h, A], new_state)
          = synchronous_updates(params, state, encode_context(params, obs), obs.state, delta0)
      full_denoise_chunk(params, obs, noise) -> actions [B, H, A]
          = denoise_chunk(params, encode_context(params, obs), obs.state, noise)
      modulation_table(params, delta0, max_offset) -> ModulationTable          (pi0.5)
      rolling_step_table(params, table, state, context, p, robot_state, fop_obs=None)
          -> (actions [B, h, A], new_state)
      step_params(params) -> the part of params that a cached call reads

    The functions after the prefill (rolling_step, synchronous_updates, denoise_chunk,
    modulation_table, rolling_step_table) also take `step_params(params)` in place of params:
    the action expert's weights and the heads around it, without SigLIP, the embedding and the
    VLM expert. Each argument leaf costs the host about 0.67 us of dispatch a call on an H100
    host (benchmarks/RESULTS.md, part U), and at pi0.5 size that leaves out 27 of the step's 58.
    The leaves left out enter the traced model as `LeftOutParam`s, so a read of one fails the
    trace with an error that names it.

    `delta` is [B] float32 (`temporal_offset`) for a model with offset conditioning and must be
    None for one without. `rolling_step_table` is `rolling_step` reading the adaRMS modulations
    from a `ModulationTable` (built once per delta0; max_offset is static) instead of their
    weights, with the offset as whole control steps p [B] int32 (delta = p / K + delta0), or
    None for a model without offset conditioning. The two chunks are plain methods over two
    jitted functions each, so the prefill is compiled once, with its own options.

    From Python, encode_context and encode_context_into run as two executables, SigLIP's and
    the LLM's (`TwoStagePrefill`): the host's launch of the LLM's graph, and its recording
    where its buffers moved, overlap SigLIP's work on the GPU.

    On a GPU each function runs as CUDA graphs, which XLA records again whenever a buffer they
    use has moved since the last call. A caller that keeps each context while the next one is
    encoded (the runtime's context worker) makes every prefill's outputs land elsewhere: the
    re-recording cost 2.6-4.7 ms a prefill on H100 hosts as one program (benchmarks/RESULTS.md,
    "The prefill's CUDA graphs"); in two executables it is hidden behind SigLIP's work (H200:
    9.91 ms held against 9.95 freed). `encode_context_into` writes the context into the
    buffers of a donated spare instead, so that a caller that always passes back the same spare
    keeps the prefill's buffers where they were, and `copy_context` gives it a context of its
    own to keep (`ravel_jax.runtime.encoder.ContextEncoder` does both). Free the last step's
    actions (copy them to the host, drop the array) before the next step, as
    `ravel_jax.runtime.action_loop` does: a held array makes the next call's actions land
    elsewhere, and the re-recording cost 0.12 ms a step on an H100 (benchmarks/RESULTS.md,
    part O).
    """

    def __init__(
        self,
        model: Pi0,
        config: RollingConfig,
        layout: str = "stacked",
        attention: str = "xla",
        prefill_gemms: str | None = None,
        prefill_attention: str = "xla",
    ):
        """`layout`: "stacked" runs the model's own arrays as a layer scan (openpi's numerics,
        bit for bit); "serving" fuses the projection weights and unrolls the layers
        (`ravel_jax.models.serving`), the faster form on a GPU (H200: rolling step 1.38 against
        2.09 ms, encode_context 16.8 against 18.2 ms, benchmarks/RESULTS.md); it holds a second
        copy of the attention and MLP weights while the caller keeps `model`.
        `attention`: "xla" (openpi's numerics), "cudnn", "pallas" or "pallas_layers" (fused
        kernels, NVIDIA GPUs only; the last with the serving layout;
        `ravel_jax.models.serving.set_attention`). The caller's `model` is left as
        it is.
        `prefill_gemms`: how the prefill executable's matrix products are compiled on a GPU,
        one of PREFILL_GEMMS; None takes `default_prefill_gemms(layout, model.config.vlm)`
        ("cublas_geglu" in the serving layout on a Hopper GPU). "cublas_geglu" also runs
        the LLM's gate/up product with its GeGLU as one Mosaic GPU kernel, which interleaves
        that expert's gate_up columns in the policy's params
        (`ravel_jax.models.serving.use_geglu_kernel`).
        `prefill_attention`: "xla" (openpi's einsums) or "mosaic" (the prefill's attention as
        one Mosaic GPU kernel, Hopper GPUs, `ravel_jax.models.serving.use_prefix_attention`;
        on an H100 encode_context took 0.987x, 0.988x and 1.004x XLA's in three leases,
        benchmarks/RESULTS.md, so it is not the default)."""
        if layout not in ("serving", "stacked"):
            raise ValueError(f"layout must be 'serving' or 'stacked', got {layout!r}")
        if prefill_gemms is None:
            prefill_gemms = default_prefill_gemms(layout, model.config.vlm)
        if prefill_gemms not in PREFILL_GEMMS:
            raise ValueError(f"prefill_gemms must be one of {PREFILL_GEMMS}, got {prefill_gemms!r}")
        cublas = prefill_gemms in ("cublas", "cublas_geglu")
        if layout == "serving" or attention != "xla" or cublas:
            model = set_attention(nnx.merge(*nnx.split(model)), attention)
            set_bias_apart(model, cublas)
        if layout == "serving":
            model = to_serving_layout(model)
        # As with the layout, a model the caller already gave the kernel keeps it.
        if prefill_gemms == "cublas_geglu" and model.PaliGemma.llm.layers.mlp.geglu_tiling is None:
            if not model.PaliGemma.llm.unroll:
                raise ValueError("prefill_gemms 'cublas_geglu' reads the serving layout's gate_up: pass layout='serving'")
            _check_hopper("prefill_gemms 'cublas_geglu'")
            model = use_geglu_kernel(model, tiling_for(jax.devices()[0]))
        if prefill_attention not in PREFILL_ATTENTIONS:
            raise ValueError(f"prefill_attention must be one of {PREFILL_ATTENTIONS}, got {prefill_attention!r}")
        runs_kernel = model.PaliGemma.llm.layers.attn.prefix_tiling is not None
        if runs_kernel and prefill_attention == "xla":
            raise ValueError(
                "prefill_attention 'xla': the model already runs the prefill's attention kernel "
                "(use_prefix_attention); pass prefill_attention='mosaic'"
            )
        if prefill_attention == "mosaic" and not runs_kernel:
            _check_hopper("prefill_attention 'mosaic'")
            model = use_prefix_attention(model if layout == "serving" else nnx.merge(*nnx.split(model)))
        # The model's own layout, not `layout`: a model the caller already converted runs "stacked".
        if attention == "pallas_layers" and not model.PaliGemma.llm.unroll:
            raise ValueError("attention 'pallas_layers' reads the serving layout's fused weights: pass layout='serving'")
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
        # step_params' structure, and per leaf of params the shape that stands in for it where
        # step_params leaves it out (None where it keeps it).
        self._step_treedef = jax.tree.structure(without_prefill_only(self.params))
        self._stand_ins = [
            LeftOutParam(jax.tree_util.keystr(path), leaf.shape, leaf.dtype)
            if prefill_only(tuple(str(getattr(key, "key", key)) for key in path)) else None
            for path, leaf in jax.tree_util.tree_flatten_with_path(self.params)[0]
        ]
        if any(a is not b for a, b in zip(jax.tree.leaves(self.params), jax.tree.leaves(state), strict=True)):
            raise ValueError("RollingPolicy: the model's state does not flatten like its pure dict")
        uses_offset = model_config.offset_conditioning
        merge = self.merge
        merge_step = functools.partial(self.merge, step_params=True)

        def encode_context(params, obs) -> PrefixContext:
            return merge(params).prefill(obs)

        def encode_context_into(params, obs, spare) -> PrefixContext:
            del spare  # donated: the context is written into its buffers
            return merge(params).prefill(obs)

        # The images stage takes SigLIP's parameters and the cameras' images alone: at pi0.5
        # size 22 argument leaves against (params, obs)'s 58, each about 2 us of the host's
        # dispatch on an H100 host, before the prefill's first kernel (benchmarks/RESULTS.md).
        siglip_graphdef, siglip_state = nnx.split(model.PaliGemma.img)
        siglip_treedef = jax.tree.structure(siglip_state)
        if any(a is not b for a, b in zip(jax.tree.leaves(self.params["PaliGemma"]["img"]), jax.tree.leaves(siglip_state), strict=True)):
            raise ValueError("RollingPolicy: SigLIP's state does not flatten like its part of the pure dict")

        def image_inputs(params, obs) -> tuple[dict, list]:
            try:
                siglip_params = params["PaliGemma"]["img"]
            except (KeyError, TypeError):  # not policy.params' tree: say what it should be
                self._check_structure(jax.tree.structure(params), False)
                raise
            return siglip_params, [obs.images[key] for key in model_config.image_keys]

        siglip_params_treedef = jax.tree.structure(self.params["PaliGemma"]["img"])

        def encode_images(siglip_params, images) -> list:
            leaves, treedef = jax.tree.flatten(siglip_params)
            if treedef != siglip_params_treedef:
                raise ValueError(
                    f"SigLIP's parameters (params['PaliGemma']['img']) must have {siglip_treedef.num_leaves} "
                    f"arrays in the structure of this policy's; got a tree of {treedef.num_leaves}"
                )
            siglip = nnx.merge(siglip_graphdef, jax.tree.unflatten(siglip_treedef, leaves))
            return siglip_tokens(siglip, images)

        def encode_layers(params, obs, image_tokens) -> PrefixContext:
            return merge(params).prefill(obs, image_tokens)

        def encode_layers_into(params, obs, image_tokens, spare) -> PrefixContext:
            del spare
            return merge(params).prefill(obs, image_tokens)

        def copy_context(context: PrefixContext) -> PrefixContext:
            return jax.tree.map(jnp.copy, context)

        def rolling_step(params, state, context, delta, robot_state, fop_obs=None):
            return rolling_update(merge_step(params), config, state, context, robot_state, delta, fop_obs)

        def synchronous_updates(params, state, context, robot_state, delta0):
            """The K updates of the synchronous protocol, p = 0..K-1, against one context.

            pi0.5 reads the K updates' adaRMS modulations from a ModulationTable of offsets
            0..K-1 built in the same call: the modulation weights are read once, not K times
            (so, as in `rolling_step_table`, a state with a slot time off the grid k / K, which
            no rolling update makes, gives NaN actions).
            """
            model = merge_step(params)
            batch = robot_state.shape[0]
            table = None
            if model_config.pi05:
                max_offset = config.num_slots - 1 if uses_offset else None
                table = build_modulation_table(model, config, delta0, max_offset)

            def update(state, p):
                if not uses_offset:
                    offset = None
                elif table is not None:
                    offset = jnp.broadcast_to(p, (batch,))
                else:
                    offset = jnp.broadcast_to(temporal_offset(p, config.num_slots, delta0), (batch,))
                actions, state = rolling_update(
                    model, config, state, context, robot_state, offset, table=table
                )
                return state, actions

            # Unrolled in the serving layout, like its layers (count_kernels.py: 3626 kernel
            # launches per call on an H100 against 4511 as a loop).
            state, actions = jax.lax.scan(
                update, state, jnp.arange(config.num_slots), unroll=model.PaliGemma.llm.unroll
            )
            return jnp.moveaxis(actions, 0, 1), state

        def denoise_chunk(params, context, robot_state, noise):
            """The baseline's K full-chunk Euler steps against one context, absolute actions."""
            actions = merge_step(params).denoise(context, robot_state, noise, num_steps=config.num_slots)
            return to_absolute(config.relative_dims, actions, robot_state.astype(jnp.float32))

        def modulation_table(params, delta0, max_offset):
            return build_modulation_table(
                merge_step(params), config, delta0, max_offset if uses_offset else None
            )

        def rolling_step_table(params, table, state, context, p, robot_state, fop_obs=None):
            model = merge_step(params)
            return rolling_update(model, config, state, context, robot_state, p, fop_obs, table)

        self.prefill_gemms = prefill_gemms
        self.prefill_attention = prefill_attention
        options = PREFILL_COMPILER_OPTIONS[prefill_gemms]
        prefill_jit = functools.partial(jax.jit, compiler_options=options) if options else jax.jit
        images = prefill_jit(encode_images)
        self.encode_context = TwoStagePrefill(
            JitWithOptions(encode_context, options), images, prefill_jit(encode_layers), image_inputs
        )
        # keep_unused: the spare is never read, and jit would otherwise drop it, and the aliasing.
        self.encode_context_into = TwoStagePrefill(
            JitWithOptions(encode_context_into, options, donate_argnums=2, keep_unused=True),
            images,
            prefill_jit(encode_layers_into, donate_argnums=3, keep_unused=True),
            image_inputs,
        )
        self.copy_context = jax.jit(copy_context)
        self.rolling_step = jax.jit(rolling_step, donate_argnums=1)
        self.modulation_table = jax.jit(modulation_table, static_argnums=2)
        self.rolling_step_table = jax.jit(rolling_step_table, donate_argnums=2)
        self.synchronous_updates = jax.jit(synchronous_updates, donate_argnums=1)
        self.denoise_chunk = jax.jit(denoise_chunk)

    def synchronous_chunk(self, params, state: RollingState, obs, delta0=0.0):
        """The paper's synchronous protocol: one prefill, then K updates with p = 0..K-1 ->
        (actions [B, K, h, A], new state). Two executables, `encode_context` and
        `synchronous_updates` (which donates `state`), so that each keeps its own GEMM
        compilation (`prefill_gemms`); traced inside another transformation, one program."""
        context = self.encode_context(params, obs)
        return self.synchronous_updates(params, state, context, obs.state, delta0)

    def full_denoise_chunk(self, params, obs, noise: Array) -> Array:
        """The baseline with the same budget: one prefill, K full-chunk Euler steps from
        `noise` [B, H, A] -> absolute actions [B, H, A]; `encode_context` then `denoise_chunk`,
        as in `synchronous_chunk`."""
        return self.denoise_chunk(params, self.encode_context(params, obs), obs.state, noise)

    def step_params(self, params: dict) -> dict:
        """The part of `params` (a tree like `policy.params`) that the functions after the
        prefill read, as a new dict over the same arrays (see the class docstring)."""
        self._check_structure(jax.tree.structure(params), step_params=False)
        return without_prefill_only(params)

    def merge(self, params: dict, step_params: bool = False) -> Pi0:
        """The model (in the policy's layout) over `params`, a tree like `policy.params`; with
        step_params, `step_params(...)`'s tree is taken too, the leaves it lacks entering as
        `LeftOutParam`s, so that reading one fails and names it."""
        leaves, treedef = jax.tree.flatten(params)
        if step_params and treedef == self._step_treedef:
            given = iter(leaves)
            leaves = [next(given) if stand_in is None else stand_in for stand_in in self._stand_ins]
        else:
            self._check_structure(treedef, step_params)
        return nnx.merge(self.graphdef, jax.tree.unflatten(self._state_treedef, leaves))

    def _check_structure(self, treedef, step_params: bool) -> None:
        """Raises ValueError unless `treedef` is policy.params' structure (the message names
        step_params' too where `step_params` says it is also taken)."""
        if treedef == self._params_treedef:
            return
        also = f" or of its step_params ({self._step_treedef.num_leaves} arrays)" if step_params else ""
        raise ValueError(
            f"params does not have the structure of this policy's params (policy.params, "
            f"{self._params_treedef.num_leaves} arrays){also}; got {treedef.num_leaves} arrays"
        )

    def init_state(self, rng: Array, batch: int, state: Array | None = None) -> RollingState:
        return init_rolling_state(rng, batch, self.config, self.model_config.action_dim, state)
