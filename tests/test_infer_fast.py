"""The fused SIMD path of the compiled emulator (infer_cuda/qtp_simd.h) and its thread pool: the
numpy reference's bytes from directions, for every ISA this CPU has, every hidden width, both
dequant variants and every output space, on 10⁶ samples with poles, grazing and non-finite
directions and uv far outside [0, 1); coordinates on the planes' edges; batch sizes around
the 16-sample block, the 32-sample MLP step and the 128-sample span; tables that are not
finite (the checked path); a caller's rounding mode; two Python threads at once; a forked
child."""
from __future__ import annotations

import ctypes
import dataclasses
import multiprocessing
import threading

import numpy as np
import pytest

from bench.synthetic import random_export, special_direction_pairs
from infer_cuda import emulator as emu
from pipeline import reference as ref
from pipeline.formats.export import load as load_export

N = 1_000_000
SPACES = ("linear", "sqrt", "log1p")


def _bits(a) -> np.ndarray:
    return np.ascontiguousarray(a, np.float32).view(np.uint32)


def _differ(a, b) -> int:
    return int(np.count_nonzero(_bits(a) != _bits(b)))


def _inputs(n: int, seed: int):
    """uv (a tenth far outside [0, 1), a few non-finite) and directions: random, grazing (z
    within 10⁻⁴ of the horizon), mirrored (h at the pole), and the contract's special pairs
    (zero, non-finite, huge, below the horizon) spread through the batch."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform(0, 1, (n, 2)).astype(np.float32)
    far = rng.random(n) < 0.1
    uv[far] = rng.uniform(-1e4, 1e4, (int(far.sum()), 2)).astype(np.float32)
    uv[rng.integers(0, n, 64)] = np.float32(np.nan)
    uv[rng.integers(0, n, 64), 1] = np.float32(np.inf)
    wo = rng.normal(size=(n, 3)).astype(np.float32)
    wi = rng.normal(size=(n, 3)).astype(np.float32)
    wo[:, 2] = np.abs(wo[:, 2])
    wi[:, 2] = np.abs(wi[:, 2])
    graze = rng.random(n) < 0.1
    wo[graze, 2] = rng.uniform(0, 1e-4, int(graze.sum())).astype(np.float32)
    mirror = rng.random(n) < 0.05
    wi[mirror] = wo[mirror] * np.float32([-1, -1, 1])
    s_wo, s_wi = special_direction_pairs()
    k = min(len(s_wo), n // 2)
    at = rng.choice(n, k, replace=False)
    wo[at], wi[at] = s_wo[:k], s_wi[:k]
    return uv, wo, wi


@pytest.fixture(scope="module")
def data():
    return _inputs(N, 30)


@pytest.mark.parametrize("hidden", ref.HIDDEN_WIDTHS)
def test_every_isa_width_dequant_and_space_from_directions(tmp_path, data, hidden):
    """evaluate(uv, wo, wi) on 10⁶ samples equals the numpy reference byte for byte. The three
    output spaces share the network (one seed), so the reference's linear output is decoded
    for sqrt and log1p (pipeline.reference.decode) instead of being run three times."""
    uv, wo, wi = data
    exports = {s: random_export(tmp_path / s, seed=hidden, resolution=64, hd_resolution=16, output_space=s,
                                sizes=ref.layer_sizes(hidden)) for s in SPACES}
    numpy_em = emu.load(exports["linear"], impl="numpy")
    h2, d2 = ref.network_inputs(wo, wi, numpy_em.lift)
    f = numpy_em.features(uv, h2, d2)
    isas = [i for i in emu.supported_isas()]
    assert "scalar" in isas
    for dq in emu.DEQUANTS:
        lin = numpy_em.mlp(f, dq)
        assert np.mean(lin > 0) > 0.2
        for space in SPACES:
            want = ref.decode(lin, space)
            for isa in isas:
                em = emu.load(exports[space], isa=isa, threads=2)
                # The scalar fallback is the slow path: a tenth of the batch.
                k = N // 10 if isa == "scalar" else N
                assert _differ(want[:k], em.evaluate(uv[:k], wo[:k], wi[:k], dq)) == 0, (isa, dq, space)
                if isa != "scalar" and space == "linear":
                    assert _differ(want, em.infer(uv, h2, d2, dq)) == 0, (isa, dq, "infer")
                    assert _differ(want, em.mlp(f, dq)) == 0, (isa, dq, "mlp")


@pytest.fixture(scope="module")
def small_export(tmp_path_factory):
    return random_export(tmp_path_factory.mktemp("fast") / "e", seed=3, resolution=32, hd_resolution=12)


@pytest.mark.parametrize("n", [1, 15, 16, 17, 31, 32, 33, 63, 64, 65, 127, 128, 129, 1000, 4097, 65_537, 70_001])
def test_batch_sizes(small_export, n):
    """Sizes around the block (16), the MLP step (16, 32 with AVX-512's four ymm groups at this
    export's width 32, 64 on the zmm path's four 16-sample groups) and the direction span (128),
    and odd sizes that split into pool chunks of different lengths, on 1 and 2 threads;
    synthesized U too."""
    uv, wo, wi = _inputs(max(n, 256), n)
    uv, wo, wi = uv[:n], wo[:n], wi[:n]
    for synthesis in (None, True):
        want = emu.load(small_export, impl="numpy", synthesis=synthesis).evaluate(uv, wo, wi)
        for isa in emu.supported_isas():
            for threads in (1, 2):
                em = emu.load(small_export, isa=isa, threads=threads, synthesis=synthesis)
                assert _differ(want, em.evaluate(uv, wo, wi)) == 0, (isa, threads, synthesis)


def test_synthesized_u_from_directions(small_export, data):
    """Synthesized U (two lattices, offsets, look-up tables) through the SIMD path on 2·10⁵
    samples, uv over many exemplar periods and beyond float precision."""
    uv, wo, wi = (a[:200_000] for a in data)
    uv = uv * np.float32(37.0)
    for dq in emu.DEQUANTS:
        want = emu.load(small_export, impl="numpy", synthesis=True).evaluate(uv, wo, wi, dq)
        for isa in emu.supported_isas():
            got = emu.load(small_export, isa=isa, synthesis=True).evaluate(uv, wo, wi, dq)
            assert _differ(want, got) == 0, (isa, dq)


def test_plane_edges_read_the_border(small_export):
    """The SIMD path's planes carry a border of one texel (U and the Gaussianized U wrapped, H
    and D their edges repeated), in place of fetch8's wrap and clamp of each tap: coordinates
    on and just past every edge, where a footprint reads the border, give the numpy
    reference's bytes from network inputs, tiled and synthesized."""
    one = np.float32(1.0)
    edge = np.array([0.0, -0.0, 1.0, np.nextafter(one, np.float32(0)), np.nextafter(one, np.float32(2)),
                     np.nextafter(np.float32(0), one), -np.nextafter(np.float32(0), one), -1e-9, 1e-9,
                     -1.0, 2.0, 1 - 1e-9, 0.5 / 32, 0.5 / 12, 1 - 0.5 / 32, 1 - 0.5 / 12, 3.0, -7.0],
                    np.float32)
    g = np.stack(np.meshgrid(edge, edge, indexing="ij"), -1).reshape(-1, 2)
    rng = np.random.default_rng(5)
    n = len(g)
    # Every edge pair as uv, as h2 and as d2, the other inputs random.
    uv = np.concatenate([g, rng.uniform(0, 1, (2 * n, 2))]).astype(np.float32)
    h2 = np.concatenate([rng.uniform(0, 1, (n, 2)), g, rng.uniform(0, 1, (n, 2))]).astype(np.float32)
    d2 = np.concatenate([rng.uniform(0, 1, (2 * n, 2)), g]).astype(np.float32)
    for synthesis in (None, True):
        want = emu.load(small_export, impl="numpy", synthesis=synthesis).infer(uv, h2, d2)
        for isa in emu.supported_isas():
            got = emu.load(small_export, isa=isa, synthesis=synthesis).infer(uv, h2, d2)
            assert _differ(want, got) == 0, (isa, synthesis)


def test_tables_not_finite_take_the_checked_path(small_export):
    """A plane with NaN, inf and values that overflow when interpolated: the flag that lets
    the SIMD path skip the finite check is off, and the bytes still equal the reference's
    (non-finite features are 0)."""
    model = load_export(small_export)
    u, h = model.plane_u.copy(), model.plane_h.copy()
    u[0, 3, 4] = np.nan
    u[5, 7, 1] = np.inf
    u[2, 10, :] = np.float32(3e38)
    h[1, 2, 2] = -np.inf
    model = dataclasses.replace(model, plane_u=u, plane_h=h)
    n = 40_000
    rng = np.random.default_rng(2)
    uv = rng.uniform(0, 1, (n, 2)).astype(np.float32)
    h2 = rng.uniform(0, 1, (n, 2)).astype(np.float32)
    d2 = rng.uniform(0, 1, (n, 2)).astype(np.float32)
    want = emu.Emulator(model, impl="numpy").infer(uv, h2, d2)
    for isa in emu.supported_isas():
        em = emu.Emulator(model, impl="compiled", isa=isa)
        assert em._cmodel.flags & emu.FLAG_FINITE_TABLES == 0
        assert _differ(want, em.infer(uv, h2, d2)) == 0, isa
    assert emu.load(small_export)._cmodel.flags & emu.FLAG_FINITE_TABLES


@pytest.mark.parametrize("dq", emu.DEQUANTS)
def test_requantization_past_int32_takes_the_checked_path(small_export, dq):
    """Scales under which a hidden layer's t = acc * deq * inv reaches past 2^31 (where rint
    gives the integer indefinite, and a clamp after the packs would be wrong): the loader's
    bound sends them to the path that clamps before rounding, and the bytes equal the
    reference's. Most activations saturate at 127 there, so this is the clamp's own test."""
    model = load_export(small_export)
    inv = model.inv_s_in.copy()
    inv[2] = np.float32(1e30)          # layer 2's input: every positive accumulator clamps
    model = dataclasses.replace(model, inv_s_in=inv)
    uv, wo, wi = _inputs(20_000, 5)
    h2, d2 = ref.network_inputs(wo, wi, model.lift)
    want = emu.Emulator(model, impl="numpy").infer(uv, h2, d2, dq)
    assert np.isfinite(want).all() and (want > 0).any()
    for isa in emu.supported_isas():
        got = emu.Emulator(model, impl="compiled", isa=isa).infer(uv, h2, d2, dq)
        assert _differ(want, got) == 0, (isa, dq)


@pytest.mark.parametrize("synthesis", [None, True])
def test_features_past_int32_take_the_checked_path(small_export, synthesis):
    """Finite tables whose features times layer 1's input scale reach past 2^30 (there rint
    could pass int32, and the VNNI paths' clamp of the packed integers would be wrong): the
    loader's feature bound is off, the fast specialization is not taken, and the bytes equal
    the reference's, with tiled and with synthesized U. Most features saturate at +-127."""
    model = load_export(small_export)
    inv = model.inv_s_in.copy()
    inv[0] = np.float32(1e30)
    model = dataclasses.replace(model, inv_s_in=inv)
    uv, wo, wi = _inputs(20_000, 6)
    want = emu.Emulator(model, impl="numpy", synthesis=synthesis).evaluate(uv, wo, wi)
    assert np.isfinite(want).all()
    for isa in emu.supported_isas():
        em = emu.Emulator(model, impl="compiled", isa=isa, synthesis=synthesis)
        assert em._cmodel.flags == emu.FLAG_FINITE_TABLES
        assert _differ(want, em.evaluate(uv, wo, wi)) == 0, (isa, synthesis)
    tame = emu.load(small_export, synthesis=synthesis)._cmodel.flags
    assert tame == emu.FLAG_FINITE_TABLES | emu.FLAG_FEATURES_BOUNDED


def test_callers_rounding_mode_does_not_change_bytes(small_export):
    """The contract needs round-to-nearest-even: a caller that set another rounding mode (here
    upward, through the C library) gets the same bytes; its mode is restored afterwards."""
    libm = ctypes.CDLL("libm.so.6")
    fe_upward = 0x800   # x86-64 <fenv.h>
    uv, wo, wi = _inputs(50_000, 4)
    em = emu.load(small_export)
    want = em.evaluate(uv, wo, wi)
    assert libm.fesetround(fe_upward) == 0
    try:
        got = em.evaluate(uv, wo, wi)
        assert libm.fegetround() == fe_upward
    finally:
        libm.fesetround(0)
    assert _differ(want, got) == 0


def test_two_python_threads_at_once(small_export):
    """ctypes releases the GIL: two threads evaluating at once (the pool runs one batch at a
    time, the other on its own thread) both get their own batch's bytes."""
    em = emu.load(small_export, threads=2)
    batches = [_inputs(300_000, s) for s in (5, 6)]
    want = [em.evaluate(*b) for b in batches]
    got = [None, None]

    def work(k):
        for _ in range(3):
            got[k] = em.evaluate(*batches[k])

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert all(_differ(w, g) == 0 for w, g in zip(want, got))


def _child(export, q):
    uv, wo, wi = _inputs(100_000, 8)
    q.put(emu.load(export, threads=2).evaluate(uv, wo, wi).tobytes())


def test_forked_child_gets_a_pool_of_its_own(small_export):
    """The parent's workers are not copied by fork: the child starts its own pool instead of
    waiting on threads that do not exist."""
    uv, wo, wi = _inputs(100_000, 8)
    want = emu.load(small_export, threads=2).evaluate(uv, wo, wi)   # the parent's pool is up
    ctx = multiprocessing.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(small_export, q))
    p.start()
    got = q.get(timeout=120)
    p.join(timeout=60)
    assert p.exitcode == 0
    assert got == want.tobytes()


def test_out_argument(small_export):
    uv, wo, wi = _inputs(1000, 9)
    em = emu.load(small_export)
    out = np.full((1000, 3), -1, np.float32)
    assert em.evaluate(uv, wo, wi, out=out) is out
    assert _differ(out, em.evaluate(uv, wo, wi)) == 0
    h2, d2 = em.network_inputs(wo, wi)
    assert _differ(em.infer(uv, h2, d2, out=out), out) == 0
    with pytest.raises(ValueError, match="out"):
        em.evaluate(uv, wo, wi, out=np.empty((1000, 3), np.float64))
    with pytest.raises(ValueError, match="out"):
        em.evaluate(uv, wo, wi, out=np.empty((999, 3), np.float32))
    numpy_out = np.empty((1000, 3), np.float32)
    emu.load(small_export, impl="numpy").evaluate(uv, wo, wi, out=numpy_out)
    assert _differ(numpy_out, out) == 0


def test_dot_micro_benchmark_runs():
    """The roofline's micro-benchmark (bench/roofline.py) returns sane rates: the step's
    dependent chain is slower than its independent chains."""
    from bench import roofline
    r = roofline.measure(iters=200_000, repeats=2)
    for kind in ("step", "pair"):
        e = r["instructions"][kind]
        assert e["independent_per_s_1"] > e["dependent_per_s_1"] > 0
    # The mix of steps and fp32 multiplies runs where the path has 32 vector registers.
    assert ("mixed" in r) == (r["isa"] in ("avx512_vnni", "avx512_vnni_zmm"))
    if "mixed" in r:
        mx = r["mixed"]
        assert mx["muls_per_steps"] == [8, 12] and mx["steps_per_s_1"] > 0 and mx["fp32_mul_s_1"] >= 0


def test_multiply_pipe_bound_counts_the_kernels_multiplies():
    """The second bound: the roofline's time a sample plus its fp32 multiplies at the mixed
    loop's cost each. A width-32 zmm sample from directions (orthographic lift, linear output)
    issues 21 + 0.75 multiplies in the fetches, (3 * 32 * 2 + 3) / 16 in the MLP and 56 / 16 in
    the direction mapping; with a multiply costing a step's time the bound is the roofline of
    that many more steps, and with a free multiply it is the roofline."""
    from bench import roofline
    muls = roofline.fp32_muls_per_sample(32, "avx512_vnni_zmm", True, False, "linear")
    assert muls == 21 + 0.75 + (3 * 32 * 2 + 3) / 16 + 56 / 16
    assert roofline.fp32_muls_per_sample(32, "avx512_vnni_zmm", False) == muls - 56 / 16
    step = 1e9
    m = {"isa": "avx512_vnni_zmm", "threads": 2,
         "instructions": {k: {"independent_per_s_1": step, "independent_per_s_2": step} for k in ("step", "pair")},
         "mixed": {"fp32_mul_s_1": 1 / step, "fp32_mul_s_2": 0.0}}
    steps = roofline.ops_per_sample(32, "avx512_vnni_zmm", 8)["step"]
    assert roofline.peak(m, 32, 1) == pytest.approx(step / steps)
    assert roofline.multiply_pipe_peak(m, 32, 1, 8, True, False) == pytest.approx(step / (steps + muls))
    assert roofline.multiply_pipe_peak(m, 32, 2, 8, True, False) == pytest.approx(roofline.peak(m, 32, 2))
    assert roofline.multiply_pipe_peak({**m, "mixed": None}, 32, 1) is None


@pytest.mark.parametrize("bits", [8, 12])
@pytest.mark.parametrize("isa", ["avx2", "avx_vnni", "avx512_vnni", "avx512_vnni_zmm"])
@pytest.mark.parametrize("hidden", ref.HIDDEN_WIDTHS)
def test_roofline_counts_every_multiply_add_once(isa, hidden, bits):
    """The roofline's instruction count of a sample covers the network's multiply-adds exactly
    (a pair is 2 per lane: 16 on 8 lanes, 32 on the zmm path's 16; a step 4 per lane), with
    layer 1 as the ISA's kernel runs it: int16 pairs on AVX2, unsigned-byte steps with VNNI; a
    wide output-layer input (12 bits) as pairs."""
    from bench import roofline
    ops = roofline.ops_per_sample(hidden, isa, bits)
    n = 16 if isa == "avx512_vnni_zmm" else 8
    assert ops["lanes"] == roofline.lanes(isa) == n
    assert ops["pair"] * 2 * n + ops["step"] * 4 * n == ops["macs"] == 24 * hidden + 2 * hidden ** 2 + 3 * hidden
    assert (ops["pair"] > 0) == (isa == "avx2" or bits > 8)
    assert ops["pair"] * 2 * n == 24 * hidden * (isa == "avx2") + 3 * hidden * (bits > 8)


def test_kernel_ab_against_a_commit(tmp_path):
    """bench.kernel_ab builds the compiled emulator of a commit from its own sources (a copy of
    this tree's build where they are the same bytes) and times it beside this tree's, both
    loaded in one worker process (the baseline through its commit's own loader): against HEAD
    both give the same bytes on both frames, every case has both medians; a name that is no
    commit is one clear line."""
    import json
    import subprocess
    import sys

    from conftest import REPO
    cmd = [sys.executable, "-m", "bench.kernel_ab", "--rounds", "2", "--repeats", "1", "--widths", "16",
           "--threads", "1", "--pixels", "4099", "--build-dir", str(tmp_path)]
    r = subprocess.run(cmd + ["--against", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads((tmp_path / "benchmarks" / "kernel_ab.json").read_text())
    assert sorted(r["frame"] for r in doc["rows"]) == ["random", "scene"]
    for row in doc["rows"]:
        assert row["same_bytes"] and row["baseline"]["calls"] == row["this"]["calls"] == 2
        assert row["speedup"] > 0 and row["width"] == 16 and row["threads"] == 1
    md = (tmp_path / "benchmarks" / "kernel_ab.md").read_text()
    assert doc["against_commit"] and "| 16 | 1 | random |" in md and "| 16 | 1 | scene |" in md
    # HEAD's emulator sources are this tree's unless they were edited since: then compiled
    edited = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", "infer_cuda/qtp_cpu.cpp",
                             "infer_cuda/qtp_simd.h", "infer_cuda/qtp_synth_scalar.h"], cwd=REPO).returncode
    assert doc["baseline_build"] == ("compiled" if edited else "copied")
    bad = subprocess.run(cmd + ["--against", "no-such-commit"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "no-such-commit: not a commit" in bad.stderr and "Traceback" not in bad.stderr


def test_kernel_ab_legacy_loader_gives_one_scale_per_layer(tmp_path):
    """kernel_ab's loader for a baseline emulator from before format 4: an export with one weight
    scale per layer comes back with deq and s_w as float32 [L] holding each layer's value; one
    whose rows differ is refused with a line naming the folder."""
    from bench.kernel_ab import _legacy_scales
    from pipeline.errors import UserError

    load = _legacy_scales(load_export)
    one = random_export(tmp_path / "tensor", seed=3, weight_scale="tensor")
    m, full = load(one), load_export(one)
    for got, rows in ((m.deq, full.deq), (m.s_w, full.s_w)):
        assert got.dtype == np.float32 and got.shape == (len(rows),)
        assert [float(v) for v in got] == [float(r[0]) for r in rows]
        assert all(np.all(r == r[0]) for r in rows)
    per_row = random_export(tmp_path / "row", seed=3, weight_scale="row")
    with pytest.raises(UserError, match="row.*before format 4"):
        load(per_row)
