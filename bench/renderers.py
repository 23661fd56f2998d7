"""Blender's Cycles against Mitsuba (synth's two renderers), in one run ->
<build>/benchmarks/renderers.json and renderers.md (docs/blender.md explains the figures).

1. Agreement where the two models are the same, with stated bounds (the "checks"):
   - Lambertian with a textured albedo on the flat plane against the closed form
     albedo·cos θi/π, per texel, in both renderers (bound 1%);
   - a GGX conductor (gold, complex IOR, two roughnesses) on the flat plane: per-pair mean of
     Cycles against Mitsuba (bound 3%).
2. The pipeline's materials (principled, with their height fields): per-pair means, a histogram
   of the per-pair log ratio and display PSNR of Cycles against Mitsuba: the models differ, so
   these are reported, not bounded.
3. Time and quality: the same images from both at equal samples per texel (wall time), and
   quality at equal time: each renderer at several sample counts against its own converged
   render, so that PSNR can be read off at the same seconds.

    python -m bench.renderers [--profile P] [--resolution R] [--n-dirs N] [--repeats K]
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

from pipeline import directions
from pipeline.config import load_config
from pipeline.console import get_logger
from pipeline.io import write_json_atomic, write_text_atomic
from pipeline.metrics import display, psnr
from pipeline.stage import cli_main
from bench.results import commit, jsonable, machine, output_json, sized
from bench.synth_bench import timed

LAMBERT_BOUND = 0.01       # per texel, against the closed form
CONDUCTOR_BOUND = 0.03     # per-pair mean, Cycles against Mitsuba
ROUGHNESSES = (0.3, 0.6)
OBLIQUE_COS = 0.7          # a pair is oblique when its view or light is beyond 45.6°
HIST_EDGES = [-1.0, -0.3, -0.1, -0.03, -0.01, 0.01, 0.03, 0.1, 0.3, 1.0]   # log(blender/mitsuba)
log = get_logger("bench.renderers")


def grid_pairs(n: int, lift: str):
    """Every (view, light) pair of the n×n concentric grid: wo, wi [n⁴, 3] and the directions."""
    d = directions.grid_directions(n, lift)
    return np.repeat(d, len(d), axis=0), np.tile(d, (len(d), 1)), d


def render_grid(renderer, d: np.ndarray) -> np.ndarray:
    """[n⁴, R, R, 3]: view io under every light, in the dataset's pair order."""
    return np.concatenate([renderer.render_view(w, d) for w in d])


def _pair(cls, maps, s, tmax, options, identity):
    return cls(maps, s, tan_max=tmax, options=options, identity=identity)


def agreement(mitsuba, blender, r: int, n: int, lift: str, s_high: int, spp_high: int) -> dict:
    """Section 1: Lambertian against the closed form, the conductor between the renderers."""
    from synth.materials import GOLD_ETA, GOLD_K, Maps

    wo, wi, d = grid_pairs(n, lift)
    tmax = float(np.max(np.sqrt(1 - d[:, 2] ** 2) / d[:, 2]))
    rng = np.random.default_rng(5)
    albedo = rng.uniform(0.05, 0.95, (r, r, 3)).astype(np.float32)
    lam = Maps(albedo, np.full((r, r), 0.5, np.float32), np.zeros((r, r), np.float32), 0.5, None,
               bsdf="diffuse").check("lambertian")
    closed = albedo[None] * (np.maximum(wi[:, 2], 0) / math.pi)[:, None, None, None]
    out = {"lambertian": {"pairs": int(len(wo)), "resolution": r, "bound": LAMBERT_BOUND}}
    for name, (cls, opts, ident), s in (("mitsuba", mitsuba, s_high), ("blender", blender, 1)):
        o = dict(opts, samples=spp_high) if name == "blender" else opts
        rd = _pair(cls, lam, s, tmax, o, ident)
        try:
            img = render_grid(rd, d)
        finally:
            rd.close()
        rel = np.abs(img - closed) / np.maximum(closed, 1e-12)
        out["lambertian"][name] = {"max_rel_texel": float(rel.max()),
                                   "mean_rel_texel": float(rel.mean()),
                                   "share_within_bound": float(np.mean(rel <= LAMBERT_BOUND)),
                                   "samples_per_texel": rd.samples_per_image() // (r * r)}
    out["conductor"] = {"bound": CONDUCTOR_BOUND, "eta": list(GOLD_ETA), "k": list(GOLD_K),
                        "cases": []}
    for rough in ROUGHNESSES:
        maps = Maps(np.ones((r, r, 3), np.float32), np.full((r, r), rough, np.float32),
                    np.ones((r, r), np.float32), 0.5, None, bsdf="conductor",
                    scalars={"eta": GOLD_ETA, "k": GOLD_K}).check("conductor")
        means = {}
        for name, (cls, opts, ident), s in (("mitsuba", mitsuba, s_high), ("blender", blender, 1)):
            o = dict(opts, samples=spp_high) if name == "blender" else opts
            rd = _pair(cls, maps, s, tmax, o, ident)
            try:
                means[name] = render_grid(rd, d).mean(axis=(1, 2)).astype(np.float64)
            finally:
                rd.close()
        m, b = means["mitsuba"], means["blender"]
        lit = m.mean(axis=1) > 1e-6 * max(m.mean(), 1e-30)
        rel = np.abs(b[lit] - m[lit]) / np.maximum(m[lit], 1e-30)
        out["conductor"]["cases"].append({
            "roughness": rough, "alpha": rough * rough, "pairs": int(lit.sum()),
            "max_rel_pair_mean": float(rel.max()), "median_rel_pair_mean": float(np.median(rel)),
            "ratio_of_totals": float(b[lit].sum() / m[lit].sum())})
    lam_ok = all(out["lambertian"][k]["max_rel_texel"] <= LAMBERT_BOUND for k in ("mitsuba", "blender"))
    con_ok = all(c["max_rel_pair_mean"] <= CONDUCTOR_BOUND for c in out["conductor"]["cases"])
    out["checks"] = {"lambertian_within_1pct": lam_ok, "conductor_within_3pct": con_ok}
    return out


def materials(mitsuba, blender, names, profile: str, r: int, n: int, s: int) -> list[dict]:
    """Section 2: each material as synth makes it, rendered by both at equal samples."""
    from synth.materials import generate
    from synth.stage import tan_max

    rows = []
    for name in names:
        cfg = load_config(profile, name, [f"synth.resolution={r}", f"synth.n_dirs={n}"])
        if cfg.material.generator == "measured":
            continue
        maps = generate(cfg.material, r, cfg.synth.height_scale)
        wo, wi, d = grid_pairs(n, cfg.synth.lift)
        tmax = tan_max(d)
        imgs = {}
        for key, (cls, opts, ident) in (("mitsuba", mitsuba), ("blender", blender)):
            rd = _pair(cls, maps, s, tmax, opts, ident)
            try:
                imgs[key] = render_grid(rd, d).astype(np.float64)
            finally:
                rd.close()
        m, b = imgs["mitsuba"], imgs["blender"]
        pm, pb = m.mean(axis=(1, 2, 3)), b.mean(axis=(1, 2, 3))
        lit = pm > 1e-6 * max(pm.mean(), 1e-30)
        logr = np.log(np.maximum(pb[lit], 1e-30) / pm[lit])
        hist, _ = np.histogram(np.clip(logr, HIST_EDGES[0], HIST_EDGES[-1]), bins=HIST_EDGES)
        dm, db = display(m), display(b)
        p = [psnr(dm[k], db[k]) for k in range(len(m))]
        finite = [x for x in p if math.isfinite(x)]
        oblique = np.minimum(wo[:, 2], wi[:, 2]) < OBLIQUE_COS
        rows.append({
            "material": name, "bsdf": maps.bsdf, "traced": not maps.flat, "pairs": int(len(wo)),
            "mean_mitsuba": float(pm.mean()), "mean_blender": float(pb.mean()),
            "ratio_of_means": float(pb.mean() / max(pm.mean(), 1e-30)),
            "median_pair_ratio": float(np.exp(np.median(logr))),
            "p10_pair_ratio": float(np.exp(np.percentile(logr, 10))),
            "p90_pair_ratio": float(np.exp(np.percentile(logr, 90))),
            "ratio_oblique": _ratio(pb, pm, oblique & lit),
            "ratio_not_oblique": _ratio(pb, pm, ~oblique & lit),
            "log_ratio_histogram": {"edges": HIST_EDGES, "counts": hist.tolist()},
            "display_psnr_db": float(np.mean(finite)) if finite else math.inf,
            "display_psnr_min_db": float(np.min(finite)) if finite else math.inf})
        log.info(f"{name}: Cycles/Mitsuba mean {rows[-1]['ratio_of_means']:.3f}, display PSNR "
                 f"{rows[-1]['display_psnr_db']:.1f} dB")
    return rows


def _ratio(b, m, where):
    """sum(b)/sum(m) over the pairs `where`, None when there are none."""
    return float(b[where].sum() / max(m[where].sum(), 1e-30)) if where.any() else None


def timing(mitsuba, blender, profile: str, material: str, r: int, n: int, repeats: int,
           s_list, spp_list, s_ref: int, spp_ref: int, views: int) -> dict:
    """Section 3: equal images (same samples per texel) and quality at equal time."""
    from synth.materials import generate
    from synth.stage import tan_max

    cfg = load_config(profile, material, [f"synth.resolution={r}", f"synth.n_dirs={n}"])
    maps = generate(cfg.material, r, cfg.synth.height_scale)
    d = directions.grid_directions(n, cfg.synth.lift)
    tmax = tan_max(d)
    vs = np.linspace(0, len(d) - 1, min(views, len(d))).round().astype(int)

    def run(key, count):
        cls, opts, ident = mitsuba if key == "mitsuba" else blender
        s = count if key == "mitsuba" else 1
        o = dict(opts, samples=count) if key == "blender" else opts
        rd = _pair(cls, maps, s, tmax, o, ident)
        try:
            med, runs, img = timed(lambda: np.concatenate([rd.render_view(d[v], d) for v in vs]),
                                   repeats)
        finally:
            rd.close()
        return med, runs, img.astype(np.float64), rd.samples_per_image() // (r * r)

    images = len(vs) * len(d)
    out = {"material": material, "resolution": r, "n_dirs": n, "views": vs.tolist(),
           "images": images, "repeats": repeats, "curves": {}}
    for key, counts, ref_count in (("mitsuba", s_list, s_ref), ("blender", spp_list, spp_ref)):
        _, _, ref, ref_spt = run(key, ref_count)
        dref = display(ref)
        points = []
        for c in counts:
            med, runs, img, spt = run(key, c)
            di = display(img)
            q = float(np.mean([min(psnr(dref[k], di[k]), 99.0) for k in range(len(img))]))
            # Display PSNR saturates where highlights clip; the linear error does not.
            rel = float(np.sqrt(np.mean((img - ref) ** 2)) / max(float(np.mean(ref)), 1e-30))
            points.append({"samples_per_texel": spt, "median_s": med, "runs_s": runs,
                           "ms_per_image": 1e3 * med / images, "psnr_vs_own_reference_db": q,
                           "rel_rmse_vs_own_reference": rel})
        out["curves"][key] = {"reference_samples_per_texel": ref_spt, "points": points}
    eq = {}
    for key in ("mitsuba", "blender"):
        eq[key] = next((p for p in out["curves"][key]["points"]
                        if p["samples_per_texel"] == cfg.synth.samples_per_axis ** 2), None)
    if eq["mitsuba"] and eq["blender"]:
        out["equal_images"] = {"samples_per_texel": eq["mitsuba"]["samples_per_texel"],
                               "mitsuba_s": eq["mitsuba"]["median_s"],
                               "blender_s": eq["blender"]["median_s"],
                               "blender_over_mitsuba": eq["blender"]["median_s"]
                               / eq["mitsuba"]["median_s"]}
    # Quality at equal time: for each Cycles point's time, the lowest error Mitsuba reached
    # within that time (its best measured point no slower). Equal quality: for each Mitsuba
    # point, the time Cycles needs for the same error, interpolated on its curve (log-log),
    # where that error is inside Cycles' measured range.
    mp, bp = out["curves"]["mitsuba"]["points"], out["curves"]["blender"]["points"]
    out["equal_time"] = []
    for p in bp:
        within = [q for q in mp if q["median_s"] <= p["median_s"]]
        best = min(within, key=lambda q: q["rel_rmse_vs_own_reference"]) if within else None
        out["equal_time"].append({
            "seconds": p["median_s"], "blender_rel_rmse": p["rel_rmse_vs_own_reference"],
            "mitsuba_best_rel_rmse": best["rel_rmse_vs_own_reference"] if best else None,
            "mitsuba_best_s": best["median_s"] if best else None})
    be = np.array([math.log(max(p["rel_rmse_vs_own_reference"], 1e-12)) for p in bp])
    bt = np.array([math.log(p["median_s"]) for p in bp])
    order = np.argsort(be)
    out["equal_quality"] = []
    for q in mp:
        e = math.log(max(q["rel_rmse_vs_own_reference"], 1e-12))
        inside = be[order[0]] <= e <= be[order[-1]]
        t = float(np.exp(np.interp(e, be[order], bt[order]))) if inside else None
        out["equal_quality"].append({
            "rel_rmse": q["rel_rmse_vs_own_reference"], "mitsuba_s": q["median_s"],
            "blender_s": t, "blender_over_mitsuba": t / q["median_s"] if t else None})
    return out


def markdown(res: dict) -> str:
    import pandas as pd

    from bench import tables

    a = res["agreement"]
    lam = pd.DataFrame([{"renderer": k, **a["lambertian"][k]} for k in ("mitsuba", "blender")])
    con = pd.DataFrame(a["conductor"]["cases"])
    mats = pd.DataFrame([{k: v for k, v in row.items() if k != "log_ratio_histogram"}
                         for row in res["materials"]])
    t = res["timing"]
    curves = pd.DataFrame([{"renderer": k, **{x: y for x, y in p.items() if x != "runs_s"},
                            "spread_s": tables.spread(p["runs_s"])}
                           for k, c in t["curves"].items() for p in c["points"]])
    sections = [
        (f"Lambertian against albedo·cos θi/π (bound {LAMBERT_BOUND:.0%} per texel)", lam),
        (f"GGX conductor, Cycles against Mitsuba (bound {CONDUCTOR_BOUND:.0%} per pair mean)", con),
        ("The materials: Cycles against Mitsuba (different principled models; reported)", mats),
        (f"Time and quality on {t['material']}, {t['images']} images of {t['resolution']}² "
         f"(wall seconds, median of {t['repeats']})", curves),
        ("Quality at equal time: relative RMS error against each renderer's own converged "
         "render, Mitsuba's best within each Cycles time", pd.DataFrame(t["equal_time"])),
        ("Time at equal quality (Cycles interpolated at each Mitsuba error, log-log)",
         pd.DataFrame(t["equal_quality"])),
    ]
    head = (f"# Renderers: Cycles against Mitsuba\n\nchecks: {a['checks']}\n\n"
            f"machine: {res['machine'].get('cpu')}, {res['machine'].get('cpu_count')} CPUs; "
            f"Blender {res['versions']['blender']}, Mitsuba {res['versions']['mitsuba']}\n")
    return head + "".join(f"\n## {title}\n\n{tables.to_markdown(df)}\n" for title, df in sections)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.renderers", description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="default")
    ap.add_argument("--material", default="tiles", help="material of the timing study")
    ap.add_argument("--resolution", type=int, default=None, help="texels per side (default 32; smoke 8)")
    ap.add_argument("--n-dirs", type=int, default=None, help="grid n (n⁴ pairs; default 4, smoke 2)")
    ap.add_argument("--repeats", type=int, default=None, help="timing repeats (default 3, smoke 1)")
    ap.add_argument("--views", type=int, default=None, help="views in the timing (default 4, smoke 1)")
    ap.add_argument("--build-dir", default=None)
    ap.add_argument("--out", default=None, help="JSON path (default <build>/benchmarks/renderers.json)")
    args = ap.parse_args(argv)
    sized(args, {"resolution": (32, 8), "n_dirs": (4, 2), "repeats": (3, 1), "views": (4, 1)})
    cfg = load_config(args.profile, args.material, build_dir=args.build_dir)
    out_json = output_json(args, "renderers")
    from synth.renderers import renderer_class
    from synth.stage import library_versions

    mcls, bcls = renderer_class("mitsuba"), renderer_class("blender")
    mopts, bopts = cfg.section_dict("mitsuba"), cfg.section_dict("blender")
    mitsuba = (mcls, mopts, mcls.setup(mopts))
    blender = (bcls, bopts, bcls.setup(bopts))
    smoke = args.profile == "smoke"
    t0 = time.perf_counter()
    res = {"machine": machine(), **commit(), "profile": args.profile,
           "versions": {**library_versions(), "variant": mitsuba[2]["variant"],
                        "blender": blender[2]["blender"]},
           "settings": {"resolution": args.resolution, "n_dirs": args.n_dirs,
                        "samples_per_texel": cfg.synth.samples_per_axis ** 2}}
    res["agreement"] = agreement(mitsuba, blender, args.resolution, args.n_dirs, cfg.synth.lift,
                                 s_high=2 if smoke else 4, spp_high=16 if smoke else 64)
    log.info(f"agreement checks: {res['agreement']['checks']}")
    names = [m for m in cfg.materials if load_config(args.profile, m).material.generator != "measured"]
    res["materials"] = materials(mitsuba, blender, names, args.profile, args.resolution,
                                 args.n_dirs, cfg.synth.samples_per_axis)
    res["timing"] = timing(mitsuba, blender, args.profile, args.material, args.resolution,
                           args.n_dirs, args.repeats,
                           s_list=(1, 2) if smoke else (1, 2, 3, 4),
                           spp_list=(1, 4) if smoke else (1, 4, 9, 16, 32),
                           s_ref=3 if smoke else 8, spp_ref=16 if smoke else 128, views=args.views)
    res["seconds"] = time.perf_counter() - t0
    res["load_average_at_end"] = list(os.getloadavg())
    write_json_atomic(out_json, jsonable(res))
    write_text_atomic(out_json.with_suffix(".md"), markdown(res))
    log.info(f"wrote {out_json} and {out_json.with_suffix('.md').name} in {res['seconds']:.0f} s")
    return 0 if all(res["agreement"]["checks"].values()) else 1


if __name__ == "__main__":
    sys.exit(cli_main("bench.renderers", main))
