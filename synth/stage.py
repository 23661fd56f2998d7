"""The synth stage: render a material's BTF on the direction grid and the held-out pairs,
resuming partial work, then pack the caches and write manifest.json (last)."""
from __future__ import annotations

import contextlib
import platform
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from pipeline import directions
from pipeline.config import section_hash
from pipeline.console import get_logger, progress, si_text
from pipeline.io import (TMP_PREFIX, canonical_json, sha256_bytes, sha256_file, write_exr,
                         write_json_atomic)
from pipeline.stage import Stage, StageContext, StageError

from pipeline.formats import dataset as ds
from .importer import import_dataset
from .materials import generate, input_files
from . import renderers

SECTIONS = ("material", "synth")
HELDOUT_CHUNK = 16   # held-out pairs per renderer call (one file each)
log = get_logger("synth")


def library_versions(renderer=None) -> dict:
    """Versions of what made the dataset: this process's libraries and the renderer's (Mitsuba's
    when none is given)."""
    import OpenEXR
    import OpenImageIO
    import scipy

    if renderer is None:
        import drjit
        import mitsuba
        own = {"mitsuba": mitsuba.__version__, "drjit": drjit.__version__}
    else:
        own = renderer.versions()
    return {"python": platform.python_version(), **own, "numpy": np.__version__,
            "scipy": scipy.__version__, "OpenEXR": getattr(OpenEXR, "__version__", "unknown"),
            "OpenImageIO": OpenImageIO.__version__}


def tan_max(*dir_sets) -> float:
    z = np.concatenate([np.asarray(d, np.float64).reshape(-1, 3)[:, 2] for d in dir_sets])
    z = np.clip(z, 1e-6, 1.0)
    return float(np.max(np.sqrt(1 - z * z) / z)) if len(z) else 0.0


def key_sections(cfg) -> tuple[str, ...]:
    """The config sections a render depends on: the material, synth and the renderer's own."""
    return (*SECTIONS, cfg.synth.renderer)


# The near-mirror and edge splits' own settings: they decide their images only, so changing them
# renders that split again and keeps the grid and the off-grid splits.
MIRROR_KEYS = ("mirror_pairs", "mirror_deg", "mirror_seed")
EDGE_KEYS = ("edge_pairs", "edge_seed")
SPLIT_KEYS = {"mirror": MIRROR_KEYS, "edge": EDGE_KEYS}


def render_key(cfg, inputs: list[Path], identity: dict) -> str:
    """What decides an image's bytes: the config sections (synth's mirror settings aside, see
    split_key), the renderer's identity (Mitsuba's variant in use; Blender's version and
    worker), synth's code and the material's input files. A finished EXR recorded under
    another key is rendered again."""
    ident = {k: v for k, v in identity.items() if k != "python"}   # where it runs is not what
    sections = {n: cfg.section_dict(n) for n in sorted(key_sections(cfg))}
    own = {k for keys in SPLIT_KEYS.values() for k in keys}
    sections["synth"] = {k: v for k, v in sections["synth"].items() if k not in own}
    blob = {"config": sha256_bytes(canonical_json(sections).encode()), "renderer": ident,
            "code": SynthStage().code_key(),
            "inputs": {str(p): sha256_file(p) for p in inputs}}
    return sha256_bytes(canonical_json(blob).encode())


def split_key(key: str, cfg, name: str) -> str:
    """The render key of one split's files: the dataset's, and for the mirror and edge splits
    their settings too."""
    if name not in SPLIT_KEYS:
        return key
    own = {k: cfg.section_dict("synth")[k] for k in SPLIT_KEYS[name]}
    return sha256_bytes(canonical_json({"render_key": key, name: own}).encode())


def write_maps(folder: Path, maps) -> dict[str, np.ndarray]:
    """The material maps as float EXRs beside the dataset (grey maps repeated in R, G, B)."""
    out = {"base_color": maps.base_color, "roughness": maps.roughness, "metallic": maps.metallic,
           "specular": np.full(maps.roughness.shape, maps.specular, np.float32)}
    if maps.height is not None:
        out["height"] = maps.height
    for name, a in out.items():
        rgb = a if a.ndim == 3 else np.repeat(a[..., None], 3, axis=2)
        write_exr(folder / "maps" / f"{name}.exr", rgb, half=False)
    return out


def first_nonfinite(images):
    """(image, row, column, channel) of the first non-finite sample of images [L, R, R, 3], or None."""
    finite = np.isfinite(images)
    if finite.all():
        return None
    return tuple(int(i) for i in np.argwhere(~finite)[0])


def nonfinite_error(cfg, names, images, at) -> StageError:
    """A rendered sample that is NaN or inf stops synth (it used to become 0 with one warning,
    a dataset of zeros for specular=inf): which file and pair, which texel, and what to check."""
    j, y, x, c = at
    rel, wo, wi = names(j)
    n = int(np.count_nonzero(~np.isfinite(images)))
    fmt = lambda v: "(" + ", ".join(f"{float(t):.4f}" for t in v) + ")"   # noqa: E731
    return StageError(f"synth: {rel}: the renderer gave {images[j, y, x, c]} at texel (x {x}, y {y}) channel "
                      f"{'RGB'[c]} for wo {fmt(wo)}, wi {fmt(wi)} ({n} non-finite samples in this batch); "
                      f"nothing was written for it. Check materials.{cfg.material_name}.params")


def warn_collapsed(log, messages: list[str], show: int = 1) -> None:
    """One warning per reason instead of one per file: "164 files: rendered under another
    config, ...; rendering them again (first: grid/view_0000.exr)"."""
    by_reason: dict[str, list[str]] = {}
    for m in messages:
        path, _, reason = m.partition(": ")
        by_reason.setdefault(reason or path, []).append(path if reason else "")
    for reason, paths in by_reason.items():
        if len(paths) == 1:
            log.warning(f"{paths[0]}: {reason}" if paths[0] else reason)
        else:
            first = ", ".join(p for p in paths[:show] if p)
            log.warning(f"{len(paths)} files: {reason} (first: {first})")


def render_dataset(cfg, out: Path) -> dict:
    """Render (or finish rendering) the dataset of cfg into `out`; returns the manifest."""
    sc = cfg.synth
    identity = renderers.setup(cfg)
    r, n, s = sc.resolution, sc.n_dirs, sc.samples_per_axis
    # Temporary files of a killed run: never visible as results, removed before resuming.
    for tmp in sorted(out.rglob(TMP_PREFIX + "*")) if out.is_dir() else []:
        tmp.unlink()
    maps = generate(cfg.material, r, sc.height_scale)
    map_files = write_maps(out, maps)
    inputs = input_files(cfg.material)
    key = render_key(cfg, inputs, identity)

    squares = directions.grid_squares(n, placement=sc.grid_placement)
    dirs = directions.grid_directions(n, sc.lift, placement=sc.grid_placement)
    # Off-grid splits: held-out test pairs (reported only) and validation pairs (every choice
    # made during or about training), each from its own seed.
    splits = {"heldout": directions.heldout_pairs(sc.heldout_pairs, sc.heldout_seed, sc.lift, n=n,
                                                  placement=sc.grid_placement),
              "validation": directions.heldout_pairs(sc.validation_pairs, sc.validation_seed,
                                                     sc.lift, n=n, placement=sc.grid_placement)}
    # Training pairs near the mirror configuration, beside the grid (docs/formats.md): where a
    # specular lobe narrower than the grid's spacing lies, which the grid only samples at its
    # exact mirror pairs (make mirror measures it).
    if sc.mirror_pairs:
        splits["mirror"] = directions.mirror_pairs(sc.mirror_pairs, sc.mirror_seed, sc.mirror_deg,
                                                   sc.lift)
    # Training pairs beyond the grid's outer ring (docs/formats.md), drawn as the test pairs
    # are: the grid only extrapolates there (a third of all pairs on the 10×10 grid).
    if sc.edge_pairs:
        splits["edge"] = directions.edge_pairs(sc.edge_pairs, sc.edge_seed, n, sc.lift,
                                               sc.grid_placement)
    reach = tan_max(dirs, *(d for p in splits.values() for d in (p.wo, p.wi)))
    # The renderer is closed however the render ends (Blender's worker goes back to its pool).
    with contextlib.closing(renderers.make(cfg, maps, reach, identity)) as renderer:
        grid_rels = [ds.grid_file(io) for io in range(n * n)]
        split_rels = {name: [ds.split_file(name, k) for k in range(len(p.wo))]
                      for name, p in splits.items()}
        expected = set(grid_rels) | {r for rels in split_rels.values() for r in rels} \
            | {f"maps/{m}.exr" for m in map_files}
        for sub in ("grid", *ds.OFF_GRID_SPLITS, *ds.TRAIN_SPLITS, "maps"):    # left over from a config with more files
            for p in sorted((out / sub).glob("*.exr")) if (out / sub).is_dir() else []:
                rel = f"{sub}/{p.name}"
                if rel not in expected:
                    p.unlink()
                    ds.forget(out, rel)
        for name in ds.TRAIN_SPLITS:              # an optional split no longer configured
            if name not in splits:
                for stale in (out / ds.cache_file(name), out / (ds.cache_file(name) + ".json")):
                    stale.unlink(missing_ok=True)
        checksums: dict[str, str] = {}
        todo_grid = []
        todo_split = {name: [] for name in splits}
        stale: list[str] = []
        keys = {"grid": key, **{name: split_key(key, cfg, name) for name in splits}}
        for name, rels, todo in (("grid", grid_rels, todo_grid),
                                 *((k, split_rels[k], todo_split[k]) for k in splits)):
            for i, rel in enumerate(rels):
                ok, info = ds.check_file(out, rel, keys[name])
                if ok:
                    checksums[rel] = info
                else:
                    todo.append(i)
                    if info != "missing":
                        stale.append(info)
        warn_collapsed(log, stale)
        n_files = len(grid_rels) + sum(map(len, split_rels.values()))
        done = n_files - len(todo_grid) - sum(map(len, todo_split.values()))
        if done:
            log.info(f"resuming: {done} of {n_files} files already complete")
        per_image = renderer.samples_per_image()
        total = (len(todo_grid) * n * n + sum(map(len, todo_split.values()))) * per_image
        log.info(f"{cfg.material_name}: {n}^4 grid + {sc.heldout_pairs} test + {sc.validation_pairs} "
                 f"validation" + (f" + {sc.mirror_pairs} near-mirror" if sc.mirror_pairs else "")
                 + (f" + {sc.edge_pairs} beyond-the-ring" if sc.edge_pairs else "")
                 + f" pairs at {r}x{r}, {s}x{s} samples per texel, {renderer.path} path"
                 + (f" (parallax {renderers.effective_parallax(sc.renderer, sc.parallax)})"
                    if renderer.path == "traced" else "")
                 + f", renderer {sc.renderer} ("
                 f"{', '.join(f'{k} {v}' for k, v in identity.items() if k != 'python')})")
        clamped = [0, 0]

        def clean(images, names):
            bad_at = first_nonfinite(images)
            if bad_at is not None:
                raise nonfinite_error(cfg, names, images, bad_at)
            images, bad, over = ds.to_half_range(images)
            clamped[0] += bad
            clamped[1] += over
            return images

        t0 = time.perf_counter()
        if cfg.pipeline.executor == "ray":
            from .ray_render import render_remote

            jobs, samples = [], []
            for io in todo_grid:
                jobs.append(([grid_rels[io]], dirs[io], dirs, True))
                samples.append(n * n * per_image)
            for name, pairs in splits.items():
                todo, rels = todo_split[name], split_rels[name]
                for c0 in range(0, len(todo), HELDOUT_CHUNK):
                    ks = todo[c0:c0 + HELDOUT_CHUNK]
                    jobs.append(([rels[k] for k in ks], pairs.wo[ks], pairs.wi[ks], False,
                                 keys[name]))
                    samples.append(len(ks) * per_image)
            got, bad, over = render_remote(cfg, out, identity, key, reach, jobs, samples,
                                           total, f"synth {cfg.material_name}")
            if bad:
                raise StageError(f"synth: {bad} rendered samples are not finite (NaN or inf); nothing "
                                 f"was written for them. Check the material's parameters "
                                 f"(materials.{cfg.material_name}.params), or render locally "
                                 f"(pipeline.executor=local) to see the pair and texel")
            checksums.update(got)
            clamped[0] += bad
            clamped[1] += over
            todo_grid, todo_split = [], {name: [] for name in splits}
        # EXR compression runs on a writer thread while the next view renders (drjit and zlib both
        # release the GIL); at most two views wait, which bounds memory.
        pending: list = []

        def drain(keep: int):
            while len(pending) > keep:
                rel, fut = pending.pop(0)
                checksums[rel] = fut.result()

        with progress(total=total, desc=f"synth {cfg.material_name}", unit="sample",
                      unit_scale=True) as bar, ThreadPoolExecutor(max_workers=1) as writer:
            step = lambda k: bar.update(k * per_image)
            for io in todo_grid:
                images = clean(renderer.render_view(dirs[io], dirs, on_batch=step),
                               lambda j, io=io: (f"{grid_rels[io]} (grid view {io}, light {j})", dirs[io], dirs[j]))
                drain(1)
                pending.append((grid_rels[io], writer.submit(ds.write_images, out, grid_rels[io],
                                                              images, key)))
            for name, pairs in splits.items():
                todo, rels = todo_split[name], split_rels[name]
                for c0 in range(0, len(todo), HELDOUT_CHUNK):
                    ks = todo[c0:c0 + HELDOUT_CHUNK]
                    images = clean(renderer.render_pairs(pairs.wo[ks], pairs.wi[ks], on_batch=step),
                                   lambda j, ks=ks, rels=rels, pairs=pairs: (rels[ks[j]], pairs.wo[ks[j]], pairs.wi[ks[j]]))
                    drain(1)
                    for j, k in enumerate(ks):
                        pending.append((rels[k], writer.submit(ds.write_images, out, rels[k],
                                                               images[j:j + 1], keys[name])))
            drain(0)
        seconds = time.perf_counter() - t0
        # Every writer has finished: a temporary file left now is a killed render worker's
        # partial write (its task was retried and wrote the file whole).
        for tmp in sorted(out.rglob(TMP_PREFIX + "*")):
            tmp.unlink(missing_ok=True)
        if total:
            log.info(f"rendered {si_text(total)} texel samples in {seconds:.1f} s "
                     f"({si_text(total / max(seconds, 1e-9))} samples/s)")
        if clamped[0] or clamped[1]:
            log.warning(f"{clamped[0]} non-finite samples set to 0, {clamped[1]} samples above "
                        f"{ds.HALF_MAX:g} clamped to the float16 range")

        caches = {ds.CACHE_GRID: ds.build_cache(out, ds.CACHE_GRID, grid_rels, checksums,
                                                (n ** 4, r, r, 3), log)}
        for name, rels in split_rels.items():
            caches[ds.cache_file(name)] = ds.build_cache(out, ds.cache_file(name), rels, checksums,
                                                         (len(rels), r, r, 3), log)
        files = {}
        for rel in ([f"maps/{m}.exr" for m in map_files] + grid_rels
                    + [r for rels in split_rels.values() for r in rels] + list(caches)):
            p = out / rel
            files[rel] = {"sha256": checksums.get(rel) or caches.get(rel, {}).get("sha256")
                          or sha256_file(p), "size": p.stat().st_size}
        manifest = {
            "format": ds.FORMAT, "version": ds.VERSION,
            "material": cfg.section_dict("material"), "synth": cfg.section_dict("synth"),
            "config_hash": section_hash(cfg, key_sections(cfg)), "render_key": key,
            "resolution": r, "n_dirs": n, "samples_per_axis": s, "lift": sc.lift,
            "parallax": renderers.effective_parallax(sc.renderer, sc.parallax)
            if renderer.path == "traced" else "none (no relief)",
            "value": "linear RGB BTF: radiance towards wo for unit irradiance from wi on a plane "
                     "perpendicular to wi (includes cos theta_i)",
            "texels": "pixel (x, y) <-> u = ((x+0.5)/R, (y+0.5)/R) on z = 0, row 0 is v smallest",
            "renderer": {"name": sc.renderer, **{k: v for k, v in identity.items() if k != "python"},
                         "settings": cfg.section_dict(sc.renderer), "path": renderer.path,
                         "bsdf": maps.bsdf, "samples_per_texel": renderer.samples_per_image() // (r * r),
                         "triangles": getattr(renderer, "triangles", 0),
                         "versions": library_versions(renderer)},
            "inputs": {str(p): sha256_file(p) for p in inputs},
            "maps": {m: f"maps/{m}.exr" for m in map_files},
            "grid": {"kind": "concentric", "pairs": n ** 4, "placement": sc.grid_placement,
                     "index": "pair = io*n^2 + ii; direction index i*n + j <-> "
                              "s = (a + i*step, a + j*step), grid.placement (centred: "
                              "a = 0.5/n, step = 1/n; edge: a = 0.01, step = 0.98/(n-1))",
                     "layout": "grid/view_{io:04d}.exr, rows [ii*R, (ii+1)*R) = pair io*n^2 + ii",
                     "directions": ds.directions_dict(dirs, squares), "files": grid_rels},
            **{name: ds.split_record(seed, *splits[name], split_rels[name],
                                     layout=name + "/pair_{k:04d}.exr")
               for name, seed in (("heldout", sc.heldout_seed), ("validation", sc.validation_seed))},
            **({"mirror": ds.split_record(sc.mirror_seed, *splits["mirror"], split_rels["mirror"],
                                          layout="mirror/pair_{k:04d}.exr", max_deg=sc.mirror_deg)}
               if "mirror" in splits else {}),
            **({"edge": ds.split_record(sc.edge_seed, *splits["edge"], split_rels["edge"],
                                        layout="edge/pair_{k:04d}.exr")}
               if "edge" in splits else {}),
            "caches": caches,
            "files": files,
        }
        write_json_atomic(out / ds.MANIFEST, manifest)
        return manifest


class SynthStage(Stage):
    """Render a material's BTF dataset (grid + held-out pairs) with synth.renderer (Mitsuba 3,
    or Blender's Cycles), or import a measured one (generator 'measured', synth/importer.py)."""

    name = "synth"
    sections = SECTIONS

    def inputs(self, ctx: StageContext) -> list[Path]:
        return input_files(ctx.cfg.material)

    def key_sections(self, cfg) -> tuple[str, ...]:
        return SECTIONS if cfg.material.generator == "measured" else key_sections(cfg)

    def code_files(self) -> list[Path]:
        from .render_blender import WORKER     # run by the worker's python, not imported
        return sorted({*super().code_files(), WORKER})

    def run(self, ctx: StageContext) -> None:
        try:
            if ctx.cfg.material.generator == "measured":
                import_dataset(ctx.cfg, ctx.out, self.code_key())
            else:
                render_dataset(ctx.cfg, ctx.out)
        except ds.DatasetError as e:
            raise StageError(str(e)) from None


STAGE = SynthStage()
