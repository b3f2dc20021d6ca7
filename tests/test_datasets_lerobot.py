"""LeRobot's own LeRobotDataset (lerobot 0.6.1) opens a dataset written by ravel_jax.datasets
and yields the same frames as our reader.

LeRobot lives in its own venv ($LEROBOT_VENV, default .venv-lerobot, made by
.ci/setup_lerobot_venv.sh). tests/lerobot_dataset_worker.py opens the local root offline
(HF_HUB_OFFLINE=1, `root=` given) with the PyAV video backend. Our streams are lossless, so
images must match exactly, as must state, action, indices, timestamps, tasks and q01 / q99.
Without the venv the test skips, except under CI=true, where it fails.
"""

import os
import pathlib
import subprocess

import numpy as np
import pytest

from ravel_jax.datasets import LeRobotV3Dataset, write_dataset
from test_datasets import FPS, LENGTHS, synthetic_episodes

REPO = pathlib.Path(__file__).resolve().parents[1]
WORKER = REPO / "tests" / "lerobot_dataset_worker.py"
# first and last frames of each episode, across the data / video file boundary (2 per file)
INDICES = (0, 6, 7, 11, 12, 23)


def _lerobot_python() -> pathlib.Path:
    venv = pathlib.Path(os.environ.get("LEROBOT_VENV", REPO / ".venv-lerobot"))
    python = venv / "bin" / "python"
    if python.is_file():
        return python
    reason = (f"LeRobot venv not found at {venv} (create it with .ci/setup_lerobot_venv.sh or "
              "set LEROBOT_VENV)")
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI=true: {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    python = _lerobot_python()
    folder = tmp_path_factory.mktemp("lerobot_ds")
    root = write_dataset(folder / "demo", synthetic_episodes(), fps=FPS, episodes_per_file=2,
                         progress=False)
    out = folder / "lerobot.npz"
    run = subprocess.run([str(python), str(WORKER), str(root), str(out), *map(str, INDICES)],
                         capture_output=True, text=True, timeout=110)
    assert run.returncode == 0, f"LeRobot worker failed:\n{run.stdout[-3000:]}\n{run.stderr[-3000:]}"
    with np.load(out) as data:
        return root, {key: data[key] for key in data.files}


def test_lerobot_opens_our_dataset(written):
    _, lerobot = written
    assert (int(lerobot["num_episodes"]), int(lerobot["num_frames"]), int(lerobot["fps"])) == (
        len(LENGTHS), sum(LENGTHS), FPS)


def test_lerobot_yields_our_frames(written):
    root, lerobot = written
    ours = LeRobotV3Dataset(root)
    for k, index in enumerate(INDICES):
        frame = ours.frame(index)
        assert np.array_equal(lerobot["state"][k], frame["state"]), index
        assert np.array_equal(lerobot["action"][k], frame["action"]), index
        assert (lerobot["episode_index"][k], lerobot["frame_index"][k], lerobot["index"][k]) == (
            frame["episode_index"], frame["frame_index"], index)
        assert lerobot["timestamp"][k] == frame["timestamp"]
        assert lerobot["tasks"][k] == frame["task"]
        for camera in ours.cameras:
            got = lerobot[f"images_{camera}"][k]
            assert got.dtype == np.uint8 and got.shape == frame["images"][camera].shape
            assert np.array_equal(got, frame["images"][camera]), (index, camera)


def test_lerobot_reads_our_quantiles(written):
    root, lerobot = written
    stats = LeRobotV3Dataset(root).stats
    for key in ("observation.state", "action"):
        for name in ("q01", "q99"):
            assert np.array_equal(lerobot[f"stats_{key}_{name}"], stats[key][name])
