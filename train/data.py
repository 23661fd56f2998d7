"""Training samples from the synth packed cache: random (pair, texel) batches of the grid split,
and the held-out pairs used for the PSNR curve, as model inputs (uv, h, d square coords)."""
from __future__ import annotations

import numpy as np
import torch

from .model import direction_coords

# Above this many bytes the grid cache stays memory-mapped instead of being read into RAM
# (the paper profile's 10⁴·800²·3 float16 cache is 38 GB).
RAM_LIMIT_BYTES = 6 << 30


def texel_uv(resolution: int) -> np.ndarray:
    """[R·R, 2] float32, row t = y·R + x holds ((x+0.5)/R, (y+0.5)/R)."""
    r = resolution
    c = (np.arange(r, dtype=np.float32) + np.float32(0.5)) / np.float32(r)
    uu, vv = np.meshgrid(c, c, indexing="xy")   # uu[y, x] = c[x], vv[y, x] = c[y]
    return np.stack([uu.reshape(-1), vv.reshape(-1)], axis=1).astype(np.float32)


def encode_target(linear: torch.Tensor, output_space: str) -> torch.Tensor:
    """The space the L1 loss (and the network output) lives in."""
    if output_space == "log1p":
        return torch.log1p(linear.clamp_min(0))
    return linear


class TrainSamples:
    """Random (pair, texel) batches of the grid split. Each pair's h and d square coordinates
    are computed once; a batch gathers them with the texel's uv and the cached value."""

    def __init__(self, dataset, output_space: str):
        imgs = dataset.grid_images
        p, r = int(imgs.shape[0]), int(imgs.shape[1])
        if imgs.shape[1:] != (r, r, 3):
            raise ValueError(f"{dataset.folder}: grid cache shape {imgs.shape}, expected [P,R,R,3]")
        self.n_pairs, self.resolution, self.n_texels = p, r, r * r
        self.output_space = output_space
        self.in_ram = imgs.nbytes <= RAM_LIMIT_BYTES
        # In RAM: one sequential read of the cache (a copy; the memmap is read-only), then
        # random gathers from memory instead of page faults.
        flat = (np.array(imgs, dtype=np.float16, copy=True) if self.in_ram else np.asarray(imgs))
        flat = flat.reshape(p * r * r, 3)
        self.values = torch.from_numpy(flat) if self.in_ram else flat
        hs, ds = direction_coords(dataset.grid_wo, dataset.grid_wi, dataset.lift)
        self.hs, self.ds = torch.from_numpy(hs), torch.from_numpy(ds)
        self.uv = torch.from_numpy(texel_uv(r))

    def batch(self, gen: torch.Generator, size: int):
        pair = torch.randint(self.n_pairs, (size,), generator=gen)
        texel = torch.randint(self.n_texels, (size,), generator=gen)
        flat = pair * self.n_texels + texel
        if self.in_ram:
            y = self.values.index_select(0, flat).float()
        else:
            y = torch.from_numpy(self.values[flat.numpy()].astype(np.float32))
        return (self.uv.index_select(0, texel), self.hs.index_select(0, pair),
                self.ds.index_select(0, pair), encode_target(y, self.output_space))


GRID_SAMPLE_SEED = 20251   # which training pairs the "grid" evaluation set holds


class EvalSet:
    """All texels of `k` pairs of one split, for PSNR: 'validation' (the per-epoch curve and
    every training decision), 'heldout' (the test pairs, reported only) or 'grid' (k training
    pairs drawn with a fixed seed, to show the gap between training and off-grid pairs)."""

    def __init__(self, dataset, split: str, k: int | None = None):
        if split == "grid":
            total = dataset.n_pairs
            k = total if k is None else min(int(k), total)
            rng = np.random.default_rng(GRID_SAMPLE_SEED)
            pick = np.sort(rng.choice(total, size=k, replace=False)) if k < total else np.arange(total)
            images, wo, wi = dataset.grid_images, dataset.grid_wo, dataset.grid_wi
        else:
            images, wo, wi = dataset.split(split)
            k = len(wo) if k is None else min(int(k), len(wo))
            pick = np.arange(k)
        if k < 1:
            raise ValueError(f"{dataset.folder}: no {split} pairs to evaluate on")
        r = dataset.resolution
        self.split, self.k, self.resolution, self.pairs = split, k, r, pick
        self.images = np.asarray(images[pick], dtype=np.float32)                  # [k, R, R, 3]
        self.uv = np.tile(texel_uv(r), (k, 1))                                   # [k·R·R, 2]
        self.wo = np.repeat(np.asarray(wo)[pick], r * r, axis=0)
        self.wi = np.repeat(np.asarray(wi)[pick], r * r, axis=0)
        self.hs, self.ds = direction_coords(self.wo, self.wi, dataset.lift)
