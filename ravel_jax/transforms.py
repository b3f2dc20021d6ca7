"""openpi's policy input and output transforms for pi0 / pi0.5, as one small object.

Inference input, per example (openpi's `Normalize`, `ResizeImages`, `TokenizePrompt`,
`PadStatesAndActions`, then batching and `Observation.from_dict`):

    raw = {"image": {camera key: [h, w, 3] uint8, or float in [-1, 1]},
           "image_mask": {camera key: bool} (optional, default True),
           "state": [d] raw robot state,
           "prompt": str}
    -> state normalised with the `state` stats (quantile for pi0.5, z-score for pi0)
    -> prompt tokenized (pi0.5 discrete-state format when `discrete_state_input`)
    -> state zero-padded to action_dim; images resized with pad to 224 x 224
    -> a batched `Observation`.

This is the layout openpi's robot-specific input transforms (`LiberoInputs`, `DroidInputs`)
produce; `libero_inputs` maps the LIBERO client's dict to it.

Output: model actions [B, H, action_dim] (normalised) -> unnormalised with the `actions` stats ->
(openpi's `AbsoluteActions`, for checkpoints trained on delta actions: plus the raw state on the
`delta_action_mask` dims) -> the robot's first `robot_action_dim` dims. Training: raw action
chunks [..., H, d] -> normalised -> zero-padded to action_dim.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ravel_jax.config import IMAGE_RESOLUTION, Pi0Config
from ravel_jax.errors import ObservationError
from ravel_jax.image_tools import resize_with_pad, resize_with_pad_jax, to_uint8
from ravel_jax.normalize import NormStats, normalize, pad_to_dim, unnormalize
from ravel_jax.observation import Observation
from ravel_jax.tokenizer import PaligemmaTokenizer


@dataclasses.dataclass(frozen=True)
class PolicyTransforms:
    """Input, output and training-target transforms of one policy.

    `norm_stats` maps "state" and "actions" to their stats (e.g. from `load_norm_stats`).
    `robot_action_dim` is how many action dims the robot takes (openpi's output slicing, e.g. 7
    for LIBERO). `delta_action_mask`: openpi's mask of the action dims its training config made
    relative to the raw state (`DeltaActions`; `parse_delta_action_mask`), or None. Build it from
    a model config with `from_config`. `absent_cameras`: cameras the checkpoint was trained
    with that this deployment never has (`load_policy(absent_cameras=...)`, whose model then
    leaves them out of its prefix); an observation may omit them or send them masked, and one
    that sends such a camera unmasked is refused rather than silently dropped.
    """

    norm_stats: Mapping[str, NormStats]
    tokenizer: PaligemmaTokenizer
    image_keys: tuple[str, ...]
    action_dim: int
    robot_action_dim: int
    use_quantiles: bool
    discrete_state_input: bool
    image_resolution: tuple[int, int] = IMAGE_RESOLUTION
    delta_action_mask: tuple[bool, ...] | None = None
    absent_cameras: tuple[str, ...] = ()

    def __post_init__(self):
        if self.robot_action_dim > self.action_dim:
            raise ValueError(
                f"robot_action_dim={self.robot_action_dim} exceeds the model's "
                f"action_dim={self.action_dim}"
            )
        both = sorted(set(self.absent_cameras) & set(self.image_keys))
        if both:
            raise ValueError(f"cameras {both} are both absent and among the model's image_keys")
        mask = self.delta_action_mask
        if mask is not None and len(mask) > self.norm_stats["state"].dim:
            raise ValueError(
                f"delta_action_mask has {len(mask)} entries but the state has "
                f"{self.norm_stats['state'].dim} dims"
            )

    @classmethod
    def from_config(
        cls,
        config: Pi0Config,
        norm_stats: Mapping[str, NormStats],
        tokenizer_path: str | os.PathLike,
        *,
        discrete_state_input: bool | None = None,
        robot_action_dim: int | None = None,
        delta_action_mask: Sequence[bool] | None = None,
        absent_cameras: Sequence[str] = (),
    ) -> PolicyTransforms:
        """openpi's choices for `config`: quantiles and discrete state input for pi0.5, z-score
        and no state in the prompt for pi0.

        Pass `discrete_state_input=False` for pi0.5 checkpoints trained without the state in the
        prompt (`pi05_libero`). `robot_action_dim` defaults to the dims of the `actions` stats.
        `absent_cameras` must be left out of `config.image_keys` already.
        """
        return cls(
            norm_stats=norm_stats,
            tokenizer=PaligemmaTokenizer(tokenizer_path, config.max_token_len),
            image_keys=config.image_keys,
            action_dim=config.action_dim,
            robot_action_dim=(
                norm_stats["actions"].dim if robot_action_dim is None else robot_action_dim
            ),
            use_quantiles=config.pi05,
            discrete_state_input=config.pi05
            if discrete_state_input is None
            else discrete_state_input,
            image_resolution=(config.vision.image_size, config.vision.image_size),
            delta_action_mask=None if delta_action_mask is None else tuple(delta_action_mask),
            absent_cameras=tuple(absent_cameras),
        )

    def example(self, raw: Mapping[str, Any]) -> dict[str, Any]:
        """One raw example -> openpi's unbatched model dict (numpy; images still uint8 or float)."""
        for key in ("image", "state", "prompt"):
            if key not in raw:
                raise ObservationError(f"raw observation has no {key!r} (it has {sorted(raw)})")
        if not isinstance(raw["image"], Mapping):
            raise ObservationError(
                f"raw 'image' must map camera keys to frames, found {type(raw['image']).__name__}"
            )
        for key in self.absent_cameras:
            mask = raw.get("image_mask", {}).get(key)
            if key in raw["image"] and (mask is None or _mask(key, mask)):
                raise ObservationError(
                    f"camera {key!r} is declared absent (absent_cameras), so the model leaves it out "
                    "of its prefix; send it masked (image_mask False) or not at all, not with "
                    + ("no image_mask" if mask is None else "image_mask True")
                )
        state = np.asarray(raw["state"])
        if state.ndim != 1 or state.shape[0] > self.action_dim:
            raise ObservationError(
                f"state: expected a vector of at most action_dim={self.action_dim} dims, "
                f"found shape {list(state.shape)}"
            )
        state = normalize(state, self.norm_stats["state"], use_quantiles=self.use_quantiles)
        tokens, token_mask = self.tokenizer.tokenize(
            str(raw["prompt"]), state if self.discrete_state_input else None
        )
        return {
            "image": {
                key: self._resize(key, image)
                for key, image in raw["image"].items()
                if key in self.image_keys
            },
            "image_mask": {
                key: _mask(key, mask) for key, mask in raw.get("image_mask", {}).items()
            },
            "state": pad_to_dim(state, self.action_dim).astype(np.float32),
            "tokenized_prompt": tokens,
            "tokenized_prompt_mask": token_mask,
        }

    def _resize(self, key: str, image) -> np.ndarray:
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[-1] != 3:
            raise ObservationError(f"image {key!r}: expected [H, W, 3], found {list(image.shape)}")
        height, width = self.image_resolution
        if image.dtype == np.uint8:
            return resize_with_pad(image, height, width)
        if np.issubdtype(image.dtype, np.floating):
            return np.asarray(resize_with_pad_jax(image, height, width))
        raise ObservationError(f"image {key!r}: expected uint8 or float, found {image.dtype}")

    def observation(self, raw: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> Observation:
        """One raw example (batch 1) or a sequence of them -> a validated `Observation`."""
        examples = [self.example(r) for r in ([raw] if isinstance(raw, Mapping) else raw)]
        if not examples:
            raise ObservationError("no examples to batch")
        images, masks = {}, {}
        for key in examples[0]["image"]:
            present = [e["image"].get(key) for e in examples]
            if any(image is None for image in present):
                raise ObservationError(
                    f"camera {key!r} is in some examples of the batch but not all"
                )
            if len({image.dtype for image in present}) != 1:
                raise ObservationError(f"camera {key!r}: examples mix image dtypes")
            images[key] = np.stack(present)
        for key in {k for e in examples for k in e["image_mask"]}:
            masks[key] = np.array([e["image_mask"].get(key, True) for e in examples])
        batch = {
            "image": images,
            "image_mask": masks,
            **{
                name: np.stack([e[name] for e in examples])
                for name in ("state", "tokenized_prompt", "tokenized_prompt_mask")
            },
        }
        return Observation.from_dict(
            batch,
            image_keys=self.image_keys,
            image_resolution=self.image_resolution,
            state_dim=self.action_dim,
            max_token_len=self.tokenizer.max_len,
        )

    def actions_out(self, actions, raw_state=None) -> np.ndarray:
        """Model actions [..., H, action_dim] (normalised) -> robot [..., H, robot_action_dim].

        float64 numpy, as openpi's output transforms return them. `raw_state` [..., d], the
        state of the observation the actions were sampled from, is needed (and only used) with
        a `delta_action_mask`.
        """
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape[-1] != self.action_dim:
            raise ObservationError(
                f"actions: expected last dim action_dim={self.action_dim}, "
                f"found shape {list(actions.shape)}"
            )
        actions = unnormalize(actions, self.norm_stats["actions"], use_quantiles=self.use_quantiles)
        if self.delta_action_mask is not None:
            if raw_state is None:
                raise ValueError("actions_out: delta actions need the raw state they are relative to")
            raw_state = np.asarray(raw_state, dtype=np.float64)
            if raw_state.shape[:-1] != actions.shape[:-2]:
                raise ObservationError(
                    f"raw_state: expected leading shape {list(actions.shape[:-2])}, found "
                    f"{list(raw_state.shape)}"
                )
            dims = len(self.delta_action_mask)
            shift = np.where(self.delta_action_mask, raw_state[..., :dims], 0.0)
            actions[..., :dims] += shift[..., None, :]
        return actions[..., : self.robot_action_dim]

    def actions_in(self, raw_actions) -> np.ndarray:
        """Training targets: raw action chunks [..., H, d] -> float32 [..., H, action_dim].

        Absolute targets only: openpi's delta actions are not built here, so transforms with a
        `delta_action_mask` raise rather than train targets that `actions_out` would then shift
        by the state. RAVEL's relative targets are `StreamingSampler(relative_dims=...)`'s.
        """
        if self.delta_action_mask is not None:
            raise ValueError(
                "actions_in: training targets with openpi delta actions (delta_action_mask) are "
                "not supported; build the transforms without delta_action_mask for absolute "
                "targets, or pass relative_dims to StreamingSampler for relative ones "
                "(paper appendix A)"
            )
        raw_actions = np.asarray(raw_actions)
        actions = normalize(
            raw_actions, self.norm_stats["actions"], use_quantiles=self.use_quantiles
        )
        return pad_to_dim(actions, self.action_dim).astype(np.float32)


def libero_inputs(raw: Mapping[str, Any]) -> dict[str, Any]:
    """openpi's LIBERO client dict -> the raw layout `PolicyTransforms.example` reads.

    `raw` = {"observation/image": agent view, "observation/wrist_image": wrist view (HWC or CHW,
    uint8 or float in [0, 1]), "observation/state": [8], "prompt": str}. As openpi's
    `LiberoInputs`: float frames become uint8 by `255 * x` truncated, CHW becomes HWC, the right
    wrist is zeros with mask False.
    """
    for key in ("observation/image", "observation/wrist_image", "observation/state", "prompt"):
        if key not in raw:
            raise ObservationError(f"LIBERO observation has no {key!r} (it has {sorted(raw)})")
    base, wrist = (_hwc_uint8(raw[k], k) for k in ("observation/image", "observation/wrist_image"))
    return {
        "image": {
            "base_0_rgb": base,
            "left_wrist_0_rgb": wrist,
            "right_wrist_0_rgb": np.zeros_like(base),
        },
        "image_mask": {"base_0_rgb": True, "left_wrist_0_rgb": True, "right_wrist_0_rgb": False},
        "state": np.asarray(raw["observation/state"]),
        "prompt": raw["prompt"],
    }


def _mask(key: str, mask) -> bool:
    if np.shape(mask) != () or np.asarray(mask).dtype != np.bool_:
        raise ObservationError(f"image_mask {key!r}: expected one bool, found {mask!r}")
    return bool(mask)


def _hwc_uint8(image, key: str) -> np.ndarray:
    image = to_uint8(image)
    if image.ndim != 3 or 3 not in (image.shape[0], image.shape[-1]):
        raise ObservationError(
            f"{key}: expected an [H, W, 3] or [3, H, W] image, found {list(image.shape)}"
        )
    return image if image.shape[-1] == 3 else np.transpose(image, (1, 2, 0))


def parse_delta_action_mask(spec: str) -> tuple[bool, ...]:
    """openpi's `make_bool_mask` notation: "6,-1,6,-1" is 6 True, 1 False, 6 True, 1 False (ALOHA;
    DROID joint position: "7,-1")."""
    mask: list[bool] = []
    for part in spec.split(","):
        try:
            count = int(part)
        except ValueError:
            raise ValueError(
                f"delta action mask {spec!r}: {part.strip()!r} is not a signed count"
            ) from None
        if count == 0:
            raise ValueError(f"delta action mask {spec!r}: counts must be non-zero")
        mask += [count > 0] * abs(count)
    return tuple(mask)
