"""The two-lattice blend against a triangle-grid blend without the epsilon (docs/synthesis.md,
"A blend without the epsilon"): `python -m bench.synth_blend --material M --profile P`, after
`make synthesize`. Writes build/<profile>/<material>/synthesize/blend.json and blend.md.

The two-lattice blend (the contract's) needs the third term 10⁻⁴ under its square root, where
both sinpi weights vanish. A triangle grid needs none: every point lies in one triangle of a
skewed lattice (equilateral in uv), its three barycentric weights sum to one, so
Σw² >= 1/3. Each vertex gets an offset from the same hash and table; the blend is
Σ w_k (g_k − 0.5) / √(Σ w_k²) + 0.5, then each channel's LUT, as in the contract.

This is a numpy prototype of the candidate (float64 geometry, the export's tables), measured on
the figures `make synthesize` reports for its variants, on validation seeds of the offset draw:
U's features against the exemplar (W1, autocovariance error over all channels, repetition
score) and the rendered patch against the procedural material generated over the whole surface
(the compiled emulator's MLP on the candidate's features). The candidate's cost is counted, not
timed: three patch fetches a sample against two.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from bench import synthesize as bs
from bench.results import commit, jsonable, machine, versions
from infer_cuda import emulator as emu
from pipeline import reference as ref
from pipeline import synthesis as syn
from pipeline.config import build_root, load_config
from pipeline.formats import export as ef
from pipeline.io import write_json_atomic, write_text_atomic
from pipeline.reference import network_inputs

SQRT3 = np.sqrt(3.0)


def triangle_fetch(tabs: syn.Synthesis, uv: np.ndarray) -> np.ndarray:
    """U's synthesized features [N, C] from a triangle grid of tile_scale vertices per period."""
    uv = np.asarray(uv, np.float64)
    s = float(tabs.tile_scale)
    t = uv * s
    # Skew: the equilateral lattice of uv becomes the square lattice split along its diagonal.
    a = t[:, 0] - t[:, 1] / SQRT3
    b = 2.0 * t[:, 1] / SQRT3
    ia, ib = np.floor(a), np.floor(b)
    fa, fb = a - ia, b - ib
    upper = fa < fb
    # Vertices (0,0), (1,1) and (1,0) or (0,1); barycentric weights summing to one.
    verts = [np.stack([ia, ib], 1), np.stack([ia + 1, ib + 1], 1),
             np.stack([ia + np.where(upper, 0, 1), ib + np.where(upper, 1, 0)], 1)]
    w = [1.0 - np.maximum(fa, fb), np.minimum(fa, fb), np.abs(fa - fb)]
    frac = (uv - np.floor(uv)).astype(np.float32)
    mask = np.uint32(len(tabs.offsets) - 1)
    g = []
    for v in verts:      # a vertex's offset depends on its lattice coordinates alone
        j = (ref.synth_hash(v[:, 0].astype(np.int64), v[:, 1].astype(np.int64), 0)
             & mask).astype(np.int64)
        g.append(ref.fetch_bilinear(tabs.plane_g, frac + tabs.offsets[j], True).astype(np.float64))
    norm = np.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2)          # >= 1/sqrt(3): no epsilon
    z = sum(wk[:, None] * (gk - 0.5) for wk, gk in zip(w, g)) / norm[:, None] + 0.5
    z = np.clip(z, 0.0, 1.0)
    n = tabs.lut.shape[1]
    x = np.clip(z * n - 0.5, 0, n - 1)
    i0 = np.floor(x).astype(np.int64)
    i1 = np.minimum(i0 + 1, n - 1)
    tt = x - i0
    ch = np.arange(tabs.lut.shape[0])[None, :]
    lut = tabs.lut.astype(np.float64)
    return (lut[ch, i0] * (1 - tt) + lut[ch, i1] * tt).astype(np.float32)


def measure(model, em_tiled, a_ex, feats_u, uv, h2, d2, size, periods, r, ref_img, dequant) -> dict:
    """make synthesize's candidate figures, the render made from these U features."""
    f = em_tiled.features(uv, h2, d2)
    f[:, 8:16] = feats_u
    rgb = em_tiled.mlp(f, dequant).reshape(size, size, 3)
    return bs.candidate_figures(model.plane_u, a_ex, feats_u, rgb, ref_img, size, periods, r)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--material", default="leather")
    ap.add_argument("--profile", default="default")
    args = ap.parse_args(argv)
    cfg = load_config(args.profile, material=args.material)
    folder = build_root() / args.profile / args.material
    model = ef.load(folder / "export")
    sc = cfg.synthesize
    r = cfg.synth.resolution
    size = sc.periods * r
    uv = bs.patch_uv(size, sc.periods)
    wo = np.asarray(sc.wo, np.float32)[None] / np.linalg.norm(sc.wo)
    wi = np.asarray(sc.wi, np.float32)[None] / np.linalg.norm(sc.wi)
    h2, d2 = network_inputs(wo, wi, model.lift)
    h2 = np.ascontiguousarray(np.broadcast_to(h2, uv.shape))
    d2 = np.ascontiguousarray(np.broadcast_to(d2, uv.shape))
    ref_img, info = bs.procedural_reference(cfg, sc.periods, wo[0].astype(np.float64),
                                            wi[0].astype(np.float64))
    em = emu.Emulator(model, "compiled")
    a_ex = [bs._norm_acf(ch) for ch in model.plane_u]
    rows = []
    for scale in bs.CHOICE_SCALES:
        for blend in ("two lattices", "triangle grid"):
            per_seed = []
            for ds in bs.CHOICE_SEEDS:
                tabs = model.synthesis.with_curve(model.plane_u, cfg.synthesis.curve,
                                                  seed=cfg.synthesis.seed + ds, tile_scale=scale)
                if blend == "two lattices":
                    fu = emu.Emulator(model, "compiled", synthesis=tabs).features(uv, h2, d2)[:, 8:16]
                else:
                    fu = triangle_fetch(tabs, uv)
                per_seed.append(measure(model, em, a_ex, fu, uv, h2, d2, size, sc.periods, r, ref_img,
                                        cfg.infer.dequant))
            rows.append({"blend": blend, "tile_scale": scale, "fetches_per_sample": 2 if blend == "two lattices" else 3,
                         **{k: float(np.mean([q[k] for q in per_seed])) for k in per_seed[0]}})
            print(rows[-1], flush=True)
    result = {"material": args.material, "profile": args.profile, "curve": [list(p) for p in cfg.synthesis.curve],
              "what": f"{size}² samples over {sc.periods}×{sc.periods} periods at (wo, wi) of the synthesize "
                      f"section; means over offset seeds synthesis.seed + {list(bs.CHOICE_SEEDS)}",
              "procedural": {k: v for k, v in info.items() if k != "identity"}, "rows": rows,
              "machine": machine(), "versions": versions(), "commit": commit()}
    out = folder / "synthesize"
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "blend.json", jsonable(result))
    import pandas as pd
    from bench import tables
    write_text_atomic(out / "blend.md", f"# Two lattices against a triangle grid: {args.material}\n\n"
                      f"{result['what']}.\n\n" + tables.to_markdown(pd.DataFrame(rows)) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
