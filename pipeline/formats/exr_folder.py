"""A measured (or externally rendered) BTF as a folder of EXR images with a listing of each
image's view and light directions (docs/measured.md): the second source of measured data beside
UBO2014 files (pipeline/formats/ubo2014.py), with the same interface of pairs.

The listing is `pairs.csv` or `pairs.json` in the folder (or a path given). Each entry names an
EXR file, relative to the folder, and its directions in one of two forms:

- vectors: `wo_x, wo_y, wo_z, wi_x, wi_y, wi_z` (normalized here);
- angles in radians: `view_theta, view_phi, light_theta, light_phi`, a direction (θ, φ) being
  (cos φ sin θ, sin φ sin θ, cos θ) as in UBO2014.

CSV: a header row with `file` and the columns of one form. JSON: {"pairs": [{"file": ..., "wo":
[x, y, z], "wi": [x, y, z]} or {"file": ..., "view": [θ, φ], "light": [θ, φ]}, ...]}. wo points
to the viewer, wi to the light, +z is the normal; both must lie above the horizon (z > 0).
Images are linear RGB, all of one size; row 0 is the project's smallest v.

Each image's header is honoured or refused (read_image): channels R, G, B (or one layer's
`name.R`, `name.G`, `name.B`, or a single `Y` for grey), an alpha `A` that must be 1 everywhere
(EXR colour is premultiplied by it), full-resolution channels only, and the `chromaticities`
attribute: primaries other than Rec. 709 / sRGB (the project's linear RGB) are converted through
CIE XYZ, with a Bradford adaptation when the white point is not D65.
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import UserError

LISTINGS = ("pairs.csv", "pairs.json")
# Rec. 709 / sRGB primaries and D65 white (x, y): the project's linear RGB, and OpenEXR's default
# when a file has no chromaticities attribute.
REC709 = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)
BRADFORD = np.array([[0.8951, 0.2664, -0.1614], [-0.7502, 1.7135, 0.0367],
                     [0.0389, -0.0685, 1.0296]])
VECTOR_COLUMNS = ("wo_x", "wo_y", "wo_z", "wi_x", "wi_y", "wi_z")
ANGLE_COLUMNS = ("view_theta", "view_phi", "light_theta", "light_phi")


class ListingError(UserError, ValueError):
    """A listing or image of an EXR folder that cannot be used; the message names the file and
    the entry."""


@dataclass
class ExrFolderBtf:
    folder: Path
    listing: Path
    files: list[str]
    wo: np.ndarray          # [P, 3] float64 unit vectors towards the viewer
    wi: np.ndarray          # [P, 3] towards the light
    height: int
    width: int

    @property
    def n_pairs(self) -> int:
        return len(self.files)

    def pair_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """(wo, wi) [P, 3] of every pair, in the listing's order (the measured-source interface
        shared with ubo2014.UboBtf)."""
        return self.wo, self.wi

    def pair_image(self, k: int) -> np.ndarray:
        return self.image(k)

    def pair_images(self, ks) -> np.ndarray:
        """[m, H, W, 3] float32 of pairs ks, one file each."""
        ks = np.asarray(ks, np.int64).reshape(-1)
        out = np.empty((len(ks), self.height, self.width, 3), np.float32)
        for j, k in enumerate(ks):
            out[j] = self.image(int(k))
        return out

    def image(self, k: int) -> np.ndarray:
        """[H, W, 3] float32 linear RGB (Rec. 709 primaries) of pair k."""
        path = self.folder / self.files[k]
        img = read_image(path)
        if img.shape != (self.height, self.width, 3):
            raise ListingError(f"{path}: image of {img.shape[1]}×{img.shape[0]}, the folder's first is "
                               f"{self.width}×{self.height}")
        if not np.isfinite(img).all():
            raise ListingError(f"{path}: {int((~np.isfinite(img)).sum())} non-finite values")
        return img


def _angles(t, p) -> np.ndarray:
    return np.array([np.cos(p) * np.sin(t), np.sin(p) * np.sin(t), np.cos(t)], np.float64)


def _direction(v, where: str) -> np.ndarray:
    v = np.asarray(v, np.float64)
    n = float(np.linalg.norm(v)) if np.isfinite(v).all() else float("nan")
    if not np.isfinite(n) or n == 0:
        raise ListingError(f"{where}: not a direction: {v.tolist()}")
    v = v / n
    if v[2] <= 0:
        raise ListingError(f"{where}: below the horizon (z = {v[2]:.4g}; +z is the normal)")
    return v


def _entries_csv(path: Path):
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise ListingError(f"{path}: cannot read: {e}") from None
    if not rows:
        raise ListingError(f"{path}: empty")
    head = [h.strip() for h in rows[0]]
    out = []
    for i, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        if len(row) != len(head):
            raise ListingError(f"{path}: line {i}: {len(row)} fields, the header has {len(head)}")
        out.append((f"{path}: line {i}", dict(zip(head, (c.strip() for c in row)))))
    return out, head


def _entries_json(path: Path):
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ListingError(f"{path}: cannot read: {e}") from None
    pairs = doc.get("pairs") if isinstance(doc, dict) else None
    if not isinstance(pairs, list):
        raise ListingError(f"{path}: expected {{\"pairs\": [...]}}")
    out = []
    for i, e in enumerate(pairs):
        if not isinstance(e, dict):
            raise ListingError(f"{path}: pairs[{i}]: expected an object")
        flat = {"file": e.get("file")}
        for key, cols in (("wo", VECTOR_COLUMNS[:3]), ("wi", VECTOR_COLUMNS[3:]),
                          ("view", ANGLE_COLUMNS[:2]), ("light", ANGLE_COLUMNS[2:])):
            if key in e:
                v = e[key]
                if not isinstance(v, list) or len(v) != len(cols):
                    raise ListingError(f"{path}: pairs[{i}].{key}: expected {len(cols)} numbers")
                flat.update(zip(cols, v))
        out.append((f"{path}: pairs[{i}]", flat))
    return out, None


def read(folder, listing=None) -> ExrFolderBtf:
    """The pairs of an EXR folder; the listing is checked whole, and the first image read for
    the size. Raises ListingError naming the file and the entry."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ListingError(f"{folder}: not a folder")
    if listing is None:
        found = [folder / n for n in LISTINGS if (folder / n).is_file()]
        if len(found) != 1:
            raise ListingError(f"{folder}: expected one listing, {' or '.join(LISTINGS)}; found "
                               f"{len(found)}")
        listing = found[0]
    listing = Path(listing)
    entries, head = _entries_csv(listing) if listing.suffix == ".csv" else _entries_json(listing)
    if head is not None:
        if "file" not in head:
            raise ListingError(f"{listing}: the header has no 'file' column")
        extra = set(head) - {"file", *VECTOR_COLUMNS, *ANGLE_COLUMNS}
        if extra:
            raise ListingError(f"{listing}: unknown columns {sorted(extra)} (known: file, "
                               f"{', '.join(VECTOR_COLUMNS)} or {', '.join(ANGLE_COLUMNS)})")
    if not entries:
        raise ListingError(f"{listing}: no pairs")
    files, wo, wi, seen = [], [], [], {}
    for where, e in entries:
        f = e.get("file")
        if not isinstance(f, str) or not f:
            raise ListingError(f"{where}: no file")
        has_vec = all(c in e and e[c] not in ("", None) for c in VECTOR_COLUMNS)
        has_ang = all(c in e and e[c] not in ("", None) for c in ANGLE_COLUMNS)
        if has_vec == has_ang:
            raise ListingError(f"{where}: give either {', '.join(VECTOR_COLUMNS)} or "
                               f"{', '.join(ANGLE_COLUMNS)}" + (", not both" if has_vec else ""))
        try:
            nums = [float(e[c]) for c in (VECTOR_COLUMNS if has_vec else ANGLE_COLUMNS)]
        except (TypeError, ValueError):
            raise ListingError(f"{where}: a direction value is not a number") from None
        if has_vec:
            o, i = _direction(nums[:3], f"{where}: wo"), _direction(nums[3:], f"{where}: wi")
        else:
            o = _direction(_angles(nums[0], nums[1]), f"{where}: view")
            i = _direction(_angles(nums[2], nums[3]), f"{where}: light")
        if not (folder / f).is_file():
            raise ListingError(f"{where}: {folder / f}: EXR file not found")
        key = (tuple(np.round(o, 9)), tuple(np.round(i, 9)))
        if key in seen:
            raise ListingError(f"{where}: the same (view, light) pair as {seen[key]}")
        seen[key] = where
        files.append(f)
        wo.append(o)
        wi.append(i)
    out = ExrFolderBtf(folder, listing, files, np.array(wo), np.array(wi), 0, 0)
    first = read_image(folder / files[0])
    out.height, out.width = first.shape[:2]
    return out


# ---------------------------------------------------------------------------------------------
# One image and its header

def _xyz_matrix(c) -> np.ndarray:
    """RGB -> XYZ of primaries and white c = (rx, ry, gx, gy, bx, by, wx, wy) (white Y = 1)."""
    c = np.asarray(c, np.float64)
    xyz = lambda x, y: np.array([x / y, 1.0, (1.0 - x - y) / y])
    prim = np.stack([xyz(c[0], c[1]), xyz(c[2], c[3]), xyz(c[4], c[5])], axis=1)
    return prim * np.linalg.solve(prim, xyz(c[6], c[7]))


def rgb_conversion(chroma) -> np.ndarray | None:
    """The 3×3 matrix M with rec709 = M · rgb for an image of chromaticities `chroma`; None when
    they are Rec. 709 with D65 (to the precision of a float32 attribute)."""
    chroma = np.asarray(chroma, np.float64)
    if np.allclose(chroma, REC709, atol=5e-4):
        return None
    m = _xyz_matrix(chroma)
    w_src = m @ np.ones(3)
    target = _xyz_matrix(REC709)
    w_dst = target @ np.ones(3)
    if not np.allclose(w_src, w_dst, atol=1e-4):
        cone = (BRADFORD @ w_dst) / (BRADFORD @ w_src)
        m = np.linalg.solve(BRADFORD, cone[:, None] * BRADFORD) @ m
    return np.linalg.solve(target, m)


def _colour_channels(names: list[str], path: Path) -> tuple[list[str], str | None]:
    """(the three channel names read as R, G, B, the alpha's name or None); refuses the rest."""
    names = sorted(names)
    layers = {}
    for n in names:
        layer, _, base = n.rpartition(".")
        layers.setdefault(layer, {})[base] = n
    if len(layers) > 1:
        raise ListingError(f"{path}: channels {', '.join(names)}: several layers "
                           f"({', '.join(sorted(k or '(none)' for k in layers))}); a measured "
                           f"image has one RGB layer")
    (layer, chans), = layers.items()
    extra = sorted(set(chans) - {"R", "G", "B", "A", "Y"})
    if extra or ("Y" in chans and set(chans) & {"R", "G", "B"}):
        bad = extra or ["Y"]
        raise ListingError(f"{path}: channel {chans.get(bad[0], bad[0])!r}: not a colour channel "
                           f"this importer reads (R, G, B and an alpha A, or Y alone for grey); "
                           f"the file has {', '.join(names)}")
    if "Y" in chans:
        rgb = [chans["Y"]] * 3
    elif {"R", "G", "B"} <= set(chans):
        rgb = [chans["R"], chans["G"], chans["B"]]
    else:
        raise ListingError(f"{path}: channels {', '.join(names)}: R, G and B are needed "
                           f"(or Y alone for grey)")
    return rgb, chans.get("A")


def read_image(path) -> np.ndarray:
    """[H, W, 3] float32 linear RGB with Rec. 709 primaries of one EXR of a measured folder, its
    header honoured or refused (module doc); ListingError names the file and the attribute."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise ListingError(f"{path}: EXR file not found")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            # (the header's values are gone once the file is closed: copy what is used)
            header = f.header()
            chroma = header.get("chromaticities")
            chroma = None if chroma is None else tuple(chroma)
            sampling = [(c.name, c.xSampling, c.ySampling) for c in header.get("channels", [])]
            planes = {n: np.asarray(c.pixels, np.float32) for n, c in f.channels().items()}
    except Exception as e:  # OpenEXR raises plain exceptions for truncated/corrupt files
        raise ListingError(f"{path}: cannot read EXR ({e})") from None
    for name, xs, ys in sampling:
        if xs != 1 or ys != 1:
            raise ListingError(f"{path}: channel {name!r}: subsampled ({xs}×{ys}); only "
                               f"full-resolution channels can be read")
    rgb, alpha = _colour_channels(list(planes), path)
    img = np.stack([planes[n] for n in rgb], axis=-1)
    if alpha is not None:
        a = planes[alpha]
        below = int(np.count_nonzero(a != 1.0))
        if below:
            raise ListingError(f"{path}: channel {alpha!r}: {below} pixels have an alpha other "
                               f"than 1; EXR colour is premultiplied by alpha, so such pixels are "
                               f"not the sample's values (crop to where it is 1, or drop the "
                               f"channel)")
    if chroma is not None:
        chroma = np.asarray(chroma, np.float64).reshape(-1)
        if chroma.size != 8 or not np.all(np.isfinite(chroma)) or np.any(chroma[1:6:2] == 0) \
                or chroma[7] <= 0:
            raise ListingError(f"{path}: attribute 'chromaticities': {chroma.tolist()} are not "
                               f"8 finite values with every y ≠ 0 and the white's y > 0")
        m = rgb_conversion(chroma)
        if m is not None:
            img = (img.astype(np.float64) @ m.T).astype(np.float32)
    return img
