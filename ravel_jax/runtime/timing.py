"""Per-dispatch timing records and their P50 / P95 summaries.

Observation age follows the paper's appendix: A_k = t_dispatch_k - t_obs_s(k), the time from
receiving the source observation of action k (the observation whose VLM context produced it) to
dispatching it. An action that is held (re-dispatched) keeps its original source timestamp. All
times are seconds on the runtime's clock; summaries report milliseconds.
"""

from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np


@dataclasses.dataclass(frozen=True)
class TickRecord:
    """One control tick of the action loop.

    tick: index from 0. started_at / dispatched_at: when the tick began and when its action was
    on the host, ready to send (s). source_obs_time: receipt time of the observation whose context
    produced the action (s). offset: p, control steps between that observation and this tick.
    held: the loop re-dispatched the last action instead of stepping. scheduled_at: the tick's
    slot start on a fixed-rate schedule (None when ticks are driven by requests). deadline: when
    the action was due (s), None without a schedule.
    """

    tick: int
    started_at: float
    dispatched_at: float
    source_obs_time: float
    offset: int
    held: bool
    scheduled_at: float | None = None
    deadline: float | None = None

    @property
    def observation_age(self) -> float:
        return self.dispatched_at - self.source_obs_time

    @property
    def duration(self) -> float:
        return self.dispatched_at - self.started_at

    @property
    def missed_deadline(self) -> bool:
        return self.deadline is not None and self.dispatched_at > self.deadline


def percentile(values, q: float) -> float:
    """The q-th percentile (numpy's linear interpolation); NaN for no values."""
    values = np.asarray(values, np.float64)
    return float(np.percentile(values, q)) if values.size else math.nan


class TimingLog:
    """Thread-safe list of TickRecords with the summary the benchmark and the server report."""

    def __init__(self):
        self._records: list[TickRecord] = []
        self._lock = threading.Lock()

    def add(self, record: TickRecord) -> None:
        with self._lock:
            self._records.append(record)

    def records(self) -> list[TickRecord]:
        with self._lock:
            return list(self._records)

    def summary(self) -> dict[str, float]:
        """Milliseconds unless named otherwise, over all ticks recorded:

        age_p50 / age_p95: observation age. tick_p50 / tick_p95 / tick_max: tick duration.
        start_late_p50 / start_late_p95: how late ticks began after their scheduled slot.
        interval_std: standard deviation of the time between consecutive dispatches (jitter).
        rate_hz: dispatches per second between the first and the last dispatch. misses: ticks
        dispatched after their deadline (count). held: ticks that held the last action (count).
        """
        records = self.records()
        ages = [1e3 * r.observation_age for r in records]
        durations = [1e3 * r.duration for r in records]
        late = [1e3 * (r.started_at - r.scheduled_at) for r in records if r.scheduled_at is not None]
        dispatches = np.asarray([r.dispatched_at for r in records], np.float64)
        intervals = 1e3 * np.diff(dispatches)
        span = dispatches[-1] - dispatches[0] if records else 0.0
        return {
            "ticks": len(records),
            "age_p50": percentile(ages, 50),
            "age_p95": percentile(ages, 95),
            "tick_p50": percentile(durations, 50),
            "tick_p95": percentile(durations, 95),
            "tick_max": max(durations) if durations else math.nan,
            "start_late_p50": percentile(late, 50),
            "start_late_p95": percentile(late, 95),
            "interval_std": float(np.std(intervals)) if intervals.size else math.nan,
            "rate_hz": (len(records) - 1) / span if span > 0 else math.nan,
            "misses": sum(r.missed_deadline for r in records),
            "held": sum(r.held for r in records),
        }
