"""facegen.io.npzcache: arrays kept between processes, keyed, never unpickled."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from facegen.io.npzcache import from_arrays, read_arrays, to_arrays, write_arrays


@dataclass(frozen=True)
class Inner:
    index: np.ndarray
    width: int


@dataclass(frozen=True)
class Outer:
    inner: Inner
    scale: float
    values: np.ndarray


def test_round_trip_through_a_file(tmp_path):
    value = Outer(Inner(np.arange(5, dtype=np.int32), 7), 0.25, np.random.default_rng(0).random((3, 4)))
    path = tmp_path / "sub" / "x.npz"
    write_arrays(path, "k1", to_arrays(value), "test value")
    back = from_arrays(Outer, read_arrays(path, "k1"))
    assert back.inner.width == 7 and isinstance(back.inner.width, int) and back.scale == 0.25
    assert np.array_equal(back.inner.index, value.inner.index) and back.inner.index.dtype == np.int32
    assert np.array_equal(back.values, value.values)
    assert from_arrays(bytes, to_arrays(b"\x89PNG data")) == b"\x89PNG data"
    assert np.array_equal(from_arrays(np.ndarray, to_arrays(np.eye(3))), np.eye(3))


def test_misses(tmp_path):
    path = tmp_path / "x.npz"
    assert read_arrays(path, "k") is None  # absent
    write_arrays(path, "k", {"a": np.zeros(2)}, "test value")
    assert read_arrays(path, "other") is None  # another key under the same name
    path.write_bytes(b"broken")
    assert read_arrays(path, "k") is None
    with pytest.raises(KeyError):
        from_arrays(Outer, {"scale": np.asarray(1.0)})
    with pytest.raises(TypeError):
        to_arrays({"a": 1})
    with pytest.raises(ValueError):
        write_arrays(path, "k", {"key": np.zeros(1)}, "test value")


def test_unwritable_cache_only_warns(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.warns(UserWarning, match="test value not cached"):
        write_arrays(blocker / "x.npz", "k", {"a": np.zeros(2)}, "test value")
