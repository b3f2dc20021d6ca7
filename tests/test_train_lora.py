"""LoRA on the action expert (ravel_jax/training/lora.py and its use in state.py, step.py and the
export): the identity at init, what trains, and folding into plain weights."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from ravel_jax.checkpoints.openpi import read_params
from ravel_jax.config import fixture_config
from ravel_jax.observation import Observation
from ravel_jax.policy import bundled_checkpoint
from ravel_jax.training.checkpoint import export_inference, initial_params
from ravel_jax.training.config import TrainConfig
from ravel_jax.training.lora import LAYERS, TARGETS, LoraConfig, fold_lora
from ravel_jax.training.objective import ObjectiveConfig, StreamingBatch
from ravel_jax.training.optimizer import OptimizerConfig, lr_schedule, make_optimizer
from ravel_jax.training.state import ModelBinder, init_train_state
from ravel_jax.training.step import make_train_step

CONFIG = fixture_config(offset_conditioning=True, dtype="float32", image_keys=("base_0_rgb",))
OPT = OptimizerConfig(peak_lr=1e-3, warmup_steps=2, decay_steps=50, decay_lr=1e-4)
LORA = LoraConfig(attn_rank=4, ffn_rank=3, attn_alpha=8.0, ffn_alpha=3.0)
HEADS = {"action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out", "offset_mlp_in", "offset_mlp_out"}


def _flat(tree):
    return traverse_util.flatten_dict(tree, sep="/")


@pytest.fixture(scope="module")
def params():
    return initial_params(CONFIG, bundled_checkpoint())


def _init(params, lora):
    """A jitted step-0 state (frozen leaves float32, EMA on); jitted, since eager random draws
    compile one kernel per shape."""
    init = functools.partial(
        init_train_state, optimizer=make_optimizer(OPT), ema=True, frozen_dtype=jnp.float32, lora=lora
    )
    return jax.jit(init)(params)


@functools.cache
def _step(lora):
    return jax.jit(
        make_train_step(ModelBinder(CONFIG, lora), ObjectiveConfig(5, 2), make_optimizer(OPT), lr_schedule(OPT), 0.9)
    )


@pytest.fixture(scope="module")
def trained(params, batch):
    """(state at init, state after 3 LoRA steps)."""
    state = _init(params, LORA)
    before = jax.tree.map(np.asarray, state)
    for _ in range(3):
        state, metrics = _step(LORA)(state, batch)
    assert np.isfinite(float(metrics["loss"]))
    return before, state


@pytest.fixture(scope="module")
def batch():
    keys = jax.random.split(jax.random.key(3), 4)
    obs = Observation.zeros(CONFIG, 2)
    images = {k: jax.random.uniform(keys[0], v.shape, minval=-1, maxval=1) for k, v in obs.images.items()}
    obs = dataclasses.replace(obs, images=images, state=jax.random.normal(keys[1], (2, 32)))
    return StreamingBatch(
        obs=obs,
        actions=jax.random.normal(keys[2], (2, 2, 10, 32)),
        action_mask=jnp.ones((2, 2, 10), bool),
        offsets=jnp.asarray([[0, 3], [1, 4]], jnp.int32),
    )


def test_factors_have_openpis_names_and_shapes(trained):
    before, _ = trained
    flat = {**_flat(before.frozen), **_flat(before.trained)}
    q, gating, linear = (flat[LAYERS + t].shape for t in ("attn/q_einsum_1/w", "mlp_1/gating_einsum", "mlp_1/linear"))
    assert flat[LAYERS + "attn/q_einsum_1/lora_a"].shape == (*q[:-1], 4)
    assert flat[LAYERS + "attn/q_einsum_1/lora_b"].shape == (*q[:-2], 4, q[-1])
    assert flat[LAYERS + "mlp_1/gating_einsum_lora_a"].shape == (*gating[:-1], 3)
    assert flat[LAYERS + "mlp_1/linear_lora_b"].shape == (linear[0], 3, linear[-1])
    assert len([p for p in flat if "lora" in p]) == 2 * len(TARGETS)
    assert all(not np.any(flat[p]) for p in flat if p.endswith("lora_b"))
    assert all(np.std(flat[p]) > 0.005 for p in flat if p.endswith("lora_a"))


def test_lora_at_init_gives_bitwise_the_same_loss(params, batch):
    plain, adapted = _init(params, None), _init(params, LORA)
    _, plain_metrics = _step(None)(plain, batch)
    _, lora_metrics = _step(LORA)(adapted, batch)
    assert np.asarray(lora_metrics["loss"]) == np.asarray(plain_metrics["loss"])
    # The export of the untrained adapters is the base model, bit for bit.
    folded = _flat(fold_lora(adapted.params(), LORA))
    base = _flat(plain.params())
    assert folded.keys() == base.keys()
    for path in base:
        np.testing.assert_array_equal(np.asarray(folded[path]), np.asarray(base[path]), err_msg=path)


def test_only_factors_and_heads_train_and_the_expert_stays(trained):
    before, state = trained
    trained = set(_flat(before.trained))
    llm = {p for p in trained if p.startswith("PaliGemma/")}
    assert llm == {f"{LAYERS}{prefix}_{ab}" for prefix, _ in TARGETS.values() for ab in "ab"}
    assert {p.split("/")[0] for p in trained - llm} == HEADS
    frozen = _flat(before.frozen)
    assert all(LAYERS + target in frozen for target in TARGETS)
    assert "PaliGemma/llm/final_norm_1/Dense_0/kernel" in frozen  # the expert's adaRMS too
    # Optimizer state mirrors the trained leaves only: Adam's mu and nu plus scalar counters.
    for path, leaf in jax.tree_util.tree_leaves_with_path(before.opt_state):
        keys = [k.key for k in path if isinstance(k, jax.tree_util.DictKey)]
        assert "/".join(keys) in trained if keys else leaf.ndim == 0
    for path, leaf in _flat(state.frozen).items():
        np.testing.assert_array_equal(np.asarray(leaf), _flat(before.frozen)[path], err_msg=path)
    old, new = _flat(before.trained), _flat(state.trained)
    assert [p for p in old if np.array_equal(old[p], np.asarray(new[p]))] == []


def test_folded_weights_compute_the_unfolded_adapter(trained):
    """x (W + alpha/r a b) equals openpi's activation form x W + alpha/r (x a) b, per target."""
    before, _ = trained
    flat = {**_flat(before.frozen), **_flat(before.trained)}
    rng = np.random.default_rng(2)
    for target, (prefix, group) in TARGETS.items():
        b_path = f"{LAYERS}{prefix}_b"
        flat[b_path] = 0.05 * rng.standard_normal(flat[b_path].shape, np.float32)
    folded = _flat(fold_lora(traverse_util.unflatten_dict(flat, sep="/"), LORA))
    assert not any("lora" in p for p in folded)
    for target, (prefix, group) in TARGETS.items():
        w, a, b = flat[LAYERS + target], flat[f"{LAYERS}{prefix}_a"], flat[f"{LAYERS}{prefix}_b"]
        x = rng.standard_normal((*w.shape[:-2], 5, w.shape[-2]), np.float32)
        unfolded = x @ w + LORA.scale(group) * ((x @ a) @ b)
        assert np.abs(np.asarray(x @ (a @ b))).max() > 1e-3  # the adapter is not negligible
        np.testing.assert_allclose(np.asarray(x @ folded[LAYERS + target]), np.asarray(unfolded), atol=2e-5, err_msg=target)


def test_export_folds_the_adapters_into_plain_weights(params, batch, trained, tmp_path):
    _, state = trained
    with pytest.raises(ValueError, match="no LoraConfig"):
        export_inference(tmp_path / "bad", state, {}, "x")
    export_inference(tmp_path / "export", state, {}, "x", use_ema=False, lora=LORA)
    exported = read_params(tmp_path / "export" / "params", jnp.float32, progress=False)
    assert _flat(exported).keys() == _flat(params).keys()
    q = LAYERS + "attn/q_einsum_1/w"
    assert not np.allclose(_flat(exported)[q], _flat(params)[q])
    # The plain model over the export computes what the adapted model trained on.
    obs, x, t, delta = batch.obs, batch.actions[:, 0], jnp.full((2, 10), 0.5), jnp.ones((2,))

    @functools.partial(jax.jit, static_argnums=0)
    def velocity(binder, params):
        model = binder.bind(params)
        return model.velocity(model.prefill(obs), obs.state, x, t, delta)

    np.testing.assert_allclose(
        np.asarray(velocity(ModelBinder(CONFIG), exported)),
        np.asarray(velocity(ModelBinder(CONFIG, LORA), state.params(use_ema=False))),
        atol=1e-5,
    )


def test_lora_is_an_option_of_the_expert_stage():
    with pytest.raises(ValueError, match="option of the 'expert' stage"):
        TrainConfig(
            name="x", model=CONFIG, objective=ObjectiveConfig(5, 2), optimizer=OPT,
            num_steps=1, batch_size=1, stage="fop", lora=LORA,
        )
