"""The Blender worker: renders BTF images with Cycles through bpy, in its own virtual environment
(.venv-blender, synth/blender_env.py). It imports only bpy and numpy, never the project, and
takes requests from the `blender` renderer (synth/render_blender.py) as JSON lines on stdin; it
answers on the file descriptor named by --reply (Blender's own messages go to stdout and stderr,
which the driver sends to a log file).

Requests, one JSON object per line; every answer is one line too:
    {"op": "scene", "npz": PATH, ...settings}   build the scene once -> {"ok": true, ...}
    {"op": "render", "wo": [[x,y,z],...], "wi": [[x,y,z],...], "out": PATH}
        pairs in order; a {"done": k} line after each image, then {"ok": true}; the images
        float32 [K, R, R, 3] are in the .npy file at PATH
    {"op": "quit"}
An error answers {"ok": false, "error": TEXT} and the worker goes on with the next request.

How the scene realises the BTF convention (docs/blender.md):
- Camera: orthographic, with a sheared camera-to-world matrix whose x and y columns are the
  world x and y axes and whose z column is wo. Its rays all run along -wo, and the ray of image
  point (a, b) passes through the reference-plane point (0.5 + a, 0.5 + b, 0): pixel (x, y) of
  an R×R image covers texel (x, y) of the unit tile exactly, for every view. Blender keeps a
  shear only in matrix_parent_inverse (matrix_world is decomposed), so the camera has a parent
  and the matrix goes there.
- Light: a sun lamp of strength 1 and angle 0 along -wi: unit irradiance on a plane
  perpendicular to wi, so a pixel is f(wo, wi)·cos θi.
- Direct light only (no bounces), a black world, a box pixel filter one pixel wide (a pixel is
  the mean over its footprint, like synth's s×s texel samples), no denoising, no adaptive
  sampling, a fixed seed: reruns give the same bytes.
- Geometry: the periodic height-field mesh that the Mitsuba renderer traces, vertex for vertex,
  with its vertex normals as custom normals; or, for a flat material, one quad on z = 0.
- Maps: float images, Closest interpolation, repeated, not colour managed (Non-Color).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
import traceback

import numpy as np


def _nodes_principled(nt, tex, settings):
    p = nt.nodes.new("ShaderNodeBsdfPrincipled")
    p.distribution = "GGX"              # single scattering, as Mitsuba's GGX lobes
    nt.links.new(tex["base_color"].outputs["Color"], p.inputs["Base Color"])
    nt.links.new(tex["roughness"].outputs["Color"], p.inputs["Roughness"])
    nt.links.new(tex["metallic"].outputs["Color"], p.inputs["Metallic"])
    p.inputs["IOR"].default_value = float(settings["ior"])
    p.inputs["Specular IOR Level"].default_value = 0.5     # neutral: F0 from the IOR alone
    sc = settings.get("scalars", {})
    if sc.get("sheen"):
        p.inputs["Sheen Weight"].default_value = float(sc["sheen"])
    if sc.get("clearcoat"):
        p.inputs["Coat Weight"].default_value = float(sc["clearcoat"])
        p.inputs["Coat IOR"].default_value = 1.5
        alpha = 0.1 + (0.001 - 0.1) * float(sc.get("clearcoat_gloss") or 0.0)
        p.inputs["Coat Roughness"].default_value = math.sqrt(alpha)
    return p


def _nodes_conductor(nt, tex, settings):
    m = nt.nodes.new("ShaderNodeBsdfMetallic")
    m.distribution = "GGX"
    m.fresnel_type = "PHYSICAL_CONDUCTOR"
    nt.links.new(tex["roughness"].outputs["Color"], m.inputs["Roughness"])
    m.inputs["IOR"].default_value = (*map(float, settings["eta"]),)
    m.inputs["Extinction"].default_value = (*map(float, settings["k"]),)
    return m


def _nodes_diffuse(nt, tex, settings):
    d = nt.nodes.new("ShaderNodeBsdfDiffuse")
    nt.links.new(tex["base_color"].outputs["Color"], d.inputs["Color"])
    d.inputs["Roughness"].default_value = 0.0        # Lambertian
    return d


BSDF_NODES = {"principled": _nodes_principled, "conductor": _nodes_conductor,
              "diffuse": _nodes_diffuse}


class Worker:
    def __init__(self, bpy, mathutils):
        self.bpy, self.mathutils = bpy, mathutils
        # qtp-blender-<pid>-...: a folder its process left behind (kill -9) is recognised and
        # removed by the next worker's parent (synth/render_blender.py sweep_stale_folders).
        self.tmp = tempfile.mkdtemp(prefix=f"qtp-blender-{os.getpid()}-")
        self.r = 0
        self.view = None

    # -- scene ---------------------------------------------------------------------------
    def scene(self, req: dict) -> dict:
        bpy = self.bpy
        t0 = time.perf_counter()
        bpy.ops.wm.read_factory_settings(use_empty=True)
        data = np.load(req["npz"])
        self.r = r = int(data["base_color"].shape[0])
        sc = bpy.context.scene
        sc.render.engine = "CYCLES"
        cy = sc.cycles
        cy.device = "CPU"
        cy.samples = int(req["samples"])
        cy.seed = int(req.get("seed", 0))
        cy.use_adaptive_sampling = False
        cy.use_denoising = False
        cy.max_bounces = 0
        cy.diffuse_bounces = cy.glossy_bounces = cy.transmission_bounces = 0
        cy.volume_bounces = cy.transparent_max_bounces = 0
        cy.caustics_reflective = cy.caustics_refractive = False
        cy.sample_clamp_direct = 0.0
        cy.sample_clamp_indirect = 0.0
        cy.pixel_filter_type = "BOX"
        cy.filter_width = 1.0
        threads = int(req.get("threads", 0))
        sc.render.threads_mode = "FIXED" if threads else "AUTO"
        if threads:
            sc.render.threads = threads
        sc.render.resolution_x = sc.render.resolution_y = r
        sc.render.resolution_percentage = 100
        sc.render.pixel_aspect_x = sc.render.pixel_aspect_y = 1.0
        sc.render.use_persistent_data = True        # keep the synced scene between renders
        sc.view_settings.view_transform = "Standard"
        sc.view_settings.look = "None"
        sc.view_settings.exposure = 0.0
        sc.view_settings.gamma = 1.0
        sc.render.image_settings.file_format = "OPEN_EXR"
        sc.render.image_settings.color_depth = "32"
        sc.render.image_settings.exr_codec = "NONE"
        sc.render.filepath = os.path.join(self.tmp, "render.exr")
        world = bpy.data.worlds.new("black")
        world.use_nodes = True
        world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
        sc.world = world

        ob = self._mesh(data, req)
        ob.data.materials.append(self._material(data, req))
        cam = bpy.data.cameras.new("camera")
        cam.type = "ORTHO"
        cam.ortho_scale = 1.0
        cam.sensor_fit = "HORIZONTAL"
        cam.clip_start = 1e-4
        self.cam = bpy.data.objects.new("camera", cam)
        self.rig = bpy.data.objects.new("camera_rig", None)
        sc.collection.objects.link(self.rig)
        sc.collection.objects.link(self.cam)
        self.cam.parent = self.rig
        sc.camera = self.cam
        sun = bpy.data.lights.new("sun", "SUN")
        sun.energy = 1.0
        sun.angle = 0.0
        sun.use_shadow = True
        self.sun = bpy.data.objects.new("sun", sun)
        self.sun.rotation_mode = "QUATERNION"
        sc.collection.objects.link(self.sun)
        self.z_top = float(req["z_top"])
        self.view = None
        return {"ok": True, "seconds": time.perf_counter() - t0,
                "triangles": int(len(ob.data.polygons)), "blender": bpy.app.version_string}

    def _mesh(self, data, req):
        bpy = self.bpy
        pos = np.asarray(data["positions"], np.float32)
        faces = np.asarray(data["faces"], np.int32)
        uv = np.asarray(data["uv"], np.float32)
        me = bpy.data.meshes.new("surface")
        me.vertices.add(len(pos))
        me.vertices.foreach_set("co", pos.ravel())
        me.loops.add(faces.size)
        me.loops.foreach_set("vertex_index", faces.ravel())
        me.polygons.add(len(faces))
        me.polygons.foreach_set("loop_start", np.arange(0, faces.size, faces.shape[1], dtype=np.int32))
        layer = me.uv_layers.new(name="UVMap")
        layer.data.foreach_set("uv", uv[faces.ravel()].ravel())
        me.update()
        if "normals" in data.files:
            me.shade_smooth()
            me.normals_split_custom_set_from_vertices(np.asarray(data["normals"], np.float32))
        ob = bpy.data.objects.new("surface", me)
        ob.cycles.shadow_terminator_offset = 0.0
        ob.cycles.shadow_terminator_geometry_offset = 0.0
        bpy.context.scene.collection.objects.link(ob)
        return ob

    def _image(self, name: str, a: np.ndarray):
        a = np.asarray(a, np.float32)
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, axis=2)
        r = a.shape[0]
        img = self.bpy.data.images.new(name, r, r, alpha=True, float_buffer=True)
        img.colorspace_settings.name = "Non-Color"
        rgba = np.concatenate([a, np.ones((r, r, 1), np.float32)], axis=2)
        img.pixels.foreach_set(rgba.ravel())          # row 0 is v smallest, as in the dataset
        img.pack()
        return img

    def _material(self, data, req):
        mat = self.bpy.data.materials.new("material")
        mat.use_nodes = True
        nt = mat.node_tree
        nt.nodes.clear()
        out = nt.nodes.new("ShaderNodeOutputMaterial")
        out.target = "CYCLES"
        coord = nt.nodes.new("ShaderNodeUVMap")
        coord.uv_map = "UVMap"
        tex = {}
        for name in ("base_color", "roughness", "metallic"):
            node = nt.nodes.new("ShaderNodeTexImage")
            node.image = self._image(name, data[name])
            node.interpolation = "Closest"
            node.extension = "REPEAT"
            nt.links.new(coord.outputs["UV"], node.inputs["Vector"])
            tex[name] = node
        bsdf = BSDF_NODES[req["bsdf"]](nt, tex, req)
        nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
        return mat

    # -- render --------------------------------------------------------------------------
    def _set_view(self, wo):
        if self.view is not None and np.array_equal(self.view, wo):
            return
        # Origin above the highest point along wo; image point (a, b) -> (0.5+a, 0.5+b, 0) + t·wo.
        # Close above the surface: the rays start near the tile, where float32 resolves a texel
        # edge finely (a far origin blurs it, and samples stray into the next texel).
        t = (self.z_top + 1e-2) / max(float(wo[2]), 1e-6)
        m = self.mathutils.Matrix(((1.0, 0.0, wo[0], 0.5 + t * wo[0]),
                                   (0.0, 1.0, wo[1], 0.5 + t * wo[1]),
                                   (0.0, 0.0, wo[2], t * wo[2]),
                                   (0.0, 0.0, 0.0, 1.0)))
        self.cam.matrix_parent_inverse = m
        self.cam.data.clip_end = 2.0 * t + 10.0
        self.view = np.array(wo)

    def _set_light(self, wi):
        v = self.mathutils.Vector(tuple(float(x) for x in wi)).normalized()
        self.sun.rotation_quaternion = v.to_track_quat("Z", "Y")   # shines along its -Z: -wi

    def render(self, req: dict, reply) -> dict:
        bpy = self.bpy
        wo = np.asarray(req["wo"], np.float64).reshape(-1, 3)
        wi = np.asarray(req["wi"], np.float64).reshape(-1, 3)
        r = self.r
        out = np.zeros((len(wo), r, r, 3), np.float32)
        buf = np.empty(r * r * 4, np.float32)
        path = bpy.context.scene.render.filepath
        for k in range(len(wo)):
            if wo[k, 2] > 0 and wi[k, 2] > 0:      # below the horizon: 0, as synth defines it
                self._set_view(wo[k] / np.linalg.norm(wo[k]))
                self._set_light(wi[k])
                bpy.context.view_layer.update()
                bpy.ops.render.render(write_still=True)
                img = bpy.data.images.load(path, check_existing=False)
                img.pixels.foreach_get(buf)
                bpy.data.images.remove(img)
                out[k] = buf.reshape(r, r, 4)[..., :3]
            reply({"done": k + 1})
        tmp = req["out"] + ".part"
        with open(tmp, "wb") as f:
            np.save(f, out)
        os.replace(tmp, req["out"])
        return {"ok": True}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Cycles BTF renderer worker (bpy)")
    ap.add_argument("--reply", type=int, required=True, help="file descriptor for answers")
    args = ap.parse_args(argv)
    chan = os.fdopen(args.reply, "w", buffering=1)

    def reply(obj):
        chan.write(json.dumps(obj) + "\n")
        chan.flush()

    try:
        import bpy
        import mathutils
    except ImportError as e:
        reply({"ok": False, "error": f"bpy could not be imported ({e})"})
        return 1
    worker = Worker(bpy, mathutils)
    try:
        return serve(worker, reply)
    finally:                               # its render.exr and folder, also after an error
        shutil.rmtree(worker.tmp, ignore_errors=True)


def serve(worker: Worker, reply) -> int:
    """Answer requests until quit or end of input."""
    bpy = worker.bpy
    reply({"ok": True, "ready": True, "blender": bpy.app.version_string,
           "numpy": np.__version__, "python": sys.version.split()[0], "tmp": worker.tmp})
    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        try:
            req = json.loads(line)
            op = req.get("op")
            if op == "quit":
                reply({"ok": True})
                return 0
            if op == "scene":
                reply(worker.scene(req))
            elif op == "render":
                reply(worker.render(req, reply))
            else:
                reply({"ok": False, "error": f"unknown op {op!r}"})
        except Exception as e:             # answered, so the driver reports it with context
            reply({"ok": False, "error": f"{type(e).__name__}: {e}",
                   "traceback": traceback.format_exc()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
