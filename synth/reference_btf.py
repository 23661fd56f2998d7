"""The synthetic material's own BTF as a Mitsuba BSDF: the reference of `make scene`.

At a shading point with uv, view and light (the macro surface's local frame), it computes what
synth renders for a texel (docs/conventions.md, "Texels and the BTF value"), at that point
instead of averaged over a texel: the principled (or diffuse, conductor) BSDF of the material's
maps on its height field, traced in one periodic tile with Mitsuba (synth.render's mesh):

- parallax `corrected`: the surface point above uv (a vertical ray), shaded for the view;
- parallax `none`: the point the view's ray through (u, v, 0) hits;
- a shadow ray towards the light where the height field can block it (the same test as synth);
- without relief: the maps' BSDF at uv on the plane z = 0.

So a camera pixel's mean over its samples is the dataset's texel average at that footprint,
and the neural BTF, trained on those averages, is compared with what it was trained to be. It
samples cosine-weighted directions like the neural_btf plugin: with the same sampler seed both
renders trace the same paths, and their difference is the BTF's, not the Monte Carlo noise's.
Vectorized variants only (llvm_ad_rgb): it launches rays into its own tile scene per wavefront.
"""
from __future__ import annotations

import math

import numpy as np

from synth.render import MitsubaRenderer, needs_shadow_rays


def create(renderer: MitsubaRenderer, tile_scale=(1.0, 1.0), filtered: int = 0,
           light_cutoff_deg: float = 90.0):
    """A mi.BSDF instance (for a scene dict) of the material that `renderer` holds: a
    synth.render.MitsubaRenderer of its maps with the dataset's parallax convention (s = 1; its
    height-field scene is traced per call, and one renderer serves any number of BSDFs).
    tile_scale (u, v): periods per unit of the shape's uv. filtered = s > 0: the dataset's BTF
    as the network sees it: the texel values (means of s×s point values, as synth renders them)
    interpolated bilinearly between texel centres, as the planes are fetched; 0: the point
    values. light_cutoff_deg < 90: 0 for lights farther from the normal (a diagnostic, as the
    neural_btf parameter of that name)."""
    import drjit as dr
    import mitsuba as mi

    from neural_btf.mitsuba import _set_evaluated_mode, cosine_bsdf_base

    if mi.variant().startswith("scalar"):
        raise RuntimeError("the reference BTF needs a vectorized Mitsuba variant (llvm_ad_rgb)")
    _set_evaluated_mode(dr)
    base = cosine_bsdf_base(mi, dr)
    scale = np.float32(tile_scale)

    class ReferenceBTF(base):
        def _values(self, uv, view, light):
            uv = np.mod(uv * scale, np.float32(1.0))
            if filtered:
                return evaluate_filtered(renderer, filtered, uv, view, light)
            return evaluate(renderer, uv, view, light)

        def to_string(self):
            return f"ReferenceBTF[{renderer.path}, corrected={renderer.corrected}]"

    bsdf = ReferenceBTF(mi.Properties())
    if light_cutoff_deg < 90.0:
        bsdf.light_cos_min = math.cos(math.radians(light_cutoff_deg))
    return bsdf


def evaluate(renderer: MitsubaRenderer, uv: np.ndarray, view: np.ndarray,
             light: np.ndarray) -> np.ndarray:
    """The BTF value (times cos θi) at tile coordinates uv [N,2] in [0,1) for views and lights
    [N,3] (local frame, upper hemisphere): float32 [N,3]."""
    mi, dr = renderer.mi, renderer.dr
    n = len(uv)
    view = view / np.linalg.norm(view, axis=1, keepdims=True)
    light = light / np.linalg.norm(light, axis=1, keepdims=True)
    wv, wl = renderer._vec3(view), renderer._vec3(light)
    if not renderer.trace:
        si = dr.zeros(mi.SurfaceInteraction3f, n)
        si.uv = mi.Point2f(mi.Float(uv[:, 0]), mi.Float(uv[:, 1]))
        si.n = mi.Normal3f(0.0, 0.0, 1.0)
        si.sh_frame = mi.Frame3f(si.n)
        si.wi = wv
        value = renderer.bsdf.eval(renderer.ctx, si, wl)
        value = dr.select((wl.z > 0) & (wv.z > 0), value, 0.0)
        return _numpy(dr, value, n)
    down = view if renderer.trace and not renderer.corrected else np.tile([0.0, 0.0, 1.0], (n, 1))
    t = renderer.z_top / np.maximum(down[:, 2], 1e-6)
    org = np.stack([uv[:, 0] + down[:, 0] * t, uv[:, 1] + down[:, 1] * t,
                    np.full(n, renderer.z_top)], -1)
    hit = renderer.scene.ray_intersect(mi.Ray3f(mi.Point3f(renderer._vec3(org)),
                                                -renderer._vec3(down)))
    if renderer.corrected:
        hit.wi = hit.to_local(wv)
    lit = hit.is_valid() & (dr.dot(hit.n, wl) > 0)
    shadow = mi.Bool(needs_shadow_rays(renderer.hull, light))
    blocked = renderer.scene.ray_test(hit.spawn_ray(wl), lit & shadow) & shadow
    ok = lit & ~blocked
    value = renderer.bsdf.eval(renderer.ctx, hit, hit.to_local(wl), ok)
    return _numpy(dr, dr.select(ok, value, 0.0), n)


def evaluate_filtered(renderer: MitsubaRenderer, s: int, uv: np.ndarray, view: np.ndarray,
                      light: np.ndarray, lanes: int = 1 << 20) -> np.ndarray:
    """The texel values around uv (each the mean of s×s point values at synth's sample points
    of that texel) interpolated bilinearly, with wrapping: float32 [N,3]."""
    r = renderer.r
    n = len(uv)
    x = uv.astype(np.float64) * r - 0.5
    x0 = np.floor(x)
    f = (x - x0).astype(np.float32)
    k = (np.arange(s) + 0.5) / s
    sub = np.stack(np.meshgrid(k, k, indexing="xy"), -1).reshape(-1, 2)   # [s², 2] in a texel
    corners = ((0, 0), (1, 0), (0, 1), (1, 1))
    out = np.zeros((n, 3), np.float32)
    per = 4 * len(sub)
    step = max(1, lanes // per)
    for b0 in range(0, n, step):
        b = slice(b0, min(n, b0 + step))
        m = b.stop - b.start
        texel = np.stack([np.mod(x0[b] + cx, r) for cx in (0, 1)], 0)       # [2, m, 2]
        pts = np.empty((m, 4, len(sub), 2))
        for c, (i, j) in enumerate(corners):
            origin = np.stack([texel[i][:, 0], texel[j][:, 1]], -1)          # [m, 2]
            pts[:, c] = (origin[:, None, :] + sub[None]) / r
        rep = lambda a: np.repeat(a[b], per, axis=0)                          # noqa: E731
        v = evaluate(renderer, pts.reshape(-1, 2).astype(np.float32), rep(view), rep(light))
        texel_value = v.reshape(m, 4, len(sub), 3).mean(2)
        fx, fy = f[b, 0:1], f[b, 1:2]
        out[b] = ((1 - fx) * (1 - fy) * texel_value[:, 0] + fx * (1 - fy) * texel_value[:, 1]
                  + (1 - fx) * fy * texel_value[:, 2] + fx * fy * texel_value[:, 3])
    return out


def _numpy(dr, value, n: int) -> np.ndarray:
    dr.eval(value)
    return np.stack([np.asarray(value[k], np.float32).reshape(-1) for k in range(3)], -1) \
        .reshape(n, 3)
