"""The bench stage: every backend on the held-out pairs (PSNR/SSIM/FLIP per image and mean),
time per million samples in one run, then results.json, tables, plots and the report."""
from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import numpy as np

from bench import backends as bk
from bench import report
from bench.metrics import batch_metrics
from bench.results import RESULTS_VERSION, commit, jsonable, machine, versions
from bench.timing import time_per_million, timing_inputs
from pipeline.console import get_logger, progress
from pipeline.io import TMP_PREFIX, write_json_atomic
from pipeline.stage import RESOLVED_CONFIG, STAMP, Stage, StageContext, StageError

log = get_logger("bench")

PRED_HELDOUT = "pred_heldout.f32.npy"
RESULTS = "results.json"
_SKIP_NAMES = {STAMP, RESOLVED_CONFIG}


def stage_files(folder: Path) -> list[Path]:
    """The files another stage left in its folder (its stamp, resolved config and temporaries
    excluded), sorted; the folder's stamp-less state is caught by the runner naming the file."""
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.name not in _SKIP_NAMES
                  and not p.name.startswith(TMP_PREFIX) and "__pycache__" not in p.parts)


def read_training_log(path: Path) -> list[dict]:
    """Rows of train/log.csv as numbers; an empty val_psnr cell (no evaluation that epoch)
    becomes None."""
    if not path.is_file():
        raise StageError(f"{path}: training log missing; run make train")
    rows = []
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        need = {"epoch", "wall_s", "val_psnr"}
        if not need <= set(reader.fieldnames or ()):
            raise StageError(f"{path}: columns {reader.fieldnames}, need {sorted(need)}")
        for r in reader:
            out = {}
            for k, v in r.items():
                try:
                    out[k] = float(v) if v not in ("", None) else None
                except ValueError:
                    out[k] = v
            rows.append(out)
    return rows


def read_lift(export_dir: Path) -> str:
    """The hemisphere lift the export records (model.json), for the network inputs."""
    from train import export_format

    return export_format.load(export_dir).lift


class BenchStage(Stage):
    """Benchmark of one material: quality and speed of every backend on the held-out pairs."""

    name = "bench"
    sections = ("bench", "infer")  # infer: the emulator implementation and dequant compared

    def inputs(self, ctx: StageContext) -> list[Path]:
        files = [ctx.dir("synth") / "manifest.json"]
        files += stage_files(ctx.dir("train")) or [ctx.dir("train") / "log.csv"]
        files += stage_files(ctx.dir("export")) or [ctx.dir("export") / "model.json"]
        files.append(ctx.dir("infer") / PRED_HELDOUT)
        return files

    def run(self, ctx: StageContext) -> None:
        results, images = run_benchmark(ctx)
        write_json_atomic(ctx.out / RESULTS, jsonable(results))
        report.write_material_report(ctx.out, results, images)


def run_benchmark(ctx: StageContext):
    """Measure everything; returns (results dict, {'ref','pred','pred_name'} for the figures)."""
    from synth import dataset

    cfg = ctx.cfg
    b = cfg.bench
    ds = dataset.load(ctx.dir("synth"))
    ref = np.asarray(ds.heldout_images, dtype=np.float32)
    k, r = ref.shape[0], int(ds.resolution)
    if k == 0:
        raise StageError(f"{ctx.dir('synth')}: the dataset has no held-out pairs "
                         f"(synth.heldout_pairs=0); nothing to benchmark")
    uv, wo, wi = bk.heldout_samples(r, ds.heldout_wo, ds.heldout_wi)
    backends = bk.make_backends(ctx.dir("train"), ctx.dir("export"), impl=cfg.infer.emulator,
                                dequant_cuda=cfg.infer.dequant)
    runnable = [x for x in backends if x.predict is not None]

    entries, preds = {}, {}
    for be in progress(runnable, desc="bench quality", unit="backend"):
        t0 = time.perf_counter()
        pred = bk.predict_chunked(be, uv, wo, wi).reshape(k, r, r, 3)
        preds[be.name] = pred
        m = batch_metrics(ref, pred)
        entries[be.name] = {"name": be.name, "label": be.label, "status": "ok", "skip": "", **m}
        log.info(f"{be.name}: PSNR {m['mean_psnr']:.2f} dB, SSIM {m['mean_ssim']:.4f}, "
                 f"FLIP {m['mean_flip']:.4f} ({time.perf_counter() - t0:.1f} s)")

    # Timing: all backends in one run, warm-ups first, then repeats interleaved across backends
    # so that slow drift of the machine (turbo, other load) hits every backend alike. Two
    # measures: end to end from (uv, wo, wi), and from the network inputs (uv, h2, d2), the
    # kernel's work without the direction mapping (the only one the CUDA program reports).
    lift = read_lift(ctx.dir("export"))
    t_uv, t_wo, t_wi = timing_inputs(uv, wo, wi, b.samples)
    t_h2, t_d2 = bk.network_inputs(lift, t_wo, t_wi)
    calls = {}
    for be in runnable:
        if be.timed_net is not None:
            continue  # times itself (CUDA: a process per call, whose wall time is not the kernel's)
        calls[(be.name, "timing")] = lambda be=be: bk.predict_chunked(be, t_uv, t_wo, t_wi)
        if be.predict_net is not None:
            calls[(be.name, "timing_network")] = lambda be=be: bk.predict_chunked(
                be, t_uv, t_h2, t_d2, net=True)
    for _ in range(b.warmup):
        for fn in calls.values():
            fn()
    times = {key: [] for key in calls}
    for _ in progress(range(b.repeats), desc="bench timing", unit="repeat"):
        for key, fn in calls.items():
            times[key].append(time_per_million(fn, b.samples, warmup=0, repeats=1)["repeat_s"][0])
    for e in entries.values():
        e["timing"] = {"s_per_million": math.nan, "note": "not measured"}
    for (name, kind), ts in times.items():
        median = float(np.median(ts))
        entries[name][kind] = {"repeat_s": ts, "median_s": median, "samples": b.samples,
                               "s_per_million": median * 1e6 / b.samples,
                               "source": "perf_counter around the call, inputs in host memory"}
    for be in runnable:
        if be.timed_net is not None:
            entries[be.name]["timing_network"] = be.timed_net(t_uv, t_h2, t_d2, b.warmup, b.repeats)
    for name, e in entries.items():
        log.info(f"{name}: {e['timing']['s_per_million'] * 1e3:.1f} ms per million samples end to "
                 f"end, {e.get('timing_network', {}).get('s_per_million', math.nan) * 1e3:.1f} "
                 f"from network inputs")

    rows = []
    for be in backends:
        if be.name in entries:
            rows.append(entries[be.name])
        else:
            rows.append({"name": be.name, "label": be.label, "status": "skipped", "skip": be.skip,
                         "timing": {}})

    infer = check_infer_predictions(ctx, ref, preds)
    curve = read_training_log(ctx.dir("train") / "log.csv")
    results = {
        "version": RESULTS_VERSION,
        "material": cfg.material_name,
        "profile": cfg.profile,
        "output_space": cfg.material.output_space,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine(),
        "versions": versions(),
        "commit": commit(),
        "config": {"bench": cfg.section_dict("bench"), "infer": cfg.section_dict("infer")},
        "dataset_hash": ds.hash,
        "heldout": {"pairs": k, "resolution": r, "wo": np.asarray(ds.heldout_wo).tolist(),
                    "wi": np.asarray(ds.heldout_wi).tolist()},
        "timing": {"samples": b.samples, "warmup": b.warmup, "repeats": b.repeats,
                   "order": "warm-up of every backend, then repeats interleaved across backends",
                   "chunk": 1 << 18},
        "backends": rows,
        "infer_predictions": infer,
        "training_curve": [{"epoch": x.get("epoch"), "wall_s": x.get("wall_s"),
                            "val_psnr": x.get("val_psnr")} for x in curve],
    }
    shown = "emulator_fp32" if "emulator_fp32" in preds else next(iter(preds))
    images = {"ref": ref, "pred": preds[shown], "pred_name": shown}
    return results, images


def check_infer_predictions(ctx: StageContext, ref: np.ndarray, preds: dict) -> dict:
    """Metrics of the infer stage's predictions on disk, and whether they are byte-identical to
    this run's emulator with the same dequant variant (DESIGN §4: identical bytes)."""
    path = ctx.dir("infer") / PRED_HELDOUT
    pred = np.load(path, mmap_mode="r")
    if pred.size != ref.size:
        raise StageError(f"{path}: {pred.shape} predictions for held-out images {ref.shape}")
    pred = np.asarray(pred, dtype=np.float32).reshape(ref.shape)
    m = batch_metrics(ref, pred)
    same_as = f"emulator_{ctx.cfg.infer.dequant}"
    identical = None
    if same_as in preds:
        identical = bool(np.array_equal(preds[same_as].view(np.uint32), pred.view(np.uint32)))
        if not identical:
            log.warning(f"{path}: predictions differ from this run's {same_as} backend")
    return {"path": str(path), "mean_psnr": m["mean_psnr"], "mean_ssim": m["mean_ssim"],
            "mean_flip": m["mean_flip"], "psnr": m["psnr"], "compared_with": same_as,
            "identical_bytes": identical}


STAGE = BenchStage()
