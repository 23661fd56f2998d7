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
import contextlib
import dataclasses
import errno
import fcntl
import hashlib
import os
import re
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from . import codegraph
from .config import REPO_ROOT, Config, ConfigError, build_root, load_config, section_hash
from .errors import EXIT_INTERRUPTED, EXIT_USER, UserError
from .console import get_logger
from .io import TMP_PREFIX, read_json, sha256_file, write_json_atomic, write_text_atomic

STAMP = ".stamp.json"
RESOLVED_CONFIG = "config.resolved.yaml"


class StageError(UserError):
    """A stage's input is missing or unusable; printed without a traceback."""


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

    def key_sections(self, cfg) -> tuple[str, ...]:
        """The config sections of the stage's key (its `sections` unless a setting selects
        more, as synth's renderer does)."""
        return self.sections

    def run(self, ctx: StageContext) -> None:
        raise NotImplementedError(f"stage {self.name!r} has no run()")

    def module(self) -> str:
        """The module that defines the stage, also when it runs as `python -m <module>` (where
        Python names it __main__)."""
        return defining_module(type(self))

    def code_files(self) -> list[Path]:
        """Python sources whose change reruns the stage: every project module the stage's
        module imports, directly or through others (pipeline/codegraph.py)."""
        return codegraph.closure_files(self.module())

    def native_targets(self) -> list:
        """The native binaries those modules define (pipeline.native.NativeTarget at module
        level): their sources and compiler flags decide results as much as the Python does."""
        return native_targets_of(codegraph.closure(self.module()))

    def code_key(self) -> str:
        """The code part of the stage's key: its Python closure, native sources and flags."""
        return code_digest(self.code_files(), self.native_targets())


def defining_module(cls) -> str:
    """cls.__module__, with __main__ resolved to the name it was run under (`-m name`)."""
    name = cls.__module__
    if name == "__main__":
        spec = getattr(sys.modules.get("__main__"), "__spec__", None)
        if spec is not None and spec.name:
            return spec.name
    return name


def native_targets_of(modules) -> list:
    """NativeTarget objects defined at module level in any of `modules` (imported to read them;
    only modules whose source mentions NativeTarget are)."""
    import importlib

    from .native import NativeTarget

    found = {}
    for name in modules:
        path = codegraph.module_file(name)
        if path is None or "NativeTarget(" not in path.read_text(encoding="utf-8"):
            continue
        mod = importlib.import_module(name)
        for value in vars(mod).values():
            if isinstance(value, NativeTarget):
                found[str(value.output)] = value
    return [found[k] for k in sorted(found)]


def code_digest(files, native=()) -> str:
    """sha256 over source files (their repository paths and contents) and the digests of
    native targets (sources and flags): the code part of a key."""
    h = hashlib.sha256()
    for f in files:
        f = Path(f).resolve()
        try:
            name = str(f.relative_to(REPO_ROOT))
        except ValueError:
            name = str(f)
        h.update(name.encode() + b"\0" + f.read_bytes() + b"\0")
    for t in native:
        h.update(b"native\0" + t.digest().encode())
    return h.hexdigest()


def _file_digest(name: str, path: Path, cache: dict) -> str:
    """Content hash, reusing the previous stamp's value when size and mtime are unchanged."""
    st = path.stat()
    prev = cache.get(name)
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


def input_name(path: Path, root: Path) -> str:
    """How a stamp names an input: relative to the material's folder when it lies inside it
    (another stage's output), so that a build folder keeps its stamps when it is moved or
    copied; absolute otherwise (a material's own image file)."""
    try:
        return Path(os.path.abspath(path)).relative_to(os.path.abspath(root)).as_posix()
    except ValueError:
        return str(path)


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
        name = input_name(p, ctx.root)
        inputs[name] = {"sha256": _file_digest(name, p, cache), "size": st.st_size,
                        "mtime_ns": st.st_mtime_ns}
    return {"stage": stage.name, "config": section_hash(ctx.cfg, stage.key_sections(ctx.cfg)),
            "inputs": inputs, "code": stage.code_key()}


def _producer(path: Path, ctx: StageContext) -> str:
    try:
        return path.resolve().relative_to(ctx.root.resolve()).parts[0]
    except (ValueError, IndexError):
        return "all"


def stage_files(folder: Path) -> list[Path]:
    """The files a stage left in its folder (its stamp, resolved config and temporaries
    excluded), sorted: what a later stage that reads the whole folder depends on."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    skip = {STAMP, RESOLVED_CONFIG}
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.name not in skip
                  and not p.name.startswith(TMP_PREFIX) and "__pycache__" not in p.parts)


def recorded_input_digest(stage_folder: Path, input_path: Path) -> str | None:
    """The sha256 that a stage's last successful run recorded for one of its inputs (None when
    the stage has no stamp or did not read that file)."""
    stamp = Path(stage_folder) / STAMP
    root = Path(stage_folder).parent
    want = Path(input_path).resolve()
    try:
        inputs = read_json(stamp)["key"]["inputs"]
        return next((v["sha256"] for p, v in inputs.items()
                     if (root / p if not Path(p).is_absolute() else Path(p)).resolve() == want),
                    None)
    except (FileNotFoundError, ValueError, KeyError, TypeError, AttributeError):
        return None


def _same_key(a: dict, b: dict) -> bool:
    strip = lambda k: {"stage": k.get("stage"), "config": k.get("config"), "code": k.get("code"),
                       "inputs": {p: v.get("sha256") for p, v in (k.get("inputs") or {}).items()}}
    return strip(a) == strip(b)


def _staging(out: Path, what: str) -> Path:
    """Sibling folder of a stage's outputs: where a forced run works ("force") and where the
    previous outputs wait while the new ones move in ("old"); hidden as temporaries."""
    return out.parent / f"{TMP_PREFIX}{out.name}.{what}"


def _remove(path: Path) -> None:
    """Delete a stage's folder of outputs; one that is a link (a folder shared from elsewhere)
    loses the link only, and what it points to stays."""
    if path.is_symlink():
        path.unlink()
    else:
        shutil.rmtree(path)


def _recover(out: Path, log) -> None:
    """Undo what a kill during a forced run left: a half-done staging folder is dropped, and
    previous outputs caught between the two renames of the swap are put back."""
    old, staging = _staging(out, "old"), _staging(out, "force")
    if old.is_dir():
        if out.is_dir():
            _remove(old)
        else:
            old.rename(out)
            log.info(f"{out}: restored the previous outputs (a forced run was interrupted)")
    if staging.is_dir():
        shutil.rmtree(staging)


def _swap_in(staging: Path, out: Path) -> None:
    """Make the complete outputs in `staging` the stage's outputs: the previous folder is moved
    aside, the new one renamed into place, then the previous one deleted."""
    old = _staging(out, "old")
    if os.path.lexists(out):     # a link whose folder is gone is moved aside too
        out.rename(old)
    staging.rename(out)
    if os.path.lexists(old):
        _remove(old)


def is_up_to_date(stage: Stage, ctx: StageContext) -> bool:
    """Whether run_stage would skip `stage` now (its stamp matches its key and its outputs are
    unchanged); False where an input is missing."""
    try:
        old = read_json(ctx.out / STAMP)
        key = stage_key(stage, ctx, old.get("key", {}).get("inputs"))
    except (FileNotFoundError, ValueError, OSError, StageError, AttributeError):
        return False
    return _same_key(old.get("key", {}), key) and _changed_output(ctx.out, old.get("outputs", {})) is None


LOCK_FILE = ".lock"
_HELD_LOCKS: set = set()     # material folders whose lock this process holds (re-entry)


@contextlib.contextmanager
def material_lock(root: Path, what: str, log):
    """One stage at a time per material folder, across processes: a second run waits here,
    with one line, until the first one's stage is done, then finds its work up to date instead
    of interleaving with it. flock: released when the holder exits, however it ends."""
    root = Path(root)
    key = str(root.resolve())
    if key in _HELD_LOCKS:
        yield
        return
    root.mkdir(parents=True, exist_ok=True)
    with open(root / LOCK_FILE, "a+") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "?"
            log.info(f"{what}: another run (pid {holder}) is working in {root}; waiting for it")
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        _HELD_LOCKS.add(key)
        try:
            yield
        finally:
            _HELD_LOCKS.discard(key)


def run_stage(stage: Stage, ctx: StageContext) -> bool:
    """Run `stage` unless it is up to date; returns True when it ran. Holds the material
    folder's lock (material_lock) meanwhile.

    With ctx.force the stage works from nothing in a staging folder beside its outputs (no
    resumed files, no checkpoint) and the complete result replaces the previous outputs only at
    the end; a forced run that is killed leaves the previous outputs and their stamp as they
    were."""
    log = get_logger(stage.name)
    with material_lock(ctx.root, stage.name, log):
        return _run_stage(stage, ctx, log)


def _run_stage(stage: Stage, ctx: StageContext, log) -> bool:
    _recover(ctx.out, log)
    if ctx.force:
        staging = _staging(ctx.out, "force")
        forced = dataclasses.replace(ctx, out=staging)
        key = stage_key(stage, forced)
        staging.mkdir(parents=True)
        try:
            elapsed = _execute(stage, forced, key)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)    # the previous outputs stay as they were
            raise
        _swap_in(staging, ctx.out)
        log.info(f"{stage.name}: done in {elapsed:.1f} s, from nothing (--force) -> {ctx.out}")
        return True
    stamp_path = ctx.out / STAMP
    old = None
    if stamp_path.is_file():
        try:
            old = read_json(stamp_path)
        except (ValueError, OSError):
            old = None
    key = stage_key(stage, ctx, (old or {}).get("key", {}).get("inputs"))
    if old and _same_key(old.get("key", {}), key):
        changed = _changed_output(ctx.out, old.get("outputs", {}))
        if changed is None:
            log.info(f"{stage.name}: up to date ({ctx.out}), skipped; --force reruns")
            return False
        log.info(f"{stage.name}: output {ctx.out / changed} missing or changed, rerunning")
    twin = _find_twin(stage, ctx, key)
    if twin is not None:
        _link_twin(twin, ctx, key)
        log.info(f"{stage.name}: the same inputs, settings and code as {twin}; linked its "
                 f"outputs instead of running -> {ctx.out}")
        return False
    ctx.out.mkdir(parents=True, exist_ok=True)
    if stamp_path.exists():
        stamp_path.unlink()
    _unshare(ctx.out)
    elapsed = _execute(stage, ctx, key)
    log.info(f"{stage.name}: done in {elapsed:.1f} s -> {ctx.out}")
    return True


# --------------------------------------------------------------------------------------------
# Outputs shared by content: a stage whose key (inputs, settings, code) equals that of the same
# stage of the same profile and material in another run (the default run or a named one) takes
# that run's outputs as hard links instead of computing them again, so an experiment on
# training settings never renders a dataset. Every writer replaces a file by renaming a new one
# over it, which leaves the other run's link as it was; a stage that runs again in a folder with
# shared files first gives each of them a private copy (_unshare), so that nothing it resumes
# or appends to in place writes through a link into another run's outputs.
# --------------------------------------------------------------------------------------------
LINKED_FROM = "linked_from"


def sibling_roots(root: Path) -> list[Path]:
    """The folders of the same profile and material in the other runs of the build folder:
    the default run's first, then the named runs' in name order."""
    root = Path(root)
    material, profile = root.name, root.parent.name
    named = len(root.parents) > 3 and root.parents[2].name == RUNS_DIR
    build = root.parents[3] if named else root.parents[1]
    found = [build / profile / material]
    runs = build / RUNS_DIR
    if runs.is_dir():
        found += sorted(r / profile / material for r in runs.iterdir() if r.is_dir())
    here = os.path.abspath(root)
    return [c for c in found if os.path.abspath(c) != here and c.is_dir()]


def _find_twin(stage: Stage, ctx: StageContext, key: dict) -> Path | None:
    """Another run's folder of this stage whose stamp has this key and whose outputs still
    hold what that stamp recorded; None if there is none."""
    for root in sibling_roots(ctx.root):
        out = root / stage.name
        try:
            stamp = read_json(out / STAMP)
        except (FileNotFoundError, ValueError, OSError):
            continue
        if (isinstance(stamp, dict) and _same_key(stamp.get("key", {}), key)
                and isinstance(stamp.get("outputs"), dict) and stamp["outputs"]
                and _changed_output(out, stamp["outputs"]) is None):
            return out
    return None


def _link_twin(twin: Path, ctx: StageContext, key: dict) -> None:
    """Make ctx.out hold hard links to twin's recorded outputs (copies where the file system
    refuses a link), with this run's resolved config and a stamp that says where they came
    from; built beside ctx.out and swapped in whole."""
    stamp = read_json(twin / STAMP)
    staging = _staging(ctx.out, "link")
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    try:
        for rel in stamp["outputs"]:
            src, dst = twin / rel, staging / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(src, dst)
            except OSError:
                shutil.copy2(src, dst)
        outputs = dict(stamp["outputs"])
        if RESOLVED_CONFIG in outputs:     # this run's own settings, not the twin's
            cfg_path = staging / RESOLVED_CONFIG
            cfg_path.unlink()
            write_text_atomic(cfg_path, yaml.safe_dump(ctx.cfg.to_dict(), sort_keys=True))
            st = cfg_path.stat()
            outputs[RESOLVED_CONFIG] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns,
                                        "sha256": sha256_file(cfg_path)}
        write_json_atomic(staging / STAMP, {**stamp, "key": key, "outputs": outputs,
                                            LINKED_FROM: str(twin)})
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    _swap_in(staging, ctx.out)


def _unshare(out: Path) -> None:
    """Give each file of `out` that has another link (an output taken from another run) a
    private copy of its own, renamed over the link: whatever the stage resumes from or writes
    in place is then this run's alone, and the other run's file is as it was."""
    for p in sorted(Path(out).rglob("*")):
        if p.is_file() and not p.is_symlink() and p.stat().st_nlink > 1:
            tmp = p.with_name(f"{TMP_PREFIX}{p.name}.unshare")
            shutil.copy2(p, tmp)
            os.replace(tmp, p)


def _execute(stage: Stage, ctx: StageContext, key: dict) -> float:
    """Run the stage into ctx.out and write its stamp last; returns the seconds it took."""
    write_text_atomic(ctx.out / RESOLVED_CONFIG, yaml.safe_dump(ctx.cfg.to_dict(), sort_keys=True))
    t0 = time.perf_counter()
    stage.run(ctx)
    elapsed = time.perf_counter() - t0
    write_json_atomic(ctx.out / STAMP, {"key": key, "outputs": _list_outputs(ctx.out),
                                        "seconds": round(elapsed, 3)})
    return elapsed


RUNS_DIR = "runs"
RUN_RECORD = "run.json"
_RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


def check_run_name(run: str) -> str:
    if not _RUN_NAME.fullmatch(run):
        raise ConfigError(f"run: {run!r} is not a usable run name; use letters, digits, '.', '_' "
                          f"and '-' (at most 64, starting with a letter or digit)")
    return run


def material_root(build: Path, profile: str, material: str, run: str | None = None) -> Path:
    """build/<profile>/<material> for the default run; build/runs/<run>/<profile>/<material>
    for a named run, so that an experiment never writes over the default run's outputs."""
    if run:
        return Path(build) / RUNS_DIR / check_run_name(run) / profile / material
    return Path(build) / profile / material


def record_run(root: Path, run: str, cfg: Config, overrides) -> None:
    """run.json of a named run: its name and the overrides it was last invoked with."""
    path = root / RUN_RECORD
    rec = {"run": run, "profile": cfg.profile, "material": cfg.material_name,
           "overrides": list(overrides)}
    try:
        prev = read_json(path)
    except (FileNotFoundError, ValueError):
        prev = None
    if isinstance(prev, dict) and {k: prev.get(k) for k in rec} == rec:
        return
    if isinstance(prev, dict) and prev.get("overrides") != rec["overrides"]:
        get_logger("run").info(f"run {run}: overrides {prev.get('overrides')} -> "
                               f"{rec['overrides']} (changed stages rerun)")
    root.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, {**rec, "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z")})


def make_context(stage: Stage, cfg: Config, build_dir=None, force: bool = False,
                 run: str | None = None) -> StageContext:
    root = material_root(build_root(build_dir), cfg.profile, cfg.material_name, run)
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
    ap.add_argument("--build-dir", default=None,
                    help="output root (default: $BTF_BUILD, else build/)")
    ap.add_argument("--run", default=None, metavar="NAME",
                    help="named run: outputs under <build>/runs/NAME/<profile>/<material>, "
                         "apart from the default run")
    ap.add_argument("--force", action="store_true",
                    help="do the stage's work again from nothing (no resumed files or "
                         "checkpoints); the previous outputs are replaced once it completes")
    return ap


def cli_name(stage: Stage) -> str:
    """The command that runs a stage: `python -m synth` for synth/stage.py's stage,
    `python -m train.export` for a stage defined in train/export.py."""
    module = stage.module()
    return "python -m " + (module[:-len(".stage")] if module.endswith(".stage") else module)


def report_user_error(e: UserError, name: str) -> int:
    """One line on stderr for a problem the user can act on; returns its exit code."""
    what = "config error" if isinstance(e, ConfigError) else "error"
    get_logger(name).error(f"{what}: {e}")
    return e.exit_code


# Write failures a user can act on (a full disk, a read-only or foreign folder): one line.
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM}


def report_os_error(e: OSError, name: str) -> int:
    """One line for a failed write: the path, the system's reason and what to do. Nothing
    written so far is lost: outputs are atomic, a rerun resumes."""
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        todo = "free some disk space (or move the outputs with BTF_BUILD=/elsewhere)"
    else:
        todo = "make the folder writable, or move the outputs with BTF_BUILD=/elsewhere"
    where = f" {e.filename}" if e.filename else ""
    get_logger(name).error(f"error: cannot write{where}: {e.strerror or e}; {todo}, then run the same "
                           f"command again to resume")
    return EXIT_USER


def interrupted(name: str, where: Path | None = None, forced: bool = False) -> int:
    """One line for Ctrl-C: what was kept and how to go on; exit code 130. A forced run works
    in a staging folder that is dropped, so it has nothing to resume: the previous outputs are
    as they were."""
    if forced:
        kept = f"the previous outputs in {where} are as they were; " if where else ""
        get_logger(name).error(f"{name}: interrupted. {kept}the forced run starts from nothing "
                               f"again when run again")
        return EXIT_INTERRUPTED
    kept = f"complete outputs in {where} are kept; " if where else ""
    get_logger(name).error(f"{name}: interrupted. {kept}run the same command again to resume "
                           f"(--force starts over)")
    return EXIT_INTERRUPTED


_INTERRUPT = {"pending": False}


def _on_sigint(signum, frame):
    # Ctrl-C raises KeyboardInterrupt where the program is, and, should that land in a bare
    # `except:` (Brevitas' __init__ wraps a torch call in one, so an interrupt during its import
    # was swallowed and the stage ran to the end), raises it again every half second until it
    # gets through.
    _INTERRUPT["pending"] = True
    signal.setitimer(signal.ITIMER_REAL, 0.5, 0.5)
    raise KeyboardInterrupt


def _on_alarm(signum, frame):
    if _INTERRUPT["pending"]:
        raise KeyboardInterrupt


def catch_interrupts() -> None:
    """Install the Ctrl-C handling of the CLIs (before any heavy import). Main thread only."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _on_sigint)
        signal.signal(signal.SIGALRM, _on_alarm)


def _interrupt_seen() -> None:
    """The interrupt got through: no more re-raising while the CLI reports it."""
    if _INTERRUPT["pending"]:
        signal.setitimer(signal.ITIMER_REAL, 0)
        _INTERRUPT["pending"] = False


def cli_main(name: str, main, argv=None) -> int:
    """Run a non-stage command main(argv) -> int with the stages' handling of user errors and
    Ctrl-C (benchmarks, reports, the build CLIs)."""
    catch_interrupts()
    try:
        return int(main(argv) or 0)
    except UserError as e:
        return report_user_error(e, name)
    except OSError as e:
        if e.errno not in _WRITE_ERRNOS:
            raise
        return report_os_error(e, name)
    except KeyboardInterrupt:
        _interrupt_seen()
        return interrupted(name)


def stage_main(stage: Stage, argv=None, add_arguments=None, configure=None) -> int:
    """CLI entry of a stage: `python -m <stage> --material M --profile P [--set k=v] [--force]`.
    A stage with options of its own adds them with add_arguments(parser) and builds the stage
    from the parsed arguments with configure(stage, args) -> Stage. A UserError anywhere below
    (config, dataset, export, build, training) prints one line and exits with its code; Ctrl-C
    prints what was kept and exits 130."""
    catch_interrupts()
    ap = parser(cli_name(stage), (type(stage).__doc__ or "").strip())
    if add_arguments:
        add_arguments(ap)
    args = ap.parse_args(argv)
    ctx = None
    try:
        if configure:
            stage = configure(stage, args)
        cfg = load_config(args.profile, args.material, args.overrides, args.config,
                          build_dir=args.build_dir)
        ctx = make_context(stage, cfg, args.build_dir, args.force, args.run)
        if args.run:
            record_run(ctx.root, args.run, cfg, args.overrides)
        run_stage(stage, ctx)
    except UserError as e:
        return report_user_error(e, stage.name)
    except OSError as e:
        if e.errno not in _WRITE_ERRNOS:
            raise
        return report_os_error(e, stage.name)
    except KeyboardInterrupt:
        _interrupt_seen()
        return interrupted(stage.name, ctx.out if ctx else None, bool(ctx and ctx.force))
    return 0
