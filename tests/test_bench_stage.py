"""The bench stage on the shared smoke run: outputs exist, every backend row is finite, and the
emulator's PSNR is the one computed independently from the infer stage's predictions on disk."""
import json
import math

import numpy as np
import pytest

from bench.backends import gpu_present

EXPECTED_OK = ("fp32", "fake_quant", "emulator_fp32", "emulator_half")
SHIPPED = "emulator_fp32"


@pytest.fixture(scope="module")
def bench_dir(smoke_root):
    return smoke_root / "bench"


@pytest.fixture(scope="module")
def results(bench_dir):
    return json.loads((bench_dir / "results.json").read_text())


def test_outputs_exist(bench_dir):
    for name in ("results.json", "backends.csv", "backends.md", "per_image.csv", "report.md",
                 "report.html", "pareto.png", "training_curve.png", "pairs.png"):
        assert (bench_dir / name).is_file(), name
    assert "data:image/png;base64," in (bench_dir / "report.html").read_text()


def test_every_backend_row_finite(results):
    rows = {b["name"]: b for b in results["backends"]}
    k = results["heldout"]["pairs"]
    for name in EXPECTED_OK:
        b = rows[name]
        assert b["status"] == "ok", name
        # FLIP is computed for the shipped model only (bench/stage.py); the others record none.
        keys = ("mean_psnr", "mean_ssim") + (("mean_flip",) if name == SHIPPED else ())
        for key in keys:
            assert isinstance(b[key], float) and math.isfinite(b[key]), (name, key, b[key])
        assert b["flip_computed"] is (name == SHIPPED), name
        assert len(b["psnr"]) == len(b["ssim"]) == len(b["flip"]) == k
        values = b["psnr"] + b["ssim"] + (b["flip"] if name == SHIPPED else [])
        assert all(isinstance(v, float) and math.isfinite(v) for v in values)
        for kind in ("timing", "timing_network"):
            t = b[kind]
            assert len(t["repeat_s"]) == results["timing"]["repeats"]
            assert math.isfinite(t["s_per_million"]) and t["s_per_million"] > 0
            assert t["s_per_million"] == pytest.approx(np.median(t["repeat_s"]) * 1e6 / t["samples"])
    assert (rows["cuda"]["status"] == "ok") == gpu_present()
    for key in ("machine", "versions", "commit"):
        assert results[key]


def _srgb(x):
    x = np.clip(x.astype(np.float64), 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def test_emulator_psnr_matches_predictions_on_disk(smoke_root, results):
    from pipeline.formats import dataset

    ref = np.asarray(dataset.load(smoke_root / "synth").heldout_images, np.float64)
    pred = np.load(smoke_root / "infer" / "pred_heldout.f32.npy").reshape(ref.shape)
    mse = ((_srgb(ref) - _srgb(pred)) ** 2).reshape(ref.shape[0], -1).mean(axis=1)
    expected = float(np.mean(10 * np.log10(1.0 / mse)))
    dequant = results["config"]["infer"]["dequant"]
    emu = next(b for b in results["backends"] if b["name"] == f"emulator_{dequant}")
    assert emu["mean_psnr"] == pytest.approx(expected, abs=1e-9)
    assert results["infer_predictions"]["identical_bytes"] is True


def test_baselines_and_splits(smoke_root, results, bench_dir):
    """Both grid baselines on the test pairs with their bytes, recomputed here by hand (the
    nearest image by brute-force distance on the square); the model on validation and grid
    pairs beside its test PSNR."""
    from pipeline.directions import grid_squares
    from pipeline.formats import dataset

    ds = dataset.load(smoke_root / "synth")
    base = {b["name"]: b for b in results["baselines"]}
    assert set(base) == {"nearest", "interpolated"}
    n, r = ds.n_dirs, ds.resolution
    assert all(b["bytes"] == n ** 4 * r * r * 3 * 2 for b in base.values())
    assert results["model_bytes"] < base["nearest"]["bytes"] * 10
    grid = grid_squares(n)
    so, si = ds.squares("heldout")
    ref = np.asarray(ds.heldout_images, np.float64)
    io = np.argmin(((so[:, None] - grid[None]) ** 2).sum(-1), axis=1)
    ii = np.argmin(((si[:, None] - grid[None]) ** 2).sum(-1), axis=1)
    pred = np.asarray(ds.grid_images, np.float64)[io * n * n + ii]
    mse = ((_srgb(ref) - _srgb(pred)) ** 2).reshape(len(ref), -1).mean(axis=1)
    assert base["nearest"]["mean_psnr"] == pytest.approx(float(np.mean(10 * np.log10(1 / mse))),
                                                         abs=1e-6)
    sp = results["splits"]
    assert sp["backend"] == "emulator_fp32"
    assert all(math.isfinite(sp[k]) for k in ("test", "validation", "grid"))
    assert sp["validation_pairs"] == len(ds.validation_wo)
    assert (bench_dir / "baselines.md").is_file()
