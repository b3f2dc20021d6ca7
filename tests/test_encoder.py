"""ContextEncoder and the policy's in-place prefill: the same contexts as encode_context, in
buffers that stay put from call to call, and copies that the caller may keep."""

import jax
import numpy as np
import pytest

from ravel_jax.policy import load_policy
from ravel_jax.rolling import RollingConfig, RollingPolicy
from ravel_jax.runtime import ActionLoop, ContextEncoder, ManualClock, RuntimeConfig, RuntimeKernels
from test_runtime import observation


@pytest.fixture(scope="module")
def policy():
    model = load_policy(dtype="float32").model
    return RollingPolicy(model, RollingConfig(model.config.action_horizon, 1))


def pointers(context) -> list[int]:
    return [leaf.unsafe_buffer_pointer() for leaf in jax.tree.leaves(context)]


def assert_same(got, expected):
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(expected), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_encode_context_into_writes_the_context_into_the_spare(policy):
    params = policy.params
    first, second = (observation(policy.model_config, seed) for seed in (1, 2))
    spare = policy.encode_context(params, first)
    where = pointers(spare)
    got = policy.encode_context_into(params, second, spare)
    assert pointers(got) == where
    assert all(leaf.is_deleted() for leaf in jax.tree.leaves(spare))
    assert_same(got, policy.encode_context(params, second))
    copied = policy.copy_context(got)
    assert set(pointers(copied)).isdisjoint(where)
    assert_same(copied, got)


def test_encoder_contexts_are_the_prefills_and_stay_valid_while_it_encodes_on(policy):
    """Three observations: each context is encode_context's; a context kept from an earlier
    call is untouched by the later ones; the working buffers stay put after the first call
    and are never the ones handed out."""
    encoder = ContextEncoder(policy, policy.params)
    assert encoder.working_buffers() is None
    frames = [observation(policy.model_config, seed) for seed in (3, 4, 5)]
    kept, where = [], []
    for obs in frames:
        kept.append(encoder(obs))
        where.append(encoder.working_buffers())
    assert where[0] == where[1] == where[2]
    assert policy.encode_context_into._cache_size() == 1  # one executable for every later call
    for context, obs in zip(kept, frames):
        assert_same(context, policy.encode_context(policy.params, obs))
        assert set(pointers(context)).isdisjoint(where[0])
    assert not np.array_equal(np.asarray(kept[0].kv_cache.kv), np.asarray(kept[1].kv_cache.kv))


def test_a_failed_encode_leaves_no_working_context(policy, monkeypatch):
    encoder = ContextEncoder(policy, policy.params)
    first, second = (observation(policy.model_config, seed) for seed in (6, 7))
    encoder(first)

    def broken(*args):
        raise RuntimeError("device lost")

    monkeypatch.setattr(policy, "encode_context_into", broken)
    with pytest.raises(RuntimeError, match="device lost"):
        encoder(second)
    assert encoder.working_buffers() is None
    monkeypatch.undo()
    assert_same(encoder(second), policy.encode_context(policy.params, second))
    assert encoder.working_buffers() is not None


def test_the_threads_loop_compiles_the_encoders_in_place_prefill_at_start(monkeypatch):
    """start() encodes the cold-start observation through the default encoder, whose first call
    runs its in-place prefill too, so that it is compiled before the worker's first encode."""
    model = load_policy(dtype="float32").model
    kernels = RuntimeKernels(model, RollingConfig(model.config.action_horizon, 1))
    into = kernels.policy.encode_context_into
    calls = []
    monkeypatch.setattr(kernels.policy, "encode_context_into", lambda *args: calls.append(1) or into(*args))
    loop = ActionLoop(kernels, RuntimeConfig(control_hz=10.0, design="threads"), clock=ManualClock())
    obs = observation(model.config, 8)
    loop.observe(obs)
    published = loop.start()
    loop.close()
    assert calls == [1]
    assert_same(published.context, kernels.encode(kernels.params, obs))
