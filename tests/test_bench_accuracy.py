"""`make accuracy` on the smoke build: every material row with the test, validation and grid
PSNR, both baselines, the fp32 network and the diagnosis; the checks recorded with targets;
the diagnosis's reach figure against a count by hand."""
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO


def _on_smoke_copy(smoke_build, tmp_path, module: str, *args: str):
    """(build, CompletedProcess) of `python -m module --profile smoke --build-dir <a copy of
    the smoke build> args`."""
    build = tmp_path / "build"
    if not build.exists():
        shutil.copytree(smoke_build, build, symlinks=True)
    r = subprocess.run([sys.executable, "-m", module, "--profile", "smoke", "--build-dir",
                        str(build), *args], cwd=REPO, capture_output=True, text=True, timeout=900)
    return build, r


def test_accuracy_command_on_smoke(smoke_build, tmp_path):
    build, r = _on_smoke_copy(smoke_build, tmp_path, "bench.accuracy", "--materials", "leather")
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
    # Every quantizer's cost; with all of them on, the torch rounding is the shipped int8
    # network, which the bench measured on the same validation pairs through the emulator.
    qc = d["quantizer_cost_validation"]
    assert {f"{k}_{l}" for k in ("act", "weight") for l in range(4)} | {"unrounded", "fp32"} <= set(qc)
    assert qc["pairs"] == 4 and abs(qc["int8"] - row["validation_psnr_db"]) < 0.05
    ring = row["ring_split"]
    assert ring["within"]["pairs"] + ring["beyond"]["pairs"] == ring["all"]["pairs"] == 4
    for method in ("model", "nearest", "interpolated"):
        a = ring["all"][method]
        assert a["worst"] <= a["p10"] <= a["mean"], method
    assert {"mean over materials, all test pairs", "leather: worst pair",
            "leather: fp32 - int8"} <= set(doc["checks"])
    assert all(isinstance(c["ok"], bool) for c in doc["checks"].values())
    md = (build / "benchmarks" / "accuracy.md").read_text()
    assert "| leather" in md and "grazing view" in md     # the kind of pair names its row
    assert md.index("outer ring") < md.index("## All test pairs")   # the split is the headline
    assert "what each int8 quantizer costs" in md
    # The README's table is generated from this JSON; --check says when they disagree.
    from bench.readme_tables import BEGIN, END
    readme = tmp_path / "README.md"
    readme.write_text(f"# t\n\n{BEGIN}\nold\n{END}\n\nafter\n")
    gen = [sys.executable, "-m", "bench.readme_tables", "--accuracy",
           str(build / "benchmarks" / "accuracy.json"), "--readme", str(readme)]
    assert subprocess.run(gen + ["--check"], cwd=REPO, capture_output=True).returncode == 1
    r = subprocess.run(gen, cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    text = readme.read_text()
    line = next(x for x in text.splitlines() if x.startswith("| leather |"))
    assert f"{row['test_psnr_db']:.2f}" in line and f"{row['fp32_test_psnr_db']:.2f}" in line
    assert str(doc["commit"])[:7] in text and text.endswith("\n\nafter\n") and "old" not in text
    assert subprocess.run(gen + ["--check"], cwd=REPO, capture_output=True).returncode == 0


def test_mirror_command_on_smoke(smoke_build, tmp_path):
    """`make mirror` on the smoke build: the sweep rendered by the dataset's renderer (its
    re-render of the test pair equals the dataset's image), the grid's mirror pair found (the
    dataset's own image at its cell's centre), the report written."""
    build, r = _on_smoke_copy(smoke_build, tmp_path, "bench.mirror", "--material", "leather")
    assert r.returncode == 0, r.stderr[-2000:]
    out = build / "smoke" / "leather" / "bench"
    doc = json.loads((out / "mirror.json").read_text())
    assert doc["rerender_psnr_db"] > 60                      # the same renderer, the same image
    mp = doc["grid"]["mirror_pair"]
    assert mp["theta_h_deg"] < 1e-6                           # an exact mirror pair of the grid
    assert abs(mp["centre_mean"] - mp["dataset_mean"]) <= 1e-3 * max(mp["dataset_mean"], 1e-3)
    assert doc["sweep"][0]["offset_deg"] == 0.0 and len(doc["sweep"]) >= 4
    assert (out / "mirror.png").stat().st_size > 1000 and "lobe" in (out / "mirror.md").read_text()
    _, bad = _on_smoke_copy(smoke_build, tmp_path, "bench.mirror", "--material", "leather",
                            "--pair", "99")
    assert bad.returncode != 0 and "--pair 99" in bad.stderr and "Traceback" not in bad.stderr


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
    from bench.stage import ring_masks
    from pipeline.directions import grid_squares
    g = grid_squares(10)
    so = np.array([[0.5, 0.5], [0.95, 0.05], [0.5, 0.5], [0.3, 0.97]])
    si = np.array([[0.2, 0.8], [0.5, 0.5], [0.02, 0.5], [0.5, 0.5]])
    c = ring_masks(so, si, g, g)
    assert c["within"].tolist() == [True, True, False, False]
    assert (c["beyond"] == ~c["within"]).all() and c["all"].all()


def test_ring_split_by_hand():
    """Mean, 10th percentile (numpy's linear rule) and worst per part, the worst pair's index
    among all pairs."""
    from bench.stage import ring_split
    masks = {"all": np.ones(4, bool), "within": np.array([True, False, True, False]),
             "beyond": np.array([False, True, False, True])}
    out = ring_split(masks, {"model": [30.0, 10.0, 40.0, 20.0]})
    assert out["within"]["pairs"] == 2
    assert out["within"]["model"] == {"mean": 35.0, "p10": 31.0, "worst": 30.0, "worst_pair": 0}
    assert out["beyond"]["model"]["worst_pair"] == 1 and out["beyond"]["model"]["mean"] == 15.0
    assert out["all"]["model"]["p10"] == 13.0


def test_mirror_sweep_geometry():
    """The sweep's lights put the half-vector at each offset from the normal, in the test
    pair's half-vector's azimuth; the half width interpolates between samples."""
    from bench import mirror
    wo = np.array([0.3, -0.2, 0.0])
    wo[2] = np.sqrt(1 - wo[0] ** 2 - wo[1] ** 2)
    wi = np.array([-0.25, 0.3, 0.0])
    wi[2] = np.sqrt(1 - wi[0] ** 2 - wi[1] ** 2)
    offsets = [0.0, 1.0, 2.5, 6.0]
    lights = mirror.sweep_lights(wo, wi, offsets)
    np.testing.assert_allclose(np.linalg.norm(lights, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(mirror.half_angle_deg(np.broadcast_to(wo, lights.shape), lights),
                               offsets, atol=1e-9)
    np.testing.assert_allclose(lights[0], [-wo[0], -wo[1], wo[2]], atol=1e-12)
    h_test, h_1 = wo + wi, wo + lights[1]
    assert np.isclose(np.arctan2(h_test[1], h_test[0]), np.arctan2(h_1[1], h_1[0]))
    # excess over the last: 9, 6, 3, 0; half of 9 (4.5) is halfway from 6 to 3: at 1.75°
    w = mirror.lobe_half_width([0.0, 1.0, 2.5, 6.0], [10.0, 7.0, 4.0, 1.0])
    assert np.isclose(w, 1.75)
    assert np.isnan(mirror.lobe_half_width([0, 1], [1.0, 2.0]))


def test_readme_tables_are_generated_blocks():
    """Each measured table of the README (accuracy, inference, sweep) sits in its generated
    block, opened by the sentence that names its JSON, date and commit; a README without a
    block's markers is a clear error."""
    from bench.readme_tables import BLOCKS, replace_block
    from pipeline.errors import UserError
    text = (REPO / "README.md").read_text()
    for b in BLOCKS:
        begin, end = b.markers
        assert text.count(begin) == 1 and text.count(end) == 1, b.name
        body = text.split(begin, 1)[1].split(end, 1)[0]
        assert "Generated by `make readme-tables`" in body and "at commit " in body, b.name
    with pytest.raises(UserError, match="sweep-table:begin"):
        replace_block("# no blocks\n", "x", Path("README.md"), BLOCKS[2].markers)


def test_readme_accuracy_table_is_the_generated_block():
    """The README's accuracy table sits in make readme-tables' block and has a row for each of
    the five materials and the mean (the figures come from accuracy.json, never by hand)."""
    from bench.readme_tables import BEGIN, END, COLUMNS
    text = (REPO / "README.md").read_text()
    block = text.split(BEGIN, 1)[1].split(END, 1)[0]
    assert "Generated by `make readme-tables`" in block and "| " + " | ".join(COLUMNS) + " |" in block
    for m in ("leather", "fabric", "tiles", "metal", "flat", "mean"):
        assert f"| {m} |" in block, m
