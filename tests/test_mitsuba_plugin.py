"""The Mitsuba 3 plugin (neural_btf.mitsuba) and make scene (bench/scene.py).

The plugin renders a patch at a grid pair through neural_btf.mitsuba.patch_scene, in both
variants (each in its own process: a Mitsuba variant is per process): at the texel centres its
pixels are the emulator's bytes and match the dataset's image; with jitter they are the
emulator's footprint means within the sampler's noise; the swapped pair (view for light) is far
off, so the convention is tested, not assumed. The reference BTF of make scene is the dataset's
texels when averaged over synth's sample points (Mitsuba's own BSDF, an independent path)."""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO, python_block, run_stage_cli
from pipeline import metrics

PAIR = 1           # smoke grid pair 1: view and light differ (pair 0 has wo = wi)
SPP = 16


def _probe(variant: str, root, tmp_path) -> dict:
    out = tmp_path / f"{variant}.npz"
    r = subprocess.run([sys.executable, str(REPO / "tests" / "mitsuba_probe.py"), variant,
                        str(root), "smoke", "leather", str(PAIR), str(SPP), str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    with np.load(out) as z:
        return {k: z[k] for k in z.files}


def _psnr(a, b) -> float:
    return metrics.psnr(metrics.display(a), metrics.display(b))


def _texels_off_centre(a: dict, root) -> list:
    """The texels whose rendered centre is not the emulator's value there (rtol 1e-5, the
    film's rounding); each must be the emulator's value at a uv within 4 ulps of the centre in
    each coordinate."""
    import itertools

    import neural_btf
    from pipeline.formats import dataset as dsf
    from pipeline.reference import texel_uv

    got, want = a["render_centres"], a["emulator_centres"]
    off = np.argwhere(np.any(np.abs(got - want) > 1e-5 * np.abs(want) + 1e-7, axis=-1))
    if not len(off):
        return []
    ds = dsf.load(root / "synth")
    material = neural_btf.load(root / "export")
    wo, wi = ds.grid_wo[PAIR], ds.grid_wi[PAIR]
    centres = texel_uv(ds.resolution).reshape(ds.resolution, ds.resolution, 2)

    def step(x, k):
        for _ in range(abs(k)):
            x = np.nextafter(x, np.float32(np.sign(k) * 4))
        return x

    for y, x in off:
        c = centres[y, x].astype(np.float32)
        uvs = np.array([[step(c[0], i), step(c[1], j)] for i, j in itertools.product(range(-4, 5), repeat=2)],
                       np.float32)
        near = material.eval(uvs, wo, wi)
        close = np.abs(near - got[y, x]) <= 1e-5 * np.abs(got[y, x]) + 1e-7   # the film's rounding
        assert np.any(np.all(close, axis=-1)), (int(y), int(x), got[y, x], want[y, x])
    return [(int(y), int(x)) for y, x in off]


def _llvm_available() -> bool:
    from synth.mitsuba_env import find_llvm19
    return find_llvm19() is not None


@pytest.mark.parametrize("variant", ["llvm_ad_rgb", "scalar_rgb"])
def test_plugin_renders_the_grid_pair(variant, smoke_root, tmp_path):
    if variant == "llvm_ad_rgb" and not _llvm_available():
        pytest.skip("LLVM 19 is absent: Mitsuba has no llvm_ad_rgb here (make setup installs it)")
    a = _probe(variant, smoke_root, tmp_path)
    # Texel centres (no jitter): the emulator's values at the centres, or, where the camera's
    # hit point lies a few ulps off the centre and a quantization step flips there (on the
    # smoke model 1-ulp changes of uv and directions move 18% of texels by more than 1e-5),
    # the emulator's bytes at a uv within 4 ulps of it.
    moved = _texels_off_centre(a, smoke_root)
    assert len(moved) <= 8, moved
    assert a["render_centres"].max() > 0
    # The dataset's image for that pair (the model's own fit of it bounds this: 33.8 dB on
    # smoke, 2 epochs with 15% of each batch at the edge pairs; 35.7 before them).
    assert _psnr(a["dataset"], a["render_centres"]) >= 32.0
    # The convention: wo is the view, wi the light. Swapped, the values are far off.
    assert _psnr(a["swapped_centres"], a["render_centres"]) < 60.0
    # Jittered: the footprint's mean within the noise of SPP samples; the swap stays farther.
    near, swapped = _psnr(a["emulator"], a["render"]), _psnr(a["swapped"], a["render"])
    assert near >= 45.0 and near > swapped + 1.0, (near, swapped)


def test_reference_btf_is_the_dataset(smoke_root, tmp_path):
    if not _llvm_available():
        pytest.skip("the reference BTF needs llvm_ad_rgb (LLVM 19)")
    a = _probe("llvm_ad_rgb", smoke_root, tmp_path)
    ref, data = a["reference"], a["dataset"]
    # The dataset is stored in float16: its rounding (2⁻¹¹ relative) is all that may differ.
    np.testing.assert_allclose(ref, data, rtol=2.0 ** -10, atol=1e-6)


BAD_PROPS = r'''
import sys
sys.path.insert(0, {repo!r})
from synth.mitsuba_env import select_variant
select_variant("scalar_rgb")
import mitsuba as mi
import neural_btf.mitsuba as nbm
nbm.register()
for props in ({{}}, {{"export": {missing!r}}}, {{"export": {export!r}, "tile_scale": -2.0}},
              {{"export": {export!r}, "tile_scale_v": float("nan")}}):
    try:
        mi.load_dict({{"type": "neural_btf", **props}})
        print("LOADED", props)
    except Exception as e:
        print("ERROR", str(e).splitlines()[-1])
'''


def test_plugin_refuses_bad_parameters(smoke_root, tmp_path):
    code = BAD_PROPS.format(repo=str(REPO), missing=str(tmp_path / "nowhere"),
                            export=str(smoke_root / "export"))
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.splitlines()
    assert len(lines) == 4 and not any(line.startswith("LOADED") for line in lines), lines
    assert "'export'" in lines[0]
    assert "nowhere" in lines[1] and "not an export folder" in lines[1]
    assert "tile_scale must be a positive number" in lines[2]
    assert "tile_scale_v must be a positive number" in lines[3]


def test_make_scene_on_the_smoke_build(smoke_build, tmp_path):
    if not _llvm_available():
        pytest.skip("make scene needs llvm_ad_rgb (LLVM 19)")
    build = tmp_path / "build"
    src = smoke_build / "smoke" / "leather"
    for stage in ("synth", "train", "export", "infer", "bench"):
        shutil.copytree(src / stage, build / "smoke" / "leather" / stage)
    run_stage_cli("bench.scene", build)
    out = build / "smoke" / "leather" / "scene"
    res = json.loads((out / "scene.json").read_text())
    for name in ("reference", "reference_texel", "neural", "neural_synthesized"):
        assert (out / f"{name}.exr").is_file() and (out / f"{name}.png").is_file()
        t = res["times"][name]
        assert t["median_s"] > 0 and 0 < t["bsdf_share"] < 1 and t["bsdf_lanes"] > 0
    for name in ("error.png", "flip.png", "panel.png", "scene.md"):
        assert (out / name).is_file()
    assert all(res["pixels"][k] > 100 for k in ("floor", "sphere", "cloth")), res["pixels"]
    m = res["against"]["reference"]["material"]
    assert 15.0 < m["psnr_db"] < 60.0 and 0.0 < m["flip"] < 1.0
    noise = res["against"]["reference_other_seed"]["material"]["psnr_db"]
    assert math.isfinite(noise) and res["peak_rss_mb"] > 100
    assert math.isfinite(res["model_test_psnr_db"]["mean_db"])
    assert len(res["band_means"]) == 25 and len(res["half_vector_errors"]) == 5
    assert all(r["reference_mean"] > 0 and math.isfinite(r["ratio"])
               for r in res["half_vector_errors"])
    assert res["machine"]["cpu_count"] and res["versions"]
    # A second run is skipped: its inputs and code did not change.
    r = run_stage_cli("bench.scene", build)
    assert "up to date" in r.stdout + r.stderr
    # make report shows the figures and the panel.
    run_stage_cli("bench.report", build)
    summary = (build / "smoke" / "summary" / "summary.md").read_text()
    assert "## In a Mitsuba scene (make scene)" in summary
    assert "../leather/scene/panel.png" in summary


def test_docs_example_runs_as_written(smoke_root, tmp_path):
    (tmp_path / "example.py").write_text(python_block("mitsuba.md"))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "example.py", str(smoke_root / "export")], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "in the plugin" in r.stdout and (tmp_path / "ball.exr").is_file()


XML_RENDER = r'''
import sys
import numpy as np
from synth.mitsuba_env import select_variant
select_variant("llvm_ad_rgb")
import mitsuba as mi
import neural_btf.mitsuba as nbm
nbm.register()
scene = mi.load_file({xml!r}, export={export!r}, spp="4", width="64", height="48")
img = np.asarray(mi.render(scene), np.float32)
print(img.shape, bool(np.isfinite(img).all()), float(img.mean()))
'''


def test_shipped_xml_scene_renders(smoke_root, tmp_path):
    if not _llvm_available():
        pytest.skip("needs llvm_ad_rgb (LLVM 19)")
    code = XML_RENDER.format(xml=str(REPO / "scenes" / "neural_btf_example.xml"),
                             export=str(smoke_root / "export"))
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    shape, finite, mean = r.stdout.split(") ")[0] + ")", *r.stdout.split(") ")[1].split()
    assert shape == "(48, 64, 3)" and finite == "True" and float(mean) > 0.01, r.stdout
