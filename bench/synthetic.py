"""Seeded synthetic export folders (random planes and int8 weights with scales calibrated so that
activations spread over the int8 range): fixtures for the infer tests and the benchmark when no
trained export exists yet. Not a model of any material. Also the direction pairs whose mapping
the contract defines explicitly (special_direction_pairs), for the tests and gpu_check."""
from __future__ import annotations

import itertools

from pathlib import Path

import numpy as np

from pipeline.formats.export import FORMAT_VERSION, ROW_SCALES_VERSION, write_export
from pipeline.reference import INPUT_BITS, layer_sizes, qmax_of

SIZES = layer_sizes(32)


def random_export(folder, seed: int = 0, resolution: int = 32, hd_resolution: int = 8,
                  output_space: str = "linear", lift: str = "orthographic", sizes=SIZES,
                  saturate: float = 0.999, format_version: int = FORMAT_VERSION,
                  output_input_bits: int = INPUT_BITS, weight_scale: str | None = None) -> Path:
    """Write an export folder; each layer's input scale is the `saturate` quantile of |input| /
    qmax (127; the output layer's input qmax_of(output_input_bits)) over random samples of the
    planes (so a few values clip, as after real training). Weight scales: max|w| / 127 per output
    row (weight_scale 'row', the default from format 4 on, so that every row dequantizes with
    its own factor) or over the layer ('tensor', the default before). Format 2 carries
    write_export's default synthesis tables."""
    if weight_scale is None:
        weight_scale = "row" if format_version >= ROW_SCALES_VERSION else "tensor"
    rng = np.random.default_rng(seed)
    c = sizes[0] // 3
    plane_u = rng.normal(0.0, 0.5, (c, resolution, resolution)).astype(np.float32)
    plane_h = rng.normal(0.0, 0.5, (c, hd_resolution, hd_resolution)).astype(np.float32)
    plane_d = rng.normal(0.0, 0.5, (c, hd_resolution, hd_resolution)).astype(np.float32)
    weights, s_in, s_w = [], [], []
    n_layers = len(sizes) - 1
    in_bits = [INPUT_BITS] * (n_layers - 1) + [int(output_input_bits)]
    # Calibration inputs: plane values of random texels, ordered [H, U, D] like the features.
    n = 4096
    x = np.concatenate([p.reshape(c, -1)[:, rng.integers(0, p[0].size, n)].T
                        for p in (plane_h, plane_u, plane_d)], axis=1).astype(np.float64)
    for l in range(len(sizes) - 1):
        w_float = rng.normal(0.0, 1.0 / np.sqrt(sizes[l]), (sizes[l + 1], sizes[l]))
        if l == len(sizes) - 2:
            w_float = np.abs(w_float) * 0.5 + w_float * 0.5   # mostly positive outputs
        if weight_scale == "row":
            sw = (np.abs(w_float).max(axis=1) / 127.0).astype(np.float32)     # [out]
        else:
            sw = np.full(sizes[l + 1], np.abs(w_float).max() / 127.0, np.float32)
        w = np.clip(np.rint(w_float / sw[:, None]), -127, 127).astype(np.int8)
        si = np.float32(max(np.quantile(np.abs(x), saturate), 1e-6) / float(qmax_of(in_bits[l])))
        weights.append(w)
        s_in.append(si)
        s_w.append(sw)
        x = np.maximum(x @ (w.astype(np.float64) * sw[:, None]).T, 0.0)
    meta = {"lift": lift, "output_space": output_space, "dataset_hash": f"synthetic-{seed}",
            "config_hash": f"synthetic-{seed}", "resolution": resolution, "synthetic": True}
    write_export(folder, weights, s_in, s_w, plane_u, plane_h, plane_d, meta, format_version,
                 in_bits=in_bits)
    return Path(folder)


# ------------------------------------------------------------------ directions the contract defines
_F32_MAX = float(np.finfo(np.float32).max)

SPECIAL = np.array([
    [0, 0, 1], [0, 0, 0], [np.nan, 0, 1], [0, np.inf, 1], [-np.inf, 0, 0], [1, 0, 0], [-1, 0, 0],
    [0, 1, 0], [0, -1, 1e-7], [1e-30, 0, 0], [1e-40, 1e-40, 0], [1e20, 0, 1], [_F32_MAX, 0, 0],
    [1, 1, 0], [0.6, -0.8, 0], [0, 0, -1], [0.3, 0.4, -0.5], [1, 1, 1], [-1, 1, 1e-3],
], dtype=np.float32)


def special_direction_pairs():
    """(wo, wi) [M, 3] float32: every pair of SPECIAL, then wi = wo, wi = -wo and mirrored
    pairs (wo, wi symmetric about z: h exactly at the pole) of random directions."""
    pairs = list(itertools.product(range(len(SPECIAL)), repeat=2))
    wo = SPECIAL[[a for a, _ in pairs]]
    wi = SPECIAL[[b for _, b in pairs]]
    rng = np.random.default_rng(11)
    r = rng.normal(size=(96, 3)).astype(np.float32)
    r[:, 2] = np.abs(r[:, 2])
    mirror = r * np.array([-1, -1, 1], np.float32)
    return (np.concatenate([wo, r[:32], r[32:64], r[64:]]),
            np.concatenate([wi, r[:32], -r[32:64], mirror[64:]]))
