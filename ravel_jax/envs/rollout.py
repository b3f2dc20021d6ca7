"""Expert rollouts: reset plus a `lax.scan` of (expert act, env step), vmappable over seeds.

`expert_rollout(env, expert, rng, length)` runs one episode of a fixed number of ticks and
returns the final State, the final ExpertState and, per tick t (before the step), a
`Trajectory` of the observation, the expert's label action, the executed action and the done
flag. Ticks after `done` repeat the frozen final state; `Trajectory.done` marks them.
`batch_rollout` is the jitted vmap over a batch of rngs.
"""

from __future__ import annotations

import functools

import jax
from flax import struct

from ravel_jax.envs.env import DynamicObjectEnv, State
from ravel_jax.envs.expert import Expert, ExpertState


@struct.dataclass
class Trajectory:
    """Per-tick records, leading axis [T]: obs dict, label [T, 5], executed [T, 5], done [T]."""

    obs: dict
    label: jax.Array
    executed: jax.Array
    done: jax.Array
    phase: jax.Array


def expert_rollout(env: DynamicObjectEnv, expert: Expert, rng: jax.Array, length: int
                   ) -> tuple[State, ExpertState, Trajectory]:
    """One episode of `length` ticks driven by `expert` (pure; vmappable over rng)."""
    env_key, expert_key = jax.random.split(rng)
    state = env.reset(env_key)
    memory = expert.init(expert_key, state.obs, state.info["episode"].target)

    def tick(carry, _):
        s, m = carry
        label, executed, m_next = expert.act(m, s.obs)
        record = Trajectory(obs=s.obs, label=label, executed=executed, done=s.done,
                            phase=m.phase)
        return (env.step(s, executed), m_next), record

    (state, memory), trajectory = jax.lax.scan(tick, (state, memory), None, length=length)
    return state, memory, trajectory


@functools.partial(jax.jit, static_argnums=(0, 1, 3))
def batch_rollout(env: DynamicObjectEnv, expert: Expert, rngs: jax.Array, length: int):
    """`expert_rollout` vmapped over rngs [B]; returns batched (State, ExpertState, Trajectory)."""
    return jax.vmap(lambda r: expert_rollout(env, expert, r, length))(rngs)
