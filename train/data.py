"""Training samples from the synth packed cache: random (pair, texel) batches of the grid split,
and the held-out pairs used for the PSNR curve, as model inputs (uv, h, d square coords)."""
from __future__ import annotations

import numpy as np
import torch

from pipeline.directions import square_to_hemisphere
from pipeline.reference import network_inputs, texel_uv

from .fastpath import NATIVE, loss_map

# Above this many bytes the grid cache stays memory-mapped instead of being read into RAM
# (the paper profile's 10⁴·800²·3 float16 cache is 38 GB).
RAM_LIMIT_BYTES = 6 << 30


def encode_target(linear: torch.Tensor, output_space: str, loss_space: int = 0) -> torch.Tensor:
    """A linear target in the space the L1 loss is taken in: the model's output space (linear or
    log1p), then the loss's map (fastpath.loss_map; loss_space 0 maps nothing)."""
    if output_space == "log1p":
        y = torch.log1p(linear.clamp_min(0))
    elif output_space == "sqrt":
        y = torch.sqrt(linear.clamp_min(0))
    else:
        y = linear
    return loss_map(y, loss_space)


def decode_target(y: torch.Tensor, output_space: str, loss_space: int = 0) -> torch.Tensor:
    """The inverse of encode_target: a target in the loss's space -> its linear value (>= 0)."""
    from .fastpath import _SLOPE1

    ls = int(loss_space) & 3
    if ls:      # the display map of the linear value, whatever the output space
        y = y.clamp_min(0.0)
        lo = y / 12.92
        mid = ((y.clamp(0.04045, 1.0) + 0.055) / 1.055) ** 2.4
        hi = torch.exp((y.clamp_min(1.0) - 1.0) / _SLOPE1)
        return torch.where(y <= 0.04045, lo, torch.where(y <= 1.0, mid, hi))
    if output_space == "log1p":
        return torch.expm1(y.clamp_min(0.0))
    if output_space == "sqrt":
        return y.clamp_min(0.0) ** 2
    return y.clamp_min(0.0)


# Interpolated targets: each continuous (view, light) pair of a batch serves this many
# neighbouring texels of one row (a batch of 16384 at interp 0.5: 1024 pairs).
INTERP_RUN = 8
# A grid pair whose half-vector lies this close to the normal is an exact mirror pair (on the
# 10×10 grid the next pairs are 4° or more off): with mirror pairs in the dataset, no
# continuous target is blended from one.
MIRROR_ALIAS_DEG = 1.0
MAX_REDRAWS = 8            # rounds in a row that drawing again removes under 5% of the pairs


class TrainSamples:
    """Random (pair, texel) batches. A share `interp` of each batch sits at continuous
    directions, uniform on the view and light squares, with targets blended from the 16 grid
    images around them (pipeline/gridlookup.py; on a dataset of listed pairs, the 16 nearest
    pairs with Shepard weights): the model sees every h and d, not only the training pairs'
    points. The rest are exact training pairs. Targets live in the loss's space
    (encode_target): each cached half value is mapped through one 65536-entry table, and the
    blend is taken there, so a highlight in one corner image counts as the loss sees it. Each
    grid pair's h and d square coordinates are computed once."""

    def __init__(self, dataset, output_space: str, loss_space: int = 0, interp: float = 0.0,
                 mirror_share: float = 0.0, interp_cosine: bool = False, edge_share: float = 0.0,
                 interp_within_ring: bool = False):
        imgs = dataset.grid_images
        p, r = int(imgs.shape[0]), int(imgs.shape[1])
        if imgs.shape[1:] != (r, r, 3):
            raise ValueError(f"{dataset.folder}: grid cache shape {imgs.shape}, expected [P,R,R,3]")
        if not 0.0 <= interp <= 1.0:
            raise ValueError(f"train.interp: {interp} is not in [0, 1]")
        self.n_pairs, self.resolution, self.n_texels = p, r, r * r
        self.lift = dataset.lift
        self.lookup = dataset.lookup()
        self.output_space, self.loss_space, self.interp = output_space, int(loss_space), float(interp)
        self.in_ram = imgs.nbytes <= RAM_LIMIT_BYTES
        # In RAM: one sequential read of the cache (a copy; the memmap is read-only), then
        # random gathers from memory instead of page faults.
        flat = (np.array(imgs, dtype=np.float16, copy=True) if self.in_ram else np.asarray(imgs))
        self.bits = flat.reshape(p * r * r, 3).view(np.uint16)
        halves = torch.from_numpy(np.arange(1 << 16, dtype=np.uint32).astype(np.uint16)
                                  .view(np.float16).astype(np.float32))
        # Non-finite halves stay non-finite (synth never writes them; a corrupted cache must
        # show up as a skipped step, not as a number).
        self.table = encode_target(halves, output_space, self.loss_space).contiguous()
        hs, ds = network_inputs(dataset.grid_wo, dataset.grid_wi, dataset.lift)
        self.hs, self.ds = torch.from_numpy(hs), torch.from_numpy(ds)
        self.uv = torch.from_numpy(texel_uv(r))
        # interp_cosine: a continuous target's linear value is multiplied by cos θi(target)
        # over the blend of its grid pairs' cos θi (with the blend's own weights). The BTF
        # value includes cos θi, so the target interpolates value / cos θi and applies its own
        # cosine: beyond the grid's outer ring, where the blend holds the edge pairs, it falls
        # with cos θi towards the horizon instead of keeping the ring's value (make scene
        # measured the network 3× too bright at lights 75-89° from holding it). Within the
        # ring the ratio is within a few per cent of 1.
        self.interp_cosine = bool(interp_cosine)
        if self.interp_cosine:
            self.grid_cos_i = np.maximum(np.asarray(dataset.grid_wi, np.float64)[:, 2], 1e-6)
        # Near-mirror pairs (the dataset's optional mirror split): a share of each batch at
        # their exact images, and no continuous pair whose blend reads one of the grid's exact
        # mirror pairs (half-vector within MIRROR_ALIAS_DEG of the normal): their images hold
        # a narrow lobe's peak, which the blend would spread over directions the lobe does not
        # reach (make mirror, docs/model.md).
        self.n_mirror, self.mirror_share, self._mirror = self._exact_split(dataset, "mirror",
                                                                          mirror_share)
        if self.n_mirror:
            h = np.asarray(dataset.grid_wo, np.float64) + np.asarray(dataset.grid_wi, np.float64)
            cos_h = h[:, 2] / np.maximum(np.linalg.norm(h, axis=1), 1e-300)
            self.alias = cos_h > np.cos(np.radians(MIRROR_ALIAS_DEG))
        # Pairs beyond the grid's outer ring (the dataset's optional edge split): a share of
        # each batch at their exact images. With interp_within_ring, the continuous pairs are
        # drawn within the ring only (on a concentric grid): beyond it their targets would be
        # the grid extrapolated, which the edge pairs' images replace. Fabric, 64 validation
        # pairs, all / within / beyond: 49.30 / 53.89 / 38.41 without; 3072 edge pairs at 0.15
        # with continuous pairs everywhere 48.41 / 51.14 / 41.96; within the ring only
        # 50.88 / 53.09 / 45.65 (config.yaml).
        self.n_edge, self.edge_share, self._edge = self._exact_split(dataset, "edge", edge_share)
        if self.interp + self.mirror_share + self.edge_share > 1.0:
            raise ValueError(f"train.interp + mirror_share + edge_share = "
                             f"{self.interp + self.mirror_share + self.edge_share:g} is above 1")
        # [lo, hi] of the continuous pairs' four square coordinates (view x, y, light x, y).
        self.square_lo, self.square_hi = np.zeros(4), np.ones(4)
        if interp_within_ring and getattr(dataset, "grid_kind", "concentric") == "concentric":
            so, si = np.asarray(dataset.grid_so), np.asarray(dataset.grid_si)
            self.square_lo = np.concatenate([so.min(0), si.min(0)])
            self.square_hi = np.concatenate([so.max(0), si.max(0)])

    def _exact_split(self, dataset, name: str, share: float):
        """(pairs, share, (half bits [pairs·R·R, 3], hs, ds)) of an optional training split of
        the dataset beside the grid, whose images are sampled exactly; (0, 0.0, None) when the
        dataset has none or the share is 0."""
        images = getattr(dataset, f"{name}_images", None)
        n = int(images.shape[0]) if images is not None and share > 0 else 0
        if not n:
            return 0, 0.0, None
        r = self.resolution
        if images.shape[1:] != (r, r, 3):
            raise ValueError(f"{dataset.folder}: {name} cache shape {images.shape}, "
                             f"expected [pairs,{r},{r},3]")
        bits = np.array(images, dtype=np.float16, copy=True).reshape(-1, 3).view(np.uint16)
        h, d = network_inputs(getattr(dataset, f"{name}_wo"), getattr(dataset, f"{name}_wi"),
                              dataset.lift)
        return n, float(share), (bits, torch.from_numpy(h), torch.from_numpy(d))

    def _exact(self, gen, count: int, n: int, bits, hs, ds):
        """`count` samples at random pairs (of n) and texels of an exact split: (y, uv, hs, ds)."""
        p = torch.randint(n, (count,), generator=gen)
        t = torch.randint(self.n_texels, (count,), generator=gen)
        return (self._grid_targets(p * self.n_texels + t, bits), self.uv.index_select(0, t),
                hs.index_select(0, p), ds.index_select(0, p))

    def _grid_targets(self, flat: torch.Tensor, bits: np.ndarray | None = None) -> torch.Tensor:
        """[m, 3] targets (loss space) of cache rows `flat` (of the grid's cache, or of `bits`)."""
        rows = (self.bits if bits is None else bits)[flat.numpy()]
        return self.table.index_select(0, torch.from_numpy(rows.astype(np.int64)).view(-1)).view(-1, 3)

    def _blend(self, pairs: np.ndarray, weights: np.ndarray, which: torch.Tensor,
               texel: torch.Tensor) -> torch.Tensor:
        """[m, 3] float32: sample i is sum_k weights[j, k] · target(pairs[j, k], texel[i]) with
        j = which[i], summed in k order (natively when the library is built)."""
        lib = NATIVE.load()
        m, k = len(which), pairs.shape[1]
        if lib is not None:
            out = torch.empty(m, 3, dtype=torch.float32)
            pairs = np.ascontiguousarray(pairs, np.int64)
            weights = np.ascontiguousarray(weights, np.float32)
            which, texel = which.contiguous(), texel.contiguous()
            lib.qtp_train_blend_targets(self.bits.ctypes.data, self.n_texels, self.table.data_ptr(),
                                        pairs.ctypes.data, weights.ctypes.data, k,
                                        which.data_ptr(), texel.data_ptr(), m, out.data_ptr())
            return out
        w_all = torch.from_numpy(weights.astype(np.float32)).index_select(0, which)
        flat = torch.from_numpy(pairs).index_select(0, which) * self.n_texels + texel[:, None]
        vals = self._grid_targets(flat.reshape(-1)).view(m, k, 3)
        out = vals[:, 0] * w_all[:, 0, None]
        for j in range(1, k):        # in k order, as the native sum
            out = out + vals[:, j] * w_all[:, j, None]
        return out

    def _continuous(self, gen: torch.Generator, count: int) -> np.ndarray:
        """[count, 4] float64 (so, si) uniform on the two squares (within the grid's outer ring
        with interp_within_ring); with mirror pairs, those
        whose blend reads an exact mirror pair of the grid (weight above 1e-9) are drawn
        again."""
        span = self.square_hi - self.square_lo
        draw = lambda m: self.square_lo + span * torch.rand((m, 4), generator=gen,
                                                            dtype=torch.float64).numpy()
        sq = draw(count)
        if not self.n_mirror or not self.alias.any():
            return sq
        todo, stuck = np.arange(count), 0
        while stuck < MAX_REDRAWS:
            idx, w = self.lookup.weights(sq[todo, :2], sq[todo, 2:], "linear")
            bad = todo[(self.alias[idx] & (w > 1e-9)).any(axis=1)]
            if not bad.size:
                return sq
            sq[bad] = draw(bad.size)
            stuck = stuck + 1 if bad.size >= 0.95 * todo.size else 0
            todo = bad
        # Where (nearly) every pair's blend reads a mirror pair (a tiny grid, all within one
        # cell), the draws are kept once drawing again stops helping, not drawn for ever.
        return sq

    def batch(self, gen: torch.Generator, size: int):
        m = int(round(self.interp * size))
        k = int(round(self.mirror_share * size)) if self.n_mirror else 0
        e = int(round(self.edge_share * size)) if self.n_edge else 0
        g = size - m - k - e
        pair = torch.randint(self.n_pairs, (g,), generator=gen)
        texel = torch.randint(self.n_texels, (g,), generator=gen)
        # An exact sample is a blend of one grid pair with weight 1.
        y = self._blend(pair.numpy()[:, None], np.ones((g, 1), np.float32), torch.arange(g), texel)
        uv, hs, ds = (self.uv.index_select(0, texel), self.hs.index_select(0, pair),
                      self.ds.index_select(0, pair))
        for count, n, split in ((k, self.n_mirror, self._mirror), (e, self.n_edge, self._edge)):
            if count:
                parts = self._exact(gen, count, n, *split)
                y, uv, hs, ds = (torch.cat([a, b]) for a, b in zip((y, uv, hs, ds), parts))
        if m:
            # Each continuous pair serves a run of INTERP_RUN neighbouring texels of one row:
            # their 16 grid values share cache lines, where scattered texels would cost a
            # memory round trip each.
            n_dir = -(-m // INTERP_RUN)
            sq = self._continuous(gen, n_dir)
            start = torch.randint(self.n_texels, (n_dir,), generator=gen)
            which = torch.arange(m) // INTERP_RUN
            r = self.resolution
            row, col = start.index_select(0, which) // r, start.index_select(0, which) % r
            tex_i = row * r + (col + torch.arange(m) % INTERP_RUN) % r
            idx, w = self.lookup.weights(sq[:, :2], sq[:, 2:], "linear")
            wo = square_to_hemisphere(sq[:, :2], self.lift).astype(np.float32)
            wi = square_to_hemisphere(sq[:, 2:], self.lift).astype(np.float32)
            h2, d2 = network_inputs(wo, wi, self.lift)
            yc = self._blend(idx, w, which, tex_i)
            if self.interp_cosine:
                ratio = np.maximum(wi[:, 2].astype(np.float64), 0.0) / np.sum(
                    w * self.grid_cos_i[idx], axis=1)
                f = torch.from_numpy(ratio.astype(np.float32)).index_select(0, which)[:, None]
                lin = decode_target(yc, self.output_space, self.loss_space)
                yc = encode_target(lin * f, self.output_space, self.loss_space)
            y = torch.cat([y, yc])
            uv = torch.cat([uv, self.uv.index_select(0, tex_i)])
            hs = torch.cat([hs, torch.from_numpy(h2).index_select(0, which)])
            ds = torch.cat([ds, torch.from_numpy(d2).index_select(0, which)])
        return uv, hs, ds, y


from .files import GRID_SAMPLE_SEED  # noqa: E402  (which training pairs the "grid" set holds)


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
        self.hs, self.ds = network_inputs(self.wo, self.wi, dataset.lift)
