"""Direction conventions (docs/conventions.md) against Mitsuba's own warps and closed-form properties."""
import numpy as np
import pytest

from pipeline import directions as D

RNG = np.random.default_rng(1)


@pytest.fixture(scope="module")
def mi():
    from synth.mitsuba_env import select_variant
    select_variant("auto")
    import mitsuba
    return mitsuba


def test_concentric_matches_mitsuba(mi):
    s = RNG.random((100_000, 2))
    p = D.square_to_disk(s)
    ref = np.array(mi.warp.square_to_uniform_disk_concentric(
        mi.Point2f(s[:, 0].astype(np.float32), s[:, 1].astype(np.float32)))).T
    assert np.abs(p - ref).max() < 1e-6
    back = np.array(mi.warp.uniform_disk_to_square_concentric(
        mi.Point2f(p[:, 0].astype(np.float32), p[:, 1].astype(np.float32)))).T
    assert np.abs(D.disk_to_square(p) - back).max() < 1e-6


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("lift", D.LIFTS)
def test_square_hemisphere_round_trip(dtype, lift):
    s = RNG.random((100_000, 2)).astype(dtype)
    w = D.square_to_hemisphere(s, lift)
    assert w.dtype == dtype
    assert np.abs(np.linalg.norm(w.astype(np.float64), axis=-1) - 1).max() < 1e-6
    assert (w[:, 2] >= 0).all()
    assert np.abs(D.hemisphere_to_square(w, lift) - s).max() < (1e-6 if dtype == np.float64 else 2e-6)


def test_pole_diagonals_corners_finite_and_continuous():
    eps = 1e-7
    t = np.linspace(0, 1, 1001)
    special = np.concatenate([
        np.stack([t, t], -1), np.stack([t, 1 - t], -1),           # the map's diagonals
        [[0.5, 0.5], [0, 0], [0, 1], [1, 0], [1, 1]],              # pole and corners
    ])
    for lift in D.LIFTS:
        w = D.square_to_hemisphere(special, lift)
        assert np.isfinite(w).all()
        back = D.hemisphere_to_square(w, lift)
        assert np.isfinite(back).all()
        # Continuity: a tiny step across a seam moves the disk point by about the step; z moves
        # by O(sqrt(step)) at the rim, where the lift's derivative is unbounded.
        for base in special:
            for off in ([eps, 0], [0, eps], [-eps, 0], [0, -eps], [eps, -eps]):
                q = np.clip(base + off, 0, 1)
                dw = np.abs(D.square_to_hemisphere(q, lift) - D.square_to_hemisphere(base, lift))
                assert dw[:2].max() < 1e-5 and dw[2] < 10 * np.sqrt(eps)
    assert np.allclose(D.square_to_hemisphere(np.array([0.5, 0.5])), [0, 0, 1])
    assert np.allclose(D.hemisphere_to_square(np.array([0.0, 0.0, 1.0])), [0.5, 0.5])


def test_disk_to_square_inverts_on_seams():
    # Points exactly on the diagonals |x| = |y| and on the axes.
    r = np.linspace(0, 1, 101)
    for ang in np.arange(8) * np.pi / 4:
        p = np.stack([r * np.cos(ang), r * np.sin(ang)], -1)
        assert np.abs(D.square_to_disk(D.disk_to_square(p)) - p).max() < 1e-12


def test_grid_and_index_order():
    n = 3
    sq = D.grid_squares(n)
    assert np.allclose(sq[1 * n + 2], [(1 + 0.5) / n, (2 + 0.5) / n])
    pairs = D.grid_pairs(n, dtype=np.float32)
    assert pairs.wo.shape == (n ** 4, 3) and pairs.wo.dtype == np.float32
    io, ii = 4, 7
    dirs = D.grid_directions(n)
    assert np.allclose(pairs.wo[io * n * n + ii], dirs[io])
    assert np.allclose(pairs.wi[io * n * n + ii], dirs[ii])


def test_heldout_pairs_seeded_and_off_grid():
    a = D.heldout_pairs(500, seed=3, n=2)
    b = D.heldout_pairs(500, seed=3, n=2)
    c = D.heldout_pairs(500, seed=4, n=2)
    assert np.array_equal(a.wo, b.wo) and not np.array_equal(a.wo, c.wo)
    assert np.allclose(D.square_to_hemisphere(a.so), a.wo)
    assert (a.so >= 0).all() and (a.so < 1).all()


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_half_diff_inverts_and_h_is_normalized_sum(dtype):
    wi = D.square_to_hemisphere(RNG.random((100_000, 2))).astype(dtype)
    wo = D.square_to_hemisphere(RNG.random((100_000, 2))).astype(dtype)
    h, d = D.half_diff(wo, wi)
    s = (wi + wo).astype(np.float64)
    tol = 1e-6 if dtype == np.float64 else 2e-6
    assert np.abs(h - s / np.linalg.norm(s, axis=-1, keepdims=True)).max() < tol
    assert np.abs(np.linalg.norm(d.astype(np.float64), axis=-1) - 1).max() < tol
    wo2, wi2 = D.half_diff_inverse(h, d)
    assert np.abs(wi2 - wi).max() < tol and np.abs(wo2 - wo).max() < tol * 5


def test_half_diff_closed_forms():
    # Mirror configuration: wi and wo symmetric about the normal -> h = +z, d = wi rotated by -phi_h.
    wi = np.array([np.sin(0.5), 0.0, np.cos(0.5)])
    wo = np.array([-np.sin(0.5), 0.0, np.cos(0.5)])
    h, d = D.half_diff(wo, wi)
    assert np.allclose(h, [0, 0, 1]) and np.allclose(d, wi)
    # The order is (view, light): d is the light in the half-vector frame, so swapping the
    # arguments mirrors it.
    h2, d2 = D.half_diff(wi, wo)
    assert np.allclose(h2, h) and np.allclose(d2, wo)
    # wi = wo: d is the pole.
    h, d = D.half_diff(wi, wi)
    assert np.allclose(h, wi) and np.allclose(d, [0, 0, 1])
    # Opposite vectors: h falls back to the pole, everything finite.
    h, d = D.half_diff(np.array([-1.0, 0, 0]), np.array([1.0, 0, 0]))
    assert np.isfinite(h).all() and np.isfinite(d).all()


def test_bad_shapes_name_the_function():
    with pytest.raises(ValueError, match="square_to_disk"):
        D.square_to_disk(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="lift"):
        D.square_to_hemisphere(np.zeros((4, 2)), lift="polar")
