"""Atomic EXR and JSON helpers: exact half round trip, corrupt files named in the error."""
import numpy as np
import pytest

from pipeline.io import read_exr, read_json, sha256_file, write_exr, write_json_atomic


def test_exr_half_round_trip_is_exact(tmp_path):
    rgb = np.random.default_rng(0).random((7, 5, 3)).astype(np.float32) * 40
    write_exr(tmp_path / "a.exr", rgb)
    back = read_exr(tmp_path / "a.exr")
    assert back.dtype == np.float32 and back.shape == (7, 5, 3)
    assert np.array_equal(back, rgb.astype(np.float16).astype(np.float32))
    write_exr(tmp_path / "b.exr", rgb, half=False)
    assert np.array_equal(read_exr(tmp_path / "b.exr"), rgb)


def test_corrupt_files_are_named(tmp_path):
    rgb = np.ones((16, 16, 3), np.float32)
    p = tmp_path / "c.exr"
    write_exr(p, rgb)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises((ValueError, OSError), match="c.exr"):
        read_exr(p)
    j = tmp_path / "x.json"
    j.write_text("{broken")
    with pytest.raises(ValueError, match="x.json"):
        read_json(j)


def test_json_is_canonical(tmp_path):
    write_json_atomic(tmp_path / "a.json", {"b": 1, "a": [1.5, 2]})
    write_json_atomic(tmp_path / "b.json", {"a": [1.5, 2], "b": 1})
    assert sha256_file(tmp_path / "a.json") == sha256_file(tmp_path / "b.json")
