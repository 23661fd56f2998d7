"""Int8 QAT against the same network trained in fp32 on the same samples, per material: held-out
PSNR/SSIM/FLIP of both and the gap (issue: int8 within 0.5 dB of fp32).

`python -m bench.quant_vs_fp32 --profile default --materials leather metal` trains what is
missing through the stages themselves (the int8 model in build/<profile>/<m>/train, the fp32 one
with --set train.quant=none in build/quant_vs_fp32/<profile>/<m>/train, sharing the dataset),
then evaluates every held-out pair -> build/benchmarks/quant_vs_fp32.json.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from pipeline.config import REPO_ROOT, load_config


def _stage(module: str, material: str, profile: str, build: Path, *sets: str) -> float:
    cmd = [sys.executable, "-m", module, "--material", material, "--profile", profile,
           "--build-dir", str(build)]
    for s in sets:
        cmd += ["--set", s]
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=REPO_ROOT, check=True)
    return time.perf_counter() - t0


def _heldout_metrics(train_dir: Path, dataset, mode: str) -> dict:
    from bench.backends import _model_backend, heldout_samples, predict_chunked
    from bench.metrics import batch_metrics

    backend = _model_backend(train_dir, mode, "fake_quant" if mode == "fake_quant" else "fp32")
    uv, wo, wi = heldout_samples(dataset.resolution, dataset.heldout_wo, dataset.heldout_wi)
    pred = predict_chunked(backend, uv, wo, wi).reshape(dataset.heldout_images.shape)
    m = batch_metrics(np.asarray(dataset.heldout_images, np.float32), pred)
    return {k: m[k] for k in ("mean_psnr", "mean_ssim", "mean_flip")}


def main(argv=None) -> int:
    from bench.results import commit, jsonable, machine, versions
    from pipeline.io import write_json_atomic
    from synth.dataset import load as load_dataset

    ap = argparse.ArgumentParser(prog="python -m bench.quant_vs_fp32", description=__doc__)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--materials", nargs="+", default=None,
                    help="materials (default: every material of config.yaml)")
    ap.add_argument("--build-dir", default=str(REPO_ROOT / "build"))
    ap.add_argument("--out", default=str(REPO_ROOT / "build" / "benchmarks" / "quant_vs_fp32.json"))
    args = ap.parse_args(argv)
    build = Path(args.build_dir)
    fp32_build = build / "quant_vs_fp32"
    materials = args.materials or list(load_config(args.profile).materials)
    rows = {}
    for m in materials:
        seconds = {"synth": _stage("synth", m, args.profile, build),
                   "train_int8": _stage("train", m, args.profile, build)}
        synth_dir = build / args.profile / m / "synth"
        link = fp32_build / args.profile / m / "synth"
        link.parent.mkdir(parents=True, exist_ok=True)
        if not link.exists():
            os.symlink(synth_dir.resolve(), link)
        seconds["train_fp32"] = _stage("train", m, args.profile, fp32_build, "train.quant=none")
        ds = load_dataset(synth_dir)
        q = _heldout_metrics(build / args.profile / m / "train", ds, "fake_quant")
        f = _heldout_metrics(fp32_build / args.profile / m / "train", ds, "fp32")
        rows[m] = {"int8": q, "fp32": f, "gap_db": f["mean_psnr"] - q["mean_psnr"],
                   "within_0_5_db": bool(f["mean_psnr"] - q["mean_psnr"] <= 0.5),
                   "heldout_pairs": int(ds.heldout_images.shape[0]),
                   "stage_seconds_incl_skips": seconds}
        print(f"{m}: int8 {q['mean_psnr']:.2f} dB, fp32 {f['mean_psnr']:.2f} dB, "
              f"gap {rows[m]['gap_db']:+.2f} dB", flush=True)
    write_json_atomic(args.out, jsonable({"profile": args.profile, "materials": rows,
                                          "machine": machine(), "versions": versions(),
                                          **commit()}))
    print(f"wrote {args.out}")
    return 0 if all(r["within_0_5_db"] for r in rows.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
