"""openpi's wire encoding: msgpack with numpy arrays and scalars as tagged maps.

    ndarray      -> {b"__ndarray__": True, b"data": raw bytes (C order), b"dtype": dtype.str,
                     b"shape": shape}
    numpy scalar -> {b"__npgeneric__": True, b"data": item(), b"dtype": dtype.str}

Object, void (structured) and complex dtypes are rejected both ways, as openpi does. Decoded
arrays are read-only views of the message buffer (`np.ndarray(buffer=...)`). Every decoding
failure, whatever msgpack or numpy raised, surfaces as `WireFormatError` naming the cause, so a
server can answer a malformed message instead of failing.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from ravel_jax.errors import WireFormatError

REJECTED_KINDS = {"O": "object", "V": "void", "c": "complex"}


def _check_dtype(dtype: np.dtype) -> None:
    if dtype.kind in REJECTED_KINDS:
        raise WireFormatError(f"unsupported dtype {dtype.str} ({REJECTED_KINDS[dtype.kind]})")


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype)
        return {
            b"__ndarray__": True,
            b"data": obj.tobytes(order="C"),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype)
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise WireFormatError(f"cannot encode a {type(obj).__name__} (convert it to numpy first)")


def _wire_dtype(value: Any) -> np.dtype:
    try:
        dtype = np.dtype(value)
    except TypeError as e:
        raise WireFormatError(f"bad dtype {value!r}: {e}") from None
    _check_dtype(dtype)
    return dtype


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        missing = [key for key in (b"data", b"dtype", b"shape") if key not in obj]
        if missing:
            raise WireFormatError(f"ndarray map lacks {[key.decode() for key in missing]}")
        dtype = _wire_dtype(obj[b"dtype"])
        shape = obj[b"shape"]
        if not isinstance(shape, (list, tuple)) or not all(
            isinstance(n, int) and n >= 0 for n in shape
        ):
            raise WireFormatError(f"ndarray shape must be non-negative ints, found {shape!r}")
        data = obj[b"data"]
        if not isinstance(data, bytes):
            raise WireFormatError(f"ndarray data must be bytes, found {type(data).__name__}")
        expected = dtype.itemsize * int(np.prod(shape, dtype=np.int64))
        if len(data) != expected:
            raise WireFormatError(
                f"ndarray {dtype.str} {list(shape)} needs {expected} bytes, found {len(data)}"
            )
        return np.ndarray(buffer=data, dtype=dtype, shape=tuple(shape))
    if b"__npgeneric__" in obj:
        if b"data" not in obj or b"dtype" not in obj:
            raise WireFormatError("numpy scalar map lacks data or dtype")
        dtype = _wire_dtype(obj[b"dtype"])
        try:
            return dtype.type(obj[b"data"])
        except (TypeError, ValueError, OverflowError) as e:
            raise WireFormatError(f"bad numpy scalar {obj[b'data']!r} of {dtype.str}: {e}") from None
    return obj


def packb(obj: Any) -> bytes:
    """Encodes a tree of dicts, lists, Python scalars, strings and numpy values."""
    return msgpack.packb(obj, default=_encode)


def unpackb(data: bytes) -> Any:
    """Decodes one message; raises WireFormatError for anything that is not openpi's format."""
    try:
        return msgpack.unpackb(data, object_hook=_decode)
    except WireFormatError:
        raise
    except (msgpack.UnpackException, ValueError, TypeError) as e:
        raise WireFormatError(f"not a msgpack message: {type(e).__name__}: {e}") from None
