"""Run by tests/test_mitsuba_plugin.py in its own process (a Mitsuba variant is per process):
    python tests/mitsuba_probe.py VARIANT BUILD_ROOT PROFILE MATERIAL PAIR SPP OUT.npz
renders the material of BUILD_ROOT/export through the neural_btf plugin on neural_btf.mitsuba's
patch scene at the dataset's grid pair PAIR and saves it beside the emulator's footprint means
for (wo, wi) and for the swapped pair, the same at texel centres only (a stratified sampler
without jitter) beside the emulator's values there, and the dataset's image; with llvm_ad_rgb also the
reference BTF (synth.reference_btf) averaged over synth's sample points of every texel."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from synth.mitsuba_env import select_variant  # noqa: E402


def main(variant: str, root: str, profile: str, name: str, pair: str, spp: str,
         out: str) -> None:
    assert select_variant(variant) == variant, f"{variant} is not available"
    import mitsuba as mi

    import neural_btf
    import neural_btf.mitsuba as nbm
    from pipeline.formats import dataset as dsf

    root, p = Path(root), int(pair)
    nbm.register()
    ds = dsf.load(root / "synth")
    r = ds.resolution
    wo, wi = ds.grid_wo[p], ds.grid_wi[p]
    bsdf = {"type": "neural_btf", "export": str(root / "export")}
    img = np.asarray(mi.render(mi.load_dict(nbm.patch_scene(bsdf, wo, wi, r, int(spp)))),
                     np.float32)
    centres = np.asarray(mi.render(mi.load_dict(nbm.patch_scene(bsdf, wo, wi, r, 1,
                                                                jitter=False))), np.float32)
    material = neural_btf.load(root / "export")
    s = 8                                          # the footprint: 8×8 points per texel
    c = (np.arange(r * s) + 0.5) / (r * s)
    uv = np.stack(np.meshgrid(c, c, indexing="xy"), -1).astype(np.float32)

    def footprint(a, b):
        return material.eval(uv, a, b).reshape(r, s, r, s, 3).mean((1, 3))

    from pipeline.reference import texel_uv
    at_centres = texel_uv(r)
    arrays = {"render": img, "emulator": footprint(wo, wi), "swapped": footprint(wi, wo),
              "render_centres": centres,
              "emulator_centres": material.eval(at_centres, wo, wi).reshape(r, r, 3),
              "swapped_centres": material.eval(at_centres, wi, wo).reshape(r, r, 3),
              "dataset": np.asarray(ds.grid_images[p], np.float32)}
    if not variant.startswith("scalar"):
        from pipeline.config import load_config
        from synth import reference_btf
        from synth.materials import generate
        from synth.render import MitsubaRenderer, box_average, sample_points
        from synth.renderers import effective_parallax
        cfg = load_config(profile, name)
        maps = generate(cfg.material, cfg.synth.resolution, cfg.synth.height_scale)
        ren = MitsubaRenderer(maps, 1, parallax=effective_parallax(cfg.synth.renderer,
                                                                   cfg.synth.parallax))
        k = cfg.synth.samples_per_axis
        pts = sample_points(r, k).astype(np.float32)
        n = len(pts)
        v = reference_btf.evaluate(ren, pts, np.tile(wo, (n, 1)), np.tile(wi, (n, 1)))
        arrays["reference"] = box_average(v[None], r, k)[0]
    np.savez(out, **arrays)


if __name__ == "__main__":
    main(*sys.argv[1:])
