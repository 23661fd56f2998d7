"""Grid baselines and interpolated targets (pipeline/gridlookup.py) against an independent
implementation: scipy's RegularGridInterpolator on the 4-D grid of (view, light) square points,
with the edge held outside the outermost grid points."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from pipeline.gridlookup import lookup_images, pair_weights


def _grid_btf(n: int, r: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).random((n ** 4, r, r, 3)).astype(np.float32)


def test_linear_matches_scipy_on_a_4d_grid():
    n, r = 4, 2
    images = _grid_btf(n, r)
    c = (np.arange(n) + 0.5) / n
    # values[io_i, io_j, ii_i, ii_j, y, x, ch]; pair index io*n² + ii, direction index i*n + j
    values = images.reshape(n, n, n, n, r, r, 3).astype(np.float64)
    rng = np.random.default_rng(1)
    so, si = rng.random((40, 2)), rng.random((40, 2))
    so[:5] = [[0.0, 0.0], [1.0, 1.0], [0.01, 0.99], c[[1, 2]], [0.5, 0.5]]   # edges, grid points
    got = lookup_images(images, so, si, n, "linear")
    interp = RegularGridInterpolator((c, c, c, c), values, method="linear")
    pts = np.clip(np.concatenate([so, si], axis=1), c[0], c[-1])   # held edge = clamp
    want = interp(pts)
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)


def test_weights_sum_to_one_and_grid_points_are_exact():
    n = 10
    c = (np.arange(n) + 0.5) / n
    rng = np.random.default_rng(2)
    so, si = rng.random((500, 2)), rng.random((500, 2))
    for mode, k in (("nearest", 1), ("linear", 16)):
        idx, w = pair_weights(so, si, n, mode)
        assert idx.shape == w.shape == (500, k)
        np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
        assert idx.min() >= 0 and idx.max() < n ** 4 and (w >= 0).all()
    # On a grid point both modes give that pair alone.
    so_g, si_g = np.array([[c[3], c[7]]]), np.array([[c[0], c[9]]])
    for mode in ("nearest", "linear"):
        idx, w = pair_weights(so_g, si_g, n, mode)
        assert idx[0][np.argmax(w[0])] == (3 * n + 7) * n * n + (0 * n + 9)
        assert w[0].max() == pytest.approx(1.0)


def test_nearest_picks_the_closest_square_point():
    n, r = 3, 1
    images = _grid_btf(n, r, seed=3)
    so, si = np.array([[0.49, 0.2]]), np.array([[0.9, 0.51]])
    # nearest grid points: view (1, 0), light (2, 1)
    want = images[(1 * n + 0) * n * n + (2 * n + 1)]
    np.testing.assert_array_equal(lookup_images(images, so, si, n, "nearest")[0], want)


def test_bad_mode_is_refused():
    with pytest.raises(ValueError, match="nearest, linear"):
        pair_weights(np.zeros((1, 2)), np.zeros((1, 2)), 2, "cubic")


def test_edge_placement_lookup():
    """synth.grid_placement edge: points evenly from 0.01 to 0.99; a lookup at a grid point
    takes that pair alone, halfway between two points blends them half and half, and beyond
    the outermost point the edge value is held."""
    from pipeline.directions import EDGE_MARGIN, grid_axis, grid_squares
    from pipeline.gridlookup import direction_weights, pair_weights
    n = 10
    sq = grid_squares(n, placement="edge")
    assert sq[0].tolist() == [EDGE_MARGIN, EDGE_MARGIN] and np.allclose(sq[-1], 1 - EDGE_MARGIN)
    first, step = grid_axis(n, "edge")
    assert np.isclose(first + (n - 1) * step, 1 - EDGE_MARGIN)
    idx, w = pair_weights(sq[[23]], sq[[71]], n, "linear", "edge")
    assert np.isclose(w[0][idx[0] == 23 * n * n + 71].sum(), 1.0)
    mid = np.array([[first + 2.5 * step, first + 4 * step]])
    i, wd = direction_weights(mid, n, "linear", "edge")
    got = {int(a): float(b) for a, b in zip(i[0], wd[0]) if b > 1e-12}
    assert got.keys() == {24, 34} and np.allclose(list(got.values()), 0.5)
    i, wd = direction_weights(np.array([[0.001, 0.999]]), n, "nearest", "edge")
    assert i[0].tolist() == [9]
    with pytest.raises(ValueError, match="placement"):
        grid_axis(n, "random")
