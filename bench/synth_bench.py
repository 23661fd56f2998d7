"""Synth renderer benchmark: a full dataset of the profile, this renderer against Mitsuba's own
`mi.render` (orthographic camera, equal samples per texel) and the flat fast path against ray
tracing, all measured in one run -> <build>/benchmarks/synth.json and synth.md.

    python -m bench.synth_bench [--profile P] [--material M] [--views V] [--repeats K]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline import directions
from pipeline.config import load_config
from pipeline.console import get_logger
from pipeline.io import write_json_atomic, write_text_atomic
from pipeline.stage import build_root, cli_main
from bench.results import commit, jsonable, machine, output_json, sized

TARGET_DATASET_S = 180.0   # default profile: 10⁴ pairs at 128², 4 spp, height field, in 3 minutes
TARGET_FLAT_SPEEDUP = 3.0
log = get_logger("bench.synth")


def timed(fn, repeats: int, warmup: int = 1):
    """Median wall time of fn() over `repeats` runs after `warmup` runs: (median, all, last)."""
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times, out


class MitsubaReference:
    """The same images through Mitsuba's own pipeline: the height-field mesh with the material's
    BSDF, a directional emitter (irradiance 1) from wi and an orthographic camera along −wo whose
    to_world shears the film onto the texel grid of z = 0, integrator `direct` with one emitter
    sample, box pixel filter, s² samples per pixel (random positions inside the pixel)."""

    def __init__(self, renderer, tan_max: float):
        import mitsuba as mi

        from bench.render import mitsuba_mesh
        from synth.render import height_field_mesh, needed_margin

        self.mi, self.rd = mi, renderer
        m = renderer.maps
        height = m.height if m.height is not None \
            else np.zeros((renderer.r, renderer.r), np.float32)
        pos, nrm, uv, faces = height_field_mesh(height, min(needed_margin(height, tan_max), 4.0))
        mesh = mitsuba_mesh(mi, "height_field", pos, nrm, uv, faces, renderer.bsdf)
        self.z_top = float(height.max()) + 1e-3
        r, spp = renderer.r, renderer.s ** 2
        self.spp = spp
        self.scene = mi.load_dict({
            "type": "scene", "height_field": mesh,
            "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
            "light": {"type": "directional", "direction": [0.0, 0.0, -1.0],
                      "irradiance": {"type": "rgb", "value": 1.0}},
            "sensor": {"type": "orthographic", "to_world": self._camera(np.array([0.0, 0.0, 1.0])),
                       "near_clip": 1e-4, "far_clip": 1e3,
                       "sampler": {"type": "independent", "sample_count": spp},
                       "film": {"type": "hdrfilm", "width": r, "height": r,
                                "rfilter": {"type": "box"}, "pixel_format": "rgb"}}})
        self.params = mi.traverse(self.scene)

    def _camera(self, wo):
        # Camera space (cx, cy) in [-1, 1]² maps to film pixel ((1 − cx)/2, (1 − cy)/2)·R, so
        # columns −0.5 e_x, −0.5 e_y put pixel (x, y) over texel u = ((x+.5)/R, (y+.5)/R).
        m = np.eye(4)
        m[:3, 0] = [-0.5, 0.0, 0.0]
        m[:3, 1] = [0.0, -0.5, 0.0]
        m[:3, 2] = -np.asarray(wo)
        m[:3, 3] = np.array([0.5, 0.5, 0.0]) + np.asarray(wo) * (self.z_top / wo[2])
        return self.mi.ScalarTransform4f(m.tolist())

    def _light(self, wi):
        wi = np.asarray(wi, np.float64)
        up = [0.0, 0.0, 1.0] if abs(wi[2]) < 0.9 else [1.0, 0.0, 0.0]
        return self.mi.ScalarTransform4f().look_at(origin=[0.0, 0.0, 0.0], target=(-wi).tolist(),
                                                   up=up)

    def render_view(self, wo, wi):
        self.params["sensor.to_world"] = self._camera(np.asarray(wo, np.float64))
        self.params.update()
        out = []
        for k, w in enumerate(wi):
            self.params["light.to_world"] = self._light(w)
            self.params.update()
            out.append(np.asarray(self.mi.render(self.scene, spp=self.spp, seed=k)))
        return np.stack(out)


def main(argv=None) -> int:
    return cli_main("bench.synth", _main, argv)


def _main(argv) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.synth_bench", description=__doc__)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--material", default="tiles", help="height-field material of the dataset run")
    ap.add_argument("--flat-material", default="flat")
    ap.add_argument("--views", type=int, default=2, help="views (each × n² lights) per timing")
    ap.add_argument("--flat-views", type=int, default=10,
                    help="views for the flat comparison (its fast path is short: more views)")
    ap.add_argument("--repeats", type=int, default=None, help="default 3 (smoke: 2)")
    ap.add_argument("--skip-dataset", action="store_true", help="leave out the full dataset run")
    ap.add_argument("--build-dir", default=None, help="output root (default: $BTF_BUILD, else build/)")
    ap.add_argument("--out", default=None, help="JSON path (default <build>/benchmarks/synth.json)")
    args = ap.parse_args(argv)
    sized(args, {"repeats": (3, 2)})
    cfg = load_config(args.profile, args.material, build_dir=args.build_dir)
    flat_cfg = load_config(args.profile, args.flat_material)
    build = build_root(args.build_dir)
    out_json = output_json(args, "synth")

    from synth.mitsuba_env import select_variant

    variant = select_variant(cfg.mitsuba.variant)
    from synth.materials import generate
    from synth.render import MitsubaRenderer
    from synth.stage import library_versions, render_dataset, tan_max

    sc = cfg.synth
    n, r, s = sc.n_dirs, sc.resolution, sc.samples_per_axis
    dirs = directions.grid_directions(n, sc.lift)
    views = np.linspace(0, n * n - 1, min(args.views, n * n)).round().astype(int)
    tmax = tan_max(dirs)
    samples = len(views) * n * n * r * r * s * s
    result = {"machine": machine(), "versions": {**library_versions(), "variant": variant},
              **commit(), "profile": args.profile,
              "settings": {"n_dirs": n, "resolution": r, "samples_per_texel": s * s,
                           "views": views.tolist(), "repeats": args.repeats,
                           "material": args.material, "flat_material": args.flat_material}}

    # 1. This renderer against mi.render on the same images (height-field material).
    maps = generate(cfg.material, r, sc.height_scale)
    ours = MitsubaRenderer(maps, s, tan_max=tmax)
    ref = MitsubaReference(ours, tmax)
    t_ours, all_ours, img_ours = timed(lambda: [ours.render_view(dirs[v], dirs) for v in views],
                                       args.repeats)
    t_mi, all_mi, img_mi = timed(lambda: [ref.render_view(dirs[v], dirs) for v in views],
                                 args.repeats)
    a, b = np.concatenate(img_ours), np.concatenate(img_mi)
    result["ours_vs_mi_render"] = {
        "images": int(a.shape[0]), "texel_samples": samples,
        "ours_s": t_ours, "ours_runs_s": all_ours, "mi_render_s": t_mi, "mi_render_runs_s": all_mi,
        "ours_samples_per_s": samples / t_ours, "mi_render_samples_per_s": samples / t_mi,
        "speedup_ours_over_mi_render": t_mi / t_ours,
        # mi.render jitters inside pixels: its images are noisy versions of ours.
        "mean_abs_diff_over_mean": float(np.abs(a - b).mean() / max(a.mean(), 1e-30)),
        "mean_ratio_mi_over_ours": float(b.mean() / max(a.mean(), 1e-30)),
    }
    log.info(f"ours {t_ours:.2f} s vs mi.render {t_mi:.2f} s for {a.shape[0]} images "
             f"({t_mi / t_ours:.2f}x)")

    # 2. Flat fast path against ray tracing the same flat material.
    fmaps = generate(flat_cfg.material, r, flat_cfg.synth.height_scale)
    fast = MitsubaRenderer(fmaps, s, tan_max=tmax, trace=False)
    traced = MitsubaRenderer(fmaps, s, tan_max=tmax, trace=True)
    fviews = np.linspace(0, n * n - 1, min(args.flat_views, n * n)).round().astype(int)
    t_fast, all_fast, img_fast = timed(lambda: [fast.render_view(dirs[v], dirs) for v in fviews],
                                       args.repeats)
    t_tr, all_tr, img_tr = timed(lambda: [traced.render_view(dirs[v], dirs) for v in fviews],
                                 args.repeats)
    fa, ta = np.concatenate(img_fast).astype(np.float64), np.concatenate(img_tr).astype(np.float64)
    speed = t_tr / t_fast
    result["flat_fast_vs_traced"] = {
        "views": fviews.tolist(), "fast_s": t_fast, "fast_runs_s": all_fast, "traced_s": t_tr, "traced_runs_s": all_tr,
        "speedup": speed, "target": TARGET_FLAT_SPEEDUP, "target_met": speed >= TARGET_FLAT_SPEEDUP,
        "max_rel_diff": float(np.max(np.abs(fa - ta) / np.maximum(np.abs(ta), 1e-30))),
    }
    log.info(f"flat fast path {t_fast:.3f} s vs traced {t_tr:.3f} s ({speed:.1f}x)")

    # 3. The whole dataset of the profile (grid + held-out, EXRs, caches, manifest), once.
    if not args.skip_dataset:
        build.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="synth-bench-", dir=build) as tmp:
            t0 = time.perf_counter()
            man = render_dataset(cfg, Path(tmp) / "synth")
            t_ds = time.perf_counter() - t0
        total = (n ** 4 + sc.heldout_pairs) * r * r * s * s
        result["dataset"] = {"seconds": t_ds, "pairs": n ** 4, "heldout_pairs": sc.heldout_pairs,
                             "texel_samples": total, "samples_per_s": total / t_ds,
                             "path": man["renderer"]["path"], "repeats": 1,
                             "target_s": TARGET_DATASET_S if args.profile == "default" else None,
                             "target_met": (t_ds <= TARGET_DATASET_S) if args.profile == "default"
                             else None}
        log.info(f"dataset {args.profile}/{args.material}: {t_ds:.1f} s")

    # Other work on the machine slows every timing alike; the load at the end says how much.
    result["load_average_at_end"] = list(os.getloadavg())
    write_json_atomic(out_json, jsonable(result))
    write_text_atomic(out_json.with_suffix(".md"), markdown(result))
    log.info(f"wrote {out_json} and {out_json.with_suffix('.md').name}")
    return 0


def markdown(result: dict) -> str:
    """synth.md: medians, spread and ratios of the JSON."""
    import pandas as pd

    from bench import tables

    a, f = result["ours_vs_mi_render"], result["flat_fast_vs_traced"]
    flat_images = len(f["views"]) * result["settings"]["n_dirs"] ** 2
    rows = [{"timing": "this renderer", "images": a["images"], "median_s": a["ours_s"],
             "spread_s": tables.spread(a["ours_runs_s"]), "ratio": 1.0},
            {"timing": "mi.render, same images", "images": a["images"], "median_s": a["mi_render_s"],
             "spread_s": tables.spread(a["mi_render_runs_s"]),
             "ratio": a["speedup_ours_over_mi_render"]},
            {"timing": "flat fast path", "images": flat_images, "median_s": f["fast_s"],
             "spread_s": tables.spread(f["fast_runs_s"]), "ratio": 1.0},
            {"timing": "flat ray traced", "images": flat_images, "median_s": f["traced_s"],
             "spread_s": tables.spread(f["traced_runs_s"]), "ratio": f["speedup"]}]
    sections = [("Renderer timings (wall seconds; ratio = time / the first row of its pair)",
                 pd.DataFrame(rows))]
    if "dataset" in result:
        d = result["dataset"]
        sections.append(("Whole dataset (one run)", pd.DataFrame([{
            "pairs": d["pairs"], "test_pairs": d["heldout_pairs"], "seconds": d["seconds"],
            "M_samples_per_s": d["samples_per_s"] / 1e6, "path": d["path"],
            "target_s": d["target_s"], "target_met": d["target_met"]}])))
    notes = [f"mi.render differs from this renderer by {a['mean_abs_diff_over_mean']:.3g} of the "
             f"mean (it jitters inside pixels); flat fast path vs traced: max relative difference "
             f"{f['max_rel_diff']:.3g}.",
             f"Load average at the end: {', '.join(f'{x:.2f}' for x in result['load_average_at_end'])}."]
    return tables.benchmark_markdown("Synth renderer benchmark (make benchmarks)", result,
                                     sections, notes)


if __name__ == "__main__":
    sys.exit(main())
