"""Two-level height-field shell tracing (the seed's supplemental §1.6), numpy reference.

The material's height field sits in a shell over a base patch: in the patch's tangent space a
point is (u, v, z) with (u, v) in [0, 1]² and z in [0, h_max] above the base. A ray (origin,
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


@dataclass
class Hits:
    hit: np.ndarray          # bool [N]
    t: np.ndarray            # float64 [N], ray parameter of the hit (inf for a miss)
    uvz: np.ndarray          # float64 [N, 3], the hit point (nan for a miss)
    coarse_steps: np.ndarray  # int64 [N], coarse cells visited
    fine_steps: np.ndarray   # int64 [N], height samples taken by the fine level


def shell_interval(origin, direction, h_max: float):
    """(t_enter, t_exit, inside) of the rays against the box [0, 1]² × [0, h_max] (slabs)."""
    o, d = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([1.0, 1.0, float(h_max)])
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
          cell: int = COARSE, backend: str = "numpy", threads: int = 0) -> Hits:
    """Trace rays (origin, direction [N, 3], tangent space) against the height field.
    backend: "numpy" (reference) or "compiled" (threads: 0 = every core); same bytes."""
    if backend == "compiled":
        return _trace_compiled(height, h_max, origin, direction, coarse, cell, threads)
    if backend != "numpy":
        raise ValueError(f"shell tracer backend {backend!r}: one of {BACKENDS}")
    h = np.asarray(height, np.float32)
    r = h.shape[0]
    o = np.asarray(origin, np.float64).reshape(-1, 3)
    d = np.asarray(direction, np.float64).reshape(-1, 3)
    n = len(o)
    cmax = coarse_max(h, cell) if coarse else np.full((1, 1), np.inf, np.float32)
    g = cmax.shape[0]
    cw = cell / r if coarse else 1.0                 # coarse cell width in uv
    cap = cell if coarse else 1 << 30                # fine steps in one cell at most
    t_in, t_out, alive = shell_interval(o, d, h_max)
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

    def below(t, idx):
        q = o[idx] + d[idx] * t[:, None]
        return q[:, 2] - bilinear(h, q[:, 0], q[:, 1])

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
            dt = (b - a) / steps
            t_prev = a.copy()
            f_prev = below(t_prev, ci)
            fine_steps[ci] += 1
            found = f_prev <= 0                      # entered below the surface: a side wall
            t_found = np.where(found, t_prev, np.inf)
            for k in range(1, int(steps.max()) + 1):
                go = ~found & (k <= steps)
                if not go.any():
                    break
                t_k = a + dt * k
                f_k = np.full(len(ci), np.inf)
                f_k[go] = below(t_k[go], ci[go])
                fine_steps[ci[go]] += 1
                cross = go & (f_k <= 0)
                # Secant between the last step above (f_prev > 0) and the first below.
                t_sec = t_prev + (t_k - t_prev) * f_prev / np.where(cross, f_prev - f_k, 1.0)
                t_found = np.where(cross, t_sec, t_found)
                found |= cross
                t_prev = np.where(go, t_k, t_prev)
                f_prev = np.where(go, f_k, f_prev)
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


def _levels(height, coarse: bool, cell: int):
    """(height f32 [R,R], cmax f32 [g,g], cell width in uv, fine-step cap) as trace uses them."""
    h = np.ascontiguousarray(height, np.float32)
    r = h.shape[0]
    if coarse:
        return h, np.ascontiguousarray(coarse_max(h, cell), np.float32), cell / r, cell
    return h, np.full((1, 1), np.inf, np.float32), 1.0, 1 << 30


_LIB = None


def _lib():
    global _LIB
    if _LIB is None:
        from .build import SHELL_CPU

        lib = ctypes.CDLL(str(SHELL_CPU.build()))
        p = ctypes.c_void_p
        lib.qtp_shell_trace.argtypes = [p, ctypes.c_int64, p, ctypes.c_int64, ctypes.c_double,
                                        ctypes.c_int64, ctypes.c_int64, ctypes.c_double, p, p,
                                        ctypes.c_int64, ctypes.c_int, p, p, p, p, p]
        lib.qtp_shell_trace.restype = ctypes.c_int
        _LIB = lib
    return _LIB


def _empty_hits(n: int) -> Hits:
    return Hits(np.zeros(n, np.int32), np.empty(n), np.empty((n, 3)), np.empty(n, np.int64),
                np.empty(n, np.int64))


def _trace_compiled(height, h_max, origin, direction, coarse, cell, threads) -> Hits:
    h, cmax, cw, cap = _levels(height, coarse, cell)
    o = np.ascontiguousarray(np.asarray(origin, np.float64).reshape(-1, 3))
    d = np.ascontiguousarray(np.asarray(direction, np.float64).reshape(-1, 3))
    n = len(o)
    out = _empty_hits(n)
    threads = int(threads) or (os.cpu_count() or 1)
    rc = _lib().qtp_shell_trace(h.ctypes.data, h.shape[0], cmax.ctypes.data, cmax.shape[0], cw,
                                cap, int(cell), float(h_max), o.ctypes.data, d.ctypes.data, n,
                                max(1, min(threads, 256)), out.hit.ctypes.data, out.t.ctypes.data,
                                out.uvz.ctypes.data, out.coarse_steps.ctypes.data,
                                out.fine_steps.ctypes.data)
    if rc:
        raise ValueError(f"compiled shell tracer refused its arguments (code {rc})")
    out.hit = out.hit.astype(bool)
    return out


# -- the CUDA kernel (shell_trace.cu), through its host program and files ------------------------
MAGIC_IN, MAGIC_OUT = b"QTPSHIN1", b"QTPSHOT1"


def write_cuda_input(path: Path, height, h_max: float, origin, direction, coarse: bool = True,
                     cell: int = COARSE) -> None:
    """The host program's input: magic, r, g, n (int64), cw, h_max (f64), cap, cell (int64),
    height f32 [r,r], cmax f32 [g,g], origins and directions f64 [n,3], little-endian."""
    h, cmax, cw, cap = _levels(height, coarse, cell)
    o = np.ascontiguousarray(np.asarray(origin, "<f8").reshape(-1, 3))
    d = np.ascontiguousarray(np.asarray(direction, "<f8").reshape(-1, 3))
    with open(path, "wb") as f:
        f.write(MAGIC_IN + struct.pack("<qqqddqq", h.shape[0], cmax.shape[0], len(o), cw,
                                       float(h_max), cap, int(cell)))
        for a in (h.astype("<f4"), cmax.astype("<f4"), o, d):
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
             cell: int = COARSE, repeats: int = 0, host: bool = False) -> tuple[Hits, dict]:
    """Trace on the GPU with the host program (build.build_shell_cuda); (hits, timing): with
    repeats > 0 the program also times the kernel (median ms of `repeats` launches). host: the
    program runs the same code on the CPU (no GPU needed, no timing)."""
    o = np.asarray(origin, np.float64).reshape(-1, 3)
    with tempfile.TemporaryDirectory(prefix="qtp-shell-") as tmp:
        src, dst = Path(tmp) / "in.bin", Path(tmp) / "out.bin"
        write_cuda_input(src, height, h_max, origin, direction, coarse, cell)
        proc = subprocess.run([str(program), str(src), str(dst), str(int(repeats)),
                               *(["--host"] if host else [])], capture_output=True, text=True)
        if proc.returncode:
            raise RuntimeError(f"{program}: exit {proc.returncode}: {proc.stderr.strip()[-500:]}")
        import json

        timing = json.loads(proc.stdout.strip().splitlines()[-1]) if proc.stdout.strip() else {}
        return read_cuda_output(dst, len(o)), timing
