"""Tests for ravel_jax/envs/expert.py: causality of the expert and its success on a small seed set."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ravel_jax.envs import DynamicObjectEnv, Expert, batch_rollout, make_task

EPISODES = 10
THRESHOLD = 0.7


@pytest.fixture(scope="module")
def env():
    return DynamicObjectEnv(make_task("intercept_pick", "test"), cameras=None)


def test_actions_depend_only_on_past_observations(env):
    """Changing observations after tick k leaves the actions up to tick k unchanged."""
    expert = Expert(env)
    t = 12
    path = jnp.stack([jnp.linspace(0.2, -0.1, t), jnp.linspace(0.1, -0.05, t),
                      jnp.full(t, float(env.rest_z[0]))], -1)[:, None]
    future = path.at[8:].add(jnp.array([0.2, -0.1, 0.0]))
    gripper = jnp.array([0.0, -0.3, 0.25, 0.0, 0.09])

    def run(positions):
        obs0 = {"state": gripper, "privileged/object_pos": positions[0],
                "privileged/object_yaw": jnp.zeros(1)}
        memory = expert.init(jax.random.key(0), obs0, jnp.int32(0))

        def tick(m, p):
            obs = dict(obs0, **{"privileged/object_pos": p})
            label, _, m = expert.act(m, obs)
            return m, label

        return jax.lax.scan(tick, memory, positions)[1]

    a, b = jax.jit(run)(path), jax.jit(run)(future)
    np.testing.assert_array_equal(np.asarray(a[:8]), np.asarray(b[:8]))
    assert not np.allclose(np.asarray(a[8:]), np.asarray(b[8:]))


def test_expert_succeeds_on_seeded_episodes(env):
    rngs = jax.random.split(jax.random.key(0), EPISODES)
    state, memory, trajectory = batch_rollout(env, Expert(env), rngs, env.task.timeout)
    success = np.asarray(state.metrics["success"])
    assert success.mean() >= THRESHOLD, success
    # labels and executed actions differ only by the execution noise (1 cm scale)
    gap = np.abs(np.asarray(trajectory.label) - np.asarray(trajectory.executed))[..., :3]
    assert gap.max() < 0.06 and np.all(np.asarray(trajectory.label)[..., 4] ** 2 == 1.0)
