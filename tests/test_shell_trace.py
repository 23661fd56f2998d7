"""The two-level shell tracer (infer_cuda/shell.py) against a brute-force march written here on
its own: 1/16-texel steps along the ray, scipy's map_coordinates for the bilinear surface, a
bisection for the crossing. Hits must lie within one texel for at least 99.9% of rays and the
misses must be the same rays; the coarse level must bound the surface and save fine steps."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from infer_cuda import shell

R, H_MAX = 64, 0.08


def _height(seed=0):
    """A smooth random height field in [0, H_MAX] (a few low Fourier modes)."""
    rng = np.random.default_rng(seed)
    y, x = (np.mgrid[0:R, 0:R] + 0.5) / R
    h = np.zeros((R, R))
    for _ in range(8):
        kx, ky = rng.integers(1, 6, 2)
        h += rng.normal() * np.sin(2 * np.pi * (kx * x + ky * y) + rng.uniform(0, 2 * np.pi))
    h = (h - h.min()) / (h.max() - h.min())
    return (h * H_MAX * 0.9).astype(np.float32)


def _surface(h, u, v):
    return map_coordinates(h.astype(np.float64), [v * R - 0.5, u * R - 0.5], order=1,
                           mode="nearest")


def _brute(h, o, d):
    """Per ray the first crossing of z = surface(u, v) inside the box (nan where none): samples
    every 1/16 texel of path length, then 50 bisections between the last sample above and the
    first below; a ray whose first sample inside the box is below hits there (a side)."""
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    step = (1.0 / R) / 16
    t = np.arange(0.0, 3.0, step)
    p = o[:, None, :] + t[None, :, None] * d[:, None, :]
    # Below z = 0 counts as inside: a ray that reaches the base hits it (f <= 0 there).
    inside = np.all((p[..., :2] >= 0) & (p[..., :2] <= 1), axis=2) & (p[..., 2] <= H_MAX)
    f = p[..., 2] - _surface(h, np.clip(p[..., 0], 0, 1), np.clip(p[..., 1], 0, 1))
    below = inside & (f <= 0)
    any_ = below.any(axis=1)
    k = np.argmax(below, axis=1)
    out = np.full((len(o), 3), np.nan)
    rows = np.flatnonzero(any_)
    side = (k[rows] == 0) | ~inside[rows, np.maximum(k[rows] - 1, 0)]
    out[rows[side]] = p[rows[side], k[rows[side]]]
    r = rows[~side]
    a, b = t[k[r] - 1], t[k[r]]
    for _ in range(50):
        m = 0.5 * (a + b)
        q = o[r] + m[:, None] * d[r]
        under = q[:, 2] - _surface(h, q[:, 0], q[:, 1]) <= 0
        b, a = np.where(under, m, b), np.where(under, a, m)
    out[r] = o[r] + b[:, None] * d[r]
    return out


def _rays(n, seed=1):
    """Grazing and steep view rays from above the shell, and rays from outside its sides."""
    rng = np.random.default_rng(seed)
    theta = np.arccos(rng.uniform(np.cos(np.radians(88)), 1.0, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    d = -np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    target = np.concatenate([rng.uniform(0, 1, (n, 2)), rng.uniform(0, H_MAX, (n, 1))], 1)
    o = target - d * rng.uniform(0.05, 1.5, (n, 1))       # some start outside the sides
    outside = ~(np.all((o[:, :2] >= 0) & (o[:, :2] <= 1), axis=1) & (o[:, 2] <= H_MAX))
    return o[outside], d[outside]


def test_coarse_max_bounds_the_bilinear_surface():
    h = _height(3)
    cmax = shell.coarse_max(h, 16)
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 1, (2, 200_000))
    s = _surface(h, u, v)
    cell = np.minimum((v * R) // 16, 3).astype(int), np.minimum((u * R) // 16, 3).astype(int)
    assert np.all(s <= cmax[cell] + 1e-6)


@pytest.mark.parametrize("cell", [32, 8])
def test_tracer_matches_brute_force_march(cell):
    h = _height()
    o, d = _rays(3000)
    res = shell.trace(h, H_MAX, o, d, cell=cell)
    ref = np.concatenate([_brute(h, o[i:i + 500], d[i:i + 500]) for i in range(0, len(o), 500)])
    ref_hit, ref_uv = ~np.isnan(ref[:, 0]), ref[:, :2]
    assert 0.2 < ref_hit.mean() < 0.98                     # both kinds of rays are there
    assert np.array_equal(res.hit, ref_hit), np.flatnonzero(res.hit != ref_hit)[:10]
    err = np.abs(res.uvz[ref_hit, :2] - ref_uv[ref_hit]).max(axis=1)
    assert np.mean(err <= 1.0 / R) >= 0.999, np.sort(err)[-5:]
    # Off the sides, a hit lies on the surface up to what one secant step leaves.
    top = res.hit & np.all((res.uvz[:, :2] > 1e-9) & (res.uvz[:, :2] < 1 - 1e-9), axis=1)
    z = _surface(h, res.uvz[top, 0], res.uvz[top, 1])
    assert np.abs(res.uvz[top, 2] - z).max() < 0.03 * H_MAX     # measured: 2%


def _bumps(seed=5, n=4):
    """Low ground with a few tall round bumps: where skipping empty cells pays."""
    rng = np.random.default_rng(seed)
    y, x = (np.mgrid[0:R, 0:R] + 0.5) / R
    h = np.zeros((R, R))
    for cx, cy in rng.uniform(0.1, 0.9, (n, 2)):
        h = np.maximum(h, np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * 0.06 ** 2)))
    return (h * H_MAX * 0.95).astype(np.float32)


def test_coarse_level_saves_fine_steps():
    """On low ground with bumps the coarse level skips empty cells: measured 1.8× fewer fine
    steps (cells of 8 texels). Steep bumps are where one-texel fine steps can step over a
    grazing ray's crossing: measured 0.4% of rays differ from the brute-force march here (the
    smooth field above: none), and 1 ray in 1890 between the two-level and one-level march."""
    h = _bumps()
    o, d = _rays(2000, seed=4)
    two = shell.trace(h, H_MAX, o, d, cell=8)
    one = shell.trace(h, H_MAX, o, d, coarse=False)
    ref_hit = ~np.isnan(_brute(h, o, d)[:, 0])
    assert np.mean(two.hit == ref_hit) >= 0.99 and np.mean(two.hit == one.hit) >= 0.999
    both = two.hit & one.hit
    assert np.mean(np.abs(two.uvz[both, :2] - one.uvz[both, :2]).max(axis=1) <= 1.0 / R) >= 0.999
    assert one.fine_steps.sum() > 1.5 * two.fine_steps.sum(), (one.fine_steps.sum(), two.fine_steps.sum())


CYL = shell.Cylinder(2)


def _brute_cylinder(h, o, d):
    """The first crossing of r = R0 + surface(u, v) on the cylinder, marched like _brute with
    numpy's arctan2 and scipy's periodic bilinear interpolation in v: (u, v) per ray, nan where
    none; a ray whose first sample inside the shell is below hits there (an end face)."""
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    t = np.arange(0.0, 3.5, (1.0 / R) / 16)          # the rays start within 2.5 of the surface
    r0, k = CYL.radius, CYL.tiles_around

    def f(p):
        rad = np.hypot(p[..., 1], p[..., 2])
        v = -k * np.arctan2(p[..., 2], p[..., 1]) / (2 * np.pi)
        v = v - np.floor(v)
        x = np.clip(np.clip(p[..., 0], 0, 1) * R - 0.5, 0, R - 1)
        s = map_coordinates(h.astype(np.float64), [v * R - 0.5, x], order=1, mode="grid-wrap")
        return rad - r0 - s, rad, v

    p = o[:, None, :] + t[None, :, None] * d[:, None, :]
    g, rad, v = f(p)
    inside = (p[..., 0] >= 0) & (p[..., 0] <= 1) & (rad <= r0 + H_MAX)
    below = inside & (g <= 0)
    out = np.full((len(o), 2), np.nan)
    rows = np.flatnonzero(below.any(axis=1))
    k_ = np.argmax(below, axis=1)[rows]
    side = (k_ == 0) | ~inside[rows, np.maximum(k_ - 1, 0)]
    out[rows[side]] = np.stack([p[rows[side], k_[side], 0], v[rows[side], k_[side]]], 1)
    r, kk = rows[~side], k_[~side]
    a, b = t[kk - 1], t[kk]
    for _ in range(50):
        m = 0.5 * (a + b)
        under = f(o[r] + m[:, None] * d[r])[0] <= 0
        b, a = np.where(under, m, b), np.where(under, a, m)
    q = o[r] + b[:, None] * d[r]
    out[r] = np.stack([q[:, 0], f(q)[2]], 1)
    return out


def _cylinder_rays(n, seed=1):
    """Rays from all around the cylinder towards points near its surface, its ends included."""
    rng = np.random.default_rng(seed)
    phi = rng.uniform(0, 2 * np.pi, n)
    rad = CYL.radius + rng.uniform(-0.02, H_MAX, n)
    target = np.stack([rng.uniform(-0.05, 1.05, n), rad * np.cos(phi), rad * np.sin(phi)], 1)
    away = rng.normal(size=(n, 3))
    o = target + away / np.linalg.norm(away, axis=1, keepdims=True) * rng.uniform(0.3, 2.5, (n, 1))
    return o, target - o


def test_atan2_from_arithmetic_matches_numpy():
    rng = np.random.default_rng(0)
    y, z = rng.normal(size=(2, 200_000))
    y[:4], z[:4] = [1.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -1.0]
    assert np.abs(shell.atan2(z, y) - np.arctan2(z, y)).max() < 1e-14


def test_cylinder_tracer_matches_brute_force_march():
    """Measured: the same 1326 of 1500 rays hit, every hit within one texel (bounds: 99.8% and
    99.9%). Without the coarse level: the same hits."""
    h = _height()
    o, d = _cylinder_rays(1500)
    res = shell.trace_cylinder(h, H_MAX, o, d, CYL)
    ref = np.concatenate([_brute_cylinder(h, o[i:i + 250], d[i:i + 250])
                          for i in range(0, len(o), 250)])
    ref_hit = ~np.isnan(ref[:, 0])
    assert 0.5 < ref_hit.mean() < 0.98
    assert np.mean(res.hit == ref_hit) >= 0.998, np.flatnonzero(res.hit != ref_hit)[:10]
    both = res.hit & ref_hit
    dv = np.abs(res.uvz[both, 1] - ref[both, 1])
    err = np.maximum(np.abs(res.uvz[both, 0] - ref[both, 0]), np.minimum(dv, 1 - dv))
    assert np.mean(err <= 1.0 / R) >= 0.999, np.sort(err)[-5:]
    one = shell.trace_cylinder(h, H_MAX, o, d, CYL, coarse=False)
    assert np.mean(one.hit == res.hit) >= 0.999
    assert one.fine_steps.sum() >= res.fine_steps.sum()


def test_rays_that_miss_the_shell_and_flat_zero_height():
    h = np.zeros((R, R), np.float32)
    o = np.array([[0.5, 0.5, 1.0], [2.0, 2.0, 1.0], [0.2, 0.3, 0.5]])
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [0.3, 0.1, -1.0]])
    res = shell.trace(h, 0.1, o, d)
    assert res.hit.tolist() == [True, False, True]
    assert np.allclose(res.uvz[0], [0.5, 0.5, 0.0]) and np.allclose(res.uvz[2], [0.35, 0.35, 0.0])


def _same_bytes(a, b):
    return {k: np.asarray(getattr(a, k)).tobytes() == np.asarray(getattr(b, k)).tobytes()
            for k in ("hit", "t", "uvz", "coarse_steps", "fine_steps")}


@pytest.mark.parametrize("coarse,cell,threads", [(True, 32, 2), (True, 8, 1), (False, 32, 2)])
def test_compiled_tracer_has_the_numpy_bytes(coarse, cell, threads):
    """shell_trace.h compiled for the CPU (shell_cpu.cpp): every output of every ray, bit for
    bit, on both height fields, rays from every side and a few degenerate ones."""
    o, d = _rays(3000, seed=7)
    # Vertical, axis-parallel and horizontal rays, and one through a coarse cell's corner.
    o = np.concatenate([o, [[0.3, 0.4, 1.0], [-0.5, 0.25, 0.05], [0.5, 0.5, 0.05],
                            [0.25, 0.25, 1.0]]])
    d = np.concatenate([d, [[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0],
                            [0.5, 0.5, -1.0]]])
    for h in (_height(), _bumps(), _height() - 0.3 * H_MAX):     # the last dips below the base
        ref = shell.trace(h, H_MAX, o, d, coarse=coarse, cell=cell)
        got = shell.trace(h, H_MAX, o, d, coarse=coarse, cell=cell, backend="compiled",
                          threads=threads)
        assert all(_same_bytes(ref, got).values()), _same_bytes(ref, got)
        assert 0.2 < ref.hit.mean() < 0.99
    oc, dc = _cylinder_rays(1500, seed=threads)
    for h in (_height(), _bumps()):
        ref = shell.trace_cylinder(h, H_MAX, oc, dc, CYL, coarse=coarse, cell=cell)
        got = shell.trace_cylinder(h, H_MAX, oc, dc, CYL, coarse=coarse, cell=cell,
                                   backend="compiled", threads=threads)
        assert all(_same_bytes(ref, got).values()), _same_bytes(ref, got)


@pytest.fixture(scope="module")
def shell_program(tmp_path_factory):
    from infer_cuda import build, kernel

    if build.nvcc_path() is None:
        pytest.skip("nvcc not installed")
    if kernel.gpu_available():
        return build.build_shell_cuda()
    # One arch is enough to compile and warning-check every line (5 s of nvcc).
    return build.build_shell_cuda(archs=("90",), output=tmp_path_factory.mktemp("shell") / "qtp_shell")


def test_cuda_shell_program_has_the_numpy_bytes(shell_program, tmp_path):
    """The nvcc build of shell_trace.cu: its host mode (the same header on this CPU) always, and
    the kernel itself where a GPU is present; bytes against the numpy reference, through the
    program's input and output files."""
    import subprocess

    from infer_cuda import kernel

    h = _bumps()
    o, d = _rays(2000, seed=8)
    ref = shell.trace(h, H_MAX, o, d)
    src, dst = tmp_path / "in.bin", tmp_path / "out.bin"
    shell.write_cuda_input(src, h, H_MAX, o, d)
    run = subprocess.run([str(shell_program), str(src), str(dst), "--host"], capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert all(_same_bytes(ref, shell.read_cuda_output(dst, len(o))).values())
    oc, dc = _cylinder_rays(1000, seed=9)
    ref_c = shell.trace_cylinder(h, H_MAX, oc, dc, CYL)
    got_c, _ = shell.run_cuda(shell_program, h, H_MAX, oc, dc, host=True,
                              tiles_around=CYL.tiles_around)
    assert all(_same_bytes(ref_c, got_c).values())
    if kernel.gpu_available():
        got, timing = shell.run_cuda(shell_program, h, H_MAX, o, d, repeats=3)
        assert all(_same_bytes(ref, got).values()) and timing["rays"] == len(o)
        got_c, _ = shell.run_cuda(shell_program, h, H_MAX, oc, dc, tiles_around=CYL.tiles_around)
        assert all(_same_bytes(ref_c, got_c).values())
    # A truncated input is refused with its name.
    src.write_bytes(src.read_bytes()[:100])
    bad = subprocess.run([str(shell_program), str(src), str(dst), "--host"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 1 and str(src) in bad.stderr and "truncated" in bad.stderr


def test_degenerate_rays_end_on_every_path():
    """Non-finite, zero and huge inputs: no path loops forever, and all give the same bytes."""
    h = _height()
    o = np.array([[np.nan, 0.1, 1.0], [0.5, np.inf, 0.3], [0.5, -2.0, 0.1], [0.5, -1e18, 0.0],
                  [0.4, 0.0, 0.0], [0.5, 0.5, 0.5]])
    d = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [np.inf, 1.0, 0.0], [0.0, 1.0, 0.0],
                  [0.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    for fn in (lambda **k: shell.trace(h, H_MAX, o, d, **k),
               lambda **k: shell.trace_cylinder(h, H_MAX, o, d, CYL, **k)):
        ref, got = fn(), fn(backend="compiled")
        assert all(_same_bytes(ref, got).values()), _same_bytes(ref, got)
