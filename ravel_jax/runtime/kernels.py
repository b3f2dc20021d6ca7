"""The jitted functions of the runtime for one model, compiled once and shared by every loop.

    encode(params, obs) -> PrefixContext                        the whole prefill (cold start,
                                                                  the threads design's worker)
    step(params, state, context, delta, robot_state, fop_obs)   one rolling update,
        -> (actions [B, h, A], state)                              `RollingPolicy.rolling_step`
    piece_tick(i)(params, carry, obs, state, context, delta, robot_state, fop_obs)
        -> (actions [B, h, A], state, carry)                    the interleaved design: prefill
                                                                  piece i (all but the last) and
                                                                  one rolling update against the
                                                                  published context, in one call
    finishing_tick(params, carry, obs, state, delta, robot_state, fop_obs)
        -> (actions [B, h, A], state, PrefixContext)            the last piece, then the rolling
                                                                  update against the context it
                                                                  just finished (delta: that
                                                                  context's offset)
    piece_only(i)(params, carry, obs) -> carry or PrefixContext  piece i alone (while the loop
                                                                  holds its last action)

Piece 0 starts a fresh carry (its `carry` argument is ignored: pass None). The rolling state and
the carry (except into the last piece) are donated; a context is never donated, so a published
one stays valid while the next is built. Shapes are fixed, so each function traces once per
piece.

The finishing tick hands its context to its own rolling update instead of publishing it for the
next tick: on one device stream the update runs after the piece either way, and the action it
releases is conditioned on an observation one tick younger.
"""

from __future__ import annotations

import jax

from ravel_jax.models.pi0 import Pi0
from ravel_jax.rolling import RollingConfig, RollingPolicy, rolling_update
from ravel_jax.runtime.interleaved import finish, plan_pieces, run_piece, start_carry


class RuntimeKernels:
    """Compiled entry points for `model` with `rolling_config`, the prefill in `pieces` pieces,
    the weights in `layout` ("stacked" or "serving") and attention computed by `attention`
    ("xla" or "cudnn"), as `RollingPolicy` takes them."""

    def __init__(
        self,
        model: Pi0,
        rolling_config: RollingConfig,
        pieces: int = 1,
        layout: str = "stacked",
        attention: str = "xla",
    ):
        self.policy = RollingPolicy(model, rolling_config, layout, attention)
        self.params = self.policy.params
        self.model_config = model.config
        self.rolling_config = rolling_config
        self.pieces = plan_pieces(model.config, pieces)
        self.encode = self.policy.encode_context
        self.step = self.policy.rolling_step
        merge = self.policy.merge
        last = len(self.pieces) - 1

        def advance(model, i, carry, obs):
            carry = run_piece(model, self.pieces[i], start_carry(model, obs) if i == 0 else carry, obs)
            return finish(carry) if i == last else carry

        def run_tick(i, params, carry, obs, state, context, delta, robot_state, fop_obs):
            """Piece i, then one rolling update against `context` (the last piece: against
            the context it finishes)."""
            model = merge(params)
            out = advance(model, i, carry, obs)
            actions, state = rolling_update(
                model, rolling_config, state, out if i == last else context, robot_state, delta,
                fop_obs,
            )
            return actions, state, out

        def make_tick(i):
            def tick(params, carry, obs, state, context, delta, robot_state, fop_obs=None):
                return run_tick(i, params, carry, obs, state, context, delta, robot_state, fop_obs)

            return jax.jit(tick, donate_argnums=(1, 3))

        def finishing_tick(params, carry, obs, state, delta, robot_state, fop_obs=None):
            return run_tick(last, params, carry, obs, state, None, delta, robot_state, fop_obs)

        def make_only(i):
            def only(params, carry, obs):
                return advance(merge(params), i, carry, obs)

            return jax.jit(only, donate_argnums=1 if i < last else ())

        self._ticks = [make_tick(i) for i in range(last)]
        # The last carry becomes the context; its token stream has no output to reuse, so the
        # carry into the last piece is not donated.
        self.finishing_tick = jax.jit(finishing_tick, donate_argnums=3)
        self._only = [make_only(i) for i in range(len(self.pieces))]

    def piece_tick(self, i: int):
        """The tick of piece i < len(pieces) - 1 (the last piece runs in `finishing_tick`)."""
        if not 0 <= i < len(self._ticks):
            raise IndexError(
                f"piece_tick takes pieces 0..{len(self._ticks) - 1}; the last runs in finishing_tick"
            )
        return self._ticks[i]

    def piece_only(self, i: int):
        return self._only[i]

    def init_state(self, rng, batch: int, robot_state=None):
        return self.policy.init_state(rng, batch, robot_state)
