"""Figures of the benchmark (matplotlib, Agg): run time against error (Pareto), the training
curve, and rows of reference | prediction | error heat map for a few held-out pairs."""
from __future__ import annotations

import io
import math
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.metrics import display, flip_map  # noqa: E402
from pipeline.io import write_bytes_atomic  # noqa: E402

# Fixed metadata keeps PNG bytes identical across runs (matplotlib stamps its version otherwise).
_PNG_META = {"Software": None}
DPI = 110


def png_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata=_PNG_META)
    plt.close(fig)
    return buf.getvalue()


def pareto_front(times, errors) -> list[int]:
    """Indices of the points no other point beats in both time and error (lower is better)."""
    pts = [(t, e, i) for i, (t, e) in enumerate(zip(times, errors))
           if math.isfinite(t) and math.isfinite(e)]
    front = []
    for t, e, i in pts:
        dominated = any((t2 <= t and e2 <= e) and (t2 < t or e2 < e) for t2, e2, _ in pts)
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: times[i])


# The paper's figure for its quantized triple-plane model (mean PSNR over its measured
# materials), drawn as a reference line where PSNR is plotted. Its 0.183 ms per 1080p frame is
# on an RTX 4090 and is not put on a CPU time axis.
PAPER_QTP_PSNR_DB = 35.79
# Smallest span of a value axis: differences below it are shown as small as they are.
MIN_SPAN = {"psnr_db": 3.0, "flip": 0.05}


def _widen(ax, values, span: float) -> None:
    """Y limits covering `values` and at least `span` around their middle."""
    v = [x for x in values if math.isfinite(x)]
    if not v:
        return
    lo, hi = min(v), max(v)
    pad = max(span - (hi - lo), 0.0) / 2 + 0.1 * max(hi - lo, span)
    ax.set_ylim(lo - pad, hi + pad)


def pareto_png(series: list[dict], title: str, paper_line: bool = True) -> bytes:
    """series: {name, ms_per_million, flip, psnr_db}; PSNR against time, and FLIP against
    time where more than one point has a FLIP. Value axes span at least MIN_SPAN, so that
    backends of one model that differ by hundredths of a dB do not look far apart; the paper's
    PSNR is a dotted reference line."""
    panels = [("psnr_db", "mean PSNR dB (higher is better)", False)]
    if sum(math.isfinite(s.get("flip", math.nan)) for s in series) > 1:
        panels.insert(0, ("flip", "mean FLIP (HDR, lower is better)", True))
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4), squeeze=False)
    names = [s["name"] for s in series]
    t = [s["ms_per_million"] for s in series]
    for ax, (key, label, better_low) in zip(axes[0], panels):
        e = [s[key] for s in series]
        err = e if better_low else [-x for x in e]
        ax.scatter(t, e, s=40, zorder=3)
        for j, (name, x, y) in enumerate(zip(names, t, e)):
            if math.isfinite(x) and math.isfinite(y):
                # Alternate above/below so that neighbours with near-equal values stay legible.
                ax.annotate(name, (x, y), textcoords="offset points",
                            xytext=(5, 4 if j % 2 == 0 else -11), fontsize=8)
        front = pareto_front(t, err)
        if len(front) > 1:
            ax.plot([t[i] for i in front], [e[i] for i in front], "--", color="gray", zorder=2,
                    label="Pareto front")
            ax.legend(fontsize=8)
        # A log axis only where the times span a decade; within one its minor tick labels
        # pile up, and a linear axis reads better.
        finite_t = [x for x in t if math.isfinite(x) and x > 0]
        log_x = len(finite_t) > 1 and max(finite_t) / min(finite_t) >= 10
        if log_x:
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("time per million samples from network inputs (ms"
                      + (", log scale)" if log_x else ")"))
        ax.set_ylabel(label)
        ax.ticklabel_format(axis="y", useOffset=False)  # plain values, no "+1.479e1" offset
        ax.margins(x=0.15)  # room for the point labels
        shown = list(e)
        if key == "psnr_db" and paper_line:
            ax.axhline(PAPER_QTP_PSNR_DB, ls=":", color="tab:red", zorder=1,
                       label=f"paper QTP {PAPER_QTP_PSNR_DB} dB (measured materials)")
            ax.legend(fontsize=8)
            shown.append(PAPER_QTP_PSNR_DB)
        _widen(ax, shown, MIN_SPAN[key])
        ax.grid(True, alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return png_bytes(fig)


def training_curve_png(curve: list[dict], title: str) -> bytes:
    """curve: rows of train/log.csv with wall_s and val_psnr (rows without a PSNR are
    epochs without an evaluation)."""
    pts = [(r["wall_s"], r["val_psnr"], r.get("epoch")) for r in curve
           if r.get("val_psnr") is not None and math.isfinite(r["val_psnr"])]
    fig, ax = plt.subplots(figsize=(6, 4))
    if pts:
        x, y, _ = zip(*pts)
        ax.plot(x, y, "o-")
    else:
        ax.text(0.5, 0.5, "no validation evaluations in train/log.csv", ha="center",
                transform=ax.transAxes)
    ax.set_xlabel("training wall time (s)")
    ax.set_ylabel("validation PSNR (dB)")
    ax.grid(True, alpha=0.3)
    ax.set_title(title)
    fig.tight_layout()
    return png_bytes(fig)


def pairs_png(refs, methods: list, labels: list[str], flips=None) -> bytes:
    """One row per pair: reference | each method's prediction (display transform), titled with
    its PSNR on that pair | the first method's (the model's) FLIP error with its colour bar
    (titled with the pair's mean FLIP where flips gives it).
    methods: [(name, [image per pair], [PSNR per pair])], the model first."""
    n, cols = len(refs), len(methods) + 2
    fig, axes = plt.subplots(max(n, 1), cols, figsize=(2.6 * cols, 2.9 * max(n, 1)),
                             squeeze=False)
    for row in range(n):
        ref = np.asarray(refs[row])
        model_name, model_pred, _ = methods[0]
        panels = [(display(ref), f"reference\n{labels[row]}", None)]
        panels += [(display(np.asarray(pred[row])), f"{name}\n{psnr[row]:.2f} dB", None)
                   for name, pred, psnr in methods]
        mean = f" (mean {flips[row]:.3f})" if flips is not None else ""
        panels.append((flip_map(ref, np.asarray(model_pred[row])), f"FLIP error of the model{mean}",
                       "magma"))
        for col, (img, title, cmap) in enumerate(panels):
            ax = axes[row][col]
            # origin='lower': image row 0 is v smallest (docs/conventions.md), so v grows upwards.
            if cmap:
                im = ax.imshow(img, cmap=cmap, vmin=0.0, vmax=1.0, interpolation="nearest",
                               origin="lower")
                bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
                bar.set_label("FLIP (0 same, 1 most different)", fontsize=7)
                bar.ax.tick_params(labelsize=7)
            else:
                ax.imshow(np.clip(img, 0, 1), interpolation="nearest", origin="lower")
            ax.set_title(title, fontsize=7)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.tight_layout()
    return png_bytes(fig)


def pair_psnr_png(series: list, title: str) -> bytes:
    """The distribution of per-pair display PSNR of each method: for every method the share of
    test pairs at or below each PSNR (an empirical CDF; further right is better, and the left
    tail is the catastrophic pairs). series: [(name, [PSNR per pair])]."""
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for name, values in series:
        v = np.sort(np.asarray([x for x in values if np.isfinite(x)], np.float64))
        if len(v):
            ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", label=name)
    ax.set_xlabel("display PSNR of a test pair (dB)")
    ax.set_ylabel("share of test pairs at or below")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return png_bytes(fig)


def labelled_grid(rows: list, note: str = "") -> bytes:
    """One PNG of images in rows, each under its own caption, with a note below: rows is
    [[(caption, path or None), ...], ...] (a missing image stays black under its caption). The
    images are pasted at their own size (no resampling); captions and note in DejaVu Sans, the
    font matplotlib ships."""
    from PIL import Image, ImageDraw, ImageFont
    from matplotlib import font_manager

    font = ImageFont.truetype(font_manager.findfont("DejaVu Sans"), 13)
    first = next(Path(p) for row in rows for _, p in row if p is not None and Path(p).is_file())
    w, h = Image.open(first).size
    band, pad = 20, 4
    cols = max(len(r) for r in rows)
    note_lines = textwrap.wrap(note, width=max(40, cols * w // 7)) if note else []
    height = len(rows) * (band + h + pad) + (len(note_lines) * 16 + 6 if note_lines else 0)
    out = Image.new("RGB", (cols * w, height), "white")
    draw = ImageDraw.Draw(out)
    for i, row in enumerate(rows):
        y = i * (band + h + pad)
        for j, (caption, path) in enumerate(row):
            draw.text((j * w + 3, y + 3), caption, fill="black", font=font)
            tile = Image.new("RGB", (w, h), "black")
            if path is not None and Path(path).is_file():
                tile = Image.open(path).convert("RGB")
            out.paste(tile, (j * w, y + band))
    y = len(rows) * (band + h + pad) + 2
    for line in note_lines:
        draw.text((3, y), line, fill="black", font=font)
        y += 16
    buf = io.BytesIO()
    out.save(buf, format="PNG")
    return buf.getvalue()


def write_png(path, data: bytes) -> None:
    write_bytes_atomic(path, data)
