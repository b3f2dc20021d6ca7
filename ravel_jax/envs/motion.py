"""Object motion models: a per-object desired planar velocity and the servo that realises it.

Motion is force-driven so contacts and grasps stay physical. Each control tick the desired
velocity `v_des` of every object is advanced (heading turns, speed decays, stop-and-go gating,
reflection at the rim, Poisson kicks). Each physics substep a horizontal force
`F = m * (k_v * (v_des - v_xy) + mu * g * v_des / |v_des|)` (servo plus sliding-friction
feed-forward, for sliding boxes only; balls and capsules roll) and a yaw-damping torque are applied at the object's centre, but only while the
object rests on its surface and the gripper is not at it (the DOM condition: not touched or
lifted). A conveyor belt carries its objects by friction instead (servo off for them).

One family of parameters covers every profile of the DOM-lite design (M1-M8):

  speed(t) = speed0 * exp(-decay * t) * gate(t),  gate(t) = [t mod (go + stop) < go] or 1
  heading  += turn_rate * dt each tick;  heading += turn_angle once when t >= turn_time
  reflection of the heading at |x| = RIM_X, |y| = RIM_Y (a virtual rim inside the table)
  kicks: at exponential intervals (mean kick_interval) a random horizontal velocity change of
  magnitude kick_dv is added to the object and its heading follows the new velocity.

All arrays carry a leading object axis [O]; times are seconds; everything is float32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ravel_jax.envs.scene import CONTROL_DT, OBJECT_MASS

RIM_X = 0.45
RIM_Y = 0.3
SERVO_GAIN = 30.0
TABLE_FRICTION = 0.05
GRAVITY = 9.81
YAW_DAMPING = 2e-4
NO_EVENT = 1e9


@struct.dataclass
class MotionParams:
    """Per-object motion profile, fixed for an episode. All fields [O] float32 unless noted."""

    speed0: jax.Array
    heading0: jax.Array
    decay: jax.Array
    turn_rate: jax.Array
    turn_time: jax.Array
    turn_angle: jax.Array
    go_time: jax.Array
    stop_time: jax.Array
    kick_interval: jax.Array
    kick_dv: jax.Array
    servo: jax.Array  # [O] bool: False for objects carried by the belt or left still
    belt_speed: jax.Array  # [] signed belt velocity along x (m/s)


@struct.dataclass
class MotionState:
    """Per-object motion state carried across ticks: heading [O], turned [O] bool, next kick [O]."""

    heading: jax.Array
    turned: jax.Array
    next_kick: jax.Array


def init_motion(params: MotionParams, rng: jax.Array) -> MotionState:
    """Motion state at t = 0; the first kick time is drawn from the exponential interval."""
    first = jax.random.exponential(rng, params.kick_interval.shape) * params.kick_interval
    return MotionState(
        heading=params.heading0,
        turned=jnp.zeros(params.heading0.shape, bool),
        next_kick=jnp.where(jnp.isfinite(params.kick_interval), first, NO_EVENT),
    )


def desired_velocity(params: MotionParams, state: MotionState, t: jax.Array) -> jax.Array:
    """v_des [O, 2] at time t (s) for the current headings."""
    period = params.go_time + params.stop_time
    phase = jnp.mod(t, jnp.maximum(period, 1e-6))
    gate = jnp.where(params.stop_time > 0, phase < params.go_time, True)
    speed = params.speed0 * jnp.exp(-params.decay * t) * gate * params.servo
    return speed[:, None] * jnp.stack([jnp.cos(state.heading), jnp.sin(state.heading)], -1)


def advance_motion(
    params: MotionParams, state: MotionState, pos_xy: jax.Array, vel_xy: jax.Array,
    t: jax.Array, rng: jax.Array,
) -> tuple[MotionState, jax.Array]:
    """Advance headings from t to t + CONTROL_DT; returns (state, velocity kicks [O, 2]).

    pos_xy, vel_xy: [O, 2] current object positions and velocities. The kicks are to be added
    to the objects' linear velocity by the caller (only where the servo applies).
    """
    heading = state.heading + params.turn_rate * CONTROL_DT
    fire_turn = (t + CONTROL_DT >= params.turn_time) & ~state.turned
    heading = heading + jnp.where(fire_turn, params.turn_angle, 0.0)
    direction = jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)
    out_x = (jnp.abs(pos_xy[:, 0]) > RIM_X) & (pos_xy[:, 0] * direction[:, 0] > 0)
    out_y = (jnp.abs(pos_xy[:, 1]) > RIM_Y) & (pos_xy[:, 1] * direction[:, 1] > 0)
    heading = jnp.where(out_x, jnp.pi - heading, heading)
    heading = jnp.where(out_y, -heading, heading)

    angle_key, gap_key = jax.random.split(rng)
    fire_kick = (t + CONTROL_DT >= state.next_kick) & params.servo
    kick_angle = jax.random.uniform(angle_key, heading.shape, minval=-jnp.pi, maxval=jnp.pi)
    kick = jnp.where(
        fire_kick[:, None],
        params.kick_dv[:, None] * jnp.stack([jnp.cos(kick_angle), jnp.sin(kick_angle)], -1),
        0.0,
    )
    kicked_vel = vel_xy + kick
    heading = jnp.where(fire_kick, jnp.arctan2(kicked_vel[:, 1], kicked_vel[:, 0]), heading)
    gap = jax.random.exponential(gap_key, heading.shape) * params.kick_interval
    next_kick = jnp.where(fire_kick, state.next_kick + gap, state.next_kick)
    heading = jnp.arctan2(jnp.sin(heading), jnp.cos(heading))
    return MotionState(heading=heading, turned=state.turned | fire_turn, next_kick=next_kick), kick


def servo_wrench(
    v_des: jax.Array, vel_xy: jax.Array, ang_vel_z: jax.Array, active: jax.Array,
    sliding: jax.Array,
) -> jax.Array:
    """External wrench [O, 6] (force xyz, torque xyz; world frame, at the centre of mass).

    v_des, vel_xy: [O, 2]; ang_vel_z: [O]; active: [O] bool (servo applies to this object now);
    sliding: [O] bool, objects that slide (boxes) get the friction feed-forward, rolling ones
    (spheres, capsules) do not.
    """
    speed = jnp.linalg.norm(v_des, axis=-1, keepdims=True)
    feed_forward = (TABLE_FRICTION * GRAVITY * v_des / jnp.maximum(speed, 1e-6)
                    * jnp.asarray(sliding)[:, None])
    force_xy = OBJECT_MASS * (SERVO_GAIN * (v_des - vel_xy) + feed_forward)
    torque_z = -YAW_DAMPING * ang_vel_z
    zeros = jnp.zeros_like(torque_z)
    wrench = jnp.stack([force_xy[:, 0], force_xy[:, 1], zeros, zeros, zeros, torque_z], -1)
    return jnp.where(active[:, None], wrench, 0.0)
