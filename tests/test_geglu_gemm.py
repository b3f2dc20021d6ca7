"""The prefill's GeGLU kernel: its weight layout, its XLA path, its setup, and the kernel itself
run in Pallas's GPU interpret mode on the CPU (benchmarks/compare_prefill.py compares the
compiled kernel on an H100)."""

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from mosaic_checks import bf16_unit, interpreted
from test_rolling import random_observation

from ravel_jax.config import GemmaConfig, fixture_config
from ravel_jax.models import geglu_gemm as geglu_gemm_module
from ravel_jax.models.geglu_gemm import Tiling, geglu_gemm, interleave_gate_up, split_interleaved, tiling_for
from ravel_jax.models.gemma import FeedForward
from ravel_jax.models.serving import to_serving_layout, use_geglu_kernel
from ravel_jax.rolling import RollingConfig, RollingPolicy


@pytest.fixture(scope="module")
def model():
    return fixture_config(offset_conditioning=True, action_horizon=10).create(nnx.Rngs(0))


def test_interleaved_columns_are_gate_then_up_block_by_block():
    gate_up = jnp.arange(2 * 3 * 8, dtype=jnp.float32).reshape(2, 3, 8)  # [L, D, 2F], F = 4
    interleaved = np.asarray(interleave_gate_up(gate_up, 2))
    g, u = np.asarray(gate_up[..., :4]), np.asarray(gate_up[..., 4:])
    np.testing.assert_array_equal(interleaved, np.concatenate([g[..., :2], u[..., :2], g[..., 2:], u[..., 2:]], -1))
    gate, up = split_interleaved(jnp.asarray(interleaved), 2)
    np.testing.assert_array_equal(np.asarray(gate), g)
    np.testing.assert_array_equal(np.asarray(up), u)
    with pytest.raises(ValueError, match="not a multiple of 3"):
        interleave_gate_up(gate_up, 3)


def test_interleaved_mlp_without_the_kernel_is_the_plain_mlp_bit_for_bit(model):
    plain = to_serving_layout(nnx.merge(*nnx.split(model)))
    interleaved = use_geglu_kernel(nnx.merge(*nnx.split(plain)), Tiling(block=64))
    width = plain.PaliGemma.llm.layers.mlp.gate_up.shape[1]
    x = jax.random.normal(jax.random.key(0), (1, 7, width)).astype(jnp.bfloat16)
    take = lambda m: nnx.merge(*nnx.split(m.PaliGemma.llm.layers.mlp))  # noqa: E731
    first = lambda mlp: jax.tree.map(lambda a: a[1], nnx.state(mlp))  # layer 1 of the stack  # noqa: E731
    outs = []
    for m in (plain, interleaved):
        mlp = take(m)
        graphdef, _ = nnx.split(mlp)
        outs.append(np.asarray(nnx.merge(graphdef, first(mlp))(x).astype(jnp.float32)))
    np.testing.assert_array_equal(outs[1], outs[0])
    # The action expert's weights stay [gate | up] for the step's kernels.
    np.testing.assert_array_equal(
        np.asarray(interleaved.PaliGemma.llm.layers.mlp_1.gate_up[...]), np.asarray(plain.PaliGemma.llm.layers.mlp_1.gate_up[...])
    )


def test_use_geglu_kernel_needs_the_serving_layout_once(model):
    with pytest.raises(ValueError, match="serving layout"):
        use_geglu_kernel(nnx.merge(*nnx.split(model)))
    served = use_geglu_kernel(to_serving_layout(nnx.merge(*nnx.split(model))))
    with pytest.raises(ValueError, match="already runs it"):
        use_geglu_kernel(served)


def test_policy_interleaves_the_prefill_experts_weights_for_cublas_geglu(model):
    with pytest.raises(ValueError, match="pass layout='serving'"):
        RollingPolicy(model, RollingConfig(10, 1), "stacked", prefill_gemms="cublas_geglu")
    policy = RollingPolicy(model, RollingConfig(10, 1), "serving", prefill_gemms="cublas_geglu")
    served = to_serving_layout(nnx.merge(*nnx.split(model)))
    layers = policy.params["PaliGemma"]["llm"]["layers"]
    expected = interleave_gate_up(served.PaliGemma.llm.layers.mlp.gate_up[...], Tiling().block)
    np.testing.assert_array_equal(np.asarray(layers["mlp"]["gate_up"]), np.asarray(expected))
    assert policy.merge(policy.params).PaliGemma.llm.layers.mlp.geglu_tiling == Tiling()
    assert model.PaliGemma.llm.layers.mlp.geglu_tiling is None  # the caller's model is left alone


def test_geglu_gemm_names_the_shapes_it_cannot_take():
    x = jnp.zeros((5, 128), jnp.bfloat16)
    with pytest.raises(ValueError, match=r"the stack must be \[L, 128, 2F\]"):
        geglu_gemm(x, jnp.zeros((2, 64, 256), jnp.bfloat16), 0)
    with pytest.raises(ValueError, match="F a multiple of 64"):
        geglu_gemm(x, jnp.zeros((2, 128, 96), jnp.bfloat16), 0)
    with pytest.raises(ValueError, match="depth 64"):
        geglu_gemm(jnp.zeros((5, 96), jnp.bfloat16), jnp.zeros((2, 96, 256), jnp.bfloat16), 0)
    with pytest.raises(ValueError, match="clusters of 2 need F = 64 a multiple of 2 blocks of 64"):
        geglu_gemm(x, jnp.zeros((2, 128, 128), jnp.bfloat16), 0, tiling=Tiling(cluster=2))
    with pytest.raises(ValueError, match="delay 4 must be at least 0 and under the 4 stages"):
        geglu_gemm(x, jnp.zeros((2, 128, 256), jnp.bfloat16), 0, tiling=Tiling(delay=4))
    with pytest.raises(ValueError, match="and 3 programs a multiple of 2"):
        geglu_gemm(x, jnp.zeros((2, 128, 256), jnp.bfloat16), 0, tiling=Tiling(programs=3, cluster=2))


def test_tilings_parse_from_their_names():
    assert Tiling.parse("64x64x4") == Tiling()
    assert Tiling.parse("64x64x4c2") == Tiling(cluster=2)
    assert Tiling.parse("128x32x3w1c2p66") == Tiling(128, 32, 3, warpgroups=1, programs=66, cluster=2)
    assert Tiling.parse("64x64x4p0") == Tiling(programs=0)
    assert Tiling.parse("64x64x4c2d1p66") == Tiling(programs=66, cluster=2, delay=1)
    with pytest.raises(ValueError, match=r"'64x4' is not BxDxS\[wW\]\[cC\]\[dN\]\[pP\]"):
        Tiling.parse("64x4")


def test_policy_runs_one_persistent_program_per_sm_of_its_gpu(model, monkeypatch):
    class H100Pcie:
        platform, device_kind, compute_capability, core_count = "gpu", "NVIDIA H100 PCIe", "9.0", 114

    assert tiling_for(H100Pcie()) == Tiling(programs=114)
    assert tiling_for(jax.devices("cpu")[0]) == Tiling()  # no SM count: the default's 132
    class OddSms(H100Pcie):
        core_count = 113

    monkeypatch.setattr(geglu_gemm_module, "TILING", Tiling(cluster=2))
    assert tiling_for(OddSms()) == Tiling(programs=112, cluster=2)  # whole clusters of 2
    monkeypatch.setattr(geglu_gemm_module, "TILING", Tiling())
    assert tiling_for(OddSms(), Tiling(cluster=2)) == Tiling(programs=112, cluster=2)  # a tiling given
    monkeypatch.setattr(jax, "devices", lambda *_: [H100Pcie()])
    policy = RollingPolicy(model, RollingConfig(10, 1), "serving", prefill_gemms="cublas_geglu")
    assert policy.merge(policy.params).PaliGemma.llm.layers.mlp.geglu_tiling == Tiling(programs=114)


@pytest.mark.parametrize("kind, capability", [("NVIDIA A100-SXM4-80GB", "8.0"), ("NVIDIA B200", "10.0")])
def test_cublas_geglu_names_a_gpu_other_than_hopper(model, monkeypatch, kind, capability):
    """Before Hopper there is no warpgroup MMA, and Blackwell has other MMA instructions."""

    class Gpu:
        platform, device_kind, compute_capability = "gpu", kind, capability

    monkeypatch.setattr(jax, "devices", lambda *_: [Gpu()])
    with pytest.raises(ValueError, match=rf"needs a Hopper GPU \(H100 or H200: compute capability 9.x, .*\); {kind} has {capability}"):
        RollingPolicy(model, RollingConfig(10, 1), "serving", prefill_gemms="cublas_geglu")


def _converted_shapes(jaxpr) -> list:
    """The input shapes of every dtype conversion in a closed jaxpr, sub-jaxprs included."""
    shapes = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "convert_element_type":
            shapes.append(eqn.invars[0].aval.shape)
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            shapes += _converted_shapes(sub)
    return shapes


def test_kernel_path_converts_one_layer_of_a_float32_stack_not_the_whole_stack():
    """A float32 gate_up stack under bfloat16 activations: the kernel gets that layer alone in
    bfloat16, as the plain path converts one layer's slice, not a second copy of the stack."""
    config = GemmaConfig(width=128, depth=3, mlp_dim=128, num_heads=2, num_kv_heads=1, head_dim=64)
    mlp = FeedForward(config, rngs=nnx.Rngs(0))
    mlp.linear = nnx.Param(mlp.linear[1])
    mlp.geglu_tiling = Tiling()
    stack = jnp.zeros((3, 128, 256), jnp.float32)
    x = jnp.zeros((1, 5, 128), jnp.bfloat16)
    shapes = _converted_shapes(jax.make_jaxpr(lambda x, stack: mlp(x, (stack, 1)))(x, stack).jaxpr)
    assert (1, 128, 256) in shapes or (128, 256) in shapes
    assert (3, 128, 256) not in shapes
    bf16 = _converted_shapes(jax.make_jaxpr(lambda x, stack: mlp(x, (stack, 1)))(x, stack.astype(jnp.bfloat16)).jaxpr)
    assert (128, 256) not in bf16 and (1, 128, 256) not in bf16 and (3, 128, 256) not in bf16


@pytest.mark.parametrize(
    "rows, tiling",
    [
        (300, Tiling(programs=3)),  # persistent programs; padded to 304 rows, the last tile at 48
        (300, Tiling(programs=0)),  # one program per tile
        (100, Tiling(programs=2)),  # fewer rows than a tile: padded with zero rows
        (300, Tiling(programs=4, cluster=2)),  # clusters of 2 sharing x tiles, persistent
        (300, Tiling(programs=0, cluster=2)),  # clusters of 2, one program per tile
        (300, Tiling(programs=3, delay=1)),  # one MMA left in flight, its slot released a step late
    ],
)
def test_kernel_is_the_gemm_and_geglu_within_one_bf16_unit(rows, tiling):
    """The kernel against XLA's product rounded to bf16 and GeGLU in float32, for layer 1 of a
    two-layer stack read in place: equal but where the products' summation order flips the
    rounding of a gate or up value, and there by at most that flip carried through GeGLU (the
    GELU's slope is at most 1.13) plus the output's own rounding."""
    kx, kw = jax.random.split(jax.random.key(0))
    x = jax.random.normal(kx, (rows, 128)).astype(jnp.bfloat16)
    gate_up = (0.1 * jax.random.normal(kw, (2, 128, 256))).astype(jnp.bfloat16)  # F = 2 blocks of 64
    with interpreted():
        out = np.asarray(geglu_gemm(x, interleave_gate_up(gate_up, tiling.block), 1, tiling=tiling).astype(jnp.float32))
    product = jnp.dot(x, gate_up[1], preferred_element_type=jnp.float32).astype(jnp.bfloat16).astype(jnp.float32)
    gate, up = jnp.split(product, 2, axis=-1)
    expected = np.asarray((jax.nn.gelu(gate, approximate=True) * up).astype(jnp.bfloat16).astype(jnp.float32))
    assert out.shape == (rows, 128)
    gate, up = np.asarray(gate), np.asarray(up)
    gelu = np.asarray(jax.nn.gelu(gate, approximate=True))
    flip = 1.13 * bf16_unit(gate) * np.abs(up) + np.abs(gelu) * bf16_unit(up)
    difference = np.abs(out - expected)
    assert np.all(difference <= flip + bf16_unit(np.maximum(np.abs(out), np.abs(expected))))
    assert np.mean(difference == 0) > 0.99


@pytest.mark.parametrize(
    "rows, tiling",
    [
        (968, Tiling()), (969, Tiling()), (300, Tiling()), (968, Tiling(cluster=2)), (969, Tiling(cluster=2)),
        (968, Tiling(delay=1)),
    ],
)
def test_the_kernel_lowers_for_hopper_at_pi05_width(rows, tiling):
    """The kernel lowered for CUDA on the CPU (Mosaic GPU's layout inference and shared-memory
    budget) for pi0.5's prefill of 968 tokens and for row counts that are not a multiple of 8,
    which failed layout inference before the rows were padded to one, alone and in clusters."""
    x = jax.ShapeDtypeStruct((rows, 2048), jnp.bfloat16)
    stack = jax.ShapeDtypeStruct((18, 2048, 32768), jnp.bfloat16)
    lowered = jax.jit(lambda x, stack: geglu_gemm(x, stack, 3, tiling=tiling)).trace(x, stack)
    assert "mosaic_gpu" in lowered.lower(lowering_platforms=("cuda",)).as_text()


def test_kernel_path_gives_a_float32_stack_the_bfloat16_stacks_values():
    """A float32 stack's layer, converted alone for the kernel, gives what the bfloat16 stack
    gives, bit for bit."""
    config = GemmaConfig(width=128, depth=3, mlp_dim=128, num_heads=2, num_kv_heads=1, head_dim=64)
    mlp = FeedForward(config, rngs=nnx.Rngs(0))
    mlp.linear = nnx.Param(mlp.linear[1].astype(jnp.bfloat16))
    mlp.geglu_tiling = Tiling(programs=2)
    stack = (0.1 * jax.random.normal(jax.random.key(1), (3, 128, 256))).astype(jnp.bfloat16)
    x = jax.random.normal(jax.random.key(2), (1, 5, 128)).astype(jnp.bfloat16)
    with interpreted():
        from_f32 = mlp(x, (stack.astype(jnp.float32), 1))
        from_bf16 = mlp(x, (stack, 1))
    np.testing.assert_array_equal(np.asarray(from_f32.astype(jnp.float32)), np.asarray(from_bf16.astype(jnp.float32)))


def test_cublas_geglu_prefill_is_cublas_within_bf16_drift(model):
    """The fixture's prefill in bfloat16 with the kernel (interpreted; each layer read in the
    stack in place) against the same prefill without it:
    the masks equal, layer 0's keys and values (before any MLP) bit for bit, and the layers
    after it within the bf16 drift that the MLP's rounding starts (on this fixture at most 3
    units at the cache's largest values, 0.6% of its mean; on an H100 at pi0.5 size, 0.098 in
    values up to 4.7)."""
    graphdef, state = nnx.split(model)
    model = nnx.merge(graphdef, jax.tree.map(lambda a: a.astype(jnp.bfloat16), state))  # as served
    config = RollingConfig(10, 1)
    plain = RollingPolicy(model, config, "serving", prefill_gemms="cublas")
    served = use_geglu_kernel(to_serving_layout(nnx.merge(*nnx.split(model))), Tiling(programs=2))
    kernel = RollingPolicy(served, config, "stacked", prefill_gemms="cublas_geglu")
    obs = random_observation(model.config, 3)
    expected = plain.encode_context(plain.params, obs)
    with interpreted():
        context = jax.block_until_ready(kernel.encode_context(kernel.params, obs))
    assert jax.tree.structure(context) == jax.tree.structure(expected)
    (cache, mask), (expected_cache, expected_mask) = (jax.tree.leaves(c) for c in (context, expected))
    np.testing.assert_array_equal(np.asarray(mask), np.asarray(expected_mask))
    cache, expected_cache = (np.asarray(c.astype(jnp.float32)) for c in (cache, expected_cache))
    assert cache.shape[0] == model.config.vlm.depth  # [layers, ...]
    np.testing.assert_array_equal(cache[0], expected_cache[0])
    difference = np.abs(cache - expected_cache)
    assert difference.max() <= 4 * bf16_unit(np.abs(expected_cache).max())
    assert difference.mean() < 0.01 * np.abs(expected_cache).mean()
