"""Tests for ravel_jax/envs: registry, success predicates, determinism, vmap, motion profiles."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from ravel_jax.envs import FAMILIES, TASKS, DynamicObjectEnv, make_task
from ravel_jax.envs.env import HOLD_TICKS, rotate_by_quat
from ravel_jax.envs.motion import MotionParams
from ravel_jax.envs.sampling import sample_episode
from ravel_jax.envs.scene import BIN_CENTER, RETRACT_POS
from ravel_jax.envs.tasks import MotionSpec
from ravel_jax.errors import TaskNotFoundError

PARK = jnp.array([0.0, -0.3, 0.25, 0.0, 1.0])
SPEED = 0.3
TURN_TIME = 1.0


def test_registry_names_every_family_and_split():
    assert len(FAMILIES) == 9
    for family in FAMILIES:
        for split in ("train", "val", "test"):
            assert TASKS[f"{family}/{split}"].timeout >= 250
    assert sum(name.endswith("/visual_ood") for name in TASKS) == 3
    assert sum(name.endswith("/motion_ood") for name in TASKS) == 3
    assert make_task("intercept_pick", "motion_ood").motion.speed == (0.45, 0.75)
    with pytest.raises(TaskNotFoundError, match="no_such_family/train"):
        make_task("no_such_family")


def _posed(env: DynamicObjectEnv, grasp, object_xyz, opening):
    """mjx.Data with the gripper at `grasp` and object slot i at object_xyz[i] (no physics)."""
    data = mjx.make_data(env.mj_model)
    qpos = data.qpos.at[env.scene.gripper_qpos[:3]].set(jnp.asarray(grasp))
    qpos = qpos.at[env.scene.gripper_qpos[4:]].set(opening / 2)
    for i, a in enumerate(env.scene.object_qpos):
        qpos = qpos.at[a : a + 7].set(jnp.concatenate([jnp.asarray(object_xyz[i]),
                                                       jnp.array([1.0, 0, 0, 0])]))
    return data.replace(qpos=qpos)


@pytest.mark.parametrize("family", FAMILIES)
def test_success_fires_on_scripted_success_and_not_on_failure(family):
    env = DynamicObjectEnv(make_task(family, "test"), cameras=None)
    episode = sample_episode(env.task, jax.random.key(3))
    target = int(episode.target)
    n = env.task.n_objects
    resting = [(-0.3 + 0.3 * i, 0.2, float(env.rest_z[i])) for i in range(n)]
    evaluate = jax.jit(env._evaluate)
    if env.task.goal == "pick":
        lifted = list(resting)
        lifted[target] = RETRACT_POS
        good = _posed(env, RETRACT_POS, lifted, 0.06)
        # failure: the same lift but the hand is 10 cm short of the retract pose
        short = (RETRACT_POS[0], RETRACT_POS[1] + 0.1, RETRACT_POS[2])
        bad_lift = list(resting)
        bad_lift[target] = short
        bad = _posed(env, short, bad_lift, 0.06)
    else:
        inside = [(BIN_CENTER[0] + 0.04 * (i - (n - 1) / 2), BIN_CENTER[1], float(env.rest_z[i]))
                  for i in range(n)]
        above_bin = (BIN_CENTER[0], BIN_CENTER[1], 0.2)
        good = _posed(env, above_bin, inside, 0.09)
        missed = list(inside)
        missed[-1] = resting[-1]
        bad = _posed(env, above_bin, missed, 0.09)
    ok, fail, _ = evaluate(good, episode, jnp.int32(1))
    assert bool(ok) and not bool(fail)
    ok, _, _ = evaluate(bad, episode, jnp.int32(1))
    assert not bool(ok)
    if env.task.grounding is not None:
        wrong = list(resting)
        other = (target + 1) % n
        wrong[other] = (wrong[other][0], wrong[other][1], wrong[other][2] + 0.1)
        _, fail, _ = evaluate(_posed(env, RETRACT_POS, wrong, 0.06), episode, jnp.int32(1))
        assert bool(fail), "lifting a non-target must fail a grounded task"


@pytest.fixture(scope="module")
def turn_env():
    """One-ball pick with a straight launch at SPEED m/s that turns by +90 deg at TURN_TIME s."""
    base = make_task("intercept_pick", "test")
    motion = MotionSpec(speed=(SPEED, SPEED), profiles=("turn",), turn_time=(TURN_TIME, TURN_TIME),
                        turn_angle=(math.pi / 2, math.pi / 2))
    return DynamicObjectEnv(dataclasses.replace(base, motion=motion), cameras=None)


def parked_rollout(env, ticks):
    """rng -> (object positions [T, O, 3], qvel [T, nv]) over `ticks` ticks, gripper parked."""

    def rollout(rng):
        state = env.reset(rng)

        def tick(s, _):
            s = env.step(s, PARK)
            return s, (s.obs["privileged/object_pos"], s.data.qvel)

        return jax.lax.scan(tick, state, None, length=ticks)[1]

    return rollout


@pytest.fixture(scope="module")
def rollout_fn(turn_env):
    return parked_rollout(turn_env, 40)


def test_same_rng_same_trajectory_and_vmap_equals_loop(rollout_fn):
    single = jax.jit(rollout_fn)
    rngs = jax.random.split(jax.random.key(7), 3)
    loop = [single(r) for r in rngs]
    again = single(rngs[1])
    np.testing.assert_array_equal(np.asarray(again[0]), np.asarray(loop[1][0]))
    batched = jax.jit(jax.vmap(rollout_fn))(rngs)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(batched[0][i]), np.asarray(loop[i][0]), atol=1e-5)
    assert not np.allclose(np.asarray(loop[0][0]), np.asarray(loop[1][0]))


def test_object_speed_and_turn_follow_the_profile(rollout_fn, turn_env):
    pos, _ = jax.jit(rollout_fn)(jax.random.key(11))
    pos = np.asarray(pos)[:, 0, :2]
    vel = np.diff(pos, axis=0) / turn_env.dt  # velocity over tick t -> t+1, t = 1..39
    ticks_before = slice(6, 22)  # 0.28-0.9 s: launched, before the turn
    speed = np.linalg.norm(vel[ticks_before], axis=-1)
    np.testing.assert_allclose(speed, SPEED, rtol=0.05)
    heading = np.arctan2(vel[:, 1], vel[:, 0])
    before = heading[15:23].mean()
    after = heading[33:38].mean()
    turned = np.angle(np.exp(1j * (after - before)))
    assert abs(turned - math.pi / 2) < 0.2, turned
    settled = np.linalg.norm(vel[33:38], axis=-1)
    np.testing.assert_allclose(settled, SPEED, rtol=0.05)
    # the heading is unchanged until the configured turn time
    assert np.all(np.abs(np.angle(np.exp(1j * (heading[8:24] - before)))) < 0.05)
    assert HOLD_TICKS == 10


def test_object_angular_velocity_is_reported_in_the_world_frame(turn_env):
    # A free joint's qvel holds body-frame angular velocity: a body turned +90 deg about x
    # spinning about its own z spins about the world's -y.
    half = math.sqrt(0.5)
    np.testing.assert_allclose(
        np.asarray(rotate_by_quat(jnp.array([half, half, 0.0, 0.0]), jnp.array([0.0, 0.0, 1.0]))),
        [0.0, -1.0, 0.0], atol=1e-6,
    )
    data = mjx.make_data(turn_env.mj_model)
    qpos_at, qvel_at = turn_env.scene.object_qpos[0], turn_env.scene.object_qvel[0]
    data = data.replace(
        qpos=data.qpos.at[qpos_at + 3 : qpos_at + 7].set(jnp.array([half, half, 0.0, 0.0])),
        qvel=data.qvel.at[qvel_at : qvel_at + 6].set(jnp.array([0.1, 0.2, 0.3, 0.0, 0.0, 2.0])),
    )
    lin, ang = turn_env.object_vel(data)
    np.testing.assert_allclose(np.asarray(lin[0]), [0.1, 0.2, 0.3], atol=1e-6)
    np.testing.assert_allclose(np.asarray(ang[0]), [0.0, -2.0, 0.0], atol=1e-6)


def test_a_rolling_ball_does_not_spin_up(turn_env):
    # The servo's yaw damping once read body-frame spin as world-frame spin, which fed a rolling
    # ball's spin back until contact flung it away; rolling at SPEED on radius r spins at SPEED / r.
    ball = turn_env.task.scene.objects[0]
    assert ball.shape == "sphere"
    # 80 ticks: with the old damping the spin passed 4x rolling by tick 50 and 1e6 rad/s by 120
    _, qvel = jax.jit(parked_rollout(turn_env, 80))(jax.random.key(11))
    at = turn_env.scene.object_qvel[0]
    spin = np.linalg.norm(np.asarray(qvel)[:, at + 3 : at + 6], axis=-1)
    assert spin.max() < 2 * SPEED / ball.size[0], (spin.max(), SPEED / ball.size[0])
