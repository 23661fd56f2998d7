"""Training-speed benchmark (`python -m bench.train_bench`): the straightforward Brevitas loop
(Brevitas modules, F.grid_sample, autograd) and the fused loop (train/fastpath.py: native plane
fetch, fused fake-quant, and past Brevitas's statistics steps one native call for the MLP, its
loss and gradients) side by side on one dataset, with the plain fp32 network for reference:
medians of repeats, their ratio, the held-out PSNR each reaches in the same wall time, and a
per-step profile of where each loop spends its time. Writes <build>/benchmarks/train.json and
train.md. On the smoke profile the sizes default to a few seconds' worth (a check that it runs,
not a measurement)."""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

from bench.results import jsonable, output_json, sized
from pipeline.config import load_config
from pipeline.console import get_logger
from pipeline.io import write_json_atomic, write_text_atomic

LOOPS = ("brevitas", "fused", "fp32")
PHASES = ("batch", "forward", "backward", "finite_check", "optimizer")


def mlp_macs_per_sample(hidden: int, inputs: int = 24, outputs: int = 3) -> int:
    """Multiply-adds of one forward pass of the MLP [inputs] -> H -> H -> H -> outputs."""
    return inputs * hidden + 2 * hidden * hidden + hidden * outputs


def gemm_rate(repeats: int = 5) -> dict:
    """This machine's fp32 GEMM rate on one thread (torch.mm, the library's best kernel), at a
    large square size and at the training step's shapes (a [16384, 32] x [32, 32] product):
    GFLOP/s of the median of `repeats`, 2 FLOP per multiply-add."""
    import torch

    torch.set_num_threads(1)
    out = {}
    for name, (m, k, n) in {"square_1024": (1024, 1024, 1024), "step_16384x32x32": (16384, 32, 32)}.items():
        a, b = torch.randn(m, k), torch.randn(k, n)
        reps = max(1, int(2e9 // (2 * m * k * n)))
        torch.mm(a, b)
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(reps):
                torch.mm(a, b)
            ts.append((time.perf_counter() - t0) / reps)
        out[name] = {"gflop_s": 2 * m * k * n / statistics.median(ts) / 1e9,
                     "spread_gflop_s": [2 * m * k * n / max(ts) / 1e9, 2 * m * k * n / min(ts) / 1e9]}
    return out


def _profile_steps(ds, tc, output_space: str, loop: str, steps: int, warm: int) -> dict:
    """Median milliseconds per training step and phase, for `steps` steps after `warm`
    untimed ones (warm >= 300 puts an int8 model past Brevitas's statistics phase). The same
    calls as train.trainer.train (its setup_training included), timed one phase at a time."""
    import torch

    from train.data import TrainSamples
    from train.fastpath import LOSS_SPACES, NATIVE
    from train.trainer import grads_finite, setup_training

    if loop == "fp32":
        tc = dataclasses.replace(tc, quant="none")
    mode = "fp32" if loop == "fp32" else loop
    # torch's own ops stay on one thread: on 2 shared cores its OpenMP barriers stall when
    # another process holds a core (measured 4x slower); the native step splits its batch.
    torch.set_num_threads(1)
    NATIVE.threads = int(tc.threads)
    loss_space = LOSS_SPACES[(tc.loss, output_space)]
    samples = TrainSamples(ds, output_space, loss_space, tc.interp, tc.mirror_share,
                           tc.interp_cosine, tc.edge_share, tc.interp_within_ring)
    model, opt = setup_training(ds, tc, mode)
    params = [p for g in opt.param_groups for p in g["params"]]
    gen = torch.Generator().manual_seed(tc.seed)
    times = {k: [] for k in PHASES}
    model.train()
    for it in range(warm + steps):
        t = [time.perf_counter()]
        uv, hs, dd, target = samples.batch(gen, tc.batch_size)
        t.append(time.perf_counter())
        loss = model.l1_loss(uv, hs, dd, target, mode=mode, loss_space=loss_space)
        t.append(time.perf_counter())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t.append(time.perf_counter())
        grads_finite(params)
        t.append(time.perf_counter())
        opt.step()
        t.append(time.perf_counter())
        if it >= warm:
            for k, a, b in zip(PHASES, t[:-1], t[1:]):
                times[k].append((b - a) * 1e3)
    med = {k: round(statistics.median(v), 3) for k, v in times.items()}
    totals = [sum(x) for x in zip(*times.values())]
    med["total"] = round(statistics.median(totals), 3)
    return med


def _run(ds, tc, output_space: str, loop: str):
    from train.trainer import train

    if loop == "fp32":
        tc = dataclasses.replace(tc, quant="none")
        loop = "fused"  # unused for quant=none
    res = train(ds, tc, output_space, loop=loop, log_name="train_bench.run")
    return {"samples": res.samples, "wall_s": round(res.wall_s, 3),
            "samples_per_s": round(res.samples / res.wall_s, 1),
            "val_psnr": res.log[-1]["val_psnr"], "final_loss": res.log[-1]["loss"],
            "compiled": res.compiled, "native": res.native}


def main(argv=None) -> int:
    from pipeline.stage import cli_main

    return cli_main("train_bench", _main, argv)


def _main(argv) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.train_bench", description=__doc__)
    ap.add_argument("--material", default=None)
    ap.add_argument("--profile", default="default", help="profile whose synth dataset and train settings are used")
    ap.add_argument("--build-dir", default=None, help="output root (default: $BTF_BUILD, else build/)")
    ap.add_argument("--repeats", type=int, default=None, help="default 3 (smoke: 2)")
    ap.add_argument("--epochs", type=int, default=None,
                    help="epochs of each timed run (one cosine period); default 6 (smoke: 1)")
    ap.add_argument("--batches-per-epoch", type=int, default=None, help="default 128 (smoke: 4)")
    ap.add_argument("--profile-steps", type=int, default=None,
                    help="timed steps per loop and phase in the per-step profile (0: none); "
                         "default 40 (smoke: 0, its 300 warm-up steps per loop take a minute)")
    ap.add_argument("--out", default=None, help="JSON path (default <build>/benchmarks/train.json)")
    args = ap.parse_args(argv)
    sized(args, {"repeats": (3, 2), "epochs": (6, 1), "batches_per_epoch": (128, 4),
                 "profile_steps": (40, 0)})
    log = get_logger("train_bench")
    cfg = load_config(args.profile, args.material, build_dir=args.build_dir)
    from pipeline.formats.dataset import load
    from pipeline.stage import build_root

    args.out = output_json(args, "train")
    folder = build_root(args.build_dir) / cfg.profile / cfg.material_name / "synth"
    ds = load(folder)           # a missing or broken dataset: one line naming it (cli_main)
    b = cfg.train.batch_size
    # qat_start 0: each loop's own steps from the first epoch (a material that pretrains its
    # float network would otherwise time fp32 steps under the int8 loops' names).
    tc = dataclasses.replace(cfg.train, epochs=args.epochs, restart_first=args.epochs,
                             samples_per_epoch=args.batches_per_epoch * b, eval_every=args.epochs,
                             qat_start=0.0)
    out_space = cfg.material.output_space
    log.info(f"{cfg.material_name}: {args.repeats} repeats x {LOOPS}, {args.epochs} epochs x "
             f"{args.batches_per_epoch} batches of {b}, {tc.threads} threads")
    runs = {k: [] for k in LOOPS}
    t0 = time.perf_counter()
    for r in range(args.repeats):
        for loop in LOOPS:          # interleaved, so a change in machine load hits every loop
            runs[loop].append(_run(ds, tc, out_space, loop))
            log.info(f"repeat {r + 1} {loop}: {runs[loop][-1]['samples_per_s'] / 1e3:.0f} k samples/s, "
                     f"PSNR {runs[loop][-1]['val_psnr']} dB")
    med = {k: statistics.median(x["samples_per_s"] for x in v) for k, v in runs.items()}
    ratio = med["fused"] / med["brevitas"]
    # Equal wall time: the fused loop gets the samples it can process in the Brevitas loop's
    # median wall time (same schedule shape, more batches per epoch), then both PSNRs compare.
    bre_wall = statistics.median(x["wall_s"] for x in runs["brevitas"])
    bre_run = sorted(runs["brevitas"], key=lambda x: x["wall_s"])[len(runs["brevitas"]) // 2]
    per_epoch = max(1, int(args.batches_per_epoch * ratio))
    tc_eq = dataclasses.replace(tc, samples_per_epoch=per_epoch * b)
    eq = _run(ds, tc_eq, out_space, "fused")
    profile = {}
    if args.profile_steps > 0:
        # Statistics phase (first 300 steps: the scales come from a percentile of each batch, so
        # the fused loop runs its torch-op path) and learned phase (native MLP step) apart.
        for name, loop, warm in (("brevitas", "brevitas", 300), ("fused_statistics_phase", "fused", 10),
                                 ("fused", "fused", 300), ("fp32", "fp32", 10)):
            profile[name] = _profile_steps(ds, tc, out_space, loop, args.profile_steps, warm)
            log.info(f"profile {name}: " + ", ".join(f"{k} {v:.2f}" for k, v in profile[name].items()) + " ms/step")
    # The native step against this machine's fp32 GEMM rate: useful FLOP of the MLP's forward
    # and backward (3 passes of its multiply-adds: forward, gradient of the inputs, gradient
    # of the weights) per sample, at the fused loop's median 'forward' phase (the native call)
    # and at its whole step.
    gemm = gemm_rate()
    roof = {}
    if "fused" in profile:
        flop = 2 * 3 * mlp_macs_per_sample(tc.hidden) * b
        step_gflop = {"native_mlp_call": flop / (profile["fused"]["forward"] * 1e-3) / 1e9,
                      "whole_step": flop / (profile["fused"]["total"] * 1e-3) / 1e9}
        roof = {"flop_per_step": flop, "gemm": gemm, "step_gflop_s": step_gflop,
                "fraction_of_square_gemm": {k: v / gemm["square_1024"]["gflop_s"]
                                            for k, v in step_gflop.items()},
                "native_threads": tc.threads,
                "note": "one thread for torch.mm; the native step runs train.threads threads"}
        log.info(f"native MLP call {step_gflop['native_mlp_call']:.1f} GFLOP/s, whole step "
                 f"{step_gflop['whole_step']:.1f}, against torch.mm at "
                 f"{gemm['square_1024']['gflop_s']:.1f} GFLOP/s (1024³, one thread)")
    result = {
        "benchmark": "train", "material": cfg.material_name, "profile": cfg.profile,
        "gemm_roofline": roof,
        "dataset": str(folder), "dataset_hash": ds.hash, "resolution": ds.resolution,
        "settings": {"batch_size": b, "epochs": args.epochs,
                     "batches_per_epoch": args.batches_per_epoch, "threads": tc.threads,
                     "repeats": args.repeats, "lr_max": tc.lr_max, "lr_min": tc.lr_min},
        "runs": runs,
        "median_samples_per_s": med,
        "speed_ratio_fused_over_brevitas": round(ratio, 3),
        "speed_ratio_fp32_over_brevitas": round(med["fp32"] / med["brevitas"], 3),
        "equal_samples_psnr": {k: statistics.median(x["val_psnr"] for x in v) for k, v in runs.items()},
        "equal_wall_time": {
            "brevitas": {"wall_s": bre_run["wall_s"], "samples": bre_run["samples"],
                         "val_psnr": bre_run["val_psnr"]},
            "fused": {"wall_s": eq["wall_s"], "samples": eq["samples"],
                      "val_psnr": eq["val_psnr"]},
            "psnr_gain_db": round(eq["val_psnr"] - bre_run["val_psnr"], 4),
            "target_wall_s": bre_wall},
        "heldout_pairs": min(tc.eval_pairs, int(ds.heldout_images.shape[0])),
        "fused_compiled": runs["fused"][0]["compiled"],
        "fused_native": runs["fused"][0]["native"],
        "step_profile_ms": profile,
        "step_profile_note": ("median ms per step and phase; 'forward' is features + MLP + loss "
                              "(for the fused loop past the statistics steps it also computes the "
                              "MLP's gradients, natively), 'backward' is autograd's pass"),
        "bench_wall_s": round(time.perf_counter() - t0, 1),
    }
    from bench.results import commit, machine, versions
    result.update(machine=machine(), versions=versions(), **commit())
    write_json_atomic(args.out, jsonable(result))
    write_text_atomic(args.out.with_suffix(".md"), markdown(result))
    log.info(f"fused / Brevitas: {ratio:.2f}x samples/s; equal wall time "
             f"({bre_wall:.1f} s): Brevitas {bre_run['val_psnr']} dB, fused {eq['val_psnr']} dB "
             f"-> {args.out} and {args.out.with_suffix('.md').name}")
    return 0


def markdown(result: dict) -> str:
    """train.md: per loop the median samples/s of the repeats, their spread and the ratio to
    the Brevitas loop, the validation PSNR at equal samples and at equal wall time, and the
    per-step profile."""
    import pandas as pd

    from bench import tables

    med = result["median_samples_per_s"]
    rows = [{"loop": k, "median_k_samples_per_s": med[k] / 1e3,
             "spread_k_samples_per_s": tables.spread([x["samples_per_s"] / 1e3 for x in v]),
             "ratio_vs_brevitas": med[k] / med["brevitas"],
             "val_psnr_db_equal_samples": result["equal_samples_psnr"][k]}
            for k, v in result["runs"].items()]
    eq = result["equal_wall_time"]
    wall = [{"loop": k, "wall_s": eq[k]["wall_s"], "samples": eq[k]["samples"],
             "val_psnr_db": eq[k]["val_psnr"]} for k in ("brevitas", "fused")]
    sections = [("Training throughput (wall time, repeats interleaved)", pd.DataFrame(rows)),
                ("Equal wall time", pd.DataFrame(wall))]
    if result["step_profile_ms"]:
        prof = pd.DataFrame([{"loop": k, **v} for k, v in result["step_profile_ms"].items()])
        sections.append(("Milliseconds per step and phase (median)", prof))
    roof = result.get("gemm_roofline") or {}
    if roof:
        g = roof["gemm"]
        rows = [{"what": "torch.mm 1024x1024x1024, one thread", "gflop_s": g["square_1024"]["gflop_s"],
                 "fraction_of_gemm": 1.0},
                {"what": "torch.mm 16384x32 by 32x32 (the step's shape), one thread",
                 "gflop_s": g["step_16384x32x32"]["gflop_s"],
                 "fraction_of_gemm": g["step_16384x32x32"]["gflop_s"] / g["square_1024"]["gflop_s"]}]
        rows += [{"what": f"fused loop, {k.replace('_', ' ')} ({roof['native_threads']} native thread(s))",
                  "gflop_s": v, "fraction_of_gemm": roof["fraction_of_square_gemm"][k]}
                 for k, v in roof["step_gflop_s"].items()]
        sections.append(("The step against this machine's fp32 GEMM (useful FLOP: forward and "
                         "both backward products of the MLP)", pd.DataFrame(rows)))
    s = result["settings"]
    notes = [f"{result['material']}, batch {s['batch_size']}, {s['epochs']} epochs x "
             f"{s['batches_per_epoch']} batches per run, {s['repeats']} repeats, "
             f"{s['threads']} native thread(s); native kernels: {result['fused_native']}.",
             result["step_profile_note"]]
    return tables.benchmark_markdown("Training benchmark (make benchmarks)", result, sections, notes)


if __name__ == "__main__":
    sys.exit(main())
