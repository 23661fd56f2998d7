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
  acf_rmse              RMS difference between the exemplar's autocovariance (channel 0, lags
                        within a quarter period, normalized by the variance) and the patch's
  repetition            the patch's normalized autocovariance at a lag of one exemplar period,
                        mean over u and v (tiling: 1; no repetition: near 0), on U channel 0
                        and on the image's luminance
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

log = get_logger("bench.synthesize")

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


def statistics(plane_u: np.ndarray, feats_u: np.ndarray, rgb: np.ndarray, size: int, periods: int) -> dict:
    """Quality of one variant: feats_u [size², 8] U features, rgb [size, size, 3] (module doc)."""
    c, rows, cols = plane_u.shape
    w1 = [w1_share(plane_u[k].reshape(-1), feats_u[:, k]) for k in range(c)]
    spp = size / periods                          # patch samples per exemplar period
    f0 = feats_u[:, 0].reshape(size, size)
    a_out = _norm_acf(f0)
    a_ex = _norm_acf(plane_u[0])
    q = max(1, min(rows, cols) // 4)
    errs = []
    for dy in range(-q, q + 1):
        for dx in range(-q, q + 1):
            oy, ox = int(round(dy * spp / rows)) % size, int(round(dx * spp / cols)) % size
            errs.append(a_out[oy, ox] - a_ex[dy % rows, dx % cols])
    lag = int(round(spp))
    lum = rgb @ np.array([0.2126, 0.7152, 0.0722])
    a_lum = _norm_acf(lum)
    rep = lambda a: float(0.5 * (a[0, lag % size] + a[lag % size, 0])) if periods > 1 else float("nan")
    return {"w1_max": max(w1), "w1_mean": float(np.mean(w1)), "w1_per_channel": w1,
            "acf_rmse": float(np.sqrt(np.mean(np.square(errs)))), "repetition_u": rep(a_out),
            "repetition_image": rep(a_lum)}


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


class SynthesizeStage(Stage):
    """A large patch tiled and synthesized three ways; images, statistics and timings."""

    name = "synthesize"
    sections = ("synthesis", "synthesize", "bench")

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
        write_bytes_atomic(ctx.out / "panel.png", panel_png(shown, labels))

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
            "statistics": stats, "timing": {"what": "compiled emulator from network inputs (uv, h2, d2), "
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
    for name, s in result["statistics"].items():
        rows.append({"variant": name, "w1_max_share": s["w1_max"], "w1_mean_share": s["w1_mean"],
                     "acf_rmse": s["acf_rmse"], "repetition_u": s["repetition_u"],
                     "repetition_image": s["repetition_image"]})
    return pd.DataFrame(rows)


def timing_table(result: dict):
    import pandas as pd

    t = result["timing"]
    rows = [{"path": name, "M_samples_per_s": t[name]["samples_per_s"] / 1e6, "median_ms": t[name]["median_s"] * 1e3,
             "min_ms": t[name]["min_s"] * 1e3, "max_ms": t[name]["max_s"] * 1e3, "isa": t[name]["isa"]}
            for name in ("tiled", "identity")]
    return pd.DataFrame(rows)


def markdown(result: dict) -> str:
    s, t = result["settings"], result["timing"]
    k = result["kernel"]
    lines = [f"# Synthesis of U: {result['material']} ({result['profile']} profile)", "",
             f"- Patch: {s['size']}² samples over {s['periods']}×{s['periods']} exemplar periods, "
             f"view {s['wo']}, light {s['wi']}; {s['tile_scale']} tiles per period, seed {s['seed']}.",
             "- Curves (control points): " + "; ".join(f"{n} {c}" for n, c in s["curves"].items()) + ".",
             "- w1_*: Wasserstein-1 distance of U's feature values, patch against exemplar, as a share of "
             "each channel's range; acf_rmse: autocovariance error of U channel 0 within a quarter period; "
             "repetition: normalized autocovariance at one exemplar period (tiling gives 1).", "",
             "![tiled | identity | steep | curve](panel.png)", "", "## Quality", "",
             tables.to_markdown(stats_table(result)), "## Cost", "",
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
