"""Trainable / frozen split, optimizer state and the train step (ravel_jax/training/state.py,
optimizer.py, step.py) on a tiny pi0.5."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from ravel_jax.config import fixture_config
from ravel_jax.policy import bundled_checkpoint
from ravel_jax.observation import Observation
from ravel_jax.training.checkpoint import initial_params
from ravel_jax.training.objective import ObjectiveConfig, StreamingBatch
from ravel_jax.training.optimizer import OptimizerConfig, lr_schedule, make_optimizer
from ravel_jax.training.state import ModelBinder, init_train_state, is_trained, split_params
from ravel_jax.training.step import make_train_step

CONFIG = fixture_config(offset_conditioning=True, dtype="float32", image_keys=("base_0_rgb",))
OPT = OptimizerConfig(peak_lr=1e-3, warmup_steps=2, decay_steps=50, decay_lr=1e-4)


def _paths(tree) -> set[str]:
    return set(traverse_util.flatten_dict(tree, sep="/"))


@pytest.fixture(scope="module")
def params():
    return initial_params(CONFIG, bundled_checkpoint())


def test_expert_stage_trains_the_expert_and_heads_only(params):
    trained, frozen = split_params(params, "expert")
    trained, frozen = _paths(trained), _paths(frozen)
    assert trained.isdisjoint(frozen) and trained | frozen == _paths(params)
    # openpi-spec 7.5: the whole VLM frozen leaves the 11 `_1` leaves and the heads trained;
    # pi0.5 heads: action in/out, time MLP in/out (8 leaves), plus RAVEL's offset MLP (4).
    assert len([p for p in trained if p.startswith("PaliGemma/")]) == 11
    assert all("_1" in p for p in trained if p.startswith("PaliGemma/"))
    assert not any(p.startswith("PaliGemma/img/") for p in trained)
    assert {p.split("/")[0] for p in trained if not p.startswith("PaliGemma/")} == {
        "action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out", "offset_mlp_in", "offset_mlp_out"
    }
    assert len(trained) == 11 + 8 + 4
    assert len(frozen) == 32


def test_fop_stage_trains_only_fop():
    assert is_trained("fop/adapters/gate", "fop")
    assert not is_trained("fop/adapters/gate", "expert")
    assert not is_trained("action_in_proj/kernel", "fop")
    assert not is_trained("PaliGemma/llm/layers/mlp_1/linear", "fop")
    with pytest.raises(ValueError, match="trains no parameter"):
        split_params({"action_in_proj": {"kernel": np.zeros((2, 2))}}, "fop")
    with pytest.raises(ValueError, match="unknown training stage"):
        is_trained("x", "lora")


def test_schedule_is_openpis():
    schedule = lr_schedule(OPT)
    np.testing.assert_allclose(float(schedule(0)), 1e-3 / 3, rtol=1e-6)
    np.testing.assert_allclose(float(schedule(2)), 1e-3, rtol=1e-6)
    np.testing.assert_allclose(float(schedule(50)), 1e-4, rtol=1e-5)
    assert 1e-4 < float(schedule(26)) < 1e-3


def _batch():
    keys = jax.random.split(jax.random.key(3), 3)
    obs = Observation.zeros(CONFIG, 2)
    obs = dataclasses.replace(obs, state=jax.random.normal(keys[1], (2, 32)))
    return StreamingBatch(
        obs=obs,
        actions=jax.random.normal(keys[2], (2, 2, 10, 32)),
        action_mask=jnp.ones((2, 2, 10), bool),
        offsets=jnp.asarray([[0, 3], [1, 4]], jnp.int32),
    )


def test_frozen_parts_get_no_update_and_no_optimizer_state(params):
    optimizer = make_optimizer(OPT)
    state = init_train_state(params, optimizer, ema=True)
    trained_paths = _paths(state.trained)
    # Every optimizer-state array is a scalar counter or mirrors a trained leaf, by path.
    for path, leaf in jax.tree_util.tree_leaves_with_path(state.opt_state):
        keys = [k.key for k in path if isinstance(k, jax.tree_util.DictKey)]
        if keys:
            assert "/".join(keys) in trained_paths
        else:
            assert leaf.ndim == 0
    opt_leaves = jax.tree.leaves(state.opt_state)
    n_trained = len(jax.tree.leaves(state.trained))
    assert len([x for x in opt_leaves if x.ndim > 0]) == 2 * n_trained  # Adam's mu and nu
    opt_bytes = sum(x.size for x in opt_leaves)
    trained_size = sum(x.size for x in jax.tree.leaves(state.trained))
    assert opt_bytes - 2 * trained_size < 8  # only the step counters beyond mu and nu
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(state.frozen))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(state.trained))

    step = jax.jit(make_train_step(ModelBinder(CONFIG), ObjectiveConfig(5, 2), optimizer, lr_schedule(OPT), 0.9))
    before = jax.tree.map(np.asarray, state)
    batch = _batch()
    # From a fresh pi0.5 init gradients reach the expert in stages (adaRMS and offset_mlp_out
    # start at zero), so after 3 steps every trained leaf has moved.
    for _ in range(3):
        state, metrics = step(state, batch)
    assert int(state.step) == 3 and np.isfinite(float(metrics["loss"]))
    for a, b in zip(jax.tree.leaves(before.frozen), jax.tree.leaves(state.frozen)):
        np.testing.assert_array_equal(a, np.asarray(b))
    old = traverse_util.flatten_dict(before.trained, sep="/")
    new = traverse_util.flatten_dict(state.trained, sep="/")
    moved = [path for path in old if np.abs(np.asarray(new[path]) - old[path]).max() > 0]
    assert len(moved) == n_trained  # every trained leaf moved
    # EMA (decay 0.9) trails the raw weights.
    head = "action_out_proj"
    assert not np.allclose(np.asarray(state.ema[head]["kernel"]), np.asarray(state.trained[head]["kernel"]))
