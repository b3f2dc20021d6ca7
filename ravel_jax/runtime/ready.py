"""Waiting for a device result by polling it, not by sleeping on it.

`jax.block_until_ready` puts the calling thread to sleep until the runtime wakes it once the
result is there. Under the profiler on an H200 a rolling step's result was ready 0.2 ms after
its last kernel, and a step waited for by polling `is_ready()` was faster than one waited for
by `block_until_ready` (benchmarks/RESULTS.md, "the step's result waited for by polling").
The action loop waits for each tick's actions with `spin_until_ready`: a control loop spends
that time waiting anyway, and it keeps one CPU core busy for it.

Each poll releases the GIL (`time.sleep(0)`), so that a context worker thread dispatching a
prefill in the meantime is not held up by the spinning loop.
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
