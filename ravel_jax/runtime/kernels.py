"""The jitted functions of the runtime for one model, compiled once and shared by every loop.

    encode(params, obs) -> PrefixContext                        the whole prefill (cold start,
                                                                  the threads design's worker)
    step(params, state, context, delta, robot_state, fop_obs)   one rolling update,
        -> (actions [B, h, A], state)                              `RollingPolicy.rolling_step`
    piece_only(i)(params, carry, obs) -> carry or PrefixContext  prefill piece i alone (the
                                                                  interleaved design runs it
                                                                  after the tick's step, and
                                                                  while the loop holds)
    finishing_tick(params, carry, obs, state, delta, robot_state, fop_obs)
        -> (actions [B, h, A], state, PrefixContext)            the last piece, then the rolling
                                                                  update against the context it
                                                                  just finished (delta: that
                                                                  context's offset)

Piece 0 starts a fresh carry (its `carry` argument is ignored: pass None). The rolling state and
the carry (except into the last piece) are donated; a context is never donated, so a published
one stays valid while the next is built. Shapes are fixed, so each function traces once per
piece.

The finishing tick hands its context to its own rolling update instead of publishing it for the
next tick: on one device stream the update runs after the piece either way, and the action it
releases is conditioned on an observation one tick younger.
"""

from __future__ import annotations

import statistics
import time

import jax

from ravel_jax.models.pi0 import Pi0
from ravel_jax.observation import Observation
from ravel_jax.rolling import RollingConfig, RollingPolicy, rolling_update
from ravel_jax.runtime.interleaved import Piece, finish, plan_pieces, run_piece, start_carry

BALANCES = ("flops", "measured")


class RuntimeKernels:
    """Compiled entry points for `model` with `rolling_config`, the prefill in `pieces` pieces,
    the weights in `layout` ("stacked" or "serving") and attention computed by `attention`
    ("xla" or "cudnn"), as `RollingPolicy` takes them.

    balance: how the pieces are cut: "flops" (`plan_pieces`' default) or "measured" (each unit
    timed on this device first, `measure_unit_costs`: a piece then takes about 1 / N of the
    prefill's time, which is what a control tick has to fit). `unit_costs` holds the costs used.
    """

    def __init__(
        self,
        model: Pi0,
        rolling_config: RollingConfig,
        pieces: int = 1,
        layout: str = "stacked",
        attention: str = "xla",
        balance: str = "flops",
    ):
        if balance not in BALANCES:
            raise ValueError(f"balance must be one of {BALANCES}, got {balance!r}")
        self.policy = RollingPolicy(model, rolling_config, layout, attention)
        self.params = self.policy.params
        self.model_config = model.config
        self.rolling_config = rolling_config
        self.balance = balance
        self.unit_costs = (
            measure_unit_costs(self.policy) if balance == "measured" and pieces > 1 else None
        )
        self.pieces = plan_pieces(model.config, pieces, self.unit_costs)
        self.encode = self.policy.encode_context
        self.step = self.policy.rolling_step
        merge = self.policy.merge
        last = len(self.pieces) - 1

        def advance(model, i, carry, obs):
            carry = run_piece(model, self.pieces[i], start_carry(model, obs) if i == 0 else carry, obs)
            return finish(carry) if i == last else carry

        def finishing_tick(params, carry, obs, state, delta, robot_state, fop_obs=None):
            model = merge(params)
            context = advance(model, last, carry, obs)
            actions, state = rolling_update(
                model, rolling_config, state, context, robot_state, delta, fop_obs
            )
            return actions, state, context

        def make_only(i):
            def only(params, carry, obs):
                return advance(merge(params), i, carry, obs)

            return jax.jit(only, donate_argnums=1 if i < last else ())

        # The last carry becomes the context; its token stream has no output to reuse, so the
        # carry into the last piece is not donated.
        self.finishing_tick = jax.jit(finishing_tick, donate_argnums=3)
        self._only = [make_only(i) for i in range(len(self.pieces))]

    def piece_only(self, i: int):
        return self._only[i]

    def init_state(self, rng, batch: int, robot_state=None):
        return self.policy.init_state(rng, batch, robot_state)


def measure_unit_costs(policy: RollingPolicy, repeats: int = 5) -> tuple[float, float]:
    """(seconds of one SigLIP pass, seconds of one Gemma layer over the prefix) on this device,
    in the policy's layout and attention: every camera's pass, then the whole layer stack, each
    compiled, run once to warm up and timed as the median of `repeats` calls (batch 1)."""
    config = policy.model_config
    obs = Observation.zeros(config, 1)
    everything = (Piece(config.image_keys, None), Piece((), (0, config.vlm.depth)))
    seconds = []
    for piece in everything:

        def run(params, obs, piece=piece):
            model = policy.merge(params)
            return run_piece(model, piece, start_carry(model, obs), obs)

        fn = jax.jit(run)
        jax.block_until_ready(fn(policy.params, obs))
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            jax.block_until_ready(fn(policy.params, obs))
            times.append(time.perf_counter() - start)
        seconds.append(statistics.median(times))
    return seconds[0] / len(config.image_keys), seconds[1] / config.vlm.depth
