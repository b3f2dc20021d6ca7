"""Lossless camera streams: H.264 RGB (libx264rgb, crf 0, rgb24) in mp4, through PyAV.

Frames are uint8 [H, W, 3] RGB. The encoder works in RGB, so with crf 0 every pixel decodes
back bit-exactly (no YUV conversion, no chroma subsampling). Frame n of a file has
pts = n / fps; a keyframe every `GOP` frames and no B-frames keep seeking cheap.
"""

from __future__ import annotations

import fractions
import pathlib

import av
import numpy as np

from ravel_jax.errors import DatasetError

CODEC = "libx264rgb"
CODEC_NAME = "h264"
PIX_FMT = "rgb24"
CRF = 0
PRESET = "ultrafast"
GOP = 10


def video_info(height: int, width: int, fps: int) -> dict:
    """The `info` block of a video feature in meta/info.json for streams written here."""
    return {
        "video.height": height, "video.width": width, "video.codec": CODEC_NAME,
        "video.pix_fmt": PIX_FMT, "video.fps": fps, "video.channels": 3, "has_audio": False,
        "video.g": GOP, "video.crf": CRF, "video.preset": PRESET, "is_depth_map": False,
    }


class VideoEncoder:
    """Appends uint8 [T, H, W, 3] frame blocks to one mp4 file; `close()` finishes the file."""

    def __init__(self, path: pathlib.Path, height: int, width: int, fps: int):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.shape = (height, width, 3)
        self.frames = 0
        self._time_base = fractions.Fraction(1, fps)
        self._container = av.open(str(path), "w", format="mp4")
        self._stream = self._container.add_stream(CODEC, rate=fps)
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = PIX_FMT
        self._stream.options = {"crf": str(CRF), "preset": PRESET, "g": str(GOP), "bf": "0"}

    def append(self, frames: np.ndarray) -> None:
        if frames.dtype != np.uint8 or frames.shape[1:] != self.shape:
            raise DatasetError(f"{self.path}: frames must be uint8 [T, {self.shape[0]}, "
                               f"{self.shape[1]}, 3], got {frames.dtype} {frames.shape}")
        for image in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format=PIX_FMT)
            frame.pts = self.frames
            frame.time_base = self._time_base
            self._container.mux(self._stream.encode(frame))
            self.frames += 1

    def close(self) -> None:
        self._container.mux(self._stream.encode())
        self._container.close()


def decode_frames(path: pathlib.Path, first: int, count: int, fps: int) -> np.ndarray:
    """Frames first .. first + count - 1 of the file (frame n at n / fps): uint8 [count, H, W, 3].

    Seeks to the keyframe at or before frame `first` and decodes forward. Raises DatasetError
    naming the file if it is missing or does not hold those frames.
    """
    if not path.is_file():
        raise DatasetError(f"{path}: video file missing")
    frames: list[np.ndarray] = []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        container.seek(int(first / fps / stream.time_base), stream=stream, backward=True,
                       any_frame=False)
        for frame in container.decode(stream):
            number = round(float(frame.pts * stream.time_base) * fps)
            if number < first + len(frames):
                continue
            if number != first + len(frames):
                break
            frames.append(frame.to_ndarray(format=PIX_FMT))
            if len(frames) == count:
                break
    if len(frames) != count:
        raise DatasetError(f"{path}: expected frames {first}..{first + count - 1} at {fps} fps, "
                           f"decoded {len(frames)} of them")
    return np.stack(frames)
