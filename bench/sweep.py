"""The sweep (`python -m bench.sweep`, make sweep): run time, size and error of the model over
its shape and budget, for one material, with the non-neural baselines on the same axes.

Each point of `sweep.sets[sweep.points]` is a list of `section.key=value` overrides. A point
runs the whole pipeline as the named run `sweep-<point>` (build/runs/sweep-<point>/<profile>/
<material>/), so it has its own stage keys: a rerun skips every point already done and resumes
one that was cut off. A point that leaves `synth` alone shares the default run's dataset (a
link, rendered once). A point with no overrides is the default run itself. Points run
`sweep.workers` at a time, each in its own processes.

A point with train.quant=none is the fp32 network of the same budget: it has no int8 export, so
it is measured with the trained float model (torch) on the same test pairs.

When every point is done, all of them are measured side by side in this one process:
held-out PSNR, SSIM and FLIP (from each point's bench results, the shipped int8 emulator), the
compiled emulator's time per million samples from network inputs (fp32 and half dequant, the
same inputs, median with fastest and slowest), model bytes and training wall time; and the
baselines from the default run (nearest and interpolated grid image: PSNR, bytes, look-up time).

Outputs in build/<profile>/<material>/sweep/: sweep.json, points.csv/.md, sweep.md, and the
plots time_psnr.png (with the Pareto front), bytes_psnr.png and training_psnr.png.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

from bench import plots, tables
from bench.results import commit, jsonable, machine, number, versions
from bench.timing import time_per_million
from pipeline.config import REPO_ROOT, ConfigError, load_config, parse_override
from pipeline.console import get_logger
from pipeline.errors import UserError
from pipeline.io import read_json, write_json_atomic, write_text_atomic
from pipeline.stage import build_root, cli_main, material_root

log = get_logger("bench.sweep")

PIPELINE = ("synth", "train", "train.export", "infer_cuda", "bench")
STAGE_OBJECTS = {"synth": "synth.stage", "train": "train.stage", "train.export": "train.export",
                 "infer_cuda": "infer_cuda.stage", "bench": "bench.stage"}
RUN_PREFIX = "sweep-"
SHIPPED = "emulator_fp32"


class SweepError(UserError):
    """A bad sweep setting or a point that failed; the message names it."""


def points_of(cfg) -> dict[str, list[str]]:
    """{point: [overrides]} of the chosen set, each override checked against config."""
    sets = cfg.sweep.sets
    name = cfg.sweep.points
    if name not in sets:
        raise SweepError(f"sweep.points: {name!r} is not one of the sets in sweep.sets "
                         f"({', '.join(sets)})")
    pts = {}
    for point, overrides in sets[name].items():
        where = f"sweep.sets.{name}.{point}"
        if not isinstance(overrides, (list, tuple)) or not all(isinstance(o, str) for o in overrides):
            raise SweepError(f"{where}: expected a list of 'section.key=value' overrides, got {overrides!r}")
        try:
            for o in overrides:
                parse_override(o)
            load_config(cfg.profile, cfg.material_name, list(overrides))
        except ConfigError as e:
            raise SweepError(f"{where}: {e}") from None
        if any(o.split("=", 1)[0].strip().startswith("sweep.") for o in overrides):
            raise SweepError(f"{where}: a point cannot change the sweep section")
        pts[str(point)] = list(overrides)
    if not pts:
        raise SweepError(f"sweep.sets.{name}: no points")
    return pts


def _quant_none(overrides) -> bool:
    return any(o.replace(" ", "") == "train.quant=none" for o in overrides)


def run_point(point: str, overrides: list[str], cfg, build: Path, log_dir: Path) -> dict:
    """The pipeline of one point (stages skip themselves when done); its wall time and log."""
    run = None if not overrides else RUN_PREFIX + point
    root = material_root(build, cfg.profile, cfg.material_name, run)
    stages = PIPELINE[:2] if _quant_none(overrides) else PIPELINE
    if run and not any(o.strip().startswith("synth.") for o in overrides):
        # Same dataset as the default run: render it there once, link it here.
        base_synth = material_root(build, cfg.profile, cfg.material_name) / "synth"
        _stage("synth", [], cfg, build, None, log_dir / f"{point}.log")
        link = root / "synth"
        root.mkdir(parents=True, exist_ok=True)
        if not link.exists():
            os.symlink(base_synth.resolve(), link)
        stages = stages[1:]
    t0 = time.perf_counter()
    for module in stages:
        _stage(module, overrides, cfg, build, run, log_dir / f"{point}.log")
    return {"point": point, "run": run, "root": str(root), "seconds": time.perf_counter() - t0}


def _current(module: str, overrides, cfg, build: Path, run) -> bool:
    """The stage is up to date for this point (checked here, without starting its process)."""
    import importlib

    from pipeline.stage import is_up_to_date, make_context

    stage = importlib.import_module(STAGE_OBJECTS[module]).STAGE
    pcfg = load_config(cfg.profile, cfg.material_name, list(overrides))
    return is_up_to_date(stage, make_context(stage, pcfg, build, run=run))


def _stage(module: str, overrides, cfg, build: Path, run, log_path: Path) -> None:
    if _current(module, overrides, cfg, build, run):
        with open(log_path, "a", encoding="utf-8") as f:
            f.write(f"{module}: up to date, skipped\n")
        return
    cmd = [sys.executable, "-m", module, "--material", cfg.material_name, "--profile", cfg.profile,
           "--build-dir", str(build)]
    if run:
        cmd += ["--run", run]
    for o in overrides:
        cmd += ["--set", o]
    with open(log_path, "a", encoding="utf-8") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        r = subprocess.run(cmd, cwd=REPO_ROOT, stdout=f, stderr=subprocess.STDOUT)
    if r.returncode != 0:
        tail = log_path.read_text(encoding="utf-8", errors="replace").strip().splitlines()[-3:]
        raise SweepError(f"sweep point {log_path.stem}: {module} failed (exit {r.returncode}): "
                         f"{' | '.join(tail)} (log: {log_path})")


# ------------------------------------------------------------------ measuring the points
def _net_inputs(root: Path, samples: int):
    """The dataset and the first `samples` test-pair samples (uv, wo, wi), cycled; each point
    maps the directions with its own lift."""
    from bench.backends import heldout_samples
    from pipeline.formats import dataset

    ds = dataset.load(root / "synth")
    uv, wo, wi = heldout_samples(ds.resolution, ds.heldout_wo, ds.heldout_wi)
    idx = np.arange(samples) % len(uv)
    return ds, uv[idx], wo[idx], wi[idx]


def _time(fn, warmup: int, repeats: int) -> dict:
    """bench.timing's measurement, with the fastest and slowest repeat."""
    t = time_per_million(fn, 1, warmup, repeats)
    return {"median_s": t["median_s"], "min_s": min(t["repeat_s"]), "max_s": max(t["repeat_s"])}


def measure(point: str, overrides, root: Path, inputs, bc) -> dict:
    """One point's figures; timings on the shared inputs (uv, h2, d2)."""
    from infer_cuda import emulator as emu
    from pipeline.reference import network_inputs

    _, uv, wo, wi = inputs
    n = len(uv)
    tr = read_json(root / "train" / "train.json")
    row = {"point": point, "overrides": " ".join(overrides) or "(default run)",
           "train_wall_s": tr.get("train_wall_s"), "train_samples": tr.get("samples"),
           "hidden": None, "hd_resolution": None, "quant": tr.get("quant")}
    cfg = load_config(bc["profile"], bc["material"], list(overrides))
    row.update(hidden=cfg.train.hidden, hd_resolution=cfg.train.hd_resolution,
               u_resolution=cfg.train.u_resolution or None,
               budget=cfg.train.samples_per_epoch * cfg.train.epochs)
    if _quant_none(overrides):
        from bench.backends import model_backend, predict_chunked
        from pipeline.formats import dataset
        from pipeline.metrics import batch_metrics

        ds = dataset.load(root / "synth")
        be = model_backend(root / "train", "fp32", "fp32")
        from bench.backends import heldout_samples
        huv, hwo, hwi = heldout_samples(ds.resolution, ds.heldout_wo, ds.heldout_wi)
        pred = predict_chunked(be, huv, hwo, hwi).reshape(ds.heldout_images.shape)
        m = batch_metrics(np.asarray(ds.heldout_images, np.float32), pred)
        from bench.backends import load_trained
        net = load_trained(root / "train").brevitas_model
        h2, d2 = network_inputs(wo, wi, ds.lift)
        k = min(n, bc["slow_samples"])
        t = _time(lambda: be.predict_net(uv[:k], h2[:k], d2[:k]), bc["warmup"], bc["repeats"])
        params = sum(int(p.numel()) for p in net.parameters())
        ms = 1e9 / k                 # seconds for k samples -> ms per million
        row.update(kind="fp32 network (torch)", psnr_db=m["mean_psnr"], ssim=m["mean_ssim"],
                   flip=m["mean_flip"], model_bytes=params * 4,
                   ms_per_million=t["median_s"] * ms, ms_min=t["min_s"] * ms,
                   ms_max=t["max_s"] * ms, timed_samples=k)
        return row
    res = read_json(root / "bench" / "results.json")
    be = {b["name"]: b for b in res["backends"]}
    ship = be[SHIPPED]
    em = emu.load(root / "export")
    h2, d2 = network_inputs(wo, wi, em.lift)
    t = _time(lambda: em.infer(uv, h2, d2), bc["warmup"], bc["repeats"])
    th = _time(lambda: em.infer(uv, h2, d2, "half"), bc["warmup"], bc["repeats"])
    ms = 1e9 / n                     # seconds for n samples -> ms per million
    row.update(kind="int8 (compiled emulator)", psnr_db=number(ship["mean_psnr"]), ssim=number(ship["mean_ssim"]),
               flip=number(ship["mean_flip"]), model_bytes=res.get("model_bytes"),
               ms_per_million=t["median_s"] * ms, ms_min=t["min_s"] * ms, ms_max=t["max_s"] * ms,
               timed_samples=n, half_psnr_db=number(be["emulator_half"]["mean_psnr"]) if "emulator_half" in be else None,
               half_ms_per_million=th["median_s"] * ms, isa=em.isa_used)
    if "cuda_fp32" in be and be["cuda_fp32"].get("timing_network"):
        row["kernel_ms_per_million"] = number(be["cuda_fp32"]["timing_network"].get("s_per_million", math.nan)) * 1e3
    return row


def baselines(root: Path) -> list[dict]:
    """Nearest and interpolated grid image from the default run's bench results."""
    res = read_json(root / "bench" / "results.json")
    out = []
    for b in res.get("baselines", []):
        out.append({"point": b["name"], "kind": b["label"], "psnr_db": number(b["mean_psnr"]),
                    "ssim": number(b["mean_ssim"]), "model_bytes": b.get("bytes"),
                    "ms_per_million": number(b["lookup"]["s_per_million"]) * 1e3,
                    "lookup": b["lookup"].get("source")})
    return out


# ------------------------------------------------------------------ plots
def bytes_psnr_png(rows: list[dict], base: list[dict], title: str) -> bytes:
    plt = plots.plt
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for group, marker in ((rows, "o"), (base, "s")):
        x = [r["model_bytes"] for r in group]
        y = [r["psnr_db"] for r in group]
        ax.scatter(x, y, marker=marker, s=40, zorder=3,
                   label="sweep points" if group is rows else "grid baselines (whole half-float grid)")
        for j, r in enumerate(group):
            ax.annotate(r["point"], (r["model_bytes"], r["psnr_db"]), textcoords="offset points",
                        xytext=(5, 4 if j % 2 == 0 else -11), fontsize=8)
    ax.axhline(plots.PAPER_QTP_PSNR_DB, ls=":", color="tab:red", label=f"paper QTP {plots.PAPER_QTP_PSNR_DB} dB")
    ax.set_xscale("log")
    ax.set_xlabel("bytes kept (log scale)")
    ax.set_ylabel("test PSNR dB (display)")
    plots._widen(ax, [r["psnr_db"] for r in rows + base] + [plots.PAPER_QTP_PSNR_DB], plots.MIN_SPAN["psnr_db"])
    ax.margins(x=0.2)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return plots.png_bytes(fig)


def training_psnr_png(curves: dict, finals: dict, title: str) -> bytes:
    """Validation PSNR over training wall time per point (log.csv), and each point's final test
    PSNR as a marker at its end."""
    plt = plots.plt
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    ys = []
    for name, rows in curves.items():
        pts = [(r["wall_s"], r["val_psnr"]) for r in rows if r.get("val_psnr") is not None]
        if not pts:
            continue
        x, y = zip(*pts)
        line, = ax.plot(x, y, "-", label=f"{name}: validation")
        ys += list(y)
        if name in finals and finals[name][1] is not None:
            ax.scatter([finals[name][0]], [finals[name][1]], color=line.get_color(), marker="*", s=90, zorder=3)
            ys.append(finals[name][1])
    ax.set_xlabel("training wall time (s)")
    ax.set_ylabel("PSNR dB (lines: validation pairs; stars: test pairs at the end)")
    plots._widen(ax, ys, plots.MIN_SPAN["psnr_db"])
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return plots.png_bytes(fig)


def front_points(rows: list[dict]) -> list[str]:
    t = [r["ms_per_million"] for r in rows]
    e = [-r["psnr_db"] for r in rows]
    return [rows[i]["point"] for i in plots.pareto_front(t, e)]


def markdown(doc: dict) -> str:
    pts = pd.DataFrame(doc["points"])
    cols = [c for c in ("point", "overrides", "kind", "psnr_db", "ssim", "flip", "half_psnr_db", "ms_per_million",
                        "ms_min", "ms_max", "half_ms_per_million", "model_bytes", "train_wall_s", "budget")
            if c in pts.columns]
    base = pd.DataFrame(doc["baselines"])
    lines = [f"# Sweep: {doc['material']} ({doc['profile']} profile, point set {doc['points_set']})", "",
             f"- {len(doc['points'])} points, each trained and evaluated on the same {doc['test_pairs']} test pairs; "
             f"overrides per point in the table.",
             f"- Time: {doc['timing']['what']}; {doc['timing']['samples']} samples, median of "
             f"{doc['timing']['repeats']} repeats (ms_min, ms_max: fastest and slowest), all points in one run.",
             "- PSNR, SSIM on display values; FLIP HDR on linear values; model_bytes: the export's planes and "
             "weights (the fp32 point: its float32 parameters).",
             f"- Pareto front (time against test PSNR): {', '.join(doc['pareto_front'])}.",
             f"- Paper: QTP {plots.PAPER_QTP_PSNR_DB} dB on its measured materials; 0.183 ms per 1080p frame on an "
             "RTX 4090 (a GPU figure: it is not drawn on a CPU time axis).",
             f"- Machine: {doc['machine'].get('cpu')}, {doc['machine'].get('cpu_count')} cores.", "",
             "## Points", "", tables.to_markdown(pts[cols]), "## Baselines (default run)", "",
             tables.to_markdown(base), "## Plots", "", "![time against PSNR](time_psnr.png)", "",
             "![bytes against PSNR](bytes_psnr.png)", "", "![training time against PSNR](training_psnr.png)", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    def body(argv) -> int:
        import argparse

        ap = argparse.ArgumentParser(prog="python -m bench.sweep", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
        ap.add_argument("--material", default=None)
        ap.add_argument("--profile", default="default")
        ap.add_argument("--set", dest="overrides", action="append", default=[],
                        help="section.key=value (sweep.points=large, sweep.workers=2, ...)")
        ap.add_argument("--build-dir", default=None)
        args = ap.parse_args(argv)
        cfg = load_config(args.profile, args.material, args.overrides, build_dir=args.build_dir)
        if any(not o.strip().startswith("sweep.") for o in args.overrides):
            raise SweepError("bench.sweep: --set takes sweep.* keys only; put other overrides in the points")
        pts = points_of(cfg)
        build = build_root(args.build_dir)
        out = material_root(build, cfg.profile, cfg.material_name) / "sweep"
        logs = out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        log.info(f"sweep {cfg.sweep.points}: {len(pts)} points for {cfg.material_name} ({cfg.profile}), "
                 f"{cfg.sweep.workers} at a time; logs in {logs}")
        # The default run first: the others link its dataset.
        order = sorted(pts, key=lambda p: bool(pts[p]))
        done = {}
        first = order[0]
        if not pts[first]:
            done[first] = run_point(first, pts[first], cfg, build, logs)
            log.info(f"sweep: {first} done ({done[first]['seconds']:.0f} s)")
            order = order[1:]
        else:
            _stage("synth", [], cfg, build, None, logs / "synth.log")
        with ThreadPoolExecutor(max_workers=cfg.sweep.workers) as pool:
            futures = {p: pool.submit(run_point, p, pts[p], cfg, build, logs) for p in order}
            for p, f in futures.items():
                done[p] = f.result()
                log.info(f"sweep: {p} done ({done[p]['seconds']:.0f} s)")

        base_root = material_root(build, cfg.profile, cfg.material_name)
        bc = {"warmup": cfg.bench.warmup, "repeats": cfg.bench.repeats, "slow_samples": cfg.bench.slow_samples,
              "profile": cfg.profile, "material": cfg.material_name}
        inputs = _net_inputs(base_root, int(cfg.bench.samples))
        rows = [measure(p, pts[p], Path(done[p]["root"]), inputs, bc) for p in pts]
        base = baselines(base_root) if (base_root / "bench" / "results.json").is_file() else []
        curves, finals = {}, {}
        from bench.stage import read_training_log
        for p in pts:
            curves[p] = read_training_log(Path(done[p]["root"]) / "train" / "log.csv")
        for r in rows:
            finals[r["point"]] = (r.get("train_wall_s"), r.get("psnr_db"))
        doc = {"material": cfg.material_name, "profile": cfg.profile, "points_set": cfg.sweep.points,
               "test_pairs": len(inputs[0].heldout_wo), "points": rows, "baselines": base,
               "pareto_front": front_points(rows),
               "timing": {"what": "compiled emulator (int8 points) or torch (fp32 point) from network inputs "
                                  "(uv, h2, d2), wall time", "samples": len(inputs[1]),
                          "repeats": cfg.bench.repeats, "warmup": cfg.bench.warmup},
               "runs": done, "machine": machine(), "versions": versions(), "commit": commit(),
               "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        series = [{"name": r["point"], "ms_per_million": r["ms_per_million"], "flip": number(r.get("flip", math.nan)),
                   "psnr_db": r["psnr_db"]} for r in rows]
        # The baselines on the same axes: their look-up time (numpy, whole images) and PSNR.
        series += [{"name": f"{b['point']} (grid look-up)", "ms_per_million": b["ms_per_million"], "flip": math.nan,
                    "psnr_db": b["psnr_db"]} for b in base]
        title = f"{cfg.material_name} ({cfg.profile}): sweep points"
        plots.write_png(out / "time_psnr.png", plots.pareto_png(series, title + ", time against error"))
        plots.write_png(out / "bytes_psnr.png", bytes_psnr_png(rows, base, title + ", size against error"))
        plots.write_png(out / "training_psnr.png", training_psnr_png(curves, finals, title + ", training"))
        tables.write_table(pd.DataFrame(rows), out / "points")
        write_json_atomic(out / "sweep.json", jsonable(doc))
        write_text_atomic(out / "sweep.md", markdown(doc))
        log.info(f"sweep: Pareto front {', '.join(doc['pareto_front'])}; {out / 'sweep.md'}")
        return 0

    return cli_main("bench.sweep", body, argv)


if __name__ == "__main__":
    sys.exit(main())
