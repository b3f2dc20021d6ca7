"""Tests of ravel_jax/checkpoints/safetensors_io.py against the safetensors library's numpy API."""

import json
import struct

import ml_dtypes
import numpy as np
import pytest
import safetensors.numpy

from ravel_jax.checkpoints.safetensors_io import SafetensorsReader, SafetensorsWriter
from ravel_jax.errors import CheckpointError, CheckpointMismatchError


def _tensors():
    rng = np.random.default_rng(0)
    return {
        "b.weight": rng.standard_normal((3, 5)).astype(np.float32),
        "a.bias": rng.standard_normal(7).astype(ml_dtypes.bfloat16),
        "c": rng.integers(-5, 5, (2, 2, 2)).astype(np.int64),
        "empty": np.zeros((0, 4), np.float16),
    }


def test_writer_output_is_read_by_the_library_and_back(tmp_path):
    tensors = _tensors()
    path = tmp_path / "x.safetensors"
    writer = SafetensorsWriter(path, [(n, t.dtype, t.shape) for n, t in tensors.items()], {"format": "pt"})
    for name in ["c", "a.bias", "empty", "b.weight"]:  # any order
        writer.write(name, tensors[name])
    writer.close()
    library = safetensors.numpy.load_file(str(path))
    with SafetensorsReader(path) as reader:
        assert reader.metadata == {"format": "pt"}
        assert list(reader.tensors) == list(tensors)  # file order = declaration order
        for name, tensor in tensors.items():
            assert library[name].dtype == tensor.dtype and np.array_equal(library[name], tensor)
            assert np.array_equal(reader.read(name), tensor)
    (header_len,) = struct.unpack("<Q", path.read_bytes()[:8])
    assert header_len % 8 == 0


def test_reader_reads_library_output(tmp_path):
    tensors = _tensors()
    path = tmp_path / "lib.safetensors"
    safetensors.numpy.save_file(tensors, str(path), metadata={"k": "v"})
    with SafetensorsReader(path) as reader:
        assert reader.metadata == {"k": "v"}
        assert {n: (s, d) for n, (s, d) in reader.tensors.items()} == {
            n: (t.shape, t.dtype) for n, t in tensors.items()
        }
        for name, tensor in tensors.items():
            out = reader.read(name)
            assert out.flags.writeable and np.array_equal(out, tensor)


def test_write_zeros_and_unwritten_tensors(tmp_path):
    path = tmp_path / "z.safetensors"
    writer = SafetensorsWriter(path, [("z", np.float32, (1000, 3)), ("w", np.float32, (2,))])
    writer.write_zeros("z")
    with pytest.raises(CheckpointError, match=r"tensor 'z' written twice"):
        writer.write("z", np.ones((1000, 3), np.float32))
    with pytest.raises(CheckpointMismatchError, match=r"tensor 'w': declared \(2,\) float32, got \(3,\) float32"):
        writer.write("w", np.ones(3, np.float32))
    with pytest.raises(CheckpointError, match=r"1 declared tensors never written, e.g. \['w'\]"):
        writer.close()
    path2 = tmp_path / "z2.safetensors"
    writer = SafetensorsWriter(path2, [("z", np.float32, (1000, 3))])
    writer.write_zeros("z")
    writer.close()
    assert not safetensors.numpy.load_file(str(path2))["z"].any()


def _raw(header: dict, data: bytes) -> bytes:
    blob = json.dumps(header).encode()
    return struct.pack("<Q", len(blob)) + blob + data


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"abc", r"not a safetensors file \(3 bytes, no header\)"),
        (struct.pack("<Q", 10**9) + b"{}", r"header length 1000000000 does not fit a file of 10 bytes"),
        (struct.pack("<Q", 4) + b"{{{{", r"header is not JSON"),
        (_raw([1, 2], b""), r"header is not a JSON map"),
        (_raw({"t": {"dtype": "Q9", "shape": [1], "data_offsets": [0, 4]}}, bytes(4)), r"malformed header entry 't'"),
        (_raw({"t": {"dtype": "F32", "shape": [2], "data_offsets": [0, 4]}}, bytes(4)), r"tensor 't' of shape \(2,\) float32 needs 8 bytes"),
        (
            _raw(
                {
                    "a": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]},
                    "b": {"dtype": "F32", "shape": [1], "data_offsets": [8, 12]},
                },
                bytes(12),
            ),
            r"tensor 'b' starts at 8, expected 4",
        ),
    ],
)
def test_reader_refuses_malformed_files(tmp_path, content, message):
    path = tmp_path / "bad.safetensors"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match=message):
        SafetensorsReader(path)


def test_reader_names_missing_file_and_tensor(tmp_path):
    with pytest.raises(CheckpointError, match=r"nope\.safetensors: no such safetensors file"):
        SafetensorsReader(tmp_path / "nope.safetensors")
    path = tmp_path / "one.safetensors"
    safetensors.numpy.save_file({"a": np.ones(2, np.float32)}, str(path))
    with SafetensorsReader(path) as reader, pytest.raises(CheckpointMismatchError, match=r"no tensor named 'b'"):
        reader.read("b")
