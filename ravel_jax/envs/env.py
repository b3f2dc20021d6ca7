"""The functional dynamic-object environment: `reset(rng) -> State`, `step(state, action) -> State`.

Both are pure, unbatched and jittable; `jax.vmap` over rngs / states batches them and
`lax.scan` over actions rolls them out. A finished episode (done) is frozen: further steps
return it unchanged, so fixed-length scans over a batch are safe.

Action [5] float32, absolute target in the world frame: (x, y, z, yaw, grip), grip in [-1, 1]
(-1 closed, +1 open). The controller clips it to the workspace and moves the actuator setpoint
towards it at most 1.0 m/s and 3 rad/s (arm-like tracking lag); position actuators follow.
Control at 25 Hz: 8 physics substeps of 5 ms per `step`.

Observation (dict):
  "state"                [5]  grasp point xyz, gripper yaw, finger opening (m)
  "privileged/object_pos" [O, 3] object centres (for scripted experts; not for policies)
  "privileged/object_yaw" [O]
  "images/scene", "images/wrist" [H, W, 3] uint8, only when the env renders
State.info holds the rng, tick counter, setpoint, episode draw (sampling.Episode), motion
state, success hold counter and per-object placed flags. Reward is 1.0 on ticks where the
success condition holds, else 0.0. Metrics: success, failure, placed_fraction.

Success (must hold HOLD_TICKS = 10 consecutive ticks):
  pick:  target bottom >= its rest height + 8 cm, target within 4 cm of the grasp point,
         grasp point within 5 cm of the retract pose.
  place: every target inside the bin footprint (5 mm margin), below rim + 1 cm, slower than
         5 cm/s and not held; fingers open (> 6 cm); grasp point >= rim + 5 cm.
Failure: a target off the table (|x| > 0.6, |y| > 0.4 or z < -5 cm); in grounded tasks any
non-target lifted > 4 cm; or the timeout.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from ravel_jax.envs import motion as motion_lib
from ravel_jax.envs.render import CameraConfig, render_cameras, render_scene_of
from ravel_jax.envs.sampling import Episode, sample_episode
from ravel_jax.envs.scene import (
    BIN_CENTER, BIN_INNER_HALF, BIN_WALL_HEIGHT, CONTROL_DT, FINGER_OPEN, GRIPPER_RANGE,
    N_SUBSTEPS, RETRACT_POS, TABLE_HALF, build_scene,
)
from ravel_jax.envs.tasks import SEED_SPLITS, TaskSpec, make_task

HOLD_TICKS = 10
LINEAR_SPEED_LIMIT = 1.0
YAW_SPEED_LIMIT = 3.0
YAW_LIMIT = 3.1
ACTION_SIZE = 5
LIFT_HEIGHT = 0.08
HELD_RADIUS = 0.04
RETRACT_TOLERANCE = 0.05
WRONG_LIFT = 0.04
SERVO_CLEARANCE = 0.045


@struct.dataclass
class State:
    """Environment state (a pytree). `data` is the mjx.Data after the last substep."""

    data: mjx.Data
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


def rotate_by_quat(quat: jax.Array, v: jax.Array) -> jax.Array:
    """v [..., 3] rotated by the unit quaternions quat [..., 4] (wxyz): R(quat) @ v."""
    w, axis = quat[..., :1], quat[..., 1:]
    t = 2.0 * jnp.cross(axis, v)
    return v + w * t + jnp.cross(axis, t)


class DynamicObjectEnv:
    """One task of the registry as a functional env.

    Args:
      task: the TaskSpec (see tasks.py).
      cameras: CameraConfig for the two cameras, or None for a state-only env (no images).
    """

    def __init__(self, task: TaskSpec, cameras: CameraConfig | None = CameraConfig()):
        self.task = task
        self.cameras = cameras
        self.scene = build_scene(task.scene)
        self.mj_model = self.scene.mj_model
        self.mjx_model = mjx.put_model(self.mj_model)
        self._data0 = mjx.make_data(self.mj_model)
        self._render_scene = render_scene_of(self.scene) if cameras is not None else None
        self._split_id = SEED_SPLITS.index(task.split) if task.split in SEED_SPLITS else 0
        rest = [o.rest_height for o in task.scene.objects]
        self.rest_z = np.asarray(rest, np.float32) + self.scene.surface_height
        self._sliding = np.asarray([o.shape == "box" for o in task.scene.objects])
        self.action_low = np.array([r[0] for r in GRIPPER_RANGE] + [-YAW_LIMIT, -1.0], np.float32)
        self.action_high = np.array([r[1] for r in GRIPPER_RANGE] + [YAW_LIMIT, 1.0], np.float32)

    @property
    def action_size(self) -> int:
        return ACTION_SIZE

    @property
    def dt(self) -> float:
        return CONTROL_DT

    # -- state access ------------------------------------------------------------------------

    def object_pos(self, data: mjx.Data) -> jax.Array:
        """Object centres [O, 3]."""
        return jnp.stack([data.qpos[a : a + 3] for a in self.scene.object_qpos])

    def object_quat(self, data: mjx.Data) -> jax.Array:
        """Object orientations [O, 4] (wxyz)."""
        return jnp.stack([data.qpos[a + 3 : a + 7] for a in self.scene.object_qpos])

    def object_vel(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """Object linear velocities [O, 3] and angular velocities [O, 3], both in the world frame.

        A free joint's qvel holds the linear velocity in the world frame but the angular
        velocity in the body frame; the latter is rotated by the object's orientation here.
        """
        lin = jnp.stack([data.qvel[a : a + 3] for a in self.scene.object_qvel])
        ang_body = jnp.stack([data.qvel[a + 3 : a + 6] for a in self.scene.object_qvel])
        return lin, rotate_by_quat(self.object_quat(data), ang_body)

    def gripper_state(self, data: mjx.Data) -> jax.Array:
        """[5]: grasp point xyz, yaw, finger opening (sum of both finger slides, m)."""
        q = data.qpos[self.scene.gripper_qpos]
        return jnp.concatenate([q[:4], (q[4] + q[5])[None]])

    # -- reset / step ------------------------------------------------------------------------

    def reset(self, rng: jax.Array) -> State:
        """A new episode from `rng` (the split's seed stream is folded in)."""
        rng = jax.random.fold_in(rng, self._split_id)
        episode_key, motion_key, rng = jax.random.split(rng, 3)
        episode = sample_episode(self.task, episode_key)
        qpos = self._data0.qpos
        qvel = self._data0.qvel
        g = self.scene.gripper_qpos
        qpos = qpos.at[g[:3]].set(jnp.asarray(RETRACT_POS))
        qpos = qpos.at[g[4:]].set(FINGER_OPEN)
        motion0 = motion_lib.init_motion(episode.motion, motion_key)
        v0 = motion_lib.desired_velocity(episode.motion, motion0, 0.0)
        if self.task.scene.belt:
            v0 = v0.at[:, 0].set(episode.motion.belt_speed)
            qvel = qvel.at[self.scene.belt_qvel].set(episode.motion.belt_speed)
        for i, (qa, va) in enumerate(zip(self.scene.object_qpos, self.scene.object_qvel)):
            half = episode.yaw[i] / 2
            qpos = qpos.at[qa : qa + 7].set(jnp.stack([
                episode.pos[i, 0], episode.pos[i, 1], jnp.float32(self.rest_z[i] + 0.001),
                jnp.cos(half), 0.0, 0.0, jnp.sin(half),
            ]))
            qvel = qvel.at[va : va + 2].set(v0[i])
        data = mjx.forward(self.mjx_model, self._data0.replace(qpos=qpos, qvel=qvel))
        setpoint = jnp.concatenate([jnp.asarray(RETRACT_POS), jnp.zeros(1), jnp.ones(1)])
        info = {
            "rng": rng,
            "step": jnp.int32(0),
            "setpoint": setpoint.astype(jnp.float32),
            "episode": episode,
            "motion": motion0,
            "hold": jnp.int32(0),
            "placed": jnp.zeros(self.task.n_objects, bool),
        }
        zero = jnp.float32(0.0)
        metrics = {"success": zero, "failure": zero, "placed_fraction": zero}
        state = State(data=data, obs={}, reward=zero, done=jnp.bool_(False), metrics=metrics,
                      info=info)
        return state.replace(obs=self._observe(data, info))

    def step(self, state: State, action: jax.Array) -> State:
        """Advance one 40 ms control tick with absolute target `action` [5]; frozen once done."""
        new = self._step(state, action)
        return jax.tree.map(lambda old, upd: jnp.where(state.done, old, upd), state, new)

    def _setpoint(self, setpoint: jax.Array, action: jax.Array) -> jax.Array:
        target = jnp.clip(action, self.action_low, self.action_high)
        delta = target[:3] - setpoint[:3]
        dist = jnp.linalg.norm(delta)
        limit = LINEAR_SPEED_LIMIT * CONTROL_DT
        xyz = setpoint[:3] + delta * jnp.minimum(1.0, limit / jnp.maximum(dist, 1e-9))
        dyaw = jnp.clip(target[3] - setpoint[3], -YAW_SPEED_LIMIT * CONTROL_DT,
                        YAW_SPEED_LIMIT * CONTROL_DT)
        return jnp.concatenate([xyz, (setpoint[3] + dyaw)[None], target[4:5]])

    def _physics(self, data: mjx.Data, setpoint: jax.Array, episode: Episode,
                 v_des: jax.Array) -> mjx.Data:
        finger = (setpoint[4] + 1.0) / 2.0 * FINGER_OPEN
        ctrl = jnp.concatenate([setpoint[:4], jnp.stack([finger, finger])])
        if self.task.scene.belt:
            ctrl = jnp.concatenate([ctrl, episode.motion.belt_speed[None]])
        data = data.replace(ctrl=ctrl)
        bodies = jnp.asarray(self.scene.object_body)
        rest_z = jnp.asarray(self.rest_z)

        def substep(d, _):
            pos = self.object_pos(d)
            lin, ang = self.object_vel(d)
            grasp = d.qpos[self.scene.gripper_qpos[:3]]
            on_surface = pos[:, 2] < rest_z + 0.01
            free = jnp.linalg.norm(pos - grasp, axis=-1) > SERVO_CLEARANCE
            wrench = motion_lib.servo_wrench(v_des, lin[:, :2], ang[:, 2], on_surface & free,
                                             self._sliding)
            d = d.replace(xfrc_applied=d.xfrc_applied.at[bodies].set(wrench))
            return mjx.step(self.mjx_model, d), None

        data, _ = jax.lax.scan(substep, data, None, length=N_SUBSTEPS)
        return data

    def _step(self, state: State, action: jax.Array) -> State:
        info = state.info
        episode: Episode = info["episode"]
        t = info["step"].astype(jnp.float32) * CONTROL_DT
        setpoint = self._setpoint(info["setpoint"], action)
        v_des = motion_lib.desired_velocity(episode.motion, info["motion"], t)
        data = self._physics(state.data, setpoint, episode, v_des)

        rng, kick_key = jax.random.split(info["rng"])
        pos = self.object_pos(data)
        lin, _ = self.object_vel(data)
        motion_state, kick = motion_lib.advance_motion(
            episode.motion, info["motion"], pos[:, :2], lin[:, :2], t, kick_key)
        grasp = data.qpos[self.scene.gripper_qpos[:3]]
        kickable = (pos[:, 2] < jnp.asarray(self.rest_z) + 0.01) & (
            jnp.linalg.norm(pos - grasp, axis=-1) > SERVO_CLEARANCE)
        kick = jnp.where(kickable[:, None], kick, 0.0)
        qvel = data.qvel
        for i, va in enumerate(self.scene.object_qvel):
            qvel = qvel.at[va : va + 2].add(kick[i])
        data = data.replace(qvel=qvel)

        step = info["step"] + 1
        success_now, failure, placed = self._evaluate(data, episode, step)
        hold = jnp.where(success_now, info["hold"] + 1, 0)
        success = hold >= HOLD_TICKS
        info = dict(info, rng=rng, step=step, setpoint=setpoint, motion=motion_state, hold=hold,
                    placed=placed)
        done = success | failure | (step >= self.task.timeout)
        targets = self._target_mask(episode)
        metrics = {
            "success": success.astype(jnp.float32),
            "failure": (failure & ~success).astype(jnp.float32),
            "placed_fraction": jnp.sum(placed & targets) / jnp.maximum(jnp.sum(targets), 1),
        }
        return State(data=data, obs=self._observe(data, info),
                     reward=success_now.astype(jnp.float32), done=done, metrics=metrics,
                     info=info)

    # -- success and failure -----------------------------------------------------------------

    def _target_mask(self, episode: Episode) -> jax.Array:
        """[O] bool: the objects the task requires handling."""
        if self.task.all_targets:
            return jnp.ones(self.task.n_objects, bool)
        return jnp.arange(self.task.n_objects) == episode.target

    def _evaluate(self, data: mjx.Data, episode: Episode, step: jax.Array):
        """(success condition now [], failure [], placed [O])."""
        pos = self.object_pos(data)
        lin, _ = self.object_vel(data)
        g = self.gripper_state(data)
        grasp, opening = g[:3], g[4]
        targets = self._target_mask(episode)
        rise = pos[:, 2] - jnp.asarray(self.rest_z)
        held = jnp.linalg.norm(pos - grasp, axis=-1) < HELD_RADIUS
        if self.task.goal == "pick":
            at_retract = jnp.linalg.norm(grasp - jnp.asarray(RETRACT_POS)) < RETRACT_TOLERANCE
            picked = (rise >= LIFT_HEIGHT) & held & at_retract
            success_now = jnp.any(picked & targets)
            placed = jnp.zeros_like(targets)
        else:
            inside = jnp.all(
                jnp.abs(pos[:, :2] - jnp.asarray(BIN_CENTER)) < BIN_INNER_HALF - 0.005, axis=-1)
            low = pos[:, 2] < BIN_WALL_HEIGHT + 0.01
            slow = jnp.linalg.norm(lin, axis=-1) < 0.05
            placed = inside & low & slow & ~held
            clear = (opening > 0.06) & (grasp[2] >= BIN_WALL_HEIGHT + 0.05)
            success_now = jnp.all(placed | ~targets) & clear
        off_table = (
            (jnp.abs(pos[:, 0]) > TABLE_HALF[0]) | (jnp.abs(pos[:, 1]) > TABLE_HALF[1])
            | (pos[:, 2] < -0.05)
        )
        failure = jnp.any(off_table & targets)
        if self.task.grounding is not None:
            failure = failure | jnp.any((rise > WRONG_LIFT) & ~targets)
        return success_now, failure, placed

    # -- observations ------------------------------------------------------------------------

    def _observe(self, data: mjx.Data, info: dict) -> dict:
        quat = self.object_quat(data)
        yaw = jnp.arctan2(2 * (quat[:, 0] * quat[:, 3] + quat[:, 1] * quat[:, 2]),
                          1 - 2 * (quat[:, 2] ** 2 + quat[:, 3] ** 2))
        obs = {
            "state": self.gripper_state(data),
            "privileged/object_pos": self.object_pos(data),
            "privileged/object_yaw": yaw,
        }
        if self.cameras is not None:
            scene_rgb, wrist_rgb = render_cameras(self._render_scene, self.cameras, data,
                                                  info["episode"])
            obs["images/scene"] = scene_rgb
            obs["images/wrist"] = wrist_rgb
        return obs


@functools.lru_cache(maxsize=None)
def make(family: str, split: str = "train", cameras: CameraConfig | None = CameraConfig()
         ) -> DynamicObjectEnv:
    """The env of registered task `family/split` (cached: one compiled scene per task)."""
    return DynamicObjectEnv(make_task(family, split), cameras)
