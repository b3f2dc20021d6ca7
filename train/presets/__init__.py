"""Presets of `ravel-train`: one small module per use, each defining `preset() -> Preset`."""

from __future__ import annotations

import dataclasses
import importlib
import pkgutil
from collections.abc import Callable, Mapping, Sequence

from ravel_jax.training.config import TrainConfig
from ravel_jax.training.data import Episode


@dataclasses.dataclass(frozen=True)
class Preset:
    """A run: its TrainConfig, where its episodes come from, the tokenizer, the asset id its
    norm stats are exported under, whether pi0.5's prompt carries the discretised state, the
    openpi checkpoint it starts from (None: a fresh init unless `--init` names one), and how a
    LeRobot dataset's cameras map to the model's (for `--data`)."""

    config: TrainConfig
    episodes: Callable[[], Sequence[Episode]]
    tokenizer: str
    asset_id: str
    discrete_state_input: bool
    base_checkpoint: str | None = None
    data_cameras: Mapping[str, str] = dataclasses.field(
        default_factory=lambda: {"scene": "base_0_rgb", "wrist": "left_wrist_0_rgb"}
    )


def names() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))


def load(name: str) -> Preset:
    if name not in names():
        raise ValueError(f"unknown preset {name!r}; known: {names()}")
    return importlib.import_module(f"{__name__}.{name}").preset()
