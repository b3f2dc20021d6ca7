"""The train state: which parameters train, the frozen rest, optimizer state, EMA, step, rng.

Parameters are openpi's nested pure dict (`ravel_jax.models.pi0.model_params`), split by path
into two disjoint trees of the same nesting: `trained` (float32 master weights, the only leaves
with gradients, optimizer state and EMA) and `frozen` (stored in `frozen_dtype`, bf16 as openpi
stores frozen leaves; they never change). The stages are the paper's:

- "expert": the action expert (every `PaliGemma/llm` leaf with a `_1` name: the expert's
  attention, MLP and (adaRMS) norms), the action in/out projections, the flow-time MLPs
  (`time_mlp_*` for pi0.5; `action_time_mlp_*` and `state_proj` for pi0) and RAVEL's offset MLP.
  The VLM (SigLIP, the Gemma-2B expert 0, the embedder) and FOP stay frozen.
- "fop": only the Fast Observation Pathway (the `fop/` subtree); everything else frozen.

The "expert" stage has a LoRA option (`ravel_jax.training.lora`): low-rank factors on the
expert's attention and MLP weights train in place of the expert, whose every `_1` leaf (base
weights, norms, adaRMS) stays frozen, as openpi's freeze filter for `gemma_300m_lora` has it;
the heads, flow-time and offset MLPs still train. The factors are extra leaves of `trained`;
`ModelBinder` folds them into the weights the model sees.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import optax
from flax import nnx, traverse_util

from ravel_jax.config import Pi0Config
from ravel_jax.models.pi0 import Pi0, abstract_model
from ravel_jax.training.lora import LoraConfig, add_lora, fold_lora, is_lora_factor

Array = jax.Array
STAGES = ("expert", "fop")
# fold_in data of the LoRA init key: step s folds in s, and no run reaches step 2^32 - 1.
LORA_INIT_DATA = 2**32 - 1


def is_trained(path: str, stage: str, lora: bool = False) -> bool:
    """Whether the '/'-joined parameter path trains in `stage` ("expert" or "fop"); with `lora`
    (the "expert" stage only) the LoRA factors train in place of the expert's own leaves."""
    if stage not in STAGES:
        raise ValueError(f"unknown training stage {stage!r}; known: {list(STAGES)}")
    if lora and stage != "expert":
        raise ValueError(f"LoRA is an option of the 'expert' stage, not of {stage!r}")
    if stage == "fop":
        return path.startswith("fop/")
    if path.startswith("PaliGemma/llm/"):
        if lora:
            return is_lora_factor(path)
        return any(part.endswith("_1") for part in path.split("/"))
    return not path.startswith(("PaliGemma/", "fop/"))


def _flat(tree: Mapping) -> dict[str, Any]:
    return traverse_util.flatten_dict(dict(tree), sep="/")


def split_params(params: Mapping, stage: str, lora: bool = False) -> tuple[dict, dict]:
    """openpi's nested params (with LoRA factors where `lora`) -> (trained, frozen), two nested
    dicts with disjoint leaves.

    Raises ValueError when the stage trains nothing in this tree (e.g. "fop" without FOP).
    """
    flat = _flat(params)
    trained = {path: leaf for path, leaf in flat.items() if is_trained(path, stage, lora)}
    if not trained:
        raise ValueError(f"stage {stage!r} trains no parameter of this model")
    frozen = {path: leaf for path, leaf in flat.items() if path not in trained}
    return (
        traverse_util.unflatten_dict(trained, sep="/"),
        traverse_util.unflatten_dict(frozen, sep="/") if frozen else {},
    )


def merge_params(trained: Mapping, frozen: Mapping) -> dict:
    """The inverse of `split_params`: the full nested parameter tree."""
    flat = {**_flat(frozen), **_flat(trained)}
    return traverse_util.unflatten_dict(flat, sep="/")


class ModelBinder:
    """Builds `Pi0` views of parameter trees inside traced code without copying arrays.

    The graph and the shape-only state are made once per config; `bind(params)` fills a copy
    of that state with the given leaves (any dtype; the model casts at use). With `lora`, the
    params carry LoRA factors and `bind` folds them into the weights first (`fold_lora`).
    """

    def __init__(self, config: Pi0Config, lora: LoraConfig | None = None):
        self.config = config
        self.lora = lora
        self.graphdef, self._abstract = nnx.split(abstract_model(config))

    def bind(self, params: Mapping) -> Pi0:
        state = jax.tree.map(lambda leaf: leaf, self._abstract)
        nnx.replace_by_pure_dict(state, fold_lora(params, self.lora))
        return nnx.merge(self.graphdef, state)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrainState:
    """step: int32 []. trained / frozen: nested param dicts (see module docstring). opt_state: the
    optimizer's state over `trained` only. ema: EMA of `trained` (float32) or None. rng: uint32
    [2] raw PRNG key; step s draws from fold_in(rng, s)."""

    step: Array
    trained: dict
    frozen: dict
    opt_state: Any
    ema: dict | None
    rng: Array

    def params(self, use_ema: bool = True) -> dict:
        """The full parameter tree (with the EMA weights where kept and `use_ema`); LoRA factors,
        where trained, are leaves of their own (`fold_lora` merges them)."""
        trained = self.ema if (use_ema and self.ema is not None) else self.trained
        return merge_params(trained, self.frozen)


def init_train_state(
    params: Mapping,
    optimizer: optax.GradientTransformation,
    *,
    stage: str = "expert",
    ema: bool = False,
    seed: int = 0,
    frozen_dtype=jnp.bfloat16,
    lora: LoraConfig | None = None,
) -> TrainState:
    """A step-0 state from openpi-layout params: trained leaves float32, frozen in frozen_dtype.

    With `lora`, fresh LoRA factors (`add_lora`, drawn from fold_in(key(seed), LORA_INIT_DATA))
    train and the expert's own leaves are frozen.
    """
    if lora is not None:
        init = jax.random.fold_in(jax.random.key(seed, impl="threefry2x32"), LORA_INIT_DATA)
        params = add_lora(params, lora, init)
    trained, frozen = split_params(params, stage, lora is not None)
    trained = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), trained)
    frozen = jax.tree.map(lambda x: jnp.asarray(x, frozen_dtype), frozen)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        trained=trained,
        frozen=frozen,
        opt_state=optimizer.init(trained),
        ema=jax.tree.map(jnp.copy, trained) if ema else None,
        rng=jax.random.key_data(jax.random.key(seed, impl="threefry2x32")),
    )
