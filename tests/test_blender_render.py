"""synth.renderer blender: Cycles through bpy in its worker environment, for real (no mocks).

- The value convention against closed forms: a textured Lambertian on the flat plane is
  albedo·cos θi/π per texel, texel for texel (this pins the sheared camera's pixel-to-texel
  mapping, the image orientation and unit irradiance), in both renderers.
- A GGX conductor, the same model in both: per-pair means within 3% of Mitsuba's.
- The smoke dataset rendered with Blender loads with the dataset checks, its values follow
  Mitsuba's, reruns give the same bytes, and a render killed midway resumes to those bytes.
- `python -m bench.renderers` on the smoke profile writes its JSON with the checks passed.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO
from pipeline import directions
from pipeline.config import load_config
from pipeline.formats import dataset as ds
from synth.materials import GOLD_ETA, GOLD_K, Maps
from synth.renderers import renderer_class


@pytest.fixture(scope="module")
def blender():
    cls = renderer_class("blender")
    return cls, cls.setup({})          # creates .venv-blender on first use


@pytest.fixture(scope="module")
def mitsuba():
    cls = renderer_class("mitsuba")
    return cls, cls.setup({"variant": "auto"})


def _pairs():
    """Grid pairs and a few off-grid ones, grazing included (θ up to 80°)."""
    d = directions.grid_directions(3, "orthographic")
    wo, wi = np.repeat(d, len(d), 0), np.tile(d, (len(d), 1))
    rng = np.random.default_rng(3)
    th = np.radians(rng.uniform(0, 80, (2, 12)))
    ph = rng.uniform(0, 2 * math.pi, (2, 12))
    extra = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    return np.concatenate([wo, extra[0]]), np.concatenate([wi, extra[1]])


def test_lambertian_texture_is_albedo_cos_over_pi_per_texel(blender, mitsuba):
    r = 12
    albedo = np.random.default_rng(1).uniform(0.05, 0.95, (r, r, 3)).astype(np.float32)
    albedo[0, 0] = [0.95, 0.05, 0.05]   # a marked corner texel: (x 0, y 0) is u, v smallest
    maps = Maps(albedo, np.full((r, r), 0.5, np.float32), np.zeros((r, r), np.float32), 0.5,
                None, bsdf="diffuse").check("test")
    wo, wi = _pairs()
    expected = albedo[None] * (wi[:, 2] / math.pi)[:, None, None, None]
    for (cls, ident), opts in ((blender, {"samples": 16}), (mitsuba, {})):
        rd = cls(maps, 2, tan_max=6.0, options=opts, identity=ident)
        try:
            got = rd.render_pairs(wo, wi)
        finally:
            rd.close()
        rel = np.abs(got - expected) / expected
        assert rel.max() < 0.01, (cls.__name__, float(rel.max()))


def test_worker_leaves_no_temporary_folder(blender):
    """The Blender worker removes its temporary folder (its render.exr) when it quits, and the
    parent its own: nothing piles up in the system's temporary folder."""
    from synth import render_blender as rb
    cls, ident = blender
    r = 4
    maps = Maps(np.full((r, r, 3), 0.5, np.float32), np.full((r, r), 0.5, np.float32),
                np.zeros((r, r), np.float32), 0.5, None, bsdf="diffuse").check("test")
    rd = cls(maps, 1, tan_max=6.0, options={"samples": 1}, identity=ident)
    try:
        rd.render_pairs(np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 1.0]]))
        w = rd.worker
        inner = Path(w.info["tmp"])
        assert (inner / "render.exr").is_file()
    finally:
        rd.close()
    rb._IDLE[(str(w.python), w.threads)].remove(w)     # not back to the pool: closed here
    w.close()
    assert not inner.exists() and not w.tmp.exists()


def test_folders_of_killed_processes_are_swept(tmp_path):
    """A folder whose process is gone (kill -9 leaves it) is removed by the sweep a worker's
    start runs; one of a running process, and a folder not named by a pid, stay."""
    import os
    import subprocess
    import sys

    from synth import render_blender as rb
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = tmp_path / f"{rb.TMP_PREFIX}{dead}-abc"
    (stale / ".cache").mkdir(parents=True)
    (stale / "blender.log").write_text("left by a killed run")
    live = tmp_path / f"{rb.TMP_PREFIX}{os.getpid()}-def"
    other = tmp_path / f"{rb.TMP_PREFIX}xyz"
    live.mkdir()
    other.mkdir()
    assert rb.sweep_stale_folders(tmp_path) == [stale]
    assert not stale.exists() and live.is_dir() and other.is_dir()


def test_ggx_conductor_pair_means_agree_with_mitsuba(blender, mitsuba):
    r = 8
    wo, wi = _pairs()
    for rough in (0.3, 0.6):
        maps = Maps(np.ones((r, r, 3), np.float32), np.full((r, r), rough, np.float32),
                    np.ones((r, r), np.float32), 0.5, None, bsdf="conductor",
                    scalars={"eta": GOLD_ETA, "k": GOLD_K}).check("test")
        means = []
        for (cls, ident), opts in ((blender, {"samples": 4}), (mitsuba, {})):
            rd = cls(maps, 2, tan_max=6.0, options=opts, identity=ident)
            try:
                means.append(rd.render_pairs(wo, wi).mean(axis=(1, 2)).astype(np.float64))
            finally:
                rd.close()
        b, m = means
        assert np.all(m > 0)
        assert np.max(np.abs(b - m) / m) < 0.03, rough


BLENDER = ["synth.renderer=blender"]


def _cfg(extra=()):
    return load_config("smoke", "leather", [*BLENDER, *extra])


def _json_diff(x, y, path="") -> list[str]:
    if isinstance(x, dict) and isinstance(y, dict):
        return [d for k in sorted(set(x) | set(y)) for d in _json_diff(x.get(k), y.get(k), f"{path}.{k}")]
    return [] if x == y else [f"{path}: {str(x)[:120]} != {str(y)[:120]}"]


def _same_bytes(a_dir: Path, b_dir: Path) -> None:
    a, b = _bytes(a_dir), _bytes(b_dir)
    assert sorted(a) == sorted(b)
    differ = [k for k in a if a[k] != b[k]]
    if "manifest.json" in differ:
        differ += _json_diff(json.loads(a["manifest.json"]), json.loads(b["manifest.json"]))
    assert differ == []


def _bytes(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and (p.suffix in (".exr", ".npy") or p.name == "manifest.json")}


@pytest.fixture(scope="module")
def blender_smoke(tmp_path_factory):
    from synth.stage import render_dataset

    out = tmp_path_factory.mktemp("blender_smoke") / "synth"
    render_dataset(_cfg(), out)
    return out


def test_smoke_dataset_loads_and_follows_mitsuba(blender_smoke, tmp_path):
    from synth.stage import render_dataset

    d = ds.load(blender_smoke, verify=True)
    man = d.manifest
    assert man["renderer"]["name"] == "blender" and man["renderer"]["blender"].startswith("5.")
    assert man["renderer"]["path"] == "traced" and man["renderer"]["triangles"] > 0
    assert man["parallax"] == "none"            # synth.parallax auto: Cycles cannot correct
    # Mitsuba in the same convention (its auto would correct the parallax).
    render_dataset(load_config("smoke", "leather", ["synth.parallax=none"]), tmp_path / "mitsuba")
    m = ds.load(tmp_path / "mitsuba", verify=True)
    a = np.asarray(d.grid_images, np.float64)
    b = np.asarray(m.grid_images, np.float64)
    assert a.shape == b.shape
    # Different principled models (docs/blender.md): the per-pair means agree to a few percent
    # on leather, and the images correlate texel for texel.
    ratio = a.mean(axis=(1, 2, 3)) / b.mean(axis=(1, 2, 3))
    assert np.all((ratio > 0.85) & (ratio < 1.15)), ratio
    corr = [np.corrcoef(a[k].ravel(), b[k].ravel())[0, 1] for k in range(len(a))]
    assert min(corr) > 0.95, corr


def test_rerun_is_byte_identical(blender_smoke, tmp_path):
    from synth.stage import render_dataset

    render_dataset(_cfg(), tmp_path / "again")
    _same_bytes(blender_smoke, tmp_path / "again")


def test_render_killed_midway_resumes_to_the_same_bytes(tmp_path):
    """The synth CLI with Blender, SIGKILLed (with its worker) once some views are written; the
    rerun keeps them, renders the rest and ends with a clean run's bytes."""
    from synth.stage import render_dataset

    sets = [*BLENDER, "synth.n_dirs=4", "synth.resolution=24"]
    build = tmp_path / "build"
    cmd = [sys.executable, "-m", "synth", "--material", "leather", "--profile", "smoke",
           "--build-dir", str(build), *(a for s in sets for a in ("--set", s))]
    out = build / "smoke" / "leather" / "synth"
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        if len(list((out / "grid").glob("view_*.exr"))) >= 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the render finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)          # the stage and its Blender worker
    proc.wait()
    kept = {p: p.stat().st_mtime_ns for p in (out / "grid").glob("view_*.exr")
            if (out / ds.JOURNAL / f"grid__{p.name}.json").is_file()}
    assert kept and not (out / ds.MANIFEST).exists()
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "resuming:" in r.stderr
    assert all(p.stat().st_mtime_ns == t for p, t in kept.items())
    render_dataset(_cfg(["synth.n_dirs=4", "synth.resolution=24"]), tmp_path / "clean")
    _same_bytes(out, tmp_path / "clean")


def test_bench_renderers_writes_json_with_checks_passed(tmp_path):
    out = tmp_path / "renderers.json"
    r = subprocess.run([sys.executable, "-m", "bench.renderers", "--profile", "smoke",
                        "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["agreement"]["checks"] == {"lambertian_within_1pct": True,
                                          "conductor_within_3pct": True}
    assert res["versions"]["blender"].startswith("5.") and res["machine"]["cpu_count"]
    assert {row["material"] for row in res["materials"]} >= {"leather", "fabric", "tiles", "metal", "flat"}
    for row in res["materials"]:
        assert 0.5 < row["ratio_of_means"] < 2.0, row
        assert sum(row["log_ratio_histogram"]["counts"]) <= row["pairs"]
    for key in ("mitsuba", "blender"):
        assert all(p["median_s"] > 0 for p in res["timing"]["curves"][key]["points"])
    assert "Cycles against Mitsuba" in out.with_suffix(".md").read_text()


def test_make_all_with_blender_on_smoke(tmp_path):
    """`make all MATERIAL=leather SET=synth.renderer=blender`: every stage on a Cycles dataset."""
    env = dict(os.environ, BTF_BUILD=str(tmp_path / "build"))
    # One epoch and short bench timings keep it brief; synth renders the whole smoke dataset.
    r = subprocess.run(["make", "-s", "all", "PROFILE=smoke", "MATERIAL=leather",
                        "SET=synth.renderer=blender train.epochs=1 bench.repeats=1 "
                        "bench.warmup=0 bench.samples=4096 bench.slow_samples=2048"], cwd=REPO,
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    root = tmp_path / "build" / "smoke" / "leather"
    assert json.loads((root / "synth" / ds.MANIFEST).read_text())["renderer"]["name"] == "blender"
    res = json.loads((root / "bench" / "results.json").read_text())
    shipped = next(b for b in res["backends"] if b["name"] == "emulator_fp32")
    assert math.isfinite(shipped["mean_psnr"]) and shipped["mean_psnr"] > 10
