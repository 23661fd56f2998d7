"""Direction conventions of docs/conventions.md: concentric square<->disk map, hemisphere lifts, the
dataset's direction grid, held-out pairs and the Rusinkiewicz half/difference vectors.

Every stage imports these; nobody re-implements them. All functions are vectorized over leading
dimensions and keep the floating dtype they are given (float32 stays float32, anything else is
computed in float64).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

LIFTS = ("orthographic", "equal_area")
# Where the n grid points of each square axis lie (synth.grid_placement): "centred" at the
# centres of n equal cells, (i + 0.5)/n; "edge" evenly from EDGE_MARGIN to 1 − EDGE_MARGIN,
# reaching the square's edge (θ up to about 78° with the orthographic lift at n = 10).
GRID_PLACEMENTS = ("centred", "edge")
EDGE_MARGIN = 0.01
_QUARTER_PI = np.pi / 4.0


def _as_float(x) -> np.ndarray:
    a = np.asarray(x)
    if a.dtype == np.float32 or a.dtype == np.float64:
        return a
    return a.astype(np.float64)


def _check_last(a: np.ndarray, n: int, name: str) -> None:
    if a.ndim == 0 or a.shape[-1] != n:
        raise ValueError(f"{name}: last dimension must be {n}, got shape {a.shape}")


def _check_lift(lift: str) -> None:
    if lift not in LIFTS:
        raise ValueError(f"lift: {lift!r} is not one of {', '.join(LIFTS)}")


def square_to_disk(s) -> np.ndarray:
    """Shirley-Chiu concentric map, unit square [0,1]^2 -> unit disk (Shirley 2011 branch form)."""
    s = _as_float(s)
    _check_last(s, 2, "square_to_disk")
    dt = s.dtype.type
    ax = dt(2) * s[..., 0] - dt(1)
    ay = dt(2) * s[..., 1] - dt(1)
    x_major = np.abs(ax) > np.abs(ay)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(x_major, ax, ay)
        phi = np.where(x_major, dt(_QUARTER_PI) * (ay / ax),
                       dt(np.pi / 2) - dt(_QUARTER_PI) * (ax / ay))
    phi = np.where(r == 0, dt(0), phi)  # a = (0,0) maps to the centre
    out = np.empty(s.shape, dtype=s.dtype)
    out[..., 0] = r * np.cos(phi)
    out[..., 1] = r * np.sin(phi)
    return out


def disk_to_square(p) -> np.ndarray:
    """Inverse of square_to_disk; points outside the disk are pulled onto its rim first."""
    p = _as_float(p)
    _check_last(p, 2, "disk_to_square")
    dt = p.dtype.type
    x, y = p[..., 0], p[..., 1]
    rho = np.hypot(x, y)
    scale = np.where(rho > 1, dt(1) / np.where(rho > 1, rho, dt(1)), dt(1))
    x, y, rho = x * scale, y * scale, np.minimum(rho, dt(1))
    x_major = np.abs(x) > np.abs(y)
    sign = np.where(x_major, np.where(x < 0, dt(-1), dt(1)), np.where(y < 0, dt(-1), dt(1)))
    r = sign * rho
    # Angle of the point measured in the half-plane that the major axis points into: in (-pi/4, pi/4]
    # for the x branch and [pi/4, 3pi/4) for the y branch, so the ratios below are the map's a.y/a.x
    # and a.x/a.y.
    phi = np.arctan2(y * sign, x * sign)
    t = phi * dt(1 / _QUARTER_PI)
    ax = np.where(x_major, r, r * (dt(2) - t))
    ay = np.where(x_major, r * t, r)
    out = np.empty(p.shape, dtype=p.dtype)
    out[..., 0] = (ax + dt(1)) * dt(0.5)
    out[..., 1] = (ay + dt(1)) * dt(0.5)
    return np.clip(out, dt(0), dt(1), out=out)


def square_to_hemisphere(s, lift: str = "orthographic") -> np.ndarray:
    """Unit square -> upper hemisphere (+z): concentric disk, then orthographic or equal-area lift."""
    _check_lift(lift)
    p = square_to_disk(s)
    dt = p.dtype.type
    r2 = p[..., 0] * p[..., 0] + p[..., 1] * p[..., 1]
    out = np.empty(p.shape[:-1] + (3,), dtype=p.dtype)
    if lift == "orthographic":
        out[..., 0] = p[..., 0]
        out[..., 1] = p[..., 1]
        out[..., 2] = np.sqrt(np.maximum(dt(0), dt(1) - r2))
    else:
        k = np.sqrt(np.maximum(dt(0), dt(2) - r2))
        out[..., 0] = p[..., 0] * k
        out[..., 1] = p[..., 1] * k
        out[..., 2] = dt(1) - r2
    return out


def hemisphere_to_square(w, lift: str = "orthographic") -> np.ndarray:
    """Inverse of square_to_hemisphere. w is normalized first; a direction below the horizon maps
    like its mirror image above it (only x and y are used), and a zero or non-finite vector maps
    to the centre of the square (the pole)."""
    _check_lift(lift)
    w = _as_float(w)
    _check_last(w, 3, "hemisphere_to_square")
    dt = w.dtype.type
    norm = np.sqrt(np.sum(w * w, axis=-1))
    good = np.isfinite(norm) & (norm > 0)
    inv = np.where(good, dt(1) / np.where(good, norm, dt(1)), dt(0))
    x, y = w[..., 0] * inv, w[..., 1] * inv
    x = np.where(good, x, dt(0))
    y = np.where(good, y, dt(0))
    p = np.empty(w.shape[:-1] + (2,), dtype=w.dtype)
    if lift == "orthographic":
        p[..., 0], p[..., 1] = x, y
    else:
        z = np.abs(np.where(good, w[..., 2] * inv, dt(1)))
        k = dt(1) / np.sqrt(dt(1) + z)
        p[..., 0], p[..., 1] = x * k, y * k
    return disk_to_square(p)


class Pairs(NamedTuple):
    """(view, light) direction pairs with their concentric-square coordinates."""
    wo: np.ndarray  # [P,3] towards the viewer
    wi: np.ndarray  # [P,3] towards the light
    so: np.ndarray  # [P,2] square coordinates of wo
    si: np.ndarray  # [P,2] square coordinates of wi


def grid_axis(n: int, placement: str = "centred") -> tuple[float, float]:
    """(first point, spacing) of the grid's points along one square axis: point i is at
    first + i·spacing (GRID_PLACEMENTS)."""
    if int(n) != n or n < 1:
        raise ValueError(f"grid n must be a positive integer, got {n!r}")
    if placement == "centred":
        return 0.5 / n, 1.0 / n
    if placement == "edge":
        return (EDGE_MARGIN, (1.0 - 2.0 * EDGE_MARGIN) / (n - 1)) if n > 1 else (0.5, 1.0)
    raise ValueError(f"grid placement {placement!r} is not one of {', '.join(GRID_PLACEMENTS)}")


def grid_squares(n: int, dtype=np.float64, placement: str = "centred") -> np.ndarray:
    """n*n square points s = (c_i, c_j), index i*n + j, with c_i = first + i·spacing
    (grid_axis; centred: (i+0.5)/n)."""
    first, step = grid_axis(n, placement)
    c = first + np.arange(n, dtype=np.float64) * step
    s = np.stack(np.meshgrid(c, c, indexing="ij"), axis=-1).reshape(n * n, 2)
    return s.astype(dtype)


def grid_directions(n: int, lift: str = "orthographic", dtype=np.float64,
                    placement: str = "centred") -> np.ndarray:
    """The dataset's n*n hemisphere directions, index i*n + j."""
    return square_to_hemisphere(grid_squares(n, np.float64, placement), lift).astype(dtype)


def grid_pairs(n: int, lift: str = "orthographic", dtype=np.float64,
               placement: str = "centred") -> Pairs:
    """All n^4 (wo, wi) grid pairs; pair index = io*n^2 + ii."""
    sq = grid_squares(n, np.float64, placement)
    dirs = square_to_hemisphere(sq, lift)
    io, ii = np.divmod(np.arange(n ** 4), n * n)
    return Pairs(dirs[io].astype(dtype), dirs[ii].astype(dtype),
                 sq[io].astype(dtype), sq[ii].astype(dtype))


def heldout_pairs(k: int, seed: int, lift: str = "orthographic", dtype=np.float64,
                  n: int | None = None, placement: str = "centred") -> Pairs:
    """K pairs with wo and wi uniform on the concentric square from a seeded generator. With the
    grid size n given, a pair whose two directions both fall on grid points (within 1e-6) is
    redrawn, so the split never repeats a training pair."""
    if int(k) != k or k < 0:
        raise ValueError(f"heldout pair count must be a non-negative integer, got {k!r}")
    rng = np.random.default_rng(int(seed))
    so = rng.random((k, 2))
    si = rng.random((k, 2))
    if n is not None and k:
        grid = grid_squares(n, placement=placement)

        def on_grid(s):
            return np.min(np.abs(s[:, None, :] - grid[None]).max(-1), axis=1) < 1e-6

        bad = on_grid(so) & on_grid(si)
        while bad.any():
            so[bad] = rng.random((int(bad.sum()), 2))
            si[bad] = rng.random((int(bad.sum()), 2))
            bad = on_grid(so) & on_grid(si)
    wo = square_to_hemisphere(so, lift)
    wi = square_to_hemisphere(si, lift)
    return Pairs(wo.astype(dtype), wi.astype(dtype), so.astype(dtype), si.astype(dtype))


def ring_bounds(n: int, placement: str = "centred") -> tuple[float, float]:
    """[lo, hi] of the grid's points along a square axis: its outer ring. A direction with a
    square coordinate outside it lies beyond the ring, where the grid only extrapolates
    (centred, n = 10: [0.05, 0.95]; with the orthographic lift, θ above 64°)."""
    first, step = grid_axis(n, placement)
    return first, first + (n - 1) * step


def edge_pairs(k: int, seed: int, n: int, lift: str = "orthographic", placement: str = "centred",
               dtype=np.float64) -> Pairs:
    """K pairs drawn as the test pairs are, uniform on the view and light squares, and kept when
    the view or the light lies beyond the n×n grid's outer ring (ring_bounds): the pairs the
    grid cannot interpolate, which are a third of all pairs on the default grid."""
    if int(k) != k or k < 0:
        raise ValueError(f"edge pair count must be a non-negative integer, got {k!r}")
    lo, hi = ring_bounds(n, placement)
    if lo <= 0.0 and hi >= 1.0:
        raise ValueError(f"edge pairs: the {n}×{n} grid ({placement}) reaches the square's edge; "
                         f"no pair lies beyond its ring")
    rng = np.random.default_rng(int(seed))
    kept, got = [], 0
    while got < k:
        s = rng.random((max(64, 4 * (int(k) - got)), 4))
        s = s[((s < lo) | (s > hi)).any(axis=1)]
        kept.append(s)
        got += len(s)
    s = np.concatenate(kept)[:int(k)] if k else np.zeros((0, 4))
    so, si = s[:, :2], s[:, 2:]
    wo, wi = square_to_hemisphere(so, lift), square_to_hemisphere(si, lift)
    return Pairs(wo.astype(dtype), wi.astype(dtype), so.astype(dtype), si.astype(dtype))


MIRROR_MIN_Z = 0.02   # a near-mirror pair's light must be above the horizon by this much


def reflect(w, h) -> np.ndarray:
    """w reflected about the unit vector h: the light whose half-vector with view w is h."""
    w, h = np.asarray(w, np.float64), np.asarray(h, np.float64)
    return 2.0 * np.sum(w * h, -1, keepdims=True) * h - w


def mirror_pairs(k: int, seed: int, max_deg: float, lift: str = "orthographic",
                 dtype=np.float64) -> Pairs:
    """K pairs near the mirror configuration: the view uniform on the concentric square (as the
    test pairs), the half-vector at an angle uniform in [0, max_deg] from the normal and a
    uniform azimuth, the light the view reflected about it. A light less than MIRROR_MIN_Z above
    the horizon is drawn again (with its view)."""
    if int(k) != k or k < 0:
        raise ValueError(f"mirror pair count must be a non-negative integer, got {k!r}")
    if not 0.0 <= float(max_deg) < 90.0:
        raise ValueError(f"mirror pairs: max_deg must be in [0, 90), got {max_deg!r}")
    rng = np.random.default_rng(int(seed))
    so = np.empty((int(k), 2))
    wo = np.empty((int(k), 3))
    wi = np.empty((int(k), 3))
    todo = np.arange(int(k))
    while todo.size:
        m = todo.size
        s = rng.random((m, 2))
        t = np.radians(rng.random(m) * float(max_deg))
        phi = rng.random(m) * 2.0 * np.pi
        h = np.stack([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.cos(t)], -1)
        v = square_to_hemisphere(s, lift)
        light = reflect(v, h)
        ok = light[:, 2] >= MIRROR_MIN_Z
        so[todo[ok]], wo[todo[ok]], wi[todo[ok]] = s[ok], v[ok], light[ok]
        todo = todo[~ok]
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    si = hemisphere_to_square(wi, lift)
    return Pairs(wo.astype(dtype), wi.astype(dtype), so.astype(dtype), si.astype(dtype))


def _normalize(v: np.ndarray, fallback_z: bool = True) -> np.ndarray:
    dt = v.dtype.type
    n = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    good = np.isfinite(n) & (n > 0)
    out = v / np.where(good, n, dt(1))
    if fallback_z:
        pole = np.zeros_like(v)
        pole[..., 2] = 1
        out = np.where(good, out, pole)
    return out


def _frame_of(h: np.ndarray):
    """cos/sin of phi_h and theta_h without trigonometry; phi_h = 0 at the pole."""
    dt = h.dtype.type
    rho = np.hypot(h[..., 0], h[..., 1])
    at_pole = rho <= 0
    safe = np.where(at_pole, dt(1), rho)
    cos_p = np.where(at_pole, dt(1), h[..., 0] / safe)
    sin_p = np.where(at_pole, dt(0), h[..., 1] / safe)
    return cos_p, sin_p, h[..., 2], rho


def half_diff(wo, wi):
    """Rusinkiewicz half and difference vectors of view wo and light wi (the project's one order
    of directions: view, then light): h = normalize(wi + wo); d = wi rotated by -phi_h about z,
    then by -theta_h about y. wi + wo = 0 (or non-finite) gives h at the pole."""
    wo = _as_float(wo)
    wi = _as_float(wi)
    _check_last(wo, 3, "half_diff wo")
    _check_last(wi, 3, "half_diff wi")
    dt = np.result_type(wo, wi).type
    wi, wo = wi.astype(dt, copy=False), wo.astype(dt, copy=False)
    h = _normalize(wi + wo)
    cos_p, sin_p, cos_t, sin_t = _frame_of(h)
    x = wi[..., 0] * cos_p + wi[..., 1] * sin_p
    y = wi[..., 1] * cos_p - wi[..., 0] * sin_p
    z = wi[..., 2]
    d = np.empty(np.broadcast_shapes(h.shape, wi.shape), dtype=dt)
    d[..., 0] = x * cos_t - z * sin_t
    d[..., 1] = y
    d[..., 2] = x * sin_t + z * cos_t
    return h, d


def half_diff_inverse(h, d):
    """Inverse of half_diff, returning (wo, wi): wi = Rz(phi_h) Ry(theta_h) d, wo = reflection of
    wi about h."""
    h = _normalize(_as_float(h))
    d = _as_float(d)
    _check_last(h, 3, "half_diff_inverse h")
    _check_last(d, 3, "half_diff_inverse d")
    dt = np.result_type(h, d).type
    h, d = h.astype(dt, copy=False), d.astype(dt, copy=False)
    cos_p, sin_p, cos_t, sin_t = _frame_of(h)
    x = d[..., 0] * cos_t + d[..., 2] * sin_t
    z = d[..., 2] * cos_t - d[..., 0] * sin_t
    y = d[..., 1]
    wi = np.empty(np.broadcast_shapes(h.shape, d.shape), dtype=dt)
    wi[..., 0] = x * cos_p - y * sin_p
    wi[..., 1] = x * sin_p + y * cos_p
    wi[..., 2] = z
    wo = dt(2) * np.sum(wi * h, axis=-1, keepdims=True) * h - wi
    return wo, wi
