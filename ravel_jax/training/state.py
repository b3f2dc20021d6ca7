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

Array = jax.Array
STAGES = ("expert", "fop")


def is_trained(path: str, stage: str) -> bool:
    """Whether the '/'-joined parameter path trains in `stage` ("expert" or "fop")."""
    if stage not in STAGES:
        raise ValueError(f"unknown training stage {stage!r}; known: {list(STAGES)}")
    if stage == "fop":
        return path.startswith("fop/")
    if path.startswith("PaliGemma/llm/"):
        return any(part.endswith("_1") for part in path.split("/"))
    return not path.startswith(("PaliGemma/", "fop/"))


def _flat(tree: Mapping) -> dict[str, Any]:
    return traverse_util.flatten_dict(dict(tree), sep="/")


def split_params(params: Mapping, stage: str) -> tuple[dict, dict]:
    """openpi's nested params -> (trained, frozen), two nested dicts with disjoint leaves.

    Raises ValueError when the stage trains nothing in this tree (e.g. "fop" without FOP).
    """
    flat = _flat(params)
    trained = {path: leaf for path, leaf in flat.items() if is_trained(path, stage)}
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
    of that state with the given leaves (any dtype; the model casts at use).
    """

    def __init__(self, config: Pi0Config):
        self.config = config
        self.graphdef, self._abstract = nnx.split(abstract_model(config))

    def bind(self, params: Mapping) -> Pi0:
        state = jax.tree.map(lambda leaf: leaf, self._abstract)
        nnx.replace_by_pure_dict(state, params)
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
        """The full parameter tree (with the EMA weights where kept and `use_ema`)."""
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
) -> TrainState:
    """A step-0 state from openpi-layout params: trained leaves float32, frozen in frozen_dtype."""
    trained, frozen = split_params(params, stage)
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
