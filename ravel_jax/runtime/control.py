"""A fixed-rate control loop around `ActionLoop.tick`, as a robot or a simulator runs it.

Tick k owns the slot [s_k, s_k + 1 / control_hz): it starts at s_k (or as soon as the previous
tick returns, when that is later) and its deadline is the end of its slot. A tick that ends past
its deadline is a deadline miss. Slots that passed whole while a tick overran are skipped, not
run back to back, so the loop never bursts to catch up; `skipped` counts them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

from ravel_jax.runtime.action_loop import ActionLoop, Dispatch


@dataclasses.dataclass
class ControlRun:
    """dispatches: every tick's Dispatch, in order. skipped: control slots no tick ran in."""

    dispatches: list[Dispatch]
    skipped: int


def run_fixed_rate(
    loop: ActionLoop,
    num_ticks: int,
    before_tick: Callable[[int, float], None] | None = None,
) -> ControlRun:
    """Runs `num_ticks` ticks at `loop.config.control_hz` on the loop's clock.

    before_tick(k, slot_start) runs just before tick k (e.g. a camera delivering a frame with
    `loop.observe`). The loop must have started.
    """
    period = loop.config.period
    clock = loop.clock
    slot = clock.now()
    dispatches, skipped = [], 0
    for k in range(num_ticks):
        behind = clock.now() - (slot + period)
        if behind > 0:
            missed = math.ceil(behind / period)
            slot += missed * period
            skipped += missed
        clock.sleep_until(slot)
        if before_tick is not None:
            before_tick(k, slot)
        dispatches.append(loop.tick(scheduled_at=slot, deadline=slot + period))
        slot += period
    return ControlRun(dispatches, skipped)
