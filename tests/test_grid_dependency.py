"""grid_dependency: the Pallas kernels' programs let the next kernel launch (PDL) when
EARLY_RELEASE is set, in every kernel of a pallas_layers cached call and only in compiled ones.

The kernels are traced here, not run: a compiled kernel's release is inline PTX, and the
CPU's interpreter runs none (benchmarks/count_kernels.py --grid-dependency reads it in the
compiled PTX, with the CUDA plugin and no GPU).
"""

import jax
import jax.numpy as jnp
import pytest

from ravel_jax.models import grid_dependency
from ravel_jax.models.decode_attention import decode_attention_qkv
from ravel_jax.models.decode_gemms import Rope, Tiling, matmul_residual, norm_matmul, split_counters

ROWS, WIDTH, LAYERS = 10, 64, 2


def kernel_jaxprs(fn, *args) -> list[str]:
    """The text of every Pallas kernel body that `fn(*args)` traces."""
    closed = jax.make_jaxpr(fn)(*args)
    bodies = []

    def visit(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "pallas_call":
                bodies.append(str(eqn.params["jaxpr"]))
                continue
            for value in eqn.params.values():  # the bodies of jit, custom_jvp and the like
                inner = getattr(value, "jaxpr", value)
                if hasattr(inner, "eqns"):
                    visit(inner)

    visit(closed.jaxpr)
    return bodies


def layer_products(interpret):
    """A layer's four product kinds and its attention, as pallas_layers calls them."""
    x = jnp.ones((ROWS, WIDTH), jnp.float32)
    mod = jnp.zeros((LAYERS, ROWS, 3 * WIDTH), jnp.float32)
    counters = split_counters()

    def call(x, mod):
        rope = Rope(jnp.arange(ROWS, dtype=jnp.int32), head_dim=32, q_heads=2, k_heads=1)
        qkv = norm_matmul(x, mod, jnp.ones((LAYERS, WIDTH, 128)), 0, rope=rope, interpret=interpret)
        up = norm_matmul(x, mod, jnp.ones((LAYERS, WIDTH, 256)), 0, geglu=True, interpret=interpret)
        down, _ = matmul_residual(
            up, jnp.ones((LAYERS, 128, WIDTH)), x, mod, 0, tiling=Tiling(splits=2), counters=counters,
            interpret=interpret,
        )
        cache = jnp.ones((LAYERS, 1, 2, 32, 1, 32), jnp.float32)
        mask = jnp.ones((1, ROWS, 32 + ROWS), bool)
        attended = decode_attention_qkv(qkv.reshape(1, ROWS, 128), cache, 0, mask, 2, interpret=interpret)
        return qkv, down, attended

    return call, (x, mod)


@pytest.fixture
def early_release(monkeypatch):
    monkeypatch.setattr(grid_dependency, "EARLY_RELEASE", True)


def test_every_compiled_kernel_releases_its_dependents(early_release):
    call, args = layer_products(interpret=False)
    bodies = kernel_jaxprs(call, *args)
    # q/k/v with RoPE, GeGLU, the split-K down product, the attention and its join
    assert len(bodies) == 5
    assert all("griddepcontrol.launch_dependents" in body for body in bodies)


def test_no_release_when_off_or_interpreted(monkeypatch, early_release):
    call, args = layer_products(interpret=True)
    assert not any("launch_dependents" in body for body in kernel_jaxprs(call, *args))
    monkeypatch.setattr(grid_dependency, "EARLY_RELEASE", False)
    call, args = layer_products(interpret=False)
    bodies = kernel_jaxprs(call, *args)
    assert len(bodies) == 5 and not any("launch_dependents" in body for body in bodies)

