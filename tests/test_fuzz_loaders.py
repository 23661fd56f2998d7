"""Fuzz tests of the two loaders a user's files go through: the export folder and the synth
dataset. Seeded mutations (truncation, bit flips, wrong sizes, wrong JSON types, huge values)
must each end in the loader's own error naming the file, or load when the mutation is
harmless; nothing else may escape. Through a stage CLI the same faults print one line and no
traceback."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bench.synthetic import random_export
from pipeline.config import REPO_ROOT, load_config
from pipeline.formats import dataset as ds
from pipeline.formats import export as ef

N_CASES = 60   # per mutation kind and loader; seeded, so a failure reproduces

# Values that replace a JSON entry: every type, and sizes far beyond anything real.
ODD_VALUES = (None, True, -1, 0, 2 ** 31, 2 ** 63, 1e308, -1e308, float("nan"), "", "x" * 50,
              [], [None], [1, 2, 3], {}, {"a": 1})


def _json_paths(obj, prefix=()):
    """Every (path, value) in a JSON document, depth first."""
    yield prefix, obj
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _json_paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:4]):
            yield from _json_paths(v, prefix + (i,))


def _set(obj, path, value):
    for k in path[:-1]:
        obj = obj[k]
    obj[path[-1]] = value


def _mutated_json(text: str, rng) -> list[str]:
    """Documents with one entry replaced by an odd value, and the text cut or bit-flipped."""
    doc = json.loads(text)
    paths = [p for p, _ in _json_paths(doc) if p]
    out = []
    for _ in range(N_CASES):
        d = json.loads(text)
        path = paths[int(rng.integers(len(paths)))]
        _set(d, path, ODD_VALUES[int(rng.integers(len(ODD_VALUES)))])
        out.append(json.dumps(d, allow_nan=True))
    out.append(text[: len(text) // 2])
    out.append("[]")
    out.append("null")
    return out


def _flip_bits(path: Path, rng, n: int = 1) -> None:
    data = bytearray(path.read_bytes())
    for _ in range(n):
        i = int(rng.integers(len(data)))
        data[i] ^= 1 << int(rng.integers(8))
    path.write_bytes(bytes(data))


def _truncate(path: Path, rng) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(rng.integers(len(data)))])


def _loads_or_clean_error(load, folder: Path, error):
    """load(folder) either succeeds or raises `error` whose message names a file of folder."""
    try:
        load(folder)
    except error as e:
        assert str(folder) in str(e), f"message does not name the file: {e}"
        return "refused"
    return "loaded"


# ------------------------------------------------------------------ export folders
@pytest.fixture(scope="module")
def export_dir(tmp_path_factory) -> Path:
    return random_export(tmp_path_factory.mktemp("fuzz_export") / "export", seed=5,
                         resolution=8, hd_resolution=4)


def _fresh_copy(src: Path, tmp: Path, k) -> Path:
    dest = tmp / f"case_{k}"
    shutil.copytree(src, dest)
    return dest


def test_export_loader_json_mutations(export_dir, tmp_path):
    rng = np.random.default_rng(11)
    text = (export_dir / ef.MODEL_JSON).read_text()
    outcomes = []
    for k, doc in enumerate(_mutated_json(text, rng)):
        d = _fresh_copy(export_dir, tmp_path, k)
        (d / ef.MODEL_JSON).write_text(doc)
        outcomes.append(_loads_or_clean_error(ef.load, d, ef.ExportError))
    assert outcomes.count("refused") > len(outcomes) // 2   # most mutations must be caught


@pytest.mark.parametrize("name", ef.EXPORT_FILES)
def test_export_loader_truncation_and_bit_flips(export_dir, tmp_path, name):
    rng = np.random.default_rng(sum(name.encode()))
    for k in range(N_CASES // 6):
        for how in ("truncate", "flip"):
            d = _fresh_copy(export_dir, tmp_path, f"{how}{k}")
            (_truncate if how == "truncate" else _flip_bits)(d / name, rng)
            got = _loads_or_clean_error(ef.load, d, ef.ExportError)
            # Every other file is checksummed (the header is also regenerated and compared):
            # nothing slips by. A flipped bit in model.json's free text may be harmless.
            if name != ef.MODEL_JSON or how == "truncate":
                assert got == "refused", (name, how, k)
            shutil.rmtree(d)


def test_export_loader_wrong_sizes(export_dir, tmp_path):
    for name in (ef.WEIGHTS_FILE, ef.PLANE_FILES["u"]):
        for extra in (b"", b"\0" * 4, b"\0" * 4096):
            d = _fresh_copy(export_dir, tmp_path, f"{name}{len(extra)}")
            data = (d / name).read_bytes()
            (d / name).write_bytes(data[:-4] if not extra else data + extra)
            assert _loads_or_clean_error(ef.load, d, ef.ExportError) == "refused"


def test_reported_export_cases(export_dir, tmp_path):
    """The cases of the review: `files` as a list, a null layer entry, huge plane sizes."""
    for k, mutate in enumerate((
            lambda m: m.update(files=list(m["files"])),
            lambda m: m["layers"].__setitem__(1, None),
            lambda m: m["planes"]["u"].update(rows=10 ** 12, cols=10 ** 12),
            lambda m: m.update(layer_sizes=[24, 10 ** 9, 3]))):
        d = _fresh_copy(export_dir, tmp_path, k)
        m = json.loads((d / ef.MODEL_JSON).read_text())
        mutate(m)
        (d / ef.MODEL_JSON).write_text(json.dumps(m))
        with pytest.raises(ef.ExportError, match="model.json"):
            ef.load(d)


# ------------------------------------------------------------------ synth datasets
@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory) -> Path:
    from synth.stage import render_dataset

    out = tmp_path_factory.mktemp("fuzz_dataset") / "synth"
    cfg = load_config("smoke", "flat", ["synth.n_dirs=2", "synth.resolution=4",
                                        "synth.heldout_pairs=2", "synth.validation_pairs=2"])
    render_dataset(cfg, out)
    return out


def _load_verified(folder):
    return ds.load(folder, verify=True)


def test_dataset_loader_manifest_mutations(dataset_dir, tmp_path):
    rng = np.random.default_rng(12)
    text = (dataset_dir / ds.MANIFEST).read_text()
    outcomes = []
    for k, doc in enumerate(_mutated_json(text, rng)):
        d = _fresh_copy(dataset_dir, tmp_path, k)
        (d / ds.MANIFEST).write_text(doc)
        outcomes.append(_loads_or_clean_error(ds.load, d, ds.DatasetError))
        shutil.rmtree(d)
    assert outcomes.count("refused") > len(outcomes) // 3


def test_dataset_loader_corrupt_files(dataset_dir, tmp_path):
    rng = np.random.default_rng(13)
    names = [ds.CACHE_GRID, ds.CACHE_HELDOUT, ds.CACHE_VALIDATION, ds.grid_file(0),
             ds.split_file("validation", 1)]
    for k in range(N_CASES // 4):
        for name in names:
            d = _fresh_copy(dataset_dir, tmp_path, f"{k}_{Path(name).name}")
            (_truncate if k % 2 else _flip_bits)(d / name, rng)
            assert _loads_or_clean_error(_load_verified, d, ds.DatasetError) == "refused"
            shutil.rmtree(d)


def test_nan_cache_of_the_same_size_is_refused_before_training(dataset_dir, tmp_path):
    """NaN written over part of the grid cache keeps its size: the cheap load passes, the load
    training does (checksums of the caches) refuses it, and the train CLI says so in one line
    with exit code 1 and writes no model."""
    d = tmp_path / "smoke" / "flat" / "synth"
    shutil.copytree(dataset_dir, d)
    cache = np.load(d / ds.CACHE_GRID, mmap_mode="r+")
    cache[0, :2] = np.nan
    cache.flush()
    del cache
    ds.load(d)   # sizes and records agree: only the content is wrong
    with pytest.raises(ds.DatasetError, match="sha256"):
        ds.load(d, verify_caches=True)
    r = subprocess.run([sys.executable, "-m", "train", "--material", "flat", "--profile", "smoke",
                        "--build-dir", str(tmp_path), "--set", "synth.n_dirs=2",
                        "--set", "synth.resolution=4"],
                       cwd=REPO_ROOT, capture_output=True, text=True, timeout=300,
                       env=dict(os.environ))
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr and str(d / ds.CACHE_GRID) in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "smoke" / "flat" / "train" / "model.pt").exists()
