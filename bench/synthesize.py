"""The synthesize stage (`python -m bench.synthesize`, make synthesize): one large patch of the
exported material rendered at one (view, light) pair four ways, U tiled and U synthesized with the
identity curve, a steep curve and the configured curve (docs/synthesis.md), with the quality
statistics of each against the exemplar and the cost of synthesis.

Outputs in build/<profile>/<material>/synthesize/:
  <variant>.exr, <variant>.png   the patch (linear half RGB; display sRGB), variant in VARIANTS
  panel.png                      the four side by side
  synthesis.json, synthesis.md   settings, statistics, timings, machine and versions

Statistics, on U's 8 features over the patch (what synthesis changes) and on the image:
  w1_max, w1_mean       per-channel Wasserstein-1 distance between the exemplar's texel values
                        and the patch's, as a share of the channel's range (histogram kept: small)
  acf_rmse_per_channel  per channel, RMS difference between the exemplar's autocovariance (lags
                        within a quarter period, normalized by the variance) and the patch's;
                        acf_rmse_all their RMS over the channels, acf_rmse channel 0's
  repetition_score_*    the peak, over the non-zero lags that are whole exemplar periods, of the
                        patch's normalized autocorrelation (its normalized cross-correlation
                        with itself shifted by that lag), averaged over U's channels (_u) or on
                        the image's luminance (_image): tiling 1, no repetition near 0
  repetition_u, _image  the same at a lag of one period only, mean over u and v, channel 0
The rendered result (`procedural`, procedural materials only): the material generated over the
whole surface (synth.materials.generate(periods=…), never repeating at the period) and rendered
at (wo, wi) by synth's renderer, against each variant's patch at the same samples: the luminance
histogram's W1 distance (share of the reference's range) and the RMS difference of the luminance
autocovariances within a quarter period.
Timing: the compiled emulator from network inputs (uv, h2, d2), tiled and synthesized, on the
same patch samples: median, fastest and slowest of bench.repeats, and their ratio; the CUDA
kernel's frame times with and without synthesis where a GPU is present.
"""
from __future__ import annotations

import io
import sys
from pathlib import Path

import numpy as np

from bench import tables
from bench.results import commit, jsonable, machine, versions
from bench.timing import time_per_million
from infer_cuda import emulator as emu
from pipeline import synthesis as syn
from pipeline.console import get_logger
from pipeline.formats import export as ef
from pipeline.io import write_bytes_atomic, write_exr, write_json_atomic, write_text_atomic
from pipeline.metrics import display
from pipeline.reference import network_inputs
from pipeline.stage import Stage, StageContext, StageError, stage_files, stage_main

log = get_logger("synthesize")

VARIANTS = ("tiled", "identity", "steep", "curve")
PAPER = {"no_synthesis_ms": 0.183, "synthesis_ms": 0.263, "frame": "1920x1080", "gpu": "RTX 4090",
         "ratio": round(0.263 / 0.183, 3)}
RESULT = "synthesis.json"


def patch_uv(size: int, periods: int) -> np.ndarray:
    """[size², 2] float32 uv of a size×size patch covering periods×periods exemplar periods;
    row y·size + x holds ((x+0.5)·periods/size, (y+0.5)·periods/size)."""
    c = ((np.arange(size, dtype=np.float64) + 0.5) * periods / size).astype(np.float32)
    uu, vv = np.meshgrid(c, c, indexing="xy")
    return np.stack([uu.reshape(-1), vv.reshape(-1)], axis=1)


def _norm_acf(img: np.ndarray) -> np.ndarray:
    """Circular autocovariance of a 2-D image divided by its variance (lag 0 is 1)."""
    x = np.asarray(img, np.float64)
    x = x - x.mean()
    f = np.fft.rfft2(x)
    a = np.fft.irfft2(f * np.conj(f), s=x.shape)
    return a / a[0, 0] if a[0, 0] > 0 else np.zeros_like(a)


def w1_share(exemplar: np.ndarray, values: np.ndarray, n_q: int = 4096) -> float:
    """Wasserstein-1 distance of two 1-D samples (by quantiles) over the exemplar's range."""
    qs = (np.arange(n_q) + 0.5) / n_q
    span = float(np.ptp(exemplar))
    w1 = float(np.mean(np.abs(np.quantile(exemplar, qs) - np.quantile(values, qs))))
    return w1 / span if span > 0 else 0.0


def acf_errors(a_out: np.ndarray, a_ex: np.ndarray, spp: float, rows: int, cols: int) -> np.ndarray:
    """Differences between a patch's normalized ACF and the exemplar's at the exemplar's texel
    lags within a quarter period (the patch's lag is the same distance in periods, rounded to
    its samples)."""
    size = a_out.shape[0]
    q = max(1, min(rows, cols) // 4)
    d = np.arange(-q, q + 1)
    dy, dx = np.meshgrid(d, d, indexing="ij")
    oy = np.rint(dy * spp / rows).astype(int) % size
    ox = np.rint(dx * spp / cols).astype(int) % size
    return (a_out[oy, ox] - a_ex[dy % rows, dx % cols]).ravel()


def repetition_score(acfs: list, periods: int) -> float:
    """The peak over the non-zero lags that are whole exemplar periods, (m, n)·period with
    0 <= m, n < periods, of the normalized autocorrelation (the patch's normalized cross-
    correlation with itself shifted by that lag), averaged over the given channels' ACFs: 1 for
    a tiled patch, near 0 for one that does not repeat."""
    if periods < 2:
        return float("nan")
    a = np.mean(np.stack(acfs), axis=0)
    size = a.shape[0]
    lags = np.rint(np.arange(periods) * size / periods).astype(int) % size
    vals = a[np.ix_(lags, lags)].copy()
    vals[0, 0] = -np.inf
    return float(vals.max())


def luminance(rgb: np.ndarray) -> np.ndarray:
    return np.asarray(rgb, np.float64) @ np.array([0.2126, 0.7152, 0.0722])


def statistics(plane_u: np.ndarray, feats_u: np.ndarray, rgb: np.ndarray, size: int, periods: int) -> dict:
    """Quality of one variant: feats_u [size², 8] U features, rgb [size, size, 3] (module doc)."""
    c, rows, cols = plane_u.shape
    w1 = [w1_share(plane_u[k].reshape(-1), feats_u[:, k]) for k in range(c)]
    spp = size / periods                          # patch samples per exemplar period
    a_out = [_norm_acf(feats_u[:, k].reshape(size, size)) for k in range(c)]
    a_ex = [_norm_acf(plane_u[k]) for k in range(c)]
    per_channel = [float(np.sqrt(np.mean(np.square(acf_errors(a_out[k], a_ex[k], spp, rows, cols)))))
                   for k in range(c)]
    lag = int(round(spp))
    a_lum = _norm_acf(luminance(rgb))
    rep = lambda a: float(0.5 * (a[0, lag % size] + a[lag % size, 0])) if periods > 1 else float("nan")
    return {"w1_max": max(w1), "w1_mean": float(np.mean(w1)), "w1_per_channel": w1,
            "acf_rmse": per_channel[0], "acf_rmse_per_channel": per_channel,
            "acf_rmse_all": float(np.sqrt(np.mean(np.square(per_channel)))),
            "repetition_u": rep(a_out[0]), "repetition_image": rep(a_lum),
            "repetition_score_u": repetition_score(a_out, periods),
            "repetition_score_image": repetition_score([a_lum], periods)}


def against_procedural(rgb: np.ndarray, ref: np.ndarray, periods: int, r: int) -> dict:
    """A patch of `periods` periods at r samples per period (rgb [P·r, P·r, 3]) against the
    Mitsuba render of the procedural material generated over the whole surface (ref, the same
    grid): the Wasserstein-1 distance of their luminance histograms as a share of the
    reference's range, and the RMS difference of their normalized luminance autocovariances at
    lags within a quarter period."""
    lo, lr = luminance(rgb), luminance(ref)
    a, b = _norm_acf(lo), _norm_acf(lr)
    q = max(1, r // 4)
    d = np.arange(-q, q + 1) % lo.shape[0]
    diff = a[np.ix_(d, d)] - b[np.ix_(d, d)]
    return {"w1_share": w1_share(lr.reshape(-1), lo.reshape(-1)),
            "acf_rmse": float(np.sqrt(np.mean(np.square(diff))))}


def _png(rgb_display: np.ndarray) -> bytes:
    from PIL import Image

    img = np.clip(np.rint(rgb_display * 255.0), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img[::-1]).save(buf, format="PNG")   # row 0 is v smallest: show it at the bottom
    return buf.getvalue()


def panel_png(images: dict, labels: dict, max_side: int = 512) -> bytes:
    """The variants side by side with their labels (display values, downsampled for the page)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from bench.plots import png_bytes

    fig, axes = plt.subplots(1, len(images), figsize=(4.0 * len(images), 4.6))
    for ax, (name, img) in zip(np.atleast_1d(axes), images.items()):
        step = max(1, img.shape[0] // max_side)
        ax.imshow(img[::step, ::step], origin="lower", interpolation="nearest")
        ax.set_title(labels[name], fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    return png_bytes(fig)


def variant_tables(model: ef.ExportedModel, cfg) -> dict:
    """Synthesis tables of each synthesized variant (None for tiled). identity and steep reuse
    the export's Gaussianized U with offsets drawn for their curve; curve uses synthesis.curve."""
    base = model.synthesis
    s = cfg.synthesis
    out = {"tiled": None}
    for name, pts in (("identity", syn.IDENTITY), ("steep", syn.STEEP), ("curve", s.curve)):
        if (base.curve == tuple(pts) and base.seed == s.seed and float(base.tile_scale) == np.float32(s.tile_scale)
                and len(base.offsets) == s.n_offsets):
            out[name] = base
        else:
            out[name] = base.with_curve(model.plane_u, pts, seed=s.seed, tile_scale=s.tile_scale)
    return out


def kernel_timing(export_dir: Path, repeats: int) -> dict:
    """Frame times of the CUDA kernel with and without synthesis (GPU machines only)."""
    from infer_cuda import kernel

    if not kernel.gpu_available():
        return {"available": False, "reason": "no NVIDIA GPU visible (nvidia-smi -L)"}
    packed = kernel.pack_inputs(np.zeros((16, 2)), np.full((16, 2), 0.5), np.full((16, 2), 0.5))
    _, info = kernel.run_kernel(export_dir, packed, repeats=repeats, warmup=3, frames="1920x1080,3840x2160")
    frames = info.get("frames") or []
    for f in frames:
        if f.get("fp32_ms") and f.get("synth_fp32_ms"):
            f["synth_ratio_fp32"] = f["synth_fp32_ms"] / f["fp32_ms"]
    return {"available": True, "device": info.get("device"), "frames": frames}


def procedural_reference(cfg, periods: int, wo: np.ndarray, wi: np.ndarray):
    """(rgb [P·R, P·R, 3] float32, info) of the procedural material generated over the whole
    surface of `periods` exemplar periods (synth.materials.generate(periods=…): it never repeats
    at the period), rendered at (wo, wi) by synth's renderer (cfg.synth.renderer) exactly as the
    dataset's images are, at synth.resolution texels per period; (None, reason) for a material
    that is not procedural."""
    import time

    from synth import renderers
    from synth.materials import PER_TILE_COUNTS, generate

    if cfg.material.generator not in PER_TILE_COUNTS:
        return None, {"available": False,
                      "reason": f"generator {cfg.material.generator!r} is not procedural"}
    t0 = time.perf_counter()
    maps = generate(cfg.material, cfg.synth.resolution, cfg.synth.height_scale, periods=periods)
    identity = renderers.setup(cfg)
    tan = lambda w: float(np.hypot(w[0], w[1]) / max(w[2], 1e-6))    # noqa: E731
    r = renderers.make(cfg, maps, max(tan(wo), tan(wi)), identity)
    try:
        rgb = r.render_pairs(np.asarray(wo, np.float64)[None], np.asarray(wi, np.float64)[None])[0]
    finally:
        r.close()
    return rgb, {"available": True, "renderer": cfg.synth.renderer, "identity": identity,
                 "texels": int(maps.resolution), "periods": periods,
                 "samples_per_texel": int(cfg.synth.samples_per_axis) ** 2,
                 "seconds": time.perf_counter() - t0}


# The choice of curve and tile scale (`selection`): made on validation seeds of the offset draw
# (the reported variants use synthesis.seed), never on the reported figures.
CHOICE_SCALES = (1.0, 2.0, 4.0)
CHOICE_SEEDS = (1, 2)              # added to synthesis.seed
REPETITION_MARGIN = 0.1            # a candidate may repeat this much more than the reference


def candidate_figures(plane_u, a_ex, feats_u, rgb, ref, size: int, periods: int, r: int) -> dict:
    """The figures a candidate is chosen on: U's features [size², C] against the exemplar
    (plane_u, its channels' ACFs a_ex): W1, autocovariance error over all channels, repetition
    score; with the rendered patch rgb [size, size, 3] and the procedural reference, the render
    against it and the render's repetition score."""
    c, rows, cols = plane_u.shape
    a_out = [_norm_acf(feats_u[:, k].reshape(size, size)) for k in range(c)]
    acf = [np.sqrt(np.mean(np.square(acf_errors(a_out[k], a_ex[k], r, rows, cols)))) for k in range(c)]
    out = {"acf_rmse_all": float(np.sqrt(np.mean(np.square(acf)))),
           "repetition_score_u": repetition_score(a_out, periods),
           "w1_max": max(w1_share(plane_u[k].reshape(-1), feats_u[:, k]) for k in range(c))}
    if ref is not None:
        vs = against_procedural(rgb, ref, periods, r)
        out.update(render_acf_rmse_vs_procedural=vs["acf_rmse"], render_w1_vs_procedural=vs["w1_share"],
                   repetition_score_image=repetition_score([_norm_acf(luminance(rgb))], periods))
    return out


def selection(model, cfg, h2, d2, ref=None) -> dict:
    """Tiling and every synthesized candidate (curve identity, steep or synthesis.curve) ×
    (tile scale in CHOICE_SCALES), each synthesized one on the validation seeds, averaged:
    U's features over a patch of synthesize.periods periods at synthesis.resolution samples per
    period, and, with `ref` (the procedural render of the whole surface), the rendered patch's
    luminance against it. The choice, with a reference: among the candidates whose image
    repetition score exceeds the reference's own by less than REPETITION_MARGIN (a surface that
    does not repeat must not be made to), the lowest luminance autocovariance error against it;
    without one: among those with repetition_score_u < REPETITION_MARGIN, the lowest
    autocovariance error of U against the exemplar's."""
    sc, base = cfg.synthesize, model.synthesis
    r = cfg.synth.resolution if ref is not None else max(16, sc.size // (2 * sc.periods))
    size = sc.periods * r
    uv = patch_uv(size, sc.periods)
    h2v = np.ascontiguousarray(np.broadcast_to(h2[:1], uv.shape))
    d2v = np.ascontiguousarray(np.broadcast_to(d2[:1], uv.shape))
    a_ex = [_norm_acf(ch) for ch in model.plane_u]
    ref_rep = repetition_score([_norm_acf(luminance(ref))], sc.periods) if ref is not None else None

    def measure(tabs) -> dict:
        em = emu.Emulator(model, "compiled", synthesis=tabs)
        feats = em.features(uv, h2v, d2v)[:, 8:16]
        rgb = em.infer(uv, h2v, d2v, cfg.infer.dequant).reshape(size, size, 3) if ref is not None else None
        return candidate_figures(model.plane_u, a_ex, feats, rgb, ref, size, sc.periods, r)

    rows = [{"curve": "tiled", "tile_scale": None, **measure(None)}]
    curves = {"identity": syn.IDENTITY, "steep": syn.STEEP, "curve": cfg.synthesis.curve}
    for cname, pts in curves.items():
        for scale in CHOICE_SCALES:
            per_seed = [measure(base.with_curve(model.plane_u, pts, seed=cfg.synthesis.seed + ds,
                                                tile_scale=scale)) for ds in CHOICE_SEEDS]
            rows.append({"curve": cname, "tile_scale": scale,
                         **{k: float(np.mean([q[k] for q in per_seed])) for k in per_seed[0]}})
    if ref is not None:
        ok = [q for q in rows if q["repetition_score_image"] < ref_rep + REPETITION_MARGIN] or rows
        best = min(ok, key=lambda q: (q["render_acf_rmse_vs_procedural"], q["w1_max"]))
        rule = (f"repetition_score_image < the reference's ({ref_rep:.3f}) + {REPETITION_MARGIN}, "
                f"then the lowest render_acf_rmse_vs_procedural")
    else:
        ok = [q for q in rows if q["repetition_score_u"] < REPETITION_MARGIN] or rows
        best = min(ok, key=lambda q: (q["acf_rmse_all"], q["w1_max"]))
        rule = f"repetition_score_u < {REPETITION_MARGIN}, then the lowest acf_rmse_all"
    configured = {"curve": "curve", "tile_scale": float(cfg.synthesis.tile_scale)}
    return {"what": f"{size}² samples over {sc.periods}×{sc.periods} periods; synthesized "
                    f"candidates averaged over offsets drawn with seeds synthesis.seed + "
                    f"{list(CHOICE_SEEDS)} (validation; the variants above use synthesis.seed)",
            "rule": rule, "reference_repetition_score_image": ref_rep,
            "candidates": rows, "chosen": {"curve": best["curve"], "tile_scale": best["tile_scale"]},
            "configured": configured,
            "configured_is_chosen": best["curve"] == "curve" and best["tile_scale"] == configured["tile_scale"]}


class SynthesizeStage(Stage):
    """A large patch tiled and synthesized three ways; images, statistics and timings."""

    name = "synthesize"
    sections = ("material", "synth", "synthesis", "synthesize", "bench")

    def inputs(self, ctx: StageContext) -> list[Path]:
        return stage_files(ctx.dir("export")) or [ctx.dir("export") / ef.MODEL_JSON]

    def run(self, ctx: StageContext) -> None:
        cfg = ctx.cfg
        sc, bc = cfg.synthesize, cfg.bench
        try:
            model = ef.load(ctx.dir("export"))
        except ef.ExportError as e:
            raise StageError(str(e)) from None
        if model.synthesis is None:
            raise StageError(f"{ctx.dir('export') / ef.MODEL_JSON}: export format {model.format_version} holds "
                             f"no synthesis tables; export again with export.format_version=2 (the default)")
        try:
            tabs = variant_tables(model, cfg)
        except syn.SynthesisError as e:
            raise StageError(str(e)) from None
        uv = patch_uv(sc.size, sc.periods)
        wo = np.asarray(sc.wo, np.float32)[None] / np.linalg.norm(sc.wo)
        wi = np.asarray(sc.wi, np.float32)[None] / np.linalg.norm(sc.wi)
        h2, d2 = network_inputs(wo.astype(np.float32), wi.astype(np.float32), model.lift)
        h2 = np.ascontiguousarray(np.broadcast_to(h2, uv.shape))
        d2 = np.ascontiguousarray(np.broadcast_to(d2, uv.shape))
        labels = {"tiled": "tiled (no synthesis)", "identity": "synthesized, identity curve",
                  "steep": "synthesized, steep curve", "curve": "synthesized, synthesis.curve"}
        stats, shown = {}, {}
        for name in VARIANTS:
            em = emu.Emulator(model, "compiled", synthesis=tabs[name])
            rgb = em.infer(uv, h2, d2, cfg.infer.dequant).reshape(sc.size, sc.size, 3)
            feats = em.features(uv, h2, d2)[:, 8:16]
            stats[name] = statistics(model.plane_u, feats, rgb.astype(np.float64), sc.size, sc.periods)
            disp = display(rgb)
            shown[name] = disp
            write_exr(ctx.out / f"{name}.exr", rgb)
            write_bytes_atomic(ctx.out / f"{name}.png", _png(disp))
            log.info(f"synthesize: {name}: W1 max {stats[name]['w1_max']:.4f} of range, repetition "
                     f"{stats[name]['repetition_u']:.3f}")
        # The rendered result against the procedural material generated over the whole surface.
        res_r = cfg.synth.resolution
        ref, proc = procedural_reference(cfg, sc.periods, wo[0].astype(np.float64), wi[0].astype(np.float64))
        if ref is not None:
            uv_r = patch_uv(sc.periods * res_r, sc.periods)
            h2r = np.ascontiguousarray(np.broadcast_to(h2[:1], uv_r.shape))
            d2r = np.ascontiguousarray(np.broadcast_to(d2[:1], uv_r.shape))
            n_side = sc.periods * res_r
            proc["variants"] = {}
            for name in VARIANTS:
                em = emu.Emulator(model, "compiled", synthesis=tabs[name])
                rgb_r = em.infer(uv_r, h2r, d2r, cfg.infer.dequant).reshape(n_side, n_side, 3)
                proc["variants"][name] = against_procedural(rgb_r, ref, sc.periods, res_r)
            lum = _norm_acf(luminance(ref))
            proc["repetition_score_image"] = repetition_score([lum], sc.periods)
            write_exr(ctx.out / "procedural.exr", ref)
            write_bytes_atomic(ctx.out / "procedural.png", _png(display(ref)))
            shown["procedural"] = display(ref)
            labels["procedural"] = "procedural, generated over the surface (Mitsuba)"
            for name, v in proc["variants"].items():
                log.info(f"synthesize: {name} against the procedural surface: luminance W1 "
                         f"{v['w1_share']:.4f} of range, ACF RMSE {v['acf_rmse']:.4f}")
        write_bytes_atomic(ctx.out / "panel.png", panel_png(shown, labels))
        choice = selection(model, cfg, h2, d2, ref)
        log.info(f"synthesize: on validation seeds the figures choose curve {choice['chosen']['curve']}, "
                 f"tile scale {choice['chosen']['tile_scale']}")

        n = min(int(bc.samples), uv.shape[0])
        timing = {}
        for name in ("tiled", "identity"):
            em = emu.Emulator(model, "compiled", synthesis=tabs[name])
            args = (uv[:n], h2[:n], d2[:n])
            t = time_per_million(lambda: em.infer(*args), n, bc.warmup, bc.repeats)
            timing[name] = {"samples_per_s": n / t["median_s"], "median_s": t["median_s"],
                            "min_s": min(t["repeat_s"]), "max_s": max(t["repeat_s"]), "repeat_s": t["repeat_s"],
                            "isa": em.isa_used, "threads": em.threads}
        timing["ratio_median"] = timing["identity"]["median_s"] / timing["tiled"]["median_s"]
        timing["ratio_range"] = [timing["identity"]["min_s"] / timing["tiled"]["max_s"],
                                 timing["identity"]["max_s"] / timing["tiled"]["min_s"]]
        result = {
            "material": cfg.material_name, "profile": cfg.profile,
            "settings": {"wo": list(sc.wo), "wi": list(sc.wi), "size": sc.size, "periods": sc.periods,
                         "tile_scale": float(cfg.synthesis.tile_scale), "seed": cfg.synthesis.seed,
                         "curves": {k: [list(p) for p in v.curve] for k, v in tabs.items() if v is not None},
                         "dequant": cfg.infer.dequant},
            "statistics": stats, "procedural": proc, "choice": choice, "timing": {"what": "compiled emulator from network inputs (uv, h2, d2), "
                                                    "wall time", "samples": n, **timing},
            "kernel": kernel_timing(ctx.dir("export"), bc.repeats), "paper": PAPER,
            "machine": machine(), "versions": versions(), "commit": commit(),
        }
        write_json_atomic(ctx.out / RESULT, jsonable(result))
        write_text_atomic(ctx.out / "synthesis.md", markdown(result))
        log.info(f"synthesize: synthesis costs {timing['ratio_median']:.2f}x tiling in the compiled emulator "
                 f"({timing['tiled']['samples_per_s'] / 1e6:.2f} -> {timing['identity']['samples_per_s'] / 1e6:.2f} "
                 f"M samples/s); {ctx.out / 'panel.png'}")


def stats_table(result: dict):
    import pandas as pd

    rows = []
    proc = (result.get("procedural") or {}).get("variants") or {}
    for name, s in result["statistics"].items():
        row = {"variant": name, "w1_max_share": s["w1_max"], "acf_rmse_all": s["acf_rmse_all"],
               "acf_rmse_ch0": s["acf_rmse"], "repetition_score_u": s["repetition_score_u"],
               "repetition_score_image": s["repetition_score_image"]}
        if name in proc:
            row["render_w1_vs_procedural"] = proc[name]["w1_share"]
            row["render_acf_rmse_vs_procedural"] = proc[name]["acf_rmse"]
        rows.append(row)
    return pd.DataFrame(rows)


def timing_table(result: dict):
    import pandas as pd

    t = result["timing"]
    rows = [{"path": name, "M_samples_per_s": t[name]["samples_per_s"] / 1e6, "median_ms": t[name]["median_s"] * 1e3,
             "min_ms": t[name]["min_s"] * 1e3, "max_ms": t[name]["max_s"] * 1e3, "isa": t[name]["isa"]}
            for name in ("tiled", "identity")]
    return pd.DataFrame(rows)


def procedural_lines(result: dict) -> list:
    p = result.get("procedural") or {}
    if not p.get("available"):
        return [f"No procedural reference: {p.get('reason', 'not computed')}.", ""]
    return [f"Procedural reference: {p['renderer']}, {p['texels']}² texels over {p['periods']}×"
            f"{p['periods']} periods, {p['samples_per_texel']} samples per texel; its own "
            f"repetition score {p['repetition_score_image']:.3f} ({p['seconds']:.1f} s).", ""]


def choice_lines(result: dict) -> list:
    import pandas as pd

    c = result.get("choice")
    if not c:
        return []
    return ["## Choosing the curve and the tile scale (validation seeds)", "",
            f"{c['what']}; rule: {c['rule']}. Chosen: curve {c['chosen']['curve']}, tile scale "
            f"{c['chosen']['tile_scale']} (configured: synthesis.curve, {c['configured']['tile_scale']}).",
            "", tables.to_markdown(pd.DataFrame(c["candidates"])), ""]


def markdown(result: dict) -> str:
    s, t = result["settings"], result["timing"]
    k = result["kernel"]
    lines = [f"# Synthesis of U: {result['material']} ({result['profile']} profile)", "",
             f"- Patch: {s['size']}² samples over {s['periods']}×{s['periods']} exemplar periods, "
             f"view {s['wo']}, light {s['wi']}; {s['tile_scale']} tiles per period, seed {s['seed']}.",
             "- Curves (control points): " + "; ".join(f"{n} {c}" for n, c in s["curves"].items()) + ".",
             "- w1_*: Wasserstein-1 distance of U's feature values, patch against exemplar, as a share of "
             "each channel's range; acf_rmse_all: autocovariance error against the exemplar's within a "
             "quarter period, RMS over U's channels (ch0: channel 0 alone); repetition_score: peak "
             "normalized autocorrelation at the non-zero whole-period lags, over U's channels and on "
             "the image (tiling gives 1); render_*_vs_procedural: the patch's luminance against a "
             "render of the procedural material generated over the whole surface (histogram W1 "
             "share, autocovariance RMSE).", "",
             "![tiled | identity | steep | curve | procedural](panel.png)", "", "## Quality", "",
             tables.to_markdown(stats_table(result)), *procedural_lines(result), *choice_lines(result),
             "## Cost", "",
             f"{t['what']}; {t['samples']} samples, median of the repeats with the fastest and slowest. "
             f"Synthesis costs {t['ratio_median']:.3f}× tiling (range {t['ratio_range'][0]:.3f}–"
             f"{t['ratio_range'][1]:.3f}); the paper reports {result['paper']['ratio']}× on an "
             f"{result['paper']['gpu']} at 1080p ({result['paper']['no_synthesis_ms']} -> "
             f"{result['paper']['synthesis_ms']} ms).", "", tables.to_markdown(timing_table(result))]
    if k.get("available"):
        lines += ["CUDA kernel (CUDA events, median):", ""]
        lines += [f"- {f['width']}×{f['height']}, {f.get('packing', 'fp32')} inputs: {f['fp32_ms']:.4f} ms tiled, "
                  f"{f.get('synth_fp32_ms', float('nan')):.4f} ms synthesized (fp32 dequant)" for f in k["frames"]]
    else:
        lines += [f"CUDA kernel: not timed ({k.get('reason')})."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    return stage_main(SynthesizeStage(), argv)


STAGE = SynthesizeStage()

if __name__ == "__main__":
    sys.exit(main())
