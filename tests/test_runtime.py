"""The asynchronous runtime: prefill pieces, offset bookkeeping on a manual clock, holds, faults,
the interleaved refresh cadence and the timing summaries."""

import logging
import math
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ravel_jax.models.pi0 import model_from_params, model_params
from ravel_jax.models.serving import to_serving_layout
from ravel_jax.observation import Observation
from ravel_jax.policy import load_policy
from ravel_jax.ready import spin_until_ready
from ravel_jax.rolling import RollingConfig
from ravel_jax.runtime import (
    ActionLoop,
    ManualClock,
    RuntimeConfig,
    RuntimeKernels,
    TickRecord,
    TimingLog,
    run_fixed_rate,
)
from ravel_jax.runtime import action_loop
from ravel_jax.runtime.interleaved import Piece, finish, plan_pieces, run_piece, start_carry

K = 10
HZ = 10.0
PERIOD = 1.0 / HZ
WAIT_S = 60.0


@pytest.fixture(scope="module")
def model():
    """The bundled checkpoint (f32) with an offset encoder of random, non-zero weights, so that
    the offset visibly changes the actions."""
    base = load_policy(dtype="float32").model
    config = base.config.replace(offset_conditioning=True)
    width = config.expert.width
    rng = np.random.default_rng(1)
    params = model_params(base)
    for name in ("offset_mlp_in", "offset_mlp_out"):
        params[name] = {
            "kernel": jnp.asarray(rng.normal(0, 0.1, (width, width)), jnp.float32),
            "bias": jnp.zeros((width,), jnp.float32),
        }
    return model_from_params(config, params)


@pytest.fixture(scope="module")
def kernels(model):
    return RuntimeKernels(model, RollingConfig(K, 1), pieces=2)


def observation(config, seed: int) -> Observation:
    rng = np.random.default_rng(seed)
    size = config.vision.image_size
    return Observation(
        images={
            key: jnp.asarray(rng.uniform(-1, 1, (1, size, size, 3)), jnp.float32)
            for key in config.image_keys
        },
        image_masks={key: jnp.asarray([key != "right_wrist_0_rgb"]) for key in config.image_keys},
        state=jnp.asarray(rng.uniform(-1, 1, (1, config.action_dim)), jnp.float32),
        tokenized_prompt=jnp.asarray(rng.integers(0, 1000, (1, config.max_token_len)), jnp.int32),
        tokenized_prompt_mask=jnp.arange(config.max_token_len)[None] < 20,
    )


class GatedEncoder:
    """The real prefill behind a gate the test opens and closes (a slow VLM on demand)."""

    def __init__(self, kernels, fail_on=()):
        self._kernels = kernels
        self.gate = threading.Event()
        self.gate.set()
        self.calls = 0
        self._fail_on = set(fail_on)

    def __call__(self, obs):
        call = self.calls
        self.calls += 1
        if not self.gate.wait(WAIT_S):
            raise TimeoutError("the test never opened the encoder gate")
        if call in self._fail_on:
            raise RuntimeError(f"injected encode failure on call {call}")
        return self._kernels.encode(self._kernels.params, obs)


def spy_deltas(monkeypatch, kernels):
    seen = []
    step = kernels.step

    def recording_step(params, state, context, delta, robot_state, fop_obs=None):
        seen.append(float(np.asarray(delta)[0]))
        return step(params, state, context, delta, robot_state, fop_obs)

    monkeypatch.setattr(kernels, "step", recording_step)
    return seen


def tick_at(loop, clock, k):
    clock.sleep_until(k * PERIOD)
    return loop.tick()


def test_pieces_reproduce_the_prefill(model):
    config = model.config
    plans = {n: plan_pieces(config, n) for n in (3, 7)}
    for n, pieces in plans.items():
        assert len(pieces) == n
        units = [("camera", c) for p in pieces for c in p.cameras] + [
            ("layer", i) for p in pieces if p.layers for i in range(*p.layers)
        ]
        assert units == [("camera", c) for c in config.image_keys] + [
            ("layer", i) for i in range(config.vlm.depth)
        ]
    assert plans[3][0].cameras == config.image_keys and plans[3][0].layers == (0, 1)
    obs = observation(config, 0)
    graphdef, params = nnx.split(model)

    @jax.jit
    def contexts(params):
        model = nnx.merge(graphdef, params)
        pieced = []
        for pieces in plans.values():
            carry = start_carry(model, obs)
            for piece in pieces:
                carry = run_piece(model, piece, carry, obs)
            pieced.append(finish(carry))
        return model.prefill(obs), pieced

    reference, pieced = contexts(params)
    # float32; the prefill runs all cameras as one SigLIP batch, a piece only its own, and the
    # batch size changes the GEMMs' rounding (about 1e-6 here).
    for context in pieced:
        np.testing.assert_array_equal(context.prefix_mask, reference.prefix_mask)
        np.testing.assert_allclose(context.kv_cache.k, reference.kv_cache.k, atol=1e-5, rtol=0)
        np.testing.assert_allclose(context.kv_cache.v, reference.kv_cache.v, atol=1e-5, rtol=0)


def test_layer_pieces_run_unrolled_in_the_serving_layout_and_keep_the_prefills_values(model):
    """A layer piece of a serving-layout model unrolls its layers, as the serving prefill does
    (as a loop, the pieces' prefill took about 3 ms more GPU work on an H200, and its layer
    piece compiles to 442 kernels for an H100 against 255 unrolled), and its context is the
    serving prefill's."""
    served = to_serving_layout(nnx.merge(*nnx.split(model)))
    obs = observation(model.config, 0)
    depth = model.config.vlm.depth

    def pieced(m):
        carry = run_piece(m, Piece(m.config.image_keys, None), start_carry(m, obs), obs)
        return finish(run_piece(m, Piece((), (0, depth)), carry, obs))

    def unrolls(m):  # of the scans over the VLM's layers (SigLIP's has another length)
        eqns = jax.make_jaxpr(lambda: pieced(m))().jaxpr.eqns
        return [e.params["unroll"] for e in eqns if e.primitive.name == "scan" and e.params["length"] == depth]

    assert unrolls(served) == [depth] and unrolls(model) == [1]
    context, reference = jax.jit(lambda: (pieced(served), served.prefill(obs)))()
    np.testing.assert_allclose(context.kv_cache.kv, reference.kv_cache.kv, atol=1e-5, rtol=0)


def test_plan_rejects_piece_counts_outside_the_units(model):
    units = len(model.config.image_keys) + model.config.vlm.depth
    for bad in (0, units + 1):
        with pytest.raises(ValueError, match=f"pieces must be in 1..{units}"):
            plan_pieces(model.config, bad)


def test_plan_balances_the_given_unit_costs(model):
    """SigLIP passes 7x a layer's cost: 2 pieces split the cameras; by FLOPs they share one."""
    config = model.config
    cams = config.image_keys
    assert plan_pieces(config, 2, (7.0, 1.0)) == (
        Piece(cams[:2], None), Piece(cams[2:], (0, config.vlm.depth))
    )
    assert plan_pieces(config, 2)[0] == Piece(cams, (0, 2))
    with pytest.raises(ValueError, match="unit costs must be positive"):
        plan_pieces(config, 2, (0.0, 1.0))


def test_measured_balance_times_the_units_on_this_device(model):
    kernels = RuntimeKernels(model, RollingConfig(K, 1), pieces=3, balance="measured")
    camera, layer = kernels.unit_costs
    assert 0 < camera < 10 and 0 < layer < 10  # seconds
    assert kernels.pieces == plan_pieces(model.config, 3, kernels.unit_costs)
    assert RuntimeKernels(model, RollingConfig(K, 1), pieces=1, balance="measured").unit_costs is None
    with pytest.raises(ValueError, match="balance must be one of"):
        RuntimeKernels(model, RollingConfig(K, 1), pieces=2, balance="time")


def test_offsets_count_from_each_context_observation(kernels, monkeypatch):
    """A context that arrives d ticks after its observation is used with p = d, d + 1, ..."""
    config = kernels.model_config
    encoder = GatedEncoder(kernels)
    clock = ManualClock()
    loop = ActionLoop(kernels, RuntimeConfig(control_hz=HZ, delta0=0.25, max_offset=50), clock=clock, encode=encoder)
    deltas = spy_deltas(monkeypatch, kernels)
    try:
        loop.observe(observation(config, 0))
        loop.start()
        encoder.gate.clear()
        records = [tick_at(loop, clock, k).record for k in range(2)]
        clock.sleep_until(2 * PERIOD)
        loop.observe(observation(config, 1))  # received at t = 0.2, encoded from tick 5 (d = 3)
        records += [tick_at(loop, clock, k).record for k in range(2, 5)]
        clock.sleep_until(5 * PERIOD)
        encoder.gate.set()
        assert loop.contexts.wait_newer(0, WAIT_S).obs_seq == 1
        encoder.gate.clear()
        records += [tick_at(loop, clock, k).record for k in range(5, 8)]
        clock.sleep_until(8 * PERIOD)
        loop.observe(observation(config, 2))  # received at t = 0.8, published at tick 9 (d = 1)
        records += [tick_at(loop, clock, 8).record]
        clock.sleep_until(9 * PERIOD)
        encoder.gate.set()
        assert loop.contexts.wait_newer(1, WAIT_S).obs_seq == 2
        records += [tick_at(loop, clock, k).record for k in range(9, 11)]
    finally:
        encoder.gate.set()
        loop.close()
    offsets = [r.offset for r in records]
    assert offsets == [0, 1, 2, 3, 4, 3, 4, 5, 6, 1, 2]
    sources = [round(r.source_obs_time, 6) for r in records]
    assert sources == [0.0] * 5 + [0.2] * 4 + [0.8] * 2
    np.testing.assert_allclose(deltas, [p / K + 0.25 for p in offsets], atol=1e-6)
    ages = [r.observation_age for r in records]
    np.testing.assert_allclose(ages, [p * PERIOD for p in offsets], atol=1e-9)
    assert not any(r.held for r in records)


def test_threads_worker_encodes_in_the_kernels_pieces(kernels, monkeypatch):
    """With kernels of 2 pieces the worker runs piece 0 then piece 1 (waiting for each), and
    publishes what the whole prefill gives."""
    config = kernels.model_config
    calls = []
    piece_only = kernels.piece_only
    monkeypatch.setattr(kernels, "piece_only", lambda i: calls.append(i) or piece_only(i))
    loop = ActionLoop(kernels, RuntimeConfig(control_hz=HZ, max_offset=50), clock=ManualClock())
    frames = [observation(config, seed) for seed in (20, 21)]
    try:
        loop.observe(frames[0])
        loop.start()
        loop.observe(frames[1])
        published = loop.contexts.wait_newer(0, WAIT_S)
    finally:
        loop.close()
    assert calls == [0, 1, 0, 1] and published.obs_seq == 1
    reference = kernels.encode(kernels.params, frames[1])
    np.testing.assert_allclose(published.context.kv_cache.k, reference.kv_cache.k, atol=1e-5, rtol=0)


def test_past_max_offset_the_loop_holds_and_says_why(kernels, caplog):
    config = kernels.model_config
    encoder = GatedEncoder(kernels)
    clock = ManualClock()
    loop = ActionLoop(kernels, RuntimeConfig(control_hz=HZ, max_offset=3), clock=clock, encode=encoder)
    caplog.set_level(logging.INFO, logger="ravel_jax.runtime")
    try:
        loop.observe(observation(config, 0))
        loop.start()
        encoder.gate.clear()
        dispatches = [tick_at(loop, clock, k) for k in range(4)]
        clock.sleep_until(4 * PERIOD)
        loop.observe(observation(config, 1))  # received at t = 0.4; the encoder stalls on it
        dispatches += [tick_at(loop, clock, k) for k in range(4, 7)]
        encoder.gate.set()
        assert loop.contexts.wait_newer(0, WAIT_S).obs_seq == 1
        resumed = tick_at(loop, clock, 7)
    finally:
        encoder.gate.set()
        loop.close()
    assert [d.record.offset for d in dispatches] == [0, 1, 2, 3, 4, 5, 6]
    assert [d.record.held for d in dispatches] == [False] * 4 + [True] * 3
    for held in dispatches[4:]:
        np.testing.assert_array_equal(held.actions, dispatches[3].actions)
        assert held.record.source_obs_time == dispatches[3].record.source_obs_time == 0.0
        assert "4 control steps old" in dispatches[4].hold_reason
    holds = [r.message for r in caplog.records if "holding the last action" in r.message]
    assert len(holds) == 1 and "(max_offset 3)" in holds[0]
    assert any("stepping again at tick 7 after holding 3 ticks" in r.message for r in caplog.records)
    assert not resumed.record.held and resumed.record.offset == 3
    assert math.isclose(resumed.record.source_obs_time, 4 * PERIOD)
    assert not np.array_equal(resumed.actions, dispatches[3].actions)


def test_a_failed_encode_keeps_the_last_context(kernels, caplog):
    config = kernels.model_config
    encoder = GatedEncoder(kernels, fail_on={1})
    clock = ManualClock()
    loop = ActionLoop(kernels, RuntimeConfig(control_hz=HZ, max_offset=50), clock=clock, encode=encoder)
    caplog.set_level(logging.INFO, logger="ravel_jax.runtime")
    try:
        loop.observe(observation(config, 0))
        loop.start()
        loop.observe(observation(config, 1))  # this encode raises
        for _ in range(int(WAIT_S / 0.01)):
            if loop.worker.failures:
                break
            threading.Event().wait(0.01)
        first = [tick_at(loop, clock, k).record for k in range(3)]
        clock.sleep_until(3 * PERIOD)
        loop.observe(observation(config, 2))
        assert loop.contexts.wait_newer(0, WAIT_S).obs_seq == 2
        after = tick_at(loop, clock, 4).record
    finally:
        loop.close()
    assert loop.worker.failures == 1 and not loop.worker.alive
    assert [r.offset for r in first] == [0, 1, 2] and {r.source_obs_time for r in first} == {0.0}
    assert after.offset == 1 and math.isclose(after.source_obs_time, 3 * PERIOD)
    assert any("encoding observation 1 failed" in r.message for r in caplog.records)


def test_interleaved_refreshes_the_context_every_n_ticks(kernels):
    config = kernels.model_config
    clock = ManualClock()
    loop = ActionLoop(kernels, RuntimeConfig(control_hz=HZ, max_offset=50, design="interleaved"), clock=clock)
    frames = [observation(config, seed) for seed in range(9)]
    loop.observe(frames[0])
    loop.start()
    run = run_fixed_rate(loop, 8, lambda k, slot: loop.observe(frames[k + 1]))
    loop.close()
    # Two pieces: the context of the frame seen at tick 2j is finished in tick 2j + 1, whose
    # own rolling update already uses it (p = 1), and used again at tick 2j + 2 (p = 2).
    assert [d.record.offset for d in run.dispatches] == [0, 1, 2, 1, 2, 1, 2, 1]
    sources = [round(d.record.source_obs_time, 6) for d in run.dispatches]
    assert sources == [0.0, 0.0, 0.0, 0.2, 0.2, 0.4, 0.4, 0.6]
    published = loop.contexts.latest()
    assert published.obs_seq == 7  # frames[7], observed before tick 6, finished at tick 7
    reference = kernels.encode(kernels.params, frames[7])
    np.testing.assert_allclose(published.context.kv_cache.k, reference.kv_cache.k, atol=1e-5, rtol=0)
    summary = loop.timing.summary()
    assert summary["misses"] == 0 and run.skipped == 0
    assert math.isclose(summary["rate_hz"], HZ, rel_tol=1e-9)
    assert math.isclose(summary["age_p50"], 100.0, rel_tol=1e-9)  # ages 0, 100, 200, 100, 200, ...


def test_interleaved_tick_releases_the_step_before_its_piece(kernels, monkeypatch):
    """A non-finishing tick dispatches the step first and the piece after it, so the action
    does not wait for the piece; the finishing tick runs the last piece and the step in one."""
    events = []
    step, only, finishing = kernels.step, kernels.piece_only, kernels.finishing_tick

    def recording_step(*args):
        events.append("step")
        return step(*args)

    def recording_only(i):
        def run(*args):
            events.append(f"piece {i}")
            return only(i)(*args)

        return run

    def recording_finishing(*args):
        events.append("last piece + step")
        return finishing(*args)

    monkeypatch.setattr(kernels, "step", recording_step)
    monkeypatch.setattr(kernels, "piece_only", recording_only)
    monkeypatch.setattr(kernels, "finishing_tick", recording_finishing)
    config = kernels.model_config
    clock = ManualClock()
    loop = ActionLoop(kernels, RuntimeConfig(control_hz=HZ, max_offset=50, design="interleaved"), clock=clock)
    loop.observe(observation(config, 0))
    loop.start()
    events.clear()
    run_fixed_rate(loop, 4, lambda k, slot: loop.observe(observation(config, k + 1)))
    loop.close()
    assert events == ["step", "piece 0", "last piece + step"] * 2


def copied(tree):
    """A fresh copy of every array (the kernels donate the rolling state)."""
    return jax.tree.map(lambda x: jnp.array(x, copy=True), tree)


def test_finishing_tick_steps_against_the_context_it_finishes(kernels):
    config = kernels.model_config
    params = kernels.params
    obs, other = observation(config, 11), observation(config, 12)
    delta = jnp.full((1,), 0.1, jnp.float32)
    state = kernels.init_state(jax.random.key(3), 1, obs.state)
    carry = kernels.piece_only(0)(params, None, obs)
    actions, _, context = kernels.finishing_tick(params, carry, obs, copied(state), delta, obs.state)
    reference = kernels.encode(params, obs)
    expected, _ = kernels.step(params, copied(state), reference, delta, obs.state)
    stale, _ = kernels.step(params, copied(state), kernels.encode(params, other), delta, obs.state)
    np.testing.assert_allclose(context.kv_cache.v, reference.kv_cache.v, atol=1e-5, rtol=0)
    # Pieces round like the whole prefill to ~1e-6 (see the interleaving test above); the
    # context of another observation moves the actions by far more.
    np.testing.assert_allclose(actions, expected, atol=1e-5, rtol=0)
    assert np.abs(np.asarray(stale) - np.asarray(expected)).max() > 1e-3


class SlowLoop:
    """A stand-in action loop whose every third tick takes 2.5 control periods."""

    def __init__(self):
        self.clock = ManualClock()
        self.config = RuntimeConfig(control_hz=HZ)
        self.timing = TimingLog()
        self.count = 0

    def tick(self, scheduled_at, deadline):
        start = self.clock.now()
        self.clock.advance((2.5 if self.count % 3 == 2 else 0.5) * PERIOD)
        record = TickRecord(self.count, start, self.clock.now(), start, 0, False, scheduled_at, deadline)
        self.timing.add(record)
        self.count += 1
        return record


def test_fixed_rate_loop_counts_misses_and_skips_slots():
    loop = SlowLoop()
    run = run_fixed_rate(loop, 6, None)
    # Tick 2 (slot 2) ends at 4.5 periods: slot 3 passed whole and is skipped, tick 3 starts
    # late in slot 4 and still meets its deadline. Tick 5 (slot 6) overruns too. Two misses.
    assert run.skipped == 1
    starts = [round(r.started_at / PERIOD, 6) for r in run.dispatches]
    assert starts == [0, 1, 2, 4.5, 5, 6]
    summary = loop.timing.summary()
    assert summary["misses"] == 2 and summary["ticks"] == 6
    assert math.isclose(summary["tick_p50"], 50.0) and math.isclose(summary["tick_max"], 250.0)


def test_timing_summary_percentiles():
    log = TimingLog()
    for k in range(101):
        log.add(TickRecord(k, k * 0.01, k * 0.01 + 0.002, k * 0.01 - k * 1e-4, 0, k % 10 == 0))
    summary = log.summary()
    # ages are 2 ms + k * 0.1 ms for k = 0..100
    assert math.isclose(summary["age_p50"], 7.0, rel_tol=1e-9)
    assert math.isclose(summary["age_p95"], 11.5, rel_tol=1e-9)
    assert summary["held"] == 11 and summary["misses"] == 0
    assert math.isclose(summary["rate_hz"], 100.0, rel_tol=1e-9)
    assert summary["interval_std"] < 1e-9


def test_table_modulation_loop_dispatches_the_dense_loops_actions(random_model, monkeypatch):
    """An interleaved loop whose kernels read the adaRMS modulations from a ModulationTable
    dispatches what the dense loop dispatches, tick for tick, with contexts of several ages,
    and hands the table step whole-step offsets (its steps between finishing ticks see
    contexts 0, 2 and 3 ticks old)."""
    from ravel_jax.config import fixture_config

    config = fixture_config(dtype="float32", offset_conditioning=True)
    model = random_model(config)
    runs, offsets = {}, []
    for modulation in ("dense", "table"):
        kernels = RuntimeKernels(model, RollingConfig(K, 1), pieces=2, modulation=modulation)
        if modulation == "table":
            step = kernels.step

            def recording_step(params, table, state, context, p, robot_state, fop_obs=None):
                offsets.append(np.asarray(p))
                return step(params, table, state, context, p, robot_state, fop_obs)

            monkeypatch.setattr(kernels, "step", recording_step)
        runtime = RuntimeConfig(control_hz=HZ, delta0=0.2, max_offset=50, design="interleaved")
        loop = ActionLoop(kernels, runtime, clock=ManualClock())
        loop.observe(observation(config, 0))
        loop.start()
        run = run_fixed_rate(
            loop, 7, lambda k, slot: k % 3 == 0 and loop.observe(observation(config, k + 1))
        )
        loop.close()
        runs[modulation] = run.dispatches
    assert sorted({int(p[0]) for p in offsets}) == [0, 2, 3]
    assert all(p.dtype == np.int32 for p in offsets)
    for dense, table in zip(runs["dense"], runs["table"], strict=True):
        assert dense.record.offset == table.record.offset
        assert np.abs(dense.actions).max() > 0.1
        np.testing.assert_allclose(table.actions, dense.actions, rtol=0, atol=2e-5)


def test_table_modulation_is_checked(model):
    with pytest.raises(ValueError, match="modulation must be one of"):
        RuntimeKernels(model, RollingConfig(K, 1), modulation="lookup")
    pi0 = load_policy(dtype="float32").model.config.replace(pi05=False).create(nnx.Rngs(0))
    with pytest.raises(ValueError, match="needs pi0.5"):
        RuntimeKernels(pi0, RollingConfig(K, 1), modulation="table")



def test_each_tick_polls_its_step_actions_ready_before_dispatching_them(kernels, monkeypatch):
    polled = []

    def recording_spin(tree):
        polled.append(tree)
        return spin_until_ready(tree)

    monkeypatch.setattr(action_loop, "spin_until_ready", recording_spin)
    clock = ManualClock()
    loop = ActionLoop(kernels, RuntimeConfig(control_hz=HZ, max_offset=50), clock=clock)
    try:
        loop.observe(observation(kernels.model_config, 0))
        loop.start()
        dispatches = [tick_at(loop, clock, k) for k in range(3)]
    finally:
        loop.close()
    # one poll a tick, of the step's own (device) actions, whose values are the dispatch's
    assert len(polled) == 3 and all(isinstance(actions, jax.Array) for actions in polled)
    for actions, dispatch in zip(polled, dispatches):
        np.testing.assert_array_equal(np.asarray(actions), dispatch.actions)
