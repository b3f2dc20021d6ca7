"""What a decoded policy-server request must be before the policy transforms see it.

openpi's raw observation layout (`ravel_jax.transforms`): {"image": {camera: [h, w, 3] uint8 or
float array}, "image_mask": {camera: bool} (optional), "state": [d] numeric array, "prompt": str}.
Missing keys and wrong shapes are reported by the transforms themselves (ObservationError); this
module rejects what they would not name clearly: a request that is not a map, non-string keys,
non-array images, a non-numeric state and a non-string prompt.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ravel_jax.errors import RequestError


def check_request(request: Any) -> dict:
    """Returns `request` if it is a well-typed observation map; raises RequestError otherwise."""
    if not isinstance(request, dict):
        raise RequestError(f"a request must be a map of observation fields, found {type(request).__name__}")
    odd = [key for key in request if not isinstance(key, str)]
    if odd:
        raise RequestError(f"request keys must be strings, found {odd!r}")
    images = request.get("image")
    if isinstance(images, dict):
        for key, image in images.items():
            if not isinstance(image, np.ndarray):
                raise RequestError(f"image {key!r}: expected an array, found {type(image).__name__}")
    state = request.get("state")
    if state is not None:
        if not isinstance(state, np.ndarray) or not (
            np.issubdtype(state.dtype, np.integer) or np.issubdtype(state.dtype, np.floating)
        ):
            found = state.dtype if isinstance(state, np.ndarray) else type(state).__name__
            raise RequestError(f"state: expected a numeric array, found {found}")
    prompt = request.get("prompt")
    if prompt is not None and not isinstance(prompt, str):
        raise RequestError(f"prompt: expected a string, found {type(prompt).__name__}")
    return request
