"""Non-neural lookups of a grid BTF at continuous directions: the nearest grid image, and
multilinear interpolation of the grid in concentric-square coordinates (docs/benchmarks.md baselines).

The dataset's n×n direction grid sits at square points (c_i, c_j), c_i = a + i·δ (direction
index i·n + j, pipeline.directions.grid_squares; centred placement: a = 0.5/n, δ = 1/n, so
c_i = (i+0.5)/n). Along one square axis a coordinate s has the grid position p = (s − a)/δ
(centred: s·n − 0.5): 'nearest' takes index clamp(rint(p), 0, n−1), 'linear' blends
i0 = clamp(floor(p), 0, n−1) and i1 = min(i0 + 1, n−1) with weight t = clamp(p − i0, 0, 1) on i1
(outside the outermost grid points the edge value is held). A (view, light) pair then reads
K⁴ grid pairs (1 or 16) with pair index io·n² + ii and the product of its four axis weights.
Train uses the same weights to make targets at continuous directions from the grid images.

A dataset over an arbitrary list of pairs (a measured BTF, pipeline/formats/dataset.py kind
"pairs") has no grid to index. There each pair is a point (so, si) of the 4-D product of the two
squares, and a lookup searches the nearest listed pairs in Euclidean distance there (a k-d tree):
'nearest' takes the nearest pair, 'linear' blends the SHEPARD_K nearest with inverse squared
distance weights (Shepard's interpolation; a query within 1e-12 of a listed pair takes it alone).
`PairLookup` gives either kind one interface.
"""
from __future__ import annotations

import numpy as np

MODES = ("nearest", "linear")
SHEPARD_K = 16      # listed pairs blended by a 'linear' lookup off the grid (as many as a grid blend)


def _axis(s: np.ndarray, n: int, mode: str, placement: str = "centred"):
    """Per square coordinate: (indices [..., K], weights [..., K]) on one axis."""
    if placement == "centred":      # the historical expression, bit for bit
        p = np.asarray(s, np.float64) * n - 0.5
    else:
        from pipeline.directions import grid_axis
        first, step = grid_axis(n, placement)
        p = (np.asarray(s, np.float64) - first) / step
    if mode == "nearest":
        i = np.clip(np.rint(p), 0, n - 1).astype(np.int64)
        return i[..., None], np.ones(i.shape + (1,), np.float64)
    i0 = np.clip(np.floor(p), 0, n - 1).astype(np.int64)
    i1 = np.minimum(i0 + 1, n - 1)
    t = np.clip(p - i0, 0.0, 1.0)
    return np.stack([i0, i1], -1), np.stack([1.0 - t, t], -1)


def direction_weights(s, n: int, mode: str, placement: str = "centred"):
    """Square points s [..., 2] -> (direction indices i·n + j [..., K²], weights [..., K²])."""
    if mode not in MODES:
        raise ValueError(f"grid lookup mode {mode!r} is not one of {', '.join(MODES)}")
    s = np.asarray(s, np.float64)
    if s.shape[-1:] != (2,):
        raise ValueError(f"direction_weights: expected [..., 2] square points, got {s.shape}")
    ii, wi = _axis(s[..., 0], n, mode, placement)
    ij, wj = _axis(s[..., 1], n, mode, placement)
    idx = ii[..., :, None] * n + ij[..., None, :]
    w = wi[..., :, None] * wj[..., None, :]
    return idx.reshape(idx.shape[:-2] + (-1,)), w.reshape(w.shape[:-2] + (-1,))


def pair_weights(so, si, n: int, mode: str, placement: str = "centred"):
    """View and light square points [..., 2] -> (grid pair indices io·n² + ii [..., K⁴],
    weights [..., K⁴] float64, summing to 1)."""
    io, wo = direction_weights(so, n, mode, placement)
    ii, wi = direction_weights(si, n, mode, placement)
    idx = io[..., :, None] * (n * n) + ii[..., None, :]
    w = wo[..., :, None] * wi[..., None, :]
    return idx.reshape(idx.shape[:-2] + (-1,)), w.reshape(w.shape[:-2] + (-1,))


class PairLookup:
    """Weights of continuous (view, light) pairs over a dataset's training pairs: the grid's
    multilinear weights when n_dirs is given, else a nearest-pair search over the listed pairs'
    square points (so, si) [P, 2] each."""

    def __init__(self, n_dirs: int = 0, so=None, si=None, placement: str = "centred"):
        self.n_dirs = int(n_dirs)
        self.placement = placement
        if self.n_dirs:
            self.n_pairs, self._tree = self.n_dirs ** 4, None
            return
        from scipy.spatial import cKDTree

        pts = np.concatenate([np.asarray(so, np.float64).reshape(-1, 2),
                              np.asarray(si, np.float64).reshape(-1, 2)], axis=1)
        if len(pts) == 0 or not np.all(np.isfinite(pts)):
            raise ValueError("PairLookup: the listed pairs must be a non-empty finite [P, 2] pair")
        self.n_pairs, self._tree = len(pts), cKDTree(pts)

    @property
    def is_grid(self) -> bool:
        return self._tree is None

    def weights(self, so, si, mode: str):
        """(pair indices [Q, K], weights [Q, K] float64 summing to 1) for square points
        so, si [Q, 2]. K is 1 or 16 on the grid; 1 or min(SHEPARD_K, P) off it."""
        so = np.asarray(so, np.float64).reshape(-1, 2)
        si = np.asarray(si, np.float64).reshape(-1, 2)
        if self.is_grid:
            return pair_weights(so, si, self.n_dirs, mode, self.placement)
        if mode not in MODES:
            raise ValueError(f"pair lookup mode {mode!r} is not one of {', '.join(MODES)}")
        q = np.concatenate([so, si], axis=1)
        k = 1 if mode == "nearest" else min(SHEPARD_K, self.n_pairs)
        dist, idx = self._tree.query(q, k=k)
        dist, idx = dist.reshape(len(q), k), idx.reshape(len(q), k).astype(np.int64)
        if k == 1:
            return idx, np.ones((len(q), 1), np.float64)
        exact = dist[:, 0] <= 1e-12
        w = 1.0 / np.maximum(dist, 1e-12) ** 2
        w[exact] = 0.0
        w[exact, 0] = 1.0
        return idx, w / w.sum(axis=1, keepdims=True)


def blend_images(images: np.ndarray, idx: np.ndarray, w: np.ndarray) -> np.ndarray:
    """float32 [Q, R, R, 3]: image q is sum_j w[q, j] · images[idx[q, j]], in float64, j in
    order (zero weights skipped)."""
    out = np.zeros((idx.shape[0],) + tuple(images.shape[1:]), np.float64)
    for k in range(idx.shape[0]):
        for j in range(idx.shape[1]):
            if w[k, j] != 0.0:
                out[k] += w[k, j] * np.asarray(images[idx[k, j]], np.float64)
    return out.astype(np.float32)


def lookup_images(grid_images: np.ndarray, so, si, n: int, mode: str,
                  placement: str = "centred") -> np.ndarray:
    """Whole images of the grid BTF [n⁴, R, R, 3] at the pairs (so, si) [K, 2]: float32
    [K, R, R, 3], accumulated in float64 in the order of pair_weights."""
    idx, w = pair_weights(np.asarray(so).reshape(-1, 2), np.asarray(si).reshape(-1, 2), n, mode,
                          placement)
    if grid_images.shape[0] != n ** 4:
        raise ValueError(f"lookup_images: {grid_images.shape[0]} grid images, expected {n ** 4}")
    return blend_images(grid_images, idx, w)

