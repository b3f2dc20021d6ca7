"""LeRobot v3.0 dataset layout: file paths, feature names and the meta/info.json schema.

A dataset root holds

    meta/info.json                                   codebase_version "v3.0", fps, features,
                                                     totals, chunk / file sizes, path templates
    meta/tasks.parquet                               task_index int64, task string (pandas index)
    meta/stats.json                                  per feature: min, max, mean, std, count,
                                                     q01, q10, q50, q90, q99
    meta/episodes/chunk-000/file-000.parquet         one row per episode (index ranges, video
                                                     time windows, per-episode stats)
    data/chunk-CCC/file-FFF.parquet                  one row per frame, many episodes per file
    videos/observation.images.<camera>/chunk-CCC/file-FFF.mp4   one stream per camera and file

File number n lives in chunk n // chunks_size as file n % chunks_size.
"""

from __future__ import annotations

import pathlib

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"

STATE = "observation.state"
ACTION = "action"
IMAGE_PREFIX = "observation.images."
# per-frame bookkeeping columns every v3.0 data file carries, with their dtypes
INDEX_COLUMNS = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_NAMES = ("min", "max", "mean", "std", "count", *QUANTILES)


def video_key(camera: str) -> str:
    """Feature key of camera `camera`: "scene" -> "observation.images.scene"."""
    return IMAGE_PREFIX + camera


def chunk_and_file(number: int, chunks_size: int = CHUNKS_SIZE) -> tuple[int, int]:
    """(chunk_index, file_index) of the `number`-th data or video file."""
    return number // chunks_size, number % chunks_size


def data_path(root: pathlib.Path, template: str, chunk: int, file: int) -> pathlib.Path:
    return root / template.format(chunk_index=chunk, file_index=file)


def video_path(root: pathlib.Path, template: str, key: str, chunk: int, file: int) -> pathlib.Path:
    return root / template.format(video_key=key, chunk_index=chunk, file_index=file)
