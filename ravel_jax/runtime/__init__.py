"""RAVEL's asynchronous runtime: a context worker (or an interleaved prefill) keeps the newest
VLM context fresh while an action loop runs one rolling update per control tick.

`RuntimeKernels` compiles the functions once per model; `ActionLoop` runs one set of robots;
`ContextEncoder` encodes contexts that a caller keeps without moving the prefill's buffers;
`run_fixed_rate` drives it at the control rate; `TimingLog` keeps observation age, tick time and
deadline misses.
"""

from ravel_jax.runtime.action_loop import ActionLoop, Dispatch, RuntimeConfig
from ravel_jax.runtime.clock import ManualClock, MonotonicClock
from ravel_jax.runtime.context_worker import ContextBoard, ObservationBoard, PublishedContext
from ravel_jax.runtime.control import ControlRun, run_fixed_rate
from ravel_jax.runtime.encoder import ContextEncoder
from ravel_jax.runtime.kernels import RuntimeKernels
from ravel_jax.runtime.timing import TickRecord, TimingLog

__all__ = [
    "ActionLoop",
    "ContextBoard",
    "ContextEncoder",
    "ControlRun",
    "Dispatch",
    "ManualClock",
    "MonotonicClock",
    "ObservationBoard",
    "PublishedContext",
    "RuntimeConfig",
    "RuntimeKernels",
    "TickRecord",
    "TimingLog",
    "run_fixed_rate",
]
