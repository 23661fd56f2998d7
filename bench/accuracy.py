"""Accuracy between the grid directions, every material: the figures behind the README's
accuracy table, and a diagnosis of where the error sits (`make accuracy`, docs/benchmarks.md).

`python -m bench.accuracy --profile default [--materials leather tiles] [--no-fp32]` runs each
material's stages (skipped when up to date), trains the same network in fp32
(`--set train.quant=none`, in <build>/accuracy_fp32/, sharing the dataset), and writes
<build>/benchmarks/accuracy.json and accuracy.md:

- display PSNR of the shipped int8 model (the integer emulator) on the test, validation and a
  sample of training pairs; the nearest and interpolated grid baselines on the same test pairs;
  the fp32 network on the test pairs;
- the diagnosis: PSNR by kind of pair (grazing view or light, near the specular peak), the share
  of H and D texels that no grid pair reaches, int8 clipping per layer, the training budget
  against the texel-pairs of the dataset, and where the display error sits (texels whose
  reference the display clips, dark texels);
- the issue's checks against their targets, as booleans (the exit code is 0 either way: these
  are measurements, the tests check correctness).
Choices are made on validation pairs; the test figures are only reported.
"""
from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.stage import RING_PARTS
from pipeline.config import REPO_ROOT, load_config
from pipeline.console import get_logger

log = get_logger("bench.accuracy")

STAGES = ("synth", "train", "train.export", "infer_cuda", "bench")
GRAZING_Z = 0.3          # cos θ below which a view or light counts as grazing (θ > 72.5°)
SPECULAR_DEG = 15.0      # θ_h below which a pair is near the specular peak of the macro surface
DARK = 0.1               # display value below which a reference texel counts as dark
TARGETS = {"mean_test_psnr_db": 43.0, "within_gap_share": 0.5, "beyond_below_interp_db": 0.5,
           "worst_pair_min_db": 20.0, "max_fp32_gap_db": 0.3}
# What issue 29 measured before this work (fresh clone of 92c21eb, default profile, test pairs):
# the model's mean over all pairs, within the ring and beyond it, and the interpolated grid's
# within the ring. No material may fall below its "all" figure, and the gap to the
# interpolated grid within the ring must be at most half of this one (a material above the
# interpolated grid must stay above it).
BEFORE = {"leather": {"all": 39.37, "within": 42.88, "within_interpolated": 47.95},
          "fabric": {"all": 41.76, "within": 46.06, "within_interpolated": 57.14},
          "tiles": {"all": 28.95, "within": 31.01, "within_interpolated": 33.75},
          "metal": {"all": 55.18, "within": 52.72, "within_interpolated": 56.93},
          "flat": {"all": 42.11, "within": 44.26, "within_interpolated": 43.32}}


def _run(module: str, material: str, profile: str, build: Path, sets=()) -> float:
    cmd = [sys.executable, "-m", module, "--material", material, "--profile", profile,
           "--build-dir", str(build)]
    for s in sets:
        cmd += ["--set", s]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=REPO_ROOT)
    if r.returncode != 0:
        raise SystemExit(r.returncode)
    return time.perf_counter() - t0


def _pair_kinds(wo: np.ndarray, wi: np.ndarray) -> dict[str, np.ndarray]:
    h = wo + wi
    h = h / np.linalg.norm(h, axis=1, keepdims=True)
    theta_h = np.degrees(np.arccos(np.clip(h[:, 2], -1, 1)))
    kinds = {"grazing view": wo[:, 2] < GRAZING_Z, "grazing light": wi[:, 2] < GRAZING_Z,
             "near specular": theta_h < SPECULAR_DEG}
    kinds["other"] = ~(kinds["grazing view"] | kinds["grazing light"] | kinds["near specular"])
    return kinds


def _rows(masks: dict, model_psnr: np.ndarray, base: dict) -> dict:
    """Mean PSNR of the model and each baseline over each mask's pairs."""
    out = {}
    for name, mask in masks.items():
        row = {"pairs": int(mask.sum())}
        if mask.any():
            row["model_psnr_db"] = float(model_psnr[mask].mean())
            row.update({f"{k}_psnr_db": float(v[mask].mean()) for k, v in base.items()})
        out[name] = row
    return out


def _unreached(coords: np.ndarray, n: int) -> float:
    """Share of an n×n clamped plane's texels outside every bilinear footprint of coords."""
    s = np.clip(np.asarray(coords, np.float64), 0, 1) * n - 0.5
    i0 = np.clip(np.floor(s), 0, n - 1).astype(int)
    i1 = np.clip(np.floor(s) + 1, 0, n - 1).astype(int)
    hit = np.zeros((n, n), bool)
    for x in (i0[:, 0], i1[:, 0]):
        for y in (i0[:, 1], i1[:, 1]):
            hit[y, x] = True
    return float(1 - hit.mean())


def diagnose(root: Path, results: dict) -> dict:
    """Where the error of one material's shipped model sits (see the module docstring)."""
    from bench.backends import heldout_samples
    from infer_cuda import emulator
    from pipeline.formats import dataset
    from pipeline.io import read_json
    from pipeline.metrics import display, psnr
    from pipeline.reference import network_inputs

    ds = dataset.load(root / "synth")
    ref = np.asarray(ds.heldout_images, np.float32)
    em = emulator.load(root / "export")
    uv, wo, wi = heldout_samples(ds.resolution, ds.heldout_wo, ds.heldout_wi)
    pred = em.evaluate(uv, wo, wi).reshape(ref.shape)
    model_psnr = np.array([psnr(display(a), display(b)) for a, b in zip(ref, pred)])
    base = {b["name"]: np.array(b["psnr"], np.float64) for b in results.get("baselines", [])}
    by_kind = _rows(_pair_kinds(ds.heldout_wo, ds.heldout_wi), model_psnr, base)
    worst = [int(i) for i in np.argsort(model_psnr)[:5]]

    n_hd = em.model.plane_h.shape[1]
    h2, d2 = network_inputs(ds.grid_wo, ds.grid_wi, ds.lift)
    reach = {"hd_resolution": int(n_hd), "h_unreached_share": _unreached(h2, n_hd),
             "d_unreached_share": _unreached(d2, n_hd)}

    sample = slice(None, None, max(1, uv.shape[0] // (1 << 18)))
    h2t, d2t = network_inputs(wo[sample], wi[sample], em.lift)
    trace = em.mlp_trace(em.features(uv[sample], h2t, d2t))
    clipping = [float(np.mean(np.abs(q.astype(np.int32)) == qm)) for q, qm in zip(trace["q"], trace["qmax"])]

    train = read_json(root / "train" / "train.json")
    texel_pairs = int(ds.grid_images.shape[0]) * ds.resolution ** 2
    err = (display(ref) - display(pred)) ** 2
    total = float(err.sum()) or 1.0
    clipped = ref.max(-1) > 1
    dark = display(ref).mean(-1) < DARK
    return {
        "by_pair_kind": by_kind,
        "worst_pairs": [{"pair": i, "psnr_db": float(model_psnr[i]),
                         "wo": ds.heldout_wo[i].tolist(), "wi": ds.heldout_wi[i].tolist()}
                        for i in worst],
        "hd_reach_by_grid_pairs": reach,
        "int8_clip_share_per_layer": clipping,
        "quantizer_cost_validation": quantizer_costs(root),
        "budget": {"samples": int(train["samples"]), "texel_pairs": texel_pairs,
                   "passes": int(train["samples"]) / texel_pairs,
                   "train_wall_s": train["train_wall_s"]},
        "error_share": {"clipped_reference_texels": float(err[clipped].sum() / total),
                        "clipped_texel_share": float(clipped.mean()),
                        "dark_reference_texels": float(err[dark].sum() / total),
                        "dark_texel_share": float(dark.mean())},
    }


def quantizer_costs(root: Path) -> dict:
    """What each quantizer's rounding costs the trained network, on the validation pairs.
    A quantizer clamps (to ±127 steps; the output layer's input to ±qmax of its bits) and rounds; a QAT network may rely on the clamp (a unit
    that saturates on purpose), so the reference is the same weights with every clamp kept and
    nothing rounded ("unrounded"). Beside it: "int8" (everything rounded, as Brevitas's fake
    quantization does it), one rounding at a time (act_l: layer l's input activations; weight_l:
    its weights), "int8_but_output_input" (everything but the output layer's input, the last
    hidden activations, rounded), and "fp32" (no clamp, nothing rounded). "unrounded" is the
    bench's fp32 backend (TriplePlaneModel.mlp's fp32 mode). Activations round half to even; weights are Brevitas's own integers."""
    import torch

    from bench.backends import heldout_samples, load_trained
    from pipeline import reference as ref
    from pipeline.formats import dataset
    from pipeline.metrics import display, psnr

    ds = dataset.load(root / "synth")
    images, wo, wi = ds.split("validation")
    if not len(wo):
        return {}
    images = np.asarray(images, np.float32)
    tm = load_trained(root / "train")
    m = tm.brevitas_model
    if m.quant != "int8":
        return {}
    s_in, s_w = m.quant_scales()
    w_fp = [lin.weight.detach().float() for lin in m.linears]
    w_q = [torch.from_numpy(q.astype(np.float32)) * torch.from_numpy(s).reshape(-1, 1)   # row j: s_w[j]
           for q, s in zip(m.int_weights(), s_w)]
    uv, w_o, w_i = heldout_samples(ds.resolution, wo, wi)
    n = len(uv)
    hs, dd = ref.network_inputs(np.broadcast_to(w_o, (n, 3)), np.broadcast_to(w_i, (n, 3)), tm.lift)
    feats = torch.from_numpy(tm.features(uv, hs, dd))
    layers = len(w_fp)

    @torch.no_grad()
    def mean_psnr(round_act, q_w, clamp: bool = True) -> float:
        x = feats
        for l in range(layers):
            s = float(s_in[l])
            if round_act[l]:
                x = torch.round(x / s) * s   # then clamped: the same as clamping the integer
            if clamp:
                x = torch.clamp(x, -m.qmaxes[l] * s, m.qmaxes[l] * s)
            x = torch.relu(x @ (w_q[l] if q_w[l] else w_fp[l]).T)
        y = np.asarray(ref.decode(x.numpy(), tm.output_space), np.float32).reshape(images.shape)
        return float(np.mean([psnr(display(a), display(b)) for a, b in zip(images, y)]))

    off, on = [False] * layers, [True] * layers
    one = lambda l: [i == l for i in range(layers)]   # noqa: E731
    out = {"pairs": int(len(wo)), "unrounded": mean_psnr(off, off), "int8": mean_psnr(on, on),
           "int8_but_output_input": mean_psnr(on[:-1] + [False], on),
           "fp32": mean_psnr(off, off, clamp=False)}
    for l in range(layers):
        out[f"act_{l}"] = mean_psnr(one(l), off)
        out[f"weight_{l}"] = mean_psnr(off, one(l))
    return out


def fp32_psnr(profile: str, material: str, build: Path, fp32_build: Path) -> dict:
    """Train the fp32 network of the same budget (train.quant=none) and measure it."""
    from bench.backends import heldout_samples, model_backend, predict_chunked
    from pipeline.formats import dataset
    from pipeline.metrics import batch_metrics

    synth = build / profile / material / "synth"
    link = fp32_build / profile / material / "synth"
    link.parent.mkdir(parents=True, exist_ok=True)
    if not link.exists():
        os.symlink(synth.resolve(), link)
    seconds = _run("train", material, profile, fp32_build, ["train.quant=none"])
    ds = dataset.load(synth)
    be = model_backend(fp32_build / profile / material / "train", "fp32", "fp32")
    uv, wo, wi = heldout_samples(ds.resolution, ds.heldout_wo, ds.heldout_wi)
    pred = predict_chunked(be, uv, wo, wi).reshape(ds.heldout_images.shape)
    m = batch_metrics(np.asarray(ds.heldout_images, np.float32), pred)
    return {"test_psnr_db": m["mean_psnr"], "test_flip": m["mean_flip"],
            "stage_seconds_incl_skip": seconds}


def checks(rows: dict) -> dict:
    """Issue 29's targets on the test pairs, each with the measured value."""
    t = TARGETS
    out = {}

    def add(name, value, target, ok):
        out[name] = {"value": float(value), "target": target, "ok": bool(ok)}

    tests = [r["test_psnr_db"] for r in rows.values()]
    add("mean over materials, all test pairs", np.mean(tests), f">= {t['mean_test_psnr_db']}",
        np.mean(tests) >= t["mean_test_psnr_db"])
    for m, r in rows.items():
        ring = r["ring_split"]
        w, bz = ring["within"], ring["beyond"]
        before = BEFORE.get(m)
        if w["pairs"] and before:
            gap0 = before["within_interpolated"] - before["within"]
            gap = w["interpolated"]["mean"] - w["model"]["mean"]
            if gap0 > 0:
                lim = t["within_gap_share"] * gap0
                add(f"{m}: within, interpolated - model", gap, f"<= {lim:.2f}", gap <= lim)
            else:
                add(f"{m}: within, interpolated - model", gap, "<= 0 (above it before)", gap <= 0)
        if bz["pairs"]:
            d = bz["model"]["mean"] - bz["interpolated"]["mean"]
            add(f"{m}: beyond, model - interpolated", d, f">= -{t['beyond_below_interp_db']}",
                d >= -t["beyond_below_interp_db"])
        if before:
            add(f"{m}: all, not below before", r["test_psnr_db"], f">= {before['all']}",
                r["test_psnr_db"] >= before["all"])
        worst = ring["all"]["model"]["worst"]
        add(f"{m}: worst pair", worst, f">= {t['worst_pair_min_db']}", worst >= t["worst_pair_min_db"])
        if "fp32_test_psnr_db" in r:
            gap = r["fp32_test_psnr_db"] - r["test_psnr_db"]
            add(f"{m}: fp32 - int8", gap, f"<= {t['max_fp32_gap_db']}", gap <= t["max_fp32_gap_db"])
    return out


def headline(rows: dict) -> "pd.DataFrame":
    """Per material and part of the test pairs (within the ring, beyond it, all): mean, 10th
    percentile and worst display PSNR of the model, the nearest and the interpolated grid."""
    import pandas as pd

    out = []
    for m, r in rows.items():
        for part in RING_PARTS:
            row = r["ring_split"][part]
            if not row["pairs"]:
                continue
            rec = {"material": m, "pairs_of": part, "pairs": row["pairs"]}
            for method in ("model", "nearest", "interpolated"):
                v = row.get(method)
                if v is None:
                    continue
                rec[f"{method}_mean"] = v["mean"]
                rec[f"{method}_p10"] = v["p10"]
                rec[f"{method}_worst"] = v["worst"]
            out.append(rec)
    return pd.DataFrame(out)


def markdown(doc: dict) -> str:
    import pandas as pd

    from bench import tables

    rows = [{"material": m, **{k: v for k, v in r.items() if not isinstance(v, dict)}}
            for m, r in doc["materials"].items()]
    df = pd.DataFrame(rows)
    mean = {"material": "mean", **{c: df[c].mean() for c in df.columns
                                   if c != "material" and pd.api.types.is_numeric_dtype(df[c])}}
    df = pd.concat([df, pd.DataFrame([mean])], ignore_index=True)
    ck = pd.DataFrame([{"check": k, **v} for k, v in doc["checks"].items()])
    kinds = pd.DataFrame([{"material": m, "kind": kind, **row}
                          for m, r in doc["materials"].items()
                          for kind, row in r["diagnosis"]["by_pair_kind"].items()])
    head = headline(doc["materials"])
    diag = pd.DataFrame([{"material": m,
                          "h_unreached": r["diagnosis"]["hd_reach_by_grid_pairs"]["h_unreached_share"],
                          "d_unreached": r["diagnosis"]["hd_reach_by_grid_pairs"]["d_unreached_share"],
                          "max_int8_clip": max(r["diagnosis"]["int8_clip_share_per_layer"]),
                          "passes_over_texel_pairs": r["diagnosis"]["budget"]["passes"],
                          "err_share_clipped": r["diagnosis"]["error_share"]["clipped_reference_texels"],
                          "err_share_dark": r["diagnosis"]["error_share"]["dark_reference_texels"],
                          "dark_texels": r["diagnosis"]["error_share"]["dark_texel_share"]}
                         for m, r in doc["materials"].items()])
    qc = []
    for m, r in doc["materials"].items():
        c = r["diagnosis"].get("quantizer_cost_validation") or {}
        if c:
            rec = {"material": m, "fp32 (no clamp)": c["fp32"], "unrounded": c["unrounded"],
                   "int8": c["int8"]}
            rec.update({k: c["unrounded"] - c[k] for k in c if k.startswith(("act_", "weight_"))})
            rec["int8, output input unrounded"] = c["int8_but_output_input"]
            qc.append(rec)
    qc = pd.DataFrame(qc)
    return "\n".join([
        f"# Accuracy between the grid directions ({doc['profile']} profile)", "",
        "Display PSNR (dB, clip, sRGB, mean over images) of the shipped int8 model (integer "
        "emulator) on the test pairs, beside validation, a sample of training pairs (grid), the "
        "non-neural baselines on the same test pairs and the fp32 network of the same budget.", "",
        "## Test pairs within the grid's outer ring and beyond it", "",
        "within: view and light both inside the grid's outer ring of directions (the grid "
        "interpolates); beyond: one of them outside it, towards grazing (the grid extrapolates). "
        "Mean, 10th percentile and worst pair of the model, the nearest and the interpolated grid.",
        "", tables.to_markdown(head.round(2)) if len(head) else "(not measured)", "",
        "## All test pairs", "", tables.to_markdown(df.round(3)), "## Checks", "",
        tables.to_markdown(ck.round(3)),
        "## Diagnosis: PSNR by kind of test pair", "", tables.to_markdown(kinds.round(2)),
        "## Diagnosis: reach, clipping, budget, where the error sits", "",
        tables.to_markdown(diag.round(4)), "",
        "## Diagnosis: what each int8 quantizer costs (validation pairs)", "",
        "Display PSNR (dB) of the same trained weights: in fp32 without the quantizers' clamps, "
        "with every activation clamped to its int8 range but nothing rounded (unrounded, the "
        "reference and the bench's fp32 backend: a QAT network may saturate units on "
        "purpose), and as the int8 network; then what one rounding alone costs (dB, unrounded "
        "minus): act_l is layer l's input activations, weight_l its weights; last, the int8 "
        "network with the output layer's input (the last hidden activations) clamped but not "
        "rounded.", "",
        tables.to_markdown(qc.round(2)) if len(qc) else "(not measured)", ""])


def main(argv=None) -> int:
    from bench.results import commit, jsonable, machine, versions
    from pipeline.io import read_json, write_json_atomic, write_text_atomic

    ap = argparse.ArgumentParser(prog="python -m bench.accuracy", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--materials", nargs="+", default=None,
                    help="materials (default: the five of the issue's table that config defines)")
    ap.add_argument("--build-dir", default=os.environ.get("BTF_BUILD") or str(REPO_ROOT / "build"))
    ap.add_argument("--no-fp32", action="store_true", help="skip the fp32 network")
    ap.add_argument("--out", default=None, help="JSON path (default <build>/benchmarks/accuracy.json)")
    args = ap.parse_args(argv)
    build = Path(args.build_dir)
    cfg = load_config(args.profile)
    materials = args.materials or [m for m in BEFORE if m in cfg.materials]
    for m in materials:
        load_config(args.profile, m)          # an unknown material stops here, with a hint
    rows = {}
    for m in materials:
        seconds = {s: _run(s, m, args.profile, build) for s in STAGES}
        root = build / args.profile / m
        results = read_json(root / "bench" / "results.json")
        sp = results["splits"]
        test = next(b["mean_psnr"] for b in results["backends"] if b["name"] == sp["backend"])
        base = {b["name"]: b["mean_psnr"] for b in results["baselines"]}
        row = {"test_psnr_db": test, "validation_psnr_db": sp.get("validation"),
               "grid_psnr_db": sp["grid"], "nearest_psnr_db": base["nearest"],
               "interpolated_psnr_db": base["interpolated"],
               "before_psnr_db": BEFORE.get(m, {}).get("all", math.nan),
               "output_space": results.get("output_space", "")}
        if not args.no_fp32:
            f = fp32_psnr(args.profile, m, build, build / "accuracy_fp32")
            row["fp32_test_psnr_db"] = f["test_psnr_db"]
            seconds["train_fp32"] = f["stage_seconds_incl_skip"]
        row["ring_split"] = results["ring_split"]
        row["diagnosis"] = diagnose(root, results)
        row["stage_seconds_incl_skips"] = seconds
        rows[m] = row
        log.info(f"{m}: test {test:.2f} dB (validation {row['validation_psnr_db']:.2f}, grid "
                 f"{row['grid_psnr_db']:.2f}, nearest {row['nearest_psnr_db']:.2f}, interpolated "
                 f"{row['interpolated_psnr_db']:.2f}"
                 + (f", fp32 {row['fp32_test_psnr_db']:.2f}" if "fp32_test_psnr_db" in row else "")
                 + ")")
    doc = {"profile": args.profile, "materials": rows, "checks": checks(rows),
           "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "targets": TARGETS, "machine": machine(), "versions": versions(), **commit()}
    out = Path(args.out) if args.out else build / "benchmarks" / "accuracy.json"
    write_json_atomic(out, jsonable(doc))
    write_text_atomic(out.with_suffix(".md"), markdown(doc))
    log.info(f"wrote {out} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    from pipeline.stage import cli_main

    sys.exit(cli_main("bench.accuracy", main))
