"""The bundled fixture-size pi0.5 (one camera, plus a fresh offset MLP) on generated 2-D reaching
demos: a CPU smoke run, in CI."""

from ravel_jax.config import fixture_config
from ravel_jax.policy import bundled_checkpoint
from ravel_jax.training.config import TrainConfig
from ravel_jax.training.demos import reaching_episodes
from ravel_jax.training.objective import ObjectiveConfig
from ravel_jax.training.optimizer import OptimizerConfig
from train.presets import Preset


def preset() -> Preset:
    model = fixture_config(offset_conditioning=True, image_keys=("base_0_rgb",), dtype="float32")
    config = TrainConfig(
        name="tiny_cpu",
        model=model,
        objective=ObjectiveConfig(num_slots=5, actions_per_slot=2),
        optimizer=OptimizerConfig(peak_lr=3e-3, warmup_steps=5, decay_steps=200, decay_lr=3e-4),
        num_steps=60,
        batch_size=8,
        num_offsets=4,
        max_offset=4,
        save_every=20,
        keep=2,
        log_every=5,
    )
    return Preset(
        config=config,
        episodes=lambda: reaching_episodes(16, 40, image_size=model.vision.image_size, seed=0),
        tokenizer=str(bundled_checkpoint() / "tokenizer.model"),
        asset_id="reaching",
        discrete_state_input=False,
        base_checkpoint=str(bundled_checkpoint()),
    )
