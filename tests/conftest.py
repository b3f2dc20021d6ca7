"""Shared test fixtures: the openpi reference data lives in ../shared/fixtures."""

import os
import pathlib
import shutil
import tempfile

import numpy as np
import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
FIXTURES = pathlib.Path(os.environ.get("RAVEL_FIXTURES", REPO_ROOT.parent / "shared" / "fixtures"))
PI05_DUMMY = FIXTURES / "openpi_pi05_dummy"


def pytest_configure(config):
    """One XLA compilation cache for the run, which the benchmark and training subprocesses
    inherit: many tests compile the same expert rollouts and fixture-size functions in other
    processes or closures, and on CI's two cores compiling is most of the suite's time. The
    cache starts empty and is removed at the end, so every run compiles everything once; set
    JAX_COMPILATION_CACHE_DIR to keep one across runs instead."""
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        config._ravel_xla_cache = tempfile.mkdtemp(prefix="ravel_xla_cache_")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = config._ravel_xla_cache
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")


def pytest_unconfigure(config):
    cache = getattr(config, "_ravel_xla_cache", None)
    if cache is not None:
        shutil.rmtree(cache, ignore_errors=True)


@pytest.fixture(scope="session")
def fixture_dir() -> pathlib.Path:
    if not PI05_DUMMY.is_dir():
        raise FileNotFoundError(
            f"openpi fixture not found at {PI05_DUMMY}; set RAVEL_FIXTURES to the folder that holds it"
        )
    return PI05_DUMMY


@pytest.fixture(scope="session")
def reference(fixture_dir) -> dict[str, np.ndarray]:
    with np.load(fixture_dir / "reference.npz") as data:
        return {key: data[key] for key in data.files}


@pytest.fixture(scope="session")
def random_model():
    """random_model(config, scale=0.05): `config`'s model with every parameter random, the
    zero-initialised ones (adaRMS, the offset encoder, FOP gates) too, so that a misplaced row,
    column or modulation shows in the outputs."""
    import jax
    from flax import nnx

    def build(config, scale: float = 0.05):
        graphdef, state = nnx.split(config.create(nnx.Rngs(11)))
        leaves, treedef = jax.tree.flatten(state)
        keys = jax.random.split(jax.random.key(12), len(leaves))
        leaves = [scale * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)]
        return nnx.merge(graphdef, jax.tree.unflatten(treedef, leaves))

    return build
