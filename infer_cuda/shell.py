"""Two-level height-field shell tracing (the seed's supplemental §1.6), numpy reference.

The material's height field sits in a shell over a base patch: in the patch's tangent space a
point is (u, v, z) with (u, v) in [0, 1]² and z in [h_min, h_max] (h_min = min(0, the lowest
height): the base, or below it where the relief dips under the base). A ray (origin,
direction) in that space enters and leaves the shell box at its top, bottom or sides; between
the two it is traced against the surface z = height(u, v), the bilinear interpolation of the
height texels (texel (x, y) at u = ((x+0.5)/R, (y+0.5)/R), clamped at the patch's edges).

- **Coarse level.** Cells of COARSE × COARSE texels hold the maximum of every height the
  bilinear surface takes over the cell (the texels of the cell and the ring of neighbours that
  its interpolation reads). The ray walks these cells in order (a 2-D DDA); a cell whose
  maximum lies below the ray's lowest point inside it is skipped.
- **Fine level.** In a cell the ray may hit, it is marched from the cell's entry point in at
  most COARSE equal steps of about one texel along its (u, v) footprint. The hit lies between the
  last step above the surface and the first below it and is refined by one secant step between
  the two. Without a hit the coarse walk goes on.
- **Silhouette.** A ray that leaves the shell without a hit misses (that is where a silhouette
  comes from); a ray that enters through a side below the surface hits at the side.

`trace` returns the hits, their ray parameter and (u, v, z), and per ray the coarse cells
visited and the fine steps taken (`coarse=False` marches every cell finely: the count without
the coarse level).

A `Surface` lets the patch show more of the material: `periods` exemplar periods along each
side, the height tiled (it wraps) or synthesized with U's lattices, offsets and weights
(pipeline.synthesis.HeightSynthesis), so that the relief traced is the one U's shading shows.
Those heights are float32, computed as U's fetch is (pipeline.reference), and the coarse level
holds bounds of them that are proven, not sampled (`surface_bound`).

Three paths run this algorithm with the same float64 operations in the same order, and give the
same bytes: this module's numpy code (backend "numpy", the reference), shell_trace.h compiled
for the CPU (backend "compiled", shell_cpu.cpp through ctypes, threaded) and the same header in
a CUDA kernel (shell_trace.cu, `run_cuda`). A change to one is a change to all three.
"""
from __future__ import annotations

import ctypes
import os
import struct
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.config import TRACERS
from pipeline.heightfield import COARSE, coarse_max  # noqa: F401  (part of this module's API)


def bilinear(height: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Height at (u, v): bilinear between texel centres, clamped at the edges (float64)."""
    r = height.shape[0]
    x = np.clip(np.asarray(u, np.float64) * r - 0.5, 0.0, r - 1.0)
    y = np.clip(np.asarray(v, np.float64) * r - 0.5, 0.0, r - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), r - 2) if r > 1 else np.zeros_like(x, np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), r - 2) if r > 1 else np.zeros_like(y, np.int64)
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, r - 1), np.minimum(y0 + 1, r - 1)
    h = np.asarray(height, np.float64)
    top = h[y0, x0] * (1 - fx) + h[y0, x1] * fx
    bot = h[y1, x0] * (1 - fx) + h[y1, x1] * fx
    return top * (1 - fy) + bot * fy


@dataclass(frozen=True)
class Surface:
    """How the patch [0, 1]² shows the material: `periods` exemplar periods along each side;
    the height tiled (synthesis None) or synthesized (a pipeline.synthesis.HeightSynthesis).
    Surface() is one period clamped at the edges, the tracer's original patch (mode 0)."""
    periods: int = 1
    synthesis: object = None

    def __post_init__(self):
        if not (isinstance(self.periods, (int, np.integer)) and 1 <= int(self.periods) <= 4096):
            raise ValueError(f"surface periods {self.periods!r}: an integer in [1, 4096]")

    @property
    def mode(self) -> int:
        """0: one period, clamped; 1: tiled, wrapping; 2: synthesized (shell_trace.h's Field)."""
        if self.synthesis is not None:
            return 2
        return 0 if self.periods == 1 else 1

    def material_uv(self, u, v) -> np.ndarray:
        """Patch (u, v) -> float32 [N, 2] in exemplar periods, as the tracer and U's fetch take
        them: float32(u·periods) (the product in float64, then rounded once)."""
        p = float(self.periods)
        return np.stack([(np.asarray(u, np.float64) * p).astype(np.float32),
                         (np.asarray(v, np.float64) * p).astype(np.float32)], 1)


PLAIN = Surface()


def surface_height(height: np.ndarray, surface: Surface, u, v) -> np.ndarray:
    """The patch's height at (u, v) in [0, 1]² (float64): mode 0 `bilinear`; else the float32
    fetch of U's contract at surface.material_uv, tiled (wrapping) or synthesized."""
    if surface.mode == 0:
        return bilinear(height, u, v)
    from pipeline.reference import fetch_bilinear
    uv = surface.material_uv(u, v)
    if surface.mode == 1:
        return fetch_bilinear(np.asarray(height, np.float32)[None], uv, True)[:, 0].astype(np.float64)
    return surface.synthesis(uv).astype(np.float64)


def _window_max(a: np.ndarray, w: int) -> np.ndarray:
    """M[y, x] = the largest a over rows y … y+w−1 and columns x … x+w−1, wrapping ([R, R])."""
    r = a.shape[0]
    w = min(int(w), r)
    m = np.asarray(a, np.float32)
    for axis in (0, 1):
        ext = np.concatenate([m, np.take(m, np.arange(w - 1), axis=axis)], axis=axis)
        out = np.take(ext, np.arange(r), axis=axis)
        for k in range(1, w):
            out = np.maximum(out, np.take(ext, np.arange(k, k + r), axis=axis))
        m = out
    return m


def _round_up(bound: np.ndarray, height: np.ndarray) -> np.ndarray:
    """A bound in float64 -> float32, raised by 10⁻⁶ of the field's magnitude: the float32
    fetch and look-up round a few times, each within half an ulp of |height|."""
    scale = max(float(np.max(np.abs(height))), 1e-30)
    return np.nextafter(np.asarray(bound + 1e-6 * scale, np.float32), np.float32(np.inf))


def surface_bound(height: np.ndarray, surface: Surface, cell: int = COARSE) -> np.ndarray:
    """[G, G] float32, G = ceil(periods·R / cell): per coarse cell of the patch an upper bound of
    every height the fine level can sample in it (the cell and one texel around it, for the
    rounding of the march's points).

    Tiled: the largest texel the wrapped bilinear fetch can read there. Synthesized: per lattice
    k and per tile of it that meets the cell, G_k = the largest Gaussianized height the fetch can
    read at that tile's offset, less 0.5; the blend's weights a = w0/n, b = w1/n (n² = w0² + w1²
    + 10⁻⁴) are ≥ 0 with a² + b² < 1, so by Cauchy–Schwarz a·g0' + b·g1' ≤ √(G0₊² + G1₊²),
    and z ≤ 0.5 + √(G0₊² + G1₊²) (the blend can exceed both lattices' maxima, by up to √2,
    where a = b); the LUT is non-decreasing, so the height is at most its entry above that z."""
    mode = surface.mode
    h = np.asarray(height, np.float32)
    if mode == 0:
        return coarse_max(h, cell)
    r = h.shape[0]
    n = surface.periods * r
    g = -(-n // cell)
    starts = np.arange(g) * cell
    if mode == 1:
        m = _window_max(h, cell + 4)
        idx = (starts - 2) % r
        return _round_up(m[np.ix_(idx, idx)].astype(np.float64), h)
    from pipeline.reference import synth_hash
    syn = surface.synthesis
    s = float(syn.tile_scale)
    gmax = _window_max(syn.plane_g, cell + 8).astype(np.float64)
    offsets = np.asarray(syn.offsets, np.float64)
    mask = len(offsets) - 1
    lo = (starts - 1) / r                      # the cell, one texel wider, in periods
    hi = (starts + cell + 1) / r
    zsq = np.zeros((g, g))
    for k in (0, 1):
        shift = 0.5 * k
        t_lo, t_hi = np.floor(lo * s + shift), np.floor(hi * s + shift)
        nt = int((t_hi - t_lo).max()) + 1
        tiles = t_lo[:, None] + np.arange(nt)[None, :]             # [g, nt] tile indices
        valid = tiles <= t_hi[:, None]
        ilo = np.maximum(lo[:, None], (tiles - shift) / s)          # the cell's part in the tile
        best = np.full((g, g), -np.inf)
        for a in range(nt):                    # tiles along v (rows)
            for b in range(nt):                # tiles along u (columns)
                ok = valid[:, a][:, None] & valid[:, b][None, :]
                cy = np.broadcast_to(tiles[:, a][:, None], (g, g))
                cx = np.broadcast_to(tiles[:, b][None, :], (g, g))
                j = (synth_hash(np.clip(cx, -2**31, 2**31 - 1).astype(np.int64),
                                np.clip(cy, -2**31, 2**31 - 1).astype(np.int64), k)
                     & np.uint32(mask)).astype(np.int64)
                xs = np.floor((ilo[:, b][None, :] + offsets[j, 0]) * r - 0.5) - 1
                ys = np.floor((ilo[:, a][:, None] + offsets[j, 1]) * r - 0.5) - 1
                val = gmax[ys.astype(np.int64) % r, xs.astype(np.int64) % r] - 0.5
                best = np.where(ok, np.maximum(best, val), best)
        zsq += np.maximum(best, 0.0) ** 2
    z = np.minimum(0.5 + np.sqrt(zsq), 1.0)
    lut = np.asarray(syn.lut, np.float64)
    nl = len(lut)
    i = np.minimum(np.floor(np.clip(z * nl - 0.5, 0, nl - 1)).astype(np.int64) + 2, nl - 1)
    return _round_up(lut[i], h)


@dataclass
class Hits:
    hit: np.ndarray          # bool [N]
    t: np.ndarray            # float64 [N], ray parameter of the hit (inf for a miss)
    uvz: np.ndarray          # float64 [N, 3], the hit point (nan for a miss)
    coarse_steps: np.ndarray  # int64 [N], coarse cells visited
    fine_steps: np.ndarray   # int64 [N], height samples taken by the fine level


def _fine_march(ci, a, b, steps, above, fine_steps):
    """The fine level of both tracers for rays ci over [a, b] in `steps` equal steps: the first
    step whose height above the surface (`above(idx, t)`) is <= 0, refined by a secant from the
    last step above (a ray that starts below hits at a). Counts the samples in fine_steps.
    Returns (found, t_found) per ray of ci."""
    dt = (b - a) / steps
    t_prev = a.copy()
    f_prev = above(ci, t_prev)
    fine_steps[ci] += 1
    found = f_prev <= 0                      # entered below the surface: a side or end face
    t_found = np.where(found, t_prev, np.inf)
    for k in range(1, int(steps.max()) + 1):
        go = ~found & (k <= steps)
        if not go.any():
            break
        t_k = a + dt * k
        f_k = np.full(len(ci), np.inf)
        f_k[go] = above(ci[go], t_k[go])
        fine_steps[ci[go]] += 1
        cross = go & (f_k <= 0)
        # Secant between the last step above (f_prev > 0) and the first below.
        t_sec = t_prev + (t_k - t_prev) * f_prev / np.where(cross, f_prev - f_k, 1.0)
        t_found = np.where(cross, t_sec, t_found)
        found |= cross
        t_prev = np.where(go, t_k, t_prev)
        f_prev = np.where(go, f_k, f_prev)
    return found, t_found


def shell_bottom(height) -> float:
    """The shell's bottom: 0 (the base), or the lowest height where the relief dips below it."""
    return min(0.0, float(np.min(height)))


def shell_interval(origin, direction, h_max: float, h_min: float = 0.0):
    """(t_enter, t_exit, inside) of the rays against the box [0, 1]² × [h_min, h_max] (slabs)."""
    o, d = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
    lo, hi = np.array([0.0, 0.0, float(h_min)]), np.array([1.0, 1.0, float(h_max)])
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta, tb = (lo - o) * inv, (hi - o) * inv
    t0 = np.where(np.isnan(ta), -np.inf, np.minimum(ta, tb))
    t1 = np.where(np.isnan(tb), np.inf, np.maximum(ta, tb))
    # A ray parallel to a slab is inside it for all t or for none.
    par = d == 0
    inside_par = (o >= lo) & (o <= hi)
    t0 = np.where(par, np.where(inside_par, -np.inf, np.inf), t0)
    t1 = np.where(par, np.where(inside_par, np.inf, -np.inf), t1)
    enter = np.maximum(t0.max(axis=1), 0.0)
    leave = t1.min(axis=1)
    return enter, leave, enter < leave


BACKENDS = TRACERS              # render.tracer


def trace(height: np.ndarray, h_max: float, origin, direction, coarse: bool = True,
          cell: int = COARSE, backend: str = "numpy", threads: int = 0,
          surface: Surface = PLAIN) -> Hits:
    """Trace rays (origin, direction [N, 3], tangent space) against the height field, shown
    across the patch as `surface` says. backend: "numpy" (reference) or "compiled" (threads:
    0 = every core); same bytes."""
    if backend == "compiled":
        return _trace_compiled(height, h_max, origin, direction, coarse, cell, threads,
                               surface=surface)
    if backend != "numpy":
        raise ValueError(f"shell tracer backend {backend!r}: one of {BACKENDS}")
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):   # non-finite rays miss
        return _trace_numpy(height, h_max, origin, direction, coarse, cell, surface)


def _trace_numpy(height, h_max, origin, direction, coarse, cell, surface=PLAIN) -> Hits:
    h = np.asarray(height, np.float32)
    r = h.shape[0] * surface.periods                 # texels across the patch
    o = np.asarray(origin, np.float64).reshape(-1, 3)
    d = np.asarray(direction, np.float64).reshape(-1, 3)
    n = len(o)
    cmax = surface_bound(h, surface, cell) if coarse else np.full((1, 1), np.inf, np.float32)
    g = cmax.shape[0]
    cw = cell / r if coarse else 1.0                 # coarse cell width in uv
    cap = cell if coarse else 1 << 30                # fine steps in one cell at most
    t_in, t_out, alive = shell_interval(o, d, h_max, shell_bottom(h))
    hit = np.zeros(n, bool)
    t_hit = np.full(n, np.inf)
    coarse_steps = np.zeros(n, np.int64)
    fine_steps = np.zeros(n, np.int64)
    # Fine step: one texel of (u, v) footprint; a steep ray's footprint is short, so its cell
    # segment is divided into at most `cell` steps.
    foot = np.hypot(d[:, 0], d[:, 1])
    with np.errstate(divide="ignore"):
        dt_texel = np.where(foot > 0, (1.0 / r) / np.maximum(np.abs(d[:, 0]), np.abs(d[:, 1])),
                            np.inf)
    # DDA over coarse cells.
    t_in = np.where(alive, t_in, 0.0)                # rays that miss the box: never marched
    p = o + d * t_in[:, None]
    cx = np.clip(np.floor(p[:, 0] / cw), 0, g - 1).astype(np.int64)
    cy = np.clip(np.floor(p[:, 1] / cw), 0, g - 1).astype(np.int64)
    step_x, step_y = np.where(d[:, 0] >= 0, 1, -1), np.where(d[:, 1] >= 0, 1, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        next_x = np.where(d[:, 0] > 0, (cx + 1) * cw, cx * cw)
        next_y = np.where(d[:, 1] > 0, (cy + 1) * cw, cy * cw)
        tmax_x = np.where(d[:, 0] != 0, (next_x - o[:, 0]) / d[:, 0], np.inf)
        tmax_y = np.where(d[:, 1] != 0, (next_y - o[:, 1]) / d[:, 1], np.inf)
        tdel_x = np.where(d[:, 0] != 0, cw / np.abs(d[:, 0]), np.inf)
        tdel_y = np.where(d[:, 1] != 0, cw / np.abs(d[:, 1]), np.inf)
    ta = t_in.copy()

    def below(idx, t):
        q = o[idx] + d[idx] * t[:, None]
        return q[:, 2] - surface_height(h, surface, q[:, 0], q[:, 1])

    while alive.any():
        idx = np.flatnonzero(alive)
        tb = np.minimum(np.minimum(tmax_x[idx], tmax_y[idx]), t_out[idx])
        coarse_steps[idx] += 1
        za = o[idx, 2] + d[idx, 2] * ta[idx]
        zb = o[idx, 2] + d[idx, 2] * tb
        cand = np.minimum(za, zb) <= cmax[cy[idx], cx[idx]]
        ci = idx[cand]
        if len(ci):
            a, b = ta[ci], tb[cand]
            with np.errstate(invalid="ignore"):
                steps = np.ceil(np.where(np.isfinite(dt_texel[ci]), (b - a) / dt_texel[ci], cell))
            steps = np.clip(steps, 1, cap).astype(np.int64)
            found, t_found = _fine_march(ci, a, b, steps, below, fine_steps)
            hit[ci[found]] = True
            t_hit[ci[found]] = t_found[found]
            alive[ci[found]] = False
        # Next coarse cell for the rays still alive.
        idx = np.flatnonzero(alive)
        if not len(idx):
            break
        tb = np.minimum(np.minimum(tmax_x[idx], tmax_y[idx]), t_out[idx])
        done = tb >= t_out[idx]
        alive[idx[done]] = False
        idx = idx[~done]
        tb = tb[~done]
        sx = tmax_x[idx] <= tmax_y[idx]
        cx[idx] = np.where(sx, cx[idx] + step_x[idx], cx[idx])
        cy[idx] = np.where(sx, cy[idx], cy[idx] + step_y[idx])
        tmax_x[idx] = np.where(sx, tmax_x[idx] + tdel_x[idx], tmax_x[idx])
        tmax_y[idx] = np.where(sx, tmax_y[idx], tmax_y[idx] + tdel_y[idx])
        ta[idx] = tb
        out = (cx[idx] < 0) | (cx[idx] >= g) | (cy[idx] < 0) | (cy[idx] >= g)
        alive[idx[out]] = False
        cx[idx] = np.clip(cx[idx], 0, g - 1)
        cy[idx] = np.clip(cy[idx], 0, g - 1)
    uvz = np.full((n, 3), np.nan)
    uvz[hit] = o[hit] + d[hit] * t_hit[hit, None]
    return Hits(hit, t_hit, uvz, coarse_steps, fine_steps)


def _levels(height, coarse: bool, cell: int, tiles_around: int = 0, surface: Surface = PLAIN):
    """(height f32 [R,R], cmax f32 [g,g], cell width in uv, fine-step cap) as trace (or, with
    tiles_around, trace_cylinder) uses them."""
    h = np.ascontiguousarray(height, np.float32)
    r = h.shape[0] * surface.periods
    if coarse:
        bound = coarse_max_periodic_v(h, cell) if tiles_around else surface_bound(h, surface, cell)
        return h, np.ascontiguousarray(bound, np.float32), cell / r, cell
    return h, np.full((1, 1), np.inf, np.float32), 1.0, 1 << 30


_LIB = None


def _lib():
    global _LIB
    if _LIB is None:
        from .build import SHELL_CPU

        lib = ctypes.CDLL(str(SHELL_CPU.build()))
        p = ctypes.c_void_p
        i64 = ctypes.c_int64
        lib.qtp_shell_trace.argtypes = [p, i64, p, i64, ctypes.c_double, i64, i64,
                                        ctypes.c_double, ctypes.c_double, i64,
                                        i64, i64, p, p, i64, p, i64, ctypes.c_float,
                                        p, p, i64, ctypes.c_int, p, p, p, p, p]
        lib.qtp_shell_trace.restype = ctypes.c_int
        lib.qtp_shell_synth_height.argtypes = [p, i64, p, i64, p, i64, ctypes.c_float, p, i64, p]
        lib.qtp_shell_synth_height.restype = ctypes.c_int
        _LIB = lib
    return _LIB


def _empty_hits(n: int) -> Hits:
    return Hits(np.zeros(n, np.int32), np.empty(n), np.empty((n, 3)), np.empty(n, np.int64),
                np.empty(n, np.int64))


def _synth_tables(surface: Surface):
    """(g, lut, offsets, tile scale) of a synthesized surface as contiguous float32 (or Nones)."""
    if surface.mode != 2:
        return None, None, None, 0.0
    syn = surface.synthesis
    return (np.ascontiguousarray(syn.plane_g, np.float32), np.ascontiguousarray(syn.lut, np.float32),
            np.ascontiguousarray(syn.offsets, np.float32), float(np.float32(syn.tile_scale)))


def _trace_compiled(height, h_max, origin, direction, coarse, cell, threads,
                    tiles_around: int = 0, surface: Surface = PLAIN) -> Hits:
    h, cmax, cw, cap = _levels(height, coarse, cell, tiles_around, surface)
    sg, sl, so, ts = _synth_tables(surface)
    ptr = (lambda a: None if a is None else a.ctypes.data)
    o = np.ascontiguousarray(np.asarray(origin, np.float64).reshape(-1, 3))
    d = np.ascontiguousarray(np.asarray(direction, np.float64).reshape(-1, 3))
    n = len(o)
    out = _empty_hits(n)
    threads = int(threads) or (os.cpu_count() or 1)
    rc = _lib().qtp_shell_trace(h.ctypes.data, h.shape[0], cmax.ctypes.data, cmax.shape[0], cw,
                                cap, int(cell), float(h_max), shell_bottom(h), int(tiles_around),
                                int(surface.periods), surface.mode, ptr(sg), ptr(sl),
                                0 if sl is None else len(sl), ptr(so),
                                0 if so is None else len(so), ts, o.ctypes.data, d.ctypes.data, n,
                                max(1, min(threads, 256)), out.hit.ctypes.data, out.t.ctypes.data,
                                out.uvz.ctypes.data, out.coarse_steps.ctypes.data,
                                out.fine_steps.ctypes.data)
    if rc:
        raise ValueError(f"compiled shell tracer refused its arguments (code {rc})")
    out.hit = out.hit.astype(bool)
    return out


def synth_height_compiled(synthesis, uv) -> np.ndarray:
    """shell_trace.h's synthesized height at uv [N, 2] (float32, in periods) -> float32 [N]: the
    function the compiled and CUDA tracers evaluate, for checking it against the reference."""
    g, lut, off, ts = _synth_tables(Surface(1, synthesis))
    uv = np.ascontiguousarray(np.asarray(uv, np.float32).reshape(-1, 2))
    out = np.empty(len(uv), np.float32)
    rc = _lib().qtp_shell_synth_height(g.ctypes.data, g.shape[0], lut.ctypes.data, len(lut),
                                       off.ctypes.data, len(off), ts, uv.ctypes.data, len(uv),
                                       out.ctypes.data)
    if rc:
        raise ValueError(f"compiled synthesized height refused its arguments (code {rc})")
    return out


# -- the CUDA kernel (shell_trace.cu), through its host program and files ------------------------
MAGIC_IN, MAGIC_OUT = b"QTPSHIN2", b"QTPSHOT1"


def write_cuda_input(path: Path, height, h_max: float, origin, direction, coarse: bool = True,
                     cell: int = COARSE, tiles_around: int = 0, surface: Surface = PLAIN) -> None:
    """The host program's input: magic, r, g, n (int64), cw, h_max, h_min (f64), cap, cell,
    tiles_around (int64; 0: the plane patch, k: the cylinder), periods, mode, lut_size,
    n_offsets (int64), tile_scale (f64 holding the f32), height f32 [r,r], cmax f32 [g,g], then
    for mode 2 the Gaussianized height f32 [r,r], its LUT f32 [lut_size] and the offsets
    f32 [n_offsets,2], then origins and directions f64 [n,3], little-endian."""
    h, cmax, cw, cap = _levels(height, coarse, cell, tiles_around, surface)
    sg, sl, so, ts = _synth_tables(surface)
    o = np.ascontiguousarray(np.asarray(origin, "<f8").reshape(-1, 3))
    d = np.ascontiguousarray(np.asarray(direction, "<f8").reshape(-1, 3))
    tables = [] if sg is None else [sg.astype("<f4"), sl.astype("<f4"), so.astype("<f4")]
    with open(path, "wb") as f:
        f.write(MAGIC_IN + struct.pack("<qqqdddqqqqqqqd", h.shape[0], cmax.shape[0], len(o), cw,
                                       float(h_max), shell_bottom(h), cap, int(cell),
                                       int(tiles_around), int(surface.periods), surface.mode,
                                       0 if sl is None else len(sl), 0 if so is None else len(so),
                                       ts))
        for a in (h.astype("<f4"), cmax.astype("<f4"), *tables, o, d):
            f.write(a.tobytes())


def read_cuda_output(path: Path, n: int) -> Hits:
    """The host program's output: magic, n, then hit i32 [n], t f64 [n], uvz f64 [n,3],
    coarse and fine steps i64 [n]."""
    b = Path(path).read_bytes()
    if b[:8] != MAGIC_OUT or struct.unpack_from("<q", b, 8)[0] != n:
        raise ValueError(f"{path}: not a shell tracer output for {n} rays")
    off = 16
    parts = []
    for dt, shape in (("<i4", (n,)), ("<f8", (n,)), ("<f8", (n, 3)), ("<i8", (n,)), ("<i8", (n,))):
        size = int(np.prod(shape)) * np.dtype(dt).itemsize
        parts.append(np.frombuffer(b, dt, int(np.prod(shape)), off).reshape(shape).copy())
        off += size
    return Hits(parts[0].astype(bool), parts[1], parts[2], parts[3], parts[4])


def run_cuda(program: Path, height, h_max: float, origin, direction, coarse: bool = True,
             cell: int = COARSE, repeats: int = 0, host: bool = False,
             tiles_around: int = 0, surface: Surface = PLAIN) -> tuple[Hits, dict]:
    """Trace on the GPU with the host program (build.build_shell_cuda); (hits, timing): with
    repeats > 0 the program also times the kernel (median ms of `repeats` launches). host: the
    program runs the same code on the CPU (no GPU needed, no timing)."""
    o = np.asarray(origin, np.float64).reshape(-1, 3)
    with tempfile.TemporaryDirectory(prefix="qtp-shell-") as tmp:
        src, dst = Path(tmp) / "in.bin", Path(tmp) / "out.bin"
        write_cuda_input(src, height, h_max, origin, direction, coarse, cell, tiles_around,
                         surface)
        proc = subprocess.run([str(program), str(src), str(dst), str(int(repeats)),
                               *(["--host"] if host else [])], capture_output=True, text=True)
        if proc.returncode:
            raise RuntimeError(f"{program}: exit {proc.returncode}: {proc.stderr.strip()[-500:]}")
        import json

        timing = json.loads(proc.stdout.strip().splitlines()[-1]) if proc.stdout.strip() else {}
        return read_cuda_output(dst, len(o)), timing


# -- a cylinder as the base surface ----------------------------------------------------------
# The base surface is the cylinder of radius R0 = k/(2π) about the x axis, 0 <= x <= 1, so that
# k tiles of the material go around it and one along it with square texels. A point at angle
# φ = atan2(z, y) has uv (x, −k·φ/(2π)) (v taken mod 1 for the maps); its frame is
# (x̂, (0, sin φ, −cos φ), n = (0, cos φ, sin φ)), right-handed with the normal outwards.
# The relief displaces it along n by height(u, v) (bilinear, clamped in u, periodic in v): the
# shell is R0 <= r <= R0 + h_max. atan2 is computed by `atan2`, made of + − × ÷ alone, so that
# compiled and CUDA paths can repeat it to the bit.

# atan on [0, tan(π/12)]: the odd Taylor series to x^23 (error below 1e-14 there).
_ATAN_COEF = tuple((-1.0) ** k / (2 * k + 1) for k in range(12))
_TAN_PI_12 = 0.2679491924311227
_SQRT3 = 1.7320508075688772
_PI = 3.141592653589793


def atan2(z, y):
    """atan2 of arrays in float64 from + − × ÷ alone (within 1e-14 of numpy's)."""
    z, y = np.asarray(z, np.float64), np.asarray(y, np.float64)
    ay, az = np.abs(y), np.abs(z)
    swap = az > ay
    num, den = np.where(swap, ay, az), np.where(swap, az, ay)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    big = x > _TAN_PI_12
    xr = np.where(big, (x * _SQRT3 - 1.0) / (x + _SQRT3), x)
    x2 = xr * xr
    p = np.full_like(xr, _ATAN_COEF[-1])
    for c in _ATAN_COEF[-2::-1]:
        p = p * x2 + c
    a = np.where(big, _PI / 6.0, 0.0) + xr * p
    a = np.where(swap, _PI / 2.0 - a, a)
    a = np.where(y < 0, _PI - a, a)
    return np.where(z < 0, -a, a)


@dataclass(frozen=True)
class Cylinder:
    tiles_around: int = 2

    @property
    def radius(self) -> float:
        return self.tiles_around / (2.0 * _PI)

    def uv(self, p: np.ndarray) -> np.ndarray:
        """(u, v) of points [N, 3] (v in [0, 1))."""
        v = -(float(self.tiles_around) / (2.0 * _PI)) * atan2(p[:, 2], p[:, 1])
        return np.stack([p[:, 0], v - np.floor(v)], 1)

    def frame(self, p: np.ndarray) -> np.ndarray:
        """[N, 3, 3] rows: the base frame's x, y and normal at the points' angles."""
        r = np.sqrt(p[:, 1] * p[:, 1] + p[:, 2] * p[:, 2])
        c, s = p[:, 1] / r, p[:, 2] / r
        zero, one = np.zeros_like(c), np.ones_like(c)
        return np.stack([np.stack([one, zero, zero], 1), np.stack([zero, s, -c], 1),
                         np.stack([zero, c, s], 1)], 1)


def coarse_max_periodic_v(height: np.ndarray, cell: int) -> np.ndarray:
    """[G, G]: per coarse cell (rows: v, columns: u) the largest height its bilinear surface
    reads, rows periodic, columns clamped; then the largest over the cell and its 8 neighbours
    (a coarse step of the cylinder tracer reaches at most one cell further in each axis)."""
    h = np.asarray(height, np.float32)
    r = h.shape[0]
    g = -(-r // cell)
    own = np.empty((g, g), np.float32)
    for i in range(g):
        rows = np.arange(cell * i - 1, min(cell * (i + 1), r) + 1) % r
        for j in range(g):
            x0, x1 = max(cell * j - 1, 0), min(cell * (j + 1) + 1, r)
            own[i, j] = h[rows][:, x0:x1].max()
    out = np.full((g, g), -np.inf, np.float32)
    for di in (-1, 0, 1):
        rolled = np.roll(own, di, axis=0)
        for dj in (-1, 0, 1):
            lo, hi = max(dj, 0), g + min(dj, 0)
            shifted = np.full((g, g), -np.inf, np.float32)
            shifted[:, lo:hi] = rolled[:, lo - dj:hi - dj]
            out = np.maximum(out, shifted)
    return np.maximum(out, own)


def _bilinear_periodic_v(h: np.ndarray, u, v):
    """Height at (u, v): bilinear between texel centres, clamped in u, periodic in v."""
    r = h.shape[0]
    x = np.clip(u * r - 0.5, 0.0, r - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), r - 2) if r > 1 else np.zeros_like(x, np.int64)
    fx = x - x0
    x1 = np.minimum(x0 + 1, r - 1)
    y = v * r - 0.5
    yf = np.floor(y)
    fy = y - yf
    y0 = yf.astype(np.int64) % r
    y1 = (y0 + 1) % r
    hd = np.asarray(h, np.float64)
    top = hd[y0, x0] * (1 - fx) + hd[y0, x1] * fx
    bot = hd[y1, x0] * (1 - fx) + hd[y1, x1] * fx
    return top * (1 - fy) + bot * fy


def trace_cylinder(height: np.ndarray, h_max: float, origin, direction, cyl: Cylinder = Cylinder(),
                   coarse: bool = True, cell: int = COARSE, backend: str = "numpy",
                   threads: int = 0) -> Hits:
    """Trace rays (world space) against the relief on the cylinder: uvz of a hit is (u, v,
    height above the base). Two levels: coarse steps of one cell width along the ray, skipped
    when the ray's lowest radius over the step is above R0 + the cell's bound; in the others
    fine steps of one texel (at most `cell`), the crossing refined by a secant. coarse=False:
    fine steps over the whole path. backend: as trace's (the same bytes)."""
    if backend == "compiled":
        return _trace_compiled(height, h_max, origin, direction, coarse, cell, threads,
                               cyl.tiles_around)
    if backend != "numpy":
        raise ValueError(f"shell tracer backend {backend!r}: one of {BACKENDS}")
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):   # non-finite rays miss
        return _trace_cylinder_numpy(height, h_max, origin, direction, cyl, coarse, cell)


def _trace_cylinder_numpy(height, h_max, origin, direction, cyl, coarse, cell) -> Hits:
    h = np.asarray(height, np.float32)
    r = h.shape[0]
    o = np.asarray(origin, np.float64).reshape(-1, 3)
    d = np.asarray(direction, np.float64).reshape(-1, 3)
    n = len(o)
    r0 = cyl.radius
    r1 = r0 + float(h_max)
    r_bottom = r0 + shell_bottom(h)
    cw = cell / r if coarse else 1.0
    g = -(-r // cell) if coarse else 1
    bound = coarse_max_periodic_v(h, cell) if coarse else np.full((1, 1), np.inf, np.float32)
    cap = cell if coarse else 1 << 30
    # The shell: inside the outer cylinder, between the end planes x = 0 and x = 1, before the
    # shell's inner cylinder (a ray that reaches it has crossed the relief by then).
    a2 = d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
    b2 = o[:, 1] * d[:, 1] + o[:, 2] * d[:, 2]
    c_out = o[:, 1] * o[:, 1] + o[:, 2] * o[:, 2] - r1 * r1
    c_in = o[:, 1] * o[:, 1] + o[:, 2] * o[:, 2] - r_bottom * r_bottom
    disc_out = b2 * b2 - a2 * c_out
    disc_in = b2 * b2 - a2 * c_in
    with np.errstate(divide="ignore", invalid="ignore"):
        sq_out = np.sqrt(np.maximum(disc_out, 0.0))
        sq_in = np.sqrt(np.maximum(disc_in, 0.0))
        t_enter = (-b2 - sq_out) / a2
        t_leave = (-b2 + sq_out) / a2
        t_base = (-b2 - sq_in) / a2
        inv = 1.0 / d[:, 0]
        tx0, tx1 = (0.0 - o[:, 0]) * inv, (1.0 - o[:, 0]) * inv
    tx_lo = np.where(d[:, 0] == 0, np.where((o[:, 0] >= 0) & (o[:, 0] <= 1), -np.inf, np.inf),
                     np.minimum(tx0, tx1))
    tx_hi = np.where(d[:, 0] == 0, np.where((o[:, 0] >= 0) & (o[:, 0] <= 1), np.inf, -np.inf),
                     np.maximum(tx0, tx1))
    ok = (a2 > 0) & (disc_out > 0)
    t_in = np.maximum(np.maximum(t_enter, tx_lo), 0.0)
    t_out = np.minimum(t_leave, tx_hi)
    t_out = np.where((a2 > 0) & (disc_in > 0) & (t_base > t_in), np.minimum(t_out, t_base), t_out)
    length = np.sqrt(d[:, 0] * d[:, 0] + a2)
    alive = ok & (t_in < t_out) & (length > 0) & (length < np.inf)
    dt_fine = (1.0 / r) / np.where(length > 0, length, 1.0)
    dt_coarse = cw / np.where(length > 0, length, 1.0)
    hit = np.zeros(n, bool)
    t_hit = np.full(n, np.inf)
    coarse_steps = np.zeros(n, np.int64)
    fine_steps = np.zeros(n, np.int64)
    ta = np.where(alive, t_in, 0.0)
    k_over = float(cyl.tiles_around) / (2.0 * _PI)

    def uv_at(idx, t):
        p = o[idx] + d[idx] * t[:, None]
        v = -k_over * atan2(p[:, 2], p[:, 1])
        return p, p[:, 0], v - np.floor(v)

    def above(idx, t):
        p, u, v = uv_at(idx, t)
        rad = np.sqrt(p[:, 1] * p[:, 1] + p[:, 2] * p[:, 2])
        return (rad - r0) - _bilinear_periodic_v(h, u, v)

    while alive.any():
        idx = np.flatnonzero(alive)
        a = ta[idx]
        b = np.minimum(a + dt_coarse[idx], t_out[idx])
        coarse_steps[idx] += 1
        # Lowest radius over [a, b]: r² is convex in t, its minimum at t* clamped to [a, b].
        with np.errstate(divide="ignore", invalid="ignore"):
            ts = np.clip(-b2[idx] / a2[idx], a, b)
        q = o[idx] + d[idx] * ts[:, None]
        r_low = np.sqrt(q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2])
        _, u_a, v_a = uv_at(idx, a)
        cu = np.clip(np.floor(u_a / cw), 0, g - 1).astype(np.int64)
        cv = np.clip(np.floor(v_a / cw), 0, g - 1).astype(np.int64)
        cand = (r_low - r0) <= bound[cv, cu]
        ci = idx[cand]
        if len(ci):
            a_c, b_c = a[cand], b[cand]
            steps = np.clip(np.ceil((b_c - a_c) / dt_fine[ci]), 1, cap).astype(np.int64)
            found, t_found = _fine_march(ci, a_c, b_c, steps, above, fine_steps)
            hit[ci[found]] = True
            t_hit[ci[found]] = t_found[found]
            alive[ci[found]] = False
        idx = np.flatnonzero(alive)
        b_all = np.minimum(ta[idx] + dt_coarse[idx], t_out[idx])
        done = (b_all >= t_out[idx]) | (b_all <= ta[idx])    # the last: a step too small for t
        alive[idx[done]] = False
        ta[idx] = b_all
    uvz = np.full((n, 3), np.nan)
    if hit.any():
        p, u, v = uv_at(np.flatnonzero(hit), t_hit[hit])
        rad = np.sqrt(p[:, 1] * p[:, 1] + p[:, 2] * p[:, 2])
        uvz[hit] = np.stack([u, v, rad - r0], 1)
    return Hits(hit, t_hit, uvz, coarse_steps, fine_steps)
