"""LeRobot v3.0 writer and torch-free reader (ravel_jax/datasets): round trip, stats, errors."""

import json
import pathlib

import numpy as np
import pytest

from ravel_jax.datasets import LeRobotV3Dataset, write_dataset
from ravel_jax.datasets.layout import QUANTILES
from ravel_jax.errors import DatasetError

FPS = 25
LENGTHS = (7, 5, 12)
TASKS = ("pick up the red ball", "catch the cube")


def synthetic_episodes(lengths=LENGTHS, seed=0) -> list[dict]:
    """Noise everywhere (the hardest input for a video codec); odd image sizes on one camera."""
    rng = np.random.default_rng(seed)
    return [{
        "state": rng.standard_normal((t, 5)).astype(np.float32),
        "action": (rng.standard_normal((t, 4)) * 10).astype(np.float32),
        "images": {"scene": rng.integers(0, 256, (t, 17, 23, 3), dtype=np.uint8),
                   "wrist": rng.integers(0, 256, (t, 8, 10, 3), dtype=np.uint8)},
        "task": TASKS[i % 2],
    } for i, t in enumerate(lengths)]


@pytest.fixture(scope="module")
def episodes() -> list[dict]:
    return synthetic_episodes()


@pytest.fixture(scope="module")
def root(tmp_path_factory, episodes) -> pathlib.Path:
    # two episodes per file: episodes 0, 1 in file-000 and episode 2 in file-001
    return write_dataset(tmp_path_factory.mktemp("ds") / "demo", episodes, fps=FPS,
                         episodes_per_file=2, progress=False)


def test_layout_and_info(root):
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    videos = [f"videos/observation.images.{c}/chunk-000/file-00{n}.mp4"
              for c in ("scene", "wrist") for n in (0, 1)]
    assert files == sorted([
        "data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet",
        "meta/episodes/chunk-000/file-000.parquet", "meta/info.json", "meta/stats.json",
        "meta/tasks.parquet", *videos])
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 24, 2)
    assert info["features"]["observation.state"]["shape"] == [5]
    assert info["features"]["action"]["shape"] == [4]
    assert info["features"]["observation.images.scene"]["shape"] == [17, 23, 3]
    assert info["features"]["observation.images.wrist"]["info"]["video.codec"] == "h264"
    assert info["splits"] == {"train": "0:3"}


def test_episodes_read_back_exactly(root, episodes):
    dataset = LeRobotV3Dataset(root)
    assert (dataset.num_episodes, dataset.num_frames, len(dataset)) == (3, 24, 24)
    assert dataset.cameras == ("scene", "wrist") and dataset.tasks == list(TASKS)
    assert (dataset.fps, dataset.state_size, dataset.action_size) == (FPS, 5, 4)
    start = 0
    for i, want in enumerate(episodes):
        got = dataset.episode(i)
        t = len(want["state"])
        assert got["state"].dtype == np.float32 and np.array_equal(got["state"], want["state"])
        assert np.array_equal(got["action"], want["action"])
        for camera, frames in want["images"].items():
            assert got["images"][camera].dtype == np.uint8
            assert np.array_equal(got["images"][camera], frames), f"episode {i} {camera}"
        assert got["task"] == want["task"] and got["episode_index"] == i
        assert np.array_equal(got["frame_index"], np.arange(t))
        assert np.array_equal(got["index"], start + np.arange(t))
        assert np.array_equal(got["timestamp"], (np.arange(t) / FPS).astype(np.float32))
        start += t


@pytest.mark.parametrize("index", [0, 6, 7, 11, 12, 23])  # first / last frames around files
def test_random_frame_access(root, episodes, index):
    dataset = LeRobotV3Dataset(root)
    ends = np.cumsum(LENGTHS)
    i = int(np.searchsorted(ends, index, side="right"))
    t = index - (ends[i] - LENGTHS[i])
    got = dataset.frame(index)
    assert (got["episode_index"], got["frame_index"], got["index"]) == (i, t, index)
    assert np.array_equal(got["state"], episodes[i]["state"][t])
    assert np.array_equal(got["action"], episodes[i]["action"][t])
    for camera, frames in episodes[i]["images"].items():
        assert np.array_equal(got["images"][camera], frames[t])
    assert got["task"] == episodes[i]["task"]


def test_frame_out_of_range_names_the_dataset(root):
    with pytest.raises(DatasetError, match="frame 24 out of range 0..23"):
        LeRobotV3Dataset(root).frame(24)


def test_stats_equal_numpy(root, episodes):
    stats = LeRobotV3Dataset(root).stats
    for key, name in (("observation.state", "state"), ("action", "action")):
        x = np.concatenate([e[name] for e in episodes]).astype(np.float64)
        assert np.array_equal(stats[key]["mean"], x.mean(0))
        assert np.array_equal(stats[key]["std"], x.std(0))
        assert np.array_equal(stats[key]["min"], x.min(0))
        assert np.array_equal(stats[key]["max"], x.max(0))
        assert np.array_equal(stats[key]["count"], [24])
        for q_name, q in QUANTILES.items():
            assert np.array_equal(stats[key][q_name], np.quantile(x, q, axis=0)), (key, q_name)
        assert np.all(stats[key]["q01"] < stats[key]["q99"])
    assert np.array_equal(stats["frame_index"]["max"], [11])
    assert np.array_equal(stats["index"]["mean"], [11.5])
    for camera in ("scene", "wrist"):
        frames = np.concatenate([e["images"][camera] for e in episodes]) / 255.0
        s = stats[f"observation.images.{camera}"]
        assert s["mean"].shape == (3, 1, 1)
        for c in range(3):
            pixels = frames[..., c].ravel()
            np.testing.assert_allclose(s["mean"][c, 0, 0], pixels.mean(), rtol=0, atol=1e-12)
            np.testing.assert_allclose(s["std"][c, 0, 0], pixels.std(), rtol=0, atol=1e-12)
            assert s["min"][c, 0, 0] == pixels.min() and s["max"][c, 0, 0] == pixels.max()
            for q_name, q in QUANTILES.items():
                np.testing.assert_allclose(s[q_name][c, 0, 0], np.quantile(pixels, q),
                                           rtol=0, atol=1e-12, err_msg=f"{camera} {q_name}")


def _small(tmp_path: pathlib.Path) -> pathlib.Path:
    return write_dataset(tmp_path / "copy", synthetic_episodes((4, 3)), fps=FPS, progress=False)


@pytest.mark.parametrize("name", ["meta/info.json", "meta/tasks.parquet", "meta/stats.json"])
def test_missing_meta_file_names_it(tmp_path, name):
    copy = _small(tmp_path)
    (copy / name).unlink()
    with pytest.raises(DatasetError, match=f"{copy / name}: file missing"):
        LeRobotV3Dataset(copy)


def test_missing_episodes_and_video_files_name_them(tmp_path):
    copy = _small(tmp_path)
    video = copy / "videos/observation.images.wrist/chunk-000/file-000.mp4"
    video.unlink()
    dataset = LeRobotV3Dataset(copy)  # opening needs no video; decoding one does
    with pytest.raises(DatasetError, match=f"{video}: video file missing"):
        dataset.episode(0)
    (copy / "meta/episodes/chunk-000/file-000.parquet").unlink()
    with pytest.raises(DatasetError, match="meta/episodes: no episodes parquet files"):
        LeRobotV3Dataset(copy)


def test_wrong_feature_shape_names_file_and_key(tmp_path):
    copy = _small(tmp_path)
    info_path = copy / "meta/info.json"
    info = json.loads(info_path.read_text())
    info["features"]["observation.state"]["shape"] = [6]
    info_path.write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"data/chunk-000/file-000.parquet: column "
                       r"'observation.state' row 0 has shape \(5,\), info.json says \(6,\)"):
        LeRobotV3Dataset(copy).episode(0)
    info["features"]["observation.state"]["shape"] = [5]
    info["features"]["observation.images.scene"]["shape"] = [16, 23, 3]
    info_path.write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"file-000.mp4: frames are \(17, 23, 3\), info.json "
                       r"feature 'observation.images.scene' says \(16, 23, 3\)"):
        LeRobotV3Dataset(copy).episode(0)


def test_writer_rejects_mismatched_episode_and_leaves_nothing(tmp_path):
    episodes = synthetic_episodes((4, 3))
    episodes[1]["state"] = np.zeros((3, 6), np.float32)
    with pytest.raises(DatasetError, match=r"episode 1: feature shapes .*'state': \(6,\)"):
        write_dataset(tmp_path / "bad", episodes, fps=FPS, progress=False)
    assert list(tmp_path.iterdir()) == []  # neither the dataset nor its staging directory
    episodes = synthetic_episodes((4, 3))
    episodes[0]["action"] = episodes[0]["action"].astype(np.float64)
    with pytest.raises(DatasetError, match=r"episode 0 'action': expected float32 \[4, ...\]"):
        write_dataset(tmp_path / "bad", episodes, fps=FPS, progress=False)


def test_writer_refuses_to_overwrite_unless_asked(tmp_path):
    first = write_dataset(tmp_path / "d", synthetic_episodes((3,)), fps=FPS, progress=False)
    with pytest.raises(DatasetError, match="already exists"):
        write_dataset(first, synthetic_episodes((5,)), fps=FPS, progress=False)
    write_dataset(first, synthetic_episodes((5,), seed=1), fps=FPS, overwrite=True,
                  progress=False)
    dataset = LeRobotV3Dataset(first)
    assert dataset.num_frames == 5
    assert np.array_equal(dataset.episode(0)["state"], synthetic_episodes((5,), seed=1)[0]["state"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]
