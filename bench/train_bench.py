"""Training-speed benchmark (`python -m bench.train_bench`): the straightforward Brevitas loop and
the fused loop (Brevitas scales, fused fake-quant op) side by side on one dataset, with the plain
fp32 network for reference; medians of repeats, their ratio, and the held-out PSNR each reaches
in the same wall time. Writes build/benchmarks/train.json."""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

from pipeline.config import REPO_ROOT, ConfigError, load_config
from pipeline.console import get_logger
from pipeline.io import write_json_atomic

LOOPS = ("brevitas", "fused", "fp32")


def _run(ds, tc, output_space: str, loop: str):
    from train.trainer import train

    if loop == "fp32":
        tc = dataclasses.replace(tc, quant="none")
        loop = "fused"  # unused for quant=none
    res = train(ds, tc, output_space, loop=loop, log_name="train_bench.run")
    return {"samples": res.samples, "wall_s": round(res.wall_s, 3),
            "samples_per_s": round(res.samples / res.wall_s, 1),
            "heldout_psnr": res.log[-1]["heldout_psnr"], "final_loss": res.log[-1]["loss"],
            "compiled": res.compiled}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.train_bench", description=__doc__)
    ap.add_argument("--material", default=None)
    ap.add_argument("--profile", default="default", help="profile whose synth dataset and train settings are used")
    ap.add_argument("--build-dir", default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=6, help="epochs of each timed run (one cosine period)")
    ap.add_argument("--batches-per-epoch", type=int, default=128)
    ap.add_argument("--out", default=str(REPO_ROOT / "build" / "benchmarks" / "train.json"))
    args = ap.parse_args(argv)
    log = get_logger("train_bench")
    try:
        cfg = load_config(args.profile, args.material)
    except ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        return e.exit_code
    from synth.dataset import DatasetError, load

    build = Path(args.build_dir) if args.build_dir else REPO_ROOT / "build"
    folder = build / cfg.profile / cfg.material_name / "synth"
    try:
        ds = load(folder)
    except DatasetError as e:
        log.error(f"{e} (run `make synth PROFILE={cfg.profile} MATERIAL={cfg.material_name}` first)")
        return 1
    b = cfg.train.batch_size
    tc = dataclasses.replace(cfg.train, epochs=args.epochs, restart_first=args.epochs,
                             samples_per_epoch=args.batches_per_epoch * b, eval_every=args.epochs)
    out_space = cfg.material.output_space
    log.info(f"{cfg.material_name}: {args.repeats} repeats x {LOOPS}, {args.epochs} epochs x "
             f"{args.batches_per_epoch} batches of {b}, {tc.threads} threads")
    runs = {k: [] for k in LOOPS}
    t0 = time.perf_counter()
    for r in range(args.repeats):
        for loop in LOOPS:          # interleaved, so a change in machine load hits every loop
            runs[loop].append(_run(ds, tc, out_space, loop))
            log.info(f"repeat {r + 1} {loop}: {runs[loop][-1]['samples_per_s'] / 1e3:.0f} k samples/s, "
                     f"PSNR {runs[loop][-1]['heldout_psnr']} dB")
    med = {k: statistics.median(x["samples_per_s"] for x in v) for k, v in runs.items()}
    ratio = med["fused"] / med["brevitas"]
    # Equal wall time: the fused loop gets the samples it can process in the Brevitas loop's
    # median wall time (same schedule shape, more batches per epoch), then both PSNRs compare.
    bre_wall = statistics.median(x["wall_s"] for x in runs["brevitas"])
    bre_run = sorted(runs["brevitas"], key=lambda x: x["wall_s"])[len(runs["brevitas"]) // 2]
    per_epoch = max(1, int(args.batches_per_epoch * ratio))
    tc_eq = dataclasses.replace(tc, samples_per_epoch=per_epoch * b)
    eq = _run(ds, tc_eq, out_space, "fused")
    result = {
        "benchmark": "train", "material": cfg.material_name, "profile": cfg.profile,
        "dataset": str(folder), "dataset_hash": ds.hash, "resolution": ds.resolution,
        "settings": {"batch_size": b, "epochs": args.epochs,
                     "batches_per_epoch": args.batches_per_epoch, "threads": tc.threads,
                     "repeats": args.repeats, "lr_max": tc.lr_max, "lr_min": tc.lr_min},
        "runs": runs,
        "median_samples_per_s": med,
        "speed_ratio_fused_over_brevitas": round(ratio, 3),
        "speed_ratio_fp32_over_brevitas": round(med["fp32"] / med["brevitas"], 3),
        "equal_samples_psnr": {k: statistics.median(x["heldout_psnr"] for x in v) for k, v in runs.items()},
        "equal_wall_time": {
            "brevitas": {"wall_s": bre_run["wall_s"], "samples": bre_run["samples"],
                         "heldout_psnr": bre_run["heldout_psnr"]},
            "fused": {"wall_s": eq["wall_s"], "samples": eq["samples"],
                      "heldout_psnr": eq["heldout_psnr"]},
            "psnr_gain_db": round(eq["heldout_psnr"] - bre_run["heldout_psnr"], 4),
            "target_wall_s": bre_wall},
        "heldout_pairs": min(tc.eval_pairs, int(ds.heldout_images.shape[0])),
        "fused_compiled": runs["fused"][0]["compiled"],
        "bench_wall_s": round(time.perf_counter() - t0, 1),
    }
    from bench.results import commit, machine, versions
    result.update(machine=machine(), versions=versions(), commit=commit())
    write_json_atomic(args.out, result)
    log.info(f"fused / Brevitas: {ratio:.2f}x samples/s; equal wall time "
             f"({bre_wall:.1f} s): Brevitas {bre_run['heldout_psnr']} dB, fused {eq['heldout_psnr']} dB "
             f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
