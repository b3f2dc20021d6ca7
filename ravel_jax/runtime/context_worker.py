"""The newest observation, the newest VLM context, and the thread that turns one into the other.

Two boards hand data between the action loop and the context worker, each holding only the
newest item (older ones are dropped, never queued):

  ObservationBoard: the newest observation with its receipt timestamp and a sequence number.
  ContextBoard: the newest published PrefixContext with the timestamp and sequence number of the
    observation it was encoded from.

Double buffering: a published context is an immutable set of device arrays. The worker encodes
the next one while the action loop reads the published one (the action loop's default encoder,
`ravel_jax.runtime.encoder.ContextEncoder`, encodes into buffers of its own and publishes a copy
in fresh ones), and publishing swaps one reference under a lock; no function ever donates a
published context, so the loop can never see one half-written or freed.

`ContextWorker` (the threads design of DESIGN.md section 4) encodes the newest observation
whenever one newer than the last it encoded is there. A failed encode is logged and counted,
and the previous context stays published: the action loop never waits on the worker.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from typing import Any, Callable

import jax

from ravel_jax.models.pi0 import PrefixContext
from ravel_jax.observation import Observation
from ravel_jax.runtime.clock import Clock

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class StampedObservation:
    """obs: the model input (batch B). timestamp: receipt time of its last camera image (s, on
    the runtime clock). seq: 0, 1, ... in order of arrival. fop_obs: the same observation for
    the Fast Observation Pathway (a `FopObservation`), None for a model without FOP."""

    obs: Observation
    timestamp: float
    seq: int
    fop_obs: Any = None


@dataclasses.dataclass(frozen=True)
class PublishedContext:
    """context: the prefix KV cache of observation `obs_seq`, received at `obs_time` (s);
    published_at: when it became available to the action loop (s)."""

    context: PrefixContext
    obs_time: float
    obs_seq: int
    published_at: float


class _Latest:
    """The newest item and a condition to wait for a newer one (by `seq`)."""

    def __init__(self):
        self._item = None
        self._cond = threading.Condition()

    def _put(self, item) -> None:
        with self._cond:
            self._item = item
            self._cond.notify_all()

    def latest(self):
        with self._cond:
            return self._item

    def wait_newer(self, seq: int, timeout: float, seq_of: Callable):
        """The newest item with seq_of(item) > seq, or None after `timeout` seconds."""
        with self._cond:
            self._cond.wait_for(
                lambda: self._item is not None and seq_of(self._item) > seq, timeout=timeout
            )
            item = self._item
            return item if item is not None and seq_of(item) > seq else None

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()


class ObservationBoard(_Latest):
    def __init__(self):
        super().__init__()
        self._count = 0

    def put(self, obs: Observation, timestamp: float, fop_obs: Any = None) -> StampedObservation:
        with self._cond:
            stamped = StampedObservation(obs, timestamp, self._count, fop_obs)
            self._count += 1
        self._put(stamped)
        return stamped

    def latest(self) -> StampedObservation | None:
        return super().latest()

    def wait_newer(self, seq: int, timeout: float) -> StampedObservation | None:
        return super().wait_newer(seq, timeout, lambda item: item.seq)


class ContextBoard(_Latest):
    def publish(self, published: PublishedContext) -> None:
        self._put(published)

    def latest(self) -> PublishedContext | None:
        return super().latest()

    def wait_newer(self, seq: int, timeout: float) -> PublishedContext | None:
        return super().wait_newer(seq, timeout, lambda item: item.obs_seq)


class ContextWorker:
    """A thread that encodes the newest observation and publishes its context.

    encode: Observation -> PrefixContext (e.g. `functools.partial(policy.encode_context,
    params)`); the worker waits for the result before publishing, so `published_at` is when the
    context is really there. `failures` counts encodes that raised.
    """

    POLL_S = 0.05

    def __init__(
        self,
        encode: Callable[[Observation], PrefixContext],
        observations: ObservationBoard,
        contexts: ContextBoard,
        clock: Clock,
        *,
        name: str = "ravel-context-worker",
    ):
        self._encode = encode
        self._observations = observations
        self._contexts = contexts
        self._clock = clock
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.failures = 0
        self.encoded = 0

    def start(self, after_seq: int) -> None:
        """Starts encoding observations newer than `after_seq`."""
        self._last_seq = after_seq
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            stamped = self._observations.wait_newer(self._last_seq, self.POLL_S)
            if stamped is None:
                continue
            self._last_seq = stamped.seq
            try:
                context = jax.block_until_ready(self._encode(stamped.obs))
            except Exception:
                self.failures += 1
                current = self._contexts.latest()
                log.exception(
                    "context worker: encoding observation %d failed; the action loop keeps the "
                    "context of observation %s",
                    stamped.seq,
                    None if current is None else current.obs_seq,
                )
                continue
            self.encoded += 1
            self._contexts.publish(
                PublishedContext(context, stamped.timestamp, stamped.seq, self._clock.now())
            )

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def close(self, timeout: float = 30.0) -> None:
        """Stops the thread; waits up to `timeout` s for an encode in flight to finish."""
        self._stop.set()
        self._observations.wake()
        if self._thread.ident is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.error("context worker %s did not stop within %.1f s", self._thread.name, timeout)
