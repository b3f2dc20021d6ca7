"""What one websocket connection runs: synchronous chunks, or the rolling loop of one robot.

`SyncSession.infer`: openpi's behaviour, one full-chunk denoise per request through
`Policy.infer`; the reply's "actions" are [H, d] robot actions.

`RollingSession.infer`: each request is one control tick of a per-connection `ActionLoop`. The
observation becomes the loop's newest (stamped with the time its message arrived), the first
request cold-starts the loop, and the reply's "actions" are the released slot's h robot actions,
[h, d], while the context refreshes in the background (threads) or piece by piece
(interleaved). `policy_timing` adds `observation_age_ms` (receipt of the source observation to
the reply being ready), `offset` (p, control steps) and `held`.

Both take a decoded request (`check_request` first) and return the reply dict; RavelErrors
(a bad request) propagate to the server, which answers them. `policy_server` builds the server
of a policy in either mode, compiled before it listens.
"""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np

from ravel_jax.models.fop import FopObservation
from ravel_jax.observation import Observation
from ravel_jax.policy import Policy
from ravel_jax.rolling import RollingConfig
from ravel_jax.runtime.action_loop import ActionLoop, RuntimeConfig
from ravel_jax.runtime.clock import Clock, ManualClock, MonotonicClock
from ravel_jax.runtime.kernels import RuntimeKernels
from ravel_jax.serving.requests import check_request
from ravel_jax.serving.server import DEFAULT_MAX_REQUEST_BYTES, PolicyServer


class SyncSession:
    """openpi's synchronous serving; `lock` serialises the shared Policy across connections."""

    def __init__(self, policy: Policy, lock: threading.Lock):
        self._policy = policy
        self._lock = lock

    def infer(self, request, received_at: float) -> dict:
        del received_at
        raw = check_request(request)
        with self._lock:
            return self._policy.infer(raw)

    def close(self) -> None:
        pass


_session_ids = itertools.count()


class RollingSession:
    """One robot's rolling loop; `kernels` are compiled once and shared by all sessions."""

    def __init__(
        self, policy: Policy, kernels: RuntimeKernels, config: RuntimeConfig, clock: Clock, seed: int = 0
    ):
        self._policy = policy
        self._clock = clock
        self._fop_keys = kernels.model_config.fop_image_keys
        self.loop = ActionLoop(
            kernels, config, clock=clock, seed=seed,
            name=f"ravel-context-worker-{next(_session_ids)}",
        )
        self._started = False

    def infer(self, request, received_at: float) -> dict:
        start = time.perf_counter()
        obs = self._policy.transforms.observation(check_request(request))
        self.loop.observe(obs, received_at, self._fop_observation(obs))
        if not self._started:
            self.loop.start()
            self._started = True
        dispatch = self.loop.tick()
        actions = self._policy.transforms.actions_out(dispatch.actions)[0]
        record = dispatch.record
        return {
            "actions": actions,
            "policy_timing": {
                "infer_ms": (time.perf_counter() - start) * 1e3,
                "observation_age_ms": (self._clock.now() - record.source_obs_time) * 1e3,
                "offset": record.offset,
                "held": record.held,
            },
        }

    def _fop_observation(self, obs):
        if not self._fop_keys:
            return None
        return FopObservation(images={key: obs.images[key] for key in self._fop_keys}, state=obs.state)

    def close(self) -> None:
        self.loop.close()


MODES = ("sync", "rolling")


def policy_server(
    policy: Policy,
    mode: str,
    *,
    runtime_config: RuntimeConfig | None = None,
    actions_per_slot: int | None = None,
    pieces: int = 4,
    layout: str = "stacked",
    attention: str = "xla",
    balance: str = "flops",
    modulation: str = "dense",
    host: str = "127.0.0.1",
    port: int = 0,
    max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
    warmup: bool = True,
) -> PolicyServer:
    """The server of `policy` in `mode` ("sync" or "rolling"), compiled before it listens.

    Rolling mode: K = action_horizon / actions_per_slot slots of h = actions_per_slot actions
    (default: the h the policy was trained with, `Policy.actions_per_slot`, else 1; the
    policy's relative dims are converted back, so replies hold absolute actions);
    `pieces` is the prefill split (interleaved design: one piece per tick; threads design: the
    worker dispatches piece by piece, so a rolling step waits behind one piece at most);
    `layout` the rolling kernels' weight layout ("stacked": openpi's arrays and numerics;
    "serving": fused and unrolled, faster on a GPU) and `attention` their attention ("xla":
    openpi's numerics; "cudnn": fused kernels, GPU only), see `RollingPolicy`; `balance` how
    the pieces are cut ("flops", or "measured" on this device, `RuntimeKernels`); `modulation`
    where a step's adaRMS modulations come from ("dense" weights, or a precomputed "table",
    pi0.5 only, `RuntimeKernels`). The metadata frame names the mode and its settings,
    among them `prefill_gemms` and `prefill_attention`, the prefill's GEMMs and attention that
    `RollingPolicy` took for this device.
    """
    config = policy.model.config
    metadata = {
        "mode": mode,
        "model": config.kind,
        "action_horizon": config.action_horizon,
        "robot_action_dim": policy.transforms.robot_action_dim,
        **policy.metadata,
    }
    if mode == "sync":
        lock = threading.Lock()
        if warmup:
            policy.infer(placeholder_request(policy))
        metadata["actions_per_reply"] = config.action_horizon
        make_session = lambda: SyncSession(policy, lock)  # noqa: E731
        clock = MonotonicClock()
    elif mode == "rolling":
        runtime_config = runtime_config or RuntimeConfig()
        if policy.transforms.delta_action_mask is not None:
            raise ValueError(
                "rolling mode cannot serve openpi delta actions (delta_action_mask): a slot is "
                "denoised across several observations, so no one raw state makes it absolute; "
                "serve it in sync mode, or fine-tune with relative_dims (RAVEL's relative mode)"
            )
        trained = policy.actions_per_slot
        if actions_per_slot is None:
            actions_per_slot = trained or 1
        elif trained is not None and actions_per_slot != trained:
            raise ValueError(
                f"actions_per_slot={actions_per_slot}: the policy was trained with slots of "
                f"{trained} actions (its ravel.json); leave actions_per_slot out"
            )
        if config.action_horizon % actions_per_slot:
            raise ValueError(
                f"actions_per_slot={actions_per_slot} does not divide the action horizon "
                f"{config.action_horizon}"
            )
        rolling_config = RollingConfig(
            config.action_horizon // actions_per_slot, actions_per_slot, policy.relative_dims
        )
        kernels = RuntimeKernels(
            policy.model, rolling_config, pieces, layout, attention, balance, modulation
        )
        clock = MonotonicClock()
        if warmup:
            compile_loop(kernels, runtime_config)
        metadata.update(
            actions_per_reply=actions_per_slot,
            num_slots=rolling_config.num_slots,
            relative_dims=None if policy.relative_dims is None else list(policy.relative_dims),
            layout=layout,
            attention=attention,
            prefill_gemms=kernels.policy.prefill_gemms,
            prefill_attention=kernels.policy.prefill_attention,
            design=runtime_config.design,
            control_hz=runtime_config.control_hz,
            delta0=runtime_config.delta0,
            max_offset=runtime_config.max_offset,
            pieces=len(kernels.pieces),
            balance=balance,
            modulation=modulation,
        )
        make_session = lambda: RollingSession(policy, kernels, runtime_config, clock)  # noqa: E731
    else:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return PolicyServer(
        make_session, metadata, host=host, port=port, max_request_bytes=max_request_bytes,
        clock=clock.now,
    )


def placeholder_request(policy: Policy) -> dict:
    """A raw observation of the policy's shapes (zero images and state), for compiling."""
    config = policy.model.config
    size = config.vision.image_size
    return {
        "image": {key: np.zeros((size, size, 3), np.uint8) for key in config.image_keys},
        "state": np.zeros(policy.transforms.norm_stats["state"].dim, np.float32),
        "prompt": "warm up",
    }


def compile_loop(kernels: RuntimeKernels, config: RuntimeConfig) -> None:
    """Runs a throwaway loop on a manual clock through every function its design calls."""
    obs = Observation.zeros(kernels.model_config, 1)
    fop_keys = kernels.model_config.fop_image_keys
    fop_obs = (
        FopObservation(images={key: obs.images[key] for key in fop_keys}, state=obs.state)
        if fop_keys
        else None
    )
    loop = ActionLoop(kernels, config, clock=ManualClock(), name="ravel-context-worker-warmup")
    loop.observe(obs, fop_obs=fop_obs)
    loop.start()
    try:
        for _ in range(len(kernels.pieces) + 1):
            loop.observe(obs, fop_obs=fop_obs)
            loop.tick()
    finally:
        loop.close()
