"""Pure-JAX cameras: an analytic ray caster over the scene's primitives (plane, sphere, box, capsule).

One ray per pixel from the MuJoCo camera pose in `mjx.Data` (`cam_xpos`, `cam_xmat`; the camera
looks down its -z axis with +y up, vertical field of view `cam_fovy`, as in MuJoCo). Every ray
is tested against every renderable geom in closed form; the nearest hit gives depth, a geom id
and an analytic surface normal. Colour = albedo * (ambient + intensity * max(0, n . l)) with one
directional light; the table gets a faint 10 cm checker so motion is visible. Object colours,
table colour, light and scene-camera jitter come from the episode draw (`sampling.Episode`), so
visual splits change them per env without touching the physics model.

Image convention: [H, W, 3] uint8, row 0 at the top, column 0 at the left (as MuJoCo's renderer
returns after a vertical flip). Depth is the distance along the ray (m); segmentation holds the
MuJoCo geom id, -1 for background. Jittable and vmappable over envs.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from ravel_jax.envs.sampling import Episode
from ravel_jax.envs.scene import Scene
from ravel_jax.errors import SceneError

FAR = 1e3
BACKGROUND = (0.18, 0.2, 0.24)
MAX_SIZE = 224
_TYPES = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): 0,
    int(mujoco.mjtGeom.mjGEOM_SPHERE): 1,
    int(mujoco.mjtGeom.mjGEOM_BOX): 2,
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): 3,
}


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Image size of both cameras (pixels). 64x64 by default, at most 224x224."""

    height: int = 64
    width: int = 64

    def __post_init__(self):
        if not (1 <= self.height <= MAX_SIZE and 1 <= self.width <= MAX_SIZE):
            raise SceneError(
                f"camera size {self.height}x{self.width}: each side must be in 1..{MAX_SIZE}")


@dataclasses.dataclass(frozen=True)
class RenderScene:
    """Static (numpy) description of what the caster draws, built once per scene.

    geom: [G] MuJoCo geom ids; kind: [G] 0 plane, 1 sphere, 2 box, 3 capsule; size: [G, 3]
    (plane: half x, half y; sphere: r; box: half extents; capsule: r, half length);
    rgb: [G, 3] model colours; object_slot: [G] object index or -1; table: [G] bool.
    cameras: MuJoCo ids of (scene, wrist); fovy: their vertical fields of view (degrees).
    """

    geom: np.ndarray
    kind: np.ndarray
    size: np.ndarray
    rgb: np.ndarray
    object_slot: np.ndarray
    table: np.ndarray
    cameras: np.ndarray
    fovy: np.ndarray


def render_scene_of(scene: Scene) -> RenderScene:
    """Collect the renderable geoms of `scene`; raises SceneError for unsupported geom types."""
    m = scene.mj_model
    slot = {int(g): i for i, g in enumerate(scene.object_geom)}
    geoms, kinds = [], []
    for g in range(m.ngeom):
        if int(m.geom_type[g]) not in _TYPES:
            raise SceneError(f"geom {m.geom(g).name!r}: type {m.geom_type[g]} cannot be ray cast")
        geoms.append(g)
        kinds.append(_TYPES[int(m.geom_type[g])])
    geoms = np.asarray(geoms)
    return RenderScene(
        geom=geoms,
        kind=np.asarray(kinds),
        size=m.geom_size[geoms].astype(np.float32),
        rgb=m.geom_rgba[geoms, :3].astype(np.float32),
        object_slot=np.asarray([slot.get(int(g), -1) for g in geoms]),
        table=np.asarray([m.geom(int(g)).name == "table" for g in geoms]),
        cameras=scene.camera_ids,
        fovy=m.cam_fovy[scene.camera_ids].astype(np.float32),
    )


def pixel_rays(height: int, width: int, fovy_deg: float) -> jax.Array:
    """Unit ray directions [H*W, 3] in camera coordinates (x right, y up, looking along -z)."""
    tan_half = np.tan(np.deg2rad(fovy_deg) / 2)
    u = ((np.arange(width) + 0.5) / width * 2 - 1) * tan_half * width / height
    v = (1 - (np.arange(height) + 0.5) / height * 2) * tan_half
    uu, vv = np.meshgrid(u, v)
    d = np.stack([uu, vv, -np.ones_like(uu)], -1).reshape(-1, 3)
    return jnp.asarray(d / np.linalg.norm(d, axis=-1, keepdims=True), jnp.float32)


def _hits(rs: RenderScene, origin, dirs, centre, rot):
    """Ray distances [P, G] (FAR where missed). origin [3], dirs [P, 3], centre [G, 3], rot [G, 3, 3]."""
    size = jnp.asarray(rs.size)
    o_local = jnp.einsum("gji,gj->gi", rot, origin[None] - centre)  # [G, 3]
    d_local = jnp.einsum("gji,pj->pgi", rot, dirs)  # [P, G, 3]
    o = o_local[None]
    safe_d = jnp.where(jnp.abs(d_local) < 1e-9, 1e-9, d_local)

    # plane (local z = 0, finite rectangle)
    t_plane = -o[..., 2] / safe_d[..., 2]
    p = o + t_plane[..., None] * d_local
    in_rect = (jnp.abs(p[..., 0]) <= size[:, 0]) & (jnp.abs(p[..., 1]) <= size[:, 1])
    t_plane = jnp.where(in_rect & (t_plane > 0), t_plane, FAR)

    # sphere
    b = jnp.sum(o * d_local, -1)
    c = jnp.sum(o * o, -1) - size[:, 0] ** 2
    disc = b * b - c
    t_sphere = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    t_sphere = jnp.where((disc >= 0) & (t_sphere > 0), t_sphere, FAR)

    # box (slab test)
    t1 = (-size - o) / safe_d
    t2 = (size - o) / safe_d
    t_near = jnp.max(jnp.minimum(t1, t2), -1)
    t_far = jnp.min(jnp.maximum(t1, t2), -1)
    t_box = jnp.where((t_far >= t_near) & (t_near > 0), t_near, FAR)

    # capsule (axis local z): cylinder body, then the two end spheres
    r, half = size[:, 0], size[:, 1]
    a = jnp.sum(d_local[..., :2] ** 2, -1)
    bb = jnp.sum(o[..., :2] * d_local[..., :2], -1)
    cc = jnp.sum(o[..., :2] ** 2, -1) - r**2
    disc_c = bb * bb - a * cc
    t_cyl = (-bb - jnp.sqrt(jnp.maximum(disc_c, 0.0))) / jnp.maximum(a, 1e-12)
    z_hit = o[..., 2] + t_cyl * d_local[..., 2]
    t_cyl = jnp.where((disc_c >= 0) & (t_cyl > 0) & (jnp.abs(z_hit) <= half), t_cyl, FAR)
    t_caps = t_cyl
    for end in (-1.0, 1.0):
        oe = o - jnp.stack([jnp.zeros_like(half), jnp.zeros_like(half), end * half], -1)
        be = jnp.sum(oe * d_local, -1)
        ce = jnp.sum(oe * oe, -1) - r**2
        de = be * be - ce
        te = -be - jnp.sqrt(jnp.maximum(de, 0.0))
        t_caps = jnp.minimum(t_caps, jnp.where((de >= 0) & (te > 0), te, FAR))

    kind = jnp.asarray(rs.kind)
    return jnp.select([kind == 0, kind == 1, kind == 2], [t_plane, t_sphere, t_box], t_caps)


def _normals(rs: RenderScene, hit_point, index, centre, rot):
    """World-frame unit normals [P, 3] of geom `index` [P] at `hit_point` [P, 3]."""
    size = jnp.asarray(rs.size)[index]
    kind = jnp.asarray(rs.kind)[index]
    r = rot[index]  # [P, 3, 3]
    local = jnp.einsum("pji,pj->pi", r, hit_point - centre[index])
    scaled = jnp.abs(local) / jnp.maximum(size, 1e-6)
    face = jax.nn.one_hot(jnp.argmax(scaled, -1), 3) * jnp.sign(local)
    axis_z = jnp.clip(local[:, 2], -size[:, 1], size[:, 1])
    capsule = local - jnp.stack([jnp.zeros_like(axis_z), jnp.zeros_like(axis_z), axis_z], -1)
    plane = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), local.shape)
    n_local = jnp.select(
        [kind[:, None] == 0, kind[:, None] == 1, kind[:, None] == 2], [plane, local, face], capsule)
    n = jnp.einsum("pij,pj->pi", r, n_local)
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-9)


def render_camera(rs: RenderScene, config: CameraConfig, data: mjx.Data, episode: Episode,
                  camera: int):
    """Render camera `camera` (0 scene, 1 wrist) of one env.

    Returns (rgb [H, W, 3] uint8, depth [H, W] float32, segmentation [H, W] int32 geom ids).
    """
    cam_id = int(rs.cameras[camera])
    origin = data.cam_xpos[cam_id] + (episode.camera_offset if camera == 0 else 0.0)
    dirs = pixel_rays(config.height, config.width, float(rs.fovy[camera])) @ data.cam_xmat[cam_id].T
    centre = data.geom_xpos[rs.geom]
    rot = data.geom_xmat[rs.geom]
    t = _hits(rs, origin, dirs, centre, rot)
    index = jnp.argmin(t, -1)
    depth = jnp.min(t, -1)
    hit = depth < FAR
    point = origin + depth[:, None] * dirs
    normal = _normals(rs, point, index, centre, rot)
    normal = jnp.where(jnp.sum(normal * dirs, -1, keepdims=True) > 0, -normal, normal)

    slot = jnp.asarray(rs.object_slot)[index]
    albedo = jnp.asarray(rs.rgb)[index]
    albedo = jnp.where((slot >= 0)[:, None], episode.rgb[jnp.maximum(slot, 0)], albedo)
    checker = (jnp.floor(point[:, 0] / 0.1) + jnp.floor(point[:, 1] / 0.1)) % 2
    table_rgb = episode.table_rgb * (1.0 - 0.08 * checker)[:, None]
    albedo = jnp.where(jnp.asarray(rs.table)[index][:, None], table_rgb, albedo)
    lambert = jnp.maximum(jnp.sum(normal * episode.light_dir, -1), 0.0)
    colour = albedo * (episode.ambient + episode.light_intensity * lambert)[:, None]
    colour = jnp.where(hit[:, None], colour, jnp.asarray(BACKGROUND) * (0.5 + episode.ambient))
    rgb = jnp.clip(colour * 255.0 + 0.5, 0, 255).astype(jnp.uint8)
    seg = jnp.where(hit, jnp.asarray(rs.geom)[index], -1).astype(jnp.int32)
    shape = (config.height, config.width)
    return rgb.reshape(*shape, 3), jnp.where(hit, depth, FAR).reshape(shape), seg.reshape(shape)


def render_cameras(rs: RenderScene, config: CameraConfig, data: mjx.Data, episode: Episode):
    """(scene rgb, wrist rgb), each [H, W, 3] uint8, for one env."""
    return tuple(render_camera(rs, config, data, episode, c)[0] for c in (0, 1))
