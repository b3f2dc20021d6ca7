"""The clocks the runtime reads: the host's monotonic clock, or a manual one that tests and
simulators advance. Times are float seconds on one clock; only differences are meaningful.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Seconds on this clock."""

    def sleep_until(self, deadline: float) -> None:
        """Returns once `now() >= deadline` (at once if it already is)."""


class MonotonicClock:
    """`time.perf_counter`: the host clock observations and dispatches are stamped with."""

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, deadline: float) -> None:
        remaining = deadline - time.perf_counter()
        if remaining > 0:
            time.sleep(remaining)


class ManualClock:
    """Time moves only when `advance` or `sleep_until` moves it: ticks are driven, not waited.

    `sleep_until` jumps the clock forward to the deadline, so a fixed-rate loop on this clock
    runs as fast as the host allows with exact, reproducible timestamps.
    """

    def __init__(self, start: float = 0.0):
        self._now = float(start)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._now

    def advance(self, seconds: float) -> float:
        if seconds < 0:
            raise ValueError(f"a clock cannot go back: advance({seconds})")
        with self._lock:
            self._now += seconds
            return self._now

    def sleep_until(self, deadline: float) -> None:
        with self._lock:
            self._now = max(self._now, float(deadline))
