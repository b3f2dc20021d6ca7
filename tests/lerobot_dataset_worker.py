"""Runs inside the LeRobot 0.6.1 venv (torch, no JAX): opens a local dataset with LeRobot's own
LeRobotDataset and saves what it yields for some frames, for tests/test_datasets_lerobot.py.

    python lerobot_dataset_worker.py ROOT OUT.npz INDEX [INDEX ...]

OUT.npz holds, per requested global frame index n (in the order given):
    state [K, S] float32, action [K, A] float32, episode_index / frame_index / index [K] int64,
    timestamp [K] float32, images_<camera> [K, H, W, 3] uint8 (LeRobot gives [3, H, W]),
    tasks [K] str; plus num_episodes, num_frames, fps and stats_<feature>_<q01|q99>.
"""

import os
import sys

os.environ["HF_HUB_OFFLINE"] = "1"

import numpy as np  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402


def main() -> None:
    root, out, indices = sys.argv[1], sys.argv[2], [int(n) for n in sys.argv[3:]]
    dataset = LeRobotDataset("local/ravel-demos", root=root, video_backend="pyav",
                             return_uint8=True)
    items = [dataset[n] for n in indices]
    result = {
        "num_episodes": np.int64(dataset.num_episodes), "num_frames": np.int64(dataset.num_frames),
        "fps": np.int64(dataset.fps),
        "tasks": np.array([item["task"] for item in items]),
    }
    for key in ("observation.state", "action"):
        result[key.removeprefix("observation.")] = np.stack([item[key].numpy() for item in items])
        for name in ("q01", "q99"):
            result[f"stats_{key}_{name}"] = np.asarray(dataset.meta.stats[key][name])
    for key in ("episode_index", "frame_index", "index", "timestamp"):
        result[key] = np.stack([item[key].numpy() for item in items])
    for key in dataset.meta.video_keys:
        camera = key.removeprefix("observation.images.")
        result[f"images_{camera}"] = np.stack(
            [item[key].numpy().transpose(1, 2, 0) for item in items])
    np.savez(out, **result)


if __name__ == "__main__":
    main()
