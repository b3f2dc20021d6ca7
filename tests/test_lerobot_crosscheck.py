"""Cross-check of our PyTorch export against LeRobot's PI05Policy (lerobot 0.6.1), an
implementation we did not write.

LeRobot lives in its own Python 3.12 venv ($LEROBOT_VENV, default .venv-lerobot, made by
.ci/setup_lerobot_venv.sh): it pins numpy and transformers below what the JAX side uses. The
worker (tests/lerobot_crosscheck_worker.py) builds PI05Policy at the fixture's sizes, loads our
files with `strict=True` (LeRobot layout into PI05Policy, also through `from_pretrained`; openpi
layout into the bare PI05Pytorch) and samples 10 Euler steps from the fixture's noise in float32.
Both are compared with openpi's own JAX output (`f32_actions_10steps`) and with our NNX model
run on the checkpoint brought back from LeRobot's layout (JAX -> LeRobot -> JAX). Without the
venv the tests skip, except under CI=true, where they fail.
"""

import os
import pathlib
import subprocess

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ravel_jax.checkpoints import openpi, pytorch
from ravel_jax.config import fixture_config
from ravel_jax.models.pi0 import model_from_params
from ravel_jax.observation import Observation

REPO = pathlib.Path(__file__).resolve().parents[1]
WORKER = REPO / "tests" / "lerobot_crosscheck_worker.py"
TOLERANCE = 1e-4


def _lerobot_python() -> pathlib.Path:
    venv = pathlib.Path(os.environ.get("LEROBOT_VENV", REPO / ".venv-lerobot"))
    python = venv / "bin" / "python"
    if python.is_file():
        return python
    reason = f"LeRobot venv not found at {venv} (create it with .ci/setup_lerobot_venv.sh or set LEROBOT_VENV)"
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI=true: {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> pathlib.Path:
    return tmp_path_factory.mktemp("lerobot")


@pytest.fixture(scope="module")
def lerobot_actions(fixture_dir, root) -> dict[str, np.ndarray]:
    python = _lerobot_python()
    ckpt = fixture_dir / "checkpoint"
    lerobot_dir = pytorch.export_checkpoint(ckpt, root / "lerobot", lerobot=True, action_horizon=10, progress=False)
    openpi_dir = pytorch.export_checkpoint(ckpt, root / "openpi", action_horizon=10, progress=False)
    out = root / "actions.npz"
    run = subprocess.run(
        [str(python), str(WORKER), str(lerobot_dir), str(openpi_dir), str(fixture_dir / "reference.npz"), str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, f"LeRobot worker failed:\n{run.stdout[-4000:]}\n{run.stderr[-4000:]}"
    with np.load(out) as data:
        return {key: data[key] for key in data.files}


@pytest.mark.parametrize("loaded", ["actions_policy", "actions_pretrained", "actions_openpi_layout"])
def test_lerobot_loads_export_strictly_and_matches_jax(lerobot_actions, reference, loaded):
    actions = lerobot_actions[loaded]
    want = reference["f32_actions_10steps"]  # openpi's JAX model on the fixture, float32
    assert actions.shape == want.shape == (2, 10, 32)
    error = float(np.abs(actions - want).max())
    assert error < TOLERANCE, f"{loaded}: max |LeRobot - openpi JAX| = {error:.3g}"
    # the three loads hold the same weights, so they compute the same actions
    assert np.array_equal(actions, lerobot_actions["actions_policy"])


def test_lerobot_matches_openpi_pytorch_on_the_fixture(lerobot_actions, fixture_dir):
    with np.load(fixture_dir / "reference_pytorch.npz") as data:
        openpi_torch = data["torch_f32_actions_10steps"]
    error = float(np.abs(lerobot_actions["actions_policy"] - openpi_torch).max())
    assert error < TOLERANCE, f"max |LeRobot - openpi PyTorch| = {error:.3g}"


def test_lerobot_matches_our_model_on_the_round_tripped_checkpoint(lerobot_actions, root, reference):
    back = pytorch.import_checkpoint(root / "lerobot", root / "back", progress=False)
    config = fixture_config(dtype="float32")
    model = model_from_params(config, openpi.read_params(back / "params", progress=False))
    obs = Observation.from_dict(
        {
            "image": {k: reference[f"image_{k}"] for k in config.image_keys},
            "image_mask": {k: reference[f"image_mask_{k}"] for k in config.image_keys},
            "state": reference["state"],
            "tokenized_prompt": reference["tokenized_prompt"],
            "tokenized_prompt_mask": reference["tokenized_prompt_mask"],
        }
    )
    noise = jnp.asarray(reference["sample_noise"])
    ours = np.asarray(nnx.jit(lambda m: m.sample_actions(None, obs, num_steps=10, noise=noise))(model))
    error = float(np.abs(lerobot_actions["actions_policy"] - ours).max())
    assert error < TOLERANCE, f"max |LeRobot - ravel_jax Pi0| = {error:.3g}"
