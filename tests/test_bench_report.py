"""Per-material report and cross-material summary rendered from a results dict built in code."""
import base64
import re

import numpy as np
import pandas as pd
import pytest

from bench import report, tables
from bench.results import jsonable
from pipeline.io import write_json_atomic
from bench_fixtures import synthetic_results


def test_material_report_files_tables_and_embedded_pngs(tmp_path):
    results, images = synthetic_results()
    report.write_material_report(tmp_path, jsonable(results), images)
    for name in ("backends.csv", "backends.md", "per_image.csv", "per_image.md", "pareto.png",
                 "training_curve.png", "pairs.png", "report.md", "report.html"):
        assert (tmp_path / name).is_file(), name
    bt = pd.read_csv(tmp_path / "backends.csv")
    assert list(bt["backend"]) == ["fp32", "fake_quant", "emulator_fp32", "emulator_half", "cuda"]
    ok = bt[bt["status"] == "ok"]
    assert np.isfinite(ok[["psnr_db", "ssim", "flip", "ms_per_million",
                           "net_ms_per_million"]].to_numpy()).all()
    # The table holds the values of the results, not recomputed ones.
    emu = next(b for b in results["backends"] if b["name"] == "emulator_fp32")
    assert ok.set_index("backend").loc["emulator_fp32", "psnr_db"] == pytest.approx(
        emu["mean_psnr"], rel=1e-5)
    assert ok.set_index("backend").loc["fake_quant", "net_speedup_vs_fake_quant"] == pytest.approx(1.0)
    assert bt.set_index("backend").loc["cuda", "status"].startswith("skipped")
    assert len(pd.read_csv(tmp_path / "per_image.csv")) == 4 * 3
    page = (tmp_path / "report.html").read_text()
    imgs = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(imgs) == 3                  # Pareto plot, training curve, per-pair PSNR
    assert all(base64.b64decode(s)[:8] == b"\x89PNG\r\n\x1a\n" for s in imgs)
    photos = re.findall(r'src="data:image/jpeg;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(photos) == 1 and base64.b64decode(photos[0])[:3] == b"\xff\xd8\xff"  # pairs
    assert "<table" in page and "src=\"http" not in page  # self-contained
    md = (tmp_path / "report.md").read_text()
    assert "| emulator_fp32" in md and "![Pareto plot](pareto.png)" in md
    # The report explains itself: a legend, the pairs behind each figure, the timing spread,
    # and the per-image table linked and collapsed rather than inline.
    assert "## What the names mean" in md and "quantizers bypassed" in md
    assert "## Which pairs each figure uses" in md and "validation" in md
    assert (ok["net_ms_min"] <= ok["net_ms_per_million"]).all()
    assert (ok["net_ms_per_million"] <= ok["net_ms_max"]).all()
    assert ok.set_index("backend").loc["fp32", "net_speedup_vs_fp32"] == pytest.approx(1.0)
    assert "[per_image.csv](per_image.csv)" in md and not re.search(r"\|\s+pair\s+\|", md)
    # Headers in words with units; the legend pairs each with its key; numbers stay short.
    assert "| PSNR (dB)" in md and "| psnr_db" in md and "| size" in md
    assert not re.search(r"\d\.\d{5,}", md)
    assert "<details>" in page and 'href="per_image.csv"' in page


def test_smoke_reports_say_their_timings_are_not_measurements(tmp_path):
    """A smoke profile's report and summary open with the banner; a default one's do not.
    Sizes print in a unit that shows them and the compression ratio is of the exact bytes."""
    results, images = synthetic_results()
    for profile, banner in (("smoke", True), ("default", False)):
        out = tmp_path / profile
        res = jsonable({**results, "profile": profile})
        report.write_material_report(out, res, images)
        md, page = (out / "report.md").read_text(), (out / "report.html").read_text()
        assert ("timings are not measurements" in md) == banner
        assert ('class="banner"' in page) == banner
    assert [tables.bytes_text(n) for n in (512, 20480, 983_040_000, 2.5e9)] == \
        ["512 B", "20.5 kB", "983 MB", "2.5 GB"]
    line = report.size_line({"model_bytes": 20480, "baselines": [{"bytes": 40961}]})
    assert "20.5 kB" in line and "41 kB" in line and "compression 2:1" in line
    line = report.size_line({"model_bytes": 567200, "baselines": [{"bytes": 983040000}]})
    assert "567 kB" in line and "983 MB" in line and "compression 1,733:1" in line


def test_pair_labels_name_the_rank_and_angles():
    results, _ = synthetic_results()
    k = results["heldout"]["pairs"]
    psnr = [30.0 + i for i in range(k)]
    labels = report.pair_labels(results, psnr, [0.1] * k, [0, k - 1])
    assert "worst" in labels[0] and "best" in labels[1]
    assert "view θ" in labels[0] and "light θ" in labels[0]
    assert report.angles([0.0, 0.0, 1.0]) == "θ 0° φ 0°"
    assert report.angles([0.0, -1.0, 0.0]) == "θ 90° φ 270°"
    assert [report.rank_label(r, 64) for r in (0, 31, 32, 40, 63)] == \
        ["worst", "median", "median", "rank 41/64 from worst", "best"]


def test_figures_are_deterministic():
    from bench import plots
    results, images = synthetic_results(k=1)
    series = [{"name": "a", "ms_per_million": 10.0, "flip": 0.1, "psnr_db": 30.0},
              {"name": "b", "ms_per_million": 200.0, "flip": 0.05, "psnr_db": 33.0}]
    assert plots.pareto_png(series, "t") == plots.pareto_png(series, "t")
    args = ([images["ref"][0]], [("model", [images["pred"][0]], [30.0]),
                                 ("nearest", [images["baselines"]["nearest"][0]], [29.0])],
            ["pair 0"])
    assert plots.pairs_png(*args) == plots.pairs_png(*args)
    dist = [("model", [30.0, 20.0, float("inf")]), ("nearest", [25.0, 26.0, 27.0])]
    assert plots.pair_psnr_png(dist, "t") == plots.pair_psnr_png(dist, "t")


def test_labelled_grid_captions_every_image(tmp_path):
    """The render and scene panels: each image pasted at its own size under a caption band
    with text in it, a missing image black, the note below; the same bytes twice."""
    import io

    from PIL import Image

    from bench import plots
    colours = ("red", "green", "blue")
    for c in colours:
        Image.new("RGB", (40, 30), c).save(tmp_path / f"{c}.png")
    rows = [[("red one", tmp_path / "red.png"), ("green", tmp_path / "green.png")],
            [("blue", tmp_path / "blue.png"), ("absent", tmp_path / "none.png")]]
    png = plots.labelled_grid(rows, "a note under the images")
    assert png == plots.labelled_grid(rows, "a note under the images")
    im = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    assert im.shape[1] == 80 and im.shape[0] > 2 * (30 + 20)
    band = im[:20, :40]
    assert (band < 128).any() and (band == 255).any()            # caption text on white
    assert (im[20:50, :40] == [255, 0, 0]).all()                  # the image itself, unscaled
    assert (im[20:50, 40:80] == [0, 128, 0]).all()
    row2 = 20 + 30 + 4
    assert (im[row2 + 20:row2 + 50, 40:80] == 0).all()            # missing: black
    assert (im[2 * row2:, :] < 128).any()                          # the note


def test_pick_pairs_worst_then_median_and_best():
    assert report.pick_pairs([30.0, 10.0, 20.0, float("nan"), 40.0], 3) == [3, 1, 2, 4]
    assert report.pick_pairs([30.0, 10.0, 20.0, float("nan"), 40.0, 35.0, 50.0], 2) == [3, 1, 0, 6]
    assert report.pick_pairs([1.0, 2.0], 5) == [0, 1]
    assert report.pick_pairs([1.0], 0) == []


def test_summary_across_materials(tmp_path):
    for mat, seed in (("leather", 0), ("metal", 1)):
        results, _ = synthetic_results(seed=seed)
        results["material"] = mat
        write_json_atomic(tmp_path / mat / "bench" / "results.json", jsonable(results))
    (tmp_path / "flat" / "bench").mkdir(parents=True)  # a material without results is ignored
    write_json_atomic(tmp_path / "metal" / "stress" / "stress.json", {"cases": [
        {"name": "pole", "passed": True}, {"name": "int32 accumulator bound", "passed": False}]})
    out = report.write_summary(tmp_path)
    md = (out / "summary.md").read_text()
    assert "| metal      | 1/2" in md and "int32 accumulator bound" in md
    st = pd.read_csv(out / "summary.csv")
    assert sorted(set(st["material"])) == ["leather", "metal"]
    assert len(st) == 2 * 4  # four backends ran per material, cuda skipped
    assert (out / "pareto.png").is_file() and "base64" in (out / "summary.html").read_text()
    with pytest.raises(FileNotFoundError, match="no"):
        report.write_summary(tmp_path / "empty")


def test_summary_lists_named_runs_side_by_side(tmp_path):
    """The default run and named runs (build/runs/<run>/<profile>/) in one summary, each with
    its overrides and a working link to its report."""
    profile_dir = tmp_path / "default"
    places = {"default": profile_dir / "leather",
              "hd12": tmp_path / "runs" / "hd12" / "default" / "leather"}
    for seed, (run, root) in enumerate(places.items()):
        results, _ = synthetic_results(seed=seed)
        results["material"] = "leather"
        write_json_atomic(root / "bench" / "results.json", jsonable(results))
        (root / "bench" / "report.html").write_text("<html></html>")
    write_json_atomic(places["hd12"] / "run.json", {"run": "hd12", "overrides": ["train.hd_resolution=12"]})
    out = report.write_summary(profile_dir)
    st = pd.read_csv(out / "summary.csv")
    assert list(st.columns[:2]) == ["run", "material"] and sorted(set(st["run"])) == ["default", "hd12"]
    acc = pd.read_csv(out / "accuracy.csv")
    assert list(acc["run"]) == ["default", "hd12"]
    md = (out / "summary.md").read_text()
    assert "train.hd_resolution=12" in md
    for href in re.findall(r"\]\(([^)]+report\.html)\)", md):
        assert (out / href).resolve().is_file(), href


def test_summary_table_of_no_results_is_empty():
    assert tables.summary_table([]).empty


def test_reports_render_in_headless_chromium(smoke_build, tmp_path):
    """The bench report and the summary load in a real browser (Debian's chromium, headless):
    every section heading has a box, every image decodes and has a caption, no table is wider
    than 1280 px or shows a number of more than 4 significant digits, the pages stay under
    300 KB."""
    import shutil

    from bench.browser import check_page
    build = tmp_path / "build"
    shutil.copytree(smoke_build, build, symlinks=True)
    out = report.write_summary(build / "smoke")
    page = build / "smoke" / "leather" / "bench" / "report.html"
    res = check_page(page)
    heads = [h for h, _ in res["headings"]]
    for want in ("What the names mean", "Backends", "Against the data it was trained on",
                 "Run time against error", "Training curve", "Per image"):
        assert want in heads, (want, heads)
    assert not res["broken"] and not res["hidden"] and len(res["images"]) >= 3
    assert all(shown for _, shown in res["tables"]) and res["bytes"] < 300 * 1024
    summ = check_page(out / "summary.html")
    assert "Accuracy against the grid baselines" in [h for h, _ in summ["headings"]]
    assert not summ["broken"] and not summ["hidden"] and summ["bytes"] < 300 * 1024
    # At 1280 px no table runs off the page, every image has a caption (its alt text) and no
    # table cell shows a number of more than 4 significant digits.
    for r in (res, summ):
        assert not r["wide"] and not r["uncaptioned"] and not r["long_numbers"], \
            (r["wide"], r["uncaptioned"], r["long_numbers"][:10])
