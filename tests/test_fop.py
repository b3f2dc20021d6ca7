"""The Fast Observation Pathway: token shapes, identity at init, gate, gradients, ConvNeXt-B size."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ravel_jax.config import FopConfig, fixture_config
from ravel_jax.errors import ObservationError
from ravel_jax.models.fop import FastObservationPathway, FopObservation
from ravel_jax.models.gemma import KVCache
from ravel_jax.models.pi0 import PrefixContext, abstract_model, model_from_params

TINY_FOP = FopConfig(widths=(16, 32), depths=(1, 1), image_size=32, layers=(0, 2), num_heads=4)
BATCH, PREFIX = 2, 12
# ConvNeXt-B with its 1000-class head, as timm's `convnext_base` counts it (88.59M).
CONVNEXT_BASE_WITH_HEAD = 88_591_464


def _random_tree(tree, seed):
    """Every leaf of a shape tree as N(0, 0.2^2) float32 numbers."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda s: jnp.asarray(0.2 * rng.standard_normal(s.shape), jnp.float32), tree)


@pytest.fixture(scope="module")
def params():
    """Random base parameters (every leaf nonzero) plus the FOP subtree as FOP initialises it."""
    config = fixture_config(dtype="float32", fop=TINY_FOP)
    shapes = nnx.to_pure_dict(nnx.state(abstract_model(config), nnx.Param))
    base = _random_tree({k: v for k, v in shapes.items() if k != "fop"}, seed=0)
    # The RBG generator only because its sampling compiles ~3x faster on CPU than threefry's.
    rngs = nnx.Rngs(jax.random.key(1, impl="rbg"))
    fop = nnx.to_pure_dict(nnx.state(FastObservationPathway(config, rngs=rngs), nnx.Param))
    return {**base, "fop": fop}


def _inputs(config, seed, image_size=48):
    """A random prefix context, suffix inputs and FOP observation at the fixture's sizes."""
    rng = np.random.default_rng(seed)
    dtype = jnp.dtype(config.dtype)
    e = config.expert
    cache_shape = (e.depth, BATCH, PREFIX, e.num_kv_heads, e.head_dim)
    context = PrefixContext(
        KVCache.stack(*(jnp.asarray(rng.standard_normal(cache_shape), dtype) for _ in range(2))),
        jnp.asarray(np.arange(PREFIX)[None] < np.array([[PREFIX], [PREFIX - 3]])),
    )
    x_t = jnp.asarray(rng.standard_normal((BATCH, config.action_horizon, config.action_dim)), jnp.float32)
    time = jnp.asarray([0.3, 0.8], jnp.float32)
    return context, x_t, time, _fop_obs(config, rng, image_size)


def _fop_obs(config, rng, image_size):
    images = {
        key: jnp.asarray(rng.uniform(-1, 1, (BATCH, image_size, image_size, 3)), jnp.float32)
        for key in config.image_keys
    }
    return FopObservation(images, jnp.asarray(rng.standard_normal((BATCH, config.action_dim)), jnp.float32))


@nnx.jit
def _velocity(model, context, x_t, time, fop_obs):
    return model.velocity(context, None, x_t, time, fop_obs=fop_obs)


@nnx.jit
def _velocity_base(model, context, x_t, time):
    return model.velocity(context, None, x_t, time)


def _with_gate(params, gate):
    fop = {**params["fop"], "adapters": {**params["fop"]["adapters"], "gate": jnp.asarray(gate, jnp.float32)}}
    return {**params, "fop": fop}


def test_token_shapes_at_tiny_config(params):
    """32 px -> stem 8x8 -> stage 2 4x4: 16 tokens per camera; 3 cameras + the state token."""
    config = fixture_config(dtype="float32", fop=TINY_FOP)
    model = model_from_params(config, params)
    obs = _fop_obs(config, np.random.default_rng(0), image_size=48)
    features = jax.eval_shape(model.fop.encoder, jnp.zeros((BATCH, 32, 32, 3)))
    tokens = jax.eval_shape(model.fop, obs)
    assert features.shape == (BATCH, 16, 32)
    assert tokens.shape == (BATCH, 3 * 16 + 1, 64) and tokens.dtype == jnp.float32
    bf16 = model_from_params(config.replace(dtype="bfloat16"), params)
    assert jax.eval_shape(bf16.fop, obs).dtype == jnp.bfloat16
    assert FopConfig(layers=(0,)).tokens_per_camera == 7 * 7


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_fop_at_init_leaves_velocity_bitwise_unchanged(params, dtype):
    """Adapters after layers 0 and 2 split the scan into one-, two- and one-layer segments."""
    np.testing.assert_array_equal(np.asarray(params["fop"]["adapters"]["gate"]), [0.0, 0.0])
    config = fixture_config(dtype=dtype, fop=TINY_FOP)
    model = model_from_params(config, params)
    base_model = model_from_params(config.replace(fop=None), {k: v for k, v in params.items() if k != "fop"})
    context, x_t, time, fop_obs = _inputs(config, seed=1)
    with_fop = np.asarray(_velocity(model, context, x_t, time, fop_obs), np.float32)
    without = np.asarray(_velocity_base(base_model, context, x_t, time), np.float32)
    assert np.all(np.isfinite(with_fop)) and np.abs(without).max() > 0.1
    np.testing.assert_array_equal(with_fop, without)


def test_layer_scan_in_segments_equals_one_scan(params):
    """Both experts, no cache: identity adapters after layers 0 and 2 change no output, no k/v."""
    config = fixture_config(dtype="float32", fop=TINY_FOP)
    llm = model_from_params(config, params).PaliGemma.llm
    rng = np.random.default_rng(5)
    xs = [jnp.asarray(rng.standard_normal((BATCH, n, 64)), jnp.float32) for n in (7, 5)]
    positions = jnp.broadcast_to(jnp.arange(12), (BATCH, 12))
    mask = jnp.asarray(np.tril(np.ones((12, 12), bool)))[None].repeat(BATCH, axis=0)
    conds = [None, jnp.asarray(rng.standard_normal((BATCH, 64)), jnp.float32)]

    @nnx.jit
    def both(llm):
        identity = [(0, lambda x: x), (2, lambda x: x)]
        return llm(xs, positions, mask, conds), llm(xs, positions, mask, conds, adapters=identity)

    (outs, kv), (outs_seg, kv_seg) = both(llm)
    assert kv_seg.k.shape == (4, BATCH, 12, 1, 16)
    for a, b in zip([*outs, kv.k, kv.v], [*outs_seg, kv_seg.k, kv_seg.v]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="strictly increasing within 0..3"):
        llm(xs, positions, mask, conds, adapters=[(4, lambda x: x)])


def test_open_gate_changes_velocity_and_reads_the_image(params):
    config = fixture_config(dtype="float32", fop=TINY_FOP)
    context, x_t, time, fop_obs = _inputs(config, seed=2)
    closed = _velocity(model_from_params(config, params), context, x_t, time, fop_obs)
    model = model_from_params(config, _with_gate(params, [0.5, -0.5]))
    opened = _velocity(model, context, x_t, time, fop_obs)
    wrist = "left_wrist_0_rgb"
    other_image = FopObservation({**fop_obs.images, wrist: -fop_obs.images[wrist]}, fop_obs.state)
    other = _velocity(model, context, x_t, time, other_image)
    again = _velocity(model, context, x_t, time, fop_obs)
    assert np.abs(np.asarray(opened - closed)).max() > 1e-2
    assert np.abs(np.asarray(other - opened)).max() > 1e-4
    np.testing.assert_array_equal(np.asarray(again), np.asarray(opened))


def test_gradient_reaches_fop_only_through_an_open_gate(params):
    """One adapter, after layer 2 (the backward pass crosses the one-layer segment 3)."""
    config = fixture_config(dtype="float32", fop=dataclasses.replace(TINY_FOP, layers=(2,)))
    one_adapter = jax.tree.map(lambda leaf: leaf[1:], params["fop"]["adapters"])
    params = {**params, "fop": {**params["fop"], "adapters": one_adapter}}
    context, x_t, time, fop_obs = _inputs(config, seed=3, image_size=32)

    @nnx.jit
    def fop_grads(model):
        def loss(model):
            return jnp.sum(jnp.square(model.velocity(context, None, x_t, time, fop_obs=fop_obs)))

        fop_params = nnx.All(nnx.Param, lambda path, _: path[0] == "fop")
        grads = nnx.grad(loss, argnums=nnx.DiffState(0, fop_params))(model)
        return nnx.to_pure_dict(grads)["fop"]

    def largest(tree):
        return {path: float(jnp.abs(leaf).max()) for path, leaf in _flat(tree).items()}

    closed = largest(fop_grads(model_from_params(config, params)))
    opened = largest(fop_grads(model_from_params(config, _with_gate(params, [0.3]))))
    # Closed: only the gate learns (d tanh(g) / dg = 1 at 0); nothing behind it moves yet.
    assert closed.pop("adapters/gate") > 1e-3 and max(closed.values()) == 0.0
    assert min(opened.values()) > 0.0, {k: v for k, v in opened.items() if v == 0.0}


def _flat(tree, prefix=""):
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}/"))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _convnext_params(widths, depths):
    """ConvNeXt backbone parameters, from the architecture (Liu et al. 2022) by hand."""
    count = 4 * 4 * 3 * widths[0] + widths[0] + 2 * widths[0]  # stem conv + LayerNorm
    for i, (c, d) in enumerate(zip(widths, depths)):
        if i:  # downsample: LayerNorm over the input channels, 2x2 conv
            count += 2 * widths[i - 1] + 2 * 2 * widths[i - 1] * c + c
        # block: 7x7 depthwise (+bias), LayerNorm, C -> 4C -> C (+biases), layer scale
        count += d * ((49 * c + c) + 2 * c + (4 * c * c + 4 * c) + (4 * c * c + c) + c)
    return count + 2 * widths[-1]  # final LayerNorm


def test_convnext_base_fop_parameter_count():
    widths, depths = (128, 256, 512, 1024), (3, 3, 27, 3)
    fop = FopConfig.from_variant("base", layers=(0, 2, 3), num_heads=8)
    assert (fop.widths, fop.depths) == (widths, depths)
    config = fixture_config(dtype="bfloat16", fop=fop)
    shapes = nnx.to_pure_dict(nnx.state(abstract_model(config), nnx.Param))["fop"]
    counts = {path: int(np.prod(s.shape)) for path, s in _flat(shapes).items()}
    encoder = sum(n for path, n in counts.items() if path.startswith("encoder/"))
    assert encoder == _convnext_params(widths, depths)
    assert encoder + 1024 * 1000 + 1000 == CONVNEXT_BASE_WITH_HEAD
    e, a, cameras, adapters = 64, 32, 3, 3
    # image_proj, camera embeddings, state_proj, state embedding; per adapter norm, q, k, v, out, gate
    rest = (1024 * e + e) + cameras * e + (a * e + e) + e + adapters * (e + 4 * e * e + 1)
    assert sum(counts.values()) == encoder + rest
    assert shapes["encoder"]["stage_2"]["blocks"]["dwconv"]["kernel"].shape == (27, 7, 7, 1, 512)
    assert shapes["adapters"]["query"]["w"].shape == (3, 8, 64, 8)


def test_missing_or_unexpected_fop_observation_is_an_error(params):
    config = fixture_config(dtype="float32", fop=TINY_FOP)
    context, x_t, time, fop_obs = _inputs(config, seed=4)
    model = model_from_params(config, params)
    with pytest.raises(ObservationError, match="pass fop_obs"):
        jax.eval_shape(lambda: model.velocity(context, None, x_t, time))
    partial = FopObservation({"base_0_rgb": fop_obs.images["base_0_rgb"]}, fop_obs.state)
    with pytest.raises(ObservationError, match="lacks cameras"):
        jax.eval_shape(lambda: model.velocity(context, None, x_t, time, fop_obs=partial))
    base = model_from_params(config.replace(fop=None), {k: v for k, v in params.items() if k != "fop"})
    with pytest.raises(ObservationError, match="no FOP"):
        jax.eval_shape(lambda: base.velocity(context, None, x_t, time, fop_obs=fop_obs))


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"fop": FopConfig(layers=(1, 4))}, "layers 0..3"),
        ({"fop": FopConfig(layers=(0,), image_keys=("top",))}, "not among the model's image_keys"),
        ({"fop": FopConfig(layers=(0,), num_heads=5)}, "does not divide the expert width 64"),
    ],
)
def test_config_rejects_bad_fop(changes, message):
    with pytest.raises(ValueError, match=message):
        fixture_config(**changes)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"layers": (2, 1)}, "strictly increasing"),
        ({"layers": (0,), "image_size": 100}, "multiple of the encoder's total stride 32"),
        ({"layers": (0,), "widths": (8, 16), "depths": (1,)}, "of one length"),
    ],
)
def test_fop_config_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FopConfig(**kwargs)
