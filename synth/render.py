"""The `mitsuba` renderer: BTF images of a material as Mitsuba's principled BSDF, by our own rays
over a periodic height-field mesh, or by direct BSDF evaluation when the material is flat.

Value of texel (x, y) for a pair (wo, wi) (docs/conventions.md): the box average over s×s stratified points
u = ((x·s + a + 0.5)/(R·s), (y·s + b + 0.5)/(R·s)) on the reference plane z = 0 of
    f(wo, wi)·cos θi  at the nearest hit of the ray from far along +wo towards (u, v, 0),
    (θi measured from the hit's shading normal), times 0 when the shadow ray from the hit
    towards wi is blocked or wi is below the hit triangle.
With synth.parallax `corrected` the point shaded is instead the surface point above (u, v) (the
hit of the vertical ray), seen from wo whether or not the relief hides it from wo: the value is
stored at the uv of the surface point, which is what a shell tracer evaluates at its hit
(docs/shell.md). Shadowing towards wi is kept.
Mitsuba's `bsdf.eval(ctx, si, wo_local)` returns f·cos θ of its argument; we pass the light
direction as that argument and the view as si.wi, so it is the BTF value with unit irradiance.
"""
from __future__ import annotations

import math

import numpy as np

from pipeline.console import get_logger

from .materials import Maps, texel_centres

CONVENTIONS = ("none", "corrected")   # what a renderer is given for synth.parallax
LANES = 1 << 20        # rays per vectorized call: amortizes launches, bounded memory
MAX_MARGIN = 4.0       # neighbouring tiles (tile units) kept around the centre tile at most
TOP_CLEARANCE = 1e-3   # primary rays start this far (tile units) above the highest point

log = get_logger("synth")


def needed_margin(height: np.ndarray | None, tan_max: float) -> float:
    """Tile units of neighbouring geometry a ray can reach: a primary ray is below the top of the
    height field over max|h|·tan θo, its shadow ray over (h_max − h_min)·tan θi, plus a texel."""
    if height is None:
        return 1.0 / 16
    r = height.shape[0]
    hmax, hmin = float(height.max()), float(height.min())
    extent = (max(abs(hmax), abs(hmin)) + TOP_CLEARANCE + (hmax - hmin)) * tan_max + 2.0 / r
    return extent


def corner_heights(height: np.ndarray) -> np.ndarray:
    """Heights at texel corners (k/R, l/R): the mean of the four texels that meet there
    (periodic). [l, k] = corner below-left of texel [l, k]."""
    h = height.astype(np.float64)
    return 0.25 * (h + np.roll(h, 1, axis=0) + np.roll(h, 1, axis=1)
                   + np.roll(h, (1, 1), axis=(0, 1)))


def height_field_mesh(height: np.ndarray, margin: float):
    """Periodic height-field mesh over [−margin, 1 + margin]²: one vertex per texel corner
    (k/R, l/R, hc[l mod R, k mod R]), so each texel is one mesh cell (two triangles wound with
    normals up, +z) and its nearest-filtered maps cover exactly that cell. Vertices sit on
    corners rather than texel centres because the centre is a sample point for odd s, and a ray
    aimed exactly at a vertex can slip between its triangles (Embree is not watertight there).
    Smooth vertex normals from periodic central differences. The uv of a vertex is its
    unwrapped (x, y): textures repeat, so neighbouring tiles carry the same maps."""
    r = height.shape[0]
    lo = int(math.floor(-margin * r)) - 1
    hi = int(math.ceil((1 + margin) * r)) + 1
    k = np.arange(lo, hi + 1)
    c = k / r
    kk = np.mod(k, r)
    hc = corner_heights(height)
    xs, ys = np.meshgrid(c, c, indexing="xy")
    zs = hc[np.ix_(kk, kk)]
    # Central differences, periodic: dh/dx at a corner from its two neighbours 2/R apart.
    dhdx = (np.roll(hc, -1, axis=1) - np.roll(hc, 1, axis=1)) * (r / 2.0)
    dhdy = (np.roll(hc, -1, axis=0) - np.roll(hc, 1, axis=0)) * (r / 2.0)
    nrm = np.stack([-dhdx, -dhdy, np.ones_like(hc)], -1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    normals = nrm[np.ix_(kk, kk)].reshape(-1, 3)
    positions = np.stack([xs, ys, zs], -1).reshape(-1, 3)
    nv = len(k)
    idx = np.arange(nv * nv, dtype=np.uint32).reshape(nv, nv)   # [row (y), col (x)]
    a, b, cc, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate([np.stack([a, b, cc], -1).reshape(-1, 3),
                            np.stack([a, cc, d], -1).reshape(-1, 3)])
    return (positions.astype(np.float32), normals.astype(np.float32),
            positions[:, :2].astype(np.float32), faces.astype(np.uint32))


def slope_hull(height: np.ndarray) -> np.ndarray:
    """Gradients (dh/dx, dh/dy) of the mesh's triangles (one tile: the mesh is periodic), reduced
    to their convex hull: max over triangles of the slope along a horizontal direction e is the
    max of grad·e over these few points."""
    from scipy.spatial import ConvexHull, QhullError

    r = height.shape[0]
    hc = corner_heights(height)
    h00, h10 = hc, np.roll(hc, -1, axis=1)
    h01, h11 = np.roll(hc, -1, axis=0), np.roll(hc, (-1, -1), axis=(0, 1))
    g = np.concatenate([np.stack([(h10 - h00) * r, (h11 - h10) * r], -1).reshape(-1, 2),
                        np.stack([(h11 - h01) * r, (h01 - h00) * r], -1).reshape(-1, 2)])
    try:
        return g[ConvexHull(g).vertices]
    except (QhullError, ValueError):   # degenerate set (flat, or gradients on one line)
        return np.unique(g, axis=0)


def needs_shadow_rays(hull: np.ndarray, lights: np.ndarray) -> np.ndarray:
    """Per light: False when no point of the height field can be shadowed from it. Along the
    shadow ray's horizontal path the surface rises at most max(grad·e) per unit distance while
    the ray rises tan(elevation) per unit distance; when the ray rises faster it stays above
    the surface from its start on the surface. The margin keeps near-ties traced."""
    lights = np.asarray(lights, np.float64).reshape(-1, 3)
    rho = np.hypot(lights[:, 0], lights[:, 1])
    e = lights[:, :2] / np.where(rho > 0, rho, 1.0)[:, None]
    slope = np.max(e @ hull.T, axis=1)
    rise = np.where(rho > 0, lights[:, 2] / np.where(rho > 0, rho, 1.0), np.inf)
    return ~(rise > slope * (1 + 1e-3) + 1e-6)


def sample_points(r: int, s: int) -> np.ndarray:
    """[R²·s², 2] stratified points (u, v) = ((x·s + a + 0.5)/(R·s), (y·s + b + 0.5)/(R·s)),
    texel-major: index ((y·R + x)·s + b)·s + a, so a texel's s² samples are contiguous."""
    y, x, b, a = np.meshgrid(*(np.arange(k) for k in (r, r, s, s)), indexing="ij")
    u = (x * s + a + 0.5) / (r * s)
    v = (y * s + b + 0.5) / (r * s)
    return np.stack([u.ravel(), v.ravel()], -1)


def box_average(fine: np.ndarray, r: int, s: int) -> np.ndarray:
    """[L, R²·s², 3] sample values (texel-major) -> [L, R, R, 3] texel means, summed in a fixed
    sequential order so that reruns give identical bits."""
    f = fine.reshape(-1, r * r, s * s, 3)
    acc = f[:, :, 0].copy()
    for k in range(1, s * s):
        acc += f[:, :, k]
    if s > 1:
        acc /= np.float32(s * s)
    return acc.reshape(-1, r, r, 3)


class MitsubaRenderer:
    """Renderer `mitsuba`: principled BSDF (or `diffuse` for a Lambertian material) with the
    maps as nearest-filtered repeating bitmap textures.

    | argument | meaning                                                                  |
    |----------|--------------------------------------------------------------------------|
    | maps     | synth.materials.Maps                                                     |
    | s        | samples per texel axis (s×s per texel)                                   |
    | tan_max  | largest tan θ of any direction to render (sizes the neighbouring tiles)  |
    | trace    | None: trace when the material has height; True/False forces a path       |
    | parallax | none: shade where the view ray hits; corrected: the point above (u, v)   |

    Nearest filtering makes a texel's maps constant over its footprint, which is why the flat
    path can evaluate one point per texel and still equal the box average of s×s traced rays.
    """

    @classmethod
    def setup(cls, options: dict) -> dict:
        """Load Mitsuba with mitsuba.variant; the identity is the variant in use."""
        from .mitsuba_env import select_variant

        return {"variant": select_variant(options.get("variant", "auto"))}

    def __init__(self, maps: Maps, s: int, tan_max: float = 3.0, trace: bool | None = None,
                 options: dict | None = None, identity: dict | None = None,
                 parallax: str = "none"):
        import drjit as dr
        import mitsuba as mi

        self.mi, self.dr = mi, dr
        self.variant = mi.variant()
        self.scalar = self.variant.startswith("scalar")
        self.maps, self.r, self.s = maps, maps.resolution, int(s)
        self.trace = (not maps.flat) if trace is None else bool(trace)
        if parallax not in CONVENTIONS:
            raise ValueError(f"parallax must be one of {CONVENTIONS} (auto is resolved by "
                             f"synth.renderers.effective_parallax), not {parallax!r}")
        # Without relief both conventions shade the same points.
        self.corrected = self.trace and parallax == "corrected"
        self._vertical = None
        self.bsdf = mi.load_dict(self._bsdf_dict())
        self.ctx = mi.BSDFContext()
        self.scene = None
        self.triangles = 0
        if self.trace:
            height = maps.height if maps.height is not None \
                else np.zeros((self.r, self.r), np.float32)
            margin = needed_margin(height, tan_max)
            if margin > MAX_MARGIN:
                log.warning(f"grazing directions (tan θ = {tan_max:.1f}) would need {margin:.1f} "
                            f"neighbouring tiles; using {MAX_MARGIN} (rays beyond see nothing)")
                margin = MAX_MARGIN
            self.z_top = float(corner_heights(height).max()) + TOP_CLEARANCE
            self.scene = self._scene(height, margin)
            self.points = sample_points(self.r, self.s)
            self.hull = slope_hull(height)

    # -- scene -----------------------------------------------------------------------------
    def _texture(self, a: np.ndarray):
        a = np.ascontiguousarray(a, dtype=np.float32)
        if a.ndim == 2:
            a = a[..., None]
        return {"type": "bitmap", "data": self.mi.TensorXf(a), "raw": True,
                "filter_type": "nearest", "wrap_mode": "repeat"}

    def _bsdf_dict(self) -> dict:
        m = self.maps
        if m.bsdf == "diffuse":
            return {"type": "diffuse", "reflectance": self._texture(m.base_color)}
        if m.bsdf == "conductor":
            return {"type": "roughconductor", "distribution": "ggx", "sample_visible": True,
                    "alpha": self._texture(np.square(m.roughness)),
                    "eta": {"type": "rgb", "value": list(m.scalars["eta"])},
                    "k": {"type": "rgb", "value": list(m.scalars["k"])}}
        d = {"type": "principled", "base_color": self._texture(m.base_color),
             "roughness": self._texture(m.roughness), "metallic": self._texture(m.metallic),
             "specular": float(m.specular)}
        d.update({k: float(v) for k, v in m.scalars.items()})
        return d

    def _scene(self, height: np.ndarray, margin: float):
        mi = self.mi
        pos, nrm, uv, faces = height_field_mesh(height, margin)
        mesh = mi.Mesh("height_field", pos.shape[0], faces.shape[0], has_vertex_normals=True,
                       has_vertex_texcoords=True)
        params = mi.traverse(mesh)
        params["vertex_positions"] = _flat_buffer(mi, pos.ravel(), float)
        params["vertex_normals"] = _flat_buffer(mi, nrm.ravel(), float)
        params["vertex_texcoords"] = _flat_buffer(mi, uv.ravel(), float)
        params["faces"] = _flat_buffer(mi, faces.ravel(), int)
        params.update()
        self.triangles = int(faces.shape[0])
        return mi.load_dict({"type": "scene", "height_field": mesh})

    # -- public ----------------------------------------------------------------------------
    @property
    def path(self) -> str:
        return "traced" if self.trace else "flat"

    def samples_per_image(self) -> int:
        return self.r * self.r * self.s * self.s

    def versions(self) -> dict:
        import drjit
        import mitsuba

        return {"mitsuba": mitsuba.__version__, "drjit": drjit.__version__}

    def close(self) -> None:
        pass

    def render_view(self, wo: np.ndarray, wi: np.ndarray, on_batch=None) -> np.ndarray:
        """One view wo [3] under lights wi [L,3] -> float32 [L, R, R, 3]. The view's primary hits
        are traced once and reused for every light; only shadow rays and BSDF evaluations change.
        on_batch(n_lights) is called after each batch of lights."""
        wo = np.asarray(wo, np.float64).reshape(3)
        wi = np.asarray(wi, np.float64).reshape(-1, 3)
        if self.scalar:
            return self._render_scalar(np.repeat(wo[None], len(wi), 0), wi, on_batch)
        out = np.empty((len(wi), self.r, self.r, 3), np.float32)
        if self.trace:
            n = self.points.shape[0]
            si = self._vertical_hits() if self.corrected else self._primary(wo[None])
            step = max(1, LANES // n)
            for b0 in range(0, len(wi), step):
                lights = wi[b0:b0 + step]
                fine = self._shade(si, n, lights, per_light=True,
                                   views=wo[None] if self.corrected else None)
                out[b0:b0 + len(lights)] = box_average(fine, self.r, self.s)
                if on_batch:
                    on_batch(len(lights))
        else:
            n = self.r * self.r
            step = max(1, LANES // n)
            for b0 in range(0, len(wi), step):
                lights = wi[b0:b0 + step]
                out[b0:b0 + len(lights)] = self._flat(wo[None], lights, per_light=True)
                if on_batch:
                    on_batch(len(lights))
        return out

    def render_pairs(self, wo: np.ndarray, wi: np.ndarray, on_batch=None) -> np.ndarray:
        """Independent pairs wo[K,3], wi[K,3] (the held-out split) -> float32 [K, R, R, 3]."""
        wo = np.asarray(wo, np.float64).reshape(-1, 3)
        wi = np.asarray(wi, np.float64).reshape(-1, 3)
        if self.scalar:
            return self._render_scalar(wo, wi, on_batch)
        out = np.empty((len(wo), self.r, self.r, 3), np.float32)
        n = self.points.shape[0] if self.trace else self.r * self.r
        step = max(1, LANES // n)
        for b0 in range(0, len(wo), step):
            views, lights = wo[b0:b0 + step], wi[b0:b0 + step]
            if self.trace and self.corrected:
                fine = self._shade(self._vertical_hits(), n, lights, per_light=False, views=views)
                out[b0:b0 + len(views)] = box_average(fine, self.r, self.s)
            elif self.trace:
                si = self._primary(views)
                out[b0:b0 + len(views)] = box_average(self._shade(si, n, lights, per_light=False),
                                                      self.r, self.s)
            else:
                out[b0:b0 + len(views)] = self._flat(views, lights, per_light=False)
            if on_batch:
                on_batch(len(views))
        return out

    # -- vectorized core -------------------------------------------------------------------
    def _vec3(self, a: np.ndarray):
        mi = self.mi
        a = np.asarray(a, np.float32)
        return mi.Vector3f(mi.Float(a[:, 0]), mi.Float(a[:, 1]), mi.Float(a[:, 2]))

    def _primary(self, views: np.ndarray):
        """Nearest hits of the rays along −wo through every sample point, for each view in turn
        (lane = view·N + point)."""
        mi = self.mi
        pts = np.concatenate([self.points] * len(views))
        w = np.repeat(views, self.points.shape[0], axis=0)
        t = self.z_top / np.maximum(w[:, 2], 1e-6)   # a view on the horizon stays finite
        org = np.stack([pts[:, 0] + w[:, 0] * t, pts[:, 1] + w[:, 1] * t,
                        np.full(len(w), self.z_top)], -1)
        # A ray through a mesh vertex or edge can slip between triangles (Embree is not
        # watertight there). Such a ray is moved by a tiny, fixed fraction of a sample spacing
        # and traced again, with every other ray unchanged, so the result stays deterministic.
        nudge = np.array([1.0, 0.618, 0.0]) * (1e-3 / (self.r * self.s))
        for attempt in range(4):
            ray = mi.Ray3f(mi.Point3f(self._vec3(org)), -self._vec3(w))
            si = self.scene.ray_intersect(ray)
            self.dr.eval(si)
            miss = ~np.asarray(si.is_valid(), bool)
            if not miss.any():
                break
            org[miss] += nudge * (attempt + 1)
        if miss.any():
            log.warning(f"{int(miss.sum())} of {len(w)} primary rays missed the height field "
                        f"(value 0)")
        return si

    def _vertical_hits(self):
        """The surface point above every sample point (hits of vertical rays), traced once."""
        if self._vertical is None:
            self._vertical = self._primary(np.array([[0.0, 0.0, 1.0]]))
        return self._vertical

    def _shade(self, si, n: int, lights: np.ndarray, per_light: bool,
               views: np.ndarray | None = None) -> np.ndarray:
        """BSDF·cos at the hits times visibility. per_light: every hit of one view under every
        light (lane = light·N + point); else hit block g under light g (lane = g·N + point).
        views (parallax corrected): si holds one block of N hits, seen from views[0]
        (per_light) or from views[g]; else each hit is seen along its own primary ray."""
        mi, dr = self.mi, self.dr
        count = n * len(lights)
        lane = dr.arange(mi.UInt32, count)
        shared = per_light or views is not None
        hit = dr.gather(mi.SurfaceInteraction3f, si, lane % n if shared else lane)
        if views is not None:
            view_lane = dr.zeros(mi.UInt32, count) if per_light else lane // n
            hit.wi = hit.to_local(dr.gather(mi.Vector3f, self._vec3(views), view_lane))
        wl = dr.gather(mi.Vector3f, self._vec3(lights), lane // n)
        lit = hit.is_valid() & (dr.dot(hit.n, wl) > 0)
        # Only lights low enough to be blocked by the height field get shadow rays.
        shadow = dr.gather(mi.Bool, mi.Bool(needs_shadow_rays(self.hull, lights)), lane // n)
        blocked = self.scene.ray_test(hit.spawn_ray(wl), lit & shadow) & shadow
        value = self.bsdf.eval(self.ctx, hit, hit.to_local(wl), lit & ~blocked)
        value = dr.select(lit & ~blocked, value, 0.0)
        return _to_numpy(dr, value, count)

    def _flat(self, views: np.ndarray, lights: np.ndarray, per_light: bool) -> np.ndarray:
        """Direct BSDF evaluation at texel centres on the plane z = 0 (normal +z): no rays."""
        mi, dr = self.mi, self.dr
        r = self.r
        n = r * r
        c = texel_centres(r)
        u, v = np.meshgrid(c, c, indexing="xy")
        count = n * len(lights)
        lane = dr.arange(mi.UInt32, count)
        texel = lane % n
        si = dr.zeros(mi.SurfaceInteraction3f, count)
        si.uv = dr.gather(mi.Point2f, mi.Point2f(mi.Float(u.ravel().astype(np.float32)),
                                                 mi.Float(v.ravel().astype(np.float32))), texel)
        si.n = mi.Normal3f(0.0, 0.0, 1.0)
        si.sh_frame = mi.Frame3f(si.n)
        wv = self._vec3(views)
        wo = dr.gather(mi.Vector3f, wv, dr.zeros(mi.UInt32, count) if per_light else lane // n)
        wl = dr.gather(mi.Vector3f, self._vec3(lights), lane // n)
        si.wi = si.sh_frame.to_local(wo)
        value = self.bsdf.eval(self.ctx, si, si.sh_frame.to_local(wl))
        value = dr.select((wl.z > 0) & (wo.z > 0), value, 0.0)
        return _to_numpy(dr, value, count).reshape(len(lights), r, r, 3)

    # -- scalar fallback (no LLVM 19): the same computation one sample at a time ----------
    def _render_scalar(self, wo: np.ndarray, wi: np.ndarray, on_batch=None) -> np.ndarray:
        mi = self.mi
        r, s = self.r, self.s
        out = np.empty((len(wo), r, r, 3), np.float32)
        c = texel_centres(r)
        for p in range(len(wo)):
            o = mi.Vector3f(*map(float, np.float32(wo[p])))
            l = mi.Vector3f(*map(float, np.float32(wi[p])))
            if self.trace:
                fine = np.zeros((len(self.points), 3), np.float32)
                w = np.array([0.0, 0.0, 1.0]) if self.corrected else wo[p]
                down = mi.Vector3f(*map(float, np.float32(-w)))
                t = self.z_top / max(w[2], 1e-6)
                for k, (pu, pv) in enumerate(self.points):
                    org = np.float32([pu + w[0] * t, pv + w[1] * t, self.z_top])
                    si = self.scene.ray_intersect(mi.Ray3f(mi.Point3f(*map(float, org)), down))
                    if not si.is_valid() or self.dr.dot(si.n, l) <= 0:
                        continue
                    if self.corrected:
                        si.wi = si.to_local(o)
                    if self.scene.ray_test(si.spawn_ray(l)):
                        continue
                    fine[k] = np.asarray(self.bsdf.eval(self.ctx, si, si.to_local(l)), np.float32)
                out[p] = box_average(fine[None], r, s)[0]
            else:
                frame = mi.Frame3f(mi.Normal3f(0.0, 0.0, 1.0))
                for y in range(r):
                    for x in range(r):
                        si = mi.SurfaceInteraction3f()
                        si.uv = mi.Point2f(float(np.float32(c[x])), float(np.float32(c[y])))
                        si.n = mi.Normal3f(0.0, 0.0, 1.0)
                        si.sh_frame = frame
                        si.wi = frame.to_local(o)
                        ok = wo[p, 2] > 0 and wi[p, 2] > 0
                        out[p, y, x] = np.asarray(self.bsdf.eval(self.ctx, si, frame.to_local(l)),
                                                  np.float32) if ok else 0.0
            if on_batch:
                on_batch(1)
        return out


def _flat_buffer(mi, a: np.ndarray, kind):
    if mi.variant().startswith("scalar"):
        import drjit as dr
        return (dr.scalar.ArrayXf if kind is float else dr.scalar.ArrayXu)(a)
    return (mi.Float if kind is float else mi.UInt32)(a)


def _to_numpy(dr, value, count: int) -> np.ndarray:
    return np.asarray(dr.ravel(value), dtype=np.float32).reshape(count, 3)

