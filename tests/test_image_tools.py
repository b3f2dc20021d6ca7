"""Tests of ravel_jax/image_tools.py: resize-with-pad placement, uint8 <-> [-1, 1] conversions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from ravel_jax.errors import ObservationError
from ravel_jax.image_tools import normalize_image, resize_with_pad, resize_with_pad_jax, to_uint8

# A 121 x 200 frame fits 224 x 224 as 135 x 224: 89 rows of padding, 44 above and 45 below.
TOP, CONTENT = 44, 135


def test_pil_resize_with_pad_places_content_and_black_bars():
    frame = np.full((121, 200, 3), 200, dtype=np.uint8)
    out = resize_with_pad(frame, 224, 224)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert (out[:TOP] == 0).all() and (out[TOP + CONTENT :] == 0).all()
    assert (out[TOP : TOP + CONTENT] == 200).all()


def test_pil_resize_with_pad_is_pil_bilinear_and_batched():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(2, 3, 121, 200, 3), dtype=np.uint8)
    out = resize_with_pad(frames, 224, 224)
    assert out.shape == (2, 3, 224, 224, 3)
    expected = np.asarray(
        Image.fromarray(frames[1, 2]).resize((224, CONTENT), resample=Image.BILINEAR)
    )
    np.testing.assert_array_equal(out[1, 2, TOP : TOP + CONTENT], expected)


def test_pil_resize_of_a_tall_frame_pads_left_and_right():
    frame = np.full((300, 100, 3), 9, dtype=np.uint8)
    out = resize_with_pad(frame, 224, 224)
    # 300 x 100 -> 224 x 74 (int(100 / (300 / 224)) = 74), 75 columns of padding on each side.
    assert (
        (out[:, :75] == 0).all() and (out[:, 75 + 74 :] == 0).all() and (out[:, 75:149] == 9).all()
    )


def test_resize_is_identity_at_target_size():
    frame = np.zeros((224, 224, 3), dtype=np.uint8)
    assert resize_with_pad(frame, 224, 224) is frame
    image = jnp.zeros((1, 224, 224, 3))
    assert resize_with_pad_jax(image, 224, 224) is image


def test_jax_resize_float_pads_with_minus_one_and_clips():
    image = jnp.full((2, 121, 200, 3), 0.25, dtype=jnp.float32)
    out = jax.jit(resize_with_pad_jax, static_argnums=(1, 2))(image, 224, 224)
    assert out.shape == (2, 224, 224, 3) and out.dtype == jnp.float32
    out = np.asarray(out)
    assert (out[:, :TOP] == -1.0).all() and (out[:, TOP + CONTENT :] == -1.0).all()
    np.testing.assert_allclose(out[:, TOP : TOP + CONTENT], 0.25, rtol=0, atol=1e-6)
    loud = resize_with_pad_jax(jnp.full((121, 200, 3), 3.0), 224, 224)
    assert loud.shape == (224, 224, 3) and float(loud.max()) == 1.0


def test_jax_resize_uint8_pads_with_zero():
    out = np.asarray(resize_with_pad_jax(jnp.full((121, 200, 3), 200, dtype=jnp.uint8), 224, 224))
    assert out.dtype == np.uint8
    assert (out[:TOP] == 0).all() and (out[TOP + CONTENT :] == 0).all()
    assert (out[TOP : TOP + CONTENT] == 200).all()


def test_conversions():
    values = np.array([0, 1, 127, 128, 255], dtype=np.uint8)
    unit = normalize_image(values)
    assert isinstance(unit, np.ndarray) and unit.dtype == np.float32
    # openpi's formula, each step rounded to float32.
    f32 = np.float32
    expected = [f32(f32(f32(v) / f32(255)) * f32(2)) - f32(1) for v in values.tolist()]
    np.testing.assert_array_equal(unit, np.array(expected, dtype=np.float32))
    on_device = normalize_image(jnp.asarray(values))
    assert on_device.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(on_device), unit, rtol=0, atol=6e-8)
    assert float(normalize_image(values)[0]) == -1.0 and float(normalize_image(values)[-1]) == 1.0
    np.testing.assert_array_equal(to_uint8(np.array([0.0, 0.5, 0.999, 1.0])), [0, 127, 254, 255])
    assert to_uint8(values) is values


def test_bad_inputs_are_named():
    with pytest.raises(
        ObservationError, match=r"uint8 images \[\.\.\., H, W, 3\], found float32 \(4, 4, 3\)"
    ):
        resize_with_pad(np.zeros((4, 4, 3), np.float32), 224, 224)
    with pytest.raises(ObservationError, match="expects uint8 images, found float32"):
        normalize_image(np.zeros(3, np.float32))
    with pytest.raises(ObservationError, match="found int32"):
        resize_with_pad_jax(jnp.zeros((4, 4, 3), jnp.int32), 224, 224)
