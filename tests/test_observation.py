"""Tests of ravel_jax/observation.py: openpi's from_dict layout, validation errors, pytree use."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ravel_jax.config import IMAGE_KEYS, fixture_config
from ravel_jax.errors import ObservationError
from ravel_jax.observation import Observation


def reference_dict(reference) -> dict:
    return {
        "image": {key: reference[f"image_{key}"] for key in IMAGE_KEYS},
        "image_mask": {key: reference[f"image_mask_{key}"] for key in IMAGE_KEYS},
        "state": reference["state"],
        "tokenized_prompt": reference["tokenized_prompt"],
        "tokenized_prompt_mask": reference["tokenized_prompt_mask"],
    }


def test_from_dict_keeps_reference_arrays(reference):
    obs = Observation.from_dict(reference_dict(reference), state_dim=32, max_token_len=48)
    assert obs.batch_size == 2 and list(obs.images) == list(IMAGE_KEYS)
    for key in IMAGE_KEYS:
        np.testing.assert_array_equal(np.asarray(obs.images[key]), reference[f"image_{key}"])
        np.testing.assert_array_equal(
            np.asarray(obs.image_masks[key]), reference[f"image_mask_{key}"]
        )
    assert obs.tokenized_prompt.dtype == jnp.int32 and obs.state.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(obs.tokenized_prompt), reference["tokenized_prompt"])


def test_uint8_images_order_extra_cameras_and_default_masks(reference):
    data = reference_dict(reference)
    pixels = np.arange(2 * 224 * 224 * 3).reshape(2, 224, 224, 3).astype(np.uint8)
    data["image"] = {
        "right_wrist_0_rgb": data["image"]["right_wrist_0_rgb"],
        "extra_cam": pixels,
        "base_0_rgb": pixels,
        "left_wrist_0_rgb": data["image"]["left_wrist_0_rgb"],
    }
    data["image_mask"] = {"right_wrist_0_rgb": np.array([False, True])}
    obs = Observation.from_dict(data)
    assert list(obs.images) == list(IMAGE_KEYS) and list(obs.image_masks) == list(IMAGE_KEYS)
    base = np.asarray(obs.images["base_0_rgb"])
    assert base.dtype == np.float32 and base.min() == -1.0 and base.max() == 1.0
    np.testing.assert_array_equal(
        base[0, 0, 0], (np.arange(3, dtype=np.float32) / 255.0) * 2.0 - 1.0
    )
    assert np.asarray(obs.image_masks["base_0_rgb"]).tolist() == [True, True]
    assert np.asarray(obs.image_masks["right_wrist_0_rgb"]).tolist() == [False, True]


def test_missing_camera_is_named(reference):
    data = reference_dict(reference)
    del data["image"]["left_wrist_0_rgb"]
    with pytest.raises(
        ObservationError,
        match=r"missing camera 'left_wrist_0_rgb' \(it has \['base_0_rgb', 'right_wrist_0_rgb'\]",
    ):
        Observation.from_dict(data)


def test_wrong_image_shape_names_expected_and_found(reference):
    data = reference_dict(reference)
    data["image"]["base_0_rgb"] = np.zeros((2, 256, 256, 3), np.float32)
    with pytest.raises(
        ObservationError,
        match=r"image 'base_0_rgb': expected shape \[B, 224, 224, 3\], found \[2, 256, 256, 3\]",
    ):
        Observation.from_dict(data)
    data["image"]["base_0_rgb"] = np.zeros((224, 224, 3), np.float32)
    with pytest.raises(ObservationError, match=r"found \[224, 224, 3\]"):
        Observation.from_dict(data)


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda d: d["image"].update(base_0_rgb=np.zeros((2, 224, 224, 3), np.int16)),
            "expected uint8 or float, found int16",
        ),
        (lambda d: d.update(state=d["state"][:1]), r"batch sizes disagree: \{.*'state': 1"),
        (
            lambda d: d.update(state=d["state"][:, :8]),
            r"state: expected shape \[B, 32\], found \[2, 8\]",
        ),
        (
            lambda d: d.update(tokenized_prompt_mask=d["tokenized_prompt_mask"][:, :40]),
            r"tokenized_prompt_mask: expected shape \[B, 48\], found \[2, 40\]",
        ),
        (
            lambda d: d.update(tokenized_prompt=d["tokenized_prompt"].astype(np.float32)),
            "expected integer ids, found float32",
        ),
        (
            lambda d: d["image_mask"].update(base_0_rgb=np.array([1, 0])),
            r"image_mask 'base_0_rgb': expected bool, found int64",
        ),
        (lambda d: d.pop("tokenized_prompt"), "observation has no 'tokenized_prompt'"),
        (
            lambda d: d.update(image=[d["image"]["base_0_rgb"]]),
            "'image' must map camera keys to arrays, found list",
        ),
    ],
)
def test_bad_fields_are_named(reference, edit, message):
    data = reference_dict(reference)
    edit(data)
    with pytest.raises(ObservationError, match=message):
        Observation.from_dict(data, state_dim=32, max_token_len=48)


def test_zeros_has_the_config_shapes_and_is_a_pytree():
    config = fixture_config()
    obs = Observation.zeros(config, batch=3)
    shapes = {
        jax.tree_util.keystr(path): leaf.shape
        for path, leaf in jax.tree_util.tree_leaves_with_path(obs)
    }
    assert shapes[".images['base_0_rgb']"] == (3, 224, 224, 3)
    assert shapes[".image_masks['right_wrist_0_rgb']"] == (3,)
    assert shapes[".state"] == (3, 32)
    assert shapes[".tokenized_prompt"] == (3, 48) and shapes[".tokenized_prompt_mask"] == (3, 48)
    assert len(shapes) == 9
    assert bool(obs.tokenized_prompt_mask.all()) and float(obs.images["base_0_rgb"].sum()) == 0.0
    doubled = jax.jit(lambda o: jax.tree.map(lambda x: x + x, o))(obs)
    assert isinstance(doubled, Observation) and doubled.state.shape == (3, 32)
    again = Observation.from_dict(obs.to_dict(), state_dim=32, max_token_len=48)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool((a == b).all()), again, obs))
