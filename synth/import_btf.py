"""`python -m synth.import_btf SOURCE [--material NAME] [options]`: import a measured BTF (a
UBO2014 .btf file, or a folder of EXR images with pairs.csv or pairs.json) as the dataset of a
material, then `make all MATERIAL=NAME` trains, exports, infers and benchmarks it.

The command registers the material in <build>/materials/NAME.yaml (generator "measured", the
source and the options below as its params) and runs its synth stage, which imports
(synth/importer.py): test and validation pairs drawn from the measured pairs, the rest to train
on, written as memory-mapped float16 caches with progress, resuming a killed import. A material
of config.yaml may be measured too: give it `generator: measured` and `params: {source: …}`.
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from types import SimpleNamespace

import yaml

from pipeline.config import (IMPORTED_DIR, OUTPUT_SPACES, ConfigError, build_root,
                             check_material_name, load_config)
from pipeline.console import get_logger
from pipeline.errors import UserError
from pipeline.io import write_bytes_atomic, write_text_atomic
from pipeline.stage import interrupted, make_context, report_user_error, run_stage

from .importer import COSINES, RESAMPLES, RGB_SCALES, import_params, open_source
from .stage import STAGE

log = get_logger("import")


def default_name(source: Path) -> str:
    stem = re.sub(r"[^a-z0-9_-]+", "-", source.resolve().name.lower().removesuffix(".btf"))
    return stem.strip("-_")[:64] or "measured"


def register(build: Path, name: str, entry: dict) -> Path:
    """Write <build>/materials/<name>.yaml (atomically); returns its path."""
    path = build / IMPORTED_DIR / f"{name}.yaml"
    text = ("# Registered by `python -m synth.import_btf`; `make all MATERIAL=%s` uses it.\n" % name
            + yaml.safe_dump({name: entry}, sort_keys=False))
    write_text_atomic(path, text)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m synth.import_btf", description=__doc__.split("\n\n")[0])
    ap.add_argument("source", help="a UBO2014 .btf file, or a folder of EXRs with pairs.csv/json")
    ap.add_argument("--material", default=None,
                    help="name of the new material (default: from the file name)")
    ap.add_argument("--profile", default="default", help="smoke | default | paper")
    ap.add_argument("--resolution", type=int, default=0,
                    help="texels per side of the dataset; 0 keeps the source's (area resampling)")
    ap.add_argument("--crop", type=int, nargs=3, metavar=("X", "Y", "SIZE"), default=None,
                    help="use the SIZE×SIZE square at column X, row Y of the source images")
    ap.add_argument("--resample", choices=RESAMPLES, default="none",
                    help="grid: train on the concentric synth.n_dirs grid resampled from the "
                         "measured training pairs; none: on the measured pairs")
    ap.add_argument("--cosine", choices=COSINES, default="file",
                    help="file: as the .btf header's cosine flag says (a folder: as_stored); "
                         "multiply: the source excludes cos θi, multiply it in")
    ap.add_argument("--rgb-scale", choices=RGB_SCALES, default="ignore",
                    help="apply: multiply the values by the .btf header's RGB scale (btflib "
                         "does not; ignore records it)")
    ap.add_argument("--output-space", choices=OUTPUT_SPACES, default="linear",
                    help="the model's output space (docs/model.md)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key (e.g. synth.heldout_pairs=32)")
    ap.add_argument("--build-dir", default=None, help="output root (default: $BTF_BUILD, else build/)")
    ap.add_argument("--force", action="store_true", help="import again from nothing")
    args = ap.parse_args(argv)
    ctx = None
    undo = None      # puts back what the registration replaced, should the import fail
    try:
        source = Path(args.source).expanduser().resolve()
        name = check_material_name(args.material or default_name(source))
        base = load_config(args.profile, None, build_dir=args.build_dir)
        # config.yaml's own materials are not replaced by an import.
        own = load_config(args.profile, None, imported=False).materials
        if name in own:
            raise ConfigError(f"material: {name!r} is defined in {base.source}; import under "
                              f"another name (--material NAME, or MATERIAL=NAME with make import)")
        entry = {"generator": "measured", "seed": 0, "output_space": args.output_space,
                 "params": {"source": str(source), "crop": list(args.crop) if args.crop else None,
                            "resolution": args.resolution, "resample": args.resample,
                            "cosine": args.cosine, "rgb_scale": args.rgb_scale}}
        # Check the options and the source before registering anything.
        import_params(SimpleNamespace(name=name, params=entry["params"]))
        open_source(source)
        build = build_root(args.build_dir)
        reg = build / IMPORTED_DIR / f"{name}.yaml"
        before = reg.read_bytes() if reg.is_file() else None
        undo = (lambda: write_bytes_atomic(reg, before)) if before is not None else (lambda: reg.unlink(missing_ok=True))
        path = register(build, name, entry)
        log.info(f"material {name}: registered in {path}")
        cfg = load_config(args.profile, name, args.overrides, build_dir=args.build_dir)
        ctx = make_context(STAGE, cfg, args.build_dir, args.force)
        run_stage(STAGE, ctx)
        undo = None
        log.info(f"{name}: dataset in {ctx.out}; next: make all MATERIAL={name}"
                 + (f" PROFILE={args.profile}" if args.profile != "default" else ""))
    except UserError as e:
        return report_user_error(e, "import")
    except KeyboardInterrupt:
        return interrupted("import", ctx.out if ctx else None)
    finally:
        if undo is not None:     # a failed or interrupted import leaves no material registered
            undo()
    return 0


if __name__ == "__main__":
    sys.exit(main())
