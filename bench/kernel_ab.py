"""The compiled emulator of this tree against the one of an earlier commit, side by side in one
run (`python -m bench.kernel_ab --against COMMIT`, `make kernel-ab AGAINST=COMMIT`).

The earlier library is built from that commit's sources (`git show`, the same compiler flags)
into a temporary folder, beside that commit's loader (infer_cuda/emulator.py, which lays out
the planes and fills the model struct as that library reads them). Each round is one worker
process that loads both libraries side by side (the baseline through its own loader, under a
module name of its own), and times `evaluate(uv, wo, wi)` from directions on a 1920x1080
frame for every width, thread count and frame (random inputs, and a rendered plane): the two
libraries' calls interleaved, `repeats` each after a warm-up, wall time, output preallocated,
so that the drift of a shared machine hits both alike (separate processes measured up to 10%
apart from one run to the next here). The rounds alternate which library goes first. The
report gives, per case, each library's median over all its calls, the fastest and slowest
call, and the ratio of the medians; the output hashes of the two libraries must agree (the
contract's bytes).

Writes build/benchmarks/kernel_ab.{json,md} with the machine, versions and both commits. The
exports are random ones of the trained export's plane shapes (or of the defaults), one per
width, the same in every worker.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.results import commit, jsonable, machine, versions
from pipeline.config import REPO_ROOT, build_root
from pipeline.console import get_logger
from pipeline.errors import UserError

log = get_logger("bench.kernel_ab")


LOADER = Path("infer_cuda/emulator.py")   # what fills the library's model struct


def build_library(rev: str, out_dir: Path) -> tuple[Path, Path, str]:
    """The compiled emulator of commit `rev`, built from its own sources with this tree's flags,
    and that commit's loader (infer_cuda/emulator.py), which fills the library's model struct
    as that library reads it (the struct's layout and the planes' SIMD layout may differ
    between commits); and how the library was had: 'compiled', or 'copied' where the commit's
    sources are this tree's byte for byte (the same compile: a copy of this tree's build, a
    file of its own so that both load with their own handles)."""
    from infer_cuda.build import CPU
    from pipeline.native import NativeTarget

    src = out_dir / "src"
    files = []
    for rel in [Path(path).resolve().relative_to(REPO_ROOT) for path in CPU.sources] + [LOADER]:
        r = subprocess.run(["git", "-C", str(REPO_ROOT), "show", f"{rev}:{rel.as_posix()}"],
                           capture_output=True)
        if r.returncode != 0:
            raise UserError(f"--against {rev}: no {rel} at that commit "
                            f"({r.stderr.decode(errors='replace').strip()})")
        dst = src / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(r.stdout)
        files.append(dst)
    lib = out_dir / "libqtp_cpu.so"
    if all(Path(t).read_bytes() == f.read_bytes() for t, f in zip(CPU.sources, files[:-1], strict=True)):
        log.info(f"the emulator's sources at {rev[:12]} are this tree's: a copy of its build")
        tmp = lib.with_name(".tmp-" + lib.name)
        shutil.copyfile(CPU.build(), tmp)
        os.replace(tmp, lib)
        return lib, files[-1], "copied"
    compiled = tuple(src / Path(p).resolve().relative_to(REPO_ROOT) for p in CPU.compiled)
    NativeTarget(f"compiled emulator at {rev}", lib, compiled, tuple(files[:-1])).build(force=True)
    return lib, files[-1], "compiled"


def _exports(folder: Path, widths, like: Path | None, bits: int | None = None) -> dict[int, Path]:
    """Random exports per width with the trained export's plane shapes and output-layer input
    bits (`bits` when given; else 8 without a trained export). One weight scale per layer, which
    an emulator from before format 4 reads too (_legacy_scales); one from format 4 on runs the
    same per-row arithmetic whatever the rows hold."""
    from bench.synthetic import random_export
    from pipeline.reference import INPUT_BITS, layer_sizes, output_input_bits

    res, hd, trained_bits = 128, 50, INPUT_BITS
    if like is not None and (like / "model.json").is_file():
        from infer_cuda import emulator as emu
        m = emu.load(like).model
        res, hd, trained_bits = m.plane_u.shape[1], m.plane_h.shape[1], output_input_bits(m)
    return {w: random_export(folder / f"w{w}", seed=w, resolution=res, hd_resolution=hd,
                             sizes=layer_sizes(w), output_input_bits=bits or trained_bits,
                             weight_scale="tensor")
            for w in widths}


def _legacy_scales(load_export):
    """This tree's export loader for an emulator from before format 4, which reads one deq and
    one s_w per layer: the model with those as float32 [L], refused where a layer's rows differ."""
    import dataclasses

    def load(folder):
        m = load_export(folder)
        if any(np.any(r != r[0]) for r in (*m.deq, *m.s_w)):
            raise UserError(f"{folder}: a weight scale per output row, which the baseline's emulator "
                            f"(before format 4) cannot run")
        return dataclasses.replace(m, deq=np.array([r[0] for r in m.deq], np.float32),
                                   s_w=np.array([r[0] for r in m.s_w], np.float32))
    return load


def _load_emulator(name: str, lib: str, loader: str | None):
    """An emulator module bound to library `lib`: this tree's infer_cuda.emulator (loader None),
    or the module of the file `loader` under a name of its own, its library loaded while
    infer_cuda.build hands out `lib` (so both live in one process, each with its own handle)."""
    import importlib.util

    import infer_cuda.build as build

    if loader is None:
        from infer_cuda import emulator as emu
        emu.native_library()
        return emu

    class _Given:
        def build(self, force=False):
            return Path(lib)

    real = build.CPU
    build.CPU = _Given()
    try:
        spec = importlib.util.spec_from_file_location(f"kernel_ab_{name}_emulator", loader)
        emu = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = emu   # as an import would (dataclasses look their module up)
        spec.loader.exec_module(emu)
        if not hasattr(emu, "MAX_HIDDEN"):     # before format 4: one deq per layer in its model struct
            emu.load_export = _legacy_scales(emu.load_export)
        emu.native_library()
    finally:
        build.CPU = real
    return emu


def _frames(pixels: int, names) -> dict:
    """The frames to time: uniform random inputs, and bench.infer_bench's scene frame (a tiled
    plane under a perspective camera, one light) of about the same size."""
    from bench.infer_bench import scene_frame

    rng = np.random.default_rng(0)
    frames = {}
    for name in names:
        if name == "random":
            frames[name] = (rng.uniform(0, 1, (pixels, 2)).astype(np.float32),
                            rng.normal(size=(pixels, 3)).astype(np.float32),
                            rng.normal(size=(pixels, 3)).astype(np.float32))
        else:
            w = max(1, int(round((pixels * 16 / 9) ** 0.5)))
            frames[name] = tuple(a[:pixels] for a in scene_frame(w, -(-pixels // w)))
    return frames


def worker(libs: list, exports: dict, threads, repeats: int, pixels: int, frames) -> dict:
    """In a process of its own: every library of `libs` ({name, lib, loader}) loaded side by
    side, and for every (width, threads, frame) their evaluate calls interleaved, `repeats`
    rounds after a warm-up (bench.timing.interleaved), so that drift of the machine hits both
    alike; each library's output hashed."""
    from bench.timing import interleaved

    mods = {e["name"]: _load_emulator(e["name"], e["lib"], e.get("loader")) for e in libs}
    inputs = _frames(pixels, frames)
    rows = []
    for width, ex in exports.items():
        for t in threads:
            ems = {name: mod.load(Path(ex), threads=t) for name, mod in mods.items()}
            for frame, (uv, wo, wi) in inputs.items():
                outs = {name: np.empty((len(uv), 3), np.float32) for name in ems}
                timed = interleaved([lambda em=em, o=outs[name]: em.evaluate(uv, wo, wi, out=o)
                                     for name, em in ems.items()], 1, repeats)
                for (name, em), e in zip(ems.items(), timed):
                    rows.append({"name": name, "width": int(width), "threads": t, "frame": frame,
                                 "seconds": e["repeat_s"], "isa": em.isa_used,
                                 "sha256": hashlib.sha256(outs[name].tobytes()).hexdigest()})
    return {"rows": rows}


def _run_worker(libs: list, exports: dict, threads, repeats: int, pixels: int, frames) -> dict:
    spec = json.dumps({"libs": libs, "exports": {str(k): str(v) for k, v in exports.items()},
                       "threads": list(threads), "repeats": repeats, "pixels": pixels, "frames": list(frames)})
    r = subprocess.run([sys.executable, "-m", "bench.kernel_ab", "--worker", spec], cwd=REPO_ROOT,
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise UserError(f"bench.kernel_ab: the worker failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def summarize(samples: dict, pixels: int) -> list[dict]:
    """samples[(name, width, threads, frame)] = (seconds, output hashes, ISA) -> a row per
    (width, threads, frame)."""
    keys = sorted({(w, t, f) for _, w, t, f in samples})
    rows = []
    for w, t, f in keys:
        row = {"width": w, "threads": t, "frame": f}
        for name in ("baseline", "this"):
            secs, hashes, isa = samples[(name, w, t, f)]
            med = float(np.median(secs))
            row[name] = {"median_s": med, "min_s": min(secs), "max_s": max(secs), "calls": len(secs),
                         "samples_per_s": pixels / med, "isa": isa, "sha256": sorted(set(hashes))}
        row["speedup"] = row["baseline"]["median_s"] / row["this"]["median_s"]
        row["same_bytes"] = row["baseline"]["sha256"] == row["this"]["sha256"] and len(row["this"]["sha256"]) == 1
        rows.append(row)
    return rows


def markdown(doc: dict) -> str:
    m = doc["machine"]
    lines = ["# The compiled emulator against an earlier commit (bench.kernel_ab)", "",
             f"Machine: {m.get('cpu')}, {m.get('cpu_count')} cores. This tree: "
             f"{str(doc['commit']['commit'])[:12]}{' (uncommitted changes)' if doc['commit']['dirty'] else ''}; "
             f"baseline: {doc['against']} ({str(doc['against_commit'])[:12]}"
             f"{', its sources this tree’s: a copy of this build' if doc.get('baseline_build') == 'copied' else ''}"
             f"). {doc['rounds']} rounds, "
             f"each a worker process with both libraries loaded, their calls interleaved, {doc['repeats']} "
             f"calls each per round after a warm-up: evaluate(uv, wo, wi) from directions on a "
             f"{doc['pixels']:,}-sample frame (random: uniform inputs; scene: a tiled plane under a "
             "perspective camera, one light), wall time, output preallocated.", "",
             "| width | threads | frame | ISA | baseline M samples/s (ms per frame, fastest–slowest) | this tree | "
             "speedup (ratio of medians) | same bytes |", "|---|---|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        def cell(e):
            return (f"{e['samples_per_s'] / 1e6:.3g} ({e['median_s'] * 1e3:.3g}, "
                    f"{e['min_s'] * 1e3:.3g}–{e['max_s'] * 1e3:.3g})")
        lines.append(f"| {r['width']} | {r['threads']} | {r['frame']} | {r['this']['isa']} | {cell(r['baseline'])} | "
                     f"{cell(r['this'])} | {r['speedup']:.3f}× | {'yes' if r['same_bytes'] else 'NO'} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.kernel_ab", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", help="the earlier commit (or any git revision)")
    ap.add_argument("--widths", default="16,32,64")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per round and case")
    ap.add_argument("--pixels", type=int, default=1920 * 1080)
    ap.add_argument("--frames", default="random,scene", help="comma-separated: random, scene")
    ap.add_argument("--output-input-bits", type=int, default=None,
                    help="the exports' output-layer input bits (default: the trained export's; a "
                         "library from before format 3 gives other bytes for more than 8)")
    ap.add_argument("--build-dir", default=None)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        spec = json.loads(args.worker)
        res = worker(spec["libs"], spec["exports"], spec["threads"], spec["repeats"], spec["pixels"],
                     spec["frames"])
        print(json.dumps(res))
        return 0
    if not args.against:
        raise UserError("bench.kernel_ab: --against COMMIT is needed (the library to compare with)")
    try:
        widths = [int(w) for w in args.widths.split(",")]
        threads = [int(t) for t in args.threads.split(",")]
    except ValueError:
        raise UserError(f"--widths {args.widths!r} / --threads {args.threads!r}: comma-separated integers") from None
    from pipeline.reference import HIDDEN_WIDTHS
    if any(w not in HIDDEN_WIDTHS for w in widths) or any(t < 1 for t in threads):
        raise UserError(f"--widths: each one of {HIDDEN_WIDTHS}; --threads: each at least 1")
    if args.rounds < 1 or args.repeats < 1 or args.pixels < 1:
        raise UserError("--rounds, --repeats and --pixels must be at least 1")
    frames = [f for f in args.frames.split(",") if f]
    if not frames or any(f not in ("random", "scene") for f in frames):
        raise UserError(f"--frames {args.frames!r}: comma-separated, each random or scene")
    from pipeline.reference import OUTPUT_INPUT_BITS
    if args.output_input_bits is not None and args.output_input_bits not in OUTPUT_INPUT_BITS:
        raise UserError(f"--output-input-bits {args.output_input_bits}: one of "
                        f"{', '.join(map(str, OUTPUT_INPUT_BITS))}")
    r = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--verify", f"{args.against}^{{commit}}"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise UserError(f"--against {args.against}: not a commit of this repository")
    against_commit = r.stdout.strip()
    build = build_root(args.build_dir)
    from infer_cuda.build import CPU
    this_lib = CPU.build()
    with tempfile.TemporaryDirectory(prefix="kernel-ab-") as tmp:
        tmp = Path(tmp)
        log.info(f"building the compiled emulator of {args.against} ({against_commit[:12]})")
        base_lib, base_loader, base_build = build_library(against_commit, tmp / "baseline")
        exports = _exports(tmp / "exports", widths, build / "default" / "leather" / "export",
                           args.output_input_bits)
        samples: dict = {}
        libs = [{"name": "baseline", "lib": str(base_lib), "loader": str(base_loader)},
                {"name": "this", "lib": str(this_lib), "loader": None}]
        for k in range(args.rounds):
            res = _run_worker(libs if k % 2 == 0 else libs[::-1], exports, threads, args.repeats,
                              args.pixels, frames)
            for row in res["rows"]:
                key = (row["name"], row["width"], row["threads"], row["frame"])
                secs, hashes, _ = samples.get(key, ([], [], None))
                samples[key] = (secs + row["seconds"], hashes + [row["sha256"]], row["isa"])
            log.info(f"round {k + 1}/{args.rounds} done")
    rows = summarize(samples, args.pixels)
    doc = {"against": args.against, "against_commit": against_commit, "baseline_build": base_build,
           "commit": commit(),
           "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "rounds": args.rounds,
           "repeats": args.repeats, "pixels": args.pixels, "rows": rows, "machine": machine(),
           "versions": versions(),
           "frames": frames,
           "what": "evaluate(uv, wo, wi) from directions, wall time per call, both libraries in one "
                   "process, calls interleaved"}
    from pipeline.io import write_json_atomic, write_text_atomic
    out = build / "benchmarks"
    write_json_atomic(out / "kernel_ab.json", jsonable(doc))
    write_text_atomic(out / "kernel_ab.md", markdown(doc))
    for row in rows:
        log.info(f"width {row['width']}, {row['threads']} thread(s), {row['frame']} frame: {row['speedup']:.3f}x "
                 f"({row['baseline']['samples_per_s'] / 1e6:.3g} -> {row['this']['samples_per_s'] / 1e6:.3g} "
                 f"M samples/s), same bytes: {row['same_bytes']}")
    if not all(r["same_bytes"] for r in rows):
        log.error("the two libraries gave different bytes: not the same contract (or not the same model struct)")
        return 1
    log.info(f"-> {out / 'kernel_ab.json'}")
    return 0


if __name__ == "__main__":
    from pipeline.stage import cli_main

    sys.exit(cli_main("bench.kernel_ab", main))
