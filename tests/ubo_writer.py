"""A writer of UBO2014 .btf files for the tests, written from the format's description
(docs/measured.md), independent of the reader in pipeline/formats/ubo2014.py."""
from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np


@dataclass
class BtfSpec:
    view_angles: np.ndarray                 # [V, 2] (θ, φ)
    light_angles: np.ndarray                # [V, 2]: UBO2014 has as many lights as views
    width: int
    height: int
    # Per channel (U [V·L, k], S·Vᵀ [W·H, k]) and the scalar size of its matrices.
    u: list
    svt: list
    scalar: int = 4
    colour_model: int = 0
    version: int = 4
    rotations: np.ndarray | None = None     # [n, 3, 3]; None: no "R" in the signature
    channel_names: tuple = ("R", "G", "B")
    xml: str = "<btf/>"
    texts: tuple = ("measurement", "material", "device")
    light_counts: list | None = field(default=None)   # per view; default all L
    cosine_flag: int = 1                    # version > 1
    rgb_scale: tuple = (1.0, 1.0, 1.0)
    mean: tuple = (0.0, 0.0, 0.0)
    transform: np.ndarray | None = None     # [3, 3], written row by row; None: the identity
    transposed: bool = False                # store U [texels, k] and S·Vᵀ [pairs, k]


def header_bytes(spec: BtfSpec) -> bytes:
    body = struct.pack("<I", spec.version)
    for t in spec.texts:
        body += t.encode("latin-1").ljust(80, b"\0")
    body += struct.pack("<f3f", 0.25, *spec.rgb_scale)
    if spec.version > 1:
        body += struct.pack("<I", spec.cosine_flag)
    if spec.version > 2:
        x = spec.xml.encode()
        body += struct.pack("<I", len(x)) + x
    if spec.version > 3:
        body += struct.pack("<I", len(spec.channel_names))
        for n in spec.channel_names:
            body += struct.pack("<I", len(n)) + n.encode()
    return struct.pack("<I", 4 + len(body)) + body


def btf_bytes(spec: BtfSpec) -> bytes:
    dt = {2: "<f2", 4: "<f4", 8: "<f8"}[spec.scalar]
    out = b"!DFMF08FC" + (b"R" if spec.rotations is not None else b"")
    out += header_bytes(spec)
    n_v, n_l = len(spec.view_angles), len(spec.light_angles)
    out += struct.pack("<I", n_v)
    counts = spec.light_counts or [n_l] * n_v
    for v in range(n_v):
        out += struct.pack("<2f", *spec.view_angles[v]) + struct.pack("<I", counts[v])
        out += np.asarray(spec.light_angles[:counts[v]], "<f4").tobytes()
    out += struct.pack("<II", spec.width, spec.height)
    if spec.rotations is not None:
        out += struct.pack("<I", len(spec.rotations)) + np.asarray(spec.rotations, "<f4").tobytes()
    out += struct.pack("<Ii", 3, spec.colour_model)
    t = np.eye(3) if spec.transform is None else np.asarray(spec.transform)
    out += np.asarray(spec.mean, "<f4").tobytes() + np.asarray(t, "<f4").ravel().tobytes()
    for u, svt in zip(spec.u, spec.svt):
        if spec.transposed:
            u, svt = svt, u
        k = u.shape[1]
        out += struct.pack("<B", spec.scalar) + struct.pack("<III", k, u.shape[0], svt.shape[0])
        out += np.linalg.norm(svt, axis=0).astype(dt).tobytes()
        out += np.ascontiguousarray(u, dt).tobytes() + np.ascontiguousarray(svt, dt).tobytes()
    return out
