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
    for h in (_height(), _bumps()):
        ref = shell.trace(h, H_MAX, o, d, coarse=coarse, cell=cell)
        got = shell.trace(h, H_MAX, o, d, coarse=coarse, cell=cell, backend="compiled",
                          threads=threads)
        assert all(_same_bytes(ref, got).values()), _same_bytes(ref, got)
        assert 0.2 < ref.hit.mean() < 0.99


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
    if kernel.gpu_available():
        got, timing = shell.run_cuda(shell_program, h, H_MAX, o, d, repeats=3)
        assert all(_same_bytes(ref, got).values()) and timing["rays"] == len(o)
    # A truncated input is refused with its name.
    src.write_bytes(src.read_bytes()[:100])
    bad = subprocess.run([str(shell_program), str(src), str(dst), "--host"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 1 and str(src) in bad.stderr and "truncated" in bad.stderr
