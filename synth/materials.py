"""Material generators: seeded, periodic (tileable) maps for Mitsuba's `principled` BSDF.

A generator turns (seed, resolution R, params) into `Maps` sampled at texel centres
u = ((x+0.5)/R, (y+0.5)/R), array index [y, x]. Heights are in tile units (the tile is the unit
square of the reference plane z = 0). Every random pattern is built from integer frequencies or
from feature points with periodic distances, so the maps tile seamlessly at any R.
"""
from __future__ import annotations

import contextvars

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from pipeline.config import GENERATORS, REPO_ROOT, ConfigError

BSDF_MODELS = ("principled", "diffuse", "conductor")
# conductor: GGX microfacet metal with a complex IOR (eta + i k per RGB channel) and the roughness
# map (alpha = roughness²); its default is gold. Both renderers have this model exactly
# (Mitsuba's roughconductor, Cycles' Metallic BSDF with physical conductor Fresnel).
GOLD_ETA = (0.143, 0.374, 1.442)
GOLD_K = (3.983, 2.385, 1.603)
# Scalar lobes of Mitsuba's principled BSDF that a material may set (all default to 0 there).
PRINCIPLED_SCALARS = ("sheen", "sheen_tint", "clearcoat", "clearcoat_gloss", "spec_tint")
MIN_ROUGHNESS = 0.05  # keeps GGX peaks (f·cos up to ~1/(pi·alpha²)) inside the half-float range


@dataclass
class Maps:
    """What the renderer needs. base_color [R,R,3], roughness/metallic [R,R], height [R,R] or
    None (flat), all float32; specular is one value because Mitsuba's principled takes a float."""

    base_color: np.ndarray
    roughness: np.ndarray
    metallic: np.ndarray
    specular: float = 0.5
    height: np.ndarray | None = None
    bsdf: str = "principled"
    scalars: dict = field(default_factory=dict)

    @property
    def resolution(self) -> int:
        return int(self.base_color.shape[0])

    @property
    def flat(self) -> bool:
        # A constant non-zero height still shifts hits by parallax, so only zero counts as flat.
        return self.height is None or not np.any(self.height)

    def check(self, where: str) -> "Maps":
        r = self.resolution
        shapes = {"base_color": (r, r, 3), "roughness": (r, r), "metallic": (r, r)}
        if self.height is not None:
            shapes["height"] = (r, r)
        for name, shape in shapes.items():
            a = getattr(self, name)
            if a.shape != shape:
                raise ConfigError(f"{where}: map {name} has shape {a.shape}, expected {shape}")
            if not np.all(np.isfinite(a)):
                raise ConfigError(f"{where}: map {name} has non-finite values")
            setattr(self, name, np.ascontiguousarray(a, dtype=np.float32))
        for name in ("base_color", "metallic"):
            setattr(self, name, np.clip(getattr(self, name), 0.0, 1.0).astype(np.float32))
        self.roughness = np.clip(self.roughness, MIN_ROUGHNESS, 1.0).astype(np.float32)
        if self.bsdf not in BSDF_MODELS:
            raise ConfigError(f"{where}.bsdf: {self.bsdf!r} is not one of {', '.join(BSDF_MODELS)}")
        return self


# ---------------------------------------------------------------------------------------------
# Periodic building blocks

def texel_centres(r: int) -> np.ndarray:
    return (np.arange(r, dtype=np.float64) + 0.5) / r


# The surface a generator fills spans this many exemplar periods along each side (generate's
# `periods`): counts per tile are multiplied by it and noise keeps its band per period.
_PERIODS = contextvars.ContextVar("periods", default=1)


def fourier_noise(rng: np.random.Generator, r: int, kmax: int, beta: float = 1.0) -> np.ndarray:
    """Zero-mean, unit-variance periodic noise: a sum of cosines with integer frequency vectors
    0 < |k| <= kmax, amplitude |k|^-beta, random phase. The coefficients depend on the seed only,
    not on R, so the pattern is the same at every resolution. Returns float64 [R, R] ([y, x]).
    Over a surface of P periods (generate's `periods`), the frequencies are those with
    1 <= |k|/P <= kmax per period, every integer vector over the surface: the same band, with
    no repetition at the period."""
    big = _PERIODS.get()
    k = np.arange(-kmax * big, kmax * big + 1)
    kx, ky = np.meshgrid(k, k, indexing="xy")           # [ky, kx]
    amp = rng.random(kx.shape) * 0.5 + 0.75
    phase = rng.random(kx.shape) * 2 * np.pi
    norm = np.hypot(kx, ky)
    if big > 1:
        norm = norm / big
        keep = (norm >= 1) & (norm <= kmax)
    else:
        keep = (norm > 0) & (norm <= kmax)
    a = np.where(keep, amp * np.where(keep, norm, 1.0) ** -beta, 0.0)
    coef = a * np.exp(1j * phase)                        # [ky, kx]
    x = texel_centres(r)
    ex = np.exp(2j * np.pi * np.outer(k, x))             # [kx, x]
    ey = np.exp(2j * np.pi * np.outer(x, k))             # [y, ky]
    f = np.real(ey @ coef @ ex)
    return f / np.sqrt(np.sum(a * a) / 2.0)


def cells(rng: np.random.Generator, r: int, per_axis: int, jitter: float = 0.9):
    """Periodic Worley cells from a jittered per_axis² grid of feature points: distances to the
    nearest and second nearest point (F1, F2, in tile units) and the nearest point's index."""
    from scipy.spatial import cKDTree

    g = (np.arange(per_axis) + 0.5) / per_axis
    base = np.stack(np.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)
    pts = np.mod(base + (rng.random(base.shape) - 0.5) * (jitter / per_axis), 1.0)
    x = texel_centres(r)
    q = np.stack(np.meshgrid(x, x, indexing="xy"), -1).reshape(-1, 2)
    tree = cKDTree(pts, boxsize=1.0)
    d, i = tree.query(q, k=2)
    return d[:, 0].reshape(r, r), d[:, 1].reshape(r, r), i[:, 0].reshape(r, r), len(pts)


def smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


# ---------------------------------------------------------------------------------------------
# Generators. Each takes (rng, R, params) with params already merged over its DEFAULTS.

def _colour(p: Mapping, key: str) -> np.ndarray:
    c = np.asarray(p[key], dtype=np.float64)
    if c.shape != (3,):
        raise ConfigError(f"params.{key}: expected an RGB triple, got {p[key]!r}")
    return c


class Leather:
    """Leather: cellular bumps separated by creases, medium gloss.

    | param      | default             | meaning                                   |
    |------------|---------------------|-------------------------------------------|
    | cells      | 9                   | feature points per axis                   |
    | amplitude  | 0.008               | bump height (tile units)                  |
    | crease     | 0.25                | crease width, fraction of a cell          |
    | color      | [0.20, 0.085, 0.04] | base colour (linear)                      |
    | roughness  | 0.45                | mean roughness                            |
    | specular   | 0.5                 | principled specular                       |
    """

    DEFAULTS = {"cells": 9, "amplitude": 0.008, "crease": 0.25, "color": [0.20, 0.085, 0.04],
                "roughness": 0.45, "specular": 0.5}

    def __call__(self, rng, r, p):
        f1, f2, idx, n = cells(rng, r, int(p["cells"]))
        cell = 1.0 / int(p["cells"])
        edge = smoothstep(0.0, float(p["crease"]) * cell, f2 - f1)   # 0 in creases, 1 on bumps
        bump = np.sqrt(np.clip(1.0 - (f1 / cell) ** 2, 0.0, 1.0))
        pores = fourier_noise(rng, r, 24, 0.5)
        height = float(p["amplitude"]) * (0.65 * edge + 0.35 * bump * edge + 0.03 * pores)
        tone = 1.0 + 0.15 * fourier_noise(rng, r, 6, 1.0) + 0.1 * (rng.random(n)[idx] - 0.5)
        base = _colour(p, "color")[None, None, :] * (tone * (0.55 + 0.45 * edge))[..., None]
        rough = float(p["roughness"]) + 0.08 * fourier_noise(rng, r, 12) + 0.2 * (1 - edge)
        return Maps(base, rough, np.zeros((r, r)), float(p["specular"]), height)


class Fabric:
    """Woven fabric: plain weave of warp (along y) and weft (along x) threads, matte with sheen.

    | param      | default             | meaning                                   |
    |------------|---------------------|-------------------------------------------|
    | threads    | 12                  | threads per tile in each direction        |
    | amplitude  | 0.01                | thread height (tile units)                |
    | warp_color | [0.08, 0.12, 0.35]  | base colour of warp threads               |
    | weft_color | [0.45, 0.40, 0.30]  | base colour of weft threads               |
    | roughness  | 0.75                | roughness                                 |
    | sheen      | 0.6                 | principled sheen                          |
    """

    DEFAULTS = {"threads": 12, "amplitude": 0.01, "warp_color": [0.08, 0.12, 0.35],
                "weft_color": [0.45, 0.40, 0.30], "roughness": 0.75, "sheen": 0.6}

    def __call__(self, rng, r, p):
        t = int(p["threads"])
        x = texel_centres(r) * t
        gx, gy = np.meshgrid(x, x, indexing="xy")
        ix, iy = np.floor(gx), np.floor(gy)
        fx, fy = gx - ix, gy - iy
        over = np.where((ix + iy) % 2 == 0, 1.0, -1.0)       # +1: warp on top in this cell

        def profile(f):  # round thread cross-section with a small gap
            return np.sqrt(np.clip(1.0 - ((f - 0.5) / 0.45) ** 2, 0.0, 1.0))

        # Along its length a thread rises where it is on top and dips where it passes under;
        # sin(pi f) is 0 at the cell borders, so neighbouring cells join continuously.
        warp = profile(fx) * (0.5 + 0.5 * over * np.sin(np.pi * fy))
        weft = profile(fy) * (0.5 - 0.5 * over * np.sin(np.pi * fx))
        fibre = fourier_noise(rng, r, 32, 0.3)
        height = float(p["amplitude"]) * (np.maximum(warp, weft) + 0.03 * fibre)
        on_warp = (warp >= weft)[..., None]
        base = np.where(on_warp, _colour(p, "warp_color"), _colour(p, "weft_color"))
        base = base * (0.5 + 0.5 * np.maximum(warp, weft))[..., None] * (1 + 0.1 * fibre[..., None])
        rough = np.full((r, r), float(p["roughness"])) + 0.05 * fibre
        return Maps(base, rough, np.zeros((r, r)), 0.5, height,
                    scalars={"sheen": float(p["sheen"])})


class Tiles:
    """Ceramic tiles: glossy glazed tiles separated by rough grout grooves (self-shadowing,
    parallax).

    | param      | default             | meaning                                   |
    |------------|---------------------|-------------------------------------------|
    | tiles      | 4                   | tiles per axis                            |
    | grout      | 0.08                | grout width, fraction of a tile           |
    | bevel      | 0.04                | rounded edge width, fraction of a tile    |
    | depth      | 0.02                | groove depth (tile units)                 |
    | color      | [0.55, 0.62, 0.70]  | mean glaze colour                         |
    | grout_color| [0.30, 0.29, 0.27]  | grout colour                              |
    | roughness  | 0.12                | glaze roughness (grout: 0.9)              |
    """

    DEFAULTS = {"tiles": 4, "grout": 0.08, "bevel": 0.04, "depth": 0.02,
                "color": [0.55, 0.62, 0.70], "grout_color": [0.30, 0.29, 0.27], "roughness": 0.12}

    def __call__(self, rng, r, p):
        n = int(p["tiles"])
        x = texel_centres(r) * n
        gx, gy = np.meshgrid(x, x, indexing="xy")
        fx, fy = gx - np.floor(gx), gy - np.floor(gy)
        edge = np.minimum(np.minimum(fx, 1 - fx), np.minimum(fy, 1 - fy))   # tile units / n
        half_grout = float(p["grout"]) / 2
        top = smoothstep(half_grout, half_grout + float(p["bevel"]), edge)   # 0 grout, 1 tile top
        noise = fourier_noise(rng, r, 16, 0.8)
        height = float(p["depth"]) * (top + 0.01 * noise)
        tile_id = (np.floor(gy) * n + np.floor(gx)).astype(int)
        tint = 1.0 + 0.25 * (rng.random((n * n, 3)) - 0.5)
        glaze = _colour(p, "color")[None, None, :] * tint[tile_id] * (1 + 0.04 * noise[..., None])
        grout = _colour(p, "grout_color")[None, None, :] * (1 + 0.1 * noise[..., None])
        w = top[..., None]
        base = w * glaze + (1 - w) * grout
        rough = top * float(p["roughness"]) + (1 - top) * 0.9
        return Maps(base, rough, np.zeros((r, r)), 0.5, height)


class Metal:
    """Hammered metal: dimpled, metallic, low roughness (highlights far above 1).

    | param      | default             | meaning                                   |
    |------------|---------------------|-------------------------------------------|
    | dimples    | 7                   | dimples per axis                          |
    | amplitude  | 0.004               | dimple depth (tile units)                 |
    | color      | [0.95, 0.64, 0.54]  | base colour (copper)                      |
    | roughness  | 0.1                 | mean roughness                            |
    """

    DEFAULTS = {"dimples": 7, "amplitude": 0.004, "color": [0.95, 0.64, 0.54], "roughness": 0.1}

    def __call__(self, rng, r, p):
        f1, f2, idx, n = cells(rng, r, int(p["dimples"]), jitter=0.7)
        cell = 1.0 / int(p["dimples"])
        height = float(p["amplitude"]) * np.clip((f1 / cell) ** 2, 0.0, 1.0)
        grain = fourier_noise(rng, r, 20, 0.7)
        base = _colour(p, "color")[None, None, :] * (1 + 0.03 * grain[..., None])
        rough = float(p["roughness"]) + 0.02 * grain + 0.03 * (rng.random(n)[idx] - 0.5)
        return Maps(base, rough, np.ones((r, r)), 0.5, height)


class Flat:
    """Flat SVBRDF without height: painted patches with gold inlays (metallic) on a plane.

    | param      | default             | meaning                                   |
    |------------|---------------------|-------------------------------------------|
    | scale      | 5                   | largest frequency of the patch pattern    |
    | paint      | [0.60, 0.12, 0.10]  | paint colour                              |
    | inlay      | [1.00, 0.78, 0.34]  | metal colour                              |
    | coverage   | 0.3                 | fraction of metal                         |
    | roughness  | 0.35                | paint roughness (metal: 0.6 of it)        |
    """

    DEFAULTS = {"scale": 5, "paint": [0.60, 0.12, 0.10], "inlay": [1.00, 0.78, 0.34],
                "coverage": 0.3, "roughness": 0.35}

    def __call__(self, rng, r, p):
        pattern = fourier_noise(rng, r, int(p["scale"]), 1.0)
        detail = fourier_noise(rng, r, 24, 0.5)
        cut = np.quantile(pattern, 1 - float(p["coverage"])) if r > 1 else 0.0
        metal = smoothstep(cut - 0.05, cut + 0.05, pattern)
        w = metal[..., None]
        paint = _colour(p, "paint") * (1 + 0.15 * detail[..., None])
        base = (1 - w) * paint + w * _colour(p, "inlay")
        rough = float(p["roughness"]) * (1 - 0.4 * metal) + 0.05 * detail
        return Maps(base, rough, metal, 0.5, None)


class Image:
    """Maps read from image files (EXR, PNG, anything OpenImageIO opens). Paths are relative to
    the repository root unless absolute. Images of another size than R are resampled
    (periodic bilinear).

    | param            | default | meaning                                                 |
    |------------------|---------|---------------------------------------------------------|
    | base_color       | —       | RGB image (required)                                    |
    | srgb             | auto    | decode base_color from sRGB: auto (8/16-bit files), true, false |
    | roughness        | 0.5     | image (first channel) or a number                       |
    | metallic         | 0.0     | image (first channel) or a number                       |
    | specular         | 0.5     | number                                                  |
    | height           | null    | image (first channel, 0..1) or null for a flat material |
    | height_amplitude | 0.01    | height of value 1 (tile units)                          |
    """

    DEFAULTS = {"base_color": None, "srgb": "auto", "roughness": 0.5, "metallic": 0.0,
                "specular": 0.5, "height": None, "height_amplitude": 0.01}

    def files(self, p: Mapping) -> list[Path]:
        return [_resolve(p[k]) for k in ("base_color", "roughness", "metallic", "height")
                if isinstance(p.get(k), str)]

    def __call__(self, rng, r, p):
        if not isinstance(p["base_color"], str):
            raise ConfigError("params.base_color: the image generator needs an image path")
        base, integer = _read_image(_resolve(p["base_color"]), r, "params.base_color")
        srgb = p["srgb"]
        if srgb not in ("auto", True, False):
            raise ConfigError(f"params.srgb: {srgb!r} is not one of auto, true, false")
        if srgb is True or (srgb == "auto" and integer):
            base = np.where(base <= 0.04045, base / 12.92, ((base + 0.055) / 1.055) ** 2.4)
        if base.shape[2] == 1:
            base = np.repeat(base, 3, axis=2)
        base = base[..., :3]

        def scalar_map(key):
            v = p[key]
            if isinstance(v, str):
                return _read_image(_resolve(v), r, f"params.{key}")[0][..., 0]
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                return np.full((r, r), float(v))
            raise ConfigError(f"params.{key}: expected an image path or a number, got {v!r}")

        height = None
        if p["height"] is not None:
            height = scalar_map("height") * float(p["height_amplitude"])
        return Maps(base, scalar_map("roughness"), scalar_map("metallic"), float(p["specular"]),
                    height)


def _resolve(path: str) -> Path:
    p = Path(path)
    return p if p.is_absolute() else REPO_ROOT / p


def _read_image(path: Path, r: int, key: str):
    """Float64 [R, R, C] ([y, x]: row 0 is v smallest, the file's first scanline) and whether
    the file stores integers (then it is display-encoded)."""
    import OpenImageIO as oiio

    if not path.is_file():
        raise ConfigError(f"{key}: image file {path} not found")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ConfigError(f"{key}: cannot open {path} ({oiio.geterror()})")
    try:
        spec = inp.spec()
        pixels = inp.read_image(0, 0, 0, spec.nchannels, "float")
        integer = spec.format.basetype in (oiio.UINT8, oiio.UINT16, oiio.INT8, oiio.INT16)
    finally:
        inp.close()
    if pixels is None:
        raise ConfigError(f"{key}: cannot read pixels of {path}")
    img = np.asarray(pixels, dtype=np.float64).reshape(spec.height, spec.width, spec.nchannels)
    if img.shape[:2] != (r, r):
        img = _resample_periodic(img, r)
    return img, integer


def _resample_periodic(img: np.ndarray, r: int) -> np.ndarray:
    """Bilinear resampling at the new texel centres with wrap-around (the maps tile)."""
    h, w = img.shape[:2]
    x = texel_centres(r)

    def axis(n):
        t = x * n - 0.5
        i0 = np.floor(t).astype(int)
        return np.mod(i0, n), np.mod(i0 + 1, n), t - i0

    y0, y1, fy = axis(h)
    x0, x1, fx = axis(w)
    top = img[y0][:, x0] * (1 - fx)[None, :, None] + img[y0][:, x1] * fx[None, :, None]
    bot = img[y1][:, x0] * (1 - fx)[None, :, None] + img[y1][:, x1] * fx[None, :, None]
    return top * (1 - fy)[:, None, None] + bot * fy[:, None, None]


class Measured:
    """A measured (or externally rendered) BTF: imported by synth/importer.py, not rendered.
    Its params are the importer's (IMPORT_PARAMS there); it has no maps."""

    @property
    def DEFAULTS(self):
        from .importer import IMPORT_PARAMS
        return IMPORT_PARAMS

    def files(self, p: Mapping) -> list[Path]:
        from .importer import source_files
        return source_files(p)

    def __call__(self, rng, r, p):
        raise ConfigError("generator 'measured': a measured BTF is imported, it has no maps to "
                          "render")


REGISTRY: dict[str, Callable] = {"leather": Leather(), "fabric": Fabric(), "tiles": Tiles(),
                                 "metal": Metal(), "flat": Flat(), "image": Image(),
                                 "measured": Measured()}
assert tuple(REGISTRY) == GENERATORS, "synth.materials must register exactly pipeline's GENERATORS"

# Keys every generator accepts besides its own table.
COMMON_PARAMS = {"bsdf": "principled", **{k: None for k in PRINCIPLED_SCALARS},
                 "eta": None, "k": None}


# The range of every numeric parameter, checked when the material is read (a value outside it
# used to be clipped or to overflow silently: roughness 2 rendered as 1, roughness 0 and 1e-6
# alike as MIN_ROUGHNESS, amplitude 1e30 a height of 1e30). Heights are in tile units; colour
# triples are linear RGB in [0, 1]; counts are integers (docs/formats.md, Materials).
PARAM_RANGES = {
    "roughness": (MIN_ROUGHNESS, 1.0), "specular": (0.0, 1.0), "metallic": (0.0, 1.0),
    "sheen": (0.0, 1.0), "sheen_tint": (0.0, 1.0), "clearcoat": (0.0, 1.0),
    "clearcoat_gloss": (0.0, 1.0), "spec_tint": (0.0, 1.0),
    "amplitude": (0.0, 0.25), "depth": (0.0, 0.25), "crease": (0.0, 1.0), "grout": (0.0, 0.5),
    "bevel": (0.0, 0.5), "coverage": (0.0, 1.0),
    "cells": (1, 64), "threads": (1, 64), "tiles": (1, 64), "dimples": (1, 64), "scale": (1, 64),
    "color": (0.0, 1.0), "warp_color": (0.0, 1.0), "weft_color": (0.0, 1.0), "grout_color": (0.0, 1.0),
    "paint": (0.0, 1.0), "inlay": (0.0, 1.0), "eta": (0.01, 100.0), "k": (0.0, 100.0),
}
_INTEGER_PARAMS = ("cells", "threads", "tiles", "dimples", "scale")


def _check_ranges(where: str, params: dict) -> None:
    """Numbers (and number triples) of known parameters inside PARAM_RANGES; an image path
    (the image generator's maps) is the generator's to check."""
    for key, value in params.items():
        if key not in PARAM_RANGES or value is None or isinstance(value, bool):
            continue
        if isinstance(value, str):   # a number given on the command line ("1e30"), or an image path
            try:
                value = float(value)
            except ValueError:
                continue
        lo, hi = PARAM_RANGES[key]
        values = list(value) if isinstance(value, (list, tuple)) else [value]
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"{where}.{key}: expected a number, got {v!r}")
            if key in _INTEGER_PARAMS and float(v) != int(v):
                raise ConfigError(f"{where}.{key}: expected a whole number, got {v!r}")
            if not lo <= v <= hi:
                raise ConfigError(f"{where}.{key}: {v!r} is out of range; allowed [{lo}, {hi}]")


def input_files(material) -> list[Path]:
    """Image files a material reads (they decide the synth stage's staleness)."""
    gen = REGISTRY[material.generator]
    return gen.files(_merged(material, gen)) if hasattr(gen, "files") else []


def _merged(material, gen) -> dict[str, Any]:
    where = f"materials.{material.name}.params"
    params = dict(material.params)
    # A measured BTF has no BSDF: only the importer's own keys.
    allowed = dict(gen.DEFAULTS) if material.generator == "measured" \
        else {**COMMON_PARAMS, **gen.DEFAULTS}
    for k in params:
        if k not in allowed:
            raise ConfigError(f"{where}.{k}: unknown parameter of generator "
                              f"{material.generator!r}; allowed: {', '.join(allowed)}")
    if material.generator != "measured":
        _check_ranges(where, params)
    return {**allowed, **params}


# Per generator, the parameters that count features per tile (scaled by generate's `periods`).
PER_TILE_COUNTS = {"leather": ("cells",), "fabric": ("threads",), "tiles": ("tiles",),
                   "metal": ("dimples",), "flat": ()}


def generate(material, resolution: int, height_scale: float = 1.0, periods: int = 1) -> Maps:
    """Maps of a MaterialConfig at R = resolution; heights are multiplied by height_scale.

    periods > 1: the same procedural material over a surface of periods × periods exemplar
    periods, generated as a whole (never repeating at the period): R texels per period (the
    maps are periods·R square), every per-tile count multiplied by periods, the noise's band per
    period kept, heights divided by periods (the surface is one unit wide, so the relief keeps
    its proportions), a different draw of the same process. Only procedural generators have it."""
    where = f"materials.{material.name}.params"
    gen = REGISTRY[material.generator]
    periods = int(periods)
    if periods > 1 and material.generator not in PER_TILE_COUNTS:
        raise ConfigError(f"materials.{material.name}: generator {material.generator!r} is not "
                          f"procedural; it has no surface larger than its exemplar")
    p = _merged(material, gen)
    if periods > 1:
        p = dict(p)
        for key in PER_TILE_COUNTS[material.generator]:
            p[key] = int(p[key]) * periods
        height_scale = float(height_scale) / periods
    rng = np.random.default_rng(int(material.seed))
    token = _PERIODS.set(max(periods, 1))
    try:
        maps = gen(rng, int(resolution) * max(periods, 1), p)
    except (TypeError, ValueError, KeyError) as e:
        raise ConfigError(f"{where}: bad parameter for generator "
                          f"{material.generator!r} ({e})") from None
    finally:
        _PERIODS.reset(token)
    maps.bsdf = p["bsdf"]
    for k in PRINCIPLED_SCALARS:
        if p[k] is not None:
            maps.scalars[k] = float(p[k])
    if maps.bsdf == "conductor":
        for k, default in (("eta", GOLD_ETA), ("k", GOLD_K)):
            v = default if p[k] is None else p[k]
            if not (isinstance(v, (list, tuple)) and len(v) == 3
                    and all(isinstance(x, (int, float)) and not isinstance(x, bool) and x >= 0
                            for x in v)):
                raise ConfigError(f"{where}.{k}: expected three numbers >= 0 (RGB), got {v!r}")
            maps.scalars[k] = tuple(float(x) for x in v)
    elif p["eta"] is not None or p["k"] is not None:
        raise ConfigError(f"{where}: eta and k are parameters of bsdf conductor, not {maps.bsdf!r}")
    if maps.height is not None:
        maps.height = maps.height * float(height_scale)
        if height_scale == 0:
            maps.height = None
    return maps.check(where)
