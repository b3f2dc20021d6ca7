"""Runs inside the LeRobot venv (lerobot 0.6.1, torch): loads our converted pi0.5 strictly into
LeRobot's PI05Policy built at the openpi fixture's sizes, and samples actions with the fixture's
noise. Standalone on purpose: this venv has no JAX and no ravel_jax.

    python lerobot_crosscheck_worker.py LEROBOT_DIR OPENPI_DIR REFERENCE_NPZ OUT_NPZ

LEROBOT_DIR: our `to-pytorch --lerobot` output (names under `model.`), loaded into PI05Policy
with `load_state_dict(strict=True)` and, like a user would, with `PI05Policy.from_pretrained`.
OPENPI_DIR: our plain `to-pytorch` output, loaded into the bare `PI05Pytorch` strictly.
OUT_NPZ gets `actions_policy`, `actions_pretrained` and `actions_openpi_layout` [B, H, 32] float32
(10 Euler steps from `sample_noise`).

LeRobot only knows the gemma_2b / gemma_300m variants and a So400m SigLIP, so the model is shrunk
to the fixture's sizes (lerobot-pytorch.md section 4): `get_gemma_config` returns openpi's
`dummy` Gemma for both experts, and the PaliGemma / expert classes edit their HF configs (SigLIP
width 48, depth 2, mlp 96, 3 heads; projection 64; vocabulary 1024) before they are built.
"""

import sys

import numpy as np
import torch
from safetensors.torch import load_file

from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Policy

VOCAB = 1024
DUMMY = modeling_pi05.GemmaConfig(width=64, depth=4, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16)
IMAGE_KEYS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")


class FixturePaliGemma(modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma):
    def __init__(self, config):
        vision = config.vision_config
        vision.hidden_size, vision.intermediate_size = 48, 96
        vision.num_hidden_layers, vision.num_attention_heads = 2, 3
        vision.projection_dim = config.projection_dim = config.text_config.hidden_size
        config.text_config.vocab_size = VOCAB
        config._vocab_size = VOCAB
        super().__init__(config)


class FixtureExpert(modeling_pi05.PiGemmaForCausalLM):
    def __init__(self, config, **kwargs):
        config.vocab_size = VOCAB
        super().__init__(config, **kwargs)


def fixture_config() -> PI05Config:
    return PI05Config(dtype="float32", chunk_size=10, n_action_steps=10, max_action_dim=32, max_state_dim=32, device="cpu")


def sample(model, ref) -> np.ndarray:
    images = [torch.from_numpy(ref[f"image_{k}"]).permute(0, 3, 1, 2).contiguous() for k in IMAGE_KEYS]
    masks = [torch.from_numpy(ref[f"image_mask_{k}"]) for k in IMAGE_KEYS]
    tokens = torch.from_numpy(ref["tokenized_prompt"]).long()
    token_mask = torch.from_numpy(ref["tokenized_prompt_mask"])
    noise = torch.from_numpy(ref["sample_noise"])
    with torch.no_grad():
        actions = model.sample_actions(images, masks, tokens, token_mask, noise=noise, num_steps=10)
    return actions.float().numpy()


def main(lerobot_dir: str, openpi_dir: str, reference: str, out: str) -> None:
    modeling_pi05.get_gemma_config = lambda variant: DUMMY
    modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma = FixturePaliGemma
    modeling_pi05.PiGemmaForCausalLM = FixtureExpert
    torch.manual_seed(0)
    ref = dict(np.load(reference))

    policy = PI05Policy(fixture_config())
    policy.load_state_dict(load_file(f"{lerobot_dir}/model.safetensors"), strict=True)
    policy.eval()

    bare = PI05Policy(fixture_config()).model
    bare.load_state_dict(load_file(f"{openpi_dir}/model.safetensors"), strict=True)
    bare.eval()

    pretrained = PI05Policy.from_pretrained(lerobot_dir, config=fixture_config(), local_files_only=True, strict=True)
    pretrained.eval()

    np.savez(
        out,
        actions_policy=sample(policy.model, ref),
        actions_openpi_layout=sample(bare, ref),
        actions_pretrained=sample(pretrained.model, ref),
    )


if __name__ == "__main__":
    main(*sys.argv[1:])
