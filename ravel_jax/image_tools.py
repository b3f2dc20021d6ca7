"""Image conversions and resize-with-pad, as openpi and its client do them.

Images are channels-last: [H, W, C] or batched [..., H, W, C].

* `resize_with_pad`: openpi_client's host-side version, PIL bilinear on uint8 RGB, black padding
  centred at (int((W - w') / 2), int((H - h') / 2)). Used on raw camera frames.
* `resize_with_pad_jax`: openpi's in-model version, `jax.image.resize` linear, jittable. uint8 is
  rounded and clipped and padded with 0; float images (in [-1, 1]) are clipped to [-1, 1] and
  padded with -1. The pads are `(H - h') // 2` before and the remainder after.

In both, the image is scaled by 1 / max(w / W, h / H) to `int(w / ratio) x int(h / ratio)` so it
fits the target, and an image already of the target size comes back unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from ravel_jax.errors import ObservationError


def _fitted_size(height: int, width: int, target_h: int, target_w: int) -> tuple[int, int]:
    ratio = max(width / target_w, height / target_h)
    return int(height / ratio), int(width / ratio)


def resize_with_pad(images: np.ndarray, height: int, width: int) -> np.ndarray:
    """PIL-bilinear resize-with-pad of uint8 RGB [..., h, w, 3] to [..., height, width, 3]."""
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim < 3 or images.shape[-1] != 3:
        raise ObservationError(
            f"resize_with_pad expects uint8 images [..., H, W, 3], "
            f"found {images.dtype} {images.shape}"
        )
    if images.shape[-3:-1] == (height, width):
        return images
    frames = images.reshape(-1, *images.shape[-3:])
    new_h, new_w = _fitted_size(*frames.shape[1:3], height, width)
    top, left = int((height - new_h) / 2), int((width - new_w) / 2)
    out = np.zeros((frames.shape[0], height, width, 3), dtype=np.uint8)
    for i, frame in enumerate(frames):
        resized = Image.fromarray(frame).resize((new_w, new_h), resample=Image.BILINEAR)
        out[i, top : top + new_h, left : left + new_w] = np.asarray(resized)
    return out.reshape(*images.shape[:-3], height, width, 3)


def resize_with_pad_jax(images: jax.Array, height: int, width: int) -> jax.Array:
    """Jittable linear resize-with-pad of [B, h, w, C] or [h, w, C] images (uint8 or float)."""
    if images.ndim not in (3, 4):
        raise ObservationError(
            f"resize_with_pad_jax expects [B, H, W, C] or [H, W, C], found {images.shape}"
        )
    is_uint8 = images.dtype == jnp.uint8
    if not (is_uint8 or jnp.issubdtype(images.dtype, jnp.floating)):
        raise ObservationError(
            f"resize_with_pad_jax expects uint8 or float images, found {images.dtype}"
        )
    if images.shape[-3:-1] == (height, width):
        return images
    batched = images if images.ndim == 4 else images[None]
    new_h, new_w = _fitted_size(*batched.shape[1:3], height, width)
    resized = jax.image.resize(
        batched,
        (batched.shape[0], new_h, new_w, batched.shape[3]),
        method=jax.image.ResizeMethod.LINEAR,
    )
    if is_uint8:
        resized = jnp.round(resized).clip(0, 255).astype(jnp.uint8)
    else:
        resized = resized.clip(-1.0, 1.0)
    top, left = (height - new_h) // 2, (width - new_w) // 2
    padded = jnp.pad(
        resized,
        ((0, 0), (top, height - new_h - top), (left, width - new_w - left), (0, 0)),
        constant_values=0 if is_uint8 else -1.0,
    )
    return padded if images.ndim == 4 else padded[0]


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Float images in [0, 1] -> uint8 by `(255 * x)` truncated (openpi_client); uint8 unchanged."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    if not np.issubdtype(image.dtype, np.floating):
        raise ObservationError(f"to_uint8 expects uint8 or float images, found {image.dtype}")
    return (255 * image).astype(np.uint8)


def normalize_image(images):
    """uint8 images -> float32 in [-1, 1] as `x / 255 * 2 - 1` (openpi's `Observation.from_dict`).

    numpy in, numpy out, with numpy's correctly rounded float32 arithmetic; a jax array is
    converted by XLA, whose float32 division may differ from numpy's by one ulp.
    """
    if images.dtype != np.uint8:
        raise ObservationError(f"normalize_image expects uint8 images, found {images.dtype}")
    xp = jnp if isinstance(images, jax.Array) else np
    return images.astype(xp.float32) / 255.0 * 2.0 - 1.0
