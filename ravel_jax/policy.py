"""The public inference API: load an openpi checkpoint, feed raw observations, get robot actions.

    import ravel_jax
    policy = ravel_jax.load_policy("checkpoints/pi05_droid", tokenizer="paligemma_tokenizer.model",
                                   action_horizon=15)
    result = policy.infer({"image": {"base_0_rgb": frame, ...}, "state": state, "prompt": "..."})
    result["actions"]   # [H, robot_action_dim], unnormalised, float64 (as openpi returns them)

`Policy.infer` mirrors openpi's `Policy.infer`: the input transforms (resize with pad, normalise,
tokenise, pad), full-chunk denoising (`num_steps` Euler steps), the output transforms, plus
`policy_timing`. The jitted sampler runs on (params, observation, rng) as a pure function.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import os
import pathlib
import time
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ravel_jax.checkpoints.openpi import read_checkpoint
from ravel_jax.checkpoints.training_record import (
    read_training_record,
    reconcile,
    training_record_path,
)
from ravel_jax.errors import CheckpointError, ObservationError
from ravel_jax.models.pi0 import Pi0, model_from_params
from ravel_jax.ready import spin_until_ready
from ravel_jax.rolling import relative_mask, to_absolute
from ravel_jax.transforms import PolicyTransforms

BUNDLED_CHECKPOINT = "pi05_fixture"


def bundled_checkpoint() -> pathlib.Path:
    """The bundled fixture-size pi0.5 checkpoint (random weights, openpi's layout).

    It is shared/fixtures/openpi_pi05_dummy/checkpoint with its stand-in tokenizer; its config is
    `ravel_jax.config.fixture_config()` (action_horizon 10, max_token_len 48).
    """
    return pathlib.Path(str(importlib.resources.files("ravel_jax") / "assets" / BUNDLED_CHECKPOINT))


@dataclasses.dataclass
class Policy:
    """A loaded model with its transforms; `infer` takes one raw observation dict or a list.

    relative_dims: per action dim, True where the model predicts actions relative to the
    normalised state (paper appendix A); `infer` adds the state back, so its actions are
    absolute either way. actions_per_slot: h of the rolling objective the model was trained
    with, where known (`ravel.json`); None for an openpi checkpoint.
    """

    model: Pi0
    transforms: PolicyTransforms
    num_steps: int = 10
    seed: int = 0
    metadata: dict = dataclasses.field(default_factory=dict)
    relative_dims: tuple[bool, ...] | None = None
    actions_per_slot: int | None = None

    def __post_init__(self):
        graphdef, self._params = nnx.split(self.model)
        config = self.model.config
        num_steps = self.num_steps
        relative_dims = self.relative_dims
        relative_mask(relative_dims, config.action_dim)  # raises if longer than the action

        @jax.jit
        def sample(params, obs, rng, noise):
            model = nnx.merge(graphdef, params)
            actions = model.sample_actions(rng, obs, num_steps=num_steps, noise=noise)
            state = jax.lax.convert_element_type(obs.state, jnp.float32)
            return to_absolute(relative_dims, actions, state)

        self._sample = sample
        self._rng = jax.random.key(self.seed)
        self._noise_shape = (config.action_horizon, config.action_dim)

    def infer(
        self, raw: Mapping[str, Any] | Sequence[Mapping[str, Any]], *, noise=None
    ) -> dict[str, Any]:
        """Raw observation(s) -> {"actions": [H, d] (or [B, H, d] for a list), "policy_timing"}.

        `noise` ([H, A] or [B, H, A]) fixes the initial noise, for reproducible tests.
        """
        start = time.perf_counter()
        obs = self.transforms.observation(raw)
        batch = obs.batch_size
        self._rng, rng = jax.random.split(self._rng)
        if noise is None:
            noise = jax.random.normal(rng, (batch, *self._noise_shape))
        else:
            noise = jnp.asarray(noise, jnp.float32)
            noise = noise[None] if noise.ndim == 2 else noise
            if noise.shape != (batch, *self._noise_shape):
                raise ObservationError(
                    f"noise: expected {(batch, *self._noise_shape)}, found {tuple(noise.shape)}"
                )
        # Polled, not slept on: 0.96x-0.97x the wall of prefill + 10 steps on an H100 (ravel_jax.ready).
        actions = np.asarray(spin_until_ready(self._sample(self._params, obs, rng, noise)))
        raw_state = None
        if self.transforms.delta_action_mask is not None:
            examples = [raw] if isinstance(raw, Mapping) else raw
            raw_state = np.stack([np.asarray(example["state"], np.float64) for example in examples])
        robot_actions = self.transforms.actions_out(actions, raw_state)
        if isinstance(raw, Mapping):
            robot_actions = robot_actions[0]
        infer_ms = (time.perf_counter() - start) * 1e3
        return {"actions": robot_actions, "policy_timing": {"infer_ms": infer_ms}}


def parse_camera_list(spec: str) -> tuple[str, ...]:
    """'a,b' -> ('a', 'b'): a command line's comma-separated camera names, empty names dropped."""
    return tuple(filter(None, spec.split(",")))


def present_cameras(image_keys: Sequence[str], absent: Sequence[str]) -> tuple[str, ...]:
    """`image_keys` without the `absent` cameras; each absent one must be among them, once, and
    at least one camera must be left."""
    unknown = [key for key in absent if key not in image_keys]
    if unknown:
        raise ValueError(f"absent_cameras {unknown} are not among the checkpoint's cameras {list(image_keys)}")
    if len(set(absent)) != len(absent):
        raise ValueError(f"absent_cameras names a camera twice: {list(absent)}")
    present = tuple(key for key in image_keys if key not in absent)
    if not present:
        raise ValueError(f"absent_cameras leaves none of the checkpoint's cameras {list(image_keys)}")
    return present


def load_policy(
    checkpoint_dir: str | os.PathLike | None = None,
    *,
    tokenizer: str | os.PathLike | None = None,
    asset_id: str | None = None,
    dtype: str = "bfloat16",
    action_horizon: int | None = None,
    max_token_len: int | None = None,
    discrete_state_input: bool | None = None,
    robot_action_dim: int | None = None,
    delta_action_mask: Sequence[bool] | None = None,
    absent_cameras: Sequence[str] = (),
    num_steps: int = 10,
    seed: int = 0,
) -> Policy:
    """Loads an openpi checkpoint directory (`params/` + `assets/<asset_id>/norm_stats.json`).

    Args:
      checkpoint_dir: the checkpoint; None loads the bundled fixture-size checkpoint.
      tokenizer: path of the SentencePiece model (PaliGemma's for real checkpoints).
      asset_id: which norm stats under `assets/` to use; may be omitted when there is one.
      dtype: "bfloat16" casts every parameter and runs activations in bf16, as openpi serves;
        "float32" keeps float32 throughout.
      action_horizon, max_token_len: not stored in the weights; openpi's defaults otherwise
        (50; 200 for pi0.5, 48 for pi0). pi05_libero: 10 and 200; pi05_droid: 15 and 200.
      discrete_state_input: state in the prompt (default: True for pi0.5; False for pi05_libero).
      delta_action_mask: for checkpoints whose openpi training config made some action dims
        relative to the state (`DeltaActions`: ALOHA's `make_bool_mask(6, -1, 6, -1)`, the old
        pi0 LIBERO configs' (6, -1)), the mask; `infer` then adds the raw state back on those
        dims, as openpi's `AbsoluteActions`. Not in the checkpoint: openpi keeps it in the config.
      absent_cameras: cameras of the checkpoint that this robot never has (pi05_droid's
        right_wrist_0_rgb, always sent masked). The model leaves them out of its prefix: openpi
        encodes a masked camera and then masks its tokens out of every attention and position,
        so its actions are the same (to float rounding), for a third less SigLIP work and 256
        fewer prefix tokens a camera. An observation that sends such a camera unmasked is an
        ObservationError.

    A checkpoint exported by RAVEL's training carries these three in `ravel.json`, with its
    relative-action dims and slot size (`ravel_jax.checkpoints.training_record`); they are then
    the defaults, and an argument that contradicts them is an error, since the model would be
    served unlike it was trained.
    """
    if checkpoint_dir is None:
        checkpoint_dir = bundled_checkpoint()
        tokenizer = tokenizer or checkpoint_dir / "tokenizer.model"
        action_horizon = action_horizon or 10
        max_token_len = max_token_len or 48
    if tokenizer is None:
        raise ValueError("tokenizer: give the path of the checkpoint's SentencePiece model")
    record = read_training_record(checkpoint_dir)
    if record is not None:
        recorded = reconcile(
            record,
            training_record_path(checkpoint_dir),
            action_horizon=action_horizon,
            max_token_len=max_token_len,
            discrete_state_input=discrete_state_input,
        )
        action_horizon = recorded["action_horizon"]
        max_token_len = recorded["max_token_len"]
        discrete_state_input = recorded["discrete_state_input"]
    overrides = {}
    if action_horizon is not None:
        overrides["action_horizon"] = action_horizon
    if max_token_len is not None:
        overrides["max_token_len"] = max_token_len
    param_dtype = jnp.bfloat16 if dtype == "bfloat16" else jnp.float32
    config, params, norm_stats = read_checkpoint(checkpoint_dir, param_dtype, **overrides)
    config = config.replace(dtype=dtype, image_keys=present_cameras(config.image_keys, absent_cameras))
    if asset_id is None:
        if len(norm_stats) != 1:
            raise CheckpointError(
                f"{checkpoint_dir}: pass asset_id, one of {sorted(norm_stats)}"
                if norm_stats
                else f"{checkpoint_dir}: no assets/<asset_id>/norm_stats.json"
            )
        (asset_id,) = norm_stats
    if asset_id not in norm_stats:
        raise CheckpointError(f"{checkpoint_dir}: no asset {asset_id!r}; found {sorted(norm_stats)}")
    transforms = PolicyTransforms.from_config(
        config,
        norm_stats[asset_id],
        tokenizer,
        discrete_state_input=discrete_state_input,
        robot_action_dim=robot_action_dim,
        delta_action_mask=delta_action_mask,
        absent_cameras=absent_cameras,
    )
    model = model_from_params(config, params)
    if record is not None and len(record.relative_dims or ()) > config.action_dim:
        raise CheckpointError(
            f"{training_record_path(checkpoint_dir)}: relative_dims has "
            f"{len(record.relative_dims)} entries but the model's action_dim is {config.action_dim}"
        )
    return Policy(
        model,
        transforms,
        num_steps=num_steps,
        seed=seed,
        metadata={"asset_id": asset_id},
        relative_dims=None if record is None else record.relative_dims,
        actions_per_slot=None if record is None else record.actions_per_slot,
    )
