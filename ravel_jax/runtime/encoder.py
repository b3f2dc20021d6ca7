"""Contexts that the caller keeps, encoded as fast as contexts that are freed at once.

XLA runs the prefill as CUDA graphs and records them again on the host whenever a buffer they
use has moved since the last call, while the GPU waits. A caller that keeps each context while
the next one is encoded, as the runtime's context worker does (the action loop reads the
published context until the next is ready), makes every prefill's outputs land in new
buffers: on H100 hosts that re-recording cost 2.6-4.7 ms a prefill of about 10.5
(benchmarks/RESULTS.md, "The prefill's CUDA graphs").

`ContextEncoder` keeps one working context of its own. Every call encodes into its buffers
(`RollingPolicy.encode_context_into`, which donates them), so the prefill's graphs find every
buffer where it was, and returns a copy in new buffers (`RollingPolicy.copy_context`, a graph of
a few copies) for the caller to keep for as long as it likes. The copy of a pi0.5 context
(18 MB) is what the caller pays instead of the re-recording. The first call makes the working
context with a plain `encode_context` (whose outputs carry the shardings that the spare must
have for one executable to serve every call) and then encodes into it, so that both executables
are compiled by the first call, not by a later one that a control loop is waiting on.
"""

from __future__ import annotations

import jax

from ravel_jax.models.pi0 import PrefixContext
from ravel_jax.observation import Observation
from ravel_jax.rolling import RollingPolicy


class ContextEncoder:
    """observation -> PrefixContext in buffers of its own, for `policy` over `params`.

    Not thread-safe: one encoder per thread that encodes (the context worker). A call that
    raises leaves no working context behind; the next starts again as the first did.
    """

    def __init__(self, policy: RollingPolicy, params: dict):
        self.policy = policy
        self.params = params
        self._work: PrefixContext | None = None

    def __call__(self, obs: Observation) -> PrefixContext:
        work, self._work = self._work, None
        if work is None:
            work = self.policy.encode_context(self.params, obs)
        work = self.policy.encode_context_into(self.params, obs, work)
        self._work = work
        return self.policy.copy_context(work)

    def working_buffers(self) -> list[int] | None:
        """The device addresses of the working context's arrays (None before the first call):
        what stays put from call to call."""
        if self._work is None:
            return None
        return [leaf.unsafe_buffer_pointer() for leaf in jax.tree.leaves(self._work)]
