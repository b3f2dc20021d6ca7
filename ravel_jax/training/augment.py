"""openpi's training image augmentations, on device inside the jitted train step.

openpi augments in `preprocess_observation(train=True)` (openpi-spec 7.3) with augmax 0.4.1,
per example, on images mapped from the model's [-1, 1] to [0, 1] and back. What augmax does
there, reproduced here (rng use included):

- Cameras whose key lacks "wrist" (openpi's rule): a random crop of int(0.95 W) x int(0.95 H)
  (centre offset uniform within the image), resized back to H x W, then rotated about the centre
  by an angle uniform in [-5, 5] degrees. augmax composes the three into one affine map of the
  output pixel grid and samples the image once, bilinearly, with zeros outside it.
- Every camera: augmax's `ColorJitter(brightness=0.3, contrast=0.4, saturation=0.5)` with its
  defaults hue=0.1 and p=0.5. With probability 1/2 the image changes, else it is left as is;
  a change converts to HSV, moves V by a brightness and then a contrast curve, shifts H by an
  amount uniform in [-0.1, 0.1] turns, and converts back. augmax 0.4.1 computes the saturation
  change and discards it, so saturation never changes. One draw of each amount per image.
- Keys: per example e, augmax's Chain splits e into one key per sub-chain ([geometric, colour]
  for a non-wrist camera, [colour] for a wrist one); the geometric key splits into (crop,
  resize, rotate); the colour key splits into one jitter key, which splits into 5 (brightness,
  contrast, hue, saturation, unused) and itself draws the p=0.5 coin. openpi hands every camera
  of an example the same key e.

Images keep their shape and dtype; the values stay in [-1, 1] (the maps above keep [0, 1]).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ravel_jax.observation import Observation

Array = jax.Array
CROP_FRACTION = 0.95
MAX_ROTATION_DEG = 5.0
BRIGHTNESS, CONTRAST, HUE = 0.3, 0.4, 0.1
JITTER_PROB = 0.5
JITTER_KEYS = 5  # brightness, contrast, hue, saturation, and one for p < 1


def is_wrist_camera(key: str) -> bool:
    """openpi's rule: a camera whose key contains "wrist" gets no crop or rotation."""
    return "wrist" in key


def _geometric(rng: Array, image: Array) -> Array:
    """Crop, resize back and rotate, sampled once: image [H, W, C] float32 -> [H, W, C]."""
    height, width = image.shape[:2]
    crop_h, crop_w = int(height * CROP_FRACTION), int(width * CROP_FRACTION)
    crop_key, _, rotate_key = jax.random.split(rng, 3)
    limit = jnp.array([(height - crop_h) / 2, (width - crop_w) / 2])
    centre = jax.random.uniform(crop_key, [2], minval=-limit, maxval=limit)
    crop = jnp.array([[1, 0, centre[0]], [0, 1, centre[1]], [0, 0, 1]])
    resize = jnp.array([[crop_h / height, 0, 0], [0, crop_w / width, 0], [0, 0, 1]])
    theta = jax.random.uniform(
        rotate_key, minval=math.radians(-MAX_ROTATION_DEG), maxval=math.radians(MAX_ROTATION_DEG)
    )
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    rotate = jnp.array([[cos, sin, 0], [-sin, cos, 0], [0, 0, 1]])
    # augmax composes the chain from its last map to its first, onto the output grid.
    transform = jnp.eye(3)
    for matrix in (rotate, resize, crop):
        transform = matrix @ transform
    centre_px = jnp.array([height / 2 - 0.5, width / 2 - 0.5]).reshape(2, 1, 1)
    grid = jnp.mgrid[0:height, 0:width] - centre_px
    homogeneous = jnp.concatenate([grid, jnp.ones([1, height, width])])
    mapped = jnp.tensordot(transform, homogeneous, axes=1)
    coords = (mapped[:2] / mapped[2:]).reshape(2, -1) + centre_px.reshape(2, 1)

    def sample(channel):
        return jax.scipy.ndimage.map_coordinates(channel, coords, order=1, mode="constant", cval=0)

    return jax.vmap(sample, in_axes=-1, out_axes=-1)(image).reshape(image.shape)


def _adjust_brightness(value: Array, amount: Array) -> Array:
    return jnp.where(amount < 0.0, value * (1.0 + amount), value * (1.0 - amount) + amount)


def _adjust_contrast(value: Array, amount: Array) -> Array:
    """augmax's invertible contrast curve: a line of slope tan((amount + 1) pi / 4) through
    (0.5, 0.5), bent near 0 and 1 so that [0, 1] maps onto itself."""
    slant = jnp.tan((amount + 1.0) * (jnp.pi / 4))
    low = (slant - jnp.square(slant)) / (2 * (1 - jnp.square(slant)))
    high = 1 - low
    return jnp.piecewise(
        value,
        [value < low, value > high],
        [
            lambda x: x / slant,
            lambda x: (x / slant) + 1 - 1 / slant,
            lambda x: slant * (x - 0.5) + 0.5,
        ],
    )


def _colour_jitter(rng: Array, image: Array) -> Array:
    """augmax's ColorJitter (see the module docstring) on image [H, W, 3] float32 in [0, 1]."""
    keys = jax.random.split(rng, JITTER_KEYS)
    # RGB -> HSV per pixel (hue in turns).
    value = jnp.max(image, axis=-1)
    spread = value - jnp.min(image, axis=-1)
    largest = jnp.argmax(image, axis=-1)
    second = jnp.take_along_axis(image, jnp.mod(largest + 1, 3)[..., None], axis=-1)[..., 0]
    third = jnp.take_along_axis(image, jnp.mod(largest + 2, 3)[..., None], axis=-1)[..., 0]
    hue = jnp.where(spread == 0.0, 0.0, (2 * largest + (second - third) / spread) / 6)
    saturation = jnp.where(value == 0, 0.0, spread / value)

    def amount(key, strength):
        return jax.random.uniform(key, minval=-strength, maxval=strength)

    value = _adjust_brightness(value, amount(keys[0], BRIGHTNESS))
    value = _adjust_contrast(value, amount(keys[1], CONTRAST))
    hue = hue + amount(keys[2], HUE)
    # HSV -> RGB.
    k = jnp.mod(jnp.array([5, 3, 1]) + hue[..., None] * 6, 6)
    weight = jnp.maximum(0, jnp.minimum(jnp.minimum(k, 4 - k), 1))
    jittered = value[..., None] - value[..., None] * saturation[..., None] * weight
    return jnp.where(jax.random.bernoulli(rng, JITTER_PROB), jittered, image)


def augment_image(rng: Array, image: Array, wrist: bool) -> Array:
    """One camera image [H, W, 3] in [-1, 1] -> the same shape and dtype, augmented as openpi
    (module docstring); `wrist` skips the crop and rotation."""
    x = image.astype(jnp.float32) / 2.0 + 0.5
    if wrist:
        (colour_key,) = jax.random.split(rng, 1)
    else:
        geometric_key, colour_key = jax.random.split(rng, 2)
        x = _geometric(geometric_key, x)
    (jitter_key,) = jax.random.split(colour_key, 1)
    x = _colour_jitter(jitter_key, x)
    return (x * 2.0 - 1.0).astype(image.dtype)


def augment_observation(rng: Array, obs: Observation) -> Observation:
    """Every camera of every example augmented: example b uses key split(rng, B)[b] for all its
    cameras (openpi's use). Masks, state and prompt are unchanged."""
    keys = jax.random.split(rng, obs.batch_size)
    images = {
        key: jax.vmap(lambda k, x, wrist=is_wrist_camera(key): augment_image(k, x, wrist))(
            keys, image
        )
        for key, image in obs.images.items()
    }
    return Observation(
        images=images,
        image_masks=obs.image_masks,
        state=obs.state,
        tokenized_prompt=obs.tokenized_prompt,
        tokenized_prompt_mask=obs.tokenized_prompt_mask,
    )
