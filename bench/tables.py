"""Tables rendered from results.json with pandas: one row per backend, one per (backend, image),
written as CSV and Markdown."""
from __future__ import annotations

import math

import numpy as np
import pandas as pd

from bench.results import number
from pipeline.io import write_text_atomic

REFERENCE_BACKEND = "fake_quant"  # speed ratios are quoted against the training-time model
DEFAULT_RUN = "default"           # the run name of build/<profile>/<material> (not a named run)

# What each backend and baseline is, in plain words (the reports' legend).
LEGEND = {
    "fp32": "the trained int8 model's weights and planes with its quantizers bypassed (nothing "
            "rounded; each layer's input keeps its quantizer's clamp, which the network may rely "
            "on), in float torch: what rounding costs this model (not a separately trained fp32 "
            "network; make accuracy trains that one)",
    "fake_quant": "the Brevitas fake-quantized model, the one training optimizes: int8 simulated "
                  "in float torch",
    "emulator_fp32": "the integer contract (int8 weights and activations, int32 accumulators) "
                     "in compiled C++ with fp32 dequantization: what infer writes, the shipped "
                     "model",
    "emulator_half": "the same integer contract with half-precision dequantization",
    "cuda": "the dp4a CUDA kernel, byte-identical to the emulator (run only where a GPU is "
            "present)",
    "nearest": "no network: the rendered grid image whose view and light squares are nearest",
    "interpolated": "no network: the 16 surrounding grid images blended multilinearly in "
                    "concentric-square coordinates",
}


# Where the training pairs are a list (a measured BTF) the baselines search it instead.
LEGEND_PAIRS = {
    "nearest": "no network: the training image whose (view, light) square points are nearest "
               "(a search over the listed pairs; the dataset has no grid)",
    "interpolated": "no network: the 16 nearest training images blended with inverse squared "
                    "distance weights in (view, light) square coordinates (Shepard)",
}


def legend_table(names, grid_kind: str = "concentric") -> pd.DataFrame:
    legend = {**LEGEND, **(LEGEND_PAIRS if grid_kind == "pairs" else {})}
    return pd.DataFrame([{"name": n, "what it is": legend.get(n, "")} for n in names])


def _spread_ms(timing: dict) -> tuple[float, float]:
    """Fastest and slowest repeat in ms per million samples."""
    reps, n = timing.get("repeat_s") or [], timing.get("samples") or 0
    if not reps or not n:
        return math.nan, math.nan
    return min(reps) * 1e9 / n, max(reps) * 1e9 / n


def _speckles(entry: dict, what: str = "texels"):
    """speckle_texels (or speckle_pairs) of a backend's or baseline's metrics; NaN in results
    written before speckles were counted."""
    v = entry.get(f"speckle_{what}")
    return math.nan if v is None else int(v)


def backend_table(results: dict) -> pd.DataFrame:
    """backend, label, mean PSNR/SSIM/FLIP, ms per million samples end to end (from uv, wo, wi)
    and from the network inputs (uv, h2, d2), the latter's speed-up against the fake-quant
    model, and the skip reason of a backend that could not run."""
    rows = []
    ref_t = fp32_t = None
    for b in results["backends"]:
        if b["status"] == "ok" and b["name"] in (REFERENCE_BACKEND, "fp32"):
            t = number(b.get("timing_network", {}).get("s_per_million"))
            ref_t, fp32_t = (t, fp32_t) if b["name"] == REFERENCE_BACKEND else (ref_t, t)
    for b in results["backends"]:
        ok = b["status"] == "ok"
        t = number(b["timing"]["s_per_million"]) if ok else math.nan
        t_net = number(b.get("timing_network", {}).get("s_per_million")) if ok else math.nan
        lo, hi = _spread_ms(b.get("timing_network", {})) if ok else (math.nan, math.nan)
        rows.append({
            "backend": b["name"],
            "label": b["label"],
            "psnr_db": number(b["mean_psnr"]) if ok else math.nan,
            "ssim": number(b["mean_ssim"]) if ok else math.nan,
            "flip": number(b["mean_flip"]) if ok else math.nan,
            "speckle_texels": _speckles(b) if ok else math.nan,
            "ms_per_million": t * 1e3,
            "net_ms_per_million": t_net * 1e3,
            "net_ms_min": lo,
            "net_ms_max": hi,
            "net_speedup_vs_fake_quant": (ref_t / t_net) if (ok and ref_t) else math.nan,
            "net_speedup_vs_fp32": (fp32_t / t_net) if (ok and fp32_t) else math.nan,
            "status": "ok" if ok else f"skipped: {b['skip']}",
        })
    return pd.DataFrame(rows)


def baseline_table(results: dict) -> pd.DataFrame:
    """The shipped model beside the non-neural baselines on the same test pairs: quality,
    bytes stored, and (for the model) its PSNR on validation and on training pairs."""
    sp = results.get("splits", {})
    model = next((b for b in results["backends"] if b["name"] == sp.get("backend")), None)
    rows = []
    if model is not None:
        rows.append({"method": f"model ({model['name']})", "psnr_db": number(model["mean_psnr"]),
                     "ssim": number(model["mean_ssim"]), "flip": number(model["mean_flip"]),
                     "speckle_texels": _speckles(model), "speckle_pairs": _speckles(model, "pairs"),
                     "bytes": results.get("model_bytes"),
                     "validation_psnr_db": number(sp.get("validation")),
                     "grid_psnr_db": number(sp.get("grid"))})
    for b in results.get("baselines", []):
        rows.append({"method": b["name"], "psnr_db": number(b["mean_psnr"]),
                     "ssim": number(b["mean_ssim"]), "flip": number(b["mean_flip"]),
                     "speckle_texels": _speckles(b), "speckle_pairs": _speckles(b, "pairs"),
                     "bytes": b["bytes"], "validation_psnr_db": math.nan,
                     "grid_psnr_db": math.inf})
    return pd.DataFrame(rows)


RING_LABELS = {"within": "within the grid's outer ring", "beyond": "beyond it (extrapolated)",
               "all": "all test pairs"}


def ring_table(results: dict) -> pd.DataFrame:
    """The headline: display PSNR of the shipped model and of each baseline on the test pairs
    within the grid's outer ring, beyond it and all of them (mean, 10th percentile, worst pair
    and its index), from results.json's ring_split."""
    rows = []
    for part, row in results.get("ring_split", {}).items():
        for method, v in row.items():
            if method == "pairs":
                continue
            rows.append({"pairs_of": RING_LABELS.get(part, part), "pairs": row["pairs"],
                         "method": method, "mean_psnr_db": number(v["mean"]),
                         "p10_psnr_db": number(v["p10"]), "worst_psnr_db": number(v["worst"]),
                         "worst_pair": v["worst_pair"]})
    return pd.DataFrame(rows)


def per_image_table(results: dict) -> pd.DataFrame:
    """One row per backend and held-out pair with its directions and metrics."""
    rows = []
    wo, wi = results["heldout"]["wo"], results["heldout"]["wi"]
    for b in results["backends"]:
        if b["status"] != "ok":
            continue
        for k, (p, s, f) in enumerate(zip(b["psnr"], b["ssim"], b["flip"])):
            rows.append({"backend": b["name"], "pair": k,
                         "wo": " ".join(f"{c:.4f}" for c in wo[k]),
                         "wi": " ".join(f"{c:.4f}" for c in wi[k]),
                         "psnr_db": number(p), "ssim": number(s), "flip": number(f)})
    return pd.DataFrame(rows)


def summary_table(all_results: list[dict]) -> pd.DataFrame:
    """Across materials: one row per (material, backend) that ran."""
    frames = []
    for r in all_results:
        df = backend_table(r)
        df = df[df["status"] == "ok"].drop(columns=["label", "status"])
        df.insert(0, "run", r.get("run", DEFAULT_RUN))
        df.insert(1, "material", r["material"])
        df.insert(2, "output_space", r.get("output_space", ""))
        frames.append(df)
    if not frames:
        return pd.DataFrame()
    return pd.concat(frames, ignore_index=True)


def accuracy_table(all_results: list[dict]) -> pd.DataFrame:
    """One row per material: the shipped model's display PSNR on test, validation and training
    pairs against the nearest and interpolated grid baselines on the test pairs."""
    rows = []
    for r in all_results:
        sp = r.get("splits", {})
        base = {b["name"]: number(b["mean_psnr"]) for b in r.get("baselines", [])}
        model = next((b for b in r["backends"] if b["name"] == sp.get("backend")), None)
        test = number(model["mean_psnr"]) if model else math.nan
        ring = r.get("ring_split", {})

        def part(name, method="model", key="mean"):
            return number(ring.get(name, {}).get(method, {}).get(key, math.nan))

        rows.append({"run": r.get("run", DEFAULT_RUN), "material": r["material"], "test_psnr_db": test,
                     "within_psnr_db": part("within"),
                     "within_interpolated_db": part("within", "interpolated"),
                     "beyond_psnr_db": part("beyond"),
                     "beyond_interpolated_db": part("beyond", "interpolated"),
                     "worst_psnr_db": part("all", key="worst"),
                     "validation_psnr_db": number(sp.get("validation")),
                     "grid_psnr_db": number(sp.get("grid")),
                     "nearest_psnr_db": base.get("nearest", math.nan),
                     "interpolated_psnr_db": base.get("interpolated", math.nan),
                     "test_minus_nearest_db": test - base.get("nearest", math.nan),
                     "grid_minus_test_db": number(sp.get("grid")) - test})
    return pd.DataFrame(rows)


# Decimals shown in Markdown and HTML per column (CSV keeps full precision).
DECIMALS = {"psnr_db": 2, "ssim": 4, "flip": 4, "ms_per_million": 1, "net_ms_per_million": 1,
            "net_ms_min": 1, "net_ms_max": 1, "net_speedup_vs_fake_quant": 2,
            "net_speedup_vs_fp32": 2, "compression": 0, "validation_psnr_db": 2, "grid_psnr_db": 2,
            "test_psnr_db": 2, "nearest_psnr_db": 2, "interpolated_psnr_db": 2,
            "test_minus_nearest_db": 2, "grid_minus_test_db": 2, "mean_psnr_db": 2,
            "p10_psnr_db": 2, "worst_psnr_db": 2, "within_psnr_db": 2, "within_interpolated_db": 2,
            "beyond_psnr_db": 2, "beyond_interpolated_db": 2}


# Column headers of the Markdown and HTML tables: a name in words with its unit. The CSV files
# and results.json keep the keys (the reports' "columns" legend pairs each header with its key).
HEADERS = {
    "psnr_db": "PSNR (dB)", "ssim": "SSIM", "flip": "FLIP",
    "speckle_texels": "speckle texels", "speckle_pairs": "pairs with speckles",
    "ms_per_million": "ms per 10⁶ samples, end to end",
    "net_ms_per_million": "ms per 10⁶ samples, network inputs",
    "net_ms_min": "fastest repeat (ms)", "net_ms_max": "slowest repeat (ms)",
    "net_speedup_vs_fake_quant": "× faster than fake-quant", "net_speedup_vs_fp32": "× faster than fp32 torch",
    "bytes": "size", "validation_psnr_db": "validation PSNR (dB)",
    "grid_psnr_db": "training-pair PSNR (dB)", "test_psnr_db": "test PSNR (dB)",
    "nearest_psnr_db": "nearest PSNR (dB)", "interpolated_psnr_db": "interpolated PSNR (dB)",
    "test_minus_nearest_db": "test − nearest (dB)", "grid_minus_test_db": "training − test (dB)",
    "mean_psnr_db": "mean PSNR (dB)", "p10_psnr_db": "10th percentile PSNR (dB)",
    "worst_psnr_db": "worst pair PSNR (dB)", "worst_pair": "worst pair (index)",
    "pairs_of": "test pairs", "within_psnr_db": "within the ring (dB)",
    "within_interpolated_db": "interpolated, within (dB)", "beyond_psnr_db": "beyond the ring (dB)",
    "beyond_interpolated_db": "interpolated, beyond (dB)",
}
# Columns that hold byte counts: shown as 983 MB, 567 kB.
BYTE_COLUMNS = ("bytes", "model_bytes", "grid_bytes")
SIGNIFICANT = 4


def rounded(df: pd.DataFrame) -> pd.DataFrame:
    return df.round({k: v for k, v in DECIMALS.items() if k in df.columns})


def bytes_text(n: float) -> str:
    """983 MB, 20.5 kB, 512 B: three significant digits in the unit that shows them."""
    for div, unit in ((1e9, "GB"), (1e6, "MB"), (1e3, "kB")):
        if n >= div:
            return f"{n / div:.3g} {unit}"
    return f"{int(n)} B"


def _cell(v, column: str):
    """A table cell as shown: bytes in a unit, numbers to at most SIGNIFICANT digits (and the
    column's DECIMALS), missing as None."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        return v
    if column in BYTE_COLUMNS and math.isfinite(float(v)):
        return bytes_text(float(v))
    if isinstance(v, (int, np.integer)):
        return int(v)
    v = float(v)
    if not math.isfinite(v) or v == 0:
        return v
    digits = SIGNIFICANT - 1 - math.floor(math.log10(abs(v)))
    digits = min(digits, DECIMALS.get(column, digits))
    r = round(v, digits)
    return int(r) if digits <= 0 else r


def display_frame(df: pd.DataFrame) -> pd.DataFrame:
    """The table as the reports show it: rounded cells (_cell) and HEADERS for the keys."""
    shown = pd.DataFrame({c: [_cell(v, c) for v in df[c].tolist()] for c in df.columns},
                         dtype=object)
    return shown.rename(columns=HEADERS)


def column_legend(frames) -> pd.DataFrame:
    """header | key: for each renamed column of the tables given (the reports' legend)."""
    keys = list(dict.fromkeys(c for df in frames for c in df.columns if c in HEADERS))
    return pd.DataFrame([{"column": HEADERS[k], "key in the CSV and results.json": k}
                         for k in keys])


def to_markdown(df: pd.DataFrame) -> str:
    """Missing values (a skipped backend, FLIP not computed) show as an em dash, not "nan";
    headers in words (HEADERS), numbers to 4 significant digits, bytes in a unit."""
    shown = display_frame(df)
    return shown.to_markdown(index=False, floatfmt=".10g", missingval="—") + "\n"


def write_table(df: pd.DataFrame, stem) -> None:
    """stem.csv and stem.md, atomically."""
    write_text_atomic(f"{stem}.csv", df.to_csv(index=False, float_format="%.6g"))
    write_text_atomic(f"{stem}.md", to_markdown(df))


def benchmark_markdown(title: str, result: dict, sections: list[tuple[str, pd.DataFrame]],
                       notes: list[str] = ()) -> str:
    """The Markdown page written beside a benchmark's JSON (`make benchmarks`): what ran, on
    which machine and commit, then one table per section."""
    m = result.get("machine") or {}
    cmt = result.get("commit", "?")
    dirty = " (uncommitted changes)" if result.get("dirty") else ""
    lines = [f"# {title}", "",
             f"Machine: {m.get('cpu', '?')}, {m.get('cpu_count', '?')} cores, GPU: "
             f"{m.get('gpu') or 'none'}. Commit {str(cmt)[:12]}{dirty}. Profile "
             f"{result.get('profile', '?')}.", ""]
    lines += [f"- {n}" for n in notes]
    if notes:
        lines.append("")
    for name, df in sections:
        shown = df.apply(lambda col: col.map(lambda v: float(f"{v:.4g}") if isinstance(v, float) else v))
        lines += [f"## {name}", "", to_markdown(shown)]
    return "\n".join(lines)


def spread(values) -> str:
    """'min–max' of repeat values, for a table cell beside the median."""
    v = [float(x) for x in values]
    return f"{min(v):.4g}–{max(v):.4g}" if v else ""
