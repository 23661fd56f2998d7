"""Synthesis of the U plane (docs/synthesis.md): the curve and its Newton inversion against an
independent bisection, the FFT autocovariance against a direct sum, histograms and repetition of
synthesized against tiled output, the export format 2, and the same bytes from the numpy
reference and every ISA of the compiled emulator."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bench.synthetic import random_export
from infer_cuda import emulator as emu
from pipeline import reference as ref, synthesis as syn
from pipeline.config import ConfigError, load_config
from pipeline.formats.export import ExportError, load as load_export


def _bisect_inverse(x, p0, p1, iters=80):
    """t with x(t) = x by plain bisection on the Bernstein form (independent of invert_x)."""
    lo, hi = np.zeros_like(x), np.ones_like(x)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        s = 1 - mid
        xm = 3 * p0[0] * mid * s * s + 3 * p1[0] * mid * mid * s + mid ** 3
        below = xm < x
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def _random_monotone_points(rng):
    while True:
        p = rng.uniform(0, 1, 4)
        try:
            return syn.check_curve([(0, 0), (p[0], p[1]), (p[2], p[3]), (1, 1)])
        except syn.SynthesisError:
            continue


def test_newton_inversion_matches_bisection_for_random_curves():
    rng = np.random.default_rng(0)
    x = np.linspace(0, 1, 4001)
    for _ in range(40):
        pts = _random_monotone_points(rng)
        t = syn.invert_x(x, pts[1], pts[2])
        assert np.max(np.abs(t - _bisect_inverse(x, pts[1], pts[2]))) <= 1e-6
        assert np.max(np.abs(syn.bezier(t, pts[1], pts[2])[0] - x)) <= 1e-9
    # Inner points at the corners make x'(t) vanish at an end: the bracket still converges.
    for p0, p1 in (((0, 0), (1, 1)), ((0, 0.5), (0, 0.5))):
        t = syn.invert_x(x, p0, p1)
        assert np.max(np.abs(t - _bisect_inverse(x, p0, p1))) <= 1e-6
    # On the edge of monotone, x'(0.5) = 0 inside: x(t) - 0.5 = 4(t - 0.5)^3 leaves t fixed only to
    # the cube root of float64's resolution (~3e-6), so the check there is on x itself.
    t = syn.invert_x(x, (1, 0), (0, 1))
    assert np.max(np.abs(syn.bezier(t, (1, 0), (0, 1))[0] - x)) <= 1e-12


def test_identity_curve_is_the_raw_acf():
    a = np.random.default_rng(1).uniform(0, 1, 10000)
    assert np.max(np.abs(syn.apply_curve(a, syn.IDENTITY) - a)) <= 1e-12
    plane = np.random.default_rng(2).normal(size=(8, 24, 24)).astype(np.float32)
    acf = syn.autocovariance(plane[0]).reshape(-1)
    want = np.random.default_rng(5).choice(acf.size, size=64, p=acf / acf.sum())
    dy, dx = np.divmod(want, 24)
    got = syn.offset_table(plane, syn.IDENTITY, seed=5, n=64)
    assert np.array_equal(got, np.stack([dx / 24, dy / 24], 1).astype(np.float32))
    steep = syn.apply_curve(a, syn.STEEP)
    assert np.all(steep <= a + 1e-12) and np.all(np.diff(syn.apply_curve(np.sort(a), syn.STEEP)) >= -1e-12)


def test_fft_autocovariance_equals_direct_sum():
    x = np.random.default_rng(3).normal(size=(6, 9))
    c = x - x.mean()
    direct = np.array([[np.mean(c * np.roll(np.roll(c, -dy, 0), -dx, 1)) for dx in range(9)] for dy in range(6)])
    direct = (direct - direct.min()) / (direct.max() - direct.min())
    assert np.allclose(syn.autocovariance(x), direct, atol=1e-12)
    assert np.all(syn.autocovariance(np.full((4, 4), 3.0)) == 0)


@pytest.mark.parametrize("curve,needle", [
    ([[0, 0], [0.5, 0.5], [1, 1]], "four"),
    ([[0, 0.1], [0.3, 0.3], [0.6, 0.6], [1, 1]], "start at [0, 0]"),
    ([[0, 0], [0.3, 0.3], [0.6, 0.6], [1, 0.9]], "end at [1, 1]"),
    ([[0, 0], [0.5, 1.5], [0.6, -0.5], [1, 1]], "not monotone: y"),
    ([[0, 0], [1.2, 0.3], [-0.3, 0.6], [1, 1]], "not monotone: x"),
    ("steep", "four"),
])
def test_config_refuses_bad_curves(curve, needle):
    with pytest.raises(ConfigError, match="synthesis.curve") as e:
        load_config("smoke", overrides=[f"synthesis.curve={json.dumps(curve)}"])
    assert needle in str(e.value)


def test_config_refuses_bad_tile_scale_and_directions():
    with pytest.raises(ConfigError, match="synthesis.tile_scale"):
        load_config("smoke", overrides=["synthesis.tile_scale=0"])
    with pytest.raises(ConfigError, match="synthesis.n_offsets"):
        load_config("smoke", overrides=["synthesis.n_offsets=1000"])
    with pytest.raises(ConfigError, match="synthesize.wi"):
        load_config("smoke", overrides=["synthesize.wi=[0, 0, -1]"])


def test_sinpi_and_gaussianize():
    x = np.linspace(0, 1, 100001, dtype=np.float32)
    assert np.max(np.abs(ref.qtp_sinpi(x) - np.sin(np.pi * x.astype(np.float64)))) <= 1e-6
    assert np.all(ref.qtp_sinpi(x) >= 0)
    rng = np.random.default_rng(4)
    plane = np.exp(rng.normal(size=(8, 32, 32))).astype(np.float32)        # skewed marginals
    g, lut = syn.gaussianize(plane, 4096)
    from scipy.special import ndtri
    levels = np.sort(ndtri((np.arange(1024) + 0.5) / 1024) / 6 + 0.5)
    assert np.allclose(np.sort(g[3].reshape(-1)), levels, atol=1e-6)
    # Where the Gaussian value lies inside the LUT's range, LUT(g) gives the texel back.
    inner = (g > 0.01) & (g < 0.99)
    back = np.array([np.interp(g[c], (np.arange(4096) + 0.5) / 4096, lut[c]) for c in range(8)])
    assert np.max(np.abs(back - plane)[inner] / np.ptp(plane)) < 0.01


def _structured_u(res=48, seed=6):
    """A U plane with skewed, differently shaped marginals and spatial correlation (tileable)."""
    rng = np.random.default_rng(seed)
    k = np.fft.fftfreq(res)
    lowpass = np.exp(-(k[:, None] ** 2 + k[None, :] ** 2) / (2 * 0.08 ** 2))
    planes = []
    for c in range(8):
        f = np.real(np.fft.ifft2(np.fft.fft2(rng.normal(size=(res, res))) * lowpass))
        f = (f - f.mean()) / f.std()
        planes.append([np.exp(f), np.tanh(2 * f), f ** 2, np.abs(f)][c % 4] * (1 + c))
    return np.array(planes, np.float32)


def _patch_uv(samples_per_period, periods):
    n = samples_per_period * periods
    c = ((np.arange(n, dtype=np.float32) + np.float32(0.5)) / np.float32(samples_per_period))
    uu, vv = np.meshgrid(c, c)
    return np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float32), n


def test_histograms_kept_and_repetition_removed():
    u = _structured_u()
    s = syn.prepare(u, 2.0, syn.IDENTITY, seed=0, n_offsets=1024, lut_size=4096)
    uv, n = _patch_uv(48, 4)                                   # 4×4 exemplar periods
    out = ref.synth_fetch(s.plane_g, s.lut, s.offsets, s.tile_scale, uv)
    tiled = ref.fetch_bilinear(u, uv, True)
    qs = (np.arange(2048) + 0.5) / 2048
    for c in range(8):
        w1 = np.mean(np.abs(np.quantile(u[c], qs) - np.quantile(out[:, c], qs)))
        assert w1 <= 0.02 * np.ptp(u[c]), (c, w1 / np.ptp(u[c]))

    def acf_at_period(img):
        x = img - img.mean()
        f = np.fft.rfft2(x)
        a = np.fft.irfft2(f * np.conj(f), s=x.shape)
        return a[0, 48] / a[0, 0], a[48, 0] / a[0, 0]

    # Tiled output repeats exactly at the exemplar period; synthesized output does not.
    assert min(acf_at_period(tiled[:, 0].reshape(n, n))) >= 0.99
    assert max(acf_at_period(out[:, 0].reshape(n, n))) <= 0.3


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth")
    # The current format, with one weight scale per layer as format 1 holds it: the same network.
    v2 = random_export(d / "v2", seed=9, resolution=24, hd_resolution=6, weight_scale="tensor")
    v1 = random_export(d / "v1", seed=9, resolution=24, hd_resolution=6, format_version=1)
    return v1, v2


def _inputs(n=20000, seed=0):
    rng = np.random.default_rng(seed)
    uv = rng.uniform(-30, 30, (n, 2)).astype(np.float32)
    uv[:6] = [[np.nan, 0.2], [np.inf, 1], [1e30, -1e30], [-2.5e7, 3.25], [0.5, 0.25], [-0.0, 1.0]]
    return uv, rng.uniform(0, 1, (n, 2)).astype(np.float32), rng.uniform(-0.1, 1.1, (n, 2)).astype(np.float32)


def test_reference_and_compiled_agree_byte_for_byte(exports):
    _, v2 = exports
    uv, h2, d2 = _inputs()
    model = load_export(v2)
    other = model.synthesis.with_curve(model.plane_u, syn.STEEP, seed=3, tile_scale=0.75)
    for tables in (True, other):
        want = emu.load(v2, "numpy", synthesis=tables)
        f_ref, rgb_ref = want.features(uv, h2, d2), want.infer(uv, h2, d2)
        assert np.all(f_ref[:2, 8:16] == 0) and np.all(np.isfinite(rgb_ref))
        for isa in emu.supported_isas():
            got = emu.load(v2, "compiled", isa=isa, synthesis=tables)
            assert np.array_equal(got.features(uv, h2, d2).view(np.uint32), f_ref.view(np.uint32)), isa
            for dq in emu.DEQUANTS:
                a = got.infer(uv, h2, d2, dq)
                b = rgb_ref if dq == "fp32" else want.infer(uv, h2, d2, dq)
                assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), (isa, dq)


def test_synthesis_off_gives_version_1_bytes(exports):
    v1, v2 = exports
    uv, h2, d2 = _inputs(seed=1)
    for impl in emu.EMULATORS if hasattr(emu, "EMULATORS") else ("numpy", "compiled"):
        a = emu.load(v1, impl).infer(uv, h2, d2)
        b = emu.load(v2, impl).infer(uv, h2, d2)
        assert np.array_equal(a.view(np.uint32), b.view(np.uint32))
    for name in ("weights.i8", "plane_u.f32", "plane_h.f32", "plane_d.f32"):
        assert (v1 / name).read_bytes() == (v2 / name).read_bytes()
    with pytest.raises(ValueError, match="format 1 holds no synthesis"):
        emu.load(v1, synthesis=True)


def test_export_2_round_trip_and_corruption(exports, tmp_path):
    import shutil
    _, v2 = exports
    m = load_export(v2)
    s = m.synthesis
    assert s.plane_g.shape == m.plane_u.shape and s.lut.shape == (8, 8192) and s.offsets.shape == (2048, 2)
    assert m.model_json["synthesis"]["curve"] == [list(p) for p in syn.IDENTITY]
    again = syn.prepare(m.plane_u, 2.0, syn.IDENTITY, 0)
    assert np.array_equal(again.offsets, s.offsets) and np.array_equal(again.lut, s.lut)
    bad = tmp_path / "bad"
    shutil.copytree(v2, bad)
    b = bytearray((bad / "synth_offsets.f32").read_bytes())
    b[5] ^= 0x40
    (bad / "synth_offsets.f32").write_bytes(bytes(b))
    with pytest.raises(ExportError, match="synth_offsets.f32: sha256"):
        load_export(bad)
    (bad / "synth_offsets.f32").unlink()
    with pytest.raises(ExportError, match="synth_offsets.f32: missing"):
        load_export(bad)


def img_ok(path) -> bool:
    from pipeline.io import read_exr
    img = read_exr(path)
    return img.ndim == 3 and bool(np.all(np.isfinite(img))) and float(img.max()) > 0


def test_repetition_score_and_procedural_comparison():
    """The repetition score is 1 for a tiled patch, near 0 for white noise and for a procedural
    material generated over the whole surface (synth.materials.generate(periods=…)), whose
    exemplar (periods 1) keeps its bytes; against_procedural gives 0 for the image itself."""
    from bench import synthesize as bs
    from synth.materials import generate

    rng = np.random.default_rng(0)
    tile = rng.random((32, 32))
    tiled = np.tile(tile, (4, 4))
    assert bs.repetition_score([bs._norm_acf(tiled)], 4) > 0.999
    assert abs(bs.repetition_score([bs._norm_acf(rng.random((128, 128)))], 4)) < 0.1
    cfg = load_config("default", material="leather")
    one = generate(cfg.material, 32, cfg.synth.height_scale)
    again = generate(cfg.material, 32, cfg.synth.height_scale, periods=1)
    assert one.height.tobytes() == again.height.tobytes()
    big = generate(cfg.material, 32, cfg.synth.height_scale, periods=4)
    assert big.resolution == 128 and abs(big.height.max() * 4 - one.height.max()) < 0.2 * one.height.max()
    assert bs.repetition_score([bs._norm_acf(big.height)], 4) < 0.3
    assert bs.repetition_score([bs._norm_acf(np.tile(one.height, (4, 4)))], 4) > 0.999
    rgb = np.repeat(big.base_color[..., :1], 3, 2)
    same = bs.against_procedural(rgb, rgb, 4, 32)
    assert same["w1_share"] == 0 and same["acf_rmse"] == 0
    import dataclasses
    with pytest.raises(ConfigError, match="not procedural"):
        generate(dataclasses.replace(cfg.material, generator="image"), 8, periods=2)


def test_make_synthesize_on_smoke(smoke_build):
    """make synthesize PROFILE=smoke: the trained export's patch four ways, as EXR and PNG, the
    panel, statistics that tell tiled from synthesized, the cost, and a section in make report."""
    import os
    import subprocess

    from conftest import REPO
    from pipeline.io import read_exr

    env = dict(os.environ, BTF_BUILD=str(smoke_build))
    r = subprocess.run(["make", "-s", "synthesize", "PROFILE=smoke", "MATERIAL=leather"], cwd=REPO,
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    out = smoke_build / "smoke" / "leather" / "synthesize"
    cfg = load_config("smoke")
    for name in ("tiled", "identity", "steep", "curve"):
        img = read_exr(out / f"{name}.exr")
        assert img.shape == (cfg.synthesize.size, cfg.synthesize.size, 3) and np.all(np.isfinite(img))
        assert (out / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads((out / "synthesis.json").read_text())
    st = res["statistics"]
    assert st["tiled"]["repetition_u"] >= 0.99 and st["identity"]["repetition_u"] <= 0.3
    # Structure: every channel's autocovariance error, the repetition score over whole-period
    # lags (tiling: 1), and the rendered patches against the procedural material generated
    # over the whole surface (Mitsuba), whose own repetition score is low.
    assert len(st["curve"]["acf_rmse_per_channel"]) == 8
    assert st["tiled"]["repetition_score_u"] >= 0.99 and st["tiled"]["repetition_score_image"] >= 0.99
    assert st["curve"]["repetition_score_u"] < 0.5 and st["curve"]["repetition_score_image"] < 0.5
    proc = res["procedural"]
    assert proc["available"] and proc["texels"] == cfg.synthesize.periods * cfg.synth.resolution
    assert proc["repetition_score_image"] < 0.5 and set(proc["variants"]) == set(st)
    assert img_ok(out / "procedural.exr")
    assert res["settings"]["curves"]["curve"] == [list(p) for p in cfg.synthesis.curve]
    assert res["timing"]["ratio_median"] > 0 and res["timing"]["tiled"]["isa"] in emu.ISAS
    assert "## Quality" in (out / "synthesis.md").read_text()
    # make report shows the table and the panel (in-process: the target is tested elsewhere).
    from bench.report import write_summary
    write_summary(smoke_build / "smoke")
    summary = (smoke_build / "smoke" / "summary" / "summary.md").read_text()
    assert "## Synthesis of U" in summary and "| identity " in summary
