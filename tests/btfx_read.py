"""Run by .venv-btfx's Python (not the project's): decode every pair of each .btf file given with
btf-extractor's Ubo2014 reader and save them, for tests/test_ubo2014_crosscheck.py.

    .venv-btfx/bin/python tests/btfx_read.py OUT.npz FILE.btf [FILE.btf ...]

OUT.npz holds, per file i, images_i [lights, views, H, W, 3] float32 as btf-extractor returns
them (its channel order and row order) and angles_i, its (θl, φl, θv, φv) in degrees per
(light, view)."""
import sys

import numpy as np
from btf_extractor import Ubo2014


def main(out, paths):
    arrays = {}
    for i, path in enumerate(paths):
        btf = Ubo2014(path)
        index = btf.angles_vs_index_dict                 # (θl, φl, θv, φv) -> (light, view)
        n_l = 1 + max(l for l, _ in index.values())
        n_v = 1 + max(v for _, v in index.values())
        h, w = btf.img_shape[1], btf.img_shape[0]
        images = np.zeros((n_l, n_v, h, w, 3), np.float32)
        angles = np.zeros((n_l, n_v, 4), np.float32)
        for key, (l, v) in index.items():
            images[l, v] = btf.angles_to_image(*key)
            angles[l, v] = key
        arrays[f"images_{i}"], arrays[f"angles_{i}"] = images, angles
    np.savez(out, **arrays)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
