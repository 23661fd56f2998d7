"""The renderers synth can use, by name (synth.renderer), and what each one provides.

A renderer class (the registry maps its name to it, imported on first use):

    setup(options) -> identity      classmethod, once per process before any instance: loads
                                     its library, returns what decides its bytes besides the
                                     config (Mitsuba's variant in use; Blender's version and
                                     worker code). It goes into the render key and the manifest.
    R(maps, s, tan_max=…, options=…, identity=…)
    .path                            "traced" or "flat"
    .samples_per_image()             texel samples per image (for the progress bar)
    .render_view(wo, wi[L], on_batch) -> float32 [L, R, R, 3]   one view, every light
    .render_pairs(wo[K], wi[K], on_batch) -> float32 [K, R, R, 3]
    .triangles                       triangles in the scene (0 when flat)
    .close()                         frees what the renderer holds (a worker process)

`options` is the renderer's own config section (mitsuba: or blender:) as a dict. Every renderer
returns the BTF value of docs/conventions.md: f(wo, wi)·cos θi for unit irradiance, averaged
over the texel's footprint on the reference plane z = 0.
"""
from __future__ import annotations

from pipeline.config import RENDERERS


def _mitsuba():
    from .render import MitsubaRenderer
    return MitsubaRenderer


def _blender():
    from .render_blender import BlenderRenderer
    return BlenderRenderer


# name -> loader of the class: a renderer's libraries load only when it is used.
REGISTRY = {"mitsuba": _mitsuba, "blender": _blender}
assert tuple(REGISTRY) == RENDERERS, "synth.renderers must register exactly pipeline.config.RENDERERS"


def renderer_class(name: str):
    return REGISTRY[name]()


def setup(cfg) -> dict:
    """Prepare cfg's renderer in this process; returns its identity."""
    name = cfg.synth.renderer
    return renderer_class(name).setup(cfg.section_dict(name))


# What synth.parallax `auto` means for each renderer: corrected where the renderer can aim a
# ray at each texel's own surface point (docs/conventions.md).
AUTO_PARALLAX = {"mitsuba": "corrected", "blender": "none"}


def effective_parallax(renderer: str, parallax: str) -> str:
    """synth.parallax as the renderer `renderer` applies it (`auto` resolved)."""
    return AUTO_PARALLAX[renderer] if parallax == "auto" else parallax


def make(cfg, maps, tan_max: float, identity: dict):
    name = cfg.synth.renderer
    return renderer_class(name)(maps, cfg.synth.samples_per_axis, tan_max=tan_max,
                                options=cfg.section_dict(name), identity=identity,
                                parallax=effective_parallax(name, cfg.synth.parallax))
