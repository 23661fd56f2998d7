"""`make accuracy` on the smoke build: every material row with the test, validation and grid
PSNR, both baselines, the fp32 network and the diagnosis; the checks recorded with targets;
the diagnosis's reach figure against a count by hand."""
import json
import math
import shutil
import subprocess
import sys

import numpy as np

from conftest import REPO


def test_accuracy_command_on_smoke(smoke_build, tmp_path):
    build = tmp_path / "build"
    shutil.copytree(smoke_build, build, symlinks=True)
    r = subprocess.run([sys.executable, "-m", "bench.accuracy", "--profile", "smoke",
                        "--materials", "leather", "--build-dir", str(build)],
                       cwd=REPO, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads((build / "benchmarks" / "accuracy.json").read_text())
    row = doc["materials"]["leather"]
    for k in ("test_psnr_db", "validation_psnr_db", "grid_psnr_db", "nearest_psnr_db",
              "interpolated_psnr_db", "fp32_test_psnr_db"):
        assert isinstance(row[k], float) and math.isfinite(row[k]), k
    d = row["diagnosis"]
    assert sum(v["pairs"] for k, v in d["by_pair_kind"].items() if k == "other") <= 4
    assert len(d["int8_clip_share_per_layer"]) == 4
    assert 0 <= d["error_share"]["dark_reference_texels"] <= 1
    assert d["budget"]["samples"] > 0 and d["budget"]["passes"] > 0
    assert sum(v["pairs"] for v in d["by_grid_coverage"].values()) == 4
    assert {"mean_test_psnr", "leather: grid - test"} <= set(doc["checks"])
    assert all(isinstance(c["ok"], bool) for c in doc["checks"].values())
    md = (build / "benchmarks" / "accuracy.md").read_text()
    assert "| leather" in md and "grazing view" in md     # the kind of pair names its row


def test_unreached_share_by_hand():
    from bench.accuracy import _unreached
    # One point at the centre of a 4x4 plane touches the 2x2 texels around it: 12 of 16 free.
    assert _unreached(np.array([[0.5, 0.5]]), 4) == 12 / 16
    # A point on a texel centre still names two texels per axis (the second with weight 0).
    assert _unreached(np.array([[0.125, 0.125]]), 4) == 12 / 16
    assert _unreached(np.random.default_rng(0).random((5000, 2)), 4) == 0.0


def test_grid_coverage_by_hand():
    """On the 10×10 grid the outer ring is at 0.05 and 0.95: a test pair with one coordinate at
    0.97 lies beyond it, one at 0.95 exactly and one inside do not."""
    from bench.accuracy import _coverage
    from pipeline.directions import grid_squares
    g = grid_squares(10)
    so = np.array([[0.5, 0.5], [0.95, 0.05], [0.5, 0.5], [0.3, 0.97]])
    si = np.array([[0.2, 0.8], [0.5, 0.5], [0.02, 0.5], [0.5, 0.5]])
    c = _coverage(so, si, g, g)
    assert c["within the grid's outer ring"].tolist() == [True, True, False, False]
    assert (c["beyond it (extrapolated)"] == ~c["within the grid's outer ring"]).all()
