"""Helpers for the bench tests: a results dict and images built in code (no pipeline run)."""
from __future__ import annotations

import numpy as np

from bench.backends import BACKENDS, LABELS
from pipeline.metrics import batch_metrics


def synthetic_results(k: int = 3, r: int = 16, seed: int = 0):
    """A results dict as bench.stage writes it, for k held-out images of r² texels with
    predictions = reference + seeded noise of a different level per backend."""
    rng = np.random.default_rng(seed)
    ref = rng.uniform(0.02, 0.6, (k, r, r, 3)).astype(np.float32)
    rows, preds = [], {}
    for j, name in enumerate(BACKENDS):
        if name == "cuda":
            rows.append({"name": name, "label": LABELS[name], "status": "skipped",
                         "skip": "no GPU on this machine", "timing": {}})
            continue
        pred = np.clip(ref + rng.normal(0, 0.005 * (j + 1), ref.shape), 0, None).astype(np.float32)
        preds[name] = pred
        t = [0.01 * (j + 1) + 0.001 * i for i in range(3)]
        rows.append({"name": name, "label": LABELS[name], "status": "ok", "skip": "",
                     **batch_metrics(ref, pred),
                     "timing": {"repeat_s": t, "median_s": float(np.median(t)), "samples": 65536,
                                "s_per_million": float(np.median(t)) * 1e6 / 65536},
                     "timing_network": {"repeat_s": t[:1], "median_s": t[0], "samples": 65536,
                                        "s_per_million": t[0] * 1e6 / 65536}})
    base, base_preds = [], {}
    for j, name in enumerate(("nearest", "interpolated")):
        pred = np.clip(ref + rng.normal(0, 0.02 / (j + 1), ref.shape), 0, None).astype(np.float32)
        base_preds[name] = pred
        base.append({"name": name, "label": name, **batch_metrics(ref, pred, flip=False),
                     "bytes": 3 * 2 * r * r * 16})
    results = {
        "version": 1, "material": "leather", "profile": "smoke", "output_space": "linear",
        "created_utc": "2026-01-01T00:00:00Z",
        "machine": {"cpu": "test cpu", "cpu_count": 2, "memory_gb": 1.0, "gpu": None,
                    "python": "3.11"},
        "versions": {}, "commit": {"commit": "none", "dirty": None},
        "config": {"bench": {"repeats": 3, "warmup": 1, "samples": 65536, "report_pairs": 2},
                   "infer": {"dequant": "fp32"}},
        "dataset_hash": "0" * 64,
        "heldout": {"pairs": k, "resolution": r, "wo": [[0.0, 0.0, 1.0]] * k,
                    "wi": [[0.6, 0.0, 0.8]] * k},
        "timing": {"samples": 65536, "warmup": 1, "repeats": 3},
        "backends": rows,
        "baselines": base,
        "infer_predictions": {"path": "infer/pred_heldout.f32.npy",
                              "mean_psnr": rows[2]["mean_psnr"], "compared_with": "emulator_fp32",
                              "identical_bytes": True},
        "training_curve": [{"epoch": 1.0, "wall_s": 1.5, "val_psnr": 20.0},
                           {"epoch": 2.0, "wall_s": 3.0, "val_psnr": None},
                           {"epoch": 3.0, "wall_s": 4.5, "val_psnr": 24.5}],
    }
    images = {"ref": ref, "pred": preds["emulator_fp32"], "pred_name": "emulator_fp32",
              "baselines": base_preds}
    return results, images
