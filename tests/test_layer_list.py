"""The serving layout (one module per layer) computes what the stacked checkpoint layout does."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ravel_jax.config import fixture_config
from ravel_jax.models.layer_list import LayerList, to_serving_layout, to_stacked_layout
from ravel_jax.models.pi0 import model_params
from ravel_jax.observation import Observation


@pytest.fixture(scope="module")
def model():
    return fixture_config(dtype="float32").create(nnx.Rngs(5))


def observation(config):
    obs = Observation.zeros(config, 2)
    images = {k: jax.random.uniform(jax.random.key(i), v.shape, minval=-1, maxval=1) for i, (k, v) in enumerate(obs.images.items())}
    tokens = jax.random.randint(jax.random.key(9), obs.tokenized_prompt.shape, 0, config.vocab_size)
    return Observation(images, obs.image_masks, obs.state, tokens, obs.tokenized_prompt_mask)


def outputs(model, obs):
    x = jax.random.normal(jax.random.key(1), (2, model.config.action_horizon, model.config.action_dim))
    t = jnp.linspace(0.1, 1.0, model.config.action_horizon)[None].repeat(2, 0)

    @nnx.jit
    def run(model):
        context, prefix_out = model.encode_prefix(obs)
        return prefix_out, context.kv_cache.k, model.velocity(context, None, x, t)

    return [np.asarray(a) for a in run(model)]


def test_serving_layout_matches_stacked(model):
    obs = observation(model.config)
    stacked = outputs(model, obs)
    serving_model = to_serving_layout(nnx.merge(*nnx.split(model)))
    assert isinstance(serving_model.PaliGemma.llm.layers, LayerList)
    assert len(serving_model.PaliGemma.img.Transformer.encoderblock) == model.config.vision.depth
    for a, b in zip(stacked, outputs(serving_model, obs)):
        np.testing.assert_allclose(a, b, rtol=0, atol=2e-5)


def test_round_trip_to_stacked_layout_is_bitwise(model):
    before = model_params(model)
    back = to_stacked_layout(to_serving_layout(nnx.merge(*nnx.split(model))))
    after = model_params(back)
    assert jax.tree.structure(before) == jax.tree.structure(after)
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
