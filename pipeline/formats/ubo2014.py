"""Reader of UBO2014 measured BTF files (.btf, "DFMF" with per-channel SVD), written from the
public description of the format (docs/measured.md). Large files are memory-mapped: opening one
reads its header and directions and maps the matrices; an image is decoded on request.

File layout, all numbers little-endian:

| part        | content                                                                    |
|-------------|----------------------------------------------------------------------------|
| signature   | "!", "DFMF", "08FC", then an optional "R" (rotations present)              |
| header      | u32 size, u32 version, char[80] × 3, f32 pixels per mm, f32[3] RGB scale   |
|             | (264 bytes); version > 1: u32 cosine flag; > 2: u32 length + XML; > 3:      |
|             | u32 channel count, then per channel u32 length + name. size = header bytes |
| directions  | u32 views; per view f32 θ, f32 φ, u32 lights, lights × (f32 θ, f32 φ)      |
| geometry    | u32 width, u32 height; with "R": u32 count, count × f32[3][3] rotations    |
| colour      | u32 components, i32 model (COLOUR_MODELS), f32[3] mean, f32[3][3] transform |
| channel × 3 | u8 scalar size (2 half, 4 float, 8 double), u32 k, u32 rows, u32 columns,  |
|             | k singular values, U [rows][k], S·Vᵀ [columns][k]                           |

rows = views × lights (UBO2014 measures as many views as lights), columns = width × height; the
channel value of (view, light, texel y·W + x) is Σₖ U[view·L + light][k] · SVᵀ[y·W + x][k]. A
file may also store the transposed factorization (rows = width × height, columns = pairs), as
the dataset's own library (btflib, University of Bonn) reads it. The file ends exactly after the
last channel. A direction (θ, φ) is (cos φ sin θ, sin φ sin θ, cos θ) in the sample's frame, +z
its normal, +x along the image's columns and +y along its rows (docs/conventions.md): views are
the project's wo, lights its wi.

The stored channels become linear RGB by the colour model's rule (decode_colour), the rules of
btflib's undecorrelate.m; docs/measured.md says where each of the header's fields is used.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import UserError

MAGIC = b"!DFMF08FC"
HEADER_FIXED = 264             # u32 size, u32 version, 3 × char[80], f32 ppmm, f32[3] rgb
SCALARS = {2: "<f2", 4: "<f4", 8: "<f8"}
# The colour models of btflib's undecorrelate.m that map three channels to linear RGB, and those
# it names but that this reader refuses (with the reason in the message).
COLOUR_MODELS = {0: "RGB", 1: "YUV", 3: "PCA (mean and transform)", 4: "YCoCg",
                 9: "log Y, U, V", 10: "log Y, log U, log V", 11: "log Y, U/Y, V/Y",
                 12: "log RGB"}
REFUSED_MODELS = {2: "CIE Lab (btflib converts it to sRGB-encoded values through an ICC "
                     "transform, not to linear RGB)",
                  5: "spectral", 6: "spectral, linear"}
DRR_EPS = 1e-5                 # btflib's offset of the logarithmic models (drr_eps)
YUV_TO_RGB = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]])
YCOCG_TO_RGB = np.array([[1.0, 1.0, -1.0], [1.0, 0.0, 1.0], [1.0, -1.0, -1.0]])
N_CHANNELS = 3
MAX_COUNT = 1 << 20            # views, lights, k, rotations: far above any real file
TEXEL_CACHE = 2 << 30          # bytes of float64 texel factors kept between decodes


class BtfFormatError(UserError, ValueError):
    """A .btf file that does not follow the format; the message names the byte offset and field."""


@dataclass
class Channel:
    scalar: str                # numpy dtype of the matrices ("<f2", "<f4", "<f8")
    k: int
    rows: int
    cols: int
    singular: np.ndarray       # [k]
    u: np.ndarray              # [rows, k], memory-mapped
    svt: np.ndarray            # [cols, k], memory-mapped


@dataclass
class UboBtf:
    path: Path
    rotations_present: bool
    version: int
    header_size: int
    fields: tuple[str, str, str]          # the three char[80] texts, NULs stripped
    pixels_per_mm: float
    rgb_scale: np.ndarray                 # f32[3]
    cosine_flag: int | None               # version > 1
    xml: str | None                       # version > 2
    channel_names: list[str] | None       # version > 3
    view_angles: np.ndarray               # [V, 2] (θ, φ) radians, float32
    light_angles: np.ndarray              # [L, 2] (θ, φ), the first view's list
    width: int
    height: int
    rotations: np.ndarray | None          # [count, 3, 3] float32
    components: int                       # the file's component count (each channel has its k)
    colour_model: int
    mean: np.ndarray                      # f32[3], used by colour model 3
    transform: np.ndarray                 # f32[3, 3] as stored, row-major; used by model 3
    channels: list[Channel] = field(repr=False)
    transposed: bool = False              # U holds the texels and S·Vᵀ the pairs
    _texels64: dict = field(default_factory=dict, repr=False, compare=False)

    def _factors(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        """(pair factor [pairs, k] as stored, texel factor [texels, k] float64) of channel c.
        The texel factor is converted once and kept while all three fit in TEXEL_CACHE bytes
        (an importer decodes it once per chunk otherwise: 160,000 × k values at 400²)."""
        ch = self.channels[c]
        pairs, texels = (ch.svt, ch.u) if self.transposed else (ch.u, ch.svt)
        if c in self._texels64:
            return pairs, self._texels64[c]
        t = np.asarray(texels, np.float64)
        if 3 * t.nbytes <= TEXEL_CACHE:
            self._texels64[c] = t
        return pairs, t

    @property
    def colour_name(self) -> str:
        return COLOUR_MODELS[self.colour_model]

    @property
    def cosine_included(self) -> bool:
        """Whether the values include cos θi: the header's cosine flag (version > 1); a version-1
        header has none, and btflib reads that as 0 (not included)."""
        return bool(self.cosine_flag)

    def unused_colour_fields(self) -> list[str]:
        """The colour mean and transform when they hold something other than 0 and the identity
        but the colour model does not use them (only model 3 does, as in btflib)."""
        if self.colour_model == 3:
            return []
        out = []
        if np.any(self.mean != 0):
            out.append(f"colour mean {_vec(self.mean)}")
        if not np.array_equal(self.transform, np.eye(3, dtype=np.float32)):
            out.append(f"colour transform {_vec(self.transform.ravel())}")
        return out

    @property
    def n_views(self) -> int:
        return len(self.view_angles)

    @property
    def n_lights(self) -> int:
        return len(self.light_angles)

    def view_directions(self) -> np.ndarray:
        """[V, 3] float64 unit vectors towards the viewer (the project's wo)."""
        return angles_to_directions(self.view_angles)

    def light_directions(self) -> np.ndarray:
        """[L, 3] float64 unit vectors towards the light (the project's wi)."""
        return angles_to_directions(self.light_angles)

    @property
    def n_pairs(self) -> int:
        return self.n_views * self.n_lights

    def pair_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """(wo, wi) [V·L, 3] of every pair, pair k = view·L + light (the measured-source
        interface shared with exr_folder.ExrFolderBtf)."""
        v, l = np.divmod(np.arange(self.n_pairs), self.n_lights)
        return self.view_directions()[v], self.light_directions()[l]

    def pair_image(self, k: int) -> np.ndarray:
        view, light = divmod(int(k), self.n_lights)
        return self.image(view, light)

    def pair_images(self, ks) -> np.ndarray:
        """[m, H, W, 3] float32 linear RGB of pairs ks (k = view·L + light), decoded together:
        one matrix product per channel, U[ks] · (S·Vᵀ)ᵀ in float64 (what an importer streams
        through; one pair at a time would read all of S·Vᵀ per image)."""
        ks = np.asarray(ks, np.int64).reshape(-1)
        if ks.size and (ks.min() < 0 or ks.max() >= self.n_pairs):
            raise IndexError(f"{self.path}: pair index outside 0 … {self.n_pairs - 1}")
        planes = np.empty((N_CHANNELS, len(ks), self.height * self.width), np.float64)
        for c in range(N_CHANNELS):
            pairs, texels = self._factors(c)
            np.matmul(np.asarray(pairs[ks], np.float64), texels.T, out=planes[c])
        if self.colour_model == 0:           # as stored: one interleaving copy to float32
            rgb = np.empty((len(ks), self.height * self.width, N_CHANNELS), np.float32)
            for c in range(N_CHANNELS):
                rgb[:, :, c] = planes[c]
        else:
            rgb = self.decode(np.moveaxis(planes, 0, -1)).astype(np.float32)
        return rgb.reshape(len(ks), self.height, self.width, N_CHANNELS)

    def decode(self, channels: np.ndarray) -> np.ndarray:
        """Stored channels [..., 3] -> linear RGB float64, by this file's colour model."""
        return decode_colour(channels, self.colour_model, self.mean, self.transform)

    def channel_values(self, view: int, light: int) -> np.ndarray:
        """[H, W, 3] float64: the three stored channels of one (view, light) pair, before the
        colour model."""
        if not (0 <= view < self.n_views and 0 <= light < self.n_lights):
            raise IndexError(f"{self.path}: pair (view {view}, light {light}) outside "
                             f"{self.n_views} × {self.n_lights}")
        row = view * self.n_lights + light
        out = np.empty((self.height * self.width, N_CHANNELS), np.float64)
        for c in range(N_CHANNELS):
            pairs, texels = self._factors(c)
            out[:, c] = texels @ np.asarray(pairs[row], np.float64)
        return out.reshape(self.height, self.width, N_CHANNELS)

    def image(self, view: int, light: int) -> np.ndarray:
        """[H, W, 3] float32 linear RGB of one (view, light) pair (row y, column x)."""
        return self.decode(self.channel_values(view, light)).astype(np.float32)


def angles_to_directions(angles) -> np.ndarray:
    a = np.asarray(angles, np.float64)
    t, p = a[..., 0], a[..., 1]
    return np.stack([np.cos(p) * np.sin(t), np.sin(p) * np.sin(t), np.cos(t)], axis=-1)


def _vec(a) -> str:
    return "(" + ", ".join(f"{float(x):.6g}" for x in np.ravel(a)) + ")"


def decode_colour(c: np.ndarray, model: int, mean=None, transform=None) -> np.ndarray:
    """Stored channels [..., 3] -> linear RGB (float64), by the rules of btflib's
    undecorrelate.m, with ε = 10⁻⁵ and M the YUV -> RGB matrix (R = Y + 1.13983 V,
    G = Y − 0.39465 U − 0.5806 V, B = Y + 2.03211 U):

    - 0 RGB: as stored;                   1 YUV: M·c;       4 YCoCg: R = Y + Co − Cg, G = Y + Cg,
      B = Y − Co − Cg;
    - 3 PCA: rgb = c·T + mean, T the stored 3×3 (row-major), c a row vector;
    - 9: Y = exp(c0) − ε, then M;         10: Y as 9, U = sign(c1)·ε·exp(|c1|), V likewise, then M;
    - 11: Y = exp(c0) − ε, U = c1·(Y + ε), V = c2·(Y + ε), then M;
    - 12: exp(c) − ε per channel.

    No value is clamped (btflib clamps none; the importer clamps below 0)."""
    c = np.asarray(c, np.float64)
    if model not in COLOUR_MODELS:
        why = REFUSED_MODELS.get(model, "unknown")
        raise ValueError(f"colour model {model} ({why}) cannot be decoded to linear RGB")
    if model == 0:
        return c
    if model == 3:
        t = np.asarray(transform, np.float64).reshape(3, 3)
        return c @ t + np.asarray(mean, np.float64).reshape(3)
    if model == 4:
        return c @ YCOCG_TO_RGB.T
    if model == 12:
        return np.exp(c) - DRR_EPS
    if model == 1:
        return c @ YUV_TO_RGB.T
    yuv = np.empty_like(c)
    yuv[..., 0] = np.exp(c[..., 0]) - DRR_EPS
    if model == 9:
        yuv[..., 1:] = c[..., 1:]
    elif model == 10:
        yuv[..., 1:] = np.sign(c[..., 1:]) * np.exp(np.abs(c[..., 1:]) + np.log(DRR_EPS))
    else:                                                       # 11
        yuv[..., 1:] = c[..., 1:] * (yuv[..., :1] + DRR_EPS)
    return yuv @ YUV_TO_RGB.T


class _Cursor:
    """Reads little-endian fields of a memory-mapped file, naming offset and field on failure."""

    def __init__(self, path: Path, data: np.ndarray):
        self.path, self.data, self.pos = path, data, 0

    def fail(self, what: str, problem: str, at: int | None = None):
        raise BtfFormatError(f"{self.path}: byte {self.pos if at is None else at}: {what}: {problem}")

    def take(self, n: int, what: str) -> np.ndarray:
        if n < 0 or self.pos + n > len(self.data):
            self.fail(what, f"truncated: needs {n} bytes, the file has {len(self.data) - self.pos} left")
        b = self.data[self.pos:self.pos + n]
        self.pos += n
        return b

    def u8(self, what: str) -> int:
        return int(self.take(1, what)[0])

    def u32(self, what: str) -> int:
        return int(self.take(4, what).view("<u4")[0])

    def f32(self, n: int, what: str) -> np.ndarray:
        return np.array(self.take(4 * n, what).view("<f4"), np.float32)

    def count(self, what: str, limit: int = MAX_COUNT, minimum: int = 1) -> int:
        at = self.pos
        n = self.u32(what)
        if not minimum <= n <= limit:
            self.fail(what, f"{n} is outside [{minimum}, {limit}]", at)
        return n

    def text(self, n: int, what: str) -> str:
        return bytes(self.take(n, what)).split(b"\0", 1)[0].decode("latin-1")

    def matrix(self, dtype: str, shape: tuple, what: str) -> np.ndarray:
        size = np.dtype(dtype).itemsize * math.prod(shape)
        b = self.take(size, what)
        return b.view(dtype).reshape(shape)


def read(path) -> UboBtf:
    """Open a UBO2014 .btf file: header, directions and geometry read, matrices memory-mapped.
    Raises BtfFormatError naming the byte offset and the field for every deviation from the
    format (signature, sizes, truncation, extra bytes, an unknown colour model or scalar)."""
    path = Path(path)
    try:
        data = np.memmap(path, dtype=np.uint8, mode="r")
    except (OSError, ValueError) as e:
        raise BtfFormatError(f"{path}: cannot open: {e}") from None
    c = _Cursor(path, data)
    if len(data) < len(MAGIC) or bytes(data[:len(MAGIC)]) != MAGIC:
        c.fail("signature", f"expected {MAGIC!r}, found {bytes(data[:len(MAGIC)])!r}", 0)
    c.pos = len(MAGIC)
    rotations_present = len(data) > c.pos and data[c.pos] == ord("R")
    if rotations_present:
        c.pos += 1

    start = c.pos
    size = c.u32("header size")
    version = c.u32("header version")
    if not 1 <= version <= 4:
        c.fail("header version", f"{version} is not one of 1, 2, 3, 4", c.pos - 4)
    fields = tuple(c.text(80, f"header text {i}") for i in range(3))
    ppmm = float(c.f32(1, "pixels per mm")[0])
    rgb = c.f32(3, "RGB scale")
    cosine = xml = names = None
    if version > 1:
        cosine = c.u32("cosine flag")
    if version > 2:
        n = c.count("XML length", limit=1 << 26, minimum=0)
        xml = c.text(n, "XML")
    if version > 3:
        at = c.pos
        k = c.count("channel count", limit=64)
        names = [c.text(c.count(f"channel {i} name length", limit=4096, minimum=0), f"channel {i} name")
                 for i in range(k)]
        if k != N_CHANNELS:
            c.fail("channel count", f"{k} channels ({', '.join(names)}): only 3-channel (RGB) "
                   f"BTFs can be imported; a multispectral BTF needs its spectra turned into RGB "
                   f"first", at)
    if size != c.pos - start:
        c.fail("header size", f"says {size} bytes, the header has {c.pos - start}", start)

    n_views = c.count("view count")
    views = np.empty((n_views, 2), np.float32)
    lights = None
    for v in range(n_views):
        views[v] = c.f32(2, f"view {v} angles")
        at = c.pos
        n_l = c.count(f"view {v} light count")
        ang = c.f32(2 * n_l, f"view {v} light angles").reshape(n_l, 2)
        if lights is None:
            lights = ang
        elif n_l != len(lights):
            c.fail(f"view {v} light count", f"{n_l}, view 0 has {len(lights)}", at)

    width = c.count("width", limit=1 << 16)
    height = c.count("height", limit=1 << 16)
    rotations = None
    if rotations_present:
        n_rot = c.count("rotation count", minimum=0)
        rotations = c.f32(9 * n_rot, "rotations").reshape(n_rot, 3, 3)

    components = c.u32("components")
    at = c.pos
    model = int(c.take(4, "colour model").view("<i4")[0])
    if model not in COLOUR_MODELS:
        known = ", ".join(f"{k} {v.split(' (')[0]}" for k, v in COLOUR_MODELS.items())
        why = (f"{model} ({REFUSED_MODELS[model]}) is not supported" if model in REFUSED_MODELS
               else f"{model} is unknown")
        c.fail("colour model", f"{why} (supported: {known})", at)
    mean = c.f32(3, "colour mean")
    transform = c.f32(9, "colour transform").reshape(3, 3)
    bad = [n for n, a in (("colour mean", mean), ("colour transform", transform))
           if not np.all(np.isfinite(a))]
    if bad:
        c.fail(bad[0], "holds a value that is not finite", c.pos - 48)

    channels = []
    rows_want, cols_want = n_views * len(lights), width * height
    transposed = None
    for ch in range(N_CHANNELS):
        at = c.pos
        scalar = c.u8(f"channel {ch} scalar size")
        if scalar not in SCALARS:
            c.fail(f"channel {ch} scalar size", f"{scalar} is not 2 (half), 4 (float) or 8 (double)", at)
        dt = SCALARS[scalar]
        k = c.count(f"channel {ch} components")
        at = c.pos
        rows = c.u32(f"channel {ch} rows")
        if n_views != len(lights):
            c.fail("view count", f"{n_views} views and {len(lights)} lights: UBO2014 has as many of each", at)
        flipped = rows == cols_want and rows != rows_want
        if rows != rows_want and not flipped:
            c.fail(f"channel {ch} rows", f"{rows}, expected lights² = {rows_want} (or width × "
                   f"height = {cols_want} for the transposed factorization)", at)
        if transposed is not None and flipped != transposed:
            c.fail(f"channel {ch} rows", f"{rows}: channel 0 is stored "
                   f"{'transposed' if transposed else 'with the pairs as rows'}", at)
        transposed = flipped
        at = c.pos
        cols = c.u32(f"channel {ch} columns")
        want = rows_want if flipped else cols_want
        if cols != want:
            c.fail(f"channel {ch} columns", f"{cols}, expected "
                   f"{'lights²' if flipped else 'width × height'} = {want}", at)
        s = c.matrix(dt, (k,), f"channel {ch} singular values")
        u = c.matrix(dt, (rows, k), f"channel {ch} U")
        svt = c.matrix(dt, (cols, k), f"channel {ch} S·Vᵀ")
        channels.append(Channel(dt, k, rows, cols, np.asarray(s), u, svt))
    if c.pos != len(data):
        c.fail("end of file", f"{len(data) - c.pos} extra bytes after the last channel")
    return UboBtf(path, rotations_present, version, size, fields, ppmm, rgb, cosine, xml, names, views,
                  lights, width, height, rotations, components, model, mean, transform, channels,
                  bool(transposed))
