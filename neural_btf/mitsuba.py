"""A Mitsuba 3 BSDF that shades with an exported neural BTF (docs/mitsuba.md).

    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")          # or "scalar_rgb"
    import neural_btf.mitsuba
    neural_btf.mitsuba.register()          # the plugin "neural_btf"
    bsdf = {"type": "neural_btf", "export": "build/default/leather/export",
            "tile_scale": 4.0, "synthesis": True}

Conventions (docs/conventions.md, "Frame and directions"): Mitsuba's `si.wi` points back along the
path (towards the camera on the first bounce) and is the project's view wo; the `wo` argument of
`eval` points towards the light and is the project's wi. The BTF value already includes cos θ of
the light direction, which is what Mitsuba's `eval` returns (BSDF · cos θ of its `wo`), so it is
passed through unchanged. The material's x axis is the shading frame's s (along ∂p/∂u); its y axis
is along ∂p/∂v: where the shape's uv is left-handed against the shading frame (t = n × s points
against ∂p/∂v), both directions are mirrored in y so that the material is not shown mirrored.
uv are multiplied by `tile_scale`: the material's period is 1/tile_scale in the shape's uv.

The vectorized variants hand each method a whole wavefront; the plugin evaluates it with one
call of the compiled emulator. drjit must then run in evaluated mode (symbolic loops and calls
off: `register()` sets the flags), because a symbolic variable has no values to hand over.
`sample` draws cosine-weighted directions (a lobe fitted to the model is not built:
docs/mitsuba.md, "Sampling").
"""
from __future__ import annotations

import math
import time

import numpy as np

from neural_btf.material import MaterialError, load

PLUGIN = "neural_btf"


class Timer:
    """Seconds spent inside the plugin's methods (numpy conversion, the emulator, the return
    arrays), summed over calls; `make scene` reports its share of the frame."""

    def __init__(self):
        self.seconds = 0.0
        self.calls = 0
        self.lanes = 0

    def reset(self):
        self.seconds, self.calls, self.lanes = 0.0, 0, 0


TIMER = Timer()


def _set_evaluated_mode(dr) -> None:
    for flag in ("SymbolicLoops", "SymbolicCalls", "SymbolicConditionals"):
        if hasattr(dr.JitFlag, flag):
            dr.set_flag(getattr(dr.JitFlag, flag), False)


def _numpy(dr, x, n: int) -> np.ndarray:
    a = np.asarray(x, np.float32).reshape(-1)
    return np.broadcast_to(a, (n,)) if a.size == 1 and n > 1 else a


def cosine_bsdf_base(mi, dr):
    """The base class of both plugins: cosine-weighted sampling and its pdf, front side only, and
    the evaluation of a subclass's `_values(uv, wo_view, wi_light) -> float32 [N, 3]` on the
    wavefront (numpy) or one sample (scalar variants)."""
    scalar = mi.variant().startswith("scalar")

    class CosineSampledBTF(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            flags = (mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.DiffuseReflection
                     | mi.BSDFFlags.FrontSide | mi.BSDFFlags.SpatiallyVarying)
            self.m_components = [flags]
            self.m_flags = flags
            # A diagnostic (make scene): lights more than this many degrees from the normal
            # give 0, to measure the error with the directions beyond the training grid cut.
            self.light_cos_min = -2.0

        # -- the BTF on the wavefront ---------------------------------------------------
        def _eval_btf(self, si, wo, active):
            t0 = time.perf_counter()
            ok = active & (mi.Frame3f.cos_theta(si.wi) > 0) & (mi.Frame3f.cos_theta(wo) > 0) \
                & (mi.Frame3f.cos_theta(wo) >= self.light_cos_min)
            if scalar:
                if not ok:
                    return mi.Color3f(0.0)
                uv = np.float32([[si.uv[0], si.uv[1]]])
                view = np.float32([[si.wi[0], si.wi[1], si.wi[2]]])
                light = np.float32([[wo[0], wo[1], wo[2]]])
                if dr.dot(si.dp_dv, si.sh_frame.t) < 0:
                    view[:, 1] *= -1
                    light[:, 1] *= -1
                v = self._values(uv, view, light)[0]
                out = mi.Color3f(float(v[0]), float(v[1]), float(v[2]))
                TIMER.lanes += 1
            else:
                dr.eval(si.uv, si.wi, wo, ok, si.dp_dv, si.sh_frame)
                n = dr.width(ok)
                uv = np.stack([_numpy(dr, si.uv.x, n), _numpy(dr, si.uv.y, n)], -1)
                view = np.stack([_numpy(dr, c, n) for c in (si.wi.x, si.wi.y, si.wi.z)], -1)
                light = np.stack([_numpy(dr, c, n) for c in (wo.x, wo.y, wo.z)], -1)
                flip = _numpy(dr, dr.dot(si.dp_dv, si.sh_frame.t), n) < 0
                if flip.any():
                    view[flip, 1] *= -1
                    light[flip, 1] *= -1
                live = np.asarray(ok, bool).reshape(-1)
                if live.size == 1 and n > 1:
                    live = np.broadcast_to(live, (n,))
                v = np.zeros((n, 3), np.float32)
                if live.any():
                    v[live] = self._values(uv[live], view[live], light[live])
                out = dr.select(ok, mi.Color3f(mi.Float(v[:, 0]), mi.Float(v[:, 1]),
                                               mi.Float(v[:, 2])), 0.0)
                dr.eval(out)
                TIMER.lanes += int(live.sum())
            TIMER.seconds += time.perf_counter() - t0
            TIMER.calls += 1
            return out

        # -- mi.BSDF --------------------------------------------------------------------
        def sample(self, ctx, si, sample1, sample2, active=True):
            cos_i = mi.Frame3f.cos_theta(si.wi)
            bs = dr.zeros(mi.BSDFSample3f)
            active = active & (cos_i > 0)
            wo = mi.warp.square_to_cosine_hemisphere(sample2)
            bs.wo = wo
            bs.pdf = mi.warp.square_to_cosine_hemisphere_pdf(wo)
            bs.eta = 1.0
            bs.sampled_type = mi.UInt32(+mi.BSDFFlags.GlossyReflection)
            bs.sampled_component = 0
            active = active & (bs.pdf > 0)
            value = self._eval_btf(si, wo, active)
            weight = dr.select(active & (bs.pdf > 0), value / dr.maximum(bs.pdf, 1e-20), 0.0)
            return (bs, weight)

        def eval(self, ctx, si, wo, active=True):
            return self._eval_btf(si, wo, active)

        def pdf(self, ctx, si, wo, active=True):
            ok = active & (mi.Frame3f.cos_theta(si.wi) > 0) & (mi.Frame3f.cos_theta(wo) > 0)
            return dr.select(ok, mi.warp.square_to_cosine_hemisphere_pdf(wo), 0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

        def traverse(self, callback):
            pass

        def parameters_changed(self, keys):
            pass

    return CosineSampledBTF


def patch_scene(bsdf: dict, wo, wi, resolution: int, spp: int, seed: int = 0,
                jitter: bool = True) -> dict:
    """A scene dict in which image pixel (x, y) is texel (x, y) of one period: a unit patch
    (Mitsuba's rectangle, its uv the material's) seen along the view wo through a sheared
    orthographic camera (rays parallel to −wo, film axes along u and v, row 0 at the smallest
    v as in docs/conventions.md) and lit by a directional light from wi of irradiance 1; the
    direct integrator and a box pixel filter. Rendered, it is the material's image for the
    pair (wo, wi): the dataset's image for that pair, up to the model's error. wo and wi are
    unit vectors of the upper hemisphere; bsdf is the patch's BSDF dict. jitter=False: a
    stratified sampler without jitter, spp = k² points at the centres of a k×k split of each
    pixel (spp = 1: the texel centres, where the network was trained), deterministic."""
    import mitsuba as mi

    wo = np.asarray(wo, np.float64).reshape(3)
    wi = np.asarray(wi, np.float64).reshape(3)
    wo, wi = wo / np.linalg.norm(wo), wi / np.linalg.norm(wi)
    if wo[2] <= 0 or wi[2] <= 0:
        raise MaterialError(f"patch_scene: wo {wo.tolist()} and wi {wi.tolist()} must point "
                            f"above the patch (z > 0)")
    # The orthographic camera maps film (x, y) in [0,1]² to camera (1 − 2x, 1 − 2y) (Mitsuba's
    # sample-to-camera flips both axes) and shoots along camera +z; the rectangle's uv is
    # ((p.x + 1)/2, (p.y + 1)/2). Camera x, y -> world −x, −y and camera z -> −wo, from a
    # point 10 units along wo, put film (x, y) on the patch point (u, v) = (x, y).
    if jitter:
        sampler = {"type": "independent", "sample_count": int(spp), "seed": int(seed)}
    else:
        k = int(round(math.sqrt(spp)))
        if k * k != int(spp):
            raise MaterialError(f"patch_scene: without jitter spp must be a square, not {spp}")
        sampler = {"type": "stratified", "sample_count": int(spp), "jitter": False}
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = (-1, 0, 0), (0, -1, 0), -wo, 10.0 * wo
    return {"type": "scene",
            "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
            "sensor": {"type": "orthographic", "to_world": mi.ScalarTransform4f(m.tolist()),
                       "film": {"type": "hdrfilm", "width": int(resolution),
                                "height": int(resolution), "rfilter": {"type": "box"},
                                "pixel_format": "rgb"},
                       "sampler": sampler},
            "patch": {"type": "rectangle", "bsdf": bsdf},
            "light": {"type": "directional", "direction": (-wi).tolist(),
                      "irradiance": {"type": "rgb", "value": 1.0}}}


_REGISTERED: dict = {}


def register() -> str:
    """Register the plugin `neural_btf` with the current Mitsuba variant (set one first) and
    put drjit into evaluated mode; returns the variant. Calling it again is free."""
    import drjit as dr
    import mitsuba as mi

    variant = mi.variant()
    if variant is None:
        raise MaterialError("neural_btf.mitsuba.register: set a Mitsuba variant first "
                            "(mi.set_variant('llvm_ad_rgb') or 'scalar_rgb')")
    if not variant.endswith("_rgb"):
        raise MaterialError(f"neural_btf.mitsuba: variant {variant!r} is not supported; the "
                            f"material is RGB (use llvm_ad_rgb or scalar_rgb)")
    _set_evaluated_mode(dr)
    if _REGISTERED.get(PLUGIN) == variant:
        return variant
    base = cosine_bsdf_base(mi, dr)

    class NeuralBTF(base):
        """Mitsuba parameters: export (string, the folder make export wrote), tile_scale (float,
        periods per unit of the shape's uv; default 1), tile_scale_v (float, along v where it
        differs, e.g. a sphere's; default tile_scale), synthesis (bool, U synthesized instead
        of tiled; default false), threads (int, the emulator's; default: all)."""

        def __init__(self, props):
            base.__init__(self, props)
            if not props.has_property("export"):
                raise MaterialError("neural_btf: the parameter 'export' (the export folder) is "
                                    "missing")
            self.folder = str(props["export"])
            su = float(props.get("tile_scale", 1.0))
            sv = float(props.get("tile_scale_v", su))
            for key, value in (("tile_scale", su), ("tile_scale_v", sv)):
                if not (math.isfinite(value) and value > 0):
                    raise MaterialError(f"neural_btf: {key} must be a positive number, not {value}")
            self.tile_scale = np.float32([su, sv])
            self.synthesis = bool(props.get("synthesis", False))
            threads = int(props.get("threads", 0)) or None
            self.material = load(self.folder, threads=threads)
            if self.synthesis and not self.material.can_synthesize:
                raise MaterialError(f"{self.folder}: synthesis is on but the export holds no "
                                    f"synthesis tables; export it again (make export)")
            self._fn = self.material.eval_synthesized if self.synthesis else self.material.eval
            cutoff = float(props.get("light_cutoff_deg", 90.0))
            if cutoff < 90.0:
                self.light_cos_min = math.cos(math.radians(cutoff))

        def _values(self, uv, view, light):
            return self._fn(uv * self.tile_scale, view, light)

        def to_string(self):
            return (f"NeuralBTF[export={self.folder!r}, tile_scale={self.tile_scale.tolist()}, "
                    f"synthesis={self.synthesis}]")

    mi.register_bsdf(PLUGIN, lambda props: NeuralBTF(props))
    _REGISTERED[PLUGIN] = variant
    return variant
