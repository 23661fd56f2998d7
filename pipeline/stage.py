"""Stage runner: runs a stage only when its inputs, its config sections or its code changed.

A stage declares the config sections it reads and the files of earlier stages it consumes. Its
key is the sha256 of those sections, of the content of those files and of the stage package's
Python sources. After a successful run the runner writes `.stamp.json` (atomically, last) with the
key and the sha256 of every output; a later run with the same key whose outputs still hold the
recorded content is skipped with one line (an output whose size or mtime moved is hashed again).
The stamp is deleted before a run starts, so a stage that is killed mid-way leaves none and runs
again (and each stage resumes its own partial work).
"""
from __future__ import annotations

import argparse
import hashlib
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from .config import REPO_ROOT, Config, ConfigError, load_config, section_hash
from .console import get_logger
from .io import TMP_PREFIX, read_json, sha256_file, write_json_atomic, write_text_atomic

STAMP = ".stamp.json"
RESOLVED_CONFIG = "config.resolved.yaml"
EXIT_STAGE = 1


class StageError(Exception):
    """A problem a user can act on (missing or bad input); printed without a traceback."""


@dataclass(frozen=True)
class StageContext:
    cfg: Config
    root: Path          # build/<profile>/<material>
    out: Path           # root/<stage name>
    force: bool = False

    def dir(self, name: str) -> Path:
        """Folder of another stage of the same profile and material."""
        return self.root / name


class Stage:
    """Base class: set `name` and `sections`, override `inputs` and `run`."""

    name: str = ""
    sections: tuple[str, ...] = ()

    def inputs(self, ctx: StageContext) -> list[Path]:
        return []

    def run(self, ctx: StageContext) -> None:
        raise NotImplementedError(f"stage {self.name!r} has no run()")

    def code_files(self) -> list[Path]:
        """Python sources whose change reruns the stage: the package the stage class lives in."""
        mod = sys.modules[type(self).__module__]
        pkg = Path(mod.__file__).resolve().parent
        return sorted(p for p in pkg.rglob("*.py") if "__pycache__" not in p.parts)


def code_digest(files) -> str:
    """sha256 over source files (their repository paths and contents): the code part of a key."""
    h = hashlib.sha256()
    for f in files:
        f = Path(f).resolve()
        try:
            name = str(f.relative_to(REPO_ROOT))
        except ValueError:
            name = str(f)
        h.update(name.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def _file_digest(path: Path, cache: dict) -> str:
    """Content hash, reusing the previous stamp's value when size and mtime are unchanged."""
    st = path.stat()
    prev = cache.get(str(path))
    if prev and prev.get("size") == st.st_size and prev.get("mtime_ns") == st.st_mtime_ns:
        return prev["sha256"]
    return sha256_file(path)


def _list_outputs(out: Path) -> dict[str, dict]:
    files = {}
    for p in sorted(out.rglob("*")):
        if p.is_file() and p.name != STAMP and not p.name.startswith(TMP_PREFIX):
            st = p.stat()
            files[str(p.relative_to(out))] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns,
                                              "sha256": sha256_file(p)}
    return files


def _changed_output(out: Path, outputs: dict) -> str | None:
    """First recorded output that is missing or whose content changed. Files whose size and
    mtime are as recorded are trusted; any other is hashed again."""
    for rel, rec in outputs.items():
        p = out / rel
        if not p.is_file():
            return rel
        st = p.stat()
        if not isinstance(rec, dict) or st.st_size != rec.get("size"):
            return rel
        if st.st_mtime_ns != rec.get("mtime_ns") and sha256_file(p) != rec.get("sha256"):
            return rel
    return None


def stage_key(stage: Stage, ctx: StageContext, cache: dict | None = None) -> dict:
    cache = cache or {}
    inputs = {}
    for p in stage.inputs(ctx):
        p = Path(p)
        if not p.is_file():
            raise StageError(f"{stage.name}: input {p} is missing; run the stage that makes it "
                             f"first (make {_producer(p, ctx)} PROFILE={ctx.cfg.profile} "
                             f"MATERIAL={ctx.cfg.material_name})")
        st = p.stat()
        inputs[str(p)] = {"sha256": _file_digest(p, cache), "size": st.st_size,
                          "mtime_ns": st.st_mtime_ns}
    return {"stage": stage.name, "config": section_hash(ctx.cfg, stage.sections),
            "inputs": inputs, "code": code_digest(stage.code_files())}


def _producer(path: Path, ctx: StageContext) -> str:
    try:
        return path.resolve().relative_to(ctx.root.resolve()).parts[0]
    except (ValueError, IndexError):
        return "all"


def _same_key(a: dict, b: dict) -> bool:
    strip = lambda k: {"stage": k.get("stage"), "config": k.get("config"), "code": k.get("code"),
                       "inputs": {p: v.get("sha256") for p, v in (k.get("inputs") or {}).items()}}
    return strip(a) == strip(b)


def run_stage(stage: Stage, ctx: StageContext) -> bool:
    """Run `stage` unless it is up to date; returns True when it ran."""
    log = get_logger(stage.name)
    stamp_path = ctx.out / STAMP
    old = None
    if stamp_path.is_file():
        try:
            old = read_json(stamp_path)
        except (ValueError, OSError):
            old = None
    key = stage_key(stage, ctx, (old or {}).get("key", {}).get("inputs"))
    if old and not ctx.force and _same_key(old.get("key", {}), key):
        changed = _changed_output(ctx.out, old.get("outputs", {}))
        if changed is None:
            log.info(f"{stage.name}: up to date ({ctx.out}), skipped; --force reruns")
            return False
        log.info(f"{stage.name}: output {ctx.out / changed} missing or changed, rerunning")
    ctx.out.mkdir(parents=True, exist_ok=True)
    if stamp_path.exists():
        stamp_path.unlink()
    write_text_atomic(ctx.out / RESOLVED_CONFIG, yaml.safe_dump(ctx.cfg.to_dict(), sort_keys=True))
    t0 = time.perf_counter()
    stage.run(ctx)
    elapsed = time.perf_counter() - t0
    write_json_atomic(stamp_path, {"key": key, "outputs": _list_outputs(ctx.out),
                                   "seconds": round(elapsed, 3)})
    log.info(f"{stage.name}: done in {elapsed:.1f} s -> {ctx.out}")
    return True


def make_context(stage: Stage, cfg: Config, build_dir=None, force: bool = False) -> StageContext:
    build = Path(build_dir) if build_dir else Path(os.environ.get("BTF_BUILD", REPO_ROOT / "build"))
    root = build / cfg.profile / cfg.material_name
    return StageContext(cfg=cfg, root=root, out=root / stage.name, force=force)


def parser(prog: str, description: str = "") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description=description)
    ap.add_argument("--material", default=os.environ.get("MATERIAL") or None,
                    help="material name from config.yaml's materials table")
    ap.add_argument("--profile", default=os.environ.get("PROFILE") or "default",
                    help="smoke | default | paper (config.yaml profiles)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a setting, e.g. --set train.epochs=20 (repeatable)")
    ap.add_argument("--config", default=None, help="config file (default: config.yaml)")
    ap.add_argument("--build-dir", default=None, help="output root (default: build/)")
    ap.add_argument("--force", action="store_true", help="run even when up to date")
    return ap


def stage_main(stage: Stage, argv=None, add_arguments=None, configure=None) -> int:
    """CLI entry of a stage: `python -m <stage> --material M --profile P [--set k=v] [--force]`.
    A stage with options of its own adds them with add_arguments(parser) and builds the stage
    from the parsed arguments with configure(stage, args) -> Stage."""
    ap = parser(f"python -m {stage.name}", (type(stage).__doc__ or "").strip())
    if add_arguments:
        add_arguments(ap)
    args = ap.parse_args(argv)
    if configure:
        stage = configure(stage, args)
    log = get_logger(stage.name)
    try:
        cfg = load_config(args.profile, args.material, args.overrides, args.config)
        ctx = make_context(stage, cfg, args.build_dir, args.force)
        run_stage(stage, ctx)
    except ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        return e.exit_code
    except StageError as e:
        log.error(f"error: {e}")
        return EXIT_STAGE
    return 0
