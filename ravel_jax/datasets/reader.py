"""Read a LeRobot v3.0 dataset (layout.py) into numpy with pyarrow and PyAV; no torch.

    dataset = LeRobotV3Dataset(root)
    dataset.num_episodes, dataset.num_frames, dataset.fps, dataset.cameras, dataset.tasks
    dataset.episode(i)   # whole episode i
    dataset.frame(n)     # global frame n (0 <= n < num_frames), one video seek per camera
    dataset.stats        # {feature: {stat: float64 array}} from meta/stats.json

Episode dict: "state" float32 [T, S], "action" float32 [T, A], "images" {camera: uint8
[T, H, W, 3]}, "task" str, "episode_index" int, "timestamp" float32 [T], "frame_index" int64 [T],
"index" int64 [T] (global frame numbers). A frame dict holds the same keys for one frame
(state [S], action [A], images [H, W, 3], scalars) plus "frame_index" and "index" as ints.
Cameras are named without the "observation.images." prefix. Data rows of an episode are found
by its episode_index column (dataset_from_index is global, not file-relative); its video frames
are those from from_timestamp on, frame t at from_timestamp + t / fps.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ravel_jax.datasets import layout
from ravel_jax.datasets.video import decode_frames
from ravel_jax.errors import DatasetError


class LeRobotV3Dataset:
    """A LeRobot v3.0 dataset on disk; data files are read lazily and cached as numpy."""

    def __init__(self, root: str | pathlib.Path):
        self.root = pathlib.Path(root)
        info = _read_json(self.root / layout.INFO_PATH)
        self.info = info
        for key in ("codebase_version", "fps", "features", "data_path", "total_episodes",
                    "total_frames"):
            if key not in info:
                raise DatasetError(f"{self.root / layout.INFO_PATH}: missing key '{key}'")
        if info["codebase_version"] != layout.CODEBASE_VERSION:
            raise DatasetError(f"{self.root / layout.INFO_PATH}: codebase_version "
                               f"{info['codebase_version']!r}, expected {layout.CODEBASE_VERSION!r}")
        self.fps = int(info["fps"])
        self.features = info["features"]
        for key in (layout.STATE, layout.ACTION):
            if key not in self.features or len(self.features[key]["shape"]) != 1:
                raise DatasetError(f"{self.root / layout.INFO_PATH}: feature '{key}' missing or "
                                   "not a vector")
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self.cameras = tuple(k.removeprefix(layout.IMAGE_PREFIX) for k in self.video_keys)
        if self.video_keys and "video_path" not in info:
            raise DatasetError(f"{self.root / layout.INFO_PATH}: video features but no video_path")
        tasks = _read_parquet(self.root / layout.TASKS_PATH, ("task_index", "task"))
        order = np.argsort(tasks["task_index"].to_numpy())
        if not np.array_equal(tasks["task_index"].to_numpy()[order], np.arange(len(order))):
            raise DatasetError(f"{self.root / layout.TASKS_PATH}: task_index is not 0..N-1")
        self.tasks = [tasks["task"].to_pylist()[i] for i in order]
        self._episodes = self._read_episodes()
        self.num_episodes = len(self._episodes["episode_index"])
        self.num_frames = int(self._episodes["dataset_to_index"][-1])
        if (self.num_episodes, self.num_frames) != (info["total_episodes"], info["total_frames"]):
            raise DatasetError(
                f"{self.root / layout.INFO_PATH}: total_episodes / total_frames "
                f"{info['total_episodes']} / {info['total_frames']} disagree with "
                f"{layout.EPISODES_DIR} ({self.num_episodes} / {self.num_frames})")
        self.stats = {key: {name: np.asarray(value, np.float64) for name, value in s.items()}
                      for key, s in _read_json(self.root / layout.STATS_PATH).items()}
        self._data: dict[pathlib.Path, dict[str, np.ndarray]] = {}

    def __len__(self) -> int:
        return self.num_frames

    @property
    def state_size(self) -> int:
        return int(self.features[layout.STATE]["shape"][0])

    @property
    def action_size(self) -> int:
        return int(self.features[layout.ACTION]["shape"][0])

    def episode(self, i: int) -> dict:
        """Episode `i` as numpy (see the module docstring)."""
        rows = self._episode_rows(i)
        length = int(self._episodes["length"][i])
        columns = self._data_file(i)
        out = {key: columns[key][rows] for key in ("timestamp", "frame_index", "index")}
        out["state"] = columns[layout.STATE][rows]
        out["action"] = columns[layout.ACTION][rows]
        out["images"] = {camera: self._video(i, key, 0, length)
                         for camera, key in zip(self.cameras, self.video_keys)}
        out["task"] = self.tasks[int(columns["task_index"][rows][0])]
        out["episode_index"] = i
        return out

    def frame(self, index: int) -> dict:
        """Global frame `index` as numpy (see the module docstring)."""
        if not 0 <= index < self.num_frames:
            raise DatasetError(f"{self.root}: frame {index} out of range 0..{self.num_frames - 1}")
        i = int(np.searchsorted(self._episodes["dataset_to_index"], index, side="right"))
        t = index - int(self._episodes["dataset_from_index"][i])
        row = self._episode_rows(i)[t]
        columns = self._data_file(i)
        return {
            "state": columns[layout.STATE][row], "action": columns[layout.ACTION][row],
            "images": {camera: self._video(i, key, t, 1)[0]
                       for camera, key in zip(self.cameras, self.video_keys)},
            "task": self.tasks[int(columns["task_index"][row])],
            "episode_index": i, "frame_index": t, "index": index,
            "timestamp": columns["timestamp"][row],
        }

    # -- files -------------------------------------------------------------------------------

    def _read_episodes(self) -> dict[str, np.ndarray]:
        folder = self.root / layout.EPISODES_DIR
        paths = sorted(folder.glob("chunk-*/file-*.parquet"))
        if not paths:
            raise DatasetError(f"{folder}: no episodes parquet files (chunk-*/file-*.parquet)")
        needed = ["episode_index", "length", "data/chunk_index", "data/file_index",
                  "dataset_from_index", "dataset_to_index"]
        for key in self.video_keys:
            needed += [f"videos/{key}/chunk_index", f"videos/{key}/file_index",
                       f"videos/{key}/from_timestamp"]
        tables = [_read_parquet(path, needed) for path in paths]
        table = pa.concat_tables([t.select(needed) for t in tables])
        columns = {key: table[key].to_numpy() for key in needed}
        order = np.argsort(columns["episode_index"])
        columns = {key: value[order] for key, value in columns.items()}
        if not np.array_equal(columns["episode_index"], np.arange(len(order))):
            raise DatasetError(f"{folder}: episode_index is not 0..N-1")
        ends = np.cumsum(columns["length"])
        if not (np.array_equal(columns["dataset_to_index"], ends)
                and np.array_equal(columns["dataset_from_index"], ends - columns["length"])):
            raise DatasetError(f"{folder}: dataset_from_index / dataset_to_index do not tile the "
                               "frames in episode order")
        return columns

    def _data_file(self, i: int) -> dict[str, np.ndarray]:
        if not 0 <= i < self.num_episodes:
            raise DatasetError(f"{self.root}: episode {i} out of range 0..{self.num_episodes - 1}")
        path = layout.data_path(self.root, self.info["data_path"],
                                int(self._episodes["data/chunk_index"][i]),
                                int(self._episodes["data/file_index"][i]))
        if path not in self._data:
            table = _read_parquet(path, [layout.STATE, layout.ACTION, *layout.INDEX_COLUMNS])
            columns = {key: table[key].to_numpy() for key in layout.INDEX_COLUMNS}
            for key in (layout.STATE, layout.ACTION):
                columns[key] = _vectors(path, key, table[key],
                                        int(self.features[key]["shape"][0]))
            self._data[path] = columns
        return self._data[path]

    def _episode_rows(self, i: int) -> np.ndarray:
        columns = self._data_file(i)
        rows = np.flatnonzero(columns["episode_index"] == i)
        length = int(self._episodes["length"][i])
        if not np.array_equal(columns["frame_index"][rows], np.arange(length)):
            raise DatasetError(f"{self.root}: episode {i} has {len(rows)} data rows whose "
                               f"frame_index is not 0..{length - 1}")
        return rows

    def _video(self, i: int, key: str, first: int, count: int) -> np.ndarray:
        path = layout.video_path(self.root, self.info["video_path"], key,
                                 int(self._episodes[f"videos/{key}/chunk_index"][i]),
                                 int(self._episodes[f"videos/{key}/file_index"][i]))
        start = round(float(self._episodes[f"videos/{key}/from_timestamp"][i]) * self.fps)
        frames = decode_frames(path, start + first, count, self.fps)
        want = tuple(self.features[key]["shape"])
        if frames.shape[1:] != want:
            raise DatasetError(f"{path}: frames are {frames.shape[1:]}, info.json feature "
                               f"'{key}' says {want}")
        return frames


def _read_json(path: pathlib.Path) -> dict:
    if not path.is_file():
        raise DatasetError(f"{path}: file missing")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise DatasetError(f"{path}: not valid JSON ({error})") from error


def _read_parquet(path: pathlib.Path, columns: list[str] | tuple[str, ...]) -> pa.Table:
    if not path.is_file():
        raise DatasetError(f"{path}: file missing")
    table = pq.read_table(path)
    missing = [key for key in columns if key not in table.column_names]
    if missing:
        raise DatasetError(f"{path}: missing columns {missing}")
    return table


def _vectors(path: pathlib.Path, key: str, column: pa.ChunkedArray, size: int) -> np.ndarray:
    """A list column of `size`-vectors as float32 [N, size]; DatasetError if any row differs."""
    array = column.combine_chunks()
    if not (pa.types.is_fixed_size_list(array.type) or pa.types.is_list(array.type)
            or pa.types.is_large_list(array.type)):
        raise DatasetError(f"{path}: column '{key}' is {array.type}, not a list of numbers")
    if array.type.value_type != pa.float32():
        raise DatasetError(f"{path}: column '{key}' holds {array.type.value_type}, info.json "
                           "says float32")
    lengths = array.value_lengths().to_numpy(zero_copy_only=False)
    if np.any(lengths != size):
        bad = int(np.flatnonzero(lengths != size)[0])
        raise DatasetError(f"{path}: column '{key}' row {bad} has shape ({lengths[bad]},), "
                           f"info.json says ({size},)")
    return array.flatten().to_numpy(zero_copy_only=False).reshape(-1, size)
