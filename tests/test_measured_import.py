"""Measured BTFs imported as datasets (synth/importer.py, synth/import_btf.py): an analytic BTF
written as a UBO2014 file imports with its values and directions in the project's convention,
the test and validation pairs are measured pairs kept out of training (and out of the resampled
grid), a killed import resumes to the same bytes, the nearest-pair search where there is no grid,
clean errors, and `make import` + `make all` end to end."""
from __future__ import annotations

import os
import subprocess

import numpy as np
import pytest

from pipeline.config import REPO_ROOT, load_config
from pipeline.formats import dataset as ds
from pipeline.gridlookup import PairLookup
from pipeline.io import write_exr
from synth import importer
from synth.import_btf import main as import_main, register
from ubo_writer import BtfSpec, btf_bytes

HALF_RTOL = 2 ** -10          # a float16 cache holds a value to half an ulp: 2^-11 relative


def _to_dir(a):
    a = np.asarray(a, np.float64)
    return np.stack([np.cos(a[:, 1]) * np.sin(a[:, 0]), np.sin(a[:, 1]) * np.sin(a[:, 0]),
                     np.cos(a[:, 0])], 1)


def _closed_form(albedo, gloss, wo, wi):
    """[P, W·H, 3]: albedo·cos θi/π + gloss·(h·n)^20, the analytic BTF of the file."""
    h = wo + wi
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    return (albedo[None] * wi[:, None, 2:3] / np.pi + gloss[None, :, None] * h[:, None, 2:3] ** 20)


def analytic_btf(path, n=8, w=8, seed=3, cosine_flag=1, rgb_scale=(1.0, 1.0, 1.0)):
    """A UBO2014 file (float scalars, RGB, rank 2) of the analytic BTF over n views × n lights
    (views and lights drawn separately); returns (albedo, gloss). With cosine_flag 0 the file
    stores the values without cos θi (the diffuse term albedo/π, the lobe over cos θi) and
    says so; rgb_scale goes into the header."""
    rng = np.random.default_rng(seed)
    ang = lambda s: np.stack([np.random.default_rng(s).uniform(0.05, 1.3, n),
                              np.random.default_rng(s + 1).uniform(-np.pi, np.pi, n)], 1).astype(np.float32)
    views, lights = ang(seed + 10), ang(seed + 20)
    wo, wi = _to_dir(views), _to_dir(lights)
    albedo, gloss = rng.uniform(0.1, 0.9, (w * w, 3)), rng.uniform(0.0, 0.3, w * w)
    vv, ll = np.divmod(np.arange(n * n), n)
    h = wo[vv] + wi[ll]
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    cos = wi[ll, 2] if cosine_flag else np.ones(n * n)
    lobe = h[:, 2] ** 20 / (1.0 if cosine_flag else wi[ll, 2])
    spec = BtfSpec(view_angles=views, light_angles=lights, width=w, height=w,
                   u=[np.stack([cos / np.pi, lobe], 1)] * 3,
                   svt=[np.stack([albedo[:, c], gloss], 1) for c in range(3)], scalar=4,
                   cosine_flag=cosine_flag, rgb_scale=rgb_scale)
    path.write_bytes(btf_bytes(spec))
    return albedo, gloss


def _cfg(build, source, name="measured-test", sets=(), **params):
    register(build, name, {"generator": "measured", "seed": 0, "output_space": "linear",
                           "params": {"source": str(source), **params}})
    return load_config("smoke", name, ["synth.heldout_pairs=6", "synth.validation_pairs=5", *sets],
                       build_dir=build)


def test_analytic_ubo_file_imports_in_the_project_convention(tmp_path):
    albedo, gloss = analytic_btf(tmp_path / "a.btf")
    cfg = _cfg(tmp_path / "b", tmp_path / "a.btf")
    out = tmp_path / "ds"
    man = importer.import_dataset(cfg, out)
    d = ds.load(out, verify=True)
    assert d.grid_kind == "pairs" and d.n_dirs == 0 and d.resolution == 8
    test, val, train = (np.array(man[k]["source_pairs"]) for k in ("heldout", "validation", "grid"))
    assert (len(test), len(val), len(train)) == (6, 5, 64 - 11)
    assert np.array_equal(np.sort(np.concatenate([test, val, train])), np.arange(64))
    for images, wo, wi in (d.split("heldout"), d.split("validation"),
                           (d.grid_images, d.grid_wo, d.grid_wi)):
        want = _closed_form(albedo, gloss, np.asarray(wo, np.float64), np.asarray(wi, np.float64))
        got = np.asarray(images, np.float64).reshape(want.shape)
        # float32 directions in the manifest's float32 copy: 1e-6 on top of float16 rounding.
        assert np.allclose(got, want, rtol=HALF_RTOL, atol=1e-5)
    # The square points are those of the directions (what the baselines and training search).
    from pipeline.directions import hemisphere_to_square
    so, si = d.squares("heldout")
    assert np.allclose(so, hemisphere_to_square(np.asarray(d.heldout_wo, np.float64)), atol=1e-6)


@pytest.mark.parametrize("flag, cosine, rgb_scale, factor, warns", [
    (1, "file", "ignore", 1.0, []),
    (0, "file", "ignore", 1.0, []),                       # multiplied in, as the flag says
    (0, "as_stored", "ignore", "no cos", ["cosine flag (0) says the values exclude"]),
    (1, "multiply", "ignore", "cos twice", ["already include cos θi: they get it twice"]),
    (1, "file", "apply", "scale", []),
    (1, "file", "ignore-scaled", 1.0, ["RGB scale is [2.0, 1.0, 0.5]; it is recorded and not applied"]),
])
def test_header_cosine_flag_and_rgb_scale(tmp_path, caplog, flag, cosine, rgb_scale, factor, warns):
    """The cosine flag decides whether cos θi is multiplied in (the project's values include it),
    a setting that contradicts it is warned about, and the RGB scale is applied only on request."""
    scaled = rgb_scale != "ignore"
    scale = (2.0, 1.0, 0.5) if scaled else (1.0, 1.0, 1.0)
    albedo, gloss = analytic_btf(tmp_path / "a.btf", cosine_flag=flag, rgb_scale=scale)
    cfg = _cfg(tmp_path / "b", tmp_path / "a.btf", cosine=cosine,
               rgb_scale="apply" if rgb_scale == "apply" else "ignore")
    with caplog.at_level("INFO"):
        man = importer.import_dataset(cfg, tmp_path / "ds")
    d = ds.load(tmp_path / "ds", verify=True)
    images, wo, wi = d.split("heldout")
    wo, wi = np.asarray(wo, np.float64), np.asarray(wi, np.float64)
    want = _closed_form(albedo, gloss, wo, wi)
    if factor == "no cos":
        want = want / wi[:, None, 2:3]
    elif factor == "cos twice":
        want = want * wi[:, None, 2:3]
    elif factor == "scale":
        want = want * np.array(scale)
    got = np.asarray(images, np.float64).reshape(want.shape)
    assert np.allclose(got, want, rtol=HALF_RTOL, atol=1e-5)
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == len(warns) and all(w in m for w, m in zip(warns, warned)), warned
    assert man["source"]["header"]["cosine_flag"] == flag
    assert man["source"]["header"]["rgb_scale"] == list(scale)


def test_import_resumes_after_a_kill_to_the_same_bytes(tmp_path, monkeypatch):
    analytic_btf(tmp_path / "a.btf", n=8, w=8)
    cfg = _cfg(tmp_path / "b", tmp_path / "a.btf")
    monkeypatch.setattr(importer, "CHUNK_BYTES", 8 * 8 * 3 * 8 * 5)     # 5 pairs per chunk
    importer.import_dataset(cfg, tmp_path / "whole")
    calls = []

    def kill(done):
        calls.append(done)
        if len(calls) == 4:                  # the test and validation caches, then mid-training
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        importer.import_dataset(cfg, tmp_path / "killed", after_chunk=kill)
    assert not (tmp_path / "killed" / ds.MANIFEST).exists()
    assert (tmp_path / "killed" / (ds.CACHE_GRID + ".partial")).is_file()
    resumed = []
    importer.import_dataset(cfg, tmp_path / "killed", after_chunk=resumed.append)
    assert resumed[0] == 10                  # went on after the 5 training pairs already written
    for name in (ds.CACHE_GRID, ds.cache_file("heldout"), ds.cache_file("validation")):
        assert (tmp_path / "killed" / name).read_bytes() == (tmp_path / "whole" / name).read_bytes()
    ds.load(tmp_path / "killed", verify=True)


def _exr_source(folder, n_pairs=40, size=4, seed=0, scale_pairs=(), scale=1.0):
    """A folder of EXRs at random directions; the images of scale_pairs multiplied by scale."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    wo = _to_dir(np.stack([rng.uniform(0, 1.2, n_pairs), rng.uniform(-3, 3, n_pairs)], 1))
    wi = _to_dir(np.stack([rng.uniform(0, 1.2, n_pairs), rng.uniform(-3, 3, n_pairs)], 1))
    rows = []
    for k in range(n_pairs):
        img = rng.uniform(0.0, 1.0, (size, size, 3)).astype(np.float32)
        if k in scale_pairs:
            img = img * np.float32(scale)
        write_exr(folder / f"p{k:03d}.exr", img, half=False)
        rows.append(",".join([f"p{k:03d}.exr", *(repr(float(v)) for v in (*wo[k], *wi[k]))]))
    (folder / "pairs.csv").write_text("file,wo_x,wo_y,wo_z,wi_x,wi_y,wi_z\n" + "\n".join(rows) + "\n")


def test_resampled_grid_reads_training_pairs_only(tmp_path):
    """With resample: grid the training set is the concentric grid blended from the measured
    training pairs. Changing every test and validation image leaves it byte for byte the same,
    and each grid image is the Shepard blend of its 16 nearest training pairs (computed here by
    brute force)."""
    _exr_source(tmp_path / "src")
    cfg = _cfg(tmp_path / "b", tmp_path / "src", sets=["synth.n_dirs=2"], resample="grid")
    man = importer.import_dataset(cfg, tmp_path / "one")
    held = set(man["heldout"]["source_pairs"]) | set(man["validation"]["source_pairs"])
    _exr_source(tmp_path / "src2", scale_pairs=held, scale=7.0)
    cfg2 = _cfg(tmp_path / "b2", tmp_path / "src2", sets=["synth.n_dirs=2"], resample="grid")
    importer.import_dataset(cfg2, tmp_path / "two")
    one, two = ds.load(tmp_path / "one", verify=True), ds.load(tmp_path / "two", verify=True)
    assert one.grid_kind == "concentric" and one.n_pairs == 16
    assert np.array_equal(np.asarray(one.grid_images), np.asarray(two.grid_images))
    assert not np.array_equal(np.asarray(one.heldout_images), np.asarray(two.heldout_images))
    # Brute-force Shepard at grid pair 5 from the source images themselves.
    from pipeline.directions import hemisphere_to_square
    from pipeline.formats import exr_folder
    src = exr_folder.read(tmp_path / "src")
    wo, wi = src.pair_directions()
    train = np.array(man["grid"]["resampled_from"]["pairs"])
    pts = np.concatenate([hemisphere_to_square(wo[train]), hemisphere_to_square(wi[train])], 1)
    q = np.concatenate([one.grid_so[5], one.grid_si[5]])
    dist = np.linalg.norm(pts - q, axis=1)
    near = np.argsort(dist)[:16]
    w = 1 / dist[near] ** 2
    want = sum(w[j] / w.sum() * src.pair_image(int(train[near[j]])).astype(np.float16).astype(np.float64)
               for j in range(16))
    assert np.allclose(np.asarray(one.grid_images[5], np.float64), want, rtol=HALF_RTOL, atol=1e-6)


def test_pair_lookup_off_the_grid_is_the_nearest_pair_search():
    rng = np.random.default_rng(1)
    so, si = rng.random((50, 2)), rng.random((50, 2))
    look = PairLookup(0, so, si)
    qo, qi = rng.random((20, 2)), rng.random((20, 2))
    idx, w = look.weights(qo, qi, "nearest")
    brute = np.argmin(np.linalg.norm(np.concatenate([so, si], 1)[None]
                                     - np.concatenate([qo, qi], 1)[:, None], axis=2), axis=1)
    assert np.array_equal(idx[:, 0], brute) and np.all(w == 1)
    idx, w = look.weights(qo, qi, "linear")
    assert idx.shape == (20, 16) and np.allclose(w.sum(1), 1) and np.all(w > 0)
    idx, w = look.weights(so[:3], si[:3], "linear")          # a listed pair takes itself alone
    assert np.array_equal(idx[:, 0], [0, 1, 2]) and np.array_equal(w[:, 0], [1, 1, 1])


def test_area_resampling_and_crop_closed_form():
    a = importer.area_matrix(6, 3)
    assert np.allclose(a, np.kron(np.eye(3), [[0.5, 0.5]]))
    b = importer.area_matrix(5, 3)                            # fractional overlaps
    assert np.allclose(b.sum(1), 1) and np.allclose(b[0], [0.6, 0.4, 0, 0, 0])
    # Crop then halve: each output texel is the mean of 2×2 source pixels, which for a plane
    # a·x + b·y is the plane at their centre.
    imap = importer.ImageMap(9, 12, {"crop": [2, 1, 8], "resolution": 4}, "p", "src")
    y, x = np.mgrid[0:9, 0:12].astype(np.float64)
    img = np.repeat((2 * x + 3 * y)[None, :, :, None], 3, axis=3)
    out = imap(img)
    cx = 2 + 2 * np.arange(4) + 0.5
    cy = 1 + 2 * np.arange(4) + 0.5
    assert out.shape == (1, 4, 4, 3)
    assert np.allclose(out[0, :, :, 1], 2 * cx[None, :] + 3 * cy[:, None])


def test_pairs_manifest_checks(tmp_path):
    analytic_btf(tmp_path / "a.btf", n=4, w=4)
    out = tmp_path / "ds"
    importer.import_dataset(_cfg(tmp_path / "b", tmp_path / "a.btf",
                                 sets=["synth.heldout_pairs=2", "synth.validation_pairs=2"]), out)
    import json
    man = json.loads((out / ds.MANIFEST).read_text())
    man["grid"]["wo"] = man["grid"]["wo"][:-1]
    (out / ds.MANIFEST).write_text(json.dumps(man))
    with pytest.raises(ds.DatasetError, match="grid.wo and .* grid.wi directions, .* cached pairs"):
        ds.load(out)


@pytest.mark.parametrize("case,expect", [
    ("config_name", "'leather' is defined in"),
    ("missing", "no such file or folder"),
    ("crop", "crop: \\[0, 0, 99\\] reaches past the 4×4 images"),
    ("too_many", "leave none of the source's 16 pairs to train on"),
    ("not_btf", "not a .btf file or a folder"),
])
def test_import_errors_are_one_line(tmp_path, capsys, case, expect):
    analytic_btf(tmp_path / "a.btf", n=4, w=4)
    (tmp_path / "x.txt").write_text("hello")
    args = {"config_name": [str(tmp_path / "a.btf"), "--material", "leather"],
            "missing": [str(tmp_path / "nope.btf")],
            "crop": [str(tmp_path / "a.btf"), "--crop", "0", "0", "99"],
            "too_many": [str(tmp_path / "a.btf"), "--set", "synth.heldout_pairs=10",
                         "--set", "synth.validation_pairs=6"],
            "not_btf": [str(tmp_path / "x.txt")]}[case]
    code = import_main([*args, "--profile", "smoke", "--build-dir", str(tmp_path / "b")])
    err = capsys.readouterr().err
    assert code != 0 and "Traceback" not in err
    assert __import__("re").search(expect, err), err
    # A failed import leaves no material registered (too_many failed after registering it).
    from pipeline.config import IMPORTED_DIR
    assert not list((tmp_path / "b" / IMPORTED_DIR).glob("*.yaml"))


def test_make_import_then_make_all_reports_test_psnr(tmp_path):
    """The user's path: make import BTF=… MATERIAL=…, then make all MATERIAL=… on the smoke
    profile; the report shows the test (held-out) PSNR of the imported pairs."""
    analytic_btf(tmp_path / "tiny.btf", n=10, w=8)
    env = {**os.environ, "BTF_BUILD": str(tmp_path / "build"), "CI": "true"}
    run = lambda *a: subprocess.run(["make", "-s", "-C", str(REPO_ROOT), *a], env=env,
                                    capture_output=True, text=True, timeout=600)
    r = run("import", f"BTF={tmp_path / 'tiny.btf'}", "MATERIAL=tinyubo", "PROFILE=smoke")
    assert r.returncode == 0, r.stdout + r.stderr
    # Smaller timings than the smoke profile's (the figures are not what is checked here).
    r = run("all", "MATERIAL=tinyubo", "PROFILE=smoke",
            "SET=train.epochs=1 bench.repeats=1 bench.warmup=0 bench.samples=4096 bench.slow_samples=2048")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "synth: up to date" in r.stdout + r.stderr      # the import is the synth stage
    report = (tmp_path / "build" / "smoke" / "tinyubo" / "bench" / "report.md").read_text()
    assert "Held-out pairs: 4" in report and "an imported measured BTF" in report
    import json
    res = json.loads((tmp_path / "build" / "smoke" / "tinyubo" / "bench" / "results.json").read_text())
    assert res["dataset"] == {"kind": "pairs", "training_pairs": 92, "source": "measured"}
    shipped = next(b for b in res["backends"] if b["name"] == "emulator_fp32")
    assert np.isfinite(shipped["mean_psnr"]) and shipped["mean_psnr"] > 5


def test_parallax_correction_is_refused_for_a_measured_btf(tmp_path):
    from pipeline.config import ConfigError

    analytic_btf(tmp_path / "a.btf")
    cfg = _cfg(tmp_path / "b", tmp_path / "a.btf", sets=["synth.parallax=corrected"])
    with pytest.raises(ConfigError, match=r"synth.parallax: 'corrected' applies to rendered"):
        importer.import_dataset(cfg, tmp_path / "ds")
    assert not (tmp_path / "ds").exists()


def test_a_cast_shadow_falls_away_from_the_light(tmp_path):
    """The texel frame of a measured BTF (docs/conventions.md): a block standing on a plane,
    written as btflib reads a file (texel (x, y) is column x and row y, and a direction's
    (cos φ sin θ, sin φ sin θ, cos θ) is in the frame of x and y). After the import, every image's
    shadow lies on the side of the block away from its light, in the dataset's own texel frame
    and directions. A row flip, a transpose or φ → −φ anywhere in the reader or the importer
    would put some shadow on the lit side (the lights come from four quadrants)."""
    n, size = 4, 24
    views = np.stack([np.full(n, 0.3), np.linspace(0, 5, n)], 1).astype(np.float32)
    lights = np.stack([np.full(n, np.radians(60)), np.radians([20, 110, 200, 290])], 1).astype(np.float32)
    wi = _to_dir(lights)
    yy, xx = np.mgrid[0:size, 0:size] + 0.5                 # row y, column x
    block = (np.abs(xx - 12) < 3) & (np.abs(yy - 12) < 3)   # 6 × 6 texels, 4 texels high
    images = []
    for v in range(n):
        for l in range(n):
            d = wi[l, :2] / wi[l, 2]                          # horizontal run per unit of height
            lit = np.ones((size, size), bool)
            for t in np.linspace(0.05, 4.0, 80):               # march towards the light
                px, py = xx + d[0] * t, yy + d[1] * t
                inside = (np.abs(px - 12) < 3) & (np.abs(py - 12) < 3)
                lit &= ~inside
            images.append(np.where(block, 0.9, np.where(lit, 0.6, 0.1)) * wi[l, 2])
    channels = np.stack(images).reshape(n * n, size * size)  # [pairs, texels], row-major texels
    spec = BtfSpec(view_angles=views, light_angles=lights, width=size, height=size,
                   u=[np.eye(n * n)] * 3, svt=[channels.T] * 3, scalar=4)
    (tmp_path / "block.btf").write_bytes(btf_bytes(spec))
    cfg = _cfg(tmp_path / "b", tmp_path / "block.btf", sets=["synth.heldout_pairs=4",
                                                              "synth.validation_pairs=4"])
    importer.import_dataset(cfg, tmp_path / "ds")
    d = ds.load(tmp_path / "ds", verify=True)
    checked = 0
    for images_, wo_, wi_ in (d.split("heldout"), d.split("validation"),
                              (d.grid_images, d.grid_wo, d.grid_wi)):
        for img, w in zip(np.asarray(images_, np.float64), np.asarray(wi_, np.float64)):
            grey = img[..., 0] / w[2]
            shadow = grey < 0.3
            assert shadow.sum() > 10
            ys, xs = np.nonzero(shadow)
            offset = np.array([xs.mean() + 0.5 - 12, ys.mean() + 0.5 - 12])   # from the block
            assert offset @ w[:2] < -0.5 * np.linalg.norm(offset) * np.linalg.norm(w[:2]), (w, offset)
            checked += 1
    assert checked == n * n
