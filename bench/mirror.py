"""Near-mirror pairs: how wide a material's specular lobe is against the grid's spacing, and
whether the grid's images alias it (`make mirror`, docs/benchmarks.md).

`python -m bench.mirror --material tiles [--profile default] [--pair K]` takes a test pair (by
default the shipped model's worst one whose half-vector lies within MIRROR_DEG of the normal;
`--pair` names another) and, with the dataset's own renderer and settings:

- sweeps the half-vector from the normal (the exact mirror pair of the test pair's view) to past
  the test pair, keeping the view: the mean radiance of each image against the offset gives the
  lobe's width (the offset where the mean above the last offset's falls to half of its value at
  the mirror);
- finds the grid's pairs near the same configuration: the smallest non-zero half-vector angle
  among grid pairs whose difference angle is within DIFF_DEG of the test pair's;
- renders the grid's mirror pair nearest the test pair averaged over its light's grid cell
  (CELL_SAMPLES lights uniform in the cell's square, as a measured BTF's finite aperture
  would) beside its point sample at the cell's centre: a ratio far from 1 means the grid's
  images alias the highlight.

Writes <build>/<profile>/<material>/bench/mirror.json, mirror.md and mirror.png (the sweep's
images on the display scale). A diagnosis for the report: it changes nothing that trains.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
from pathlib import Path

import numpy as np

from pipeline.config import REPO_ROOT, load_config
from pipeline.directions import reflect
from pipeline.console import get_logger

log = get_logger("bench.mirror")

MIRROR_DEG = 10.0                 # half-vector angle below which a test pair counts as near-mirror
OFFSETS_DEG = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0)
DIFF_DEG = 10.0
CELL_SAMPLES = 64
CELL_SEED = 0


def half_angle_deg(wo: np.ndarray, wi: np.ndarray) -> np.ndarray:
    h = np.asarray(wo, np.float64) + np.asarray(wi, np.float64)
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(h[..., 2], -1.0, 1.0)))


def diff_angle_deg(wo: np.ndarray, wi: np.ndarray) -> np.ndarray:
    """θ_d: the angle between the light and the half-vector."""
    h = np.asarray(wo, np.float64) + np.asarray(wi, np.float64)
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(h * np.asarray(wi, np.float64), -1), -1.0, 1.0)))


def sweep_lights(wo: np.ndarray, wi: np.ndarray, offsets_deg) -> np.ndarray:
    """Lights whose half-vector with wo lies at each offset from the normal, towards the half-
    vector of (wo, wi) (at the normal's side of it: same azimuth)."""
    h = np.asarray(wo, np.float64) + np.asarray(wi, np.float64)
    phi = math.atan2(h[1], h[0])
    t = np.radians(np.asarray(offsets_deg, np.float64))
    hs = np.stack([np.sin(t) * math.cos(phi), np.sin(t) * math.sin(phi), np.cos(t)], -1)
    return reflect(np.broadcast_to(np.asarray(wo, np.float64), hs.shape), hs)


def lobe_half_width(offsets_deg, means) -> float:
    """The offset where mean − mean[-1] first falls to half of mean[0] − mean[-1] (linear
    between samples); NaN when the mirror is not brighter than the last offset."""
    m = np.asarray(means, np.float64)
    excess = m - m[-1]
    if not excess[0] > 0:
        return math.nan
    half = 0.5 * excess[0]
    for k in range(1, len(m)):
        if excess[k] <= half:
            a, b = excess[k - 1], excess[k]
            f = (a - half) / (a - b) if a != b else 0.0
            return float(offsets_deg[k - 1] + f * (offsets_deg[k] - offsets_deg[k - 1]))
    return float(offsets_deg[-1])


def grid_spacing_near(ds, theta_d: float) -> dict:
    """The grid's pairs near the mirror configuration at difference angle theta_d."""
    th = half_angle_deg(ds.grid_wo, ds.grid_wi)
    td = diff_angle_deg(ds.grid_wo, ds.grid_wi)
    near_d = np.abs(td - theta_d) <= DIFF_DEG
    exact = th < 0.01
    off = th[near_d & ~exact]
    return {"exact_mirror_pairs": int(exact.sum()),
            "exact_mirror_pairs_near_theta_d": int((exact & near_d).sum()),
            "smallest_nonzero_theta_h_deg_near_theta_d": float(off.min()) if off.size else math.nan,
            "pairs_with_theta_h_0.5_to_4_deg": int(((th > 0.5) & (th < 4.0)).sum())}


def pick_pair(ds, results: dict | None) -> int:
    """The shipped model's worst near-mirror test pair (or the nearest to the mirror when no
    bench results exist)."""
    th = half_angle_deg(ds.heldout_wo, ds.heldout_wi)
    near = np.flatnonzero(th < MIRROR_DEG)
    if results is not None and near.size:
        sp = results.get("splits", {})
        model = next((b for b in results["backends"] if b["name"] == sp.get("backend")), None)
        if model is not None:
            p = np.asarray(model["psnr"], np.float64)
            return int(near[np.argmin(p[near])])
    return int(np.argmin(th))


def main(argv=None) -> int:
    from bench.results import commit, jsonable, machine, versions
    from pipeline import directions
    from pipeline.formats import dataset
    from pipeline.io import read_json, write_json_atomic, write_text_atomic
    from pipeline.metrics import display, psnr
    from synth import renderers
    from synth.materials import generate
    from synth.stage import tan_max

    ap = argparse.ArgumentParser(prog="python -m bench.mirror", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--material", default=None)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--pair", type=int, default=None, help="test pair (default: see above)")
    ap.add_argument("--build-dir", default=os.environ.get("BTF_BUILD") or str(REPO_ROOT / "build"))
    args = ap.parse_args(argv)
    cfg = load_config(args.profile, args.material)
    root = Path(args.build_dir) / args.profile / cfg.material_name
    ds = dataset.load(root / "synth")
    if ds.grid_kind != "concentric" or ds.manifest.get("renderer", {}).get("name") == "import":
        raise SystemExit(f"{root / 'synth'}: bench.mirror renders with the dataset's renderer; "
                         "a measured dataset has none")
    res_path = root / "bench" / "results.json"
    results = read_json(res_path) if res_path.is_file() else None
    k = pick_pair(ds, results) if args.pair is None else int(args.pair)
    if not 0 <= k < len(ds.heldout_wo):
        raise SystemExit(f"--pair {k}: the dataset has {len(ds.heldout_wo)} test pairs")
    wo = np.asarray(ds.heldout_wo[k], np.float64)
    wi = np.asarray(ds.heldout_wi[k], np.float64)
    th, td = float(half_angle_deg(wo, wi)), float(diff_angle_deg(wo, wi))
    offsets = [o for o in OFFSETS_DEG if o < max(th, 4.0) * 1.6] + [max(th, 4.0) * 1.6]
    lights = sweep_lights(wo, wi, offsets)
    keep = lights[:, 2] > 1e-3
    offsets, lights = [o for o, ok in zip(offsets, keep) if ok], lights[keep]

    # The grid's mirror pair nearest the test pair: its view is the grid view nearest wo (in the
    # square), its light that view's mirror (the grid is point-symmetric: it is a grid light).
    n, lift = ds.n_dirs, ds.lift
    so = directions.hemisphere_to_square(wo[None], lift)[0]
    gsq = directions.grid_squares(n, placement=ds.grid_placement)
    step = directions.grid_axis(n, ds.grid_placement)[1]
    v = int(np.argmin(np.sum((gsq - so) ** 2, -1)))
    l_sq = 1.0 - gsq[v]
    l_idx = int(np.argmin(np.sum((gsq - l_sq) ** 2, -1)))
    g_wo = directions.square_to_hemisphere(gsq[v][None], lift)[0]
    g_wi = directions.square_to_hemisphere(gsq[l_idx][None], lift)[0]
    rng = np.random.default_rng(CELL_SEED)
    cell = np.clip(gsq[l_idx] + (rng.random((CELL_SAMPLES, 2)) - 0.5) * step, 0.0, 1.0)
    cell_wi = directions.square_to_hemisphere(cell, lift)

    sc = cfg.synth
    maps = generate(cfg.material, sc.resolution, sc.height_scale)
    identity = renderers.setup(cfg)
    all_wo = np.concatenate([np.repeat(wo[None], len(lights) + 1, 0),
                             np.repeat(g_wo[None], CELL_SAMPLES + 1, 0)])
    all_wi = np.concatenate([lights, wi[None], g_wi[None], cell_wi])
    with contextlib.closing(renderers.make(cfg, maps, tan_max(all_wo, all_wi), identity)) as rend:
        images = rend.render_pairs(all_wo, all_wi)
    sweep = images[:len(lights)]
    again = images[len(lights)]
    centre = images[len(lights) + 1]
    cell_mean = images[len(lights) + 2:].mean(0)
    ref = np.asarray(ds.heldout_images[k], np.float32)
    means = [float(x.mean()) for x in sweep]
    width = lobe_half_width(offsets, means)
    spacing = grid_spacing_near(ds, td)
    grid_image = np.asarray(ds.grid_images[v * n * n + l_idx], np.float32)
    doc = {
        "material": cfg.material_name, "profile": args.profile, "pair": k,
        "wo": wo.tolist(), "wi": wi.tolist(), "theta_h_deg": th, "theta_d_deg": td,
        "reference_mean": float(ref.mean()),
        "rerender_psnr_db": float(psnr(display(ref), display(again))),
        "sweep": [{"offset_deg": float(o), "mean": m_, "max": float(x.max()),
                   "psnr_vs_test_reference_db": float(psnr(display(ref), display(x)))}
                  for o, m_, x in zip(offsets, means, sweep)],
        "lobe_half_width_deg": width,
        "grid": {**spacing, "mirror_pair": {"view": v, "light": l_idx,
                                            "theta_h_deg": float(half_angle_deg(g_wo, g_wi)),
                                            "theta_d_deg": float(diff_angle_deg(g_wo, g_wi)),
                                            "dataset_mean": float(grid_image.mean()),
                                            "centre_mean": float(centre.mean()),
                                            "cell_average_mean": float(cell_mean.mean()),
                                            "cell_samples": CELL_SAMPLES},
                 "centre_over_cell_average": float(centre.mean() / max(cell_mean.mean(), 1e-12))},
        "renderer": identity, "machine": machine(), "versions": versions(), **commit(),
    }
    out = root / "bench"
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "mirror.json", jsonable(doc))
    write_text_atomic(out / "mirror.md", markdown(doc))
    from bench import plots
    plots.write_png(out / "mirror.png", strip_png(ref, sweep, offsets, k))
    log.info(f"{cfg.material_name}: test pair {k} (θ_h {th:.2f}°, θ_d {td:.1f}°): lobe half width "
             f"{width:.2f}°; nearest grid pairs {spacing['smallest_nonzero_theta_h_deg_near_theta_d']:.2f}° "
             f"off the mirror; grid mirror pair's centre sample / cell average "
             f"{doc['grid']['centre_over_cell_average']:.1f}; wrote {out / 'mirror.md'}")
    return 0


def markdown(doc: dict) -> str:
    g = doc["grid"]
    mp = g["mirror_pair"]
    rows = ["| half-vector offset from the normal (°) | mean | max | PSNR against the test reference (dB) |",
            "|---|---|---|---|"]
    rows += [f"| {s['offset_deg']:.2f} | {s['mean']:.4g} | {s['max']:.4g} | "
             f"{s['psnr_vs_test_reference_db']:.2f} |" for s in doc["sweep"]]
    return "\n".join([
        f"# Near-mirror diagnosis: {doc['material']}, test pair {doc['pair']} ({doc['profile']} profile)", "",
        f"- The test pair: θ_h {doc['theta_h_deg']:.2f}°, θ_d {doc['theta_d_deg']:.1f}°, reference "
        f"mean {doc['reference_mean']:.4g} (re-rendered here: {doc['rerender_psnr_db']:.1f} dB "
        "against the dataset's image).",
        f"- The lobe's half width (mean above the last offset's, at half of the mirror's): "
        f"{doc['lobe_half_width_deg']:.2f}° of half-vector.",
        f"- The grid: {g['exact_mirror_pairs']} exact mirror pairs ({g['exact_mirror_pairs_near_theta_d']} "
        f"within {DIFF_DEG:.0f}° of this θ_d); the nearest non-mirror grid pair at this θ_d is "
        f"{g['smallest_nonzero_theta_h_deg_near_theta_d']:.2f}° off the normal; "
        f"{g['pairs_with_theta_h_0.5_to_4_deg']} grid pairs have θ_h between 0.5° and 4°.",
        f"- The grid's mirror pair nearest it (view {mp['view']}, light {mp['light']}, θ_d "
        f"{mp['theta_d_deg']:.1f}°): mean {mp['centre_mean']:.4g} at the cell's centre (dataset "
        f"{mp['dataset_mean']:.4g}) against {mp['cell_average_mean']:.4g} averaged over its light's "
        f"cell ({mp['cell_samples']} lights): the centre sample is {g['centre_over_cell_average']:.1f}× "
        "the cell's average.", "",
        "## The sweep (view fixed, half-vector moved from the normal towards the test pair's)", "",
        *rows, "", "![sweep](mirror.png)", ""])


def strip_png(ref: np.ndarray, sweep: np.ndarray, offsets, k: int) -> bytes:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench.plots import png_bytes
    from pipeline.metrics import display

    n = len(sweep) + 1
    fig, axes = plt.subplots(1, n, figsize=(1.6 * n, 2.0))
    for ax, img, title in zip(axes, [ref, *sweep], [f"test pair {k}", *(f"{o:.2f}°" for o in offsets)]):
        ax.imshow(np.clip(display(img), 0, 1), interpolation="nearest")
        ax.set_title(title, fontsize=8)
        ax.axis("off")
    fig.suptitle("reference, then the half-vector's offset from the normal (display scale)", fontsize=9)
    fig.tight_layout()
    data = png_bytes(fig)
    plt.close(fig)
    return data


if __name__ == "__main__":
    from pipeline.stage import cli_main

    sys.exit(cli_main("bench.mirror", main))
