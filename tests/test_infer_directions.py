"""Directions in (issue: inference from directions): the contract's fixed fp32 sequence
(pipeline.reference.network_inputs) against an independent float64 computation
(pipeline.directions) and closed-form values, and the compiled path, scalar and AVX2, against
it byte for byte, alone and fused into evaluate."""
from __future__ import annotations

import numpy as np
import pytest

from bench.synthetic import random_export, special_direction_pairs
from infer_cuda import emulator as emu
from pipeline import directions as D
from pipeline import reference as ref

LIFTS = ("orthographic", "equal_area")


def _bits_equal(a, b) -> bool:
    return np.array_equal(np.asarray(a, np.float32).view(np.uint32), np.asarray(b, np.float32).view(np.uint32))


def _random_dirs(n: int, seed: int):
    rng = np.random.default_rng(seed)
    wo = rng.normal(size=(n, 3)).astype(np.float32)
    wi = rng.normal(size=(n, 3)).astype(np.float32)
    so, si = special_direction_pairs()
    wo[:len(so)], wi[:len(si)] = so, si
    return wo, wi


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    return random_export(tmp_path_factory.mktemp("dirs") / "exp", seed=5, resolution=16, hd_resolution=8)


def test_atan4_polynomial():
    q = np.linspace(-1, 1, 2_000_001, dtype=np.float32)
    t = ref.qtp_atan4(q)
    err = np.abs(t.astype(np.float64) - 4 / np.pi * np.arctan(q.astype(np.float64)))
    assert err.max() < 2e-7
    assert ref.qtp_atan4(np.float32(1)) == 1 and ref.qtp_atan4(np.float32(-1)) == -1
    assert np.all(np.diff(t) >= 0)          # monotone: the map never folds back
    assert np.array_equal(ref.qtp_atan4(-q), -t)   # odd


@pytest.mark.parametrize("lift", LIFTS)
def test_sequence_matches_float64_maps(lift):
    """Away from the pole of h, where φ_h is ill-conditioned, the fp32 sequence is the float64
    half/difference vectors and inverse concentric map to 1e-5 (1/4000 of a texel of a 25² plane)."""
    rng = np.random.default_rng(2)
    so, si = rng.random((200_000, 2)), rng.random((200_000, 2))
    wo, wi = D.square_to_hemisphere(so, lift), D.square_to_hemisphere(si, lift)
    h, d = D.half_diff(wo, wi)
    h2, d2 = ref.network_inputs(wo.astype(np.float32), wi.astype(np.float32), lift)
    assert h2.dtype == np.float32 and d2.dtype == np.float32
    assert np.abs(h2 - D.hemisphere_to_square(h, lift)).max() < 2e-6
    far = np.hypot(h[:, 0], h[:, 1]) > 0.05
    assert np.abs(d2[far] - D.hemisphere_to_square(d[far], lift)).max() < 1e-5


@pytest.mark.parametrize("lift", LIFTS)
def test_defined_cases(lift):
    one = np.float32
    # Zero, NaN and infinite directions are the pole; with the other one at the pole too, h and
    # d are at the centre of the square.
    bad = np.array([[0, 0, 0], [np.nan, 0, 1], [0, np.inf, 0], [1e20, 0, 1]], np.float32)
    h2, d2 = ref.network_inputs(bad, np.array([0, 0, 1], np.float32), lift)
    assert np.all(h2 == 0.5) and np.all(d2 == 0.5)
    # wo = -wi: h at the pole, d = wi.
    w = np.array([[1, 0, 0]], np.float32)
    h2, d2 = ref.network_inputs(w, -w, lift)
    assert np.all(h2 == 0.5) and np.array_equal(d2, np.array([[0, 0.5]], one))
    # wo = wi: h = wo, d at the pole (to rounding).
    rng = np.random.default_rng(3)
    v = rng.normal(size=(1000, 3)).astype(np.float32)
    v[:, 2] = np.abs(v[:, 2])
    h2, d2 = ref.network_inputs(v, v, lift)
    assert np.abs(d2 - 0.5).max() < 1e-6
    assert np.abs(h2 - D.hemisphere_to_square(v.astype(np.float64), lift)).max() < 2e-6
    # A direction's length does not matter, and a power-of-two scale changes no bit.
    a = ref.network_inputs(v, v[::-1], lift)
    b = ref.network_inputs(v * one(4), v[::-1] * one(0.25), lift)
    assert _bits_equal(a[0], b[0]) and _bits_equal(a[1], b[1])
    # Every input gives a finite point of the square.
    wo, wi = _random_dirs(20_000, 4)
    for s in ref.network_inputs(wo, wi, lift):
        assert np.isfinite(s).all() and s.min() >= 0 and s.max() <= 1


@pytest.mark.parametrize("lift", LIFTS)
def test_compiled_mapping_is_the_reference(export, lift):
    """qtp_dir_inputs, scalar and AVX2, on 10⁶ directions with every defined edge case."""
    wo, wi = _random_dirs(1_000_003, 5)
    want = ref.network_inputs(wo, wi, lift)
    for isa in ("scalar", "avx2"):
        if isa not in emu.supported_isas():
            continue
        em = emu.load(export, isa=isa)
        em.lift = lift
        got = em.network_inputs(wo, wi)
        assert _bits_equal(got[0], want[0]) and _bits_equal(got[1], want[1]), isa


@pytest.mark.parametrize("n", [1, 15, 16, 17, 40_001])
def test_evaluate_fuses_the_mapping(export, n):
    """evaluate(uv, wo, wi) of the compiled path, on every ISA the machine has, is the numpy
    reference's infer of network_inputs, for batch sizes around the 16-sample block."""
    wo, wi = _random_dirs(max(n, 1000), 6)
    wo, wi = wo[:n], wi[:n]
    uv = np.random.default_rng(7).uniform(-3, 3, (n, 2)).astype(np.float32)
    numpy_em = emu.load(export, impl="numpy")
    want = numpy_em.evaluate(uv, wo, wi)
    for isa in emu.supported_isas():
        got = emu.load(export, isa=isa, threads=2).evaluate(uv, wo, wi)
        assert _bits_equal(got, want), isa


def test_evaluate_broadcasts_and_checks_shapes(export):
    em = emu.load(export)
    uv = ref.texel_uv(16)
    wo = np.array([0.3, 0.1, 0.9], np.float32)
    wi = np.array([-0.2, 0.4, 0.8], np.float32)
    out = em.evaluate(uv, wo, wi)
    assert out.shape == (256, 3)
    assert _bits_equal(out, em.evaluate(uv, np.tile(wo, (256, 1)), np.tile(wi, (256, 1))))
    with pytest.raises(ValueError, match="wo"):
        em.evaluate(uv, np.zeros((256, 2)), wi)
