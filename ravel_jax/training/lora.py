"""Low-rank adapters (LoRA) on the action expert: an option of the "expert" training stage.

The targets are openpi's `gemma_300m_lora` ones (openpi-spec 1.2 and 3): the action expert's
attention (`q_einsum_1`, `kv_einsum_1`, `attn_vec_einsum_1`) and MLP (`mlp_1`'s `gating_einsum`
and `linear`), every layer of the stack. A target weight W [*batch, in, out] (its last two axes
are the matrix; the leading ones are the layer axis L and the head / k-v / gate axes) gets
factors a [*batch, in, r] and b [*batch, r, out], stored next to W under openpi's names and with
openpi's shapes:

    PaliGemma/llm/layers/attn/q_einsum_1/w         [L, N, D, H]  -> .../q_einsum_1/lora_a [L, N, D, r]
                                                                     .../q_einsum_1/lora_b [L, N, r, H]
    PaliGemma/llm/layers/mlp_1/gating_einsum       [L, 2, D, F]  -> .../mlp_1/gating_einsum_lora_a, _b
    PaliGemma/llm/layers/mlp_1/linear              [L, F, D]     -> .../mlp_1/linear_lora_a, _b

The adapted weight is W + (alpha / r) a @ b. Training keeps a and b as trained leaves and W
frozen; `fold_lora` merges them into W before the forward, so the model code and its stacked
layout stay as they are, and the export folds them for good (an exported checkpoint holds plain
weights). The folded W is float32 and the model casts it to the compute dtype at use, exactly as
it casts a fully trained weight.

Init: a ~ N(0, 0.01^2) (openpi's), b = 0, so at init the adapted model is the base one bit for
bit. Where openpi differs: it draws b from N(0, 0.01^2) too, so its adapted model starts slightly
off the base; it applies the adapter to activations, x W + (x a) b alpha / r, which is the folded
form up to float rounding; its `attn_vec_einsum` adapter contracts over the heads in both factors
(openpi-spec 3), ours is per head like q and kv; its MLP adapter omits alpha / r (the same at
alpha = rank, openpi's every config).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp
from flax import traverse_util


Array = jax.Array
LAYERS = "PaliGemma/llm/layers/"
INIT_STD = 0.01
# Target weight (under LAYERS) -> (prefix of its factors' names, "attn" or "ffn").
TARGETS = {
    "attn/q_einsum_1/w": ("attn/q_einsum_1/lora", "attn"),
    "attn/kv_einsum_1/w": ("attn/kv_einsum_1/lora", "attn"),
    "attn/attn_vec_einsum_1/w": ("attn/attn_vec_einsum_1/lora", "attn"),
    "mlp_1/gating_einsum": ("mlp_1/gating_einsum_lora", "ffn"),
    "mlp_1/linear": ("mlp_1/linear_lora", "ffn"),
}


@dataclasses.dataclass(frozen=True)
class LoraConfig:
    """Ranks r and alphas of the attention and MLP adapters; the update is scaled by alpha / r.
    The defaults are openpi's `gemma_300m_lora`: rank 32, alpha 32 for both."""

    attn_rank: int = 32
    ffn_rank: int = 32
    attn_alpha: float = 32.0
    ffn_alpha: float = 32.0

    def __post_init__(self):
        if self.attn_rank < 1 or self.ffn_rank < 1:
            raise ValueError(
                f"LoRA ranks must be >= 1, got attn {self.attn_rank}, ffn {self.ffn_rank}"
            )

    @classmethod
    def of_rank(cls, rank: int) -> "LoraConfig":
        """Rank `rank` and alpha = rank (scale 1) for attention and MLP alike."""
        return cls(rank, rank, float(rank), float(rank))

    def rank(self, group: str) -> int:
        return self.attn_rank if group == "attn" else self.ffn_rank

    def scale(self, group: str) -> float:
        alpha = self.attn_alpha if group == "attn" else self.ffn_alpha
        return alpha / self.rank(group)


def is_lora_factor(path: str) -> bool:
    """Whether the '/'-joined parameter path names a LoRA factor (`..lora_a`, `..lora_b`)."""
    return path.endswith(("lora_a", "lora_b"))


def _factor_paths(target: str) -> tuple[str, str]:
    prefix, _ = TARGETS[target]
    return f"{LAYERS}{prefix}_a", f"{LAYERS}{prefix}_b"


def add_lora(params: Mapping, config: LoraConfig, rng: Array) -> dict:
    """openpi's nested params plus fresh factors for every target: a ~ N(0, 0.01^2), b = 0,
    float32. Raises ValueError naming a missing target weight or a factor already present."""
    flat = traverse_util.flatten_dict(dict(params), sep="/")
    present = sorted(path for path in flat if is_lora_factor(path))
    if present:
        raise ValueError(f"params already hold LoRA factors: {present}")
    keys = jax.random.split(rng, len(TARGETS))
    for key, (target, (_, group)) in zip(keys, TARGETS.items()):
        path = LAYERS + target
        if path not in flat:
            raise ValueError(f"{path}: LoRA target missing from the params")
        shape, rank = flat[path].shape, config.rank(group)
        a_path, b_path = _factor_paths(target)
        flat[a_path] = INIT_STD * jax.random.normal(key, (*shape[:-1], rank), jnp.float32)
        flat[b_path] = jnp.zeros((*shape[:-2], rank, shape[-1]), jnp.float32)
    return traverse_util.unflatten_dict(flat, sep="/")


def fold_lora(params: Mapping, config: LoraConfig | None) -> dict:
    """The params with every target W replaced by W + (alpha / r) a @ b (float32) and the
    factors removed: openpi's plain layout, what the model binds and the export writes.

    With `config` None the params must hold no factor and come back unchanged. Raises ValueError
    naming a missing factor, one of the wrong rank, or factors without a config.
    """
    flat = traverse_util.flatten_dict(dict(params), sep="/")
    factors = sorted(path for path in flat if is_lora_factor(path))
    if config is None:
        if factors:
            raise ValueError(f"params hold LoRA factors {factors} but no LoraConfig was given")
        return dict(params)
    for target, (_, group) in TARGETS.items():
        a_path, b_path = _factor_paths(target)
        missing = [p for p in (a_path, b_path) if p not in flat]
        if missing:
            raise ValueError(f"LoRA factors missing from the params: {missing}")
        a, b = flat.pop(a_path), flat.pop(b_path)
        rank = config.rank(group)
        if a.shape[-1] != rank or b.shape[-2] != rank:
            raise ValueError(
                f"{a_path} {a.shape} and {b_path} {b.shape}: expected rank {rank} ({group})"
            )
        update = jnp.matmul(a, b, precision=jax.lax.Precision.HIGHEST)
        path = LAYERS + target
        flat[path] = flat[path].astype(jnp.float32) + config.scale(group) * update
    return traverse_util.unflatten_dict(flat, sep="/")

