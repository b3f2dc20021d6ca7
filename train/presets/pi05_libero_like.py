"""pi0.5 at full size as the paper fine-tunes it on LIBERO (table tab:sync-training-config):
K = 10 slots of h = 1, batch 128, 5K steps, VLM frozen; openpi's pi05_libero optimizer and EMA,
and openpi's training image augmentations.

Start it from openpi's checkpoint with `--init <pi05_libero checkpoint>`, PaliGemma's tokenizer
with `--tokenizer`, and train on a LeRobot v3.0 dataset with `--data` (cameras "scene" and
"wrist", as `ravel-demos` writes them). Without `--data` it runs on generated reaching demos.
"""

from ravel_jax.config import Pi0Config
from ravel_jax.training.config import TrainConfig
from ravel_jax.training.demos import reaching_episodes
from ravel_jax.training.objective import ObjectiveConfig
from ravel_jax.training.optimizer import OptimizerConfig
from train.presets import Preset


def preset() -> Preset:
    model = Pi0Config(pi05=True, action_horizon=10, max_token_len=200, offset_conditioning=True)
    config = TrainConfig(
        name="pi05_libero_like",
        model=model,
        objective=ObjectiveConfig(num_slots=10, actions_per_slot=1),
        optimizer=OptimizerConfig(peak_lr=5e-5, warmup_steps=500, decay_steps=5000, decay_lr=5e-6),
        num_steps=5000,
        batch_size=128,
        num_offsets=4,
        max_offset=9,
        ema_decay=0.999,
        save_every=1000,
        keep=2,
        log_every=20,
        augment=True,
    )
    return Preset(
        config=config,
        episodes=lambda: reaching_episodes(64, 200, image_size=224, seed=0),
        tokenizer="paligemma_tokenizer.model",
        asset_id="physical-intelligence/libero",
        discrete_state_input=False,
    )
