"""Measured BTFs as datasets (docs/measured.md): the synth stage of a material whose generator is
"measured" reads a UBO2014 .btf file or a folder of EXR images with a listing, instead of
rendering, and writes the same dataset format (pipeline/formats/dataset.py, version 3).

- The test and validation pairs are drawn from the measured pairs (synth.heldout_pairs with
  synth.heldout_seed, then synth.validation_pairs with synth.validation_seed among the rest);
  every other measured pair is a training pair. The manifest keeps each pair's index in the source.
- The training pairs are the measured ones as listed (grid kind "pairs"), or with
  params.resample "grid" the concentric synth.n_dirs grid, resampled from the measured training
  pairs only (Shepard blend of the 16 nearest in square coordinates): no test or validation
  image enters it.
- Images are decoded in chunks and written into memory-mapped float16 caches; a journal records
  each finished chunk, so a killed import resumes where it stopped. The caches are the
  dataset's images (no EXRs are written); their sha256 is in the manifest.

Material params (materials.<name>.params, or the flags of `python -m synth.import_btf`):

| key        | default   | meaning                                                            |
|------------|-----------|--------------------------------------------------------------------|
| source     | (needed)  | the .btf file or the EXR folder (relative paths: to the repository) |
| crop       | null      | [x, y, size]: the square of the source image used (pixels)          |
| resolution | 0         | R of the dataset; 0 keeps the (cropped) source's size. Area resampling |
| resample   | none      | none: train on the measured pairs; grid: on the synth.n_dirs grid   |
| cosine     | file      | file: what the .btf header's cosine flag says (a folder: as_stored); |
|            |           | as_stored; multiply: values times cos θi (data that exclude it)     |
| rgb_scale  | ignore    | ignore: the .btf header's RGB scale is recorded, not applied (as     |
|            |           | btflib decodes); apply: values times it, per channel                |
"""
from __future__ import annotations

import os
import platform
from pathlib import Path

import numpy as np

from pipeline import directions
from pipeline.config import REPO_ROOT, ConfigError, section_hash
from pipeline.console import get_logger, progress
from pipeline.errors import UserError
from pipeline.formats import dataset as ds
from pipeline.gridlookup import PairLookup, blend_images
from pipeline.io import canonical_json, read_json, sha256_bytes, sha256_file, write_json_atomic

IMPORT_PARAMS = {"source": None, "crop": None, "resolution": 0, "resample": "none",
                 "cosine": "file", "rgb_scale": "ignore"}
RESAMPLES = ("none", "grid")
COSINES = ("file", "as_stored", "multiply")
RGB_SCALES = ("ignore", "apply")
IMPORT_VERSION = 2                 # changes what a finished chunk holds: part of the import key
CHUNK_BYTES = 128 << 20            # float32 source images decoded at once (before resampling)
SCRATCH = "import_train.f16.npy"   # the measured training pairs, when they are resampled to a grid
log = get_logger("synth")


class MeasuredSourceError(UserError, ValueError):
    """A measured source that cannot be imported; the message names the file and the setting."""


def _where(material) -> str:
    return f"materials.{material.name}.params"


def resolve(path) -> Path:
    p = Path(os.path.expanduser(str(path)))
    return p if p.is_absolute() else REPO_ROOT / p


def import_params(material) -> dict:
    """The material's params with defaults, checked; raises ConfigError naming the key."""
    where = _where(material)
    p = {**IMPORT_PARAMS, **dict(material.params)}
    bad = sorted(set(p) - set(IMPORT_PARAMS))
    if bad:
        raise ConfigError(f"{where}.{bad[0]}: unknown parameter of generator 'measured'; "
                          f"allowed: {', '.join(IMPORT_PARAMS)}")
    if not isinstance(p["source"], str) or not p["source"]:
        raise ConfigError(f"{where}.source: a measured material needs the path of its .btf file "
                          f"or EXR folder")
    r = p["resolution"]
    if not (isinstance(r, int) and not isinstance(r, bool) and 0 <= r <= 8192):
        raise ConfigError(f"{where}.resolution: {r!r} is not an integer in [0, 8192]")
    c = p["crop"]
    if c is not None and not (isinstance(c, (list, tuple)) and len(c) == 3
                              and all(isinstance(v, int) and not isinstance(v, bool) for v in c)
                              and c[0] >= 0 and c[1] >= 0 and c[2] >= 1):
        raise ConfigError(f"{where}.crop: {c!r} is not [x, y, size] with x, y >= 0, size >= 1")
    for key, allowed in (("resample", RESAMPLES), ("cosine", COSINES), ("rgb_scale", RGB_SCALES)):
        if p[key] not in allowed:
            raise ConfigError(f"{where}.{key}: {p[key]!r} is not one of {', '.join(allowed)}")
    return p


def open_source(path):
    """A measured source with the pair interface (n_pairs, pair_directions(), pair_images(ks)):
    a folder of EXRs with its listing, or a UBO2014 .btf file."""
    from pipeline.formats import exr_folder, ubo2014

    path = Path(path)
    if path.is_dir():
        return exr_folder.read(path)
    if not path.is_file():
        raise MeasuredSourceError(f"{path}: no such file or folder (a UBO2014 .btf file or a folder of "
                           f"EXR images with pairs.csv or pairs.json)")
    if path.suffix.lower() != ".btf":
        raise MeasuredSourceError(f"{path}: not a .btf file or a folder (a UBO2014 .btf file or a "
                           f"folder of EXR images with pairs.csv or pairs.json)")
    return ubo2014.read(path)


def source_files(params, src=None) -> list[Path]:
    """The files an import reads (what makes the synth stage run again when they change);
    `src`, the source already opened, spares reading a folder's listing again."""
    if not isinstance(params.get("source"), str) or not params["source"]:
        return []
    path = resolve(params["source"])
    if path.is_dir():
        src = src or open_source(path)
        return [src.listing, *(src.folder / f for f in src.files)]
    return [path]


def source_identity(paths: list[Path]) -> list:
    return [[str(p), p.stat().st_size, p.stat().st_mtime_ns] for p in paths]


def header_rules(src, params: dict, path: Path, where: str):
    """What the source's header asks of the values (docs/measured.md): (multiply by cos θi?,
    per-channel scale or None). The cosine flag decides the first unless params.cosine says
    otherwise, which is warned about where it contradicts the file; the RGB scale is applied
    only with params.rgb_scale apply (btflib, the dataset's own library, never applies it)."""
    included = getattr(src, "cosine_included", None)        # None: a folder says nothing
    mode = params["cosine"]
    if mode == "file":
        multiply = included is False
        if included is not None:
            log.info(f"{path}: the header's cosine flag is {src.cosine_flag}: the values "
                     + ("include cos θi, kept as stored" if included else
                        "exclude cos θi, multiplied by it (the project's values include it)"))
    else:
        multiply = mode == "multiply"
        if included is not None and multiply == included:
            log.warning(f"{path}: {where}.cosine is {mode!r} but the header's cosine flag "
                        f"({src.cosine_flag}) says the values "
                        f"{'already include' if included else 'exclude'} cos θi: "
                        + ("they get it twice" if multiply else "they are imported without it")
                        + " (cosine: file follows the header)")
    scale = None
    rgb = getattr(src, "rgb_scale", None)
    if rgb is not None:
        rgb = np.asarray(rgb, np.float64)
        if not np.all(np.isfinite(rgb)) or np.any(rgb <= 0):
            if params["rgb_scale"] == "apply":
                raise MeasuredSourceError(f"{path}: header: RGB scale {rgb.tolist()}: cannot be "
                                          f"applied (not positive and finite)")
        elif params["rgb_scale"] == "apply":
            scale = rgb.astype(np.float32)
        elif np.any(rgb != 1):
            log.warning(f"{path}: the header's RGB scale is {rgb.tolist()}; it is recorded and "
                        f"not applied, as btflib decodes the file ({where}.rgb_scale: apply, or "
                        f"--rgb-scale apply, multiplies it in)")
    for f in getattr(src, "unused_colour_fields", lambda: [])():
        log.warning(f"{path}: the header's {f} is not used by colour model {src.colour_model} "
                    f"({src.colour_name}); only model 3 (PCA) uses the mean and transform, as "
                    f"in btflib")
    return multiply, scale


# ---------------------------------------------------------------------------------------------
# Images: crop, area resampling, cosine

def area_matrix(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] float64: output texel i averages the input texels it covers, each weighted
    by the length of the overlap (rows sum to 1; the identity when n_in == n_out)."""
    if n_in == n_out:
        return np.eye(n_in)
    edges_out = np.arange(n_out + 1) * (n_in / n_out)
    lo, hi = edges_out[:-1, None], edges_out[1:, None]
    a, b = np.arange(n_in)[None, :], np.arange(1, n_in + 1)[None, :]
    m = np.clip(np.minimum(hi, b) - np.maximum(lo, a), 0.0, None)
    return m / m.sum(axis=1, keepdims=True)


class ImageMap:
    """Source image [H, W, 3] -> dataset image [R, R, 3]: crop to a square, area resample."""

    def __init__(self, height: int, width: int, params: dict, where: str, source: Path):
        crop = params["crop"]
        if crop is None:
            if height != width:
                raise ConfigError(f"{where}.crop: {source} has {width}×{height} images; a dataset "
                                  f"is square, so give crop: [x, y, size]")
            x, y, size = 0, 0, width
        else:
            x, y, size = crop
            if x + size > width or y + size > height:
                raise ConfigError(f"{where}.crop: {list(crop)} reaches past the {width}×{height} "
                                  f"images of {source}")
        self.x, self.y, self.size = x, y, size
        self.resolution = int(params["resolution"]) or size
        self.a = area_matrix(size, self.resolution)

    def __call__(self, images: np.ndarray) -> np.ndarray:
        img = np.asarray(images[:, self.y:self.y + self.size, self.x:self.x + self.size], np.float64)
        if self.resolution != self.size:
            # A · image · Aᵀ per channel, as two matrix products (twice as fast as an einsum here).
            img = np.matmul(np.matmul(self.a, img.transpose(0, 3, 1, 2)), self.a.T)
            img = img.transpose(0, 2, 3, 1)
        return img


# ---------------------------------------------------------------------------------------------
# Splits

def split_pairs(n_pairs: int, heldout: int, heldout_seed: int, validation: int,
                validation_seed: int) -> dict[str, np.ndarray]:
    """Source pair indices (sorted) of the test ("heldout"), validation and training ("grid")
    pairs: disjoint, together every pair."""
    if heldout + validation >= n_pairs:
        raise ConfigError(f"synth.heldout_pairs + synth.validation_pairs: {heldout} + {validation} "
                          f"leave none of the source's {n_pairs} pairs to train on")
    everything = np.arange(n_pairs)
    test = np.sort(np.random.default_rng(heldout_seed).choice(n_pairs, heldout, replace=False))
    rest = np.setdiff1d(everything, test)
    val = np.sort(rest[np.random.default_rng(validation_seed).choice(len(rest), validation,
                                                                     replace=False)])
    train = np.setdiff1d(rest, val)
    return {"heldout": test, "validation": val, "grid": train}


# ---------------------------------------------------------------------------------------------
# Resumable cache writing

def _journal(out: Path, name: str) -> Path:
    return out / ds.JOURNAL / (name + ".import.json")


def fill_cache(out: Path, name: str, count: int, r: int, key: str, produce, chunk: int,
               desc: str, after_chunk=None) -> dict:
    """Write float16 [count, r, r, 3] into out/name, chunk by chunk: produce(start, end) gives
    images [end − start, r, r, 3]. A journal records every finished chunk, so a rerun after a
    kill goes on from the last one; a cache already finished under `key` is kept as it is. The
    finished file replaces out/name in one rename. Returns the cache record."""
    path, part = out / name, out / (name + ".partial")
    shape = (int(count), int(r), int(r), 3)
    rec = ds.cache_record(out, name)
    if rec and rec.get("key") == key and path.is_file() and path.stat().st_size == rec.get("size"):
        return rec
    jrec = None
    try:
        jrec = read_json(_journal(out, name))
    except (FileNotFoundError, ValueError):
        pass
    start = 0
    if isinstance(jrec, dict) and jrec.get("key") == key and part.is_file() \
            and part.stat().st_size == jrec.get("size"):
        start = int(jrec.get("done", 0))
        if _npy_layout(part) != (shape, np.dtype(np.float16)):
            start = 0
    if start == 0:
        part.unlink(missing_ok=True)
        # The header and a file of the full size (sparse until written); chunks are then written
        # with plain writes, not through a memory map, so the import's resident memory stays
        # that of one chunk however large the cache (a map's written pages count as resident).
        header_only = np.lib.format.open_memmap(part, mode="w+", dtype=np.float16, shape=shape)
        del header_only
    size = part.stat().st_size
    offset = _npy_data_offset(part)
    row = int(np.prod(shape[1:])) * 2
    if start:
        log.info(f"{path}: resuming at pair {start} of {count}")
    clamped = [0, 0]
    with open(part, "r+b") as f, progress(total=count, initial=start, desc=desc, unit="pair") as bar:
        for c0 in range(start, count, chunk):
            c1 = min(count, c0 + chunk)
            images, bad, over = ds.to_half_range(produce(c0, c1))
            clamped[0] += bad
            clamped[1] += over
            f.seek(offset + c0 * row)
            f.write(memoryview(np.ascontiguousarray(images, np.float16)).cast("B"))
            f.flush()
            os.fsync(f.fileno())
            # The written pages are on disk: the kernel may drop them from its cache.
            if hasattr(os, "posix_fadvise"):
                os.posix_fadvise(f.fileno(), offset + c0 * row, (c1 - c0) * row,
                                 os.POSIX_FADV_DONTNEED)
            write_json_atomic(_journal(out, name), {"key": key, "done": c1, "size": size})
            bar.update(c1 - c0)
            if after_chunk:
                after_chunk(c1)
    if clamped[0] or clamped[1]:
        log.warning(f"{path}: {clamped[0]} non-finite samples set to 0, {clamped[1]} samples "
                    f"above {ds.HALF_MAX:g} clamped to the float16 range")
    os.replace(part, path)
    rec = {"sources": ds.sources_digest({}), "sha256": sha256_file(path), "shape": list(shape),
           "dtype": "float16", "key": key, "size": path.stat().st_size}
    write_json_atomic(out / (name + ".json"), rec)
    _journal(out, name).unlink(missing_ok=True)
    return rec


def _npy_data_offset(path: Path) -> int:
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        (np.lib.format.read_array_header_1_0 if version == (1, 0)
         else np.lib.format.read_array_header_2_0)(f)
        return f.tell()


def _npy_layout(path: Path):
    """(shape, dtype) of a .npy file's header, or None when it cannot be read."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            shape, fortran, dtype = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                     else np.lib.format.read_array_header_2_0)(f)
    except (OSError, ValueError):
        return None
    return (tuple(shape), np.dtype(dtype)) if not fortran else None


# ---------------------------------------------------------------------------------------------
# The import

def import_dataset(cfg, out: Path, code_key: str = "", after_chunk=None) -> dict:
    """Import the measured material of cfg into `out` (resuming a killed import); returns the
    manifest. code_key (the synth stage's) is part of what a resumed chunk must match;
    after_chunk(done) is called after each written chunk (tests interrupt there)."""
    sc, mat = cfg.synth, cfg.material
    where = _where(mat)
    params = import_params(mat)
    if sc.parallax == "corrected":
        raise ConfigError(f"synth.parallax: {sc.parallax!r} applies to rendered materials; "
                          f"{cfg.material_name} is measured, and its images are what the "
                          f"instrument saw (set synth.parallax none)")
    src_path = resolve(params["source"])
    src = open_source(src_path)
    src_files = source_files(params, src)
    wo, wi = (np.asarray(a, np.float64) for a in src.pair_directions())
    below = np.flatnonzero((wo[:, 2] <= 0) | (wi[:, 2] <= 0))
    if len(below):
        k = int(below[0])
        raise MeasuredSourceError(f"{src_path}: pair {k} has a direction at or below the horizon "
                           f"(wo z = {wo[k, 2]:.4g}, wi z = {wi[k, 2]:.4g}; +z is the normal)")
    multiply, scale = header_rules(src, params, src_path, where)
    imap = ImageMap(src.height, src.width, params, where, src_path)
    out.mkdir(parents=True, exist_ok=True)
    r = imap.resolution
    splits = split_pairs(src.n_pairs, sc.heldout_pairs, sc.heldout_seed, sc.validation_pairs,
                         sc.validation_seed)
    chunk = max(1, CHUNK_BYTES // (src.height * src.width * 3 * 8))
    if len(splits["grid"]) < len(splits["heldout"]) + len(splits["validation"]):
        log.warning(f"{mat.name}: only {len(splits['grid'])} of the source's {src.n_pairs} pairs "
                    f"are left to train on after {len(splits['heldout'])} test and "
                    f"{len(splits['validation'])} validation pairs (synth.heldout_pairs, "
                    f"synth.validation_pairs)")
    key = sha256_bytes(canonical_json({
        "version": IMPORT_VERSION, "code": code_key,
        "source": source_identity(src_files), "params": params,
        "splits": {k: sha256_bytes(v.astype("<i8").tobytes()) for k, v in splits.items()},
        "n_dirs": sc.n_dirs if params["resample"] == "grid" else None, "lift": sc.lift,
        "multiply": multiply, "scale": None if scale is None else scale.tolist()}).encode())

    def produce(indices):
        def f(c0, c1):
            ks = indices[c0:c1]
            img = imap(src.pair_images(ks))
            if scale is not None:
                img = img * scale
            if multiply:
                img = img * np.clip(wi[ks, 2], 0.0, 1.0)[:, None, None, None]
            return img
        return f

    log.info(f"{mat.name}: importing {src_path} ({src.n_pairs} pairs of {src.width}×{src.height}) "
             f"as {r}×{r}: {len(splits['grid'])} training, {len(splits['heldout'])} test, "
             f"{len(splits['validation'])} validation pairs"
             + (f", training pairs resampled to the {sc.n_dirs}^4 grid"
                if params["resample"] == "grid" else ""))
    caches = {}
    for name in ds.OFF_GRID_SPLITS:
        caches[ds.cache_file(name)] = fill_cache(
            out, ds.cache_file(name), len(splits[name]), r, key, produce(splits[name]), chunk,
            f"import {name}", after_chunk)
    train = splits["grid"]
    so_all = directions.hemisphere_to_square(wo, sc.lift)
    si_all = directions.hemisphere_to_square(wi, sc.lift)
    if params["resample"] == "grid":
        n = sc.n_dirs
        # The measured training pairs first (a scratch cache), then each grid pair blended from
        # the 16 nearest of them: the test and validation images are never read here.
        fill_cache(out, SCRATCH, len(train), r, key, produce(train), chunk,
                             "import training pairs", after_chunk)
        measured = np.load(out / SCRATCH, mmap_mode="r")
        g = directions.grid_pairs(n, sc.lift, placement=sc.grid_placement)
        idx, w = PairLookup(0, so_all[train], si_all[train]).weights(g.so, g.si, "linear")

        def blend(c0, c1):
            return blend_images(measured, idx[c0:c1], w[c0:c1])

        caches[ds.CACHE_GRID] = fill_cache(out, ds.CACHE_GRID, n ** 4, r, key, blend,
                                           max(1, chunk // 4), "resample to the grid",
                                           after_chunk)
        del measured
        (out / SCRATCH).unlink(missing_ok=True)
        (out / (SCRATCH + ".json")).unlink(missing_ok=True)
        grid = {"kind": "concentric", "pairs": n ** 4, "placement": sc.grid_placement,
                "index": "pair = io*n^2 + ii; direction index i*n + j <-> "
                         "s = (a + i*step, a + j*step), grid.placement",
                "directions": ds.directions_dict(
                    directions.grid_directions(n, sc.lift, placement=sc.grid_placement),
                    directions.grid_squares(n, placement=sc.grid_placement)),
                "files": [], "resampled_from": {"pairs": train.tolist(), "method":
                                                "Shepard blend of the 16 nearest measured "
                                                "training pairs in square coordinates"}}
        n_dirs = n
    else:
        caches[ds.CACHE_GRID] = fill_cache(out, ds.CACHE_GRID, len(train), r, key,
                                           produce(train), chunk, "import training pairs",
                                           after_chunk)
        grid = {"kind": "pairs", "pairs": int(len(train)), "source_pairs": train.tolist(),
                "wo": wo[train].tolist(), "wi": wi[train].tolist(),
                "so": so_all[train].tolist(), "si": si_all[train].tolist(), "files": []}
        n_dirs = 0
    for stale in (out / "grid", out / "heldout", out / "validation"):
        if stale.is_dir():       # EXRs of a rendered dataset that this folder held before
            for p in stale.glob("*.exr"):
                p.unlink()
    files = {name: {"sha256": rec["sha256"], "size": (out / name).stat().st_size}
             for name, rec in caches.items()}
    header = {k: getattr(src, k) for k in ("version", "cosine_flag", "colour_model", "fields",
                                           "transposed") if hasattr(src, k)}
    for k in ("rgb_scale", "mean", "transform"):
        if hasattr(src, k):
            header[k] = np.asarray(getattr(src, k), np.float64).tolist()
    manifest = {
        "format": ds.FORMAT, "version": ds.VERSION,
        "material": cfg.section_dict("material"), "synth": cfg.section_dict("synth"),
        "config_hash": section_hash(cfg, ("material", "synth")), "import_key": key,
        "resolution": r, "n_dirs": n_dirs, "lift": sc.lift,
        "value": "linear RGB BTF values as the source stores them"
                 + (", times the header's RGB scale" if scale is not None else "")
                 + (", times cos theta_i" if multiply else ""),
        "texels": "pixel (x, y) <-> u = ((x+0.5)/R, (y+0.5)/R) on z = 0, row 0 is v smallest",
        "source": {"kind": type(src).__name__, "path": str(src_path), "pairs": src.n_pairs,
                   "width": src.width, "height": src.height, "crop": [imap.x, imap.y, imap.size],
                   "header": header, "files": len(src_files),
                   "first_file": source_identity(src_files[:1])[0],
                   "versions": {"python": platform.python_version(), "numpy": np.__version__}},
        "renderer": {"name": "import", "path": "measured"},
        "grid": grid,
        **{name: ds.split_record(seed, wo[k], wi[k], so_all[k], si_all[k], [],
                                 source_pairs=k.tolist())
           for name, seed, k in (("heldout", sc.heldout_seed, splits["heldout"]),
                                 ("validation", sc.validation_seed, splits["validation"]))},
        "caches": caches,
        "files": files,
    }
    write_json_atomic(out / ds.MANIFEST, manifest)
    return manifest

