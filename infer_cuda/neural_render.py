"""A small renderer of the neural material on a base surface (docs/shell.md): a plane patch seen
by a camera, lit by one directional light, with or without the two-level shell tracing of the
height field (infer_cuda/shell.py), with or without shadow rays. The shading is numpy around the
emulator; the tracer is numpy or compiled (shell.BACKENDS, the same bytes).

The scene: the base patch is the unit square [0, 1]² of the plane z = 0, the material's tile
mapped onto it (u = x, v = y), or `periods` periods of it, tiled or synthesized (shell.Surface),
and the shell is [0, 1]² × [h_min, h_max] with h_max the height
field's maximum; world space is the patch's tangent space, so the base frame is the identity.
- **Untraced.** The neural BTF is evaluated where the camera ray meets z = 0, inside the patch:
  no parallax, and the silhouette is the flat square.
- **Traced.** The ray is traced through the shell; a hit is shaded at its (u, v), a miss is
  background (the silhouette of the displaced patch, its sides included).
- **Shading.** The pixel is the BTF value f(wo, wi)·cos θi with unit irradiance from wi, so
  radiance, with wo = −(ray direction), both in the base frame; 0 where wo or wi is below the
  base plane. With shadow rays, a traced hit whose ray towards wi hits the height field again
  is 0.

Cameras (pixel (row i from the top, column j from the left), ray through the pixel's centre):
- `perspective`: at `origin`, looking at `target`, `up` towards the image's top, horizontal
  field of view `fov` degrees (Mitsuba's `perspective` sensor with the same look_at and fov).
- `orthographic`: the same frame; the image spans `width` scene units horizontally.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from . import shell

SHADOW_OFFSET = 1e-4       # shadow rays start this far along wi (tile units) from the hit,
SHADOW_LIFT = 0.04         # and this share of h_max above the surface there (the patch)


@dataclass(frozen=True)
class Camera:
    kind: str                       # "perspective" | "orthographic"
    origin: tuple
    target: tuple
    up: tuple = (0.0, 0.0, 1.0)
    fov: float = 30.0               # perspective: horizontal field of view, degrees
    width: float = 1.5              # orthographic: horizontal extent in scene units
    pixels: tuple = (160, 120)      # (W, H)

    def frame(self):
        """(forward, left, up) unit vectors, as Mitsuba's look_at builds them."""
        o, t, u = (np.asarray(v, np.float64) for v in (self.origin, self.target, self.up))
        f = t - o
        f /= np.linalg.norm(f)
        left = np.cross(u, f)
        left /= np.linalg.norm(left)
        return f, left, np.cross(f, left)

    def rays(self):
        """origins, directions float64 [H·W, 3], row-major from the top-left pixel."""
        w, h = self.pixels
        f, left, up = self.frame()
        sx = (np.arange(w) + 0.5) / w            # 0 at the image's left edge
        sy = (np.arange(h) + 0.5) / h            # 0 at the top
        gx, gy = (1.0 - 2.0 * sx)[:, None], (1.0 - 2.0 * sy)[:, None]   # +1: left, top
        aspect = w / h
        o = np.asarray(self.origin, np.float64)
        if self.kind == "perspective":
            tx = math.tan(math.radians(self.fov) / 2)
            # f + left·(gx·tx) + up·(gy·tx/aspect), in that order, per pixel: the column's and
            # the row's terms are computed once each and summed by broadcasting (a fifth of the
            # time of full-frame temporaries, the same bytes), then normalized in place.
            d = ((f + left * (gx * tx))[None, :, :] + (up * (gy * tx / aspect))[:, None, :]).reshape(-1, 3)
            d /= np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])[:, None]
            return np.repeat(o[None], len(d), 0), d
        if self.kind == "orthographic":
            half = self.width / 2
            org = ((o + left * (gx * half))[None, :, :] + (up * (gy * half / aspect))[:, None, :]).reshape(-1, 3)
            return org, np.repeat(f[None], len(org), 0)
        raise ValueError(f"camera kind {self.kind!r}: perspective or orthographic")


@dataclass
class Image:
    rgb: np.ndarray          # float32 [H, W, 3], radiance
    mask: np.ndarray         # bool [H, W], the surface covers the pixel's centre
    uv: np.ndarray           # float64 [H, W, 2], where the BTF was evaluated (nan: none)
    fine_steps: int          # height samples of the primary rays (traced; 0 untraced)
    coarse_steps: int
    shadow_fine_steps: int
    seconds: dict            # wall seconds: {"trace", "shadow", "shade", "total"}


def render(evaluate, height: np.ndarray | None, camera: Camera, wi, trace: bool = True,
           shadows: bool = True, coarse: bool = True, tracer: str = "numpy",
           surface: shell.Surface = shell.PLAIN) -> Image:
    """Render the patch. `evaluate(uv [N,2], wo [N,3], wi [N,3]) -> [N,3]` is the neural BTF (an
    emulator's evaluate; for a synthesized surface, one that synthesizes U); `height` [R, R] in
    tile units (None or trace=False: the flat patch). tracer: the shell tracer's backend
    (shell.BACKENDS), numpy or compiled: the same bytes. `surface` (shell.Surface): the patch
    shows that many exemplar periods, tiled or synthesized; the BTF is evaluated at
    surface.material_uv of the point, the float32 uv at which the tracer fetched its height."""
    t0 = time.perf_counter()
    w, h = camera.pixels
    o, d = camera.rays()
    wi = np.asarray(wi, np.float64).reshape(3)
    wi = wi / np.linalg.norm(wi)
    seconds = {"trace": 0.0, "shadow": 0.0, "shade": 0.0}
    fine = coarse_n = shadow_fine = 0
    traced = trace and height is not None
    if traced:
        h_max = float(np.max(height))
        hits = shell.trace(height, h_max, o, d, coarse=coarse, backend=tracer, surface=surface)
        mask, pts = hits.hit, hits.uvz
        fine, coarse_n = int(hits.fine_steps.sum()), int(hits.coarse_steps.sum())
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[:, 2] / d[:, 2]
        pts = o + d * t[:, None]
        mask = (t > 0) & np.all((pts[:, :2] >= 0) & (pts[:, :2] <= 1), axis=1)
    seconds["trace"] = time.perf_counter() - t0
    wo = -d
    lit = mask & (wo[:, 2] > 0) & (wi[2] > 0)
    if traced and shadows and lit.any():
        t1 = time.perf_counter()
        # The secant hit can lie up to a few percent of h_max below the surface (docs/shell.md):
        # the shadow ray starts above that band, or it would find its own surface (acne).
        # Measured from the surface at the start's (u, v), not from the hit: on a grazing view a
        # secant hit can lie further below the surface than the lift (leather's creases), and
        # such rays were blocked by their own surface: streaks of shadow acne along the rows.
        start = pts[lit] + wi * SHADOW_OFFSET
        q = np.clip(start[:, :2], 0.0, 1.0)
        start[:, 2] = (np.maximum(start[:, 2], shell.surface_height(height, surface, q[:, 0], q[:, 1]))
                       + SHADOW_LIFT * float(np.max(height)))
        sh = shell.trace(height, float(np.max(height)), start, np.repeat(wi[None], len(start), 0),
                         coarse=coarse, backend=tracer, surface=surface)
        blocked = np.zeros(len(o), bool)
        blocked[np.flatnonzero(lit)] = sh.hit
        lit &= ~blocked
        shadow_fine = int(sh.fine_steps.sum())
        seconds["shadow"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    rgb = np.zeros((len(o), 3), np.float32)
    uv = np.where(mask[:, None], pts[:, :2], np.nan)
    sel = np.flatnonzero(lit)   # integer indices: a gather and a scatter, not two boolean passes
    if len(sel):
        q = np.clip(pts[sel, :2], 0.0, 1.0)
        muv = q.astype(np.float32) if surface.mode == 0 else surface.material_uv(q[:, 0], q[:, 1])
        rgb[sel] = evaluate(muv, wo[sel].astype(np.float32),
                            np.repeat(wi.astype(np.float32)[None], len(sel), 0))
    seconds["shade"] = time.perf_counter() - t2
    seconds["total"] = time.perf_counter() - t0
    return Image(rgb=rgb.reshape(h, w, 3), mask=mask.reshape(h, w), uv=uv.reshape(h, w, 2),
                 fine_steps=fine, coarse_steps=coarse_n, shadow_fine_steps=shadow_fine,
                 seconds=seconds)


def render_cylinder(evaluate, height: np.ndarray | None, camera: Camera, wi, trace: bool = True,
                    cyl: shell.Cylinder = shell.Cylinder(), coarse: bool = True,
                    tracer: str = "numpy", shadows: bool = False) -> Image:
    """The material on a cylinder (shell.Cylinder: radius k/2π about the x axis, 0 <= x <= 1,
    k tiles around): untraced, the BTF evaluated where the ray meets the base cylinder (a smooth
    silhouette); traced, at the relief's hit (shell.trace_cylinder). Directions go to the BTF in
    the base surface's frame at the point. Shadow rays (traced only) start as the patch's do,
    lifted along the base normal, and are blocked by the relief or by the cylinder itself."""
    t0 = time.perf_counter()
    w, h = camera.pixels
    o, d = camera.rays()
    wi = np.asarray(wi, np.float64).reshape(3)
    wi = wi / np.linalg.norm(wi)
    seconds = {"trace": 0.0, "shadow": 0.0, "shade": 0.0}
    fine = coarse_n = 0
    if trace and height is not None:
        hits = shell.trace_cylinder(height, float(np.max(height)), o, d, cyl, coarse=coarse,
                                    backend=tracer)
        mask = hits.hit
        pts = o + d * np.where(mask, hits.t, 0.0)[:, None]
        uv = hits.uvz[:, :2]
        fine, coarse_n = int(hits.fine_steps.sum()), int(hits.coarse_steps.sum())
    else:
        r0 = cyl.radius
        a = d[:, 1] ** 2 + d[:, 2] ** 2
        b = o[:, 1] * d[:, 1] + o[:, 2] * d[:, 2]
        c = o[:, 1] ** 2 + o[:, 2] ** 2 - r0 * r0
        disc = b * b - a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        pts = o + d * np.where(np.isfinite(t), t, 0.0)[:, None]
        mask = (a > 0) & (disc > 0) & (t > 0) & (pts[:, 0] >= 0) & (pts[:, 0] <= 1)
        uv = np.where(mask[:, None], cyl.uv(pts), np.nan)
    seconds["trace"] = time.perf_counter() - t0
    shadow_fine = 0
    rgb = np.zeros((len(o), 3), np.float32)
    if mask.any():
        frame = cyl.frame(pts[mask])                     # rows x, y, n of the base frame
        wo_l = np.einsum("nij,nj->ni", frame, -d[mask])
        wi_l = np.einsum("nij,j->ni", frame, wi)
        lit = (wo_l[:, 2] > 0) & (wi_l[:, 2] > 0)
        if shadows and trace and height is not None and lit.any():
            t1 = time.perf_counter()
            h_max = float(np.max(height))
            start = (pts[mask][lit] + wi * SHADOW_OFFSET
                     + frame[lit, 2] * (SHADOW_LIFT * h_max))
            sh = shell.trace_cylinder(height, h_max, start, np.repeat(wi[None], len(start), 0),
                                      cyl, coarse=coarse, backend=tracer)
            lit[np.flatnonzero(lit)[sh.hit]] = False
            shadow_fine = int(sh.fine_steps.sum())
            seconds["shadow"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        sel = np.flatnonzero(mask)[lit]
        if len(sel):
            rgb[sel] = evaluate(np.clip(uv[sel], 0.0, 1.0).astype(np.float32),
                                wo_l[lit].astype(np.float32), wi_l[lit].astype(np.float32))
        seconds["shade"] = time.perf_counter() - t2
    seconds["total"] = time.perf_counter() - t0
    uv_img = np.where(mask[:, None], uv, np.nan)
    return Image(rgb=rgb.reshape(h, w, 3), mask=mask.reshape(h, w), uv=uv_img.reshape(h, w, 2),
                 fine_steps=fine, coarse_steps=coarse_n, shadow_fine_steps=shadow_fine,
                 seconds=seconds)


def silhouette_band(a: np.ndarray, b: np.ndarray, width: int = 3) -> np.ndarray:
    """Pixels within `width` pixels of the boundary of either mask (bool [H, W])."""
    from scipy import ndimage

    out = np.zeros_like(a, bool)
    for m in (a, b):
        edge = m ^ ndimage.binary_erosion(m)
        out |= ndimage.binary_dilation(edge, iterations=width)
    return out


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
