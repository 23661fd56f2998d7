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
| colour      | u32 components, u32 model (0 RGB, 11 log-YUV), f32[3] mean, f32[9] transform|
| channel × 3 | u8 scalar size (2 half, 4 float, 8 double), u32 k, u32 rows, u32 columns,  |
|             | k singular values, U [rows][k], S·Vᵀ [columns][k]                           |

rows = views × lights (UBO2014 measures as many views as lights), columns = width × height; the
channel value of (view, light, texel y·W + x) is Σₖ U[view·L + light][k] · SVᵀ[y·W + x][k]. The
file ends exactly after the last channel. A direction (θ, φ) is (cos φ sin θ, sin φ sin θ, cos θ)
in the sample's frame, +z its normal: views are the project's wo, lights its wi.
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
COLOUR_MODELS = {0: "rgb", 11: "log_yuv"}
N_CHANNELS = 3
MAX_COUNT = 1 << 20            # views, lights, k, rotations: far above any real file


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
    components: int
    colour_model: int
    mean: np.ndarray                      # f32[3]
    transform: np.ndarray                 # f32[9]
    channels: list[Channel] = field(repr=False)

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
        out = np.empty((len(ks), self.height * self.width, N_CHANNELS), np.float64)
        for c, ch in enumerate(self.channels):
            out[:, :, c] = np.asarray(ch.u[ks], np.float64) @ np.asarray(ch.svt, np.float64).T
        rgb = decode_colour(out, self.colour_model).astype(np.float32)
        return rgb.reshape(len(ks), self.height, self.width, N_CHANNELS)

    def channel_values(self, view: int, light: int) -> np.ndarray:
        """[H, W, 3] float64: the three stored channels of one (view, light) pair, before the
        colour model."""
        if not (0 <= view < self.n_views and 0 <= light < self.n_lights):
            raise IndexError(f"{self.path}: pair (view {view}, light {light}) outside "
                             f"{self.n_views} × {self.n_lights}")
        row = view * self.n_lights + light
        out = np.empty((self.height * self.width, N_CHANNELS), np.float64)
        for c, ch in enumerate(self.channels):
            out[:, c] = np.asarray(ch.svt, np.float64) @ np.asarray(ch.u[row], np.float64)
        return out.reshape(self.height, self.width, N_CHANNELS)

    def image(self, view: int, light: int) -> np.ndarray:
        """[H, W, 3] float32 linear RGB of one (view, light) pair (row y, column x)."""
        return decode_colour(self.channel_values(view, light), self.colour_model).astype(np.float32)


def angles_to_directions(angles) -> np.ndarray:
    a = np.asarray(angles, np.float64)
    t, p = a[..., 0], a[..., 1]
    return np.stack([np.cos(p) * np.sin(t), np.sin(p) * np.sin(t), np.cos(t)], axis=-1)


def decode_colour(c: np.ndarray, model: int) -> np.ndarray:
    """Stored channels [..., 3] -> RGB: model 0 as they are; model 11 (log-YUV) Y = exp(c0) −
    1e-5, U = c1·Y + 1e-5, V = c2·Y + 1e-5, R = Y + 1.13983 V, G = Y − 0.39465 U − 0.5806 V,
    B = Y + 2.03211 U, clamped to [0, 1]."""
    c = np.asarray(c, np.float64)
    if model == 0:
        return c
    if model != 11:
        raise ValueError(f"colour model {model} is not one of {sorted(COLOUR_MODELS)}")
    y = np.exp(c[..., 0]) - 1e-5
    u = c[..., 1] * y + 1e-5
    v = c[..., 2] * y + 1e-5
    rgb = np.stack([y + 1.13983 * v, y - 0.39465 * u - 0.5806 * v, y + 2.03211 * u], axis=-1)
    return np.clip(rgb, 0.0, 1.0)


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
        return self.take(4 * n, what).view("<f4").astype(np.float32)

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
        k = c.count("channel count", limit=64)
        names = [c.text(c.count(f"channel {i} name length", limit=4096, minimum=0), f"channel {i} name")
                 for i in range(k)]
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

    components = c.u32("colour components")
    at = c.pos
    model = c.u32("colour model")
    if model not in COLOUR_MODELS:
        c.fail("colour model", f"{model} is unknown (known: 0 RGB, 11 log-YUV)", at)
    mean = c.f32(3, "colour mean")
    transform = c.f32(9, "colour transform")

    channels = []
    rows_want, cols_want = n_views * len(lights), width * height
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
        if rows != rows_want:
            c.fail(f"channel {ch} rows", f"{rows}, expected lights² = {rows_want}", at)
        at = c.pos
        cols = c.u32(f"channel {ch} columns")
        if cols != cols_want:
            c.fail(f"channel {ch} columns", f"{cols}, expected width × height = {cols_want}", at)
        s = c.matrix(dt, (k,), f"channel {ch} singular values")
        u = c.matrix(dt, (rows, k), f"channel {ch} U")
        svt = c.matrix(dt, (cols, k), f"channel {ch} S·Vᵀ")
        channels.append(Channel(dt, k, rows, cols, np.asarray(s), u, svt))
    if c.pos != len(data):
        c.fail("end of file", f"{len(data) - c.pos} extra bytes after the last channel")
    return UboBtf(path, rotations_present, version, size, fields, ppmm, rgb, cosine, xml, names, views,
                  lights, width, height, rotations, components, model, mean, transform, channels)
