"""Waiting for a device result by polling it, not by sleeping on it.

`jax.block_until_ready` (and np.asarray of a result in flight) puts the calling thread to sleep
until the runtime wakes it once the result is there. Its core goes idle meanwhile, and the next
call it dispatches runs slowly; the result itself is not ready any sooner when polled (0.29-0.31
ms from the GPU's last kernel either way, profiled on an H200). On one H100 host, in turns, the
rolling step's wall was 1.267-1.284 ms waited for so, and 1.024-1.057 ms polled by
`spin_until_ready` (0.80x-0.83x; P95 1.13-1.14 against 1.73-1.78 ms); encode_context 9.28-9.33
against 9.79-9.88 ms, prefill + 10 steps 16.11-16.12 against 16.69-16.74. The step's dispatch
alone fell from 0.315 to 0.120 ms (benchmarks/RESULTS.md, "results polled").

The action loop and `Policy.infer` wait so. A caller of `RollingPolicy`'s functions can too:
np.asarray(spin_until_ready(actions)). The cost is one CPU core busy for the wait. Each poll
releases the GIL (`time.sleep(0)`), so that another thread (a context worker dispatching a
prefill) is not held up by the spinning one.
"""

from __future__ import annotations

import time

import jax


def spin_until_ready(tree):
    """Returns `tree` once every leaf with an `is_ready()` (a jax.Array) is ready, polling each
    and yielding the GIL between polls; other leaves (numpy arrays, numbers) pass as they are.
    A failed computation reads as ready, and its error is raised where its values are read
    (np.asarray), as after `jax.block_until_ready`."""
    for leaf in jax.tree.leaves(tree):
        is_ready = getattr(leaf, "is_ready", None)
        if is_ready is not None:
            while not is_ready():
                time.sleep(0)
    return tree
