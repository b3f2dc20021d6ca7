"""The action loop: one rolling update per control tick against the newest VLM context.

Each tick (paper section 3.2):
  1. takes the newest published context and the newest observation;
  2. p = round((tick start - receipt time of the context's observation) * control_hz), the
     context's age in control steps, and delta = p / K + delta0 (`temporal_offset`);
  3. runs `rolling_step` with delta (with kernels of modulation "table", `rolling_step_table`
     with p and the loop's ModulationTable), the newest observation's robot state and, for a
     model with FOP, the newest observation as `fop_obs`; the released slot's h actions are
     dispatched, stamped with the context's observation time, once the loop has polled them
     ready (`spin_until_ready`, which beats sleeping in `block_until_ready` by about 0.1 ms).

Designs (DESIGN.md section 4), `RuntimeConfig.design`:
  "threads": a `ContextWorker` thread encodes the newest observation whenever one newer than
    its last is there, and publishes the context; ticks never wait for it. With kernels of N > 1
    pieces the worker dispatches the prefill piece by piece and waits for each, so on a single
    device stream a rolling step queues behind at most one piece instead of the whole prefill.
  "interleaved": no thread; each tick runs one piece of the prefill of the newest observation
    next to its rolling update, so a context is published every `pieces` ticks while
    observations keep coming. A piece other than the last is dispatched after the tick's step,
    so the action is released as soon as the step is done and the piece runs on the device
    while the loop waits for the next tick (the next step queues behind it). The tick that runs
    the last piece steps against the context it has just finished (`finishing_tick`, one jitted
    call). With N pieces a context is used at offsets N - 1 .. 2N - 2; at the later ones the
    action is out one step after the tick starts.

Faults: a slow or failed encode leaves the last context in use, so p keeps growing. Once
p > max_offset the loop holds: it re-dispatches the last action (with its original source
timestamp) without stepping the buffer, logs why, and steps again as soon as a fresh context
makes p <= max_offset. The first tick after `start` always steps (there is no action to hold).

Clocks: every time is seconds on the injected clock (`MonotonicClock` by default); drive a
`ManualClock` to run the loop in simulated time.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any, Callable, Literal

import jax
import jax.numpy as jnp
import numpy as np

from ravel_jax.observation import Observation
from ravel_jax.runtime.clock import Clock, MonotonicClock
from ravel_jax.runtime.context_worker import (
    ContextBoard,
    ContextWorker,
    ObservationBoard,
    PublishedContext,
    StampedObservation,
)
from ravel_jax.runtime.encoder import ContextEncoder
from ravel_jax.runtime.kernels import RuntimeKernels
from ravel_jax.ready import spin_until_ready
from ravel_jax.runtime.timing import TickRecord, TimingLog

log = logging.getLogger(__name__)

DESIGNS = ("threads", "interleaved")


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    """control_hz: the control rate p is counted in (ticks per second). delta0: the offset bias
    added to p / K. max_offset: the largest p (control steps) the loop steps with; beyond it
    it holds the last action. design: "threads" or "interleaved" (the prefill is then split
    into the kernels' pieces)."""

    control_hz: float = 30.0
    delta0: float = 0.0
    max_offset: int = 30
    design: Literal["threads", "interleaved"] = "threads"

    def __post_init__(self):
        if self.design not in DESIGNS:
            raise ValueError(f"design must be one of {DESIGNS}, got {self.design!r}")
        if self.control_hz <= 0:
            raise ValueError(f"control_hz must be > 0, got {self.control_hz}")
        if self.max_offset < 0:
            raise ValueError(f"max_offset must be >= 0 control steps, got {self.max_offset}")

    @property
    def period(self) -> float:
        return 1.0 / self.control_hz


@dataclasses.dataclass(frozen=True)
class Dispatch:
    """actions: [B, h, A] normalised model actions of the released slot (numpy float32).
    record: the tick's timing. hold_reason: why the action was held, None when it was stepped."""

    actions: np.ndarray
    record: TickRecord
    hold_reason: str | None = None


@dataclasses.dataclass
class _Job:
    """An interleaved prefill in progress: the next piece to run on `source`."""

    source: StampedObservation
    piece: int = 0
    carry: Any = None


class ActionLoop:
    """The rolling action loop of one set of B robots.

    Call `observe` with every new observation, `start` once (cold start: the first context is
    encoded synchronously), then `tick` at the control rate; `close` stops the worker thread.

    encode: the threads design's encoder, Observation -> PrefixContext; by default a
      `ContextEncoder` over the kernels' jitted prefill, or, where the kernels cut the prefill
      into pieces, the pieces one after another. Tests pass a slow or failing one.
    """

    def __init__(
        self,
        kernels: RuntimeKernels,
        config: RuntimeConfig,
        *,
        clock: Clock | None = None,
        seed: int = 0,
        encode: Callable[[Observation], Any] | None = None,
        name: str = "ravel-context-worker",
    ):
        if config.delta0 != 0.0 and not kernels.model_config.offset_conditioning:
            raise ValueError(
                f"delta0={config.delta0} needs a model with offset conditioning; this one has none"
            )
        self.kernels = kernels
        self.config = config
        self.clock = clock or MonotonicClock()
        self.observations = ObservationBoard()
        self.contexts = ContextBoard()
        self.timing = TimingLog()
        self._rng = jax.random.key(seed)
        self._encode = encode or self._default_encoder()
        self._worker = (
            ContextWorker(self._encode, self.observations, self.contexts, self.clock, name=name)
            if config.design == "threads"
            else None
        )
        self._state = None
        self._job: _Job | None = None
        self._last_job_seq = -1
        self._last: Dispatch | None = None
        self._held_since: int | None = None
        self._ticks = 0
        self._step_params = kernels.step_params(config.delta0, config.max_offset)
        self._tick_params = kernels.tick_params(self._step_params)

    def _default_encoder(self) -> Callable[[Observation], Any]:
        kernels = self.kernels
        if len(kernels.pieces) == 1:
            # The published context is kept while the next one is encoded: encoded in place.
            return ContextEncoder(kernels.policy, kernels.params)

        def encode_in_pieces(obs):
            carry = None
            for i in range(len(kernels.pieces)):
                carry = jax.block_until_ready(kernels.piece_only(i)(kernels.params, carry, obs))
            return carry

        return encode_in_pieces

    # -- inputs ---------------------------------------------------------------------------------

    def observe(
        self, obs: Observation, timestamp: float | None = None, fop_obs: Any = None
    ) -> StampedObservation:
        """Makes `obs` the newest observation, received at `timestamp` (default: now)."""
        return self.observations.put(obs, self.clock.now() if timestamp is None else timestamp, fop_obs)

    def start(self) -> PublishedContext:
        """Cold start: encodes the newest observation now, publishes it, starts the worker."""
        if self._state is not None:
            raise RuntimeError("the action loop has already started")
        source = self.observations.latest()
        if source is None:
            raise RuntimeError("observe() an observation before start()")
        context = jax.block_until_ready(self._encode(source.obs))
        published = PublishedContext(context, source.timestamp, source.seq, self.clock.now())
        self.contexts.publish(published)
        self._last_job_seq = source.seq
        self._rng, rng = jax.random.split(self._rng)
        # A copy: the state is donated every tick, and the observation's state buffer is also
        # passed as the robot state.
        robot_state = jnp.array(source.obs.state, copy=True)
        self._state = self.kernels.init_state(rng, source.obs.batch_size, robot_state)
        if self._worker is not None:
            self._worker.start(after_seq=source.seq)
        return published

    # -- the tick -------------------------------------------------------------------------------

    def offset_steps(self, now: float, obs_time: float) -> int:
        """p: the age at `now` of a context of the observation received at `obs_time`, in
        control steps (nearest integer, >= 0)."""
        return max(0, int(round((now - obs_time) * self.config.control_hz)))

    def tick(self, scheduled_at: float | None = None, deadline: float | None = None) -> Dispatch:
        """One control tick; returns the dispatched action (stepped, or the last one held)."""
        if self._state is None:
            raise RuntimeError("start() the action loop before tick()")
        started = self.clock.now()
        published = self.contexts.latest()
        newest = self.observations.latest()
        job = self._next_job(newest)
        # The tick that finishes an interleaved prefill steps against the context it finishes.
        finishing = job is not None and job.piece == len(self.kernels.pieces) - 1
        source_time = job.source.timestamp if finishing else published.obs_time
        source_seq = job.source.seq if finishing else published.obs_seq
        p = self.offset_steps(started, source_time)
        if self._last is not None and p > self.config.max_offset:
            reason = self._hold_reason(p, source_seq)
            if job is not None:
                self._advance_only(job)
            record = self._record(started, self._last.record.source_obs_time, p, True, scheduled_at, deadline)
            return Dispatch(self._last.actions, record, reason)
        if self._held_since is not None:
            log.info(
                "action loop: stepping again at tick %d after holding %d ticks (context of "
                "observation %d, p = %d)",
                self._ticks, self._ticks - self._held_since, source_seq, p,
            )
            self._held_since = None
        offset = self.kernels.offset(p, newest.obs.batch_size, self.config.delta0)
        if finishing:
            actions, self._state, context = self.kernels.finishing_tick(
                *self._tick_params, job.carry, job.source.obs, self._state, offset, newest.obs.state,
                newest.fop_obs,
            )
            self._finish_piece(job, context)
        else:
            actions, self._state = self.kernels.step(
                *self._step_params, self._state, published.context, offset, newest.obs.state,
                newest.fop_obs,
            )
            if job is not None:
                # Queued behind the step: the action is out when the step is done, and the
                # piece runs while the loop waits for the next tick.
                carry = self.kernels.piece_only(job.piece)(
                    self.kernels.params, job.carry, job.source.obs
                )
                self._finish_piece(job, carry)
        actions = np.asarray(spin_until_ready(actions))
        record = self._record(started, source_time, p, False, scheduled_at, deadline)
        self._last = Dispatch(actions, record)
        return self._last

    def _next_job(self, newest: StampedObservation) -> _Job | None:
        """The interleaved prefill to advance this tick (None: threads design, or nothing new)."""
        if self._worker is not None:
            return None
        if self._job is None and newest.seq > self._last_job_seq:
            self._job = _Job(newest)
            self._last_job_seq = newest.seq
        return self._job

    def _advance_only(self, job: _Job) -> None:
        out = self.kernels.piece_only(job.piece)(self.kernels.params, job.carry, job.source.obs)
        self._finish_piece(job, jax.block_until_ready(out))

    def _finish_piece(self, job: _Job, out) -> None:
        if job.piece == len(self.kernels.pieces) - 1:
            self.contexts.publish(
                PublishedContext(out, job.source.timestamp, job.source.seq, self.clock.now())
            )
            self._job = None
        else:
            job.carry = out
            job.piece += 1

    def _hold_reason(self, p: int, obs_seq: int) -> str:
        reason = (
            f"context of observation {obs_seq} is {p} control steps old "
            f"(max_offset {self.config.max_offset})"
        )
        if self._worker is not None:
            reason += (
                f"; the context worker has published nothing newer "
                f"({self._worker.failures} failed encodes)"
            )
        if self._held_since is None:
            self._held_since = self._ticks
            log.warning("action loop: holding the last action from tick %d: %s", self._ticks, reason)
        return reason

    def _record(self, started, source_time, p, held, scheduled_at, deadline) -> TickRecord:
        record = TickRecord(
            tick=self._ticks,
            started_at=started,
            dispatched_at=self.clock.now(),
            source_obs_time=source_time,
            offset=p,
            held=held,
            scheduled_at=scheduled_at,
            deadline=deadline,
        )
        self.timing.add(record)
        self._ticks += 1
        return record

    # -- lifetime -------------------------------------------------------------------------------

    @property
    def worker(self) -> ContextWorker | None:
        return self._worker

    def close(self) -> None:
        if self._worker is not None:
            self._worker.close()
