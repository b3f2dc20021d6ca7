"""Tests for ravel_jax/envs/expert.py: causality, interception, placing, and success on seeds."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ravel_jax.envs import DynamicObjectEnv, Expert, batch_rollout, make_task
from ravel_jax.envs.expert import DESCEND, HOVER, LEAD_TIME, LOWER, RELEASE_HEIGHT, WALL_GAP
from ravel_jax.envs.motion import RIM_X
from ravel_jax.envs.scene import BIN_CENTER, BIN_INNER_HALF, BIN_WALL_HEIGHT

EPISODES = 10
THRESHOLD = 0.9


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


def test_intercept_waits_for_the_rim_reflection(env):
    """A ball 5 cm short of the rim, heading out at 0.3 m/s, is met on its way back.

    Folded path x(tau) = 2 RIM_X - (0.4 + 0.3 tau); with the hand at the origin and
    v_plan = 0.75 the first feasible tau is 0.56 s, so x = 0.332 (not a wait at the rim).
    """
    point = Expert(env)._intercept(jnp.array([0.4, 0.0]), jnp.array([0.3, 0.0]),
                                   jnp.zeros(2), 0.75)
    np.testing.assert_allclose(np.asarray(point), [2 * RIM_X - 0.4 - 0.3 * 0.56, 0.0], atol=1e-4)


def test_hover_settles_on_the_lead_point_of_a_moving_ball(env):
    """Above the lead point of a ball moving at 0.3 m/s, HOVER keeps the hand on that lead
    point (matching the ball's velocity) and hands over to DESCEND, instead of sending it
    further ahead of the ball."""
    expert = Expert(env)
    rest = float(env.rest_z[0])
    v = jnp.array([0.3, 0.0, 0.0])
    prev = jnp.array([[-0.2, 0.0, rest]])
    pos = prev + v * env.dt
    lead = pos[0, :2] + v[:2] * LEAD_TIME
    obs = {"state": jnp.concatenate([lead, jnp.array([rest + 0.09, 0.0, 0.09])]),
           "privileged/object_pos": pos, "privileged/object_yaw": jnp.zeros(1)}
    memory = expert.init(jax.random.key(0), obs, jnp.int32(0))
    memory = memory.replace(prev_pos=prev, vel=v[None], seen=jnp.bool_(True))
    label, _, memory = jax.jit(expert.act)(memory, obs)
    assert np.linalg.norm(np.asarray(label[:2] - lead)) < 0.015
    assert int(memory.phase) == DESCEND


def test_place_releases_against_the_downstream_wall():
    """A ball seen moving along +y is released WALL_GAP short of the bin's +y wall."""
    place_env = DynamicObjectEnv(make_task("catch_place", "test"), cameras=None)
    expert = Expert(place_env)
    rest = float(place_env.rest_z[0])
    gripper = jnp.array([0.0, -0.3, 0.25, 0.0, 0.09])
    obs = [{"state": gripper, "privileged/object_pos": jnp.array([[0.0, 0.01 * k, rest]]),
            "privileged/object_yaw": jnp.zeros(1)} for k in range(4)]
    memory = expert.init(jax.random.key(0), obs[0], jnp.int32(0))
    act = jax.jit(expert.act)
    for o in obs[1:]:
        _, _, memory = act(memory, o)
    assert int(memory.phase) == HOVER
    np.testing.assert_allclose(np.asarray(memory.push_dir), [0.0, 1.0], atol=1e-5)
    label, _, _ = act(memory.replace(phase=jnp.int32(LOWER)), obs[-1])
    reach = BIN_INNER_HALF - rest - WALL_GAP
    np.testing.assert_allclose(np.asarray(label[:3]),
                               [BIN_CENTER[0], BIN_CENTER[1] + reach,
                                BIN_WALL_HEIGHT + RELEASE_HEIGHT], atol=1e-5)


def test_ball_grasp_yaw_closes_along_the_heading_to_pick_and_across_it_to_place(env):
    """Ball heading +y, hand at yaw 0.1: pick closes along y (yaw pi/2), place along x (0);
    a still ball keeps the hand's yaw."""
    place = Expert(DynamicObjectEnv(make_task("catch_place", "test"), cameras=None))
    yaw0, heading = jnp.zeros(1), jnp.array([0.0, 0.2, 0.0])
    for expert, want in ((Expert(env), np.pi / 2), (place, 0.0)):
        moving = expert._grasp_yaw(0, yaw0, heading, jnp.float32(0.1))
        still = expert._grasp_yaw(0, yaw0, jnp.zeros(3), jnp.float32(0.1))
        np.testing.assert_allclose([float(moving), float(still)], [want, 0.1], atol=1e-6)


def test_expert_succeeds_on_seeded_episodes(env):
    rngs = jax.random.split(jax.random.key(0), EPISODES)
    state, memory, trajectory = batch_rollout(env, Expert(env), rngs, env.task.timeout)
    success = np.asarray(state.metrics["success"])
    assert success.mean() >= THRESHOLD, success
    # labels and executed actions differ only by the execution noise (1 cm scale)
    gap = np.abs(np.asarray(trajectory.label) - np.asarray(trajectory.executed))[..., :3]
    assert gap.max() < 0.06 and np.all(np.asarray(trajectory.label)[..., 4] ** 2 == 1.0)
