"""Non-neural baselines on the same pairs as the model (docs/benchmarks.md): what the training
data gives for free. Both read the grid BTF itself, so they store all of it.

- nearest: the grid image whose view and light square points are nearest;
- interpolated: the 16 surrounding grid images blended multilinearly in concentric-square
  coordinates (pipeline/gridlookup.py, the blend train uses for its targets at continuous
  directions).

A dataset of listed pairs (a measured BTF) has no grid: there both search the listed training
pairs in the 4-D space of (view, light) square points, nearest taking the nearest pair and
interpolated blending the 16 nearest with Shepard weights (gridlookup.PairLookup).
"""
from __future__ import annotations

import time

import numpy as np

from pipeline.gridlookup import blend_images

BASELINES = {
    "nearest": ("nearest grid image", "nearest"),
    "interpolated": ("grid interpolated in concentric-square coordinates", "linear"),
}


def grid_bytes(dataset) -> int:
    """Bytes of the training BTF a baseline must keep: its P images of R²·3 half floats."""
    return int(dataset.grid_images.shape[0]) * dataset.resolution ** 2 * 3 * 2


def predict(dataset, so: np.ndarray, si: np.ndarray, name: str) -> tuple[np.ndarray, float]:
    """([K, R, R, 3] float32 images at the pairs (so, si), wall seconds of the lookup)."""
    mode = BASELINES[name][1]
    lookup = dataset.lookup()
    t0 = time.perf_counter()
    idx, w = lookup.weights(so, si, mode)
    images = blend_images(dataset.grid_images, idx, w)
    return images, time.perf_counter() - t0
