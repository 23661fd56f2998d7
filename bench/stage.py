"""The bench stage: every backend on the held-out pairs (PSNR/SSIM/FLIP per image and mean),
time per million samples in one run, then results.json, tables, plots and the report."""
from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import numpy as np

from bench.results import RESULTS_VERSION, commit, jsonable, machine, versions
from bench.timing import time_per_million, timing_inputs
from pipeline.console import get_logger, progress
from pipeline.reference import network_inputs
from pipeline.io import write_json_atomic
from infer_cuda.stage import PRED_FILE
from pipeline.formats.dataset import MANIFEST
from pipeline.formats.export import MODEL_JSON
from pipeline.stage import Stage, StageContext, StageError, stage_files
from train.files import GRID_SAMPLE_SEED, LOG_FILE

log = get_logger("bench")

RESULTS = "results.json"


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
    from pipeline.formats import export as export_format

    return export_format.load(export_dir).lift


class BenchStage(Stage):
    """Benchmark of one material: quality and speed of every backend on the held-out pairs."""

    name = "bench"
    sections = ("bench", "infer")  # infer: the emulator implementation and dequant compared

    def inputs(self, ctx: StageContext) -> list[Path]:
        files = [ctx.dir("synth") / MANIFEST]
        files += stage_files(ctx.dir("train")) or [ctx.dir("train") / LOG_FILE]
        files += stage_files(ctx.dir("export")) or [ctx.dir("export") / MODEL_JSON]
        files.append(ctx.dir("infer") / PRED_FILE)
        return files

    def run(self, ctx: StageContext) -> None:
        from bench import report    # pandas and matplotlib: only when the bench runs

        results, images = run_benchmark(ctx)
        write_json_atomic(ctx.out / RESULTS, jsonable(results))
        report.write_material_report(ctx.out, results, images)


def run_benchmark(ctx: StageContext):
    """Measure everything; returns (results dict, {'ref','pred','pred_name'} for the figures)."""
    from bench import backends as bk     # torch: only when the bench runs
    from pipeline.formats import dataset
    from pipeline.metrics import batch_metrics

    cfg = ctx.cfg
    b = cfg.bench
    # A missing or corrupt export file stops the stage here, before torch and the dataset load.
    from pipeline.formats.export import load as load_export
    load_export(ctx.dir("export"))
    ds = dataset.load(ctx.dir("synth"))
    ref = np.asarray(ds.heldout_images, dtype=np.float32)
    k, r = ref.shape[0], int(ds.resolution)
    if k == 0:
        raise StageError(f"{ctx.dir('synth')}: the dataset has no held-out pairs "
                         f"(synth.heldout_pairs=0); nothing to benchmark")
    uv, wo, wi = bk.heldout_samples(r, ds.heldout_wo, ds.heldout_wi)
    backends = bk.make_backends(ctx.dir("train"), ctx.dir("export"), impl=cfg.infer.emulator,
                                dequant_cuda=cfg.infer.dequant, packing=cfg.infer.packing)
    runnable = [x for x in backends if x.predict is not None]
    # The shipped model: the integer contract with fp32 dequantization (what infer writes).
    shipped = "emulator_fp32" if any(x.name == "emulator_fp32" for x in runnable) else runnable[0].name

    entries, preds = {}, {}
    for be in progress(runnable, desc="bench quality", unit="backend"):
        t0 = time.perf_counter()
        pred = bk.predict_chunked(be, uv, wo, wi).reshape(k, r, r, 3)
        preds[be.name] = pred
        # HDR-FLIP costs ~0.2 s an image: computed for the shipped model only; the other
        # backends are the same network within rounding, reported by PSNR and SSIM.
        m = batch_metrics(ref, pred, flip=be.name == shipped)
        entries[be.name] = {"name": be.name, "label": be.label, "status": "ok", "skip": "", **m}
        log.info(f"{be.name}: PSNR {m['mean_psnr']:.2f} dB, SSIM {m['mean_ssim']:.4f}"
                 + (f", FLIP {m['mean_flip']:.4f}" if be.name == shipped else "")
                 + f" ({time.perf_counter() - t0:.1f} s)")

    # Timing: all backends in one run, warm-ups first, then repeats interleaved across backends
    # so that slow drift of the machine (turbo, other load) hits every backend alike. Two
    # measures: end to end from (uv, wo, wi), and from the network inputs (uv, h2, d2), the
    # kernel's work without the direction mapping (the only one the CUDA program reports).
    lift = read_lift(ctx.dir("export"))
    t_uv, t_wo, t_wi = timing_inputs(uv, wo, wi, b.samples)
    t_h2, t_d2 = network_inputs(t_wo, t_wi, lift)
    calls, n_of = {}, {}
    for be in runnable:
        if be.timed_net is not None:
            continue  # times itself (CUDA: a process per call, whose wall time is not the kernel's)
        # The torch simulations of the model run 20-100x slower than the emulator: they are
        # timed on bench.slow_samples of the same inputs (the repeats and spread still shown).
        n = min(b.samples, b.slow_samples) if be.name in bk.SLOW else b.samples
        n_of[be.name] = n
        calls[(be.name, "timing")] = lambda be=be, n=n: bk.predict_chunked(
            be, t_uv[:n], t_wo[:n], t_wi[:n])
        if be.predict_net is not None:
            calls[(be.name, "timing_network")] = lambda be=be, n=n: bk.predict_chunked(
                be, t_uv[:n], t_h2[:n], t_d2[:n], net=True)
    for _ in range(b.warmup):
        for fn in calls.values():
            fn()
    times = {key: [] for key in calls}
    for _ in progress(range(b.repeats), desc="bench timing", unit="repeat"):
        for key, fn in calls.items():
            times[key].append(time_per_million(fn, n_of[key[0]], warmup=0, repeats=1)["repeat_s"][0])
    for e in entries.values():
        e["timing"] = {"s_per_million": math.nan, "note": "not measured"}
    for (name, kind), ts in times.items():
        median = float(np.median(ts))
        entries[name][kind] = {"repeat_s": ts, "median_s": median, "samples": n_of[name],
                               "min_s": float(np.min(ts)), "max_s": float(np.max(ts)),
                               "s_per_million": median * 1e6 / n_of[name],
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

    infer = check_infer_predictions(ctx, ref, preds, entries)
    base_preds: dict = {}
    base = baseline_entries(ds, ref, base_preds)
    splits = split_psnr(ds, next(x for x in runnable if x.name == shipped), preds[shipped], ref)
    curve = read_training_log(ctx.dir("train") / LOG_FILE)
    ring = ring_split(ring_masks(*ds.squares("heldout"), ds.grid_so, ds.grid_si),
                      {"model": entries[shipped]["psnr"], **{x["name"]: x["psnr"] for x in base}})
    # The same split of the validation pairs, for the model alone: what choices cite.
    ring_val = (ring_split(ring_masks(*ds.squares("validation"), ds.grid_so, ds.grid_si),
                           {"model": splits["validation_per_pair"]})
                if "validation_per_pair" in splits else {})
    for part in RING_PARTS:
        r_ = ring[part]
        if r_["pairs"]:
            log.info(f"test pairs {part} ({r_['pairs']}): model {r_['model']['mean']:.2f} dB (worst "
                     f"{r_['model']['worst']:.2f}), interpolated {r_['interpolated']['mean']:.2f} "
                     f"(worst {r_['interpolated']['worst']:.2f})")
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
        "dataset": {"kind": ds.grid_kind, "training_pairs": ds.n_pairs,
                    "source": "measured" if ds.manifest.get("renderer", {}).get("name") == "import"
                    else "rendered"},
        "heldout": {"pairs": k, "resolution": r, "wo": np.asarray(ds.heldout_wo).tolist(),
                    "wi": np.asarray(ds.heldout_wi).tolist()},
        "timing": {"samples": b.samples, "warmup": b.warmup, "repeats": b.repeats,
                   "order": "warm-up of every backend, then repeats interleaved across backends",
                   "chunk": 1 << 18},
        "backends": rows,
        "baselines": base,
        "model_bytes": export_bytes(ctx.dir("export")),
        "splits": {"backend": shipped, **splits},
        "ring_split": ring,
        "ring_split_validation": ring_val,
        "infer_predictions": infer,
        "training_curve": [{"epoch": x.get("epoch"), "wall_s": x.get("wall_s"),
                            "val_psnr": x.get("val_psnr")} for x in curve],
    }
    images = {"ref": ref, "pred": preds[shipped], "pred_name": shipped, "baselines": base_preds}
    return results, images


def baseline_entries(ds, ref: np.ndarray, preds: dict | None = None) -> list[dict]:
    """The non-neural baselines on the test pairs: metrics, bytes they keep, lookup time (and
    each one's predicted images in `preds`, by name, for the report's panel)."""
    from bench import baselines
    from pipeline.metrics import batch_metrics

    so, si = ds.squares("heldout")
    out = []
    for name, (label, _) in baselines.BASELINES.items():
        pred, seconds = baselines.predict(ds, so, si, name)
        if preds is not None:
            preds[name] = pred
        m = batch_metrics(ref, pred, flip=False)
        out.append({"name": name, "label": label, **m, "bytes": baselines.grid_bytes(ds),
                    "lookup": {"seconds": seconds, "samples": int(pred[..., 0].size),
                               "s_per_million": seconds * 1e6 / max(1, pred[..., 0].size),
                               "source": "numpy, whole images from the in-memory grid cache"}})
        log.info(f"baseline {name}: PSNR {m['mean_psnr']:.2f} dB")
    return out


RING_PARTS = ("all", "within", "beyond")


def ring_masks(so, si, grid_so, grid_si) -> dict[str, np.ndarray]:
    """Pairs whose view and light both lie within the training directions' outer ring in
    square coordinates ('within': on the n×n grid every coordinate in [0.5/n, 1 - 0.5/n], where
    the grid interpolates), those where one of them lies beyond it, towards grazing ('beyond':
    there the grid only extrapolates; orthographic lift, n = 10: θ above 64°), and 'all'."""
    def inside(s, grid):
        lo, hi = np.min(grid, axis=0) - 1e-9, np.max(grid, axis=0) + 1e-9
        return np.all((np.asarray(s) >= lo) & (np.asarray(s) <= hi), axis=-1)

    within = inside(so, grid_so) & inside(si, grid_si)
    return {"all": np.ones(len(within), bool), "within": within, "beyond": ~within}


def psnr_summary(psnr) -> dict:
    """Mean, 10th percentile and worst of per-pair PSNRs, with the worst pair's index into
    the array given (NaN and -1 when empty)."""
    v = np.asarray(psnr, np.float64)
    if v.size == 0:
        return {"mean": math.nan, "p10": math.nan, "worst": math.nan, "worst_pair": -1}
    return {"mean": float(v.mean()), "p10": float(np.percentile(v, 10)), "worst": float(v.min()),
            "worst_pair": int(np.argmin(v))}


def ring_split(masks: dict, per_pair: dict[str, list]) -> dict:
    """{part: {"pairs": n, method: psnr_summary}} over ring_masks' parts; worst_pair is the
    index among all pairs."""
    out = {}
    for part, m in masks.items():
        idx = np.flatnonzero(m)
        row = {"pairs": int(idx.size)}
        for name, values in per_pair.items():
            summ = psnr_summary(np.asarray(values, np.float64)[idx])
            if summ["worst_pair"] >= 0:
                summ["worst_pair"] = int(idx[summ["worst_pair"]])
            row[name] = summ
        out[part] = row
    return out


def split_psnr(ds, backend, test_pred: np.ndarray, test_ref: np.ndarray) -> dict:
    """Display PSNR of the shipped model on the test pairs, the validation pairs and as many
    training pairs (a fixed sample): the gap between grid and off-grid pairs."""
    from bench import backends as bk
    from pipeline.metrics import display, psnr

    def pair_psnr(images, wo, wi, pred=None):
        images = np.asarray(images, np.float32)
        if pred is None:
            uv, w_o, w_i = bk.heldout_samples(ds.resolution, wo, wi)
            pred = bk.predict_chunked(backend, uv, w_o, w_i).reshape(images.shape)
        return [psnr(display(a), display(b)) for a, b in zip(images, pred)]

    def mean_psnr(*args):
        return float(np.mean(pair_psnr(*args)))

    k = len(test_ref)
    rng = np.random.default_rng(GRID_SAMPLE_SEED)
    pick = np.sort(rng.choice(ds.n_pairs, size=min(k, ds.n_pairs), replace=False))
    out = {"test": mean_psnr(test_ref, None, None, test_pred), "test_pairs": k,
           "grid": mean_psnr(ds.grid_images[pick], ds.grid_wo[pick], ds.grid_wi[pick]),
           "grid_pairs": int(len(pick))}
    v_images, v_wo, v_wi = ds.split("validation")
    if len(v_wo):
        per = pair_psnr(v_images, v_wo, v_wi)
        out.update(validation=float(np.mean(per)), validation_pairs=int(len(v_wo)),
                   validation_per_pair=[float(x) for x in per])
    out["grid_minus_test_db"] = out["grid"] - out["test"]
    return out


def export_bytes(export_dir: Path) -> int:
    """Bytes of the exported model's binary files (weights and planes)."""
    from pipeline.formats.export import PLANE_FILES, WEIGHTS_FILE

    return int(sum((Path(export_dir) / f).stat().st_size
                   for f in (WEIGHTS_FILE, *PLANE_FILES.values())))


def check_infer_predictions(ctx: StageContext, ref: np.ndarray, preds: dict,
                            entries: dict) -> dict:
    """Metrics of the infer stage's predictions on disk, and whether they are byte-identical to
    this run's emulator with the same dequant variant (docs/contract.md: identical bytes);
    identical predictions reuse that backend's metrics instead of computing them again."""
    from pipeline.metrics import batch_metrics
    path = ctx.dir("infer") / PRED_FILE
    pred = np.load(path, mmap_mode="r")
    if pred.size != ref.size:
        raise StageError(f"{path}: {pred.shape} predictions for held-out images {ref.shape}")
    pred = np.asarray(pred, dtype=np.float32).reshape(ref.shape)
    same_as = f"emulator_{ctx.cfg.infer.dequant}"
    identical = None
    if same_as in preds:
        identical = bool(np.array_equal(preds[same_as].view(np.uint32), pred.view(np.uint32)))
        if not identical:
            log.warning(f"{path}: predictions differ from this run's {same_as} backend")
    m = entries[same_as] if identical else batch_metrics(ref, pred)
    return {"path": str(path), "mean_psnr": m["mean_psnr"], "mean_ssim": m["mean_ssim"],
            "mean_flip": m["mean_flip"], "psnr": m["psnr"], "compared_with": same_as,
            "identical_bytes": identical}


STAGE = BenchStage()
