"""CPU integer emulator: the numpy reference against independent oracles (exact texel values,
float64 bilinear, int64 dot products, step-by-step half rounding), and the compiled path against
the numpy reference byte for byte on 10^6 random feature vectors and on real-style inputs."""
from __future__ import annotations

import numpy as np
import pytest

from infer_cuda import emulator as emu
from bench.synthetic import random_export
from pipeline import reference
from pipeline.directions import heldout_pairs

N_RANDOM = 1_000_000


def same_bytes(a, b) -> int:
    """Number of float32 values whose bit patterns differ (the 'exact' comparison mode)."""
    a, b = np.ascontiguousarray(a, np.float32), np.ascontiguousarray(b, np.float32)
    assert a.shape == b.shape
    return int(np.count_nonzero(a.view(np.uint32) != b.view(np.uint32)))


@pytest.fixture(scope="module", params=["linear", "log1p"])
def export(request, tmp_path_factory):
    return random_export(tmp_path_factory.mktemp("exp") / request.param, seed=5, resolution=32,
                         hd_resolution=8, output_space=request.param)


@pytest.fixture(scope="module")
def linear_export(tmp_path_factory):
    return random_export(tmp_path_factory.mktemp("lin"), seed=9, resolution=16, hd_resolution=8)


def test_texel_centres_are_exact(linear_export):
    em = emu.load(linear_export, impl="numpy")
    m = em.model
    r, n = m.plane_u.shape[1], m.plane_h.shape[1]
    yx = np.array([(0, 0), (3, 7), (r - 1, r - 1), (5, 0)])
    uv = ((yx[:, ::-1] + 0.5) / r).astype(np.float32)
    yxh = np.array([(0, 0), (2, 5), (n - 1, n - 1), (n - 1, 0)])
    sq = ((yxh[:, ::-1] + 0.5) / n).astype(np.float32)
    f = em.features(uv, sq, sq)
    assert np.array_equal(f[:, 8:16], m.plane_u[:, yx[:, 0], yx[:, 1]].T)
    assert np.array_equal(f[:, 0:8], m.plane_h[:, yxh[:, 0], yxh[:, 1]].T)
    assert np.array_equal(f[:, 16:24], m.plane_d[:, yxh[:, 0], yxh[:, 1]].T)
    # U wraps by whole tiles; H/D clamp to the edge texel outside [0,1] and at the border.
    f2 = em.features(uv + np.float32([3, -2]), sq, sq)
    assert np.array_equal(f2, f)
    edge = em.features(uv, np.float32([[-5, 7]] * 4), np.float32([[0.0, 1.0]] * 4))
    assert np.array_equal(edge[:, 0:8], np.repeat(m.plane_h[:, n - 1, 0][None], 4, 0))
    assert np.array_equal(edge[:, 16:24], np.repeat(m.plane_d[:, n - 1, 0][None], 4, 0))


def _bilinear64(plane, s, wrap):
    c, rows, cols = plane.shape
    s = s.astype(np.float64)
    s = s - np.floor(s) if wrap else np.clip(s, 0, 1)
    x, y = s[:, 0] * cols - 0.5, s[:, 1] * rows - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    idx = (lambda i, n: i % n) if wrap else (lambda i, n: np.clip(i, 0, n - 1))
    p = plane.astype(np.float64)
    v = lambda yy, xx: p[:, idx(yy, rows), idx(xx, cols)].T
    return ((v(y0, x0) * (1 - fx)[:, None] + v(y0, x0 + 1) * fx[:, None]) * (1 - fy)[:, None]
            + (v(y0 + 1, x0) * (1 - fx)[:, None] + v(y0 + 1, x0 + 1) * fx[:, None]) * fy[:, None])


def test_bilinear_against_float64(linear_export):
    em = emu.load(linear_export, impl="numpy")
    m = em.model
    rng = np.random.default_rng(0)
    uv = rng.uniform(-2, 3, (5000, 2)).astype(np.float32)
    sq = rng.uniform(-0.2, 1.2, (5000, 2)).astype(np.float32)
    f = em.features(uv, sq, sq).astype(np.float64)
    np.testing.assert_allclose(f[:, 8:16], _bilinear64(m.plane_u, uv, True), rtol=0, atol=2e-6)
    np.testing.assert_allclose(f[:, 0:8], _bilinear64(m.plane_h, sq, False), rtol=0, atol=2e-6)


def test_non_finite_inputs_are_defined(export):
    ems = [emu.load(export, impl="numpy"), emu.load(export, impl="compiled")]
    bad = np.float32([np.nan, np.inf, -np.inf, 1e30, -1e30, 0.5])
    uv = np.stack(np.meshgrid(bad, bad), -1).reshape(-1, 2)
    outs = []
    for em in ems:
        f = em.features(uv, uv[::-1], uv)
        assert np.all(np.isfinite(f))
        nonfinite_uv = ~np.all(np.isfinite(uv), axis=1)
        assert np.all(f[nonfinite_uv, 8:16] == 0)           # that plane's features become 0
        feats = np.where(np.arange(24) % 5 == 0, np.nan, 1.0).astype(np.float32)[None].repeat(4, 0)
        feats[1] = np.inf
        feats[2] = 1e38
        for dq in emu.DEQUANTS:
            r = em.mlp(feats, dq)
            assert np.all(np.isfinite(r)) and np.all(r >= 0)
        wi = np.float32([[0, 0, 0], [np.nan, 0, 1], [0, 0, -1], [1, 0, 0]])
        rgb = em.evaluate(uv[:4], wi, wi[::-1])
        assert np.all(np.isfinite(rgb))
        outs.append((f, rgb))
    assert same_bytes(outs[0][0], outs[1][0]) == 0 and same_bytes(outs[0][1], outs[1][1]) == 0


def test_trace_against_int64_and_half_steps(linear_export):
    em = emu.load(linear_export, impl="numpy")
    m = em.model
    rng = np.random.default_rng(2)
    f = rng.normal(0, 0.8, (20000, 24)).astype(np.float32)
    for dq in emu.DEQUANTS:
        t = em.mlp_trace(f, dq)
        q = np.clip(np.rint(f.astype(np.float32) * m.inv_s_in[0]), -127, 127).astype(np.int64)
        assert np.array_equal(t["q"][0], q)
        for l, w in enumerate(m.weights):
            acc = t["q"][l].astype(np.int64) @ w.astype(np.int64).T
            assert np.array_equal(t["acc"][l], acc)
            assert np.abs(acc).max() <= 32 * 127 * 127
            if l < 3:
                y = np.maximum(acc, 0).astype(np.float32) * m.deq[l]
                if dq == "half":
                    y = np.array([float(np.float16(v)) for v in y.ravel()[:2000]], np.float32)
                    assert np.array_equal(t["y"][l].ravel()[:2000], y)
                    y = t["y"][l]
                assert np.array_equal(t["q"][l + 1], np.clip(np.rint(y * m.inv_s_in[l + 1]), -127, 127))
        out = np.maximum(t["acc"][3], 0).astype(np.float32) * m.deq[3]
        assert np.array_equal(t["rgb"], out)
        assert 0.001 < np.mean(np.abs(t["q"][0]) == 127) < 0.05        # the fixture does saturate a little
        assert np.array_equal(em.mlp(f, dq), t["rgb"])


def test_expm1_decode_accuracy():
    y = np.linspace(0, 12, 200001, dtype=np.float32)
    got = reference.qtp_expm1(y).astype(np.float64)
    ref = np.expm1(y.astype(np.float64))
    rel = np.abs(got - ref) / np.maximum(ref, 1.0)
    assert rel.max() < 4e-7


@pytest.mark.parametrize("dequant", emu.DEQUANTS)
def test_compiled_equals_numpy_on_random_features(export, dequant):
    # 10^6 vectors for the linear model; the log1p decode adds only the output step, 2*10^5.
    # 2·10⁵ with saturating values here; tests/test_infer_fast.py runs 10⁶ of every width and space.
    n = N_RANDOM // 5
    rng = np.random.default_rng(11)
    f = rng.normal(0, 0.7, (n, 24)).astype(np.float32)
    f[::97, 3] = 1e6        # saturating values
    ref = emu.load(export, impl="numpy").mlp(f, dequant)
    for isa in emu.supported_isas():
        got = emu.load(export, impl="compiled", isa=isa).mlp(f, dequant)
        assert same_bytes(ref, got) == 0, isa
    # An odd batch size exercises the padded last block and the thread split.
    got = emu.load(export, threads=2).mlp(f[:70001], dequant)
    assert same_bytes(ref[:70001], got) == 0


@pytest.mark.parametrize("dequant", emu.DEQUANTS)
def test_compiled_equals_numpy_end_to_end(export, dequant):
    """Real-style inputs: every texel of a 32x32 tile for held-out direction pairs, through
    pipeline.directions; plus uv far outside [0,1) and coordinates rounded to fp16 (kernel inputs)."""
    pairs = heldout_pairs(12, seed=3, dtype=np.float32)
    em_n, em_c = emu.load(export, impl="numpy"), emu.load(export)
    r = 32
    c = ((np.arange(r) + 0.5) / r).astype(np.float32)
    uv = np.stack(np.meshgrid(c, c), -1).reshape(-1, 2)
    uv_all = np.tile(uv, (len(pairs.wo), 1))
    wo = np.repeat(pairs.wo, len(uv), 0)
    wi = np.repeat(pairs.wi, len(uv), 0)
    a = em_n.evaluate(uv_all, wo, wi, dequant)
    assert same_bytes(a, em_c.evaluate(uv_all, wo, wi, dequant)) == 0
    assert np.mean(a > 0) > 0.3
    rng = np.random.default_rng(4)
    uvf = rng.uniform(-1e4, 1e4, (50000, 2)).astype(np.float16).astype(np.float32)
    sq = rng.uniform(0, 1, (50000, 4)).astype(np.float16).astype(np.float32)
    assert same_bytes(em_n.infer(uvf, sq[:, :2], sq[:, 2:], dequant), em_c.infer(uvf, sq[:, :2], sq[:, 2:], dequant)) == 0
    for isa in emu.supported_isas():
        got = emu.load(export, isa=isa).infer(uvf, sq[:, :2], sq[:, 2:], dequant)
        assert same_bytes(em_n.infer(uvf, sq[:, :2], sq[:, 2:], dequant), got) == 0, isa


def test_batch_shapes_and_errors(linear_export):
    em = emu.load(linear_export)
    uv = np.zeros((2, 3, 2), np.float32)
    assert em.features(uv, uv, uv).shape == (2, 3, 24)
    assert em.infer(uv, np.zeros(2, np.float32) + 0.5, uv).shape == (2, 3, 3)
    assert em.mlp(np.zeros((0, 24), np.float32)).shape == (0, 3)
    with pytest.raises(ValueError, match="dequant"):
        em.mlp(np.zeros((1, 24), np.float32), "bf16")
    with pytest.raises(ValueError, match="impl"):
        emu.load(linear_export, impl="gpu")


def test_edge_coordinates_all_paths(export):
    """Coordinates on texel centres, tile edges and just outside them, -0.0, huge and tiny: the
    SIMD coordinate code (infer) and the scalar one (features) against numpy, every ISA."""
    edge = np.float32([0.0, -0.0, 1.0, -1e-8, 1e-8, 0.99999994, 1.0000001, 0.5, 1 / 64, 63 / 64, -1.0,
                       2.0, 1e9, -1e9, 3.4e38, 7.0 / 32, -7.0 / 32, 0.015625])
    a, b = np.meshgrid(edge, edge)
    pts = np.stack([a.ravel(), b.ravel()], -1)
    h2, d2 = pts[::-1].copy(), np.roll(pts, 7, axis=0)
    em_n = emu.load(export, impl="numpy")
    for dq in emu.DEQUANTS:
        want = em_n.infer(pts, h2, d2, dq)
        for isa in emu.supported_isas():
            em = emu.load(export, isa=isa)
            assert same_bytes(want, em.infer(pts, h2, d2, dq)) == 0, (isa, dq)
    assert same_bytes(em_n.features(pts, h2, d2), emu.load(export).features(pts, h2, d2)) == 0


@pytest.mark.parametrize("hidden", [h for h in reference.HIDDEN_WIDTHS if h != 32])
def test_every_hidden_width_compiled_equals_numpy(tmp_path, hidden):
    """The compiled path is instantiated for each width of HIDDEN_WIDTHS (32 is the fixture's):
    same bytes as the reference, every ISA, both dequant variants, features and end to end."""
    ex = random_export(tmp_path / "e", seed=hidden, resolution=16, hd_resolution=8,
                       sizes=reference.layer_sizes(hidden), output_space="log1p")
    rng = np.random.default_rng(hidden)
    n = 60_000
    uv = rng.uniform(-2, 3, (n, 2)).astype(np.float32)
    h2, d2 = rng.random((n, 2), dtype=np.float32), rng.random((n, 2), dtype=np.float32)
    em_n = emu.load(ex, impl="numpy")
    f = em_n.features(uv, h2, d2)
    for dq in emu.DEQUANTS:
        want = em_n.infer(uv, h2, d2, dq)
        assert np.mean(want > 0) > 0.2
        for isa in emu.supported_isas():
            em_c = emu.load(ex, isa=isa)
            assert same_bytes(want, em_c.infer(uv, h2, d2, dq)) == 0, (isa, dq)
            assert same_bytes(want, em_c.mlp(f, dq)) == 0, (isa, dq)


def test_sqrt_output_space_decodes_by_squaring(tmp_path):
    """A sqrt model's output is y·y (one fp32 multiply): numpy, every compiled ISA and both
    dequant variants give the same bytes, equal to the linear network's output squared."""
    ex = random_export(tmp_path / "sq", seed=5, resolution=16, hd_resolution=8, output_space="sqrt")
    header = (ex / "quant_params.h").read_text()
    # Its own define, and none an older reader would take for linear.
    assert "#define QTP_OUTPUT_SPACE 2" in header and "QTP_OUTPUT_LOG1P" not in header
    rng = np.random.default_rng(3)
    f = rng.normal(0, 0.7, (50_001, 24)).astype(np.float32)
    # The same seed without the decode: the same weights and scales.
    lin = emu.load(random_export(tmp_path / "lin", seed=5, resolution=16, hd_resolution=8), impl="numpy")
    numpy_em = emu.load(ex, impl="numpy")
    for dequant in emu.DEQUANTS:
        want = numpy_em.mlp(f, dequant)
        y = lin.mlp(f, dequant)
        assert np.mean(y > 0) > 0.2 and same_bytes(want, y * y) == 0
        for isa in emu.supported_isas():
            assert same_bytes(want, emu.load(ex, impl="compiled", isa=isa).mlp(f, dequant)) == 0, isa
    # The decode itself: y·y in float32, against float64 squares rounded once.
    yv = np.linspace(0, 200, 100_003, dtype=np.float32)
    assert same_bytes(reference.decode(yv, "sqrt"), (yv.astype(np.float64) ** 2).astype(np.float32)) == 0
    # onnxruntime's integer graph ends with the same Mul: the emulator's bytes (ties aside).
    from bench import onnx_peer
    sess = onnx_peer.session(numpy_em.model, threads=1, graph="integer")
    got = sess.run(["rgb"], {"features": f[:20_000]})[0]
    want = numpy_em.mlp(f[:20_000], "fp32")
    assert np.mean(np.all(got.view(np.uint32) == want.view(np.uint32), axis=1)) > 0.99
