"""`spin_until_ready`: results polled ready, the GIL yielded between polls."""

import jax
import jax.numpy as jnp
import numpy as np

from ravel_jax import ready
from ravel_jax.ready import spin_until_ready


class _InFlight:
    """An array stand-in that reads as ready from its `polls_left`-th poll on."""

    def __init__(self, polls_left: int):
        self.polls_left = polls_left
        self.polls = 0

    def is_ready(self) -> bool:
        self.polls += 1
        return self.polls >= self.polls_left


def test_spin_until_ready_polls_each_leaf_until_ready_and_yields_between_polls(monkeypatch):
    sleeps = []
    monkeypatch.setattr(ready.time, "sleep", sleeps.append)
    slow, quick, host = _InFlight(4), _InFlight(1), np.ones(3)
    tree = {"actions": slow, "state": [quick, host, 7]}
    assert spin_until_ready(tree) is tree
    assert (slow.polls, quick.polls) == (4, 1)
    # every poll that found a leaf not ready gave up the GIL before the next
    assert sleeps == [0, 0, 0]


def test_spin_until_ready_returns_jax_results_as_they_are():
    out = jax.jit(lambda x: (x * 2, x + 1))(jnp.arange(3.0))
    waited = spin_until_ready(out)
    assert waited is out and all(leaf.is_ready() for leaf in waited)
    np.testing.assert_array_equal(np.asarray(waited[0]), [0.0, 2.0, 4.0])
