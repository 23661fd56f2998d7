"""The shell tracer on a surface of several exemplar periods, its height tiled or synthesized with
U (infer_cuda/shell.py Surface, docs/synthesis.md "The height field"):

- the coarse level's bounds hold at 300,000 points of each surface, seams included;
- the two-level tracer against a brute-force march of the synthesized height written here on its
  own (1/16-texel steps, bisection), the height taken from the contract's reference
  (pipeline.reference.synth_fetch on one channel);
- numpy, compiled and the CUDA program (host mode; the kernel where a GPU is) give the same bytes;
- relief and shading agree: on a planted pattern whose U equals its height, the synthesized U at
  every traced hit is, byte for byte, the synthesized height that the tracer found there."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from infer_cuda import neural_render as nr
from infer_cuda import shell
from pipeline import reference as ref
from pipeline import synthesis as syn

R, H_MAX, PERIODS = 48, 0.03, 3


def _field(seed=0, channels=8):
    """A smooth periodic height [R, R] in [0, H_MAX·0.9] and a U plane [C, R, R] (skewed)."""
    rng = np.random.default_rng(seed)
    h = ndimage.gaussian_filter(rng.standard_normal((R, R)), 2.5, mode="wrap")
    h = (h - h.min()) / np.ptp(h)
    u = ndimage.gaussian_filter(rng.standard_normal((channels, R, R)), (0, 2, 2), mode="wrap")
    return (h ** 1.5 * H_MAX * 0.9).astype(np.float32), np.exp(u).astype(np.float32)


def _surfaces(h, u, tile_scale=2.0, curve=syn.STEEP):
    s = syn.prepare(u, tile_scale, curve, seed=3)
    return {"tiled": shell.Surface(PERIODS), "synthesized": shell.Surface(PERIODS, syn.synthesize_height(h, s))}


@pytest.mark.parametrize("cell,tile_scale,curve", [(16, 2.0, syn.STEEP), (8, 3.7, syn.IDENTITY),
                                                   (32, 0.75, syn.STEEP)])
def test_coarse_bound_holds_everywhere(cell, tile_scale, curve):
    h, u = _field(1)
    rng = np.random.default_rng(2)
    n = PERIODS * R
    for name, surf in _surfaces(h, u, tile_scale, curve).items():
        bound = shell.surface_bound(h, surf, cell)
        g = bound.shape[0]
        assert g == -(-n // cell)
        pts = rng.uniform(0, 1, (300_000, 2))
        # Points on and next to the lattices' seams and the cells' edges, where rounding decides.
        seams = np.concatenate([np.arange(0, PERIODS * tile_scale + 1) / tile_scale,
                                (np.arange(0, PERIODS * tile_scale + 1) + 0.5) / tile_scale]) / PERIODS
        edges = np.arange(g + 1) * cell / n
        lines = np.concatenate([seams, edges])
        k = rng.integers(0, len(lines), 50_000)
        jitter = rng.choice([-1e-7, 0.0, 1e-7], 50_000)
        pts[:50_000, 0] = np.clip(lines[k] + jitter, 0, 1)
        pts[50_000:100_000, 1] = np.clip(lines[k] + jitter, 0, 1)
        z = shell.surface_height(h, surf, pts[:, 0], pts[:, 1])
        cx = np.minimum((pts[:, 0] * n // cell).astype(int), g - 1)
        cy = np.minimum((pts[:, 1] * n // cell).astype(int), g - 1)
        assert np.all(z <= bound[cy, cx]), (name, np.max(z - bound[cy, cx]))
        # A synthesized height never leaves the exemplar's range (its LUT's).
        assert z.max() <= h.max() and z.min() >= h.min()


def _brute(height_at, o, d, texel):
    """Per ray the first crossing of z = height_at(u, v) inside [0, 1]² × [.., H_MAX]: samples
    every 1/16 texel, then 40 bisections; a first sample already below is a side hit."""
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    step = texel / 16
    t = np.arange(0.0, 2.5, step)
    out = np.full((len(o), 3), np.nan)
    for lo in range(0, len(o), 200):
        oo, dd = o[lo:lo + 200], d[lo:lo + 200]
        p = oo[:, None, :] + t[None, :, None] * dd[:, None, :]
        inside = np.all((p[..., :2] >= 0) & (p[..., :2] <= 1), axis=2) & (p[..., 2] <= H_MAX)
        q = np.clip(p[..., :2], 0, 1).reshape(-1, 2)
        f = p[..., 2] - height_at(q[:, 0], q[:, 1]).reshape(p.shape[:2])
        below = inside & (f <= 0)
        any_ = below.any(axis=1)
        k = np.argmax(below, axis=1)
        rows = np.flatnonzero(any_)
        side = (k[rows] == 0) | ~inside[rows, np.maximum(k[rows] - 1, 0)]
        out[lo + rows[side]] = p[rows[side], k[rows[side]]]
        r = rows[~side]
        a, b = t[k[r] - 1], t[k[r]]
        for _ in range(40):
            m = 0.5 * (a + b)
            x = oo[r] + m[:, None] * dd[r]
            under = x[:, 2] - height_at(x[:, 0], x[:, 1]) <= 0
            b, a = np.where(under, m, b), np.where(under, a, m)
        out[lo + r] = oo[r] + b[:, None] * dd[r]
    return out


def _rays(n, seed=1):
    """View rays from above the shell (grazing to steep) and from outside its sides."""
    rng = np.random.default_rng(seed)
    theta = np.arccos(rng.uniform(np.cos(np.radians(86)), 1.0, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    d = -np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    target = np.concatenate([rng.uniform(0, 1, (n, 2)), rng.uniform(0, H_MAX, (n, 1))], 1)
    o = target - d * rng.uniform(0.05, 0.6, (n, 1))
    outside = ~(np.all((o[:, :2] >= 0) & (o[:, :2] <= 1), axis=1) & (o[:, 2] <= H_MAX))
    return o[outside], d[outside]


def test_synthesized_tracer_matches_brute_force_march():
    h, u = _field(4)
    surf = _surfaces(h, u)["synthesized"]
    o, d = _rays(1500, seed=5)
    texel = 1.0 / (PERIODS * R)
    res = shell.trace(h, H_MAX, o, d, cell=16, surface=surf)
    brute = _brute(lambda a, b: surf.synthesis(surf.material_uv(a, b)).astype(np.float64), o, d, texel)
    ref_hit = ~np.isnan(brute[:, 0])
    assert 0.3 < ref_hit.mean() < 0.98
    assert np.mean(res.hit == ref_hit) >= 0.998, np.flatnonzero(res.hit != ref_hit)[:10]
    both = res.hit & ref_hit
    err = np.abs(res.uvz[both, :2] - brute[both, :2]).max(axis=1)
    assert np.mean(err <= texel) >= 0.995, np.sort(err)[-5:]
    # The coarse level changes nothing but the step counts (against one level, no bounds).
    one = shell.trace(h, H_MAX, o, d, coarse=False, surface=surf)
    assert np.mean(one.hit == res.hit) >= 0.998


def _same_bytes(a, b):
    return {k: np.asarray(getattr(a, k)).tobytes() == np.asarray(getattr(b, k)).tobytes()
            for k in ("hit", "t", "uvz", "coarse_steps", "fine_steps")}


@pytest.mark.parametrize("coarse,cell", [(True, 16), (False, 32)])
def test_every_path_gives_the_numpy_bytes(coarse, cell, tmp_path):
    from infer_cuda import build, kernel

    h, u = _field(6)
    o, d = _rays(2000, seed=7)
    o = np.concatenate([o, [[0.3, 0.4, 1.0], [-0.5, 0.25, 0.01], [0.5, 0.5, 0.01]]])
    d = np.concatenate([d, [[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    program = None
    if build.nvcc_path() is not None:
        program = (build.build_shell_cuda() if kernel.gpu_available() else
                   build.build_shell_cuda(archs=("90",), output=tmp_path / "qtp_shell"))
    for name, surf in _surfaces(h, u).items():
        want = shell.trace(h, H_MAX, o, d, coarse=coarse, cell=cell, surface=surf)
        assert 0.3 < want.hit.mean() < 0.99
        got = shell.trace(h, H_MAX, o, d, coarse=coarse, cell=cell, surface=surf,
                          backend="compiled", threads=2)
        assert all(_same_bytes(want, got).values()), (name, _same_bytes(want, got))
        if program is not None:
            got, _ = shell.run_cuda(program, h, H_MAX, o, d, coarse, cell, host=True, surface=surf)
            assert all(_same_bytes(want, got).values()), (name, "cuda --host")
            if kernel.gpu_available():
                got, _ = shell.run_cuda(program, h, H_MAX, o, d, coarse, cell, surface=surf)
                assert all(_same_bytes(want, got).values()), (name, "cuda")


def test_synthesized_relief_and_shading_agree_on_a_planted_pattern():
    """U's channel 0 is the height field itself (a planted pattern of plateaus), so its
    Gaussianized plane and LUT are the height's: the synthesized U that the renderer evaluates at
    a traced hit must be the synthesized height there, byte for byte, hit by hit, and the hit must
    lie on that height (up to the secant step). A tiled U at the same points would not be."""
    rng = np.random.default_rng(8)
    levels = rng.permutation(64).reshape(8, 8).astype(np.float64) / 63.0
    plateaus = np.kron(levels, np.ones((R // 8, R // 8)))              # 8×8 plateaus of 6 texels, soft cliffs
    h = (ndimage.gaussian_filter(plateaus, 1.2, mode="wrap") * H_MAX * 0.9).astype(np.float32)
    u = np.concatenate([h[None], _field(9, 7)[1]]).astype(np.float32)
    s = syn.prepare(u, 2.0, syn.IDENTITY, seed=1)
    surf = shell.Surface(PERIODS, syn.synthesize_height(h, s))
    assert np.array_equal(surf.synthesis.plane_g, s.plane_g[0])
    cam = nr.Camera("perspective", (0.5, -0.6, 0.45), (0.5, 0.5, 0.0), fov=45.0, pixels=(96, 72))
    seen = {}

    def evaluate(uv, wo, wi):
        seen["uv"] = uv.copy()
        f = ref.synth_fetch(s.plane_g, s.lut, s.offsets, s.tile_scale, uv)
        return np.repeat(f[:, :1], 3, 1)

    img = nr.render(evaluate, h, cam, (0.0, 0.0, 1.0), trace=True, shadows=False, surface=surf)
    hit = img.mask.reshape(-1)
    assert hit.mean() > 0.3
    pts = img.uv.reshape(-1, 2)[hit]
    muv = surf.material_uv(np.clip(pts[:, 0], 0, 1), np.clip(pts[:, 1], 0, 1))
    lit = seen["uv"]
    assert np.array_equal(lit, muv[: len(lit)]) and len(lit) == hit.sum()   # the light is overhead
    relief = surf.synthesis(muv)
    assert img.rgb.reshape(-1, 3)[hit, 0].tobytes() == relief.tobytes()
    tiled = ref.fetch_bilinear(u[:1], muv, True)[:, 0]
    assert np.mean(tiled != relief) > 0.5                   # synthesis did move the pattern
    hits = shell.trace(h, H_MAX, *cam.rays(), surface=surf)
    top = hits.hit & np.all((hits.uvz[:, :2] > 1e-9) & (hits.uvz[:, :2] < 1 - 1e-9), axis=1)
    z = surf.synthesis(surf.material_uv(hits.uvz[top, 0], hits.uvz[top, 1]))
    err = np.abs(hits.uvz[top, 2] - z) / H_MAX
    # One secant step between samples a texel apart: on the plateaus' cliffs (a rise of up to
    # 0.9·H_MAX over a few texels) the hit can sit below the height there. Measured: 99% of
    # hits within 2.4% of H_MAX, all within 15%.
    assert np.quantile(err, 0.99) < 0.03 and err.max() < 0.3, (np.quantile(err, 0.99), err.max())


def test_synthesized_height_bytes_on_any_uv():
    """The compiled synthesized height (shell_trace.h, what the tracers evaluate) against the
    contract's reference on 10⁶ random uv: within and far outside [0, 1), huge, negative zero
    and non-finite (those give 0)."""
    h, u = _field(10)
    hs = _surfaces(h, u, tile_scale=3.0)["synthesized"].synthesis
    rng = np.random.default_rng(11)
    n = 1_000_000
    uv = np.concatenate([rng.uniform(-2, 3, (n // 2, 2)),
                         rng.uniform(-1e7, 1e7, (n // 4, 2)),
                         rng.standard_normal((n // 4, 2)) * 1e30]).astype(np.float32)
    special = np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, 1.0, 2.0**24, -2.0**24, 3e38], np.float32)
    uv[:81] = np.stack(np.meshgrid(special, special), -1).reshape(-1, 2)
    with np.errstate(over="ignore"):         # 3e38 × the tile scale: inf, then clamped
        want = hs(uv)
    got = shell.synth_height_compiled(hs, uv)
    assert got.tobytes() == want.tobytes(), np.flatnonzero(got.view(np.uint32) != want.view(np.uint32))[:10]
    assert np.all(want[~np.all(np.isfinite(uv), axis=1)] == 0)
