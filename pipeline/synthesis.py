"""Structure-preserving synthesis of the U plane (docs/synthesis.md): the preprocessing that the
export writes (Gaussianized U, inverse look-up tables, the table of patch offsets drawn from a
curved autocovariance) and the cubic Bézier curve that shapes it.

Everything here runs once per export or per render setting, in float64 where that helps, and its
results are stored as float32 arrays; nothing here has to agree bit for bit with another
implementation. The per-sample arithmetic that does (the dual tiling, the hash, the blend, the
look-up) is pipeline.reference.synth_fetch, mirrored by the compiled emulator and the kernel.

The curve maps the normalized autocovariance a in [0, 1] to a weight T(a): control points
(0, 0), P0, P1, (1, 1), C(t) = 3·P0·t(1-t)² + 3·P1·t²(1-t) + t³, and T(a) = y(t) where x(t) = a.
The identity curve (P0 = (1/3, 1/3), P1 = (2/3, 2/3)) gives T(a) = a, the plain ACF; a steep
curve keeps only the offsets that the exemplar correlates most with, so more of its structure.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.errors import UserError

LUT_SIZE = 8192                   # entries of each channel's inverse look-up table
N_OFFSETS = 2048                  # patch offsets drawn from T(ACF); a power of two (the hash masks)
GAUSS_MEAN, GAUSS_STD = 0.5, 1.0 / 6.0
IDENTITY = ((0.0, 0.0), (1.0 / 3.0, 1.0 / 3.0), (2.0 / 3.0, 2.0 / 3.0), (1.0, 1.0))
# A steep curve, close to T(a) = a^6 (the paper's example): it keeps only high correlations.
STEEP = ((0.0, 0.0), (0.7, 0.0), (0.95, 0.1), (1.0, 1.0))
NEWTON_ITERS = 60


class SynthesisError(UserError, ValueError):
    """A bad curve, tile scale or synthesis table; the message names the setting or file."""


# ------------------------------------------------------------------ the curve
def _bernstein_nonneg(a: float, b: float, c: float) -> bool:
    """a(1-t)² + 2b·t(1-t) + c·t² >= 0 on [0, 1] (exact: a, c >= 0 and b >= -sqrt(ac))."""
    return a >= 0.0 and c >= 0.0 and b >= -np.sqrt(a * c)


def check_curve(points, where: str = "synthesis.curve") -> tuple:
    """The four control points as ((0,0), P0, P1, (1,1)) floats, or SynthesisError naming
    `where`: four [x, y] pairs of finite numbers, starting at (0, 0), ending at (1, 1), with
    x(t) and y(t) both non-decreasing (so T is a monotone map of [0, 1] onto [0, 1])."""
    try:
        pts = tuple((float(p[0]), float(p[1])) for p in points)
        if any(len(p) != 2 for p in points):
            raise ValueError
    except (TypeError, ValueError, IndexError):
        raise SynthesisError(f"{where}: expected four [x, y] control points, got {points!r}") from None
    if len(pts) != 4:
        raise SynthesisError(f"{where}: expected four [x, y] control points, got {len(pts)}")
    if not all(np.isfinite(v) for p in pts for v in p):
        raise SynthesisError(f"{where}: control points must be finite numbers, got {list(map(list, pts))}")
    if pts[0] != (0.0, 0.0) or pts[3] != (1.0, 1.0):
        raise SynthesisError(f"{where}: the curve must start at [0, 0] and end at [1, 1], got "
                             f"{list(pts[0])} and {list(pts[3])}")
    for axis, name in ((0, "x"), (1, "y")):
        b1, b2 = pts[1][axis], pts[2][axis]
        if not _bernstein_nonneg(b1, b2 - b1, 1.0 - b2):
            raise SynthesisError(f"{where}: the curve is not monotone: {name}(t) decreases somewhere "
                                 f"for inner points {list(pts[1])}, {list(pts[2])} (keep each "
                                 f"coordinate's inner points in [0, 1] and in order)")
    return pts


def bezier(t, p0, p1) -> tuple:
    """(x(t), y(t)) of the curve (0,0), p0, p1, (1,1), float64."""
    t = np.asarray(t, np.float64)
    s = 1.0 - t
    b1, b2, b3 = 3.0 * t * s * s, 3.0 * t * t * s, t * t * t
    return b1 * p0[0] + b2 * p1[0] + b3, b1 * p0[1] + b2 * p1[1] + b3


def _dx(t, p0x, p1x):
    s = 1.0 - t
    return 3.0 * (p0x * s * s + 2.0 * (p1x - p0x) * t * s + (1.0 - p1x) * t * t)


def invert_x(x, p0, p1) -> np.ndarray:
    """t with x(t) = x for x in [0, 1] (float64): Newton's method, kept inside a bisection
    bracket so that it converges where x'(t) vanishes (at most two isolated points)."""
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    lo, hi = np.zeros_like(x), np.ones_like(x)
    t = x.copy()
    for _ in range(NEWTON_ITERS):
        f = bezier(t, p0, p1)[0] - x
        lo = np.where(f <= 0, t, lo)
        hi = np.where(f >= 0, t, hi)
        d = _dx(t, p0[0], p1[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            step = t - f / d
        bad = ~np.isfinite(step) | (step <= lo) | (step >= hi)
        t_new = np.where(bad, 0.5 * (lo + hi), step)
        if np.all(np.abs(t_new - t) <= 1e-15):
            t = t_new
            break
        t = t_new
    return t


def apply_curve(a, points) -> np.ndarray:
    """T(a) = y(t(a)) for a in [0, 1] (float64); points as check_curve returns them."""
    p0, p1 = points[1], points[2]
    return bezier(invert_x(a, p0, p1), p0, p1)[1]


# ------------------------------------------------------------------ preprocessing
def gaussianize(plane: np.ndarray, lut_size: int = LUT_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Per channel of plane [C, rows, cols]: (gaussian plane [C, rows, cols] float32, inverse
    LUT [C, lut_size] float32). Texel of rank i (stable order) gets the N(0.5, 1/6) quantile of
    (i + 0.5)/N; LUT entry j holds the exemplar's quantile at the N(0.5, 1/6) CDF of (j+0.5)/L,
    interpolated linearly between ranks."""
    from scipy.special import ndtr, ndtri

    plane = np.asarray(plane, np.float64)
    c, rows, cols = plane.shape
    n = rows * cols
    levels = ndtri((np.arange(n, dtype=np.float64) + 0.5) / n) * GAUSS_STD + GAUSS_MEAN
    z = (np.arange(lut_size, dtype=np.float64) + 0.5) / lut_size
    q = np.clip(ndtr((z - GAUSS_MEAN) / GAUSS_STD) * n - 0.5, 0.0, n - 1.0)
    q0 = np.floor(q).astype(np.int64)
    q1 = np.minimum(q0 + 1, n - 1)
    tq = q - q0
    g = np.empty((c, n), np.float32)
    lut = np.empty((c, lut_size), np.float32)
    for k in range(c):
        v = plane[k].reshape(-1)
        order = np.argsort(v, kind="stable")
        g[k, order] = levels
        sv = v[order]
        lut[k] = sv[q0] * (1.0 - tq) + sv[q1] * tq
    return g.reshape(c, rows, cols), lut


def autocovariance(channel: np.ndarray) -> np.ndarray:
    """Circular autocovariance of a [rows, cols] image by FFT, normalized to [0, 1]
    (all zeros for a constant image). acf[dy, dx] pairs texel (y, x) with (y+dy, x+dx)."""
    x = np.asarray(channel, np.float64)
    x = x - x.mean()
    f = np.fft.rfft2(x)
    acf = np.fft.irfft2(f * np.conj(f), s=x.shape) / x.size
    lo, hi = acf.min(), acf.max()
    if not hi > lo:
        return np.zeros_like(acf)
    return (acf - lo) / (hi - lo)


def offset_table(plane_u: np.ndarray, points, seed: int, n: int = N_OFFSETS) -> np.ndarray:
    """[n, 2] float32 patch offsets (dx/cols, dy/rows) drawn, with a seeded PCG64 generator,
    from the texel lags of U's channel 0 with probability proportional to T(normalized ACF)
    (uniform where the curve leaves no weight, e.g. a constant channel)."""
    if n < 1 or n & (n - 1):
        raise SynthesisError(f"synthesis: the offset table size {n} is not a power of two")
    _, rows, cols = plane_u.shape
    w = apply_curve(autocovariance(plane_u[0]).reshape(-1), points)
    w = np.maximum(w, 0.0)
    total = w.sum()
    p = w / total if total > 0 else np.full(w.size, 1.0 / w.size)
    idx = np.random.default_rng(int(seed)).choice(w.size, size=n, p=p)
    dy, dx = np.divmod(idx, cols)
    return np.stack([dx / cols, dy / rows], axis=1).astype(np.float32)


@dataclass(frozen=True)
class Synthesis:
    """What the per-sample synthesis reads: the Gaussianized U plane [C, rows, cols], the
    inverse LUTs [C, L], the offsets [n, 2] and the tile scale (tiles per exemplar period),
    with the curve and seed that drew the offsets (for the record)."""
    plane_g: np.ndarray
    lut: np.ndarray
    offsets: np.ndarray
    tile_scale: np.float32
    curve: tuple
    seed: int

    def with_curve(self, plane_u: np.ndarray, points, seed: int | None = None,
                   tile_scale: float | None = None) -> "Synthesis":
        """The same Gaussianized U and LUTs with offsets drawn for another curve (or seed)."""
        pts = check_curve(points)
        s = self.seed if seed is None else int(seed)
        return Synthesis(self.plane_g, self.lut, offset_table(plane_u, pts, s, len(self.offsets)),
                         self.tile_scale if tile_scale is None else check_tile_scale(tile_scale), pts, s)


def check_tile_scale(v, where: str = "synthesis.tile_scale") -> np.float32:
    v = float(v)
    if not (np.isfinite(v) and 1.0 / 64 <= v <= 64.0):
        raise SynthesisError(f"{where}: {v!r} is out of range; allowed [0.015625, 64] tiles per "
                             f"exemplar period")
    return np.float32(v)


def prepare(plane_u: np.ndarray, tile_scale: float, points, seed: int, n_offsets: int = N_OFFSETS,
            lut_size: int = LUT_SIZE) -> Synthesis:
    """Everything synthesis needs from an exemplar U plane [C, rows, cols]."""
    pts = check_curve(points)
    g, lut = gaussianize(plane_u, lut_size)
    return Synthesis(g, lut, offset_table(np.asarray(plane_u), pts, seed, n_offsets),
                     check_tile_scale(tile_scale), pts, int(seed))


@dataclass(frozen=True)
class HeightSynthesis:
    """The height field synthesized with U (docs/synthesis.md, "The height field"): its own
    Gaussianized field [R, R] and inverse LUT [L], U's offsets [n, 2] and tile scale, so that a
    point fetches its height from the same two patches, with the same weights, as its U."""
    plane_g: np.ndarray
    lut: np.ndarray
    offsets: np.ndarray
    tile_scale: np.float32

    def __call__(self, uv) -> np.ndarray:
        """Synthesized heights at uv [N, 2] (in exemplar periods) -> float32 [N]: the contract's
        synthesis (pipeline.reference.synth_fetch) on one channel."""
        from pipeline.reference import synth_fetch
        return synth_fetch(self.plane_g[None], self.lut[None], self.offsets, self.tile_scale,
                           uv)[:, 0]


def height_tables(height: np.ndarray, lut_size: int = LUT_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """(Gaussianized height [R, R] float32, inverse LUT [lut_size] float32) of a height field."""
    g, lut = gaussianize(np.asarray(height, np.float32)[None], lut_size)
    return g[0], lut[0]


def synthesize_height(height: np.ndarray, syn: Synthesis, tables=None) -> HeightSynthesis:
    """The height field's synthesis with U's offsets and tile scale (`syn`); `tables`: its
    (Gaussianized height, LUT) when already prepared (an export's), else height_tables."""
    g, lut = tables if tables is not None else height_tables(height, syn.lut.shape[1])
    g, lut = np.ascontiguousarray(g, np.float32), np.ascontiguousarray(lut, np.float32)
    if g.shape != np.shape(height) or lut.ndim != 1:
        raise SynthesisError(f"height synthesis tables of shapes {g.shape}, {lut.shape} for a "
                             f"height field of shape {np.shape(height)}")
    return HeightSynthesis(g, lut, np.ascontiguousarray(syn.offsets, np.float32),
                           np.float32(syn.tile_scale))
