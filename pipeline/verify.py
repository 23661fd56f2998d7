"""`python -m pipeline.verify --material M --profile P` (`make verify`): hash every output of
every stage of a material's folder again and compare it with what the stage's stamp recorded.

A stage trusts a file whose size and mtime are as recorded (so that an up-to-date check costs
no hashing); bit rot that keeps both is found only here. Each stage gets one line: how many
files matched, or which are missing or changed. Exit 1 when any is, 0 otherwise; nothing is
written or rerun (the stage whose output changed reruns by itself once the file's mtime moves,
or with FORCE=1)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import build_root, load_config
from .console import get_logger
from .io import read_json, sha256_file
from .stage import STAMP, cli_main, material_root

log = get_logger("verify")


def verify(root: Path) -> dict:
    """{stage folder name: {"files": n, "missing": [...], "changed": [...]}} for every folder
    of `root` that holds a stamp."""
    report = {}
    for stamp in sorted(Path(root).glob(f"*/{STAMP}")):
        folder = stamp.parent
        try:
            outputs = read_json(stamp).get("outputs", {})
        except (ValueError, OSError, AttributeError) as e:
            report[folder.name] = {"files": 0, "missing": [], "changed": [], "error": f"unreadable stamp: {e}"}
            continue
        missing, changed = [], []
        for rel, rec in outputs.items():
            p = folder / rel
            if not p.is_file():
                missing.append(rel)
            elif not isinstance(rec, dict) or sha256_file(p) != rec.get("sha256"):
                changed.append(rel)
        report[folder.name] = {"files": len(outputs), "missing": missing, "changed": changed}
    return report


def _main(argv) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.verify", description=__doc__)
    ap.add_argument("--material", default=None)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--build-dir", default=None)
    ap.add_argument("--run", default=None)
    args = ap.parse_args(argv)
    cfg = load_config(args.profile, args.material, build_dir=args.build_dir)
    root = material_root(build_root(args.build_dir), cfg.profile, cfg.material_name, args.run)
    report = verify(root)
    if not report:
        log.error(f"verify: no stage outputs in {root} (make all PROFILE={cfg.profile} "
                  f"MATERIAL={cfg.material_name} makes them)")
        return 1
    bad = 0
    for name, r in report.items():
        if r.get("error"):
            bad += 1
            log.error(f"verify: {root / name}: {r['error']}")
        elif r["missing"] or r["changed"]:
            bad += 1
            what = [f"changed: {p}" for p in r["changed"]] + [f"missing: {p}" for p in r["missing"]]
            log.error(f"verify: {root / name}: {len(what)} of {r['files']} files differ from the stamp "
                      f"({'; '.join(what[:5])}{' ...' if len(what) > 5 else ''}); make {name} FORCE=1 "
                      f"redoes it")
        else:
            log.info(f"verify: {root / name}: {r['files']} files match their stamp")
    return 1 if bad else 0


def main(argv=None) -> int:
    return cli_main("verify", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
