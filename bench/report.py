"""Reports: per material (Markdown next to its PNGs, and one self-contained HTML page with the
PNGs embedded as base64) and, as `python -m bench.report`, a summary across all materials of a
profile that have results."""
from __future__ import annotations

import base64
import hashlib
import html
import io
import math
import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from bench import plots, tables
from bench.results import number
from pipeline.console import get_logger
from pipeline.io import read_json, write_text_atomic

log = get_logger("bench.report")

SUMMARY_DIR = "summary"
PAPER_NOTE = (f"For context, the paper reports {plots.PAPER_QTP_PSNR_DB} dB mean PSNR for its "
              "quantized triple-plane model on measured UBO2014 materials at 800² texels, and "
              "0.183 ms per 1920×1080 frame on an RTX 4090; the figures here are {what} "
              "at this profile's size, timed on this machine.")


def paper_note(results: dict | None = None) -> str:
    measured = (results or {}).get("dataset", {}).get("source") == "measured"
    return PAPER_NOTE.format(what="an imported measured BTF" if measured
                             else "synthetic materials")
_CSS = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
        "table{border-collapse:collapse;font-size:13px;margin:1em 0}"
        "th,td{border:1px solid #bbb;padding:3px 8px;text-align:right}"
        "th{background:#eee}td:first-child,th:first-child{text-align:left}"
        "img{max-width:100%;border:1px solid #ddd}code{background:#f4f4f4}"
        ".banner{background:#fff3cd;border:1px solid #e0b000;padding:.6em 1em}")


PANEL_TITLE = "Test pairs: reference | model | nearest | interpolated | FLIP error"
PANEL_NOTE = ("The bench.report_pairs worst test pairs of the shipped model, its median and its "
              "best pair, worst first. Each row: the reference, the model and both grid "
              "baselines (display transform; each titled with its PSNR on that pair), and the "
              "model's HDR-FLIP error map (0 same, 1 most different; its title gives the pair's mean). "
              "The first title names the pair, its rank and the view and light directions.")
DIST_TITLE = "Per-pair PSNR: model and baselines"
DIST_NOTE = ("For each method, the share of test pairs at or below each display PSNR: a curve "
             "further right is better everywhere; its left end is the worst pairs, which a mean "
             "hides.")


def pick_pairs(psnr: list, n: int) -> list[int]:
    """The n worst test pairs, then the median and the best (NaN counts as worst), each once,
    worst first: the panel shows where the model fails and what it does typically."""
    if n <= 0 or not psnr:
        return []
    key = [(-math.inf if math.isnan(number(p)) else number(p), i) for i, p in enumerate(psnr)]
    order = [i for _, i in sorted(key)]
    picks = order[:n] + [order[(len(order) - 1) // 2], order[-1]]
    return list(dict.fromkeys(picks))


def rank_label(rank: int, count: int) -> str:
    """'worst', 'best', 'median' or 'rank r of n (1 = worst)' for a pair's place in the ranking."""
    if rank == 0:
        return "worst"
    if rank == count - 1:
        return "best"
    if rank in ((count - 1) // 2, count // 2):
        return "median"
    return f"rank {rank + 1}/{count} from worst"


def angles(w) -> str:
    """'θ 63° φ 212°' of a unit direction (θ from +z, φ from +x towards +y)."""
    x, y, z = (float(c) for c in w)
    theta = math.degrees(math.acos(max(-1.0, min(1.0, z))))
    phi = math.degrees(math.atan2(y, x)) % 360.0
    return f"θ {theta:.0f}° φ {phi:.0f}°"


def pair_labels(results: dict, psnr: list, flip: list | None, idx: list[int]) -> list[str]:
    """Panel labels: the pair's place in the PSNR ranking, its PSNR and FLIP (unless flip is
    None: the panel's other columns show them), and its view and light angles."""
    order = sorted(range(len(psnr)), key=lambda i: (-math.inf if math.isnan(number(psnr[i]))
                                                    else number(psnr[i]), i))
    rank = {i: r for r, i in enumerate(order)}
    wo, wi = results["heldout"]["wo"], results["heldout"]["wi"]
    return [f"pair {i} ({rank_label(rank[i], len(order))})"
            + (f": {number(psnr[i]):.2f} dB, FLIP {number(flip[i]):.3f}" if flip is not None else "")
            + f"\nview {angles(wo[i])}, light {angles(wi[i])}" for i in idx]


def _b64(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _b64_photo(png: bytes, quality: int = 80, scale: float = 0.8) -> str:
    """A photographic figure (the image panel) embedded as a JPEG at 0.8 of its size (each
    128² image still gets more than 128 pixels): about a fifth of the PNG's bytes, which keeps
    the page small; the lossless PNG stays beside the report."""
    from PIL import Image

    im = Image.open(io.BytesIO(png)).convert("RGB")
    im = im.resize((round(im.width * scale), round(im.height * scale)), Image.LANCZOS)
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=quality)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _machine_line(results: dict) -> str:
    m, c = results["machine"], results["commit"]
    return (f"{m.get('cpu')} ({m.get('cpu_count')} cores, {m.get('memory_gb')} GB, GPU: "
            f"{m.get('gpu') or 'none'}), Python {m.get('python')}, commit {c.get('commit')}"
            f"{' (uncommitted changes)' if c.get('dirty') else ''}")


def material_figures(results: dict, images: dict | None) -> dict[str, bytes]:
    """PNG bytes of the Pareto plot, the training curve and (with images) the pair rows."""
    df = tables.backend_table(results)
    ok = df[df["status"] == "ok"]
    series = [{"name": r.backend, "ms_per_million": r.net_ms_per_million, "flip": r.flip,
               "psnr_db": r.psnr_db} for r in ok.itertuples()]
    title = f"{results['material']} ({results['profile']}): time against error"
    figs = {"pareto.png": plots.pareto_png(series, title),
            "training_curve.png": plots.training_curve_png(
                [{k: number(v) if k != "epoch" else v for k, v in row.items()}
                 for row in results["training_curve"]],
                f"{results['material']}: validation PSNR during training")}
    if images is not None:
        shown = next(b for b in results["backends"] if b["name"] == images["pred_name"])
        idx = pick_pairs(shown["psnr"], results["config"]["bench"]["report_pairs"])
        base = {b["name"]: b for b in results.get("baselines", [])}
        methods = [(f"model ({images['pred_name']})", images["pred"], shown["psnr"])]
        methods += [(name, pred, base[name]["psnr"])
                    for name, pred in (images.get("baselines") or {}).items() if name in base]
        if idx:
            labels = pair_labels(results, shown["psnr"], None, idx)
            figs["pairs.png"] = plots.pairs_png(
                [images["ref"][i] for i in idx],
                [(name, [pred[i] for i in idx], [number(ps[i]) for i in idx])
                 for name, pred, ps in methods], labels, [number(shown["flip"][i]) for i in idx])
        figs["pair_psnr.png"] = plots.pair_psnr_png(
            [(name, [number(x) for x in ps]) for name, _, ps in methods],
            f"{results['material']} ({results['profile']}): display PSNR per test pair")
    return figs


SMOKE_BANNER = ("Smoke profile: timings are not measurements. A 2×2×2×2 dataset at 16² texels "
                "and seconds of training check that every stage runs; their timings and sizes "
                "say nothing about the method (run the default profile for figures).")


def smoke_banner(profile: str) -> str | None:
    return SMOKE_BANNER if profile == "smoke" else None


def _ratio(r: float) -> str:
    """1,733 or 2.5: whole numbers with thousands separators from 100 on, else 2 digits."""
    return f"{r:,.0f}" if r >= 100 else f"{r:.2g}"


def size_line(results: dict) -> str:
    """The export's bytes against the half-float grid it was trained from."""
    model = results.get("model_bytes")
    grid = next((b["bytes"] for b in results.get("baselines", []) if b.get("bytes")), None)
    if not model:
        return "Model size: not recorded."
    text = f"Model size: {tables.bytes_text(model)} (int8 weights, fp32 planes and scales)"
    if grid:
        what = ("the measured training images" if results.get("dataset", {}).get("source")
                == "measured" else "the grid of rendered images")
        # The ratio of the exact byte counts, never of the rounded sizes shown.
        text += (f" against {tables.bytes_text(grid)} for {what} in half floats: "
                 f"compression {_ratio(grid / model)}:1")
    return text + "."


def pairs_used(results: dict) -> list[str]:
    """Which pairs each figure of the report uses."""
    sp = results.get("splits", {})
    k = results["heldout"]["pairs"]
    cfg = results.get("config", {})
    ev = cfg.get("train", {}).get("eval_pairs")
    nv, ng = sp.get("validation_pairs"), sp.get("grid_pairs")
    return [f"Backends, baselines, Pareto plot and per-image table: all {k} test (held-out) pairs, "
            f"which nothing in training sees.",
            f"validation_psnr_db: the {f'{nv} ' if nv else ''}validation pairs (their own seed), "
            f"on which every training choice was made.",
            f"grid_psnr_db: {ng or 'a sample of'} training (grid) pairs; its gap to the test "
            f"PSNR is how well the model generalizes between grid directions.",
            "Training curve: validation PSNR during training"
            + (f" on the first {ev} validation pairs" if ev else "")
            + " (fewer pairs than the table: it is a trend, not the reported figure).",
            "Image panel and per-pair PSNR plot: every test pair of the model and both "
            "baselines; the panel shows the model's worst pairs, its median and its best."]


def write_material_report(out: Path, results: dict, images: dict | None) -> None:
    """results.json's tables (CSV, Markdown), the figures (PNG) and report.md / report.html."""
    out = Path(out)
    bt = tables.backend_table(results)
    pt = tables.per_image_table(results)
    bl = tables.baseline_table(results)
    ring = tables.ring_table(results)
    tables.write_table(bt, out / "backends")
    if not ring.empty:
        tables.write_table(ring, out / "ring_split")
    tables.write_table(bl, out / "baselines")
    tables.write_table(pt, out / "per_image")
    figs = material_figures(results, images)
    for name, data in figs.items():
        plots.write_png(out / name, data)

    inf = results["infer_predictions"]
    shipped = results.get("splits", {}).get("backend", "emulator_fp32")
    head = f"# Benchmark: {results['material']} ({results['profile']} profile)"
    facts = [
        f"Held-out pairs: {results['heldout']['pairs']} at {results['heldout']['resolution']}² "
        f"texels; output space {results['output_space']}.",
        size_line(results),
        f"Timing: {results['timing']['samples']} samples per repeat, {results['timing']['warmup']}"
        f" warm-up, median of {results['timing']['repeats']} repeats (fastest and slowest shown), "
        "all backends in this run, wall time; ms_per_million is end to end from (uv, wo, wi), "
        "net_ms_per_million from the network inputs (uv, h2, d2) with the direction mapping done "
        "beforehand (the kernel's work; the Pareto plot uses it). onnxruntime is timed by make "
        "benchmarks (build/benchmarks/infer.md). The CUDA kernel's inputs are packed as "
        f"{results.get('config', {}).get('infer', {}).get('packing', 'fp32')} (infer.packing; fp32 is the "
        "emulator's input exactly).",
        f"Machine: {_machine_line(results)}.",
        f"Infer stage predictions on disk ({Path(inf['path']).name}): PSNR "
        f"{number(inf['mean_psnr']):.3f} dB; identical bytes to {inf['compared_with']}: "
        f"{inf['identical_bytes']}.",
        "PSNR and SSIM on display values (clip to [0,1], sRGB, data range 1); FLIP is HDR-FLIP "
        f"on linear values, for the shipped model ({shipped}) only; means are over images.",
        paper_note(results),
    ]
    used = pairs_used(results)
    legend = tables.legend_table([*bt["backend"], *(b["name"] for b in results.get("baselines", []))],
                                 results.get("dataset", {}).get("kind", "concentric"))
    base_note = ("The model beside non-neural baselines on the same test pairs; bytes: what each "
                 "keeps (the model's planes and weights, the baselines' whole half-float grid); "
                 "grid_psnr_db: the model on a sample of training pairs (the baselines reproduce "
                 "them exactly).")
    per_image = (f"{len(pt)} rows (every backend and test pair, with its directions) in "
                 f"[per_image.csv](per_image.csv).")
    ring_note = ("Display PSNR on the test pairs whose view and light both lie within the grid's "
                 "outer ring of directions (where the grid interpolates) and on those beyond it "
                 "(towards grazing, where it extrapolates): the shipped model beside the "
                 "baselines on the same pairs; p10 is the 10th percentile over pairs, worst_pair "
                 "the test pair's index (per_image.csv).")
    ring_md = ["## Within the grid's outer ring and beyond it", "", ring_note, "",
               tables.to_markdown(ring)] if not ring.empty else []
    banner = smoke_banner(results.get("profile", ""))
    columns = tables.column_legend([ring, bt, bl])
    md = [head, "", *([f"> **{banner}**", ""] if banner else []), *[f"- {f}" for f in facts], "", *ring_md, "## Which pairs each figure uses", "",
          *[f"- {u}" for u in used], "", "## What the names mean", "", tables.to_markdown(legend),
          "Columns of the tables and their keys in the CSV files and results.json:", "",
          tables.to_markdown(columns),
          "## Backends", "", tables.to_markdown(bt.drop(columns=["label"])),
          "## Against the data it was trained on", "", base_note, "", tables.to_markdown(bl),
          "## Run time against error", "", "![Pareto plot](pareto.png)", "", "## Training curve",
          "", "![training curve](training_curve.png)", ""]
    if "pairs.png" in figs:
        md += [f"## {PANEL_TITLE}", "", PANEL_NOTE, "", "![held-out pairs](pairs.png)", ""]
    if "pair_psnr.png" in figs:
        md += [f"## {DIST_TITLE}", "", DIST_NOTE, "", "![per-pair PSNR](pair_psnr.png)", ""]
    md += ["## Per image", "", per_image, ""]
    write_text_atomic(out / "report.md", "\n".join(md))

    shipped_rows = pt[pt["backend"] == shipped] if not pt.empty else pt
    body = [f"<h1>{html.escape(head[2:])}</h1>"]
    if banner:
        body += [f'<p class="banner"><strong>{html.escape(banner)}</strong></p>']
    body += ["<ul>"]
    body += [f"<li>{html.escape(f)}</li>" for f in facts]
    body += ["</ul>"]
    if not ring.empty:
        body += ["<h2>Within the grid's outer ring and beyond it</h2>",
                 f"<p>{html.escape(ring_note)}</p>", _html_table(ring)]
    body += ["<h2>Which pairs each figure uses</h2>", "<ul>"]
    body += [f"<li>{html.escape(u)}</li>" for u in used]
    body += ["</ul>", "<h2>What the names mean</h2>", _html_table(legend),
             "<p>Columns of the tables and their keys in the CSV files and results.json:</p>",
             _html_table(columns),
             "<h2>Backends</h2>", _html_table(bt.drop(columns=["label"])),
             "<h2>Against the data it was trained on</h2>", f"<p>{html.escape(base_note)}</p>",
             _html_table(bl),
             "<h2>Run time against error</h2>", f'<img alt="Pareto plot" src="{_b64(figs["pareto.png"])}">',
             "<h2>Training curve</h2>",
             f'<img alt="training curve" src="{_b64(figs["training_curve.png"])}">']
    if "pairs.png" in figs:
        body += [f"<h2>{html.escape(PANEL_TITLE)}</h2>", f"<p>{html.escape(PANEL_NOTE)}</p>",
                 '<p>Lossless: <a href="pairs.png">pairs.png</a>.</p>',
                 f'<img alt="held-out pairs" src="{_b64_photo(figs["pairs.png"], quality=70, scale=0.7)}">']
    if "pair_psnr.png" in figs:
        body += [f"<h2>{html.escape(DIST_TITLE)}</h2>", f"<p>{html.escape(DIST_NOTE)}</p>",
                 f'<img alt="per-pair PSNR" src="{_b64(figs["pair_psnr.png"])}">']
    body += ["<h2>Per image</h2>",
             f'<p>{len(pt)} rows, every backend and test pair: <a href="per_image.csv">'
             f'per_image.csv</a>.</p>',
             f"<details><summary>{html.escape(shipped)}: {len(shipped_rows)} test pairs</summary>",
             _html_table(shipped_rows), "</details>"]
    write_text_atomic(out / "report.html", _page(head[2:], body))


def _html_table(df: pd.DataFrame) -> str:
    """The table as tables.display_frame shows it; text columns (a cell that is not a number)
    are left-aligned, numbers right-aligned."""
    shown = tables.display_frame(df)
    shown = shown.astype(object).where(shown.notna(), "–")
    text = [i for i, c in enumerate(shown.columns)
            if any(isinstance(v, str) and v != "–" and not v.endswith("B") for v in shown[c].tolist())]
    page = shown.to_html(index=False, float_format=lambda x: f"{x:.10g}", na_rep="–", border=0)
    if not text:
        return page
    css = "".join(f"td:nth-child({i + 1}),th:nth-child({i + 1}){{text-align:left}}" for i in text)
    cls = "t" + hashlib.sha1("|".join(map(str, shown.columns)).encode()).hexdigest()[:8]
    scoped = css.replace("td:", f".{cls} td:").replace(",th:", f",.{cls} th:")
    return f"<style>{scoped}</style>" + page.replace('class="dataframe"', f'class="dataframe {cls}"', 1)


def _page(title: str, body: list[str]) -> str:
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")


# ---------------------------------------------------------------------------------------------
# Summary across materials (`python -m bench.report`, make report)
# ---------------------------------------------------------------------------------------------

DEFAULT_RUN = tables.DEFAULT_RUN


def collect_results(profile_dir: Path, runs_dir: Path | None = None) -> list[dict]:
    """results.json of every material of the default run (build/<profile>/<material>/) and of
    every named run (build/runs/<run>/<profile>/<material>/), by run then material. Each gets
    "run" (its name, "default" for the default run) and "_root" (its material folder)."""
    profile_dir = Path(profile_dir)
    runs_dir = Path(runs_dir) if runs_dir else profile_dir.parent / "runs"
    places = [(DEFAULT_RUN, profile_dir)]
    if runs_dir.is_dir():
        places += [(d.name, d / profile_dir.name) for d in sorted(runs_dir.iterdir()) if d.is_dir()]
    found = []
    for run, folder in places:
        for p in sorted(folder.glob("*/bench/results.json")):
            try:
                found.append({**read_json(p), "run": run, "_root": str(p.parent.parent)})
            except ValueError as e:
                log.warning(f"{p}: skipped ({e})")
    return found


def _runs_shown(df: pd.DataFrame) -> pd.DataFrame:
    """The "run" column is shown only when a named run is among the rows."""
    if "run" in df.columns and set(df["run"]) <= {DEFAULT_RUN}:
        return df.drop(columns=["run"])
    return df


def _run_overrides(r: dict) -> str:
    """The overrides a named run was invoked with (its run.json), for the runs table."""
    try:
        return " ".join(read_json(Path(r["_root"]) / "run.json").get("overrides") or []) or "none"
    except (FileNotFoundError, ValueError, KeyError, AttributeError):
        return "none" if r.get("run") == DEFAULT_RUN else "?"


def stress_table(results: list[dict]) -> pd.DataFrame:
    """Outcome of the last stress run of each material (bench.stress's stress.json), if any."""
    rows = []
    for r in results:
        p = Path(r["_root"]) / "stress" / "stress.json"
        if not p.is_file():
            continue
        try:
            cases = read_json(p)["cases"]
        except (ValueError, KeyError) as e:
            log.warning(f"{p}: skipped ({e})")
            continue
        failed = [c["name"] for c in cases if not c["passed"]]
        rows.append({"run": r["run"], "material": r["material"],
                     "stress_passed": f"{len(cases) - len(failed)}/{len(cases)}",
                     "failed_cases": ", ".join(failed) or "none"})
    return pd.DataFrame(rows)


def _stage_rows(results: list[dict], stage: str, json_name: str, rows_of):
    """Rows and panels of a per-material command's JSON (<root>/<stage>/<json_name>) for every
    run and material that has it: rows_of(result, doc) gives its rows; a file that does not
    read or lacks a key is skipped with a warning; <stage>/panel.png, where there is one, is its
    panel, named by material (run/material for a named run)."""
    rows, panels = [], []
    for r in results:
        folder = Path(r["_root"]) / stage
        p = folder / json_name
        if not p.is_file():
            continue
        try:
            rows += rows_of(r, read_json(p))
        except (ValueError, KeyError, TypeError) as e:
            log.warning(f"{p}: skipped ({e})")
            continue
        if (folder / "panel.png").is_file():
            panels.append((f"{r['run']}/{r['material']}" if r["run"] != DEFAULT_RUN else r["material"],
                           folder / "panel.png"))
    return pd.DataFrame(rows), panels


def synthesis_rows(results: list[dict]) -> tuple[pd.DataFrame, list[tuple[str, Path]]]:
    """make synthesize's statistics and cost of every material that has them
    (synthesize/synthesis.json), and the panels (tiled | identity | steep | curve)."""
    order = {"tiled": 0, "identity": 1, "steep": 2, "curve": 3}

    def rows_of(r, res):
        rows, t = [], res["timing"]
        for name, st in sorted(res["statistics"].items(), key=lambda kv: order.get(kv[0], 9)):
            proc = ((res.get("procedural") or {}).get("variants") or {}).get(name) or {}
            rows.append({"run": r["run"], "material": r["material"], "variant": name,
                         "w1_max_share": st["w1_max"],
                         "acf_rmse_all": st.get("acf_rmse_all", st["acf_rmse"]),
                         "repetition_score_u": st.get("repetition_score_u", st["repetition_u"]),
                         "repetition_score_image": st.get("repetition_score_image", st["repetition_image"]),
                         "render_acf_rmse_vs_procedural": proc.get("acf_rmse"),
                         "cost_vs_tiled": {"tiled": 1.0, "identity": t["ratio_median"]}.get(name)})
        chosen = (res.get("choice") or {}).get("chosen")
        if chosen:
            rows.append({"run": r["run"], "material": r["material"],
                         "variant": f"chosen on validation seeds: {chosen['curve']}"
                                    + (f", tile scale {chosen['tile_scale']}" if chosen["tile_scale"] else "")})
        return rows

    return _stage_rows(results, "synthesize", "synthesis.json", rows_of)


def render_rows(results: list[dict]) -> tuple[pd.DataFrame, list[tuple[str, Path]]]:
    """make render's figures of every material that has them (render/render.json): per scene
    (patch, cylinder, the large surface tiled and synthesized) and render, IoU with the Mitsuba
    reference, PSNR over the image and in the silhouette band, FLIP (none for the synthesized
    surface, whose maps Mitsuba does not have); and the panels (render/panel.png)."""
    def rows_of(r, res):
        scenes = {"patch": res["against_reference"],
                  "cylinder": {k: v for k, v in (res.get("cylinder") or {}).items()
                               if k in ("flat", "traced")}}
        srf = res.get("surface") or {}
        for variant in ("tiled", "synthesized"):      # the large surface (render.periods)
            if variant in srf:
                scenes[f"{srf['periods']} periods, {variant}"] = {
                    k: srf[variant][k] for k in ("flat", "traced")}
        # The synthesized surface has no shading reference: IoU only.
        return [{"run": r["run"], "material": r["material"], "scene": scene,
                 "render": "untraced" if name == "flat" else name,
                 "iou": v["iou"], "psnr_db": v.get("psnr_db"),
                 "band_psnr_db": v.get("band_psnr_db"), "flip": v.get("flip"),
                 "parallax": res.get("parallax", "none")}
                for scene, renders in scenes.items() for name, v in renders.items()]

    return _stage_rows(results, "render", "render.json", rows_of)


def scene_rows(results: list[dict]) -> tuple[pd.DataFrame, list[tuple[str, Path]]]:
    """make scene's figures of every material that has them (scene/scene.json): the neural
    render against the procedural reference on the material's pixels (point values, texel-
    filtered, and with the lights beyond the grid's ring cut from both), the model's test PSNR,
    the neural frame's time and the plugin's share; and the panels (scene/panel.png)."""
    digits = {"flip": 4, "mean_ratio": 3, "frame_s": 2, "plugin_share": 2}

    def rows_of(r, res):
        ag, t = res["against"], res["times"]["neural"]
        cut = ag.get("lights_within_ring", {}).get("material", {})
        row = {"run": r["run"], "material": r["material"],
               "psnr_db": ag["reference"]["material"]["psnr_db"],
               "flip": ag["reference"]["material"]["flip"],
               "mean_ratio": ag["reference"]["material"]["mean_ratio"],
               "psnr_texel_db": ag["reference_texel"]["material"]["psnr_db"],
               "psnr_lights_within_ring_db": cut.get("psnr_db"),
               "test_psnr_db": res["model_test_psnr_db"]["mean_db"],
               "frame_s": t["median_s"], "plugin_share": t["bsdf_share"]}
        return [{k: (round(v, digits.get(k, 2)) if isinstance(v, float) else v)
                 for k, v in row.items()}]

    return _stage_rows(results, "scene", "scene.json", rows_of)


def write_summary(profile_dir: Path) -> Path:
    """build/<profile>/summary/: summary.csv/.md/.html and a Pareto plot of every material of
    the default run and of every named run (build/runs/<run>/<profile>/), side by side."""
    profile_dir = Path(profile_dir)
    results = collect_results(profile_dir)
    if not results:
        raise FileNotFoundError(f"{profile_dir}: no */bench/results.json; run make bench first")
    out = profile_dir / SUMMARY_DIR
    st = _runs_shown(tables.summary_table(results))
    tables.write_table(st, out / "summary")
    named = "run" in st.columns
    series = [{"name": (f"{r.run}/" if named else "") + f"{r.material}/{r.backend}",
               "ms_per_million": r.net_ms_per_million, "flip": r.flip, "psnr_db": r.psnr_db}
              for r in st.itertuples()]
    profile = results[0]["profile"]
    pareto = plots.pareto_png(series, f"all materials ({profile}): time against error")
    plots.write_png(out / "pareto.png", pareto)
    runs = list(dict.fromkeys(r["run"] for r in results))
    title = (f"Benchmark summary: {len(results)} material run(s), {profile} profile"
             + (f", runs {', '.join(runs)}" if named else ""))
    mats = ", ".join(dict.fromkeys(r["material"] for r in results))
    acc = _runs_shown(tables.accuracy_table(results))
    tables.write_table(acc, out / "accuracy")
    banner = smoke_banner(profile)
    md = [f"# {title}", "", *([f"> **{banner}**", ""] if banner else []), f"Materials: {mats}.",
          f"Machine: {_machine_line(results[0])}.", "", paper_note(), ""]
    run_rows = pd.DataFrame([{"run": r["run"], "material": r["material"],
                              "overrides": _run_overrides(r)} for r in results])
    if named:
        md += ["## Runs and their overrides", "", tables.to_markdown(run_rows)]
    md += ["## Accuracy against the grid baselines (display PSNR, test pairs unless named)", "",
           tables.to_markdown(acc), "## Backends", "",
           tables.to_markdown(st), "![Pareto plot](pareto.png)", ""]
    per_material = {}
    for m in dict.fromkeys(r["material"] for r in results):
        rows = [r for r in st.itertuples() if r.material == m]
        if len(rows) < 2:
            continue
        ser = [{"name": (f"{r.run}/" if named else "") + r.backend, "ms_per_million": r.net_ms_per_million,
                "flip": r.flip, "psnr_db": r.psnr_db} for r in rows]
        per_material[m] = plots.pareto_png(ser, f"{m} ({profile}): time against error")
        plots.write_png(out / f"pareto_{m}.png", per_material[m])
    if per_material:
        md += ["## Time against error per material", ""]
        md += [f"![{m}](pareto_{m}.png)" for m in per_material] + [""]
    stress = _runs_shown(stress_table(results))
    if not stress.empty:
        md += ["## Stress suite (make stress)", "", tables.to_markdown(stress)]
    synth, panels = synthesis_rows(results)
    synth = _runs_shown(synth)
    synth_note = ("U tiled and synthesized at one (view, light) pair over a patch of several exemplar "
                  "periods (make synthesize; its synthesis.md has the settings): w1_max_share, the largest "
                  "per-channel Wasserstein-1 distance of U's values to the exemplar's, as a share of the "
                  "channel's range; acf_rmse_all, the autocovariance error against the exemplar's over all "
                  "of U's channels; repetition_score, the peak normalized autocorrelation at the non-zero "
                  "whole-period lags (tiling: 1), on U and on the image; render_acf_rmse_vs_procedural, the "
                  "image's autocovariance against a render of the procedural material generated over the "
                  "whole surface; cost_vs_tiled, the compiled emulator's median time against tiling (timed "
                  "for the identity curve; the others do the same work); the last row per material, the "
                  "curve and tile scale that validation seeds choose. Panels: tiled | identity curve | "
                  "steep curve | synthesis.curve | the procedural surface (Mitsuba).")
    if not synth.empty:
        md += ["## Synthesis of U (make synthesize)", "", synth_note, "", tables.to_markdown(synth)]
        md += [f"![{name}: synthesis]({os.path.relpath(p, out)})" for name, p in panels] + [""]
    renders, render_panels = render_rows(results)
    renders = _runs_shown(renders)
    render_note = ("The neural material on a plane patch at a grazing view and on a cylinder, "
                   "without and with shell tracing of its height field, against Mitsuba's render "
                   "of the displaced geometry (make render; docs/shell.md): IoU of the hit masks, "
                   "display PSNR over the image and within 3 pixels of a silhouette, FLIP. "
                   "Panels: a row per scene, untraced | traced | Mitsuba | the two differences ×4. "
                   "parallax: the dataset's synth.parallax.")
    if not renders.empty:
        md += ["## Shell tracing (make render)", "", render_note, "", tables.to_markdown(renders)]
        md += [f"![{name}: renders]({os.path.relpath(p, out)})" for name, p in render_panels] + [""]
    scenes, scene_panels = scene_rows(results)
    scenes = _runs_shown(scenes)
    scene_note = ("The material in a Mitsuba scene through the neural_btf plugin against the "
                  "procedural material itself at equal samples per pixel and one seed (make scene; "
                  "docs/mitsuba.md): display PSNR and FLIP on the material's pixels, the mean "
                  "ratio neural / reference, the same against the texel-filtered reference and "
                  "with the lights beyond the grid's ring cut from both, the model's test PSNR, "
                  "the neural frame's wall time and the plugin's share. Panels: reference | "
                  "neural | error ×4 | FLIP | neural with U synthesized.")
    if not scenes.empty:
        md += ["## In a Mitsuba scene (make scene)", "", scene_note, "", tables.to_markdown(scenes)]
        md += [f"![{name}: scene]({os.path.relpath(p, out)})" for name, p in scene_panels] + [""]
    sweeps = []
    for m in dict.fromkeys(r["material"] for r in results):
        sj = profile_dir / m / "sweep" / "sweep.json"
        if sj.is_file():
            try:
                doc = read_json(sj)
                sweeps.append((m, len(doc["points"]), ", ".join(doc["pareto_front"]),
                               os.path.relpath(sj.with_name("sweep.md"), out)))
            except (ValueError, KeyError, TypeError) as e:
                log.warning(f"{sj}: skipped ({e})")
    if sweeps:
        md += ["## Sweeps (make sweep)", "", "The points are the runs named sweep-<point> above.", ""]
        md += [f"- [{m}]({href}): {n} points; Pareto front (time against test PSNR): {front}"
               for m, n, front, href in sweeps] + [""]
    links = [(f"{r['run']}/{r['material']}" if named else r["material"],
              os.path.relpath(Path(r["_root"]) / "bench" / "report.html", out)) for r in results]
    md += [f"- [{name}]({href})" for name, href in links]
    write_text_atomic(out / "summary.md", "\n".join(md) + "\n")
    body = [f"<h1>{html.escape(title)}</h1>"]
    if banner:
        body += [f'<p class="banner"><strong>{html.escape(banner)}</strong></p>']
    body += [f"<p>Machine: {html.escape(_machine_line(results[0]))}</p>"]
    if named:
        body += ["<h2>Runs and their overrides</h2>", _html_table(run_rows)]
    body += ["<h2>Accuracy against the grid baselines</h2>", _html_table(acc),
             "<h2>Backends</h2>", _html_table(st),
             '<p>Lossless: <a href="pareto.png">pareto.png</a>.</p>',
             f'<img alt="Pareto plot" src="{_b64_photo(pareto, quality=70, scale=0.7)}">']
    if per_material:
        body += ["<h2>Time against error per material</h2>",
                 "<p>Each material's backends (and named runs, sweep points among them) on its own axes; "
                 "lossless PNGs: " + ", ".join(f'<a href="pareto_{m}.png">{html.escape(m)}</a>'
                                               for m in per_material) + ".</p>"]
        body += [f'<img alt="{html.escape(m)}: Pareto plot" src="{_b64_photo(png, quality=60, scale=0.5)}">'
                 for m, png in per_material.items()]
    if not stress.empty:
        body += ["<h2>Stress suite (make stress)</h2>", _html_table(stress)]
    if not synth.empty:
        body += ["<h2>Synthesis of U (make synthesize)</h2>", f"<p>{html.escape(synth_note)}</p>",
                 _html_table(synth)]
        for name, p in panels:
            body += [f"<h3>{html.escape(name)}</h3>",
                     f'<p>Lossless: <a href="{html.escape(os.path.relpath(p, out))}">panel.png</a>.</p>',
                     f'<img alt="{html.escape(name)}: tiled and synthesized" '
                     f'src="{_b64_photo(p.read_bytes(), quality=60, scale=0.5)}">']
    if not renders.empty:
        body += ["<h2>Shell tracing (make render)</h2>", f"<p>{html.escape(render_note)}</p>",
                 _html_table(renders)]
        for name, p in render_panels:
            body += [f"<h3>{html.escape(name)}</h3>",
                     f'<p>Lossless: <a href="{html.escape(os.path.relpath(p, out))}">panel.png</a>.</p>',
                     f'<img alt="{html.escape(name)}: untraced, traced and Mitsuba" '
                     f'src="{_b64_photo(p.read_bytes(), quality=60, scale=0.5)}">']
    if not scenes.empty:
        body += ["<h2>In a Mitsuba scene (make scene)</h2>", f"<p>{html.escape(scene_note)}</p>",
                 _html_table(scenes)]
        for name, p in scene_panels:
            body += [f"<h3>{html.escape(name)}</h3>",
                     f'<p>Lossless: <a href="{html.escape(os.path.relpath(p, out))}">panel.png</a>.</p>',
                     f'<img alt="{html.escape(name)}: reference, neural, error, FLIP" '
                     f'src="{_b64_photo(p.read_bytes(), quality=60, scale=0.5)}">']
    if sweeps:
        body += ["<h2>Sweeps (make sweep)</h2>", "<ul>"]
        body += [f'<li><a href="{html.escape(href)}">{html.escape(m)}</a>: {n} points; Pareto front (time '
                 f'against test PSNR): {html.escape(front)}</li>' for m, n, front, href in sweeps]
        body.append("</ul>")
    body.append("<ul>")
    body += [f'<li><a href="{html.escape(href)}">{html.escape(name)}</a></li>' for name, href in links]
    body.append("</ul>")
    write_text_atomic(out / "summary.html", _page(title, body))
    return out


def main(argv=None) -> int:
    from pipeline.config import load_config
    from pipeline.stage import build_root, cli_main, parser

    def summarize(argv) -> int:
        ap = parser("python -m bench.report", "Summary report across all materials of a "
                    "profile, the default run and every named run side by side.")
        args = ap.parse_args(argv)
        load_config(args.profile, args.material, build_dir=args.build_dir)  # an unknown profile or material stops here
        try:
            out = write_summary(build_root(args.build_dir) / args.profile)
        except FileNotFoundError as e:
            log.error(f"error: {e}")
            return 1
        log.info(f"summary -> {out}")
        return 0

    return cli_main("report", summarize, argv)


if __name__ == "__main__":
    sys.exit(main())
