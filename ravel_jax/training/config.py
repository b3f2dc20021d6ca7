"""The settings of one training run (`TrainConfig`); presets live in `train/presets/`."""

from __future__ import annotations

import dataclasses

from ravel_jax.config import Pi0Config
from ravel_jax.training.lora import LoraConfig
from ravel_jax.training.objective import ObjectiveConfig
from ravel_jax.training.optimizer import OptimizerConfig
from ravel_jax.training.state import STAGES


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """model: the Pi0Config trained (its `dtype` is the compute dtype; trained leaves are f32
    master weights, frozen leaves `frozen_dtype`). batch_size: global examples per step, each
    serving `num_offsets` offsets p in [0, max_offset]. stage: "expert" or "fop"
    (`ravel_jax.training.state`). fsdp_devices: the size of the mesh's "fsdp" axis. Checkpoints
    every `save_every` steps, the newest `keep` kept; metrics every `log_every` steps.
    lora: train low-rank adapters in place of the action expert's weights
    (`ravel_jax.training.lora`; "expert" stage only), or None. augment: openpi's training image
    augmentations (`ravel_jax.training.augment`). relative_dims: per action dim, True where the
    targets are relative to the state at t_a (paper appendix A, `RollingConfig.relative_dims`'s
    convention; `StreamingSampler`), or None for absolute targets."""

    name: str
    model: Pi0Config
    objective: ObjectiveConfig
    optimizer: OptimizerConfig
    num_steps: int
    batch_size: int
    num_offsets: int = 4
    max_offset: int = 9
    seed: int = 0
    stage: str = "expert"
    ema_decay: float | None = None
    frozen_dtype: str = "bfloat16"
    fsdp_devices: int = 1
    save_every: int = 1000
    keep: int = 2
    log_every: int = 10
    prefetch: int = 2
    lora: LoraConfig | None = None
    augment: bool = False
    relative_dims: tuple[bool, ...] | None = None

    def __post_init__(self):
        if self.stage not in STAGES:
            raise ValueError(f"unknown stage {self.stage!r}; known: {list(STAGES)}")
        if self.lora is not None and self.stage != "expert":
            raise ValueError(f"LoRA is an option of the 'expert' stage, not of {self.stage!r}")
        if self.relative_dims is not None and len(self.relative_dims) > self.model.action_dim:
            raise ValueError(
                f"relative_dims has {len(self.relative_dims)} entries but the model's "
                f"action_dim is {self.model.action_dim}"
            )
        if self.objective.horizon != self.model.action_horizon:
            raise ValueError(
                f"objective K * h = {self.objective.horizon} differs from the model's "
                f"action_horizon = {self.model.action_horizon}"
            )
        if self.num_steps < 1 or self.batch_size < 1 or self.num_offsets < 1:
            raise ValueError("num_steps, batch_size and num_offsets must be >= 1")

    def replace(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, **changes)
