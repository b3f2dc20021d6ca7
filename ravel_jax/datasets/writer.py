"""Write episodes as a LeRobot v3.0 dataset (layout in layout.py), atomically.

An episode is a dict:
    "state"   float32 [T, S]           -> data column observation.state
    "action"  float32 [T, A]           -> data column action
    "images"  {camera: uint8 [T, H, W, 3]}  -> videos/observation.images.<camera>/...mp4
    "task"    str                      -> meta/tasks.parquet, data column task_index
Every episode must have the same S, A, cameras and image sizes as the first. Episodes are
numbered in order; frame t of an episode has timestamp t / fps. Data and video files roll over
after `episodes_per_file` episodes (an episode never spans two files). Everything is written to
a temporary directory beside `root`, which is renamed to `root` once complete.
"""

from __future__ import annotations

import json
import pathlib
import shutil
import tempfile
from collections.abc import Iterable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from ravel_jax.datasets import layout
from ravel_jax.datasets.stats import image_stats, pixel_histogram, vector_stats
from ravel_jax.datasets.video import VideoEncoder, video_info
from ravel_jax.errors import DatasetError


def write_dataset(root: str | pathlib.Path, episodes: Iterable[dict], *, fps: int,
                  robot_type: str | None = None, episodes_per_file: int = 1000,
                  overwrite: bool = False, progress: bool = True,
                  total: int | None = None) -> pathlib.Path:
    """Write `episodes` (see the module docstring) under `root`; returns `root`.

    `total` (the number of episodes, if known) sizes the progress bar.

    Raises DatasetError if `root` exists and `overwrite` is False, if no episode is given, or
    if an episode's arrays do not match the first episode's feature shapes.
    """
    root = pathlib.Path(root)
    if root.exists() and not overwrite:
        raise DatasetError(f"{root}: already exists (pass overwrite=True to replace it)")
    if fps <= 0 or episodes_per_file <= 0:
        raise DatasetError(f"{root}: fps ({fps}) and episodes_per_file ({episodes_per_file}) "
                           "must be positive")
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = pathlib.Path(tempfile.mkdtemp(prefix=f".{root.name}.", dir=root.parent))
    try:
        _Writer(staging, fps, robot_type, episodes_per_file).write(
            tqdm(episodes, desc=f"writing {root.name}", unit="episode", total=total,
                 disable=not progress))
        if root.exists():
            shutil.rmtree(root)
        staging.rename(root)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return root


class _Writer:
    """Streams episodes into data / video files of one staging directory."""

    def __init__(self, root: pathlib.Path, fps: int, robot_type: str | None,
                 episodes_per_file: int):
        self.root = root
        self.fps = fps
        self.robot_type = robot_type
        self.episodes_per_file = episodes_per_file
        self.shapes: dict | None = None
        self.tasks: dict[str, int] = {}
        self.rows: list[dict] = []  # episodes metadata
        self.state: list[np.ndarray] = []
        self.action: list[np.ndarray] = []
        self.task_index: list[np.ndarray] = []
        self.histograms: dict[str, np.ndarray] = {}
        self.file_rows: list[dict[str, np.ndarray]] = []  # frame columns of the open data file
        self.encoders: dict[str, VideoEncoder] = {}
        self.file_number = 0
        self.frames = 0

    def write(self, episodes: Iterable[dict]) -> None:
        for episode in episodes:
            self._add(episode)
        if not self.rows:
            raise DatasetError(f"{self.root}: no episodes to write")
        self._close_file()
        self._write_meta()

    # -- episodes ----------------------------------------------------------------------------

    def _check(self, number: int, episode: dict) -> tuple[np.ndarray, np.ndarray, dict, str]:
        missing = {"state", "action", "images", "task"} - set(episode)
        if missing:
            raise DatasetError(f"episode {number}: missing keys {sorted(missing)}")
        state, action = np.asarray(episode["state"]), np.asarray(episode["action"])
        images, task = dict(episode["images"]), episode["task"]
        length = state.shape[0] if state.ndim == 2 else -1
        shapes = {"state": state.shape[1:], "action": action.shape[1:],
                  "images": {c: np.shape(v)[1:] for c, v in sorted(images.items())}}
        if self.shapes is None:
            if length < 1 or action.ndim != 2 or any(len(s) != 3 or s[2] != 3
                                                     for s in shapes["images"].values()):
                raise DatasetError(
                    f"episode {number}: need state [T, S], action [T, A] and images [T, H, W, 3]"
                    f" with T >= 1; got state {state.shape}, action {action.shape}, images "
                    f"{ {c: np.shape(v) for c, v in images.items()} }")
            self.shapes = shapes
        if shapes != self.shapes:
            raise DatasetError(f"episode {number}: feature shapes {shapes} differ from the first "
                               f"episode's {self.shapes}")
        for key, value in [("state", state), ("action", action)]:
            if value.shape[0] != length or value.dtype != np.float32:
                raise DatasetError(f"episode {number} '{key}': expected float32 [{length}, ...], "
                                   f"got {value.dtype} {value.shape}")
        for camera, frames in images.items():
            if np.shape(frames)[0] != length or np.asarray(frames).dtype != np.uint8:
                raise DatasetError(f"episode {number} image '{camera}': expected uint8 "
                                   f"[{length}, H, W, 3], got {np.asarray(frames).dtype} "
                                   f"{np.shape(frames)}")
        if not isinstance(task, str) or not task:
            raise DatasetError(f"episode {number}: task must be a non-empty string, got {task!r}")
        return state, action, {c: np.asarray(v) for c, v in images.items()}, task

    def _add(self, episode: dict) -> None:
        number = len(self.rows)
        state, action, images, task = self._check(number, episode)
        if number and number % self.episodes_per_file == 0:
            self._close_file()
            self.file_number += 1
        length = state.shape[0]
        task_index = self.tasks.setdefault(task, len(self.tasks))
        chunk, file = layout.chunk_and_file(self.file_number)
        frame_index = np.arange(length, dtype=np.int64)
        columns = {
            layout.STATE: state, layout.ACTION: action,
            "timestamp": (frame_index / self.fps).astype(np.float32),
            "frame_index": frame_index,
            "episode_index": np.full(length, number, np.int64),
            "index": self.frames + frame_index,
            "task_index": np.full(length, task_index, np.int64),
        }
        self.file_rows.append(columns)
        row = {"episode_index": number, "tasks": [task], "length": length,
               "data/chunk_index": chunk, "data/file_index": file,
               "dataset_from_index": self.frames, "dataset_to_index": self.frames + length}
        episode_stats = {key: vector_stats(value.reshape(length, -1))
                         for key, value in columns.items()}
        for camera, frames in images.items():
            key = layout.video_key(camera)
            encoder = self.encoders.get(key)
            if encoder is None:
                encoder = self.encoders[key] = VideoEncoder(
                    layout.video_path(self.root, layout.VIDEO_PATH, key, chunk, file),
                    frames.shape[1], frames.shape[2], self.fps)
            start = encoder.frames
            encoder.append(frames)
            row[f"videos/{key}/chunk_index"] = chunk
            row[f"videos/{key}/file_index"] = file
            row[f"videos/{key}/from_timestamp"] = start / self.fps
            row[f"videos/{key}/to_timestamp"] = (start + length) / self.fps
            histogram = pixel_histogram(frames)
            self.histograms[key] = self.histograms.get(key, 0) + histogram
            episode_stats[key] = image_stats(histogram, length)
        for key, stats in episode_stats.items():
            for name, value in stats.items():
                row[f"stats/{key}/{name}"] = value.tolist()
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        self.rows.append(row)
        self.state.append(state)
        self.action.append(action)
        self.task_index.append(columns["task_index"])
        self.frames += length

    def _close_file(self) -> None:
        for encoder in self.encoders.values():
            encoder.close()
        self.encoders = {}
        chunk, file = layout.chunk_and_file(self.file_number)
        path = layout.data_path(self.root, layout.DATA_PATH, chunk, file)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {}
        for key in self.file_rows[0]:
            value = np.concatenate([rows[key] for rows in self.file_rows])
            arrays[key] = (_fixed_size_list(value) if value.ndim == 2 else pa.array(value))
        pq.write_table(pa.table(arrays), path)
        self.file_rows = []

    # -- metadata ----------------------------------------------------------------------------

    def _features(self) -> dict:
        features = {
            layout.STATE: {"dtype": "float32", "shape": list(self.shapes["state"]), "names": None},
            layout.ACTION: {"dtype": "float32", "shape": list(self.shapes["action"]),
                            "names": None},
        }
        for camera, (height, width, _) in self.shapes["images"].items():
            features[layout.video_key(camera)] = {
                "dtype": "video", "shape": [height, width, 3],
                "names": ["height", "width", "channels"],
                "info": video_info(height, width, self.fps),
            }
        for key, dtype in layout.INDEX_COLUMNS.items():
            features[key] = {"dtype": dtype, "shape": [1], "names": None}
        return features

    def _write_meta(self) -> None:
        (self.root / layout.EPISODES_PATH).parent.mkdir(parents=True, exist_ok=True)
        info = {
            "codebase_version": layout.CODEBASE_VERSION, "fps": self.fps,
            "features": self._features(),
            "total_episodes": len(self.rows), "total_frames": self.frames,
            "total_tasks": len(self.tasks), "chunks_size": layout.CHUNKS_SIZE,
            "data_files_size_in_mb": layout.DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": layout.VIDEO_FILES_SIZE_IN_MB,
            "data_path": layout.DATA_PATH, "video_path": layout.VIDEO_PATH,
            "robot_type": self.robot_type, "splits": {"train": f"0:{len(self.rows)}"},
        }
        _write_json(self.root / layout.INFO_PATH, info)
        pq.write_table(pa.Table.from_pylist(self.rows), self.root / layout.EPISODES_PATH)
        _write_tasks(self.root / layout.TASKS_PATH, list(self.tasks))
        frame_index = np.concatenate([np.arange(r["length"]) for r in self.rows])
        episode_index = np.concatenate([np.full(r["length"], r["episode_index"])
                                        for r in self.rows])
        columns = {
            layout.STATE: np.concatenate(self.state), layout.ACTION: np.concatenate(self.action),
            "timestamp": (frame_index / self.fps).astype(np.float32), "frame_index": frame_index,
            "episode_index": episode_index, "index": np.arange(self.frames),
            "task_index": np.concatenate(self.task_index),
        }
        stats = {key: vector_stats(value.reshape(self.frames, -1))
                 for key, value in columns.items()}
        for key, histogram in self.histograms.items():
            stats[key] = image_stats(histogram, self.frames)
        _write_json(self.root / layout.STATS_PATH,
                    {key: {name: value.tolist() for name, value in s.items()}
                     for key, s in stats.items()})


def _fixed_size_list(value: np.ndarray) -> pa.FixedSizeListArray:
    """[N, D] float32 -> fixed_size_list<float>[D], the type LeRobot writes for vectors."""
    return pa.FixedSizeListArray.from_arrays(pa.array(value.ravel()), value.shape[1])


def _write_tasks(path: pathlib.Path, tasks: list[str]) -> None:
    """meta/tasks.parquet: columns task_index, task, with pandas metadata marking `task` as the
    index (LeRobot reads the file with pandas and looks tasks up by that index)."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "task": pa.array(tasks, pa.string())})
    pandas = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.3.3",
    }
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas)}), path)


def _write_json(path: pathlib.Path, value: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=4) + "\n")
