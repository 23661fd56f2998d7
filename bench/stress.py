"""Numerical stability suite (`python -m bench.stress`, make stress): a table of case,
expectation, observation and pass/fail for the integer emulator of one material's export, and a
non-zero exit naming every failed case. `--plant nan_feature|zero_scale` corrupts a copy of the
export first, to show that the suite catches the fault."""
from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from bench import tables
from bench.backends import heldout_samples
from bench.faults import PLANTS, plant_fault, plant_in_memory
from bench.results import jsonable
from infer_cuda.stage import PRED_FILE
from pipeline.console import get_logger
from pipeline.formats import dataset as ds_format
from pipeline.formats import export as ef
from pipeline.io import sha256_file, write_json_atomic
from pipeline.reference import acc_bound, network_inputs
from pipeline.stage import (Stage, StageContext, StageError, recorded_input_digest, stage_files,
                            stage_main)

log = get_logger("stress")

MAX_REAL_SAMPLES = 1 << 18  # enough for rates of 1e-5; keeps mlp_trace's intermediates < 1 GB
# Thresholds of the cases (why each value):
MAX_MISMATCH = 0.01        # fake-quant differs by rare one-step rounding ties (docs/contract.md)
MAX_HALF_UNDERFLOW = 1e-3  # a value a·deq >= deq never flushes unless deq < 2^-24
FEATURE_JUMP = 1e-3        # continuity: a 1e-6 step of the input may move features this much
                           # (relative to the plane's largest |value|)


@dataclass
class Case:
    name: str
    expectation: str
    observation: str
    passed: bool


# ---------------------------------------------------------------------------------------------
# The cases
# ---------------------------------------------------------------------------------------------

def case_export_valid(export_dir: Path):
    """The loader accepts the folder and every plane value and scale is finite (the loader does
    not look at plane values)."""
    try:
        m = ef.load(export_dir)
    except ef.ExportError as e:
        return Case("export validation", "loader accepts the folder; planes and scales finite",
                    f"refused: {e}", False), None
    bad = {p: int(np.size(a) - np.count_nonzero(np.isfinite(a)))
           for p, a in (("u", m.plane_u), ("h", m.plane_h), ("d", m.plane_d))}
    scales_ok = all(np.all(np.isfinite(a)) and np.all(a > 0) for a in (m.s_in, m.inv_s_in, *m.s_w, *m.deq))
    ok = not any(bad.values()) and scales_ok
    obs = (f"non-finite plane values u/h/d = {bad['u']}/{bad['h']}/{bad['d']}; scales "
           f"{'finite and > 0' if scales_ok else 'NOT all finite and > 0'}")
    return Case("export validation", "loader accepts the folder; planes and scales finite", obs,
                ok), m


def _finite_nonneg(rgb) -> tuple[bool, str]:
    rgb = np.asarray(rgb)
    nf = int(rgb.size - np.count_nonzero(np.isfinite(rgb)))
    neg = int(np.count_nonzero(rgb < 0))
    return nf == 0 and neg == 0, f"{rgb.shape[0]} samples: {nf} non-finite, {neg} negative"


def _feature_jump(em, uv, a_h2, a_d2, b_h2, b_d2) -> float:
    fa = em.features(uv, a_h2, a_d2)
    fb = em.features(uv, b_h2, b_d2)
    m = em.model
    scale = max(float(np.nanmax(np.abs(p))) for p in (m.plane_u, m.plane_h, m.plane_d)) or 1.0
    return float(np.max(np.abs(fa - fb))) / scale


def _uv_probe(n: int = 64) -> np.ndarray:
    g = np.random.default_rng(123)
    return g.random((n, 2), dtype=np.float32)


def case_pole(em):
    from pipeline.directions import half_diff, hemisphere_to_square

    uv = _uv_probe()
    z = np.array([0.0, 0.0, 1.0], np.float32)
    tilt = np.array([1e-6, 0.0, 1.0], np.float32)
    tilt /= np.linalg.norm(tilt)
    cases = {"wo = wi = pole": (z, z), "wo at pole, wi tilted 1e-6": (z, tilt),
             "wo tilted 1e-6, wi at pole": (tilt, z), "wo = wi tilted 1e-6": (tilt, tilt)}
    bad = []
    for name, (wo, wi) in cases.items():
        rgb = em.evaluate(uv, np.broadcast_to(wo, uv.shape[:1] + (3,)),
                          np.broadcast_to(wi, uv.shape[:1] + (3,)))
        if not _finite_nonneg(rgb)[0]:
            bad.append(name)
    h_a, d_a = half_diff(z[None].astype(np.float64), z[None].astype(np.float64))
    h_b, d_b = half_diff(tilt[None].astype(np.float64), tilt[None].astype(np.float64))
    sq = [hemisphere_to_square(v, em.lift).astype(np.float32) for v in (h_a, d_a, h_b, d_b)]
    jump = _feature_jump(em, uv, np.broadcast_to(sq[0], uv.shape), np.broadcast_to(sq[1], uv.shape),
                         np.broadcast_to(sq[2], uv.shape), np.broadcast_to(sq[3], uv.shape))
    ok = not bad and jump <= FEATURE_JUMP
    obs = (f"{len(cases) - len(bad)} of {len(cases)} pole configurations finite and >= 0"
           + (f" (bad: {', '.join(bad)})" if bad else "")
           + f"; feature change pole -> 1e-6 tilt {jump:.2e} of plane max")
    return Case("pole", f"finite, >= 0; features continuous (jump <= {FEATURE_JUMP:g})", obs,
                bool(ok))


def case_diagonals(em):
    """Directions whose concentric-square coordinates lie on the map's diagonals (|a.x| = |a.y|,
    where the branch switches) against points 1e-6 off them."""
    from pipeline.directions import hemisphere_to_square, square_to_hemisphere

    t = np.linspace(0.02, 0.98, 25)
    s = np.concatenate([np.stack([t, t], 1), np.stack([t, 1 - t], 1)])
    w = square_to_hemisphere(s, em.lift)
    back = hemisphere_to_square(w, em.lift)
    roundtrip = float(np.max(np.abs(back - s)))
    # A step of 1e-6 across each diagonal: (+,-) crosses x = y, (+,+) crosses x = 1 - y.
    step = np.concatenate([np.tile([1e-6, -1e-6], (t.size, 1)), np.tile([1e-6, 1e-6], (t.size, 1))])
    off = np.clip(s + step, 0, 1)
    w_off = square_to_hemisphere(off, em.lift)
    back_off = hemisphere_to_square(w_off, em.lift)
    seam = float(np.max(np.abs(back_off - back)))
    n = s.shape[0]
    uv = _uv_probe(n)
    # wo = wi = w puts h on the diagonal direction itself (d at the pole).
    rgb = em.evaluate(uv, w.astype(np.float32), w.astype(np.float32))
    good, obs = _finite_nonneg(rgb)
    h2 = back.astype(np.float32)
    h2_off = back_off.astype(np.float32)
    d2 = np.full_like(h2, 0.5)
    jump = _feature_jump(em, uv, h2, d2, h2_off, d2)
    ok = good and roundtrip <= 1e-6 and seam <= 1e-5 and jump <= FEATURE_JUMP
    return Case("concentric diagonals",
                "round trip <= 1e-6; 1e-6 step across the seam moves the square point <= 1e-5; "
                "finite, >= 0",
                f"round trip {roundtrip:.1e}; seam step {seam:.1e}; feature jump {jump:.1e}; {obs}",
                bool(ok))


def case_grazing(em):
    uv = _uv_probe(48)
    phi = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    res = []
    ok = True
    up = np.tile(np.array([[0.3, 0.1, 0.95]], np.float32), (48, 1))
    for z in (1e-3, 1e-7, 0.0):
        r = math.sqrt(1 - z * z)
        w = np.stack([r * np.cos(phi), r * np.sin(phi), np.full_like(phi, z)], 1).astype(np.float32)
        bad = []
        for wo, wi, tag in ((w, up, "wo"), (up, w, "wi"), (w, w[::-1].copy(), "both")):
            good, _ = _finite_nonneg(em.evaluate(uv, wo, wi))
            if not good:
                bad.append(tag)
        ok &= not bad
        res.append(f"z={z:g}: " + (f"non-finite or negative for {', '.join(bad)}" if bad else "ok"))
    return Case("grazing angles", "finite, >= 0 at z = 1e-3, 1e-7 and 0 (wo, wi, both)",
                "; ".join(res), bool(ok))


def case_below_horizon(em):
    uv = _uv_probe(32)
    g = np.random.default_rng(5)
    w = g.normal(size=(32, 3)).astype(np.float32)
    w[:, 2] = -np.abs(w[:, 2]) - 0.05
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    up = np.tile(np.array([[0.0, 0.2, 0.98]], np.float32), (32, 1))
    ok, obs = True, []
    for wo, wi, tag in ((w, up, "wo below"), (up, w, "wi below"), (w, w, "both below"),
                        (up, -up, "wi = -wo")):
        try:
            good, o = _finite_nonneg(em.evaluate(uv, wo, wi))
        except Exception as e:  # noqa: BLE001 - an exception is the observation
            good, o = False, f"raised {type(e).__name__}: {e}"
        ok &= good
        obs.append(f"{tag}: {o.split(': ', 1)[-1]}")
    return Case("below the horizon", "no exception; finite, >= 0 (maps like the mirror image)",
                "; ".join(obs), bool(ok))


def case_nonfinite_inputs(em):
    nan, inf = np.float32(np.nan), np.float32(np.inf)
    base_uv = np.array([0.3, 0.6], np.float32)
    base_w = np.array([0.2, 0.1, 0.97], np.float32)
    probes = []
    for v in (nan, inf, -inf):
        probes += [("uv", np.array([v, 0.5], np.float32), base_w, base_w),
                   ("wo", base_uv, np.array([v, 0.0, 1.0], np.float32), base_w),
                   ("wi", base_uv, base_w, np.array([0.0, 0.0, v], np.float32))]
    probes += [("zero wo", base_uv, np.zeros(3, np.float32), base_w),
               ("zero wi", base_uv, base_w, np.zeros(3, np.float32)),
               ("wo length 2", base_uv, base_w * 2, base_w),
               ("wo length 1e-20", base_uv, base_w * np.float32(1e-20), base_w),
               ("wo length 1e20", base_uv, base_w * np.float32(1e20), base_w * np.float32(1e20))]
    uv = np.stack([p[1] for p in probes])
    wo = np.stack([p[2] for p in probes])
    wi = np.stack([p[3] for p in probes])
    try:
        rgb = em.evaluate(uv, wo, wi)
        good, obs = _finite_nonneg(rgb)
    except Exception as e:  # noqa: BLE001
        good, obs = False, f"raised {type(e).__name__}: {e}"
    # Scaling both directions by a power of two changes no rounding: the bytes must not change.
    w1 = np.array([[0.3, -0.2, 0.93]], np.float32)
    w2 = np.array([[-0.1, 0.4, 0.91]], np.float32)
    a = em.evaluate(base_uv[None], w1, w2)
    b = em.evaluate(base_uv[None], w1 * 2, w2 * 2)
    same = bool(np.array_equal(a.view(np.uint32), b.view(np.uint32)))
    return Case("non-finite and out-of-range inputs",
                "NaN/inf/zero/huge inputs give finite, >= 0 outputs; 2x-length directions give "
                "identical bytes",
                f"{len(probes)} probes: {obs.split(': ', 1)[-1]}; 2x length identical: {same}",
                bool(good and same))


def case_uv_far(em):
    uv = _uv_probe(256)
    h2 = np.random.default_rng(9).random((256, 2), dtype=np.float32)
    d2 = np.random.default_rng(10).random((256, 2), dtype=np.float32)
    ok, obs = True, []
    for k in (1.0, -1.0, 7.0, -1000.0, 1000.0, 65536.0):
        far = (uv.astype(np.float64) + k).astype(np.float32)
        # The wrapped coordinate the far one stands for, computed exactly in float64.
        frac = (far.astype(np.float64) - np.floor(far.astype(np.float64))).astype(np.float32)
        a = em.infer(far, h2, d2)
        b = em.infer(frac, h2, d2)
        same = np.array_equal(a.view(np.uint32), b.view(np.uint32))
        ok &= same
        obs.append(f"{k:+g}: {'identical' if same else 'DIFFERENT'}")
    huge = np.array([[1e7, 3e9], [-1e30, 1e30], [3.4e38, -3.4e38]], np.float32)
    good, o = _finite_nonneg(em.infer(huge, h2[:3], d2[:3]))
    ok &= good
    obs.append(f"|uv| up to 3.4e38: {o.split(': ', 1)[-1]}")
    return Case("UV far outside [0,1)",
                "uv + integer k gives the bytes of the wrapped uv; |uv| up to 3.4e38 finite",
                "; ".join(obs), bool(ok))


def _real_inputs(synth_dir: Path):
    from pipeline.formats import dataset

    ds = dataset.load(synth_dir)
    uv, wo, wi = heldout_samples(ds.resolution, ds.heldout_wo, ds.heldout_wi)
    step = max(1, uv.shape[0] // MAX_REAL_SAMPLES)
    return uv[::step], wo[::step], wi[::step], ds


def _nonfinite_corners(plane: np.ndarray, coords: np.ndarray, wrap: bool) -> int:
    """How many (sample, channel) bilinear blends read a non-finite texel: the four corner
    texels of docs/model.md (centres at (i+0.5)/N; U wraps, H and D clamp). Any such blend is
    non-finite in IEEE arithmetic, even with a zero weight (0·NaN = NaN)."""
    c, rows, cols = plane.shape
    s = np.asarray(coords, np.float64)
    s = np.where(np.isfinite(s), s, 0.0)
    s = s - np.floor(s) if wrap else np.clip(s, 0.0, 1.0)
    x0 = np.floor(s[:, 0] * cols - 0.5).astype(np.int64)
    y0 = np.floor(s[:, 1] * rows - 0.5).astype(np.int64)
    bad = np.zeros((s.shape[0], c), bool)
    finite = np.isfinite(plane)
    for dy in (0, 1):
        for dx in (0, 1):
            x, y = x0 + dx, y0 + dy
            x = x % cols if wrap else np.clip(x, 0, cols - 1)
            y = y % rows if wrap else np.clip(y, 0, rows - 1)
            bad |= ~finite[:, y, x].T
    return int(bad.sum())


def case_nonfinite_features(em, uv, h2, d2):
    """Non-finite features the real inputs would meet: the emulator zeroes them silently
    (docs/contract.md), so they are counted here from the planes directly."""
    m = em.model
    counts = {name: _nonfinite_corners(plane, coords, wrap) for name, plane, coords, wrap in
              (("h", m.plane_h, h2, False), ("u", m.plane_u, uv, True), ("d", m.plane_d, d2, False))}
    return Case("non-finite features on real data",
                "0 non-finite interpolated features (the emulator would silently zero them)",
                f"{uv.shape[0]} samples: non-finite H/U/D features {counts['h']}/{counts['u']}/"
                f"{counts['d']}", not any(counts.values()))


def case_saturation_and_acc(em, feats, dequant_traces, max_saturation: float = 0.01):
    """Share of each layer's inputs at their clamp, ±127 (the output layer's ±qmax of its bits;
    bench.stress_max_saturation bounds it: a clipped input carries no gradient in QAT and loses
    its magnitude in inference), and the int32 accumulators against their bound."""
    tr = dequant_traces["fp32"]
    m = em.model
    rates = [float(np.mean(np.abs(q.astype(np.int32)) == qm)) for q, qm in zip(tr["q"], tr["qmax"])]
    sat = Case("int8 saturation on real data",
               f"share of |q| = qmax per layer input (qmax {', '.join(map(str, tr['qmax']))}) <= {max_saturation:g}",
               "layers " + ", ".join(f"{i}: {r:.2e}" for i, r in enumerate(rates)),
               all(r <= max_saturation for r in rates))
    obs_acc = [int(np.max(np.abs(a))) if a.size else 0 for a in tr["acc"]]
    worst = [int(np.max(np.abs(w.astype(np.int64)).sum(axis=1) * qm)) for w, qm in zip(m.weights, tr["qmax"])]
    bounds = [acc_bound(w.shape[1], b) for w, b in zip(m.weights, m.in_bits)]
    top = max(bounds)
    ok = all(o <= b for o, b in zip(obs_acc, bounds)) and max(worst) <= top < 2 ** 24
    acc = Case("int32 accumulator bound",
               f"max |acc| <= in·qmax·127 (<= {top} < 2^24, exact in fp32 and int32)",
               "observed max |acc| per layer " + ", ".join(map(str, obs_acc))
               + "; worst case from the weights " + ", ".join(map(str, worst)), bool(ok))
    return [sat, acc]


def case_half(dequant_traces):
    tr = dequant_traces["half"]
    n_vals = sum(int(y.size) for y in tr["y"]) or 1
    over, under, sub = tr["half_overflow"], tr["half_underflow"], tr["half_subnormal"]
    ok = sum(over) == 0 and sum(under) / n_vals <= MAX_HALF_UNDERFLOW
    return Case("half dequant overflow/underflow",
                f"no value past 65504; flushes to 0 <= {MAX_HALF_UNDERFLOW:g} of hidden values",
                f"overflow per hidden layer {over}, underflow {under}, subnormal {sub} of "
                f"{n_vals} values", bool(ok))


def case_mismatch(em, fq_predict, uv, wo, wi):
    if fq_predict is None:
        return Case("emulator vs fake-quant", f"mismatch rate <= {MAX_MISMATCH:g}",
                    "not run: no trained model (train/ missing)", False)
    emu = em.evaluate(uv, wo, wi, dequant="fp32")
    fq = np.asarray(fq_predict(uv, wo, wi), np.float32)
    step = np.asarray(em.model.deq[-1], np.float64)    # each output channel's step
    if em.output_space == "log1p":
        a, b = np.log1p(np.maximum(emu.astype(np.float64), -0.999999)), np.log1p(np.maximum(fq, -0.999999))
    elif em.output_space == "sqrt":
        a, b = (np.sqrt(np.maximum(x.astype(np.float64), 0.0)) for x in (emu, fq))
    else:
        a, b = emu.astype(np.float64), fq.astype(np.float64)
    with np.errstate(invalid="ignore"):
        diff = np.where(step > 0, np.abs(a - b) / np.where(step > 0, step, 1.0), np.inf)
    diff = np.where(np.isfinite(diff), diff, np.inf)
    bad = np.any(diff > 0.5 + 1e-3, axis=1)
    rate = float(np.mean(bad))
    return Case("emulator vs fake-quant",
                f"share of samples off by more than half an output step <= {MAX_MISMATCH:g}",
                f"{int(bad.sum())} of {bad.size} samples ({rate:.2e}); largest difference "
                f"{float(np.max(diff)):.3g} output steps",
                rate <= MAX_MISMATCH)


def infer_is_current(infer_dir: Path) -> bool:
    """True when the infer stage last ran on the current content of the export's model.json
    (which holds the checksums of every other export file)."""
    model_json = infer_dir.parent / "export" / ef.MODEL_JSON
    return model_json.is_file() and recorded_input_digest(infer_dir, model_json) == sha256_file(model_json)


def case_repeat(em, export_model, uv, wo, wi, infer_pred: Path | None, heldout_all=None):
    from infer_cuda.emulator import Emulator

    a = em.evaluate(uv, wo, wi)
    b = em.evaluate(uv, wo, wi)
    obs = [f"twice: {'identical' if np.array_equal(a.view(np.uint32), b.view(np.uint32)) else 'DIFFERENT'}"]
    ok = np.array_equal(a.view(np.uint32), b.view(np.uint32))
    other = Emulator(export_model, impl="numpy" if em.impl == "compiled" else "compiled")
    for dq in ("fp32", "half"):
        x = em.evaluate(uv, wo, wi, dequant=dq)
        y = other.evaluate(uv, wo, wi, dequant=dq)
        same = np.array_equal(x.view(np.uint32), y.view(np.uint32))
        ok &= same
        obs.append(f"{em.impl} vs {other.impl} ({dq}): {'identical' if same else 'DIFFERENT'}")
    if infer_pred is not None and infer_pred.is_file() and not infer_is_current(infer_pred.parent):
        # make stress depends on export only: an infer folder left from an earlier export is
        # stale, not a reproducibility failure.
        obs.append(f"infer/{infer_pred.name}: from an earlier export (stale), not compared")
    elif infer_pred is not None and infer_pred.is_file() and heldout_all is not None:
        uv_a, wo_a, wi_a, dequant = heldout_all
        disk = np.load(infer_pred).reshape(-1, 3)
        now = em.evaluate(uv_a, wo_a, wi_a, dequant=dequant)
        same = disk.shape == now.shape and np.array_equal(disk.view(np.uint32), now.view(np.uint32))
        ok &= same
        obs.append(f"infer/{infer_pred.name} vs now: {'identical' if same else 'DIFFERENT'}")
    return Case("repeated runs identical bytes",
                "same inputs give the same bytes: twice, compiled vs numpy, on disk vs now",
                "; ".join(obs), bool(ok))


# ---------------------------------------------------------------------------------------------
# The suite
# ---------------------------------------------------------------------------------------------

def run_suite(ctx: StageContext, plant: str | None = None, glossy: bool = True) -> list[Case]:
    from infer_cuda.emulator import Emulator
    export_dir = ctx.dir("export")
    if not (export_dir / ef.MODEL_JSON).is_file():
        raise StageError(f"{export_dir / ef.MODEL_JSON}: missing; run make export first")
    impl = ctx.cfg.infer.emulator
    cases = []
    if plant:
        checked = plant_fault(export_dir, ctx.out / f"export_planted_{plant}", plant)
    else:
        checked = export_dir
    c, model = case_export_valid(checked)
    cases.append(c)
    if model is None:
        model = ef.load(export_dir)
    if plant:
        model = plant_in_memory(ef.load(export_dir), plant)
    em = Emulator(model, impl=impl)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        cases += [case_pole(em), case_diagonals(em), case_grazing(em), case_below_horizon(em),
                  case_nonfinite_inputs(em), case_uv_far(em)]
        uv, wo, wi, ds = _real_inputs(ctx.dir("synth"))
        h2, d2 = network_inputs(wo, wi, em.lift)
        feats = em.features(uv, h2, d2)
        cases.append(case_nonfinite_features(em, uv, h2, d2))
        traces = {dq: em.mlp_trace(feats, dq) for dq in ("fp32", "half")}
        cases += case_saturation_and_acc(em, feats, traces, ctx.cfg.bench.stress_max_saturation)
        cases.append(case_half(traces))
        fq = None
        try:
            from bench.backends import load_trained
            trained = load_trained(ctx.dir("train"))
            fq = lambda u, o, i: trained.predict(u, o, i, mode="fake_quant")  # noqa: E731
        except (ImportError, FileNotFoundError, OSError) as e:
            log.warning(f"no fake-quant model: {e}")
        cases.append(case_mismatch(em, fq, uv, wo, wi))
        all_uv, all_wo, all_wi = heldout_samples(ds.resolution, ds.heldout_wo, ds.heldout_wi)
        # The infer stage's predictions on disk come from the intact export: compared only
        # when nothing was planted.
        disk = None if plant else ctx.dir("infer") / PRED_FILE
        cases.append(case_repeat(em, model, uv, wo, wi, disk,
                                 (all_uv, all_wo, all_wi, ctx.cfg.infer.dequant)))
    if glossy:
        from bench.stress_glossy import case_glossy
        cases.append(Case(*case_glossy(ctx.cfg, ctx.out / "glossy")))
    return cases


def cases_table(cases: list[Case]) -> pd.DataFrame:
    return pd.DataFrame([{"case": c.name, "expectation": c.expectation,
                          "observation": c.observation, "result": "pass" if c.passed else "FAIL"}
                         for c in cases])


class StressStage(Stage):
    """Numerical stability suite of one material's export (exits non-zero on a failed case)."""

    sections = ("bench", "infer")

    def __init__(self, plant: str | None = None):
        self.plant = plant
        self.name = "stress" if not plant else f"stress_plant_{plant}"

    def inputs(self, ctx: StageContext) -> list[Path]:
        files = [ctx.dir("synth") / ds_format.MANIFEST]
        files += stage_files(ctx.dir("export")) or [ctx.dir("export") / ef.MODEL_JSON]
        files += stage_files(ctx.dir("train"))
        pred = ctx.dir("infer") / PRED_FILE
        return files + ([pred] if pred.is_file() else [])

    def run(self, ctx: StageContext) -> None:
        cases = run_suite(ctx, self.plant, glossy=bool(ctx.cfg.bench.stress_glossy))
        df = cases_table(cases)
        tables.write_table(df, ctx.out / "stress")
        write_json_atomic(ctx.out / "stress.json", jsonable(
            {"material": ctx.cfg.material_name, "profile": ctx.cfg.profile, "plant": self.plant,
             "cases": [dataclasses.asdict(c) for c in cases]}))
        print(tables.to_markdown(df), end="")
        failed = [c.name for c in cases if not c.passed]
        if failed:
            raise StageError(f"stress: {len(failed)} case(s) failed: {', '.join(failed)} "
                             f"(table: {ctx.out / 'stress.md'})")
        log.info(f"stress: all {len(cases)} cases passed")


def main(argv=None) -> int:
    def add_plant(ap):
        ap.add_argument("--plant", choices=PLANTS, default=None,
                        help="corrupt a copy of the export first (the suite must then fail)")

    return stage_main(StressStage(), argv, add_arguments=add_plant,
                      configure=lambda _stage, args: StressStage(args.plant))


if __name__ == "__main__":
    sys.exit(main())
