"""Initial conditions of an episode: object layout, motion profiles, target, colours, light.

`sample_episode(task, rng)` is pure and jittable; it returns an `Episode` pytree of fixed
shapes ([O] = number of object slots). Referring-expression codes (`ref_kind`) are chosen so
the named attribute is unique to the target by construction (the DOM rule):

  visual:  0 colour, 1 shape, 2 colour and shape (every object has its own colour and shape)
  spatial: 0 leftmost, 1 rightmost, 2 nearest to the robot, 3 farthest (objects stand in
           distinct x lanes and distinct y rows, >= 0.14 m apart, at the start)
  motion:  0 the stationary one, 1 the fastest, 2 the slowest, 3 moving left, 4 moving right
           (speed bands or heading sectors do not overlap between target and others)

Robot terms: the robot stands at y = -0.4 facing +y, so its left is -x and "near" is small y.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ravel_jax.envs.motion import MotionParams
from ravel_jax.envs.scene import BELT_Y
from ravel_jax.envs.tasks import TaskSpec

SPATIAL_REFS = ("leftmost", "rightmost", "nearest", "farthest")
MOTION_REFS = ("stationary", "fastest", "slowest", "left", "right")
VISUAL_REFS = ("colour", "shape", "colour_shape")


@struct.dataclass
class Episode:
    """Everything an episode fixes at reset. Shapes: [O, ...] per object slot."""

    pos: jax.Array  # [O, 2] start xy
    yaw: jax.Array  # [O] start yaw (rad)
    motion: MotionParams
    target: jax.Array  # [] int32 target slot (slot order for all_targets tasks)
    ref_kind: jax.Array  # [] int32 referring-expression code (see module docstring)
    colour_id: jax.Array  # [O] int32 index into the task palette
    rgb: jax.Array  # [O, 3] object colour after jitter
    table_rgb: jax.Array  # [3]
    light_dir: jax.Array  # [3] unit vector towards the light
    light_intensity: jax.Array  # []
    ambient: jax.Array  # []
    camera_offset: jax.Array  # [3] scene-camera position jitter (m)


def _uniform(key, bounds, shape=()):
    return jax.random.uniform(key, shape, minval=bounds[0], maxval=bounds[1])


def _layout(key: jax.Array, n: int) -> jax.Array:
    """Start xy [n, 2]: one x lane and one y row per object, jittered, rows permuted."""
    kx, ky, kp, kq = jax.random.split(key, 4)
    if n == 1:
        return jnp.stack([_uniform(kx, (-0.3, 0.3)), _uniform(ky, (0.0, 0.22))])[None]
    lanes = jnp.linspace(-0.3, 0.3, n)[jax.random.permutation(kp, n)]
    rows = jnp.linspace(0.22, -0.02, n)[jax.random.permutation(kq, n)]
    x = lanes + _uniform(kx, (-0.03, 0.03), (n,))
    y = rows + _uniform(ky, (-0.02, 0.02), (n,))
    return jnp.stack([x, y], -1)


def _profiles(key: jax.Array, task: TaskSpec, n: int) -> dict[str, jax.Array]:
    """Profile-dependent motion fields [n] (turns, curves, stop-and-go, decay)."""
    m = task.motion
    keys = jax.random.split(key, 8)
    names = np.array(m.profiles)
    choice = jax.random.randint(keys[0], (n,), 0, len(m.profiles))

    def uses(profile):
        return jnp.asarray(names == profile)[choice] if profile in m.profiles else jnp.zeros(n, bool)

    sign = jnp.where(jax.random.bernoulli(keys[1], 0.5, (n,)), 1.0, -1.0)
    stop_go = uses("stop_go")
    return dict(
        decay=_uniform(keys[2], m.decay, (n,)),
        turn_time=jnp.where(uses("turn"), _uniform(keys[3], m.turn_time, (n,)), 1e9),
        turn_angle=jnp.where(uses("turn"), sign * _uniform(keys[4], m.turn_angle, (n,)), 0.0),
        turn_rate=jnp.where(uses("curve"), sign * _uniform(keys[5], m.turn_rate, (n,)), 0.0),
        go_time=_uniform(keys[6], m.go_time, (n,)),
        stop_time=jnp.where(stop_go, _uniform(keys[7], m.stop_time, (n,)), 0.0),
    )


def _motion_grounding(key, ref_kind, target, n, base_speed, base_heading):
    """Speeds and headings [n] that make `ref_kind` pick out `target` uniquely."""
    ks = jax.random.split(key, 4)
    is_target = jnp.arange(n) == target
    fast = _uniform(ks[0], (0.26, 0.32), (n,))
    slow = _uniform(ks[1], (0.04, 0.08), (n,))
    middle = _uniform(ks[2], (0.14, 0.22), (n,))
    speed = jnp.select(
        [ref_kind == 0, ref_kind == 1, ref_kind == 2],
        [jnp.where(is_target, 0.0, middle), jnp.where(is_target, fast, middle),
         jnp.where(is_target, slow, middle)],
        base_speed,
    )
    sector = _uniform(ks[3], (-0.4, 0.4), (n,))
    left, right = jnp.pi + sector, sector
    heading = jnp.select(
        [ref_kind == 3, ref_kind == 4],
        [jnp.where(is_target, left, right), jnp.where(is_target, right, left)],
        base_heading,
    )
    return speed, heading


def sample_episode(task: TaskSpec, rng: jax.Array) -> Episode:
    """Draw one episode's initial conditions for `task` (pure; vmappable over rng)."""
    n = task.n_objects
    m, vis = task.motion, task.visual
    keys = iter(jax.random.split(rng, 24))
    pos = _layout(next(keys), n)
    if task.scene.belt:
        pos = pos.at[:, 1].set(BELT_Y)
    aim = jnp.stack([_uniform(next(keys), (-0.3, 0.3), (n,)), jnp.full((n,), -0.15)], -1)
    heading = jnp.arctan2(aim[:, 1] - pos[:, 1], aim[:, 0] - pos[:, 0])
    speed = _uniform(next(keys), m.speed, (n,))

    target = jnp.int32(0)
    ref_kind = jnp.int32(0)
    if task.grounding == "visual":
        target = jax.random.randint(next(keys), (), 0, n)
        ref_kind = jax.random.randint(next(keys), (), 0, len(VISUAL_REFS))
    elif task.grounding == "spatial":
        ref_kind = jax.random.randint(next(keys), (), 0, len(SPATIAL_REFS))
        target = jnp.select(
            [ref_kind == 0, ref_kind == 1, ref_kind == 2],
            [jnp.argmin(pos[:, 0]), jnp.argmax(pos[:, 0]), jnp.argmin(pos[:, 1])],
            jnp.argmax(pos[:, 1]),
        ).astype(jnp.int32)
    elif task.grounding == "motion":
        target = jax.random.randint(next(keys), (), 0, n)
        ref_kind = jax.random.randint(next(keys), (), 0, len(MOTION_REFS))
        speed, heading = _motion_grounding(next(keys), ref_kind, target, n, speed, heading)
    if not task.distractors_move:
        speed = jnp.where(jnp.arange(n) == target, speed, 0.0)

    belt_sign = jnp.where(jax.random.bernoulli(next(keys), 0.5), 1.0, -1.0)
    motion = MotionParams(
        speed0=speed,
        heading0=heading,
        kick_interval=jnp.full((n,), m.kick_interval, jnp.float32),
        kick_dv=_uniform(next(keys), m.kick_dv, (n,)),
        servo=jnp.full((n,), not task.scene.belt),
        belt_speed=belt_sign * _uniform(next(keys), m.belt_speed),
        **_profiles(next(keys), task, n),
    )

    palette = jnp.asarray([rgb for _, rgb in vis.palette], jnp.float32)
    order = jax.random.permutation(next(keys), len(vis.palette))
    if task.grounding in ("spatial", "motion"):
        colour_id = jnp.full((n,), order[0], jnp.int32)
    else:
        colour_id = order[jnp.arange(n) % len(vis.palette)].astype(jnp.int32)
    jitter = _uniform(next(keys), (-vis.colour_jitter, vis.colour_jitter), (n, 3))
    rgb = jnp.clip(palette[colour_id] + jitter, 0.0, 1.0)
    table = jnp.clip(
        jnp.asarray(vis.table_rgb) + _uniform(next(keys), (-vis.colour_jitter, vis.colour_jitter), (3,)),
        0.0, 1.0,
    )
    azimuth = _uniform(next(keys), (-jnp.pi, jnp.pi))
    elevation = _uniform(next(keys), vis.light_elevation)
    light_dir = jnp.stack([
        jnp.cos(elevation) * jnp.cos(azimuth), jnp.cos(elevation) * jnp.sin(azimuth),
        jnp.sin(elevation),
    ])
    yaw = jnp.where(
        jnp.asarray([o.shape == "capsule" for o in task.scene.objects]),
        heading + jnp.pi / 2,
        _uniform(next(keys), (-jnp.pi, jnp.pi), (n,)),
    )
    return Episode(
        pos=pos,
        yaw=yaw,
        motion=motion,
        target=jnp.asarray(target, jnp.int32),
        ref_kind=jnp.asarray(ref_kind, jnp.int32),
        colour_id=colour_id,
        rgb=rgb,
        table_rgb=table,
        light_dir=light_dir,
        light_intensity=_uniform(next(keys), vis.light_intensity),
        ambient=_uniform(next(keys), vis.ambient),
        camera_offset=_uniform(next(keys), (-vis.camera_jitter, vis.camera_jitter), (3,)),
    )
