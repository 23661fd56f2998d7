"""`make scene`: the exported material in a Mitsuba 3 scene through the neural_btf plugin, against
the procedural material it was made from (docs/mitsuba.md).

The scene: a floor, a sphere and a draped cloth-like sheet, all in the material, under an
environment map (a procedural sky with a bright window) and a point light; Mitsuba's path tracer
(direct light and one indirect bounce, no Russian roulette), a box pixel filter.

Renders (equal samples per pixel, render.spp, and the same sampler seed):
    reference       the procedural material itself: synth.reference_btf evaluates at every shading
                    point what synth renders for a texel (the maps' BSDF on the traced height field,
                    the dataset's parallax convention and shadow test), at that point
    reference_texel the same, filtered as the dataset is: texel means of synth's s×s points,
                    interpolated bilinearly like the planes (what the network was trained on)
    neural          the neural_btf plugin (the compiled emulator), U tiled
    neural_synthesized   the same with U synthesized (no reference: the procedural maps tile)
and, not kept, the reference at the next seed (the noise the shared seed takes out) and both
BTFs with the lights beyond the grid's ring cut (a diagnostic).
Both BSDFs sample cosine-weighted directions, so with one seed both renders trace the same paths:
their difference is the BTF's, not the Monte Carlo noise's (except where one BTF varies more
within a pixel than the other: the point reference does, which is why the texel one is there).

Neither shows silhouettes: the relief lives in the BTF on the macro surface in all of them
(the shell tracer, make render, is what shows it at the silhouette).

Outputs in <build>/<profile>/<material>/scene/: {reference,reference_texel,neural,
neural_synthesized}.{exr,png}, error.png (|neural − reference| in display values, ×4),
flip.png (the FLIP map), panel.png, scene.json, scene.md.
"""
from __future__ import annotations

import io
import math
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from bench import plots, tables
from bench.render import mitsuba_mesh
from bench.results import commit, jsonable, machine, versions
from pipeline.console import get_logger
from pipeline.formats import dataset as dsf
from pipeline.formats import export as ef
from pipeline.io import write_bytes_atomic, write_exr, write_json_atomic, write_text_atomic
from pipeline.metrics import display, flip_hdr, flip_map, psnr, ssim
from pipeline.stage import Stage, StageContext, StageError, stage_files, stage_main

log = get_logger("scene")
RESULT = "scene.json"
MAX_DEPTH = 3           # path vertices: camera hit, one bounce (direct light at both)
SEED = 0
# The scene (z up, units of the floor): object -> (kind, parameters). Periods per unit of length
# are the same on every object: PERIOD_LENGTH units per exemplar period.
PERIOD_LENGTH = 1.0
FLOOR_HALF = 4.0
SPHERE = {"center": (-0.85, 0.35, 0.7), "radius": 0.7}
CLOTH = {"centre": (0.85, -0.15), "size": 1.7, "peak": 0.75, "folds": 7, "fold_depth": 0.06,
         "grid": 96}
CAMERA = {"origin": (0.3, -4.3, 2.5), "target": (0.0, 0.1, 0.45), "fov": 38.0}
LAMP = {"position": (-2.5, -2.0, 3.0), "intensity": (18.0, 17.0, 15.0)}
WINDOW = {"elevation_deg": 40.0, "azimuth_rad": 2.2, "radiance": 12.0, "width": 0.004}
OBJECTS = ("floor", "sphere", "cloth")
# The point-wise check beside the images: the BTFs' means over elevation bands of view and light.
BANDS_DEG = ((0, 30), (30, 50), (50, 64), (64, 75), (75, 89))
BAND_SAMPLES = 20000
# ... and by the half-vector's angle from the normal: where a glossy lobe's peak is (the grid's
# near-mirror pairs, docs/benchmarks.md), with the difference vector uniform over the pairs
# whose view and light are both above the surface.
HALF_BANDS_DEG = ((0, 2), (2, 5), (5, 10), (10, 20), (20, 90))


# -- the scene ----------------------------------------------------------------------------------
def sky(width: int = 256) -> np.ndarray:
    """Latitude-longitude environment [H, W, 3] (row 0 at the zenith of Mitsuba's envmap frame,
    which the scene turns so that it is +z): a sky gradient, a dark ground and a bright window."""
    h = width // 2
    theta = (np.arange(h) + 0.5) / h * np.pi
    phi = (np.arange(width) + 0.5) / width * 2 * np.pi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    up = np.cos(t)
    zenith, horizon, ground = (np.array(c) for c in ((0.25, 0.42, 0.85), (0.9, 0.85, 0.8),
                                                     (0.18, 0.15, 0.12)))
    k = np.sqrt(np.clip(up, 0, 1))[..., None]
    img = np.where(up[..., None] > 0, horizon * (1 - k) + zenith * k, ground * np.ones_like(k))
    e, a = math.radians(WINDOW["elevation_deg"]), WINDOW["azimuth_rad"]
    d = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)
    glow = WINDOW["radiance"] * np.exp(-(1 - v @ d) / WINDOW["width"])
    img = img + glow[..., None] * np.array([1.0, 0.95, 0.85])
    return img.astype(np.float32)


def cloth_arrays():
    """The draped sheet: a grid of CLOTH['grid']² vertices over a square, lifted by a smooth
    bump with radial folds; positions, normals (from the grid's tangents), uv (the grid's
    parameters, so ∂p/∂u × ∂p/∂v points up, the normals' side) and faces."""
    c, n, size = CLOTH["centre"], CLOTH["grid"], CLOTH["size"]
    s = np.linspace(0.0, 1.0, n)
    su, sv = np.meshgrid(s, s, indexing="xy")
    x, y = c[0] + (su - 0.5) * size, c[1] + (sv - 0.5) * size
    r, ang = np.hypot(x - c[0], y - c[1]), np.arctan2(y - c[1], x - c[0])
    z = (CLOTH["peak"] * np.exp(-(r / 0.45) ** 2) + 0.02
         + CLOTH["fold_depth"] * np.sin(CLOTH["folds"] * ang) * np.clip(r / 0.6, 0, 1)
         * np.exp(-(r / 0.9) ** 2))
    pos = np.stack([x, y, z], -1)
    nrm = np.cross(np.gradient(pos, axis=1), np.gradient(pos, axis=0))
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    idx = np.arange(n * n, dtype=np.uint32).reshape(n, n)
    a, b, cc, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate([np.stack([a, b, cc], -1).reshape(-1, 3),
                            np.stack([a, cc, d], -1).reshape(-1, 3)])
    uv = np.stack([su, sv], -1)
    return (pos.reshape(-1, 3).astype(np.float32), nrm.reshape(-1, 3).astype(np.float32),
            uv.reshape(-1, 2).astype(np.float32), faces)


def tile_scales() -> dict:
    """Periods per unit of each object's uv: one period per PERIOD_LENGTH units of its surface
    (the sphere's u runs once around, its v from pole to pole)."""
    rad = SPHERE["radius"]
    return {"floor": (2 * FLOOR_HALF / PERIOD_LENGTH,) * 2,
            "sphere": (2 * math.pi * rad / PERIOD_LENGTH, math.pi * rad / PERIOD_LENGTH),
            "cloth": (CLOTH["size"] / PERIOD_LENGTH,) * 2}


def scene_dict(mi, bsdfs: dict, width: int, height: int, spp: int, seed: int = SEED,
               integrator: dict | None = None) -> dict:
    """The scene with bsdfs[object] (a dict or a mi.BSDF) on each of OBJECTS."""
    T = mi.ScalarTransform4f
    mesh = mitsuba_mesh(mi, "cloth", *cloth_arrays(), bsdfs["cloth"])
    return {
        "type": "scene",
        "integrator": integrator or {"type": "path", "max_depth": MAX_DEPTH,
                                     "rr_depth": MAX_DEPTH + 1},
        "sensor": {"type": "perspective", "fov": CAMERA["fov"], "fov_axis": "x",
                   "to_world": T().look_at(origin=list(CAMERA["origin"]),
                                           target=list(CAMERA["target"]), up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": int(width), "height": int(height),
                            "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)}},
        "sky": {"type": "envmap", "bitmap": mi.Bitmap(sky()), "to_world": T().rotate([1, 0, 0], 90)},
        "lamp": {"type": "point", "position": list(LAMP["position"]),
                 "intensity": {"type": "rgb", "value": list(LAMP["intensity"])}},
        "floor": {"type": "rectangle", "to_world": T().scale([FLOOR_HALF, FLOOR_HALF, 1.0]),
                  "bsdf": bsdfs["floor"]},
        "sphere": {"type": "sphere", "center": list(SPHERE["center"]), "radius": SPHERE["radius"],
                   "bsdf": bsdfs["sphere"]},
        "cloth": mesh,
    }


def object_masks(mi, width: int, height: int) -> dict:
    """Per object, the pixels that see it: each object gets a diffuse BSDF of its own primary
    colour and Mitsuba's albedo AOV (one sample per pixel) says which one a pixel sees."""
    colours = {name: [float(k == j) for j in range(3)] for k, name in enumerate(OBJECTS)}
    bsdfs = {k: {"type": "diffuse", "reflectance": {"type": "rgb", "value": c}}
             for k, c in colours.items()}
    scene = mi.load_dict(scene_dict(mi, bsdfs, width, height, 1,
                                    integrator={"type": "aov", "aovs": "albedo:albedo"}))
    albedo = np.asarray(mi.render(scene, spp=1), np.float32)[..., :3]
    return {name: albedo[..., k] > 0.5 for k, name in enumerate(OBJECTS)}


# -- the stage ----------------------------------------------------------------------------------
class SceneStage(Stage):
    """The material in a Mitsuba scene: neural_btf plugin against the procedural material."""

    name = "scene"
    sections = ("material", "synth", "render")

    def inputs(self, ctx: StageContext) -> list[Path]:
        return (stage_files(ctx.dir("export")) or [ctx.dir("export") / ef.MODEL_JSON]) + \
            [ctx.dir("synth") / "manifest.json"]

    def run(self, ctx: StageContext) -> None:
        from synth.materials import generate
        from synth.mitsuba_env import select_variant
        from synth.renderers import effective_parallax

        cfg, rc = ctx.cfg, ctx.cfg.render
        if cfg.material.generator == "measured":
            raise StageError(f"scene: {cfg.material_name} is a measured BTF; there is no "
                             f"procedural material to render as the reference")
        export = ctx.dir("export")
        import neural_btf
        try:
            material = neural_btf.load(export)
        except neural_btf.MaterialError as e:
            raise StageError(str(e)) from None
        maps = generate(cfg.material, cfg.synth.resolution, cfg.synth.height_scale)
        if maps.height is not None and (material.export.height is None or not np.array_equal(
                material.export.height, maps.height)):
            raise StageError(f"{export / ef.MODEL_JSON}: its height field is not the material's "
                             f"(export again: make export)")
        variant = select_variant(cfg.mitsuba.variant)
        if variant.startswith("scalar"):
            raise StageError("scene: the reference needs Mitsuba's llvm_ad_rgb variant (LLVM 19, "
                             "which make setup installs as root); scalar_rgb would take hours")
        import mitsuba as mi

        import neural_btf.mitsuba as nbm
        from synth import reference_btf
        from synth.render import MitsubaRenderer

        nbm.register()
        parallax = effective_parallax(cfg.synth.renderer, cfg.synth.parallax)
        try:
            ds = dsf.load(ctx.dir("synth"))
        except dsf.DatasetError as e:
            raise StageError(str(e)) from None
        s = int(cfg.synth.samples_per_axis)
        w, h, spp = int(rc.width), int(rc.height), int(rc.spp)
        scales = tile_scales()
        masks = object_masks(mi, w, h)
        material_px = np.any(np.stack(list(masks.values())), 0)

        def neural(synthesis: bool, cutoff: float = 90.0):
            return {k: {"type": nbm.PLUGIN, "export": str(export), "tile_scale": float(su),
                        "tile_scale_v": float(sv), "synthesis": synthesis,
                        "light_cutoff_deg": cutoff}
                    for k, (su, sv) in scales.items()}

        # One tile scene of the material's relief serves every reference BSDF and the
        # point-wise checks.
        tile = MitsubaRenderer(maps, 1, tan_max=3.0, parallax=parallax)

        def reference(filtered: int, cutoff: float = 90.0):
            return {k: reference_btf.create(tile, scales[k], filtered=filtered,
                                            light_cutoff_deg=cutoff)
                    for k in OBJECTS}

        def image(bsdfs, seed: int = SEED) -> np.ndarray:
            return np.asarray(mi.render(mi.load_dict(scene_dict(mi, bsdfs, w, h, spp)),
                                        spp=spp, seed=seed), np.float32)

        renders, times = {}, {}

        def render(name, bsdfs, repeats=1):
            scene = mi.load_dict(scene_dict(mi, bsdfs, w, h, spp))
            runs, shares = [], []
            for _ in range(max(1, repeats)):
                nbm.TIMER.reset()
                t0 = time.perf_counter()
                img = np.asarray(mi.render(scene, spp=spp, seed=SEED), np.float32)
                runs.append(time.perf_counter() - t0)
                shares.append(nbm.TIMER.seconds / runs[-1])
            renders[name] = img
            times[name] = {"median_s": statistics.median(runs), "min_s": min(runs),
                           "max_s": max(runs), "repeat_s": runs,
                           "bsdf_share": statistics.median(shares),
                           "bsdf_lanes": nbm.TIMER.lanes, "bsdf_calls": nbm.TIMER.calls}
            log.info(f"scene: {name}: {statistics.median(runs):.2f} s per frame, "
                     f"{100 * statistics.median(shares):.0f}% in the BSDF")

        render("reference", reference(0))
        render("reference_texel", reference(s))
        render("neural", neural(False), repeats=rc.repeats)
        if material.can_synthesize:
            render("neural_synthesized", neural(True))

        # The diagnostic: both BTFs without the lights beyond the grid's outer ring, where the
        # network extrapolates (docs/conventions.md); the images are not kept.
        ring = ring_deg(ds)
        cut = {}
        if ring is not None:
            cut = {"reference": image(reference(0, ring)), "neural": image(neural(False, ring))}
        ref = renders["reference"]
        against = {}
        for ref_name in ("reference", "reference_texel"):
            against[ref_name] = compare(renders[ref_name], renders["neural"], masks, material_px)
        against["reference_texel_vs_reference"] = compare(ref, renders["reference_texel"], masks,
                                                          material_px)
        if cut:
            against["lights_within_ring"] = compare(cut["reference"], cut["neural"], masks,
                                                    material_px)
        # The Monte Carlo noise without the shared seed: the reference against itself at the
        # next seed (the images are not kept).
        against["reference_other_seed"] = compare(ref, image(reference(0), SEED + 1), masks,
                                                  material_px)
        for name, rgb in renders.items():
            write_exr(ctx.out / f"{name}.exr", rgb, half=False)
            write_bytes_atomic(ctx.out / f"{name}.png", _png(display(rgb)))
        diff = np.clip(np.abs(display(renders["neural"]) - display(ref)) * 4.0, 0.0, 1.0)
        write_bytes_atomic(ctx.out / "error.png", _png(diff))
        write_bytes_atomic(ctx.out / "flip.png", _png(_magma(flip_map(ref, renders["neural"]))))
        write_bytes_atomic(ctx.out / "panel.png", panel(ctx.out))
        test = model_test_psnr(material, ds)
        bands = band_means(material, tile)
        lobes = half_vector_errors(material, tile)
        result = {
            "material": cfg.material_name, "profile": cfg.profile,
            "settings": {"width": w, "height": h, "spp": spp, "seed": SEED,
                         "max_depth": MAX_DEPTH, "repeats": int(rc.repeats), "variant": variant,
                         "parallax": parallax, "texel_samples_per_axis": s,
                         "tile_scales": scales, "period_length": PERIOD_LENGTH,
                         "camera": CAMERA, "lamp": LAMP, "window": WINDOW, "sphere": SPHERE,
                         "cloth": CLOTH, "floor_half": FLOOR_HALF},
            "pixels": {k: int(m.sum()) for k, m in masks.items()},
            "against": against, "times": times,
            "plugin_seconds_per_million_lanes": 1e6 * times["neural"]["bsdf_share"]
            * times["neural"]["median_s"] / max(1, times["neural"]["bsdf_lanes"]),
            "model_test_psnr_db": test, "band_means": bands, "half_vector_errors": lobes,
            "grid_ring_deg": ring,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "gap_to_test_psnr_db": test["mean_db"] - against["reference"]["material"]["psnr_db"],
            "note": ("neural and reference share the sampler seed and cosine-weighted sampling, so "
                     "they trace the same paths; no render shows silhouettes (the relief is in the "
                     "BTF of the macro surface; make render traces it)"),
            "machine": machine(), "versions": versions(), "commit": commit()}
        write_json_atomic(ctx.out / RESULT, jsonable(result))
        write_text_atomic(ctx.out / "scene.md", markdown(result))
        a = against["reference"]["material"]
        log.info(f"scene: neural against the reference on the material's pixels: PSNR "
                 f"{a['psnr_db']:.2f} dB, FLIP {a['flip']:.4f} (model's test PSNR "
                 f"{test['mean_db']:.2f} dB)")


def compare(ref: np.ndarray, img: np.ndarray, masks: dict, material_px: np.ndarray) -> dict:
    """Display PSNR over the frame, the material's pixels and each object's; SSIM and FLIP over
    the frame, FLIP's map also averaged over the material's pixels; the mean ratio of img to ref
    on the material's pixels (a bias shows there)."""
    d_ref, d_img = display(ref), display(img)
    fmap = flip_map(ref, img)
    out = {"frame": {"psnr_db": psnr(d_ref, d_img), "ssim": ssim(d_ref, d_img),
                     "flip": flip_hdr(ref, img)},
           "material": {"psnr_db": psnr(d_ref[material_px], d_img[material_px]),
                        "flip": float(fmap[material_px].mean()),
                        "mean_ratio": float(img[material_px].mean() / ref[material_px].mean())}}
    # A diagnostic, not a result: the same with img divided by that ratio, i.e. without the
    # mean bias; what is left is the error's structure and the noise.
    gain = out["material"]["mean_ratio"]
    if math.isfinite(gain) and gain > 0:
        d_fix = display(img / gain)
        out["material"]["psnr_bias_removed_db"] = psnr(d_ref[material_px], d_fix[material_px])
    for name, m in masks.items():
        if m.any():
            out[name] = {"psnr_db": psnr(d_ref[m], d_img[m]), "flip": float(fmap[m].mean()),
                         "mean_ratio": float(img[m].mean() / max(ref[m].mean(), 1e-30))}
    return out


def ring_deg(ds) -> float | None:
    """The polar angle of the dataset's grid's outermost light directions (None: not a
    concentric grid)."""
    if ds.grid_kind != "concentric":
        return None
    z = np.clip(np.asarray(ds.grid_wi[:, 2], np.float64), -1.0, 1.0)
    return float(np.degrees(np.arccos(z.min())))


def model_test_psnr(material, ds) -> dict:
    """The model's display PSNR on the dataset's test pairs (the emulator, as bench measures it):
    mean, median and worst over pairs."""
    from pipeline.reference import texel_uv

    images, wo, wi = ds.split("heldout")
    uv = texel_uv(ds.resolution)
    values = []
    for k in range(len(wo)):
        pred = material.eval(uv, wo[k], wi[k]).reshape(ds.resolution, ds.resolution, 3)
        values.append(psnr(display(np.asarray(images[k], np.float32)), display(pred)))
    v = np.asarray(values)
    return {"pairs": len(v), "mean_db": float(v.mean()), "median_db": float(np.median(v)),
            "worst_db": float(v.min())}


def band_means(material, tile) -> list[dict]:
    """Point-wise: the neural and reference BTFs' means over random uv and directions uniform
    in solid angle within each (view band, light band) of BANDS_DEG: where the scene's light
    and view directions go beyond the grid, a bias in the model shows as a ratio off 1. tile:
    the material's synth.render.MitsubaRenderer."""
    from synth import reference_btf

    rng = np.random.default_rng(7)

    def directions(lo, hi, n):
        c = rng.uniform(math.cos(math.radians(hi)), math.cos(math.radians(lo)), n)
        phi = rng.uniform(0, 2 * math.pi, n)
        sn = np.sqrt(1 - c * c)
        return np.stack([sn * np.cos(phi), sn * np.sin(phi), c], -1).astype(np.float32)

    out = []
    for vb in BANDS_DEG:
        for lb in BANDS_DEG:
            uv = rng.uniform(0, 1, (BAND_SAMPLES, 2)).astype(np.float32)
            wo, wi = directions(*vb, BAND_SAMPLES), directions(*lb, BAND_SAMPLES)
            ref = reference_btf.evaluate(tile, uv, wo, wi)
            neu = material.eval(uv, wo, wi)
            out.append({"view_deg": list(vb), "light_deg": list(lb),
                        "reference_mean": float(ref.mean()), "neural_mean": float(neu.mean()),
                        "ratio": float(neu.mean() / max(ref.mean(), 1e-30))})
    return out


def half_vector_errors(material, tile) -> list[dict]:
    """Point-wise, per band of the half-vector's angle from the normal (HALF_BANDS_DEG, uniform
    in solid angle), difference vectors uniform on the sphere and kept where view and light are
    both above the surface, random uv: the reference's mean, the mean ratio neural / reference
    and the relative mean absolute error mean |neural − reference| / mean reference."""
    from pipeline.directions import half_diff_inverse
    from synth import reference_btf

    rng = np.random.default_rng(8)
    out = []
    for lo, hi in HALF_BANDS_DEG:
        wo, wi = np.zeros((0, 3)), np.zeros((0, 3))
        while len(wo) < BAND_SAMPLES:
            n = 2 * BAND_SAMPLES
            c = rng.uniform(math.cos(math.radians(hi)), math.cos(math.radians(lo)), n)
            phi = rng.uniform(0, 2 * math.pi, n)
            h = np.stack([np.sqrt(1 - c * c) * np.cos(phi), np.sqrt(1 - c * c) * np.sin(phi), c], -1)
            d = rng.normal(size=(n, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            o, i = half_diff_inverse(h, d)
            keep = (o[:, 2] > 1e-3) & (i[:, 2] > 1e-3)
            wo, wi = np.concatenate([wo, o[keep]]), np.concatenate([wi, i[keep]])
        wo = wo[:BAND_SAMPLES].astype(np.float32)
        wi = wi[:BAND_SAMPLES].astype(np.float32)
        uv = rng.uniform(0, 1, (BAND_SAMPLES, 2)).astype(np.float32)
        ref = reference_btf.evaluate(tile, uv, wo, wi)
        neu = material.eval(uv, wo, wi)
        m = max(float(ref.mean()), 1e-30)
        out.append({"half_deg": [lo, hi], "reference_mean": float(ref.mean()),
                    "ratio": float(neu.mean()) / m,
                    "relative_abs_error": float(np.abs(neu - ref).mean()) / m})
    return out


# -- pictures and tables ------------------------------------------------------------------------
PANEL = ("reference", "neural", "error", "flip", "neural_synthesized")


PANEL_CAPTIONS = ("reference (procedural)", "neural, tiled", "|neural − reference| ×4",
                  "FLIP (magma: 0 black, 1 pale yellow)", "neural, U synthesized")
PANEL_NOTE = ("The scene rendered with the procedural material (the reference) and with the "
              "neural BTF at the same samples per pixel and seed; the difference is of display "
              "values ×4 (white: 0.25 or more), FLIP is HDR-FLIP per pixel. Black with a caption: "
              "not rendered.")


def panel(folder: Path) -> bytes:
    """reference | neural | |neural − reference|·4 | FLIP | neural, U synthesized (black where
    missing), each captioned, one PNG for the report."""
    folder = Path(folder)
    return plots.labelled_grid([[(cap, folder / f"{name}.png")
                                 for name, cap in zip(PANEL, PANEL_CAPTIONS)]], PANEL_NOTE)


def _png(rgb_display: np.ndarray) -> bytes:
    from PIL import Image

    img = np.clip(np.rint(rgb_display * 255.0), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _magma(x: np.ndarray) -> np.ndarray:
    import matplotlib

    return np.asarray(matplotlib.colormaps["magma"](np.clip(x, 0, 1)))[..., :3]


def markdown(res: dict) -> str:
    import pandas as pd

    st = res["settings"]
    rows = []
    for ref_name, label in (("reference", "procedural, point values"),
                            ("reference_texel", "procedural, texel-filtered (the training data)"),
                            ("lights_within_ring", "point values; lights beyond the grid's ring "
                                                   "cut from both (a diagnostic)"),
                            ("reference_other_seed", "the point reference at the next seed, "
                                                     "against itself (the noise)")):
        for part, v in res["against"].get(ref_name, {}).items():
            rows.append({"reference": label, "pixels": part, "PSNR dB": v["psnr_db"],
                         "FLIP": v["flip"], "mean ratio": v.get("mean_ratio", math.nan),
                         "PSNR dB, mean bias removed": v.get("psnr_bias_removed_db", math.nan)})
    times = [{"render": k, "median s": v["median_s"], "min s": v["min_s"], "max s": v["max_s"],
              "repeats": len(v["repeat_s"]), "share in the BSDF": v["bsdf_share"],
              "BSDF lanes": v["bsdf_lanes"]} for k, v in res["times"].items()]
    bands = pd.DataFrame(res["band_means"])
    grid = bands.pivot_table(index=bands["view_deg"].map(lambda b: f"view {b[0]}-{b[1]}°"),
                             columns=bands["light_deg"].map(lambda b: f"light {b[0]}-{b[1]}°"),
                             values="ratio", sort=False)
    t = res["model_test_psnr_db"]
    return "\n".join([
        f"# make scene: {res['material']} ({res['profile']})", "",
        f"{st['width']}×{st['height']} pixels, {st['spp']} samples per pixel, seed {st['seed']}, "
        f"Mitsuba {st['variant']} path tracer to depth {st['max_depth']} (no Russian roulette); "
        f"floor, sphere and cloth in the material, one period per {st['period_length']} units; "
        f"environment map and a point light. Parallax convention {st['parallax']}.", "",
        "## Neural against the procedural material", "",
        tables.to_markdown(pd.DataFrame(rows).round(3)), "",
        f"The model's own test PSNR ({t['pairs']} pairs, the emulator): mean {t['mean_db']:.2f} dB, "
        f"median {t['median_db']:.2f}, worst {t['worst_db']:.2f}. The scene's PSNR on the "
        f"material's pixels (point reference) is {res['gap_to_test_psnr_db']:.2f} dB below that "
        "mean.", "",
        "## Wall time per frame", "",
        tables.to_markdown(pd.DataFrame(times).round(3)), "",
        f"The plugin: {res['plugin_seconds_per_million_lanes']:.3f} s per million evaluations "
        "(conversion to numpy, the compiled emulator, the return arrays). The stage's process "
        f"peaked at {res['peak_rss_mb']:.0f} MB.", "",
        "## The BTFs point-wise: mean neural / mean reference by elevation band", "",
        "Random uv, directions uniform in solid angle within each band; the grid's outer ring is "
        "at 64° (centred placement).", "",
        tables.to_markdown(grid.round(3).reset_index().rename(columns={"view_deg": ""})), "",
        "## The BTFs point-wise by the half-vector's angle from the normal", "",
        "Random uv, difference vectors uniform (view and light above the surface): where the "
        "glossy lobes' peaks are.", "",
        tables.to_markdown(pd.DataFrame([{"half-vector": f"{r['half_deg'][0]}-{r['half_deg'][1]}°",
                                          "reference mean": r["reference_mean"],
                                          "mean ratio": r["ratio"],
                                          "relative mean abs error": r["relative_abs_error"]}
                                         for r in res.get("half_vector_errors", [])]).round(3)), "",
        f"Note: {res['note']}.", ""])


STAGE = SceneStage()

if __name__ == "__main__":
    sys.exit(stage_main(STAGE))
