"""The height field's coarse level, shared by the export (which stores it) and the shell tracer
(infer_cuda/shell.py, which walks it): per cell of COARSE × COARSE texels, the largest height
that the bilinear surface over the cell can take."""
from __future__ import annotations

import numpy as np

COARSE = 32          # fine texels per coarse cell side, and the most fine steps in one cell


def coarse_max(height: np.ndarray, cell: int = COARSE) -> np.ndarray:
    """[G, G] float32, G = ceil(R / cell): per cell the largest texel its bilinear surface reads
    (texels cell·i − 1 … cell·(i+1), clamped to the patch)."""
    h = np.asarray(height, np.float32)
    r = h.shape[0]
    if h.shape != (r, r):
        raise ValueError(f"coarse_max: height must be square [R, R], got {h.shape}")
    g = -(-r // cell)
    out = np.empty((g, g), np.float32)
    for i in range(g):
        y0, y1 = max(cell * i - 1, 0), min(cell * (i + 1) + 1, r)
        for j in range(g):
            x0, x1 = max(cell * j - 1, 0), min(cell * (j + 1) + 1, r)
            out[i, j] = h[y0:y1, x0:x1].max()
    return out
