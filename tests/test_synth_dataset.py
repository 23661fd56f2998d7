"""The synth dataset on disk: layout and manifest, EXR format, caches, determinism, resume after
a kill, corruption detection and the loader's checks."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline import directions
from pipeline.config import REPO_ROOT, load_config
from pipeline.io import read_exr, sha256_file

from pipeline.formats import dataset as ds
from synth.stage import render_dataset

SMALL = ["synth.n_dirs=2", "synth.resolution=8", "synth.samples_per_axis=2",
         "synth.heldout_pairs=3", "synth.validation_pairs=2", "synth.mirror_pairs=0",
         "synth.edge_pairs=0"]


def cfg_of(material="leather", sets=SMALL):
    return load_config("smoke", material, sets)


def files_of(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "synth"
    cfg = cfg_of()
    return cfg, out, render_dataset(cfg, out)


def test_layout_manifest_and_exr_format(clean_run):
    import OpenImageIO as oiio

    cfg, out, man = clean_run
    n, r, k = 2, 8, 3
    assert man["resolution"] == r and man["n_dirs"] == n and man["lift"] == "orthographic"
    assert man["config_hash"] and man["renderer"]["versions"]["mitsuba"]
    assert man["renderer"]["path"] == "traced"
    assert man["parallax"] == "corrected"              # synth.parallax auto with Mitsuba
    vec = np.array(man["grid"]["directions"]["vectors"])
    sq = np.array(man["grid"]["directions"]["squares"])
    np.testing.assert_array_equal(vec, directions.grid_directions(n))
    np.testing.assert_array_equal(sq, directions.grid_squares(n))
    held = directions.heldout_pairs(k, cfg.synth.heldout_seed, n=n)
    np.testing.assert_array_equal(np.array(man["heldout"]["wo"]), held.wo)
    np.testing.assert_array_equal(np.array(man["heldout"]["si"]), held.si)
    for rel, rec in man["files"].items():
        assert sha256_file(out / rel) == rec["sha256"], rel
    assert set(man["grid"]["files"]) <= set(man["files"])
    # Standard tools open the images: half float, zip, one view stacked as n² images.
    inp = oiio.ImageInput.open(str(out / ds.grid_file(1)))
    spec = inp.spec()
    inp.close()
    assert (spec.width, spec.height, spec.nchannels) == (r, n * n * r, 3)
    assert spec.format == oiio.HALF and spec.get_string_attribute("compression") == "zip"
    for name in ("base_color", "roughness", "metallic", "height"):
        assert (out / "maps" / f"{name}.exr").is_file()


def test_caches_are_the_exrs_and_load(clean_run):
    cfg, out, man = clean_run
    d = ds.load(out, verify=True)
    n, r = 2, 8
    assert d.grid_images.shape == (n ** 4, r, r, 3) and d.grid_images.dtype == np.float16
    assert d.heldout_images.shape == (3, r, r, 3)
    assert d.validation_images.shape == (2, r, r, 3)
    val = directions.heldout_pairs(2, cfg.synth.validation_seed, n=n)
    np.testing.assert_array_equal(d.validation_wo, val.wo.astype(np.float32))
    assert cfg.synth.validation_seed != cfg.synth.heldout_seed
    assert isinstance(d.grid_images, np.memmap)
    pairs = directions.grid_pairs(n)
    np.testing.assert_array_equal(d.grid_wo, pairs.wo.astype(np.float32))
    np.testing.assert_array_equal(d.grid_wi, pairs.wi.astype(np.float32))
    for io in range(n * n):
        view = read_exr(out / ds.grid_file(io)).reshape(n * n, r, r, 3)
        np.testing.assert_array_equal(d.grid_images[io * n * n:(io + 1) * n * n], view)
    np.testing.assert_array_equal(d.heldout_images[2], read_exr(out / ds.heldout_file(2)))
    assert d.hash == sha256_file(out / ds.MANIFEST)
    assert np.all(np.isfinite(d.grid_images)) and d.grid_images.min() >= 0
    assert d.grid_images.max() > 0


def test_determinism_byte_identical(clean_run, tmp_path):
    cfg, out, _ = clean_run
    again = tmp_path / "synth"
    render_dataset(cfg, again)
    a, b = files_of(out), files_of(again)
    assert a.keys() == b.keys()
    for rel in a:
        assert a[rel] == b[rel], rel


def test_corrupt_files_rerendered_with_message(clean_run, tmp_path, caplog):
    cfg, out, _ = clean_run
    work = tmp_path / "synth"
    render_dataset(cfg, work)
    v0, v2, h1 = (work / ds.grid_file(0), work / ds.grid_file(2), work / ds.heldout_file(1))
    data = v0.read_bytes()
    v0.write_bytes(data[: len(data) // 2])                        # truncated
    b = bytearray(h1.read_bytes())
    b[-5] ^= 0xFF                                                 # one flipped byte
    h1.write_bytes(bytes(b))
    v2.unlink()                                                   # missing
    untouched = work / ds.grid_file(1)
    mtime = untouched.stat().st_mtime_ns
    with caplog.at_level("WARNING", logger="btf.synth"):
        render_dataset(cfg, work)
    text = caplog.text
    assert "view_0000.exr" in text and "checksum" in text
    assert "pair_0001.exr" in text
    assert untouched.stat().st_mtime_ns == mtime                  # complete files are kept
    a, b = files_of(out), files_of(work)
    for rel in a:
        assert a[rel] == b[rel], rel


def test_cache_rebuilt_when_an_exr_changes(clean_run, tmp_path):
    cfg, out, man = clean_run
    work = tmp_path / "synth"
    render_dataset(cfg, work)
    # Replace view 3's images by other valid ones recorded under the same render key.
    new = np.full((4, 8, 8, 3), 0.25, np.float32)
    ds.write_images(work, ds.grid_file(3), new, man["render_key"])
    render_dataset(cfg, work)
    d = ds.load(work, verify=True)
    np.testing.assert_array_equal(d.grid_images[12:16], new.astype(np.float16))
    assert not np.array_equal(d.grid_images[12:16], ds.load(out).grid_images[12:16])


def test_loader_names_the_bad_file(clean_run, tmp_path):
    cfg, out, _ = clean_run
    work = tmp_path / "synth"
    render_dataset(cfg, work)
    cache = work / ds.CACHE_GRID
    cache.write_bytes(cache.read_bytes()[:-64])
    with pytest.raises(ds.DatasetError, match="cache_grid.f16.npy"):
        ds.load(work)
    render_dataset(cfg, work)                                     # repaired
    ds.load(work, verify=True)
    h = work / ds.heldout_file(0)
    b = bytearray(h.read_bytes())
    b[100] ^= 1
    h.write_bytes(bytes(b))
    ds.load(work)                                                 # sizes still match
    with pytest.raises(ds.DatasetError, match="pair_0000.exr"):
        ds.load(work, verify=True)
    (work / ds.MANIFEST).unlink()
    with pytest.raises(ds.DatasetError, match="manifest"):
        ds.load(work)


def test_flat_material_uses_the_fast_path(tmp_path):
    man = render_dataset(cfg_of("flat"), tmp_path / "synth")
    assert man["renderer"]["path"] == "flat" and "height" not in man["maps"]


def _cli(build: Path, *extra):
    env = dict(os.environ, CI="true", PYTHONPATH=str(REPO_ROOT))
    return [sys.executable, "-m", "synth", "--profile", "smoke", "--material", "tiles",
            "--build-dir", str(build), "--set", "synth.n_dirs=6", "--set", "synth.resolution=64",
            "--set", "synth.samples_per_axis=2", *extra], env


def test_resume_after_kill_matches_clean_run(tmp_path):
    clean, killed = tmp_path / "clean", tmp_path / "killed"
    cmd, env = _cli(clean)
    subprocess.run(cmd, env=env, cwd=REPO_ROOT, check=True, capture_output=True, timeout=120)
    cmd, env = _cli(killed)
    proc = subprocess.Popen(cmd, env=env, cwd=REPO_ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    grid = killed / "smoke" / "tiles" / "synth" / "grid"
    t0 = time.time()
    while proc.poll() is None and len(list(grid.glob("view_*.exr"))) < 3 and time.time() - t0 < 60:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = len(list(grid.glob("view_*.exr")))
    assert 3 <= partial < 36, f"kill landed at {partial} of 36 views; the test needs mid-way"
    folder = killed / "smoke" / "tiles" / "synth"
    assert not (folder / ".stamp.json").exists() and not (folder / ds.MANIFEST).exists()
    mtimes = {p.name: p.stat().st_mtime_ns for p in grid.glob("view_*.exr")}
    res = subprocess.run(cmd, env=env, cwd=REPO_ROOT, check=True, capture_output=True, text=True,
                         timeout=120)
    assert "resuming" in res.stderr and "M samples/s" in res.stderr   # throughput reported
    kept = sum(p.stat().st_mtime_ns == mtimes.get(p.name) for p in grid.glob("view_*.exr"))
    assert kept >= partial - 1      # at most the file being renamed at the kill is redone
    a = files_of(clean / "smoke" / "tiles" / "synth")
    b = files_of(folder)
    a.pop(".stamp.json")
    b.pop(".stamp.json")
    assert a.keys() == b.keys()
    for rel in a:
        assert a[rel] == b[rel], rel
    assert not any(p.name.startswith(".tmp-") for p in folder.rglob("*"))
    # A complete dataset is skipped by the stage runner.
    res = subprocess.run(cmd, env=env, cwd=REPO_ROOT, check=True, capture_output=True, text=True)
    assert "up to date" in res.stderr


def test_scalar_fallback_matches_llvm(tmp_path):
    """Without LLVM 19 the stage renders with scalar_rgb one sample at a time; the images agree
    with the vectorized variant up to float16 rounding."""
    sets = ["synth.n_dirs=2", "synth.resolution=8", "synth.samples_per_axis=2",
            "synth.heldout_pairs=2"]
    outs = {}
    for variant in ("scalar_rgb", "llvm_ad_rgb"):
        build = tmp_path / variant
        cmd = [sys.executable, "-m", "synth", "--profile", "smoke", "--material", "tiles",
               "--build-dir", str(build), "--set", f"mitsuba.variant={variant}"]
        for s in sets:
            cmd += ["--set", s]
        env = dict(os.environ, CI="true", PYTHONPATH=str(REPO_ROOT))
        subprocess.run(cmd, env=env, cwd=REPO_ROOT, check=True, capture_output=True, timeout=120)
        outs[variant] = ds.load(build / "smoke" / "tiles" / "synth", verify=True)
    a, b = outs["scalar_rgb"], outs["llvm_ad_rgb"]
    assert a.manifest["renderer"]["variant"] == "scalar_rgb"
    assert b.manifest["renderer"]["variant"] == "llvm_ad_rgb"
    for x, y in ((a.grid_images, b.grid_images), (a.heldout_images, b.heldout_images)):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        assert y.max() > 0
        assert np.max(np.abs(x - y) / np.maximum(np.abs(y), 1e-3)) < 2e-3


def test_image_material_end_to_end(tmp_path, caplog):
    """A material from image files: the files are stage inputs, their checksums enter the
    manifest, and editing one re-renders the images."""
    import OpenImageIO as oiio

    from synth.stage import STAGE
    from pipeline.stage import make_context

    png = tmp_path / "albedo.png"
    rng = np.random.default_rng(1)

    def write_png(pixels):
        out = oiio.ImageOutput.create(str(png))
        assert out.open(str(png), oiio.ImageSpec(8, 8, 3, oiio.UINT8))
        assert out.write_image(pixels)
        out.close()

    write_png(rng.integers(0, 256, (8, 8, 3), dtype=np.uint8))
    cfg = load_config("smoke", "flat", ["material.generator=image",
                                        f"material.params.base_color={png}", *SMALL])
    assert STAGE.inputs(make_context(STAGE, cfg, tmp_path)) == [png]
    out = tmp_path / "synth"
    man = render_dataset(cfg, out)
    assert man["inputs"] == {str(png): sha256_file(png)} and man["renderer"]["path"] == "flat"
    before = ds.load(out).grid_images.copy()
    write_png(rng.integers(0, 256, (8, 8, 3), dtype=np.uint8))
    with caplog.at_level("WARNING", logger="btf.synth"):
        render_dataset(cfg, out)
    # One line for all files re-rendered for the same reason, with their count.
    stale = [r.getMessage() for r in caplog.records if "rendered under another config" in r.getMessage()]
    n_files = len(man["grid"]["files"]) + man["heldout"]["pairs"] + man["validation"]["pairs"]
    assert len(stale) == 1 and stale[0].startswith(f"{n_files} files: "), stale
    assert not np.array_equal(ds.load(out, verify=True).grid_images, before)


def test_smaller_config_drops_stale_files(tmp_path):
    out = tmp_path / "synth"
    render_dataset(cfg_of("tiles", ["synth.n_dirs=3", "synth.resolution=8",
                                    "synth.heldout_pairs=4", "synth.validation_pairs=3"]), out)
    assert (out / ds.grid_file(8)).is_file()
    assert (out / ds.split_file("validation", 2)).is_file()
    man = render_dataset(cfg_of("tiles", SMALL), out)
    exrs = sorted(str(p.relative_to(out)) for p in out.rglob("*.exr"))
    assert exrs == sorted(man["files"].keys() - {ds.CACHE_GRID, ds.CACHE_HELDOUT,
                                                 ds.CACHE_VALIDATION})
    assert len(list((out / ds.JOURNAL).glob("*.json"))) == 4 + 3 + 2
    ds.load(out, verify=True)


def test_mirror_split_renders_alone_when_its_settings_change(tmp_path):
    """The near-mirror split: rendered beside the grid, loaded with its directions; a change of
    its settings renders it again and keeps every other file's bytes; at 0 pairs it is gone."""
    out = tmp_path / "synth"
    sets = [x for x in SMALL if "mirror_pairs" not in x]
    man = render_dataset(cfg_of("leather", [*sets, "synth.mirror_pairs=3"]), out)
    assert man["mirror"]["pairs"] == 3 and man["mirror"]["max_deg"] == 15.0
    d = ds.load(out, verify=True)
    assert d.mirror_images.shape == (3, 8, 8, 3) and d.mirror_deg == 15.0
    h = d.mirror_wo.astype(np.float64) + d.mirror_wi
    assert np.degrees(np.arccos(h[:, 2] / np.linalg.norm(h, axis=1))).max() <= 15.0 + 1e-4
    others = {k: v for k, v in files_of(out).items() if not k.startswith(("mirror", ".journal",
              "cache_mirror", "manifest"))}
    man = render_dataset(cfg_of("leather", [*sets, "synth.mirror_pairs=5", "synth.mirror_deg=4"]), out)
    again = {k: v for k, v in files_of(out).items() if k in others}
    assert again == others                     # grid, test and validation untouched
    d = ds.load(out, verify=True)
    assert d.mirror_images.shape[0] == 5 and d.mirror_deg == 4.0
    render_dataset(cfg_of("leather", [*sets, "synth.mirror_pairs=0"]), out)
    d = ds.load(out, verify=True)
    assert d.mirror_images.shape[0] == 0 and not list(out.glob("mirror/*.exr"))
    assert not (out / ds.cache_file("mirror")).exists()


def test_edge_split_lies_beyond_the_ring_and_renders_alone(tmp_path):
    """The beyond-the-ring split: every pair has its view or light outside the grid's outer ring,
    its images are the renderer's at those directions (the same bytes as the test split gives
    for a pair it shares), and a change of its settings keeps every other file's bytes."""
    out = tmp_path / "synth"
    sets = [x for x in SMALL if "edge_pairs" not in x]
    man = render_dataset(cfg_of("leather", [*sets, "synth.edge_pairs=5"]), out)
    assert man["edge"]["pairs"] == 5
    d = ds.load(out, verify=True)
    assert d.edge_images.shape == (5, 8, 8, 3) and np.isfinite(np.asarray(d.edge_images, np.float32)).all()
    so, si = (np.asarray(man["edge"][k], np.float64).reshape(-1, 2) for k in ("so", "si"))
    lo, hi = directions.ring_bounds(2)
    assert (((so < lo) | (so > hi)).any(1) | ((si < lo) | (si > hi)).any(1)).all()
    np.testing.assert_allclose(d.edge_wo, directions.square_to_hemisphere(so), atol=1e-6)
    others = {k: v for k, v in files_of(out).items() if not k.startswith(("edge", ".journal",
              "cache_edge", "manifest"))}
    render_dataset(cfg_of("leather", [*sets, "synth.edge_pairs=3", "synth.edge_seed=4"]), out)
    assert {k: v for k, v in files_of(out).items() if k in others} == others
    assert ds.load(out, verify=True).edge_images.shape[0] == 3
    render_dataset(cfg_of("leather", [*sets, "synth.edge_pairs=0"]), out)
    assert ds.load(out, verify=True).edge_images.shape[0] == 0
    assert not list(out.glob("edge/*.exr")) and not (out / ds.cache_file("edge")).exists()


def test_nonfinite_render_stops_synth_naming_the_pair(tmp_path, monkeypatch):
    """A renderer that returns NaN (what specular=inf made: a dataset of zeros, one warning,
    exit 0) stops synth with the file, the pair's directions and the texel; nothing is written
    for that pair, and a clean renderer afterwards completes the dataset."""
    from pipeline.stage import StageError
    from synth import renderers

    real = renderers.make

    def poisoned(*a, **k):
        r = real(*a, **k)
        pairs = r.render_pairs

        def render_pairs(wo, wi, **kw):
            images = np.array(pairs(wo, wi, **kw))
            images[0, 5, 3, 1] = np.nan
            return images
        r.render_pairs = render_pairs
        return r

    monkeypatch.setattr(renderers, "make", poisoned)
    cfg = cfg_of()
    out = tmp_path / "synth"
    with pytest.raises(StageError, match=r"(heldout|validation)/pair_\d+\.exr: the renderer gave nan at texel \(x 3, y 5\) "
                                         r"channel G for wo \(.*\), wi \(.*\)"):
        render_dataset(cfg, out)
    assert not (out / ds.MANIFEST).exists()
    monkeypatch.setattr(renderers, "make", real)
    render_dataset(cfg, out)
    assert ds.load(out, verify=True) is not None
