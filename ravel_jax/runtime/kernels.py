"""The jitted functions of the runtime for one model, compiled once and shared by every loop.

    encode(params, obs) -> PrefixContext                        the whole prefill (cold start,
                                                                  the threads design's worker)
    step(*step_params, state, context, offset, robot_state, fop_obs)   one rolling update,
        -> (actions [B, h, A], state)                              `RollingPolicy.rolling_step`
                                                                  (or `rolling_step_table`)
    piece_only(i)(params, carry, obs) -> carry or PrefixContext  prefill piece i alone (the
                                                                  interleaved design runs it
                                                                  after the tick's step, and
                                                                  while the loop holds)
    finishing_tick(*tick_params, carry, obs, state, offset, robot_state, fop_obs)
        -> (actions [B, h, A], state, PrefixContext)            the last piece, then the rolling
                                                                  update against the context it
                                                                  just finished (offset: that
                                                                  context's)

`step_params(delta0, max_offset)` gives the leading arguments of `step` for one loop,
`tick_params(step_params)` those of `finishing_tick`, and `offset(p, batch, delta0)` the offset
argument for a context p control steps old: with modulation "dense" they are (params,) and
delta = p / K + delta0 [B] float32; with "table" (pi0.5) they are (params, the loop's
ModulationTable, built once for its delta0 and max_offset) and p itself [B] int32, and the step
reads the adaRMS modulations from the table instead of their weights
(`ravel_jax.rolling.ModulationTable`). The step's params are `RollingPolicy.step_params`' (the
part a cached call reads: fewer argument leaves to dispatch), the finishing tick's the whole,
since it runs the prefill's last piece too.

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
import numpy as np

from ravel_jax.models.pi0 import Pi0
from ravel_jax.observation import Observation
from ravel_jax.rolling import RollingConfig, RollingPolicy, rolling_update, temporal_offset
from ravel_jax.runtime.interleaved import Piece, finish, plan_pieces, run_piece, start_carry

BALANCES = ("flops", "measured")
MODULATIONS = ("dense", "table")


class RuntimeKernels:
    """Compiled entry points for `model` with `rolling_config`, the prefill in `pieces` pieces,
    the weights in `layout` ("stacked" or "serving") and attention computed by `attention`
    ("xla" or "cudnn"), as `RollingPolicy` takes them.

    balance: how the pieces are cut: "flops" (`plan_pieces`' default) or "measured" (each unit
    timed on this device first, `measure_unit_costs`: a piece then takes about 1 / N of the
    prefill's time, which is what a control tick has to fit). `unit_costs` holds the costs used.

    modulation: where a step's adaRMS modulations come from, "dense" (their Dense weights) or
    "table" (a per-loop ModulationTable; pi0.5 only). See the module docstring.
    """

    def __init__(
        self,
        model: Pi0,
        rolling_config: RollingConfig,
        pieces: int = 1,
        layout: str = "stacked",
        attention: str = "xla",
        balance: str = "flops",
        modulation: str = "dense",
    ):
        if balance not in BALANCES:
            raise ValueError(f"balance must be one of {BALANCES}, got {balance!r}")
        if modulation not in MODULATIONS:
            raise ValueError(f"modulation must be one of {MODULATIONS}, got {modulation!r}")
        if modulation == "table" and not model.config.pi05:
            raise ValueError("modulation 'table' needs pi0.5 (adaRMS); this model is pi0")
        self.modulation = modulation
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
        tabled = modulation == "table"
        self.step = self.policy.rolling_step_table if tabled else self.policy.rolling_step
        merge = self.policy.merge
        last = len(self.pieces) - 1

        def advance(model, i, carry, obs):
            carry = run_piece(model, self.pieces[i], start_carry(model, obs) if i == 0 else carry, obs)
            return finish(carry) if i == last else carry

        def finishing_tick(params, table, carry, obs, state, offset, robot_state, fop_obs=None):
            model = merge(params)
            context = advance(model, last, carry, obs)
            actions, state = rolling_update(
                model, rolling_config, state, context, robot_state, offset, fop_obs, table
            )
            return actions, state, context

        def make_only(i):
            def only(params, carry, obs):
                return advance(merge(params), i, carry, obs)

            return jax.jit(only, donate_argnums=1 if i < last else ())

        # The last carry becomes the context; its token stream has no output to reuse, so the
        # carry into the last piece is not donated.
        tick = jax.jit(finishing_tick, donate_argnums=4)
        self.finishing_tick = tick if tabled else lambda params, *rest: tick(params, None, *rest)
        self._only = [make_only(i) for i in range(len(self.pieces))]

    def step_params(self, delta0: float = 0.0, max_offset: int = 0) -> tuple:
        """The leading arguments of `step` for a loop at offset bias delta0 that holds past
        max_offset control steps: (step params,), or (step params, ModulationTable)."""
        step_params = self.policy.step_params(self.params)
        if self.modulation == "dense":
            return (step_params,)
        table = self.policy.modulation_table(step_params, delta0, max_offset)
        return step_params, jax.block_until_ready(table)

    def tick_params(self, step_params: tuple) -> tuple:
        """The leading arguments of `finishing_tick` for the loop of `step_params`: the same,
        with the whole params first."""
        return (self.params, *step_params[1:])

    def offset(self, p: int, batch: int, delta0: float = 0.0):
        """The offset argument of a step whose context is p control steps old, for B robots
        (None for a model without offset conditioning)."""
        if not self.model_config.offset_conditioning:
            return None
        if self.modulation == "table":
            return np.full((batch,), p, np.int32)
        return temporal_offset(np.full((batch,), p), self.rolling_config.num_slots, delta0)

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
