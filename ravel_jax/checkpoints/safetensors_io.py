"""Streaming reader and writer of the safetensors file format, with numpy only (no torch).

The format: an 8-byte little-endian header length n, then n bytes of JSON, then the tensor data.
The JSON maps each tensor name to `{"dtype": "F32", "shape": [...], "data_offsets": [begin, end]}`
(offsets relative to the end of the header; the tensors tile the data region without gaps), plus
an optional `"__metadata__"` map of string to string.

`SafetensorsReader` reads one tensor at a time into a fresh array (no memory map, so the resident
memory is what the caller keeps). `SafetensorsWriter` writes the header first from a declared list
of (name, dtype, shape) and then accepts the tensors one at a time in any order, so a converter
holds at most one tensor of the output in memory.
"""

from __future__ import annotations

import json
import os
import pathlib
import struct
from typing import BinaryIO

import ml_dtypes
import numpy as np

from ravel_jax.errors import CheckpointError, CheckpointMismatchError

METADATA_KEY = "__metadata__"
# Largest header the reader accepts; real files have headers of tens of kilobytes.
MAX_HEADER_BYTES = 100 * 1024 * 1024
_ALIGNMENT = 8
_ZERO_CHUNK_BYTES = 64 * 1024 * 1024

DTYPES: dict[str, np.dtype] = {
    "F64": np.dtype(np.float64),
    "F32": np.dtype(np.float32),
    "F16": np.dtype(np.float16),
    "BF16": np.dtype(ml_dtypes.bfloat16),
    "I64": np.dtype(np.int64),
    "I32": np.dtype(np.int32),
    "I16": np.dtype(np.int16),
    "I8": np.dtype(np.int8),
    "U8": np.dtype(np.uint8),
    "BOOL": np.dtype(np.bool_),
}
_CODES = {dtype: code for code, dtype in DTYPES.items()}


def dtype_code(dtype: np.dtype | type) -> str:
    """The safetensors code ("F32", "BF16", ...) of a numpy dtype."""
    try:
        return _CODES[np.dtype(dtype)]
    except KeyError:
        raise CheckpointError(f"dtype {np.dtype(dtype)} has no safetensors code") from None


class SafetensorsReader:
    """An open safetensors file. `tensors` maps name -> (shape, dtype) in file order."""

    def __init__(self, path: str | os.PathLike):
        self.path = pathlib.Path(path)
        if not self.path.is_file():
            raise CheckpointError(f"{self.path}: no such safetensors file")
        self._file: BinaryIO = open(self.path, "rb")
        try:
            self._parse_header()
        except BaseException:
            self._file.close()
            raise

    def _parse_header(self) -> None:
        size = os.fstat(self._file.fileno()).st_size
        head = self._file.read(8)
        if len(head) < 8:
            raise CheckpointError(f"{self.path}: not a safetensors file ({size} bytes, no header)")
        (header_len,) = struct.unpack("<Q", head)
        if header_len > min(MAX_HEADER_BYTES, size - 8):
            raise CheckpointError(
                f"{self.path}: not a safetensors file (header length {header_len} does not fit "
                f"a file of {size} bytes)"
            )
        try:
            header = json.loads(self._file.read(header_len))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise CheckpointError(f"{self.path}: not a safetensors file (header is not JSON: {e})")
        if not isinstance(header, dict):
            raise CheckpointError(f"{self.path}: not a safetensors file (header is not a JSON map)")
        self.metadata: dict[str, str] = dict(header.pop(METADATA_KEY, None) or {})
        self._data_start = 8 + header_len
        entries = []
        for name, info in header.items():
            try:
                dtype = DTYPES[info["dtype"]]
                shape = tuple(int(d) for d in info["shape"])
                begin, end = (int(o) for o in info["data_offsets"])
            except (KeyError, TypeError, ValueError):
                raise CheckpointError(f"{self.path}: malformed header entry {name!r}: {info!r}")
            expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            if end - begin != expected:
                raise CheckpointError(
                    f"{self.path}: tensor {name!r} of shape {shape} {dtype} needs {expected} "
                    f"bytes, its offsets [{begin}, {end}] give {end - begin}"
                )
            entries.append((begin, end, name, shape, dtype))
        entries.sort()
        cursor = 0
        for begin, end, name, _, _ in entries:
            if begin != cursor:
                raise CheckpointError(
                    f"{self.path}: tensor {name!r} starts at {begin}, expected {cursor} "
                    "(overlapping or gapped data)"
                )
            cursor = end
        if self._data_start + cursor != size:
            raise CheckpointError(
                f"{self.path}: the header describes {self._data_start + cursor} bytes, "
                f"the file has {size} (truncated or padded file)"
            )
        self.tensors: dict[str, tuple[tuple[int, ...], np.dtype]] = {
            name: (shape, dtype) for _, _, name, shape, dtype in entries
        }
        self._offsets = {name: begin for begin, _, name, _, _ in entries}

    def read(self, name: str) -> np.ndarray:
        """Reads tensor `name` into a new, writable, C-contiguous array."""
        try:
            shape, dtype = self.tensors[name]
        except KeyError:
            raise CheckpointMismatchError(f"{self.path}: no tensor named {name!r}") from None
        out = np.empty(shape, dtype)
        self._file.seek(self._data_start + self._offsets[name])
        view = memoryview(out.reshape(-1).view(np.uint8))
        while view.nbytes:
            got = self._file.readinto(view)
            if not got:
                raise CheckpointError(f"{self.path}: file ended inside tensor {name!r}")
            view = view[got:]
        return out

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "SafetensorsReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SafetensorsWriter:
    """Writes a safetensors file whose tensors are declared up front.

    `entries` is a sequence of (name, dtype, shape), which fixes the header and the data layout;
    `write(name, array)` then stores each tensor once, in any order. `close()` fails unless every
    declared tensor was written. The file is written at `path` as given: atomic replacement of a
    destination is the caller's job (write to a temporary path, then rename).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        entries: list[tuple[str, np.dtype, tuple[int, ...]]],
        metadata: dict[str, str] | None = None,
    ):
        self.path = pathlib.Path(path)
        header: dict[str, object] = {}
        if metadata:
            header[METADATA_KEY] = {str(k): str(v) for k, v in metadata.items()}
        self._layout: dict[str, tuple[int, np.dtype, tuple[int, ...]]] = {}
        cursor = 0
        for name, dtype, shape in entries:
            if name in self._layout or name == METADATA_KEY:
                raise CheckpointError(f"{self.path}: tensor name {name!r} declared twice")
            dtype = np.dtype(dtype)
            shape = tuple(int(d) for d in shape)
            nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            header[name] = {
                "dtype": dtype_code(dtype),
                "shape": list(shape),
                "data_offsets": [cursor, cursor + nbytes],
            }
            self._layout[name] = (cursor, dtype, shape)
            cursor += nbytes
        blob = json.dumps(header, separators=(",", ":")).encode()
        blob += b" " * (-len(blob) % _ALIGNMENT)
        self._data_start = 8 + len(blob)
        self._written: set[str] = set()
        self._file: BinaryIO = open(self.path, "wb")
        self._file.write(struct.pack("<Q", len(blob)))
        self._file.write(blob)
        self._file.truncate(self._data_start + cursor)

    def write(self, name: str, array: np.ndarray) -> None:
        """Stores tensor `name`; its dtype and shape must be the declared ones."""
        offset, _, _ = self._claim(name, array)
        self._file.seek(self._data_start + offset)
        self._file.write(memoryview(np.ascontiguousarray(array).reshape(-1).view(np.uint8)))

    def write_zeros(self, name: str) -> None:
        """Stores an all-zero tensor `name` without materialising it."""
        offset, dtype, shape = self._claim(name)
        nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        self._file.seek(self._data_start + offset)
        chunk = bytes(min(nbytes, _ZERO_CHUNK_BYTES))
        while nbytes:
            step = min(nbytes, len(chunk))
            self._file.write(chunk[:step])
            nbytes -= step

    def _claim(self, name: str, array: np.ndarray | None = None) -> tuple[int, np.dtype, tuple[int, ...]]:
        """Checks `name` (and `array` against its declaration), marks it written, returns its
        (offset, dtype, shape)."""
        if name not in self._layout:
            raise CheckpointError(f"{self.path}: tensor {name!r} was not declared")
        if name in self._written:
            raise CheckpointError(f"{self.path}: tensor {name!r} written twice")
        offset, dtype, shape = self._layout[name]
        if array is not None and (array.dtype != dtype or tuple(array.shape) != shape):
            raise CheckpointMismatchError(
                f"{self.path}: tensor {name!r}: declared {shape} {dtype}, "
                f"got {tuple(array.shape)} {array.dtype}"
            )
        self._written.add(name)
        return offset, dtype, shape

    def close(self) -> None:
        """Flushes the file; raises if a declared tensor was never written."""
        missing = sorted(set(self._layout) - self._written)
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        if missing:
            raise CheckpointError(
                f"{self.path}: {len(missing)} declared tensors never written, e.g. {missing[:3]}"
            )

    def abort(self) -> None:
        """Closes the file without the completeness check (the caller discards it)."""
        self._file.close()
