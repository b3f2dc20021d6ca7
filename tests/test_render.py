"""Tests for ravel_jax/envs/render.py: the ray-cast object lands where MuJoCo's camera puts it.

The reference is MuJoCo's own camera model: the object centre projected with the C library's
`cam_xpos`, `cam_xmat` and `cam_fovy` after `mj_forward` (independent of the JAX pipeline).
Where MuJoCo's OpenGL renderer can start headless, its segmentation image is compared too.
"""

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from ravel_jax.envs import CameraConfig, DynamicObjectEnv, make_task
from ravel_jax.envs.render import render_camera
from ravel_jax.envs.sampling import sample_episode
from ravel_jax.errors import SceneError

SIZE = 64


def _project(model, data, cam, point, size):
    """Pixel (row, col) of world `point` in MuJoCo camera `cam` (y up, looking along -z)."""
    local = data.cam_xmat[cam].reshape(3, 3).T @ (point - data.cam_xpos[cam])
    tan_half = np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    u = local[0] / -local[2] / tan_half
    v = local[1] / -local[2] / tan_half
    return (1 - v) / 2 * size, (u + 1) / 2 * size


@pytest.fixture(scope="module")
def posed():
    env = DynamicObjectEnv(make_task("intercept_pick", "test"), CameraConfig(SIZE, SIZE))
    m = env.mj_model
    d = mujoco.MjData(m)
    a = env.scene.object_qpos[0]
    d.qpos[a : a + 7] = [0.12, 0.05, env.rest_z[0], 1, 0, 0, 0]
    d.qpos[env.scene.gripper_qpos[:3]] = [0.12, -0.02, 0.2]
    mujoco.mj_forward(m, d)
    episode = sample_episode(env.task, jax.random.key(0))
    episode = episode.replace(camera_offset=jnp.zeros(3))
    return env, m, d, episode


@pytest.mark.parametrize("camera", [0, 1])
def test_object_lands_on_its_projected_pixel(posed, camera):
    env, m, d, episode = posed
    render = jax.jit(lambda data, ep: render_camera(env._render_scene, env.cameras, data, ep, camera))
    rgb, depth, seg = render(mjx.put_data(m, d), episode)
    mask = np.asarray(seg) == env.scene.object_geom[0]
    assert mask.sum() >= 4, "object not visible"
    rows, cols = np.nonzero(mask)
    cam = env.scene.camera_ids[camera]
    row, col = _project(m, d, cam, d.xpos[env.scene.object_body[0]], SIZE)
    assert abs(rows.mean() + 0.5 - row) < 1.5 and abs(cols.mean() + 0.5 - col) < 1.5
    # depth at the object is the distance to its surface along the ray
    dist = np.linalg.norm(d.xpos[env.scene.object_body[0]] - d.cam_xpos[cam])
    assert dist - 0.031 < float(np.asarray(depth)[mask].min()) < dist
    # the object's pixels carry the episode's colour, shaded
    colour = np.asarray(rgb)[mask].mean(0) / 255.0
    expected = np.asarray(episode.rgb[0])
    assert np.corrcoef(colour, expected)[0, 1] > 0.9


def test_mujoco_renderer_segmentation_overlaps(posed):
    env, m, d, episode = posed
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        renderer = mujoco.Renderer(m, SIZE, SIZE)
    except Exception as err:  # no headless GL on this machine
        pytest.skip(f"MuJoCo offscreen renderer unavailable ({err!r}); projection test covers it")
    renderer.enable_segmentation_rendering()
    renderer.update_scene(d, camera=int(env.scene.camera_ids[0]))
    theirs = renderer.render()[..., 0] == env.scene.object_geom[0]
    renderer.close()
    render = jax.jit(lambda data, ep: render_camera(env._render_scene, env.cameras, data, ep, 0))
    _, _, seg = render(mjx.put_data(m, d), episode)
    ours = np.asarray(seg) == env.scene.object_geom[0]
    iou = (ours & theirs).sum() / max((ours | theirs).sum(), 1)
    assert iou > 0.6, iou


def test_camera_size_is_checked():
    with pytest.raises(SceneError, match="300x64"):
        CameraConfig(300, 64)
