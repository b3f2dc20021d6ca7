"""The model input: a batch of camera images, image masks, state and tokenized prompt.

`Observation` is openpi's `Observation` without the FAST-only token masks, as a frozen dataclass
registered as a JAX pytree (so it passes through `jax.jit`, `jax.tree.map` and sharding).

Shapes (B batch, L = max_token_len, A = action_dim):
    images:                dict camera key -> float32 [B, 224, 224, 3] in [-1, 1]
    image_masks:           dict camera key -> bool [B]  (False: the camera is absent)
    state:                 float32 [B, A]  normalised and zero-padded
    tokenized_prompt:      int32 [B, L]
    tokenized_prompt_mask: bool [B, L]
The camera keys are ordered as the model reads them (openpi: base, left wrist, right wrist).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ravel_jax.config import IMAGE_KEYS, IMAGE_RESOLUTION, Pi0Config
from ravel_jax.errors import ObservationError
from ravel_jax.image_tools import normalize_image


def _shape(x) -> tuple[int, ...]:
    return tuple(np.shape(x))


def _dtype(x) -> np.dtype:
    return np.dtype(getattr(x, "dtype", np.asarray(x).dtype))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Observation:
    images: dict[str, jax.Array]
    image_masks: dict[str, jax.Array]
    state: jax.Array
    tokenized_prompt: jax.Array
    tokenized_prompt_mask: jax.Array

    @property
    def batch_size(self) -> int:
        return self.state.shape[0]

    @classmethod
    def from_dict(
        cls,
        data: Mapping[str, Any],
        image_keys: Sequence[str] = IMAGE_KEYS,
        image_resolution: tuple[int, int] = IMAGE_RESOLUTION,
        state_dim: int | None = None,
        max_token_len: int | None = None,
    ) -> Observation:
        """Builds a validated batch from openpi's dict layout.

        `data` = {"image": {key: [B, H, W, 3] uint8 or float in [-1, 1]},
                  "image_mask": {key: bool [B]} (optional; missing masks are True),
                  "state": [B, A], "tokenized_prompt": int [B, L],
                  "tokenized_prompt_mask": bool [B, L]}.
        Cameras are taken in `image_keys` order and any others are dropped. uint8 images become
        `x / 255 * 2 - 1` in float32. Images must already be `image_resolution` (resize first with
        `ravel_jax.image_tools`). `state_dim` and `max_token_len`, when given, are checked too.
        Raises ObservationError naming the missing key, or the bad shape or dtype.
        """
        for key in ("image", "state", "tokenized_prompt", "tokenized_prompt_mask"):
            if key not in data:
                raise ObservationError(f"observation has no {key!r} (it has {sorted(data)})")
        raw_images = data["image"]
        if not isinstance(raw_images, Mapping):
            raise ObservationError(
                f"'image' must map camera keys to arrays, found {type(raw_images).__name__}"
            )
        raw_masks = data.get("image_mask", {})
        batch_sizes: dict[str, int] = {}

        def check(name: str, value, trailing: tuple[int | None, ...]) -> tuple[int, ...]:
            shape = _shape(value)
            fits = len(shape) == 1 + len(trailing) and all(
                want is None or want == got for want, got in zip(trailing, shape[1:])
            )
            if not fits:
                expected = ", ".join(["B", *("*" if t is None else str(t) for t in trailing)])
                raise ObservationError(f"{name}: expected shape [{expected}], found {list(shape)}")
            batch_sizes[name] = shape[0]
            return shape

        images, masks = {}, {}
        for key in image_keys:
            if key not in raw_images:
                raise ObservationError(
                    f"observation is missing camera {key!r} (it has {sorted(raw_images)}; "
                    f"the model needs {list(image_keys)})"
                )
            image = raw_images[key]
            check(f"image {key!r}", image, (*image_resolution, 3))
            dtype = _dtype(image)
            if dtype == np.uint8:
                images[key] = normalize_image(image)
            elif np.issubdtype(dtype, np.floating):
                images[key] = jnp.asarray(image, dtype=jnp.float32)
            else:
                raise ObservationError(f"image {key!r}: expected uint8 or float, found {dtype}")
            if key in raw_masks:
                mask = raw_masks[key]
                check(f"image_mask {key!r}", mask, ())
                if _dtype(mask) != np.bool_:
                    raise ObservationError(
                        f"image_mask {key!r}: expected bool, found {_dtype(mask)}"
                    )
                masks[key] = jnp.asarray(mask)
        state_shape = check("state", data["state"], (state_dim,))
        if not np.issubdtype(_dtype(data["state"]), np.floating):
            raise ObservationError(f"state: expected a float array, found {_dtype(data['state'])}")
        tokens_shape = check("tokenized_prompt", data["tokenized_prompt"], (max_token_len,))
        if not np.issubdtype(_dtype(data["tokenized_prompt"]), np.integer):
            raise ObservationError(
                f"tokenized_prompt: expected integer ids, found {_dtype(data['tokenized_prompt'])}"
            )
        check("tokenized_prompt_mask", data["tokenized_prompt_mask"], (tokens_shape[1],))
        if _dtype(data["tokenized_prompt_mask"]) != np.bool_:
            raise ObservationError(
                "tokenized_prompt_mask: expected bool, "
                f"found {_dtype(data['tokenized_prompt_mask'])}"
            )
        if len(set(batch_sizes.values())) != 1:
            raise ObservationError(f"batch sizes disagree: {batch_sizes}")
        batch = state_shape[0]
        for key in image_keys:
            masks.setdefault(key, jnp.ones((batch,), dtype=jnp.bool_))
        return cls(
            images=images,
            image_masks={key: masks[key] for key in image_keys},
            state=jnp.asarray(data["state"], dtype=jnp.float32),
            tokenized_prompt=jnp.asarray(data["tokenized_prompt"], dtype=jnp.int32),
            tokenized_prompt_mask=jnp.asarray(data["tokenized_prompt_mask"]),
        )

    @classmethod
    def zeros(cls, config: Pi0Config, batch: int) -> Observation:
        """A placeholder batch of `config`'s shapes, for tracing, tests and benchmarks.

        Images and state are 0, every image mask is True, token ids are 0 and every token is
        marked valid (so no attention row is fully masked).
        """
        size = config.vision.image_size
        return cls(
            images={
                key: jnp.zeros((batch, size, size, 3), jnp.float32) for key in config.image_keys
            },
            image_masks={key: jnp.ones((batch,), jnp.bool_) for key in config.image_keys},
            state=jnp.zeros((batch, config.action_dim), jnp.float32),
            tokenized_prompt=jnp.zeros((batch, config.max_token_len), jnp.int32),
            tokenized_prompt_mask=jnp.ones((batch, config.max_token_len), jnp.bool_),
        )

    def to_dict(self) -> dict[str, Any]:
        """The openpi dict layout that `from_dict` reads (float images, so no conversion again)."""
        return {
            "image": dict(self.images),
            "image_mask": dict(self.image_masks),
            "state": self.state,
            "tokenized_prompt": self.tokenized_prompt,
            "tokenized_prompt_mask": self.tokenized_prompt_mask,
        }
