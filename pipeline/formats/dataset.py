"""The BTF dataset on disk: file layout, checksummed writes, packed float16 caches and
`load(folder)` for the stages that read it.

The training pairs ("grid" in the manifest) are of one of two kinds: "concentric", synth's
n×n × n×n grid of concentric-square directions, or "pairs", an arbitrary list of (wo, wi)
(a measured BTF imported by synth/importer.py, docs/measured.md). An imported dataset keeps
its images in the caches alone (no EXRs): the manifest's sha256 of each cache is its check.

Layout of build/<profile>/<material>/synth/ (R = resolution, n = n_dirs, K = held-out pairs):

| file                          | content                                                          |
|-------------------------------|------------------------------------------------------------------|
| grid/view_{io:04d}.exr        | half RGB, zip, [n²·R, R]: row ii·R + y of pair io·n² + ii         |
| heldout/pair_{k:04d}.exr      | half RGB, zip, [R, R]: held-out test pair k (reported only)      |
| validation/pair_{k:04d}.exr   | half RGB, zip, [R, R]: validation pair k (training decisions)    |
| mirror/pair_{k:04d}.exr       | half RGB, zip, [R, R]: near-mirror training pair k (optional)    |
| edge/pair_{k:04d}.exr         | half RGB, zip, [R, R]: beyond-the-ring training pair k (optional)|
| maps/{name}.exr               | float RGB material maps (grey maps repeated in R, G, B)          |
| cache_grid.f16.npy            | float16 [n⁴, R, R, 3], cache[p, y, x] = grid pair p              |
| cache_heldout.f16.npy         | float16 [K, R, R, 3]                                             |
| cache_validation.f16.npy      | float16 [V, R, R, 3]                                             |
| cache_mirror.f16.npy          | float16 [M, R, R, 3] (with the mirror split)                     |
| cache_edge.f16.npy            | float16 [E, R, R, 3] (with the edge split)                       |
| manifest.json                 | directions, resolution, versions, config hash, sha256 per file  |
| .journal/*.json               | sha256 and render key of each finished EXR (resume)              |

Texel (x, y) is u = ((x+0.5)/R, (y+0.5)/R); values are linear RGB BTF (f·cos θi, unit irradiance).
A cache is rebuilt whenever the checksums of the EXRs it packs change (its record holds their
digest); the EXRs are the source of truth, the cache is their exact float16 copy.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.directions import LIFTS
from pipeline.errors import UserError
from pipeline.io import (atomic_path, canonical_json, read_exr, read_json, sha256_bytes,
                         sha256_file, write_exr, write_json_atomic)

FORMAT = "btf-synth"
VERSION = 3          # 2: the validation split; 3: grid.kind, "concentric" or "pairs"
VERSIONS = (2, 3)    # what load() reads (2 is always concentric)
GRID_KINDS = ("concentric", "pairs")
MANIFEST = "manifest.json"
JOURNAL = ".journal"
CACHE_GRID = "cache_grid.f16.npy"
# Off-grid splits, each rendered from its own seed: "heldout" holds the test pairs (only ever
# reported), "validation" the pairs every choice during or about training is made on.
OFF_GRID_SPLITS = ("heldout", "validation")
# Optional training splits beside the grid: "mirror" holds pairs near the mirror configuration
# (synth.mirror_pairs), where the grid's spacing cannot resolve a narrow specular lobe; "edge"
# pairs beyond the grid's outer ring (synth.edge_pairs), where the grid only extrapolates.
TRAIN_SPLITS = ("mirror", "edge")


def cache_file(split: str) -> str:
    return f"cache_{split}.f16.npy"


CACHE_HELDOUT = cache_file("heldout")
CACHE_VALIDATION = cache_file("validation")
HALF_MAX = 65504.0  # largest finite float16; brighter samples are clamped to it


class DatasetError(UserError, ValueError):
    """A dataset folder or file that cannot be used; the message names the file."""


def grid_file(io: int) -> str:
    return f"grid/view_{io:04d}.exr"


def split_file(split: str, k: int) -> str:
    return f"{split}/pair_{k:04d}.exr"


def heldout_file(k: int) -> str:
    return split_file("heldout", k)


def _journal_path(folder: Path, rel: str) -> Path:
    return folder / JOURNAL / (rel.replace("/", "__") + ".json")


def to_half_range(images: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Non-finite samples become 0 and samples above the float16 range are clamped; returns the
    cleaned float32 images and how many of each were changed (the caller reports them)."""
    out = np.array(images, np.float32)                  # a copy, changed in place below
    finite = np.isfinite(out)
    bad = out.size - int(np.count_nonzero(finite))
    if bad:
        out[~finite] = 0.0
    over = int(np.count_nonzero(out > HALF_MAX))
    np.clip(out, 0.0, HALF_MAX, out=out)
    return out, bad, over


def write_images(folder: Path, rel: str, images: np.ndarray, key: str) -> str:
    """Write images [L, R, R, 3] stacked vertically as one half EXR, then its journal record
    (sha256 + render key). Both atomic: a kill leaves either no file or a complete one, and a
    file without a matching record is rendered again."""
    path = folder / rel
    stack = np.ascontiguousarray(images.reshape(-1, images.shape[-2], 3))
    write_exr(path, stack, half=True)
    digest = sha256_file(path)
    write_json_atomic(_journal_path(folder, rel), {"file": rel, "sha256": digest, "key": key,
                                                   "size": path.stat().st_size})
    return digest


def forget(folder: Path, rel: str) -> None:
    """Drop the journal record of a file that is no longer part of the dataset."""
    _journal_path(folder, rel).unlink(missing_ok=True)


def check_file(folder: Path, rel: str, key: str) -> tuple[bool, str]:
    """(True, sha256) when `rel` is complete and unchanged since it was rendered under `key`;
    else (False, reason) with the reason to print."""
    path = folder / rel
    if not path.is_file():
        return False, "missing"
    jp = _journal_path(folder, rel)
    try:
        rec = read_json(jp)
    except (FileNotFoundError, ValueError):
        return False, f"{path}: no checksum record ({jp.name}); rendering it again"
    if rec.get("key") != key:
        return False, (f"{path}: rendered under another config, variant, code or input image; "
                       f"rendering it again")
    digest = sha256_file(path)
    if digest != rec.get("sha256"):
        return False, (f"{path}: checksum mismatch (corrupt or truncated: sha256 {digest[:12]}…, "
                       f"expected {str(rec.get('sha256'))[:12]}…); rendering it again")
    return True, digest


def sources_digest(checksums: dict[str, str]) -> str:
    return sha256_bytes(canonical_json(checksums).encode())


def cache_record(folder: Path, name: str) -> dict | None:
    try:
        return read_json(folder / (name + ".json"))
    except (FileNotFoundError, ValueError):
        return None


def build_cache(folder: Path, name: str, files: list[str], checksums: dict[str, str],
                shape: tuple[int, ...], log=None) -> dict:
    """Pack the EXRs `files` (in order; each holds shape[0] // len(files) images) into
    folder/name as float16 [P, R, R, 3], unless its record already matches their checksums and
    the cache itself is intact. Returns the record {sources, sha256, shape}."""
    src = sources_digest({f: checksums[f] for f in files})
    path = folder / name
    rec = cache_record(folder, name)
    if rec and rec.get("sources") == src and path.is_file() \
            and sha256_file(path) == rec.get("sha256"):
        return rec
    if log:
        log.info(f"packing {len(files)} EXRs into {path} {list(shape)} float16")
    per = shape[0] // max(1, len(files))
    r = shape[1]
    with atomic_path(path) as tmp:
        cache = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float16, shape=shape)
        for i, rel in enumerate(files):
            img = read_exr(folder / rel)
            if img.shape != (per * r, r, 3):
                raise DatasetError(f"{folder / rel}: shape {img.shape}, expected {(per * r, r, 3)}")
            cache[i * per:(i + 1) * per] = img.reshape(per, r, r, 3).astype(np.float16)
        cache.flush()
        del cache
    rec = {"sources": src, "sha256": sha256_file(path), "shape": list(shape), "dtype": "float16"}
    write_json_atomic(folder / (name + ".json"), rec)
    return rec


def split_record(seed: int, wo, wi, so, si, files: list[str], **extra) -> dict:
    """The manifest entry of an off-grid split: its pairs' directions and square points (float64
    lists), the seed that drew them, its files (none for an imported dataset) and `extra`."""
    as_list = lambda a: np.asarray(a, np.float64).tolist()
    return {"pairs": len(wo), "seed": seed, **extra, "wo": as_list(wo), "wi": as_list(wi),
            "so": as_list(so), "si": as_list(si), "files": files}


def directions_dict(vectors: np.ndarray, squares: np.ndarray) -> dict:
    return {"vectors": np.asarray(vectors, np.float64).tolist(),
            "squares": np.asarray(squares, np.float64).tolist()}


# ---------------------------------------------------------------------------------------------
# Reading

@dataclass(frozen=True)
class Dataset:
    """A loaded dataset. Images are memory-mapped float16 [P, R, R, 3] ([pair, y, x, rgb]).
    The training ("grid") pairs are synth's concentric grid (n_dirs = n, P = n⁴) or, for kind
    "pairs", an arbitrary list (n_dirs = 0)."""

    folder: Path
    manifest: dict
    hash: str                    # sha256 of manifest.json
    resolution: int
    n_dirs: int                  # 0 for kind "pairs"
    lift: str
    grid_kind: str               # "concentric" | "pairs"
    grid_images: np.ndarray
    grid_wo: np.ndarray          # float32 [P, 3]
    grid_wi: np.ndarray
    grid_so: np.ndarray          # float64 [P, 2]: concentric-square points of grid_wo
    grid_si: np.ndarray
    heldout_images: np.ndarray
    heldout_wo: np.ndarray       # float32 [K, 3]
    heldout_wi: np.ndarray
    validation_images: np.ndarray
    validation_wo: np.ndarray    # float32 [V, 3]
    validation_wi: np.ndarray
    mirror_images: np.ndarray = field(default_factory=lambda: np.zeros((0, 1, 1, 3), np.float16))
    mirror_wo: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))  # [M, 3]
    mirror_wi: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    mirror_deg: float = 0.0      # the half-vector angle the mirror pairs were drawn within
    edge_images: np.ndarray = field(default_factory=lambda: np.zeros((0, 1, 1, 3), np.float16))
    edge_wo: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))    # [E, 3]
    edge_wi: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    grid_placement: str = "centred"   # pipeline.directions.GRID_PLACEMENTS (concentric grids)

    def squares(self, name: str):
        """(so, si) float64 [K, 2]: concentric-square points of an off-grid split's view and light
        directions, as drawn (the manifest's exact values)."""
        if name not in OFF_GRID_SPLITS:
            raise ValueError(f"split {name!r} is not one of {', '.join(OFF_GRID_SPLITS)}")
        rec = self.manifest[name]
        return (np.asarray(rec["so"], np.float64).reshape(-1, 2),
                np.asarray(rec["si"], np.float64).reshape(-1, 2))

    def split(self, name: str):
        """(images, wo, wi) of an off-grid split: 'heldout' (test) or 'validation'."""
        if name not in OFF_GRID_SPLITS:
            raise ValueError(f"split {name!r} is not one of {', '.join(OFF_GRID_SPLITS)}")
        return (getattr(self, f"{name}_images"), getattr(self, f"{name}_wo"),
                getattr(self, f"{name}_wi"))

    @property
    def n_pairs(self) -> int:
        return int(self.grid_images.shape[0])

    def lookup(self):
        """pipeline.gridlookup.PairLookup over the training pairs: the grid's weights, or a
        nearest-pair search where there is no grid."""
        from pipeline.gridlookup import PairLookup

        if self.grid_kind == "concentric":
            return PairLookup(self.n_dirs, placement=self.grid_placement)
        return PairLookup(0, self.grid_so, self.grid_si)


def _mmap(path: Path, shape: list[int]) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: cache file missing (rerun `python -m synth --force`)")
    try:
        a = np.load(path, mmap_mode="r", allow_pickle=False)
    except Exception as e:
        raise DatasetError(f"{path}: not a readable .npy cache ({e})") from None
    if a.dtype != np.float16 or list(a.shape) != list(shape):
        raise DatasetError(f"{path}: {a.dtype} {list(a.shape)}, expected float16 {list(shape)}")
    return a


def _expect(cond: bool, where: Path, what: str) -> None:
    if not cond:
        raise DatasetError(f"{where}: {what}")


def _int(value, where: Path, key: str, lo: int = 0) -> int:
    _expect(isinstance(value, int) and not isinstance(value, bool) and value >= lo, where,
            f"{key} must be an integer >= {lo}, got {value!r}")
    return value


def _directions(value, where: Path, key: str) -> np.ndarray:
    try:
        a = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: {key} is not a list of numbers") from None
    _expect(a.ndim == 2 and a.shape[1:] == (3,) and np.all(np.isfinite(a)), where,
            f"{key} must be finite [N, 3] directions, got shape {a.shape}")
    return a


def _squares(value, where: Path, key: str, count: int) -> np.ndarray:
    try:
        a = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: {key} is not a list of numbers") from None
    _expect(a.shape == (count, 2) and np.all(np.isfinite(a)), where,
            f"{key} must be finite [{count}, 2] square points, got shape {a.shape}")
    return a


def load(folder, verify: bool = False, verify_caches: bool | None = None) -> Dataset:
    """Open a dataset folder. Checks the manifest (types, sizes, directions), that every listed
    file is present with its recorded size and that each cache was packed from the listed EXRs;
    verify=True also recomputes every file's sha256, verify_caches (default: verify) that of the
    caches alone (what training reads: a corrupted cache is refused, never trained on). Raises
    DatasetError naming the bad file and what to do."""
    folder = Path(folder)
    mpath = folder / MANIFEST
    verify_caches = verify if verify_caches is None else verify_caches
    rerun = ("rerun `python -m synth --force` to render the dataset again (for an imported BTF: "
             "`make import … FORCE=1`)")
    try:
        raw = mpath.read_bytes()
        man = json.loads(raw)
    except FileNotFoundError:
        raise DatasetError(f"{mpath}: manifest missing (run `python -m synth`)") from None
    except (ValueError, OSError) as e:
        raise DatasetError(f"{mpath}: not valid JSON ({e}); {rerun}") from None
    _expect(isinstance(man, dict), mpath, f"top level is not an object; {rerun}")
    if man.get("format") != FORMAT or man.get("version") not in VERSIONS:
        raise DatasetError(f"{mpath}: format {man.get('format')!r} version {man.get('version')!r}, "
                           f"expected {FORMAT!r} version {' or '.join(map(str, VERSIONS))}; {rerun}")
    try:
        r = _int(man["resolution"], mpath, "resolution", 1)
        files, grid, caches_rec = man["files"], man["grid"], man["caches"]
        _expect(isinstance(files, dict) and isinstance(grid, dict) and isinstance(caches_rec, dict),
                mpath, "files, grid and caches must be objects")
        kind = grid.get("kind", "concentric") if man["version"] >= 3 else "concentric"
        _expect(kind in GRID_KINDS, mpath, f"grid.kind {kind!r} is not one of "
                f"{', '.join(GRID_KINDS)}")
        n = _int(man["n_dirs"], mpath, "n_dirs", 1 if kind == "concentric" else 0)
        _expect(kind == "concentric" or n == 0, mpath, f"n_dirs is {n}, must be 0 for grid.kind "
                f"'pairs'")
        _expect(man.get("lift") in LIFTS, mpath, f"lift {man.get('lift')!r} is not one of {LIFTS}")
        offgrid = {name: man[name] for name in OFF_GRID_SPLITS}
        offgrid.update({name: man[name] for name in TRAIN_SPLITS if name in man})
        _expect(all(isinstance(v, dict) for v in offgrid.values()), mpath,
                f"{', '.join(offgrid)} must be objects")
        placement = grid.get("placement", "centred")
        from pipeline.directions import GRID_PLACEMENTS
        _expect(placement in GRID_PLACEMENTS, mpath, f"grid.placement {placement!r} is not one "
                f"of {', '.join(GRID_PLACEMENTS)}")
        if kind == "concentric":
            dirs = _directions(grid["directions"]["vectors"], mpath, "grid.directions.vectors")
        for rel, rec in files.items():
            _expect(isinstance(rec, dict) and isinstance(rec.get("sha256"), str), mpath,
                    f"files[{rel!r}] lacks its sha256")
            size = _int(rec.get("size"), mpath, f"files[{rel!r}].size")
            p = folder / rel
            if not p.is_file():
                raise DatasetError(f"{p}: listed in the manifest but missing; {rerun}")
            if p.stat().st_size != size:
                raise DatasetError(f"{p}: size {p.stat().st_size}, manifest says {size} "
                                   f"(truncated or replaced); {rerun}")
            if verify and sha256_file(p) != rec["sha256"]:
                raise DatasetError(f"{p}: sha256 does not match the manifest (corrupt); {rerun}")
        caches = {}
        for split, name, rels in (("grid", CACHE_GRID, grid["files"]),
                                  *((k, cache_file(k), v["files"]) for k, v in offgrid.items())):
            rec = caches_rec[name]
            _expect(isinstance(rec, dict) and isinstance(rels, list), mpath, f"caches[{name!r}] "
                    f"and the {split} file list are malformed")
            _expect(all(isinstance(f, str) and f in files for f in rels), mpath,
                    f"the {split} split lists files the manifest does not record")
            src = sources_digest({f: files[f]["sha256"] for f in rels})
            if rec.get("sources") != src:
                raise DatasetError(f"{folder / name}: packed from other EXRs than the manifest "
                                   f"lists; {rerun}")
            shape = rec.get("shape")
            _expect(isinstance(shape, list) and len(shape) == 4 and shape[1:] == [r, r, 3]
                    and all(isinstance(x, int) and x >= 0 for x in shape), mpath,
                    f"caches[{name!r}].shape {shape!r} is not [pairs, {r}, {r}, 3]")
            if verify_caches and sha256_file(folder / name) != rec.get("sha256"):
                raise DatasetError(f"{folder / name}: sha256 does not match the manifest (corrupt); "
                                   f"{rerun}")
            caches[split] = _mmap(folder / name, shape)
        if kind == "concentric":
            if dirs.shape != (n * n, 3) or caches["grid"].shape[0] != n ** 4:
                raise DatasetError(f"{mpath}: {dirs.shape[0]} grid directions and "
                                   f"{caches['grid'].shape[0]} cached pairs do not fit n_dirs = {n}")
            io, ii = np.divmod(np.arange(n ** 4), n * n)
            grid_wo, grid_wi = dirs[io], dirs[ii]
            sq = (np.asarray(grid["directions"]["squares"], np.float64).reshape(n * n, 2)
                  if "squares" in grid["directions"] else None)
        else:
            grid_wo = _directions(grid["wo"], mpath, "grid.wo")
            grid_wi = _directions(grid["wi"], mpath, "grid.wi")
            if len(grid_wo) != caches["grid"].shape[0] or len(grid_wi) != len(grid_wo) \
                    or len(grid_wo) == 0:
                raise DatasetError(f"{mpath}: {len(grid_wo)} grid.wo and {len(grid_wi)} grid.wi "
                                   f"directions, {caches['grid'].shape[0]} cached pairs (must be "
                                   f"equal and non-zero)")
            grid_so = _squares(grid["so"], mpath, "grid.so", len(grid_wo))
            grid_si = _squares(grid["si"], mpath, "grid.si", len(grid_wo))
        split_fields = {}
        for name, rec in offgrid.items():
            wo = _directions(rec["wo"], mpath, f"{name}.wo") if rec["wo"] else np.zeros((0, 3))
            wi = _directions(rec["wi"], mpath, f"{name}.wi") if rec["wi"] else np.zeros((0, 3))
            if len(wo) != caches[name].shape[0] or len(wi) != len(wo):
                raise DatasetError(f"{mpath}: {len(wo)} {name} directions, "
                                   f"{caches[name].shape[0]} cached images")
            split_fields.update({f"{name}_images": caches[name],
                                 f"{name}_wo": wo.astype(np.float32),
                                 f"{name}_wi": wi.astype(np.float32)})
        if "mirror" in offgrid:
            deg = offgrid["mirror"].get("max_deg")
            _expect(isinstance(deg, (int, float)) and 0 <= deg < 90, mpath,
                    f"mirror.max_deg {deg!r} is not an angle in [0, 90)")
            split_fields["mirror_deg"] = float(deg)
    except DatasetError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as e:
        raise DatasetError(f"{mpath}: missing or malformed entry ({type(e).__name__}: {e}); "
                           f"{rerun}") from None
    if kind == "concentric":
        from pipeline.directions import grid_squares

        sq = grid_squares(n, placement=placement) if sq is None else sq
        io, ii = np.divmod(np.arange(n ** 4), n * n)
        grid_so, grid_si = sq[io], sq[ii]
    return Dataset(folder=folder, manifest=man, hash=sha256_bytes(raw), resolution=r, n_dirs=n,
                   lift=man["lift"], grid_kind=kind, grid_images=caches["grid"],
                   grid_wo=grid_wo.astype(np.float32), grid_wi=grid_wi.astype(np.float32),
                   grid_so=grid_so, grid_si=grid_si, grid_placement=placement, **split_fields)
