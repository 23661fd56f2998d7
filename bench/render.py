"""`make render`: the neural material on a plane patch at a grazing view, without and with shell
tracing of its height field, beside a Mitsuba reference of the same displaced geometry with the
same material maps; difference images, silhouette agreement, PSNR and FLIP over the image and in
a band around the silhouette, and the cost of tracing (docs/shell.md).

Outputs in <build>/<profile>/<material>/render/:
    flat.{exr,png}      the untraced render (BTF evaluated on the base plane)
    traced.{exr,png}    shell tracing (shadow rays as render.shadows)
    mitsuba.{exr,png}   the reference: Mitsuba's `direct` integrator on the displaced patch
    diff_flat.png, diff_traced.png   |render − reference| in display values, ×4
    cylinder_{flat,traced,mitsuba}.{exr,png}, cylinder_diff_{flat,traced}.png
                        the same on a cylinder (shell.Cylinder), where the silhouettes are
    surface_{tiled,synthesized}_{flat,traced}.{exr,png}, surface_{tiled,synthesized}_mitsuba.*
                        a large surface of render.periods exemplar periods, the material tiled
                        and (render.synthesis) synthesized, U and height alike, untraced and
                        traced, each beside Mitsuba's displaced mesh of the same relief
    panel.png           all of them: a row per scene (make report shows it)
    render.json, render.md
"""
from __future__ import annotations

import io
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from bench import plots
from bench.results import commit, jsonable, machine, versions
from infer_cuda import emulator as emu
from infer_cuda import neural_render as nr
from infer_cuda import shell
from pipeline.console import get_logger
from pipeline.formats import export as ef
from pipeline.io import write_bytes_atomic, write_exr, write_json_atomic, write_text_atomic
from pipeline.metrics import display, flip_hdr, psnr
from pipeline.stage import Stage, StageContext, StageError, stage_files, stage_main

RESULT = "render.json"
PARALLAX_NOTES = {
    "none": "the dataset is rendered over a flat reference plane (synth.parallax none), so its "
            "BTF already holds the relief's parallax; evaluated at the traced hit it counts it "
            "twice (docs/shell.md)",
    "corrected": "the dataset is parallax corrected (synth.parallax corrected): its values sit at "
                 "the uv of the surface point, so the traced render counts parallax once and the "
                 "untraced one has none (docs/shell.md)"}
BAND = 3               # pixels each side of a silhouette edge
log = get_logger("render")


def camera(rc) -> nr.Camera:
    """A perspective camera `render.view_elevation` degrees above the patch plane, looking at its
    centre from azimuth `render.view_azimuth`, framing it with some margin."""
    el, az = math.radians(rc.view_elevation), math.radians(rc.view_azimuth)
    dist = 0.75 / math.tan(math.radians(rc.fov) / 2)
    c = np.array([0.5, 0.5, 0.0])
    o = c + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    return nr.Camera("perspective", tuple(o), tuple(c), (0.0, 0.0, 1.0), rc.fov,
                     pixels=(rc.width, rc.height))


def cylinder_camera(rc) -> nr.Camera:
    """A perspective camera `render.view_elevation` degrees above the horizontal, looking across
    the cylinder's axis at its middle, framing it with some margin."""
    el = math.radians(rc.view_elevation)
    dist = 0.8 / math.tan(math.radians(rc.fov) / 2)
    c = np.array([0.5, 0.0, 0.0])
    o = c + dist * np.array([0.0, -math.cos(el), math.sin(el)])
    return nr.Camera("perspective", tuple(o), tuple(c), (0.0, 0.0, 1.0), rc.fov,
                     pixels=(rc.width, rc.height))


def patch_mesh(height: np.ndarray, corners: np.ndarray | None = None, uv_scale: float = 1.0):
    """The displaced patch as triangles: a vertex per texel corner (k/R, l/R) at the height the
    tracer's bilinear surface has there (the mean of the texels around it, clamped at the
    patch's edges), smooth normals, and the four sides down to z = 0. (positions, normals, uv,
    faces). `corners` [R+1, R+1]: the heights at the corners instead (a surface of several
    periods: shell.surface_height there); uv_scale: texture coordinates are position·uv_scale."""
    if corners is not None:
        hc = np.asarray(corners, np.float64)
        r = hc.shape[0] - 1
    else:
        r = height.shape[0]
        hp = np.pad(np.asarray(height, np.float64), 1, mode="edge")
        hc = 0.25 * (hp[:-1, :-1] + hp[1:, :-1] + hp[:-1, 1:] + hp[1:, 1:])   # [R+1, R+1]
    k = np.arange(r + 1) / r
    xs, ys = np.meshgrid(k, k, indexing="xy")
    gy, gx = np.gradient(hc, 1.0 / r)
    nrm = np.stack([-gx, -gy, np.ones_like(hc)], -1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    pos = [np.stack([xs, ys, hc], -1).reshape(-1, 3)]
    nor = [nrm.reshape(-1, 3)]
    n = r + 1
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    base = n * n
    # Sides: the boundary corners (counter-clockwise seen from above) and their feet on z = 0,
    # normals pointing outwards.
    ring = np.concatenate([idx[0, :-1], idx[:-1, -1], idx[-1, :0:-1], idx[:0:-1, 0]])
    top = pos[0][ring]
    centre = np.array([0.5, 0.5])
    for j in range(len(ring)):
        p0, p1 = top[j], top[(j + 1) % len(ring)]
        out = p1[:2] - p0[:2]
        out = np.array([out[1], -out[0], 0.0])
        if np.dot(out[:2], (p0[:2] + p1[:2]) / 2 - centre) < 0:
            out = -out
        out /= np.linalg.norm(out)
        quad = np.array([p0, p1, [p1[0], p1[1], 0.0], [p0[0], p0[1], 0.0]])
        pos.append(quad)
        nor.append(np.repeat(out[None], 4, 0))
        faces.append(np.array([[0, 2, 1], [0, 3, 2]]) + base)
        base += 4
    pos, nor = np.concatenate(pos), np.concatenate(nor)
    return (pos.astype(np.float32), nor.astype(np.float32), (pos[:, :2] * uv_scale).astype(np.float32),
            np.concatenate(faces).astype(np.uint32))


def cylinder_mesh(height: np.ndarray, cyl: shell.Cylinder):
    """The displaced cylinder as triangles: a vertex per texel corner (u = j/R along the axis,
    v = i/R around it, k tiles around), at radius R0 + the tracer's bilinear height there (the
    mean of the texels around the corner, clamped in u, periodic in v), smooth normals from the
    mesh, texture coordinates (u, v) with v running past 1 (the maps repeat). Open ends.
    (positions, normals, uv, faces)."""
    r, k = height.shape[0], cyl.tiles_around
    h = np.asarray(height, np.float64)
    hv = np.concatenate([h[-1:], h], 0)                         # row −1 (periodic) on top
    hp = np.pad(hv, ((0, 0), (1, 1)), mode="edge")
    hc = 0.25 * (hp[:-1, :-1] + hp[1:, :-1] + hp[:-1, 1:] + hp[1:, 1:])   # [R, R+1]: rows i
    hc = np.tile(hc, (k, 1))                                    # [kR, R+1] around the cylinder
    vi = np.arange(k * r) / r                                   # v of each row of corners
    u = np.arange(r + 1) / r
    phi = -2.0 * math.pi * vi / k
    rad = cyl.radius + hc
    pos = np.stack([np.broadcast_to(u, rad.shape), rad * np.cos(phi)[:, None],
                    rad * np.sin(phi)[:, None]], -1)            # [kR, R+1, 3]
    uv = np.stack(np.broadcast_arrays(u[None, :], vi[:, None]), -1)
    rows, cols = k * r, r + 1
    idx = np.arange(rows * cols).reshape(rows, cols)
    nxt = np.roll(idx, -1, axis=0)                              # the next row around (wraps)
    a, b, c, d = idx[:, :-1], idx[:, 1:], nxt[:, 1:], nxt[:, :-1]
    # Seam: the last row's neighbours are row 0's vertices, whose v is 0 rather than k; the seam
    # gets its own copy of row 0 with v = k so the texture does not run backwards across it.
    seam = np.arange(cols) + rows * cols
    d[-1], c[-1] = seam[:-1], seam[1:]
    pos = np.concatenate([pos.reshape(-1, 3), pos[0]])
    uv = np.concatenate([uv.reshape(-1, 2), np.stack([u, np.full_like(u, float(k))], -1)])
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),       # outward normals
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    # Smooth normals: area-weighted face normals summed at the vertices (seam copies shared).
    tri = pos[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm = np.zeros_like(pos)
    for j in range(3):
        np.add.at(nrm, faces[:, j], fn)
    nrm[:cols] += nrm[rows * cols:]
    nrm[rows * cols:] = nrm[:cols]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return (pos.astype(np.float32), nrm.astype(np.float32), uv.astype(np.float32),
            faces.astype(np.uint32))


def mitsuba_mesh(mi, name: str, pos, nrm, uv, faces, bsdf=None):
    """A mi.Mesh of the triangle arrays (positions, normals, uv [V,·], faces [F,3]) in the
    active variant's buffers, with `bsdf` (a mi.BSDF or a dict for mi.load_dict) where given."""
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = mi.load_dict(bsdf) if isinstance(bsdf, dict) else bsdf
    mesh = mi.Mesh(name, len(pos), len(faces), props=props, has_vertex_normals=True,
                   has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    if mi.variant().startswith("scalar"):
        import drjit as dr
        fbuf, ubuf = dr.scalar.ArrayXf, dr.scalar.ArrayXu
    else:
        fbuf, ubuf = mi.Float, mi.UInt32
    params["vertex_positions"] = fbuf(np.asarray(pos).ravel())
    params["vertex_normals"] = fbuf(np.asarray(nrm).ravel())
    params["vertex_texcoords"] = fbuf(np.asarray(uv).ravel())
    params["faces"] = ubuf(np.asarray(faces).ravel())
    params.update()
    return mesh


def mitsuba_reference(maps, cam: nr.Camera, wi, spp: int, variant: str, mesh=None):
    """(rgb [H, W, 3], alpha [H, W]) of the displaced patch (or `mesh`, as patch_mesh returns
    it) in Mitsuba: its `direct` integrator, a directional emitter of irradiance 1 along −wi,
    the perspective camera of `cam`, a box pixel filter; the material's BSDF exactly as synth's
    renderer builds it."""
    from synth.mitsuba_env import select_variant
    from synth.render import MitsubaRenderer

    select_variant(variant)
    import mitsuba as mi

    bsdf = MitsubaRenderer(maps, 1, tan_max=0.0, trace=False).bsdf
    pos, nrm, uv, faces = mesh if mesh is not None else patch_mesh(
        maps.height if maps.height is not None else np.zeros((maps.resolution,) * 2, np.float32))
    mesh = mitsuba_mesh(mi, "patch", pos, nrm, uv, faces, bsdf)
    wi = np.asarray(wi, np.float64) / np.linalg.norm(wi)
    w, h = cam.pixels
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0,
                       "hide_emitters": True},
        "sensor": {"type": "perspective", "fov": float(cam.fov), "fov_axis": "x",
                   "near_clip": 1e-3, "far_clip": 1e3,
                   "to_world": mi.ScalarTransform4f().look_at(origin=list(cam.origin),
                                                              target=list(cam.target),
                                                              up=list(cam.up)),
                   "film": {"type": "hdrfilm", "width": int(w), "height": int(h),
                            "pixel_format": "rgba", "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": int(spp), "seed": 0}},
        "emitter": {"type": "directional", "direction": [float(x) for x in -wi], "irradiance": 1.0},
        "patch": mesh})
    img = np.asarray(mi.render(scene, spp=int(spp)), np.float32)
    return img[..., :3], img[..., 3]


def _png(rgb_display: np.ndarray) -> bytes:
    from PIL import Image

    img = np.clip(np.rint(rgb_display * 255.0), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")          # row 0 is the image's top
    return buf.getvalue()


def compare(img: np.ndarray, mask: np.ndarray, ref: np.ndarray, ref_mask: np.ndarray,
            band: np.ndarray) -> dict:
    d_img, d_ref = display(img), display(ref)
    out = {"iou": nr.iou(mask, ref_mask), "psnr_db": psnr(d_ref, d_img),
           "flip": flip_hdr(ref, img)}
    if band.any():
        out["band_psnr_db"] = psnr(d_ref[band], d_img[band])
        out["band_mask_agreement"] = float(np.mean(mask[band] == ref_mask[band]))
    return out


class RenderStage(Stage):
    """The neural material on a plane patch: untraced, traced, and Mitsuba's reference."""

    name = "render"
    sections = ("material", "synth", "synthesis", "render")

    def inputs(self, ctx: StageContext) -> list[Path]:
        return stage_files(ctx.dir("export")) or [ctx.dir("export") / ef.MODEL_JSON]

    def run(self, ctx: StageContext) -> None:
        from synth.materials import generate

        cfg, rc = ctx.cfg, ctx.cfg.render
        try:
            model = ef.load(ctx.dir("export"))
        except ef.ExportError as e:
            raise StageError(str(e)) from None
        if cfg.material.generator == "measured":
            raise StageError(f"render: {cfg.material_name} is a measured BTF; its geometry is "
                             f"unknown, so there is no reference to render")
        maps = generate(cfg.material, cfg.synth.resolution, cfg.synth.height_scale)
        height = model.height
        if maps.height is not None and (height is None or not np.array_equal(height, maps.height)):
            raise StageError(f"{ctx.dir('export') / ef.MODEL_JSON}: its height field is not the "
                             f"material's (export again: make export)")
        from synth.renderers import effective_parallax

        parallax = effective_parallax(cfg.synth.renderer, cfg.synth.parallax)
        em = emu.Emulator(model, "compiled")
        evaluate = lambda uv, wo, wi: em.evaluate(uv, wo, wi, cfg.infer.dequant)   # noqa: E731
        cam = camera(rc)
        wi = np.asarray(rc.light, np.float64) / np.linalg.norm(rc.light)
        wc = np.asarray(rc.cylinder_light, np.float64) / np.linalg.norm(rc.cylinder_light)
        ref, alpha = mitsuba_reference(maps, cam, wi, rc.spp, cfg.mitsuba.variant)
        ref_mask = alpha > 0.5
        renders = {"flat": nr.render(evaluate, height, cam, wi, trace=False)}
        if height is not None:
            renders["traced"] = nr.render(evaluate, height, cam, wi, trace=True, shadows=rc.shadows,
                                          tracer=rc.tracer)
        band = nr.silhouette_band(renders.get("traced", renders["flat"]).mask, ref_mask, BAND)
        results = {name: compare(im.rgb, im.mask, ref, ref_mask, band)
                   for name, im in renders.items()}
        images = {**{k: v.rgb for k, v in renders.items()}, "mitsuba": ref}
        for name, rgb in images.items():
            write_exr(ctx.out / f"{name}.exr", rgb[::-1].copy(), half=False)   # EXR rows: v up
            write_bytes_atomic(ctx.out / f"{name}.png", _png(display(rgb)))
        for name in renders:
            diff = np.clip(np.abs(display(images[name]) - display(ref)) * 4.0, 0.0, 1.0)
            write_bytes_atomic(ctx.out / f"diff_{name}.png", _png(diff))
        cost = tracing_cost(evaluate, height, cam, wi, rc) if height is not None else None
        cylinder = self.cylinder(ctx, maps, height, evaluate, rc, wc)
        surface = self.surface(ctx, maps, model, rc) if height is not None else None
        write_bytes_atomic(ctx.out / "panel.png", panel(ctx.out))
        result = {
            "material": cfg.material_name, "profile": cfg.profile,
            "settings": {**cfg.section_dict("render"), "band_pixels": BAND,
                         "camera": {"kind": cam.kind, "origin": list(cam.origin),
                                    "target": list(cam.target), "fov": cam.fov},
                         "dequant": cfg.infer.dequant, "h_max": float(height.max()) if height is not None else 0.0,
                         "height_resolution": int(height.shape[0]) if height is not None else 0,
                         "coarse_cell": shell.COARSE},
            "reference": {"renderer": "mitsuba direct integrator, box filter", "spp": rc.spp,
                          "coverage_pixels": int(ref_mask.sum())},
            "against_reference": results, "cost": cost, "cylinder": cylinder,
            "surface": surface,
            "parallax": parallax,
            "note": PARALLAX_NOTES[parallax],
            "machine": machine(), "versions": versions(), "commit": commit()}
        write_json_atomic(ctx.out / RESULT, jsonable(result))
        write_text_atomic(ctx.out / "render.md", markdown(result))
        for name, r in results.items():
            log.info(f"render: {name}: IoU {r['iou']:.4f}, PSNR {r['psnr_db']:.2f} dB (band "
                     f"{r.get('band_psnr_db', float('nan')):.2f}), FLIP {r['flip']:.4f}")


    def cylinder(self, ctx, maps, height, evaluate, rc, wi) -> dict:
        """The silhouette scene: the material on a cylinder (shell.Cylinder) untraced and traced,
        against Mitsuba's displaced cylinder mesh; writes cylinder_*.{exr,png}."""
        cyl = shell.Cylinder()
        cam = cylinder_camera(rc)
        hf = height if height is not None else np.zeros((maps.resolution,) * 2, np.float32)
        ref, alpha = mitsuba_reference(maps, cam, wi, rc.spp, ctx.cfg.mitsuba.variant,
                                       mesh=cylinder_mesh(hf, cyl))
        ref_mask = alpha > 0.5
        renders = {"flat": nr.render_cylinder(evaluate, height, cam, wi, trace=False, cyl=cyl)}
        if height is not None:
            renders["traced"] = nr.render_cylinder(evaluate, height, cam, wi, trace=True, cyl=cyl,
                                                   tracer=rc.tracer, shadows=rc.shadows)
        band = nr.silhouette_band(renders.get("traced", renders["flat"]).mask, ref_mask, BAND)
        out = {name: compare(im.rgb, im.mask, ref, ref_mask, band) for name, im in renders.items()}
        for name, rgb in {**{k: v.rgb for k, v in renders.items()}, "mitsuba": ref}.items():
            write_exr(ctx.out / f"cylinder_{name}.exr", rgb[::-1].copy(), half=False)
            write_bytes_atomic(ctx.out / f"cylinder_{name}.png", _png(display(rgb)))
        for name, im in renders.items():
            diff = np.clip(np.abs(display(im.rgb) - display(ref)) * 4.0, 0.0, 1.0)
            write_bytes_atomic(ctx.out / f"cylinder_diff_{name}.png", _png(diff))
        if "traced" in renders:
            one = nr.render_cylinder(evaluate, height, cam, wi, trace=True, cyl=cyl, coarse=False,
                                     tracer=rc.tracer)
            two = renders["traced"]
            n = cam.pixels[0] * cam.pixels[1]
            out["cost"] = {"fine_steps_per_ray": two.fine_steps / n,
                           "fine_steps_per_ray_without_coarse": one.fine_steps / n,
                           "coarse_saving": one.fine_steps / max(two.fine_steps, 1),
                           "same_hits_with_and_without_coarse": float(np.mean(two.mask == one.mask))}
        out["scene"] = {"tiles_around": cyl.tiles_around, "radius": cyl.radius,
                        "camera": {"origin": list(cam.origin), "target": list(cam.target)},
                        "coverage_pixels": int(ref_mask.sum())}
        for name in renders:
            r = out[name]
            log.info(f"render: cylinder {name}: IoU {r['iou']:.4f}, PSNR {r['psnr_db']:.2f} dB "
                     f"(band {r.get('band_psnr_db', float('nan')):.2f})")
        return out


    def surface(self, ctx, maps, model, rc) -> dict:
        """The large surface: render.periods exemplar periods across the patch, the material
        tiled and (render.synthesis, format 2) synthesized, U with the emulator and the height
        with the same lattices, offsets and weights (shell.Surface), untraced and traced. The
        relief is scaled by 1/periods with the texels, so it keeps its proportions. Each is
        compared with Mitsuba's mesh of the same relief: silhouette IoU always; PSNR only for
        the tiled one, since Mitsuba's maps are tiled (the shading of the synthesized surface
        has no reference here). Writes surface_*.{exr,png}."""
        from pipeline import synthesis as psyn

        import dataclasses

        cfg, per = ctx.cfg, int(rc.periods)
        cam = camera(dataclasses.replace(rc, view_elevation=rc.surface_elevation))
        # Lit from the mirror direction of the view at the surface's centre, so that a glossy
        # material shows its highlight (at render.light a polished metal is black from here).
        view = np.asarray(cam.origin) - np.asarray(cam.target)
        wi = np.array([-view[0], -view[1], view[2]]) / np.linalg.norm(view)
        scale = np.float32(1.0 / per)
        height = (model.height * scale).astype(np.float32)
        variants = {"tiled": (shell.Surface(per), emu.Emulator(model, "compiled"))}
        note = None
        if rc.synthesis and model.synthesis is not None:
            c = cfg.synthesis
            tables = model.synthesis.with_curve(model.plane_u, c.curve, c.seed, c.tile_scale)
            hs = model.height_synthesis(tables)
            hs = psyn.HeightSynthesis(hs.plane_g, (hs.lut * scale).astype(np.float32), hs.offsets,
                                      hs.tile_scale)
            variants["synthesized"] = (shell.Surface(per, hs),
                                       emu.Emulator(model, "compiled", synthesis=tables))
        elif rc.synthesis:
            note = (f"{ctx.dir('export')}: export format {model.format_version} holds no synthesis "
                    f"tables; only the tiled surface is rendered (export again for both)")
            log.warning(f"render: {note}")
        out = {"periods": per, "texels_across": per * int(model.height.shape[0]),
               "synthesis_settings": cfg.section_dict("synthesis") if "synthesized" in variants else None,
               "camera": {"elevation": rc.surface_elevation, "origin": list(cam.origin),
                          "target": list(cam.target), "fov": cam.fov},
               "light": list(wi), "light_rule": "the view direction mirrored about the normal",
               "note": note}
        r = per * model.height.shape[0]
        k = np.arange(r + 1) / r
        cu, cv = np.meshgrid(k, k, indexing="xy")
        for name, (surf, em) in variants.items():
            evaluate = lambda uv, wo, wi_, em=em: em.evaluate(uv, wo, wi_, cfg.infer.dequant)  # noqa: E731
            corners = shell.surface_height(height, surf, cu.ravel(), cv.ravel()).reshape(cu.shape)
            mesh = patch_mesh(height, corners=corners, uv_scale=float(per))
            t0 = time.perf_counter()
            ref, alpha = mitsuba_reference(maps, cam, wi, rc.spp, cfg.mitsuba.variant, mesh=mesh)
            t_ref = time.perf_counter() - t0
            ref_mask = alpha > 0.5
            renders = {"flat": nr.render(evaluate, height, cam, wi, trace=False, surface=surf),
                       "traced": nr.render(evaluate, height, cam, wi, trace=True,
                                           shadows=rc.shadows, tracer=rc.tracer, surface=surf)}
            band = nr.silhouette_band(renders["traced"].mask, ref_mask, BAND)
            n = cam.pixels[0] * cam.pixels[1]
            res = {}
            for kind, im in renders.items():
                m = compare(im.rgb, im.mask, ref, ref_mask, band)
                if name != "tiled":                 # no shading reference: the mask only
                    m = {key: m[key] for key in ("iou", "band_mask_agreement") if key in m}
                m["seconds"] = im.seconds["total"]
                if kind == "traced":
                    m["fine_steps_per_ray"] = im.fine_steps / n
                res[kind] = m
            one = nr.render(evaluate, height, cam, wi, trace=True, shadows=False, coarse=False,
                            tracer=rc.tracer, surface=surf)
            res["traced"]["fine_steps_per_ray_without_coarse"] = one.fine_steps / n
            res["traced"]["same_hits_with_and_without_coarse"] = float(
                np.mean(one.mask == renders["traced"].mask))
            res["mitsuba_seconds"] = t_ref
            res["mesh_triangles"] = int(len(mesh[3]))
            out[name] = res
            images = {f"surface_{name}_{kind}": im.rgb for kind, im in renders.items()}
            images[f"surface_{name}_mitsuba"] = ref
            for fname, rgb in images.items():
                write_exr(ctx.out / f"{fname}.exr", rgb[::-1].copy(), half=False)
                write_bytes_atomic(ctx.out / f"{fname}.png", _png(display(rgb)))
            log.info(f"render: surface {name} ({per} periods): IoU untraced "
                     f"{res['flat']['iou']:.4f}, traced {res['traced']['iou']:.4f}")
        return out


PANEL_ROWS = (("", "patch"), ("cylinder_", "cylinder"))
PANEL_COLUMNS = ("flat", "traced", "mitsuba", "diff_flat", "diff_traced")
# The large surface's row: tiled and synthesized, untraced and traced, and Mitsuba's tiled relief.
SURFACE_ROW = ("surface_tiled_flat", "surface_tiled_traced", "surface_synthesized_flat",
               "surface_synthesized_traced", "surface_tiled_mitsuba")


PANEL_CAPTIONS = ("untraced", "traced (shell)", "Mitsuba", "|untraced − Mitsuba| ×4",
                  "|traced − Mitsuba| ×4")
SURFACE_CAPTIONS = ("tiled, untraced", "tiled, traced", "synthesized, untraced",
                    "synthesized, traced", "Mitsuba (tiled relief)")
PANEL_NOTE = ("Each image under its caption: the neural material without shell tracing, with "
              "it, and Mitsuba's render of the displaced geometry; the differences are of "
              "display values (clip, sRGB) ×4, so white is a difference of 0.25 or more. Black "
              "with a caption: not rendered (no relief to trace). Last row: the large surface.")


def panel(folder: Path) -> bytes:
    """One PNG of the renders for the report, each image captioned: a row per scene (patch,
    cylinder), columns untraced | traced | Mitsuba | |untraced − Mitsuba|·4 |
    |traced − Mitsuba|·4 (a missing image, such as traced for a material without relief, stays
    black); then the large surface: tiled untraced | tiled traced | synthesized untraced |
    synthesized traced | Mitsuba (tiled)."""
    folder = Path(folder)
    rows = [[(f"{scene}: {cap}", folder / f"{prefix}{col}.png")
             for col, cap in zip(PANEL_COLUMNS, PANEL_CAPTIONS)] for prefix, scene in PANEL_ROWS]
    if (folder / f"{SURFACE_ROW[0]}.png").is_file():
        rows.append([(f"surface: {cap}", folder / f"{name}.png")
                     for name, cap in zip(SURFACE_ROW, SURFACE_CAPTIONS)])
    return plots.labelled_grid(rows, PANEL_NOTE)


def tracing_cost(evaluate, height, cam, wi, rc) -> dict:
    """Wall time per pixel of the traced render against the untraced one (median of
    render.repeats, shadows as configured), and fine steps per primary ray with and without
    the coarse level."""
    def timed(fn):
        runs = []
        for _ in range(rc.repeats):
            t0 = time.perf_counter()
            fn()
            runs.append(time.perf_counter() - t0)
        return statistics.median(runs), runs

    n = cam.pixels[0] * cam.pixels[1]
    t_flat, r_flat = timed(lambda: nr.render(evaluate, height, cam, wi, trace=False))
    t_tr, r_tr = timed(lambda: nr.render(evaluate, height, cam, wi, trace=True, shadows=rc.shadows,
                                         tracer=rc.tracer))
    two = nr.render(evaluate, height, cam, wi, trace=True, shadows=False, coarse=True)
    one = nr.render(evaluate, height, cam, wi, trace=True, shadows=False, coarse=False)
    hits = int(two.mask.sum())
    # The tracer alone on the camera rays: the numpy reference against the compiled path.
    o, d = cam.rays()
    h_max = float(np.max(height))
    paths = {b: shell.trace(height, h_max, o, d, backend=b) for b in shell.BACKENDS}
    identical = all(_same_hits(paths["numpy"], p) for p in paths.values())
    t_np, r_np = timed(lambda: shell.trace(height, h_max, o, d, backend="numpy"))
    t_c, r_c = timed(lambda: shell.trace(height, h_max, o, d, backend="compiled"))
    return {"what": "renderer with the configured tracer (render.tracer), wall time, from camera "
                    "rays to RGB; tracer_*: the primary rays' trace alone",
            "tracer": rc.tracer, "tracer_paths_identical": identical,
            "tracer_numpy_us_per_ray": 1e6 * t_np / n, "tracer_numpy_runs_s": r_np,
            "tracer_compiled_us_per_ray": 1e6 * t_c / n, "tracer_compiled_runs_s": r_c,
            "compiled_speedup": t_np / t_c, "threads": os.cpu_count(),
            "pixels": n, "flat_us_per_pixel": 1e6 * t_flat / n, "flat_runs_s": r_flat,
            "traced_us_per_pixel": 1e6 * t_tr / n, "traced_runs_s": r_tr,
            "traced_over_flat": t_tr / t_flat,
            "fine_steps_per_ray": two.fine_steps / n, "fine_steps_per_ray_without_coarse": one.fine_steps / n,
            "coarse_saving": one.fine_steps / max(two.fine_steps, 1),
            "coarse_steps_per_ray": two.coarse_steps / n, "hit_pixels": hits,
            "deep_relief": deep_relief_saving(cam),
            "same_hits_with_and_without_coarse": float(np.mean(two.mask == one.mask))}


def deep_relief_saving(cam) -> dict:
    """Fine steps per camera ray with and without the coarse level on a relief where skipping
    empty space can pay, unlike the shipped materials' thin shells: low ground with tall round
    bumps (8 bumps, 0.25 tile units tall, 128² texels), the same camera, the compiled tracer."""
    r = 128
    rng = np.random.default_rng(5)
    y, x = (np.mgrid[0:r, 0:r] + 0.5) / r
    h = np.zeros((r, r))
    for cx, cy in rng.uniform(0.1, 0.9, (8, 2)):
        h = np.maximum(h, np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * 0.05 ** 2)))
    h = (0.25 * h).astype(np.float32)
    o, d = cam.rays()
    two = shell.trace(h, float(h.max()), o, d, coarse=True, backend="compiled")
    one = shell.trace(h, float(h.max()), o, d, coarse=False, backend="compiled")
    return {"what": "8 gaussian bumps 0.25 high (32 texels) on flat ground, 128² texels, the "
                    "render's camera; compiled tracer",
            "fine_steps_per_ray": float(two.fine_steps.mean()),
            "fine_steps_per_ray_without_coarse": float(one.fine_steps.mean()),
            "coarse_saving": float(one.fine_steps.sum() / max(two.fine_steps.sum(), 1)),
            "same_hits": float(np.mean(two.hit == one.hit))}


def _same_hits(a, b) -> bool:
    """Byte equality of two shell.Hits (NaN payloads included)."""
    return all(np.asarray(getattr(a, k)).tobytes() == np.asarray(getattr(b, k)).tobytes()
               for k in ("hit", "t", "uvz", "coarse_steps", "fine_steps"))


def markdown(res: dict) -> str:
    import pandas as pd

    from bench import tables

    rows = [{"render": k, **v} for k, v in res["against_reference"].items()]
    parts = [f"# {res['material']}: the neural material on a patch (docs/shell.md)\n",
             f"Camera {res['settings']['view_elevation']}° above the patch, light "
             f"{res['settings']['light']}; reference: Mitsuba, {res['reference']['spp']} spp.\n",
             "## Against the Mitsuba reference (band: pixels within "
             f"{res['settings']['band_pixels']} of a silhouette)\n", tables.to_markdown(pd.DataFrame(rows)), ""]
    if res["cost"]:
        c = res["cost"]
        parts += ["## Cost of tracing\n", tables.to_markdown(pd.DataFrame([{
            "flat_us_per_pixel": c["flat_us_per_pixel"], "traced_us_per_pixel": c["traced_us_per_pixel"],
            "traced_over_flat": c["traced_over_flat"], "fine_steps_per_ray": c["fine_steps_per_ray"],
            "without_coarse": c["fine_steps_per_ray_without_coarse"],
            "coarse_saving": c["coarse_saving"]}])), "",
            f"Tracer alone on the camera rays: numpy {c['tracer_numpy_us_per_ray']:.3f} µs per "
            f"ray, compiled {c['tracer_compiled_us_per_ray']:.3f} ({c['compiled_speedup']:.1f}×, "
            f"{c['threads']} threads); identical bytes: {c['tracer_paths_identical']}.\n",
            f"On deep relief ({c['deep_relief']['what']}) the coarse level saves "
            f"{c['deep_relief']['coarse_saving']:.2f}× fine steps "
            f"({c['deep_relief']['fine_steps_per_ray']:.2f} against "
            f"{c['deep_relief']['fine_steps_per_ray_without_coarse']:.2f} per ray).\n"]
    if res.get("cylinder"):
        cyl = res["cylinder"]
        rows = [{"render": k, **v} for k, v in cyl.items() if k in ("flat", "traced")]
        parts += ["## The cylinder (silhouettes)\n", tables.to_markdown(pd.DataFrame(rows)), ""]
        if "cost" in cyl:
            parts.append(f"Fine steps per ray {cyl['cost']['fine_steps_per_ray']:.2f} with the "
                         f"coarse level, {cyl['cost']['fine_steps_per_ray_without_coarse']:.2f} "
                         f"without (saving {cyl['cost']['coarse_saving']:.2f}×).\n")
    if res.get("surface"):
        srf = res["surface"]
        rows = [{"surface": name, "render": kind, **srf[name][kind]}
                for name in ("tiled", "synthesized") if name in srf for kind in ("flat", "traced")]
        parts += [f"## A large surface: {srf['periods']} exemplar periods across "
                  f"({srf['texels_across']} texels), tiled and synthesized\n",
                  "Against Mitsuba's mesh of the same relief. The synthesized surface is compared "
                  "by its silhouette only: Mitsuba's maps are tiled.\n",
                  tables.to_markdown(pd.DataFrame(rows)), ""]
        if srf.get("note"):
            parts.append(f"Note: {srf['note']}.\n")
    parts.append(f"Note: {res['note']}.\n")
    return "\n".join(parts)


STAGE = RenderStage()

if __name__ == "__main__":
    sys.exit(stage_main(STAGE))
