"""The neural material on a patch (bench/render.py, infer_cuda/neural_render.py): the camera's
rays are Mitsuba's, and `make render` on the smoke build writes the three renders whose traced
silhouette matches the Mitsuba reference of the same displaced patch (IoU >= 0.98), with the
traced render closer to it than the flat one around the silhouette."""
from __future__ import annotations

import json
import os
import shutil
import subprocess

import numpy as np

from conftest import REPO
from infer_cuda import neural_render as nr


def test_camera_rays_are_mitsubas():
    from synth.mitsuba_env import select_variant
    select_variant("auto")
    import mitsuba as mi

    cam = nr.Camera("perspective", (2.0, -1.0, 0.7), (0.5, 0.5, 0.0), (0.0, 0.0, 1.0), 35.0,
                    pixels=(40, 30))
    sensor = mi.load_dict({"type": "perspective", "fov": 35.0, "fov_axis": "x",
                           "to_world": mi.ScalarTransform4f().look_at(
                               origin=list(cam.origin), target=list(cam.target), up=list(cam.up)),
                           "film": {"type": "hdrfilm", "width": 40, "height": 30}})
    o, d = cam.rays()
    for i, j in ((0, 0), (0, 39), (29, 0), (17, 23), (29, 39)):
        pos = mi.Point2f((j + 0.5) / 40, (i + 0.5) / 30)
        ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
        got = np.asarray(ray.d, np.float64).reshape(-1)[:3]
        assert np.allclose(d[i * 40 + j], got, atol=1e-5), (i, j, d[i * 40 + j], got)
        # Mitsuba starts the ray at its near clip plane: on the same line.
        off = np.asarray(ray.o, np.float64).reshape(-1)[:3] - o[i * 40 + j]
        assert np.linalg.norm(np.cross(off, d[i * 40 + j])) < 1e-5


def test_camera_rays_are_the_per_pixel_formula():
    """Camera.rays sums the column's and the row's terms by broadcasting: the same bytes as the
    formula written per pixel over the full grid (f + left·gx·tan + up·gy·tan/aspect,
    normalized; orthographic: the origin offset the same way), for both kinds."""
    import math

    for kind in ("perspective", "orthographic"):
        cam = nr.Camera(kind, (1.8, 1.2, 0.35), (0.5, 0.5, 0.0), fov=40.0, pixels=(37, 23))
        o, d = cam.rays()
        f, left, up = cam.frame()
        w, h = cam.pixels
        gx, gy = np.meshgrid(1.0 - 2.0 * (np.arange(w) + 0.5) / w, 1.0 - 2.0 * (np.arange(h) + 0.5) / h)
        gx, gy = gx.reshape(-1, 1), gy.reshape(-1, 1)
        if kind == "perspective":
            t = math.tan(math.radians(cam.fov) / 2)
            want = f + left * (gx * t) + up * (gy * t / (w / h))
            want /= np.linalg.norm(want, axis=1, keepdims=True)
            assert np.array_equal(d.view(np.uint64), want.view(np.uint64))
            assert np.array_equal(o, np.repeat(np.asarray(cam.origin, np.float64)[None], w * h, 0))
        else:
            half = cam.width / 2
            want = np.asarray(cam.origin, np.float64) + left * (gx * half) + up * (gy * half / (w / h))
            assert np.array_equal(o.view(np.uint64), want.view(np.uint64))
            assert np.array_equal(d, np.repeat(f[None], w * h, 0))


def test_cylinder_shadow_rays_and_shading_frame():
    """On the cylinder with no relief a lit point (wi above its base frame) is never shadowed: a
    convex surface cannot block it. With tall bumps some are. The BTF receives the directions in
    the base frame: cos θi of a lit point is the light against the outward normal."""
    from infer_cuda import shell

    r = 32
    y, x = (np.mgrid[0:r, 0:r] + 0.5) / r
    bumps = (0.05 * (np.sin(8 * np.pi * x) * np.sin(8 * np.pi * y) > 0.5)).astype(np.float32)
    cam = nr.Camera("perspective", (0.5, -2.0, 0.6), (0.5, 0.0, 0.0), fov=40.0, pixels=(80, 60))
    wi = np.array([-0.3, -0.5, 0.8]) / np.linalg.norm([-0.3, -0.5, 0.8])
    cos_i = lambda uv, wo, wl: np.repeat(wl[:, 2:3], 3, 1)              # noqa: E731
    flat = np.full((r, r), 0.0, np.float32)
    a = nr.render_cylinder(cos_i, flat, cam, wi, shadows=False, tracer="compiled")
    b = nr.render_cylinder(cos_i, flat, cam, wi, shadows=True, tracer="compiled")
    assert a.mask.sum() > 1000 and np.array_equal(a.rgb, b.rgb)
    o, d = cam.rays()
    hit = a.mask.reshape(-1)
    p = o[hit] + d[hit] * shell.trace_cylinder(flat, 0.0, o, d).t[hit, None]
    n = p * np.array([0.0, 1.0, 1.0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    want = np.maximum(n @ wi, 0.0)
    got = a.rgb.reshape(-1, 3)[hit, 0]
    assert np.abs(got - want).max() < 1e-5
    c = nr.render_cylinder(cos_i, bumps, cam, wi, shadows=False, tracer="compiled")
    e = nr.render_cylinder(cos_i, bumps, cam, wi, shadows=True, tracer="compiled")
    lit_c, lit_e = (c.rgb[..., 0] > 0).sum(), (e.rgb[..., 0] > 0).sum()
    assert lit_e < 0.97 * lit_c and np.all(e.rgb <= c.rgb) and e.shadow_fine_steps > 0


def test_patch_shadow_rays_have_no_acne():
    """A relief whose slopes stay below 20° cannot shadow itself from a light 45° high, so no lit
    pixel of a grazing traced view may go dark with shadow rays on (a start measured from the
    secant hit rather than from the surface gave 5.5% acne on leather, in streaks along rows);
    from a light 4° high some must, on a tiled and on a synthesized surface alike."""
    from scipy import ndimage

    from infer_cuda import shell
    from pipeline import synthesis as syn

    rng = np.random.default_rng(3)
    r = 64
    h = ndimage.gaussian_filter(rng.standard_normal((r, r)), 3.0, mode="wrap")
    h = (h - h.min()) / np.ptp(h)
    slope = np.hypot(*np.gradient(h, 1.0 / r)).max()
    h = (h * 0.3 / slope).astype(np.float32)                 # steepest slope 0.3: 16.7°
    u = np.exp(ndimage.gaussian_filter(rng.standard_normal((8, r, r)), (0, 2, 2), mode="wrap"))
    h2 = (h * np.float32(0.5)).astype(np.float32)              # two periods: half the relief
    hs = syn.synthesize_height(h2, syn.prepare(u.astype(np.float32), 2.0, syn.IDENTITY, 0))
    cam = nr.Camera("perspective", (0.5, -1.6, 0.45), (0.5, 0.5, 0.0), fov=40.0, pixels=(160, 120))
    one = lambda uv, wo, wl: np.ones((len(uv), 3), np.float32)            # noqa: E731
    for surf, hf in ((shell.PLAIN, h), (shell.Surface(2, hs), h2)):
        high = np.array([0.3, 0.6, 0.9]) / np.linalg.norm([0.3, 0.6, 0.9])     # 46° high
        a = nr.render(one, hf, cam, high, shadows=False, tracer="compiled", surface=surf)
        b = nr.render(one, hf, cam, high, shadows=True, tracer="compiled", surface=surf)
        assert a.mask.sum() > 2000 and np.array_equal(a.rgb, b.rgb), (surf.mode, (a.rgb != b.rgb).sum())
        low = np.array([0.2, 1.0, 0.07]) / np.linalg.norm([0.2, 1.0, 0.07])     # 4° high
        c = nr.render(one, hf, cam, low, shadows=True, tracer="compiled", surface=surf)
        assert (c.rgb[..., 0] == 0)[c.mask].mean() > 0.05


def test_make_render_on_smoke(smoke_build, tmp_path):
    build = tmp_path / "build"
    shutil.copytree(smoke_build, build, symlinks=True)
    env = dict(os.environ, BTF_BUILD=str(build))
    r = subprocess.run(["make", "-s", "render", "PROFILE=smoke", "MATERIAL=leather"], cwd=REPO,
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "render: up to date" not in r.stderr
    out = build / "smoke" / "leather" / "render"
    res = json.loads((out / "render.json").read_text())
    flat, traced = res["against_reference"]["flat"], res["against_reference"]["traced"]
    assert traced["iou"] >= 0.98, traced
    assert traced["band_psnr_db"] > flat["band_psnr_db"], (traced, flat)
    assert res["cost"]["fine_steps_per_ray_without_coarse"] >= res["cost"]["fine_steps_per_ray"]
    # Where the relief is deep the coarse level pays (measured 1.33× at the default camera).
    assert res["cost"]["deep_relief"]["coarse_saving"] > 1.15, res["cost"]["deep_relief"]
    # The render used the compiled tracer (the default), whose hits are the numpy reference's.
    assert res["settings"]["tracer"] == "compiled" and res["cost"]["tracer_paths_identical"]
    # synth.parallax auto with Mitsuba: the dataset is corrected, parallax counted once.
    assert res["parallax"] == "corrected" and "counts parallax once" in res["note"]
    # The cylinder: the traced silhouette is the displaced mesh's, and better in its band.
    cyl = res["cylinder"]
    assert cyl["traced"]["iou"] >= 0.98 and cyl["traced"]["iou"] > cyl["flat"]["iou"], cyl
    assert cyl["traced"]["band_psnr_db"] > cyl["flat"]["band_psnr_db"], cyl
    for name in ("flat", "traced", "mitsuba", "diff_flat", "diff_traced"):
        for scene in ("", "cylinder_"):
            assert (out / f"{scene}{name}.png").read_bytes()[:4] == b"\x89PNG", scene + name
    assert (out / "render.md").read_text().startswith("# leather")
    # The large surface (render.periods), tiled and synthesized (render.synthesis on), untraced
    # and traced: the traced silhouettes are Mitsuba's meshes' of the same reliefs.
    srf = res["surface"]
    assert srf["periods"] >= 8 and srf["synthesis_settings"] is not None, srf
    for name in ("tiled", "synthesized"):
        assert srf[name]["traced"]["iou"] >= 0.98, (name, srf[name])
        for kind in ("flat", "traced", "mitsuba"):
            assert (out / f"surface_{name}_{kind}.png").read_bytes()[:4] == b"\x89PNG"
    assert "psnr_db" in srf["tiled"]["traced"] and "psnr_db" not in srf["synthesized"]["traced"]
    assert "A large surface" in (out / "render.md").read_text()
    # The report shows the renders: a table per scene and render, and the panel of images.
    from PIL import Image

    w, h = Image.open(out / "flat.png").size
    pw, ph = Image.open(out / "panel.png").size
    assert pw == 5 * w and ph > 3 * h                    # three rows of images and their captions
    from bench import report                       # what make report runs (in process: faster)

    summary = (report.write_summary(build / "smoke") / "summary.md").read_text()
    section = summary.split("## Shell tracing (make render)")[1]
    assert "cylinder" in section and "traced" in section and "leather/render/panel.png" in section
