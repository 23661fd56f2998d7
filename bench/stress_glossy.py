"""The glossy case of the stress suite: two smoke-size trainings of the glossy material through
the stage CLIs, output space linear and log1p, compared on their held-out pairs. Kept apart from
bench/stress.py's numerical cases because it runs synth and train as subprocesses."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from bench.backends import heldout_samples, load_trained
from pipeline.config import REPO_ROOT
from pipeline.formats import dataset
from pipeline.metrics import batch_metrics
from train.trainer import LOG_FILE

GLOSSY_MARGIN_DB = 1.0     # smoke-size trainings are noisy; log1p must not lose more than this


def case_glossy(cfg, work: Path, material: str = "metal"):
    """(name, expectation, observation, passed) of the glossy case. Two smoke-size trainings of the glossy material through the stage CLIs, output space
    linear and log1p (--set material.output_space=...), each evaluated with fake-quant on its
    held-out pairs: display PSNR, HDR-FLIP and L1 of log(1+x) (where highlights weigh in)."""
    name = "glossy: linear vs log1p"
    expect = (f"{material} (smoke size): both trainings finish with no bad steps and finite "
              f"metrics; log1p held-out PSNR >= linear - {GLOSSY_MARGIN_DB:g} dB")
    got = {}
    try:
        for space in ("linear", "log1p"):
            build = work / space
            for module in ("synth", "train"):
                cmd = [sys.executable, "-m", module, "--material", material, "--profile", "smoke",
                       "--build-dir", str(build), "--set", f"material.output_space={space}"]
                if cfg.source:
                    cmd += ["--config", cfg.source]
                r = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True,
                                   env=dict(os.environ), timeout=1800)
                if r.returncode != 0:
                    tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or [""]
                    return (name, expect, f"{module} ({space}) failed: {tail[0]}", False)
            root = build / "smoke" / material
            ds = dataset.load(root / "synth")
            ref = np.asarray(ds.heldout_images, np.float32)
            uv, wo, wi = heldout_samples(ds.resolution, ds.heldout_wo, ds.heldout_wi)
            pred = load_trained(root / "train").predict(uv, wo, wi, mode="fake_quant")
            pred = np.asarray(pred, np.float32).reshape(ref.shape)
            m = batch_metrics(ref, pred)
            train_log = pd.read_csv(root / "train" / LOG_FILE)
            got[space] = {"psnr": m["mean_psnr"], "flip": m["mean_flip"],
                          "log_l1": float(np.mean(np.abs(np.log1p(np.maximum(pred, 0))
                                                         - np.log1p(ref)))),
                          "bad_steps": int(train_log["bad_steps"].max()),
                          "ref_max": float(ref.max())}
    except (OSError, subprocess.SubprocessError, KeyError, ValueError) as e:
        return (name, expect, f"error: {type(e).__name__}: {e}", False)
    finite = all(math.isfinite(g[k]) for g in got.values() for k in ("psnr", "flip", "log_l1"))
    stable = all(g["bad_steps"] == 0 for g in got.values())
    ok = finite and stable and got["log1p"]["psnr"] >= got["linear"]["psnr"] - GLOSSY_MARGIN_DB
    obs = "; ".join(f"{sp}: PSNR {g['psnr']:.2f} dB, FLIP {g['flip']:.3f}, log-L1 "
                    f"{g['log_l1']:.4f}, bad steps {g['bad_steps']}" for sp, g in got.items())
    obs += f" (held-out reference peak {got['linear']['ref_max']:.3g})"
    return name, expect, obs, bool(ok)
