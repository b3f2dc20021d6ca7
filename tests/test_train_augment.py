"""openpi's training image augmentations (ravel_jax/training/augment.py): pinned to augmax 0.4.1,
deterministic in the key, shape, dtype and range kept, and openpi's per-camera rules."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ravel_jax.training.step as step_module
from ravel_jax.config import fixture_config
from ravel_jax.observation import Observation
from ravel_jax.policy import bundled_checkpoint
from ravel_jax.training.augment import augment_image, augment_observation
from ravel_jax.training.checkpoint import initial_params
from ravel_jax.training.objective import ObjectiveConfig, StreamingBatch
from ravel_jax.training.optimizer import OptimizerConfig, lr_schedule, make_optimizer
from ravel_jax.training.state import ModelBinder, init_train_state
from ravel_jax.training.step import make_train_step

# augmax 0.4.1's Chain, exactly as openpi's preprocess_observation builds it, run (jitted, CPU)
# on IMAGES with KEYS: the mean of each example and its pixel [5, 7].
AUGMAX = {
    "base_0_rgb": (
        [0.04665154218673706, -0.0031926813535392284, -0.01338997669517994, -0.2718285322189331],
        [
            [-0.338360071182251, 0.24958252906799316, -0.45523709058761597],
            [-0.19179975986480713, -0.11429423093795776, -0.09515994787216187],
            [-0.0459749698638916, 0.3913809061050415, -0.04909336566925049],
            [-0.021365106105804443, -0.06817406415939331, -0.6709149479866028],
        ],
    ),
    "left_wrist_0_rgb": (
        [0.04877520725131035, -0.21747879683971405, -0.005984943360090256, -0.07350628077983856],
        [
            [-0.355426549911499, 0.5932784080505371, -0.5493431091308594],
            [-0.11549115180969238, -0.7011303901672363, 0.1979684829711914],
            [0.8948779106140137, -0.634364128112793, 0.6692981719970703],
            [0.49854278564453125, 0.9058713912963867, -0.8918070197105408],
        ],
    ),
}
IMAGES = np.random.default_rng(0).uniform(-1, 1, (4, 12, 16, 3)).astype(np.float32)
KEYS = jax.random.split(jax.random.key(7), 4)


@pytest.fixture(scope="module")
def augment():
    """Jitted batch augmentation: (keys [B], images [B, H, W, 3], wrist) -> images."""
    return jax.jit(jax.vmap(augment_image, in_axes=(0, 0, None)), static_argnums=2)


@pytest.mark.parametrize("camera", sorted(AUGMAX))
def test_matches_augmax(augment, camera):
    out = np.asarray(augment(KEYS, jnp.asarray(IMAGES), "wrist" in camera))
    means, pixels = AUGMAX[camera]
    np.testing.assert_allclose(out.mean(axis=(1, 2, 3)), means, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out[:, 5, 7], pixels, atol=1e-6)


def test_deterministic_in_the_key_and_keeps_shape_dtype_range(augment):
    images = jnp.asarray(IMAGES)
    for wrist in (False, True):
        first, again = augment(KEYS, images, wrist), augment(KEYS, images, wrist)
        np.testing.assert_array_equal(np.asarray(first), np.asarray(again))
        assert first.shape == images.shape and first.dtype == images.dtype
        assert float(jnp.min(first)) >= -1.0 and float(jnp.max(first)) <= 1.0
    other = augment(jax.random.split(jax.random.key(8), 4), images, False)
    assert not np.allclose(np.asarray(other), np.asarray(augment(KEYS, images, False)))
    bf16 = augment(KEYS, images.astype(jnp.bfloat16), False)
    assert bf16.dtype == jnp.bfloat16 and bf16.shape == images.shape


def test_non_wrist_cameras_always_change_wrist_ones_only_by_colour(augment):
    images = jnp.asarray(IMAGES)
    base = np.abs(np.asarray(augment(KEYS, images, False)) - IMAGES).max(axis=(1, 2, 3))
    wrist = np.abs(np.asarray(augment(KEYS, images, True)) - IMAGES).max(axis=(1, 2, 3))
    assert np.all(base > 0.1)  # crop, resize and rotation move every image
    # Colour jitter fires with probability 1/2: with these keys, on example 1 only; the others
    # come back up to the [-1, 1] -> [0, 1] -> [-1, 1] rounding.
    assert wrist[1] > 0.1 and np.all(wrist[[0, 2, 3]] < 1e-6)


def test_observation_cameras_share_each_examples_key():
    images = jnp.asarray(IMAGES)
    obs = Observation(
        images={"base_0_rgb": images, "right_0_rgb": images, "left_wrist_0_rgb": images},
        image_masks={k: jnp.ones(4, bool) for k in ("base_0_rgb", "right_0_rgb", "left_wrist_0_rgb")},
        state=jnp.zeros((4, 32)),
        tokenized_prompt=jnp.zeros((4, 8), jnp.int32),
        tokenized_prompt_mask=jnp.ones((4, 8), bool),
    )
    out = jax.jit(augment_observation)(jax.random.key(5), obs)
    keys = jax.random.split(jax.random.key(5), 4)
    # openpi hands every camera of an example the same key: two non-wrist cameras with the same
    # frame come out equal, and each matches augment_image with the example's key.
    np.testing.assert_array_equal(np.asarray(out.images["base_0_rgb"]), np.asarray(out.images["right_0_rgb"]))
    expected = jax.jit(jax.vmap(augment_image, in_axes=(0, 0, None)), static_argnums=2)(keys, images, True)
    np.testing.assert_array_equal(np.asarray(out.images["left_wrist_0_rgb"]), np.asarray(expected))
    np.testing.assert_array_equal(np.asarray(out.state), np.asarray(obs.state))
    assert {k: bool(v.all()) for k, v in out.image_masks.items()} == dict.fromkeys(obs.images, True)



def test_train_step_augments_the_observation(monkeypatch):
    """With augment=True the step runs the observation through augment_observation (traced
    shape-only, no compile) and keeps its outputs."""
    config = fixture_config(offset_conditioning=True, dtype="float32", image_keys=("base_0_rgb",))
    opt = OptimizerConfig(warmup_steps=1, decay_steps=10)
    optimizer = make_optimizer(opt)
    state = jax.eval_shape(lambda p: init_train_state(p, optimizer), initial_params(config, bundled_checkpoint()))
    batch = StreamingBatch(
        obs=Observation.zeros(config, 2),
        actions=jnp.zeros((2, 1, 10, 32)),
        action_mask=jnp.ones((2, 1, 10), bool),
        offsets=jnp.zeros((2, 1), jnp.int32),
    )
    seen = []

    def spy(rng, obs):
        seen.append(obs.images["base_0_rgb"].shape)
        return augment_observation(rng, obs)

    monkeypatch.setattr(step_module, "augment_observation", spy)
    step = make_train_step(ModelBinder(config), ObjectiveConfig(5, 2), optimizer, lr_schedule(opt), augment=True)
    out, metrics = jax.eval_shape(step, state, batch)
    assert seen == [batch.obs.images["base_0_rgb"].shape]
    assert metrics["loss"].shape == () and jax.tree.structure(out) == jax.tree.structure(state)
