"""GPU check, run by infer_cuda/gpu_check.sh on a machine with an NVIDIA GPU: kernel against the
compiled emulator byte for byte, both kernels (dp4a and tensor-core mma), on random inputs and on a held-out set (count of differing
values), from network inputs in each packing and from directions,
with U tiled and with U synthesized (docs/synthesis.md), and CUDA-event timings of
1920x1080 and 3840x2160 frames for both dequant variants, without and with synthesis.
Writes one JSON (default build/benchmarks/gpu_check.json), after each part, so that a check cut
short still leaves the comparisons made so far; the timings come after every comparison.

The CUDA programs are built for the GPU found (nvidia-smi's compute capability) and nothing
else, into build/infer_cuda/*_sm<cc>. `--host` (make gpu-check-dry) runs the same comparisons
where no GPU is, through the programs' --host mode (the kernels' code on the CPU) of an sm_90
compile-check build, with fewer samples and no timings: it tests this script itself."""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from infer_cuda import emulator as emu
from infer_cuda import kernel
from bench.synthetic import random_export, special_direction_pairs
from pipeline.config import REPO_ROOT
from pipeline.directions import heldout_pairs
from pipeline.io import write_json_atomic
from pipeline import reference as ref
from pipeline.reference import network_inputs, texel_uv


RUN = {"host": False, "exe": None, "shell_exe": None}   # set by main: the programs and the mode


def compare(export: Path, six: tuple, repeats: int) -> dict:
    """Kernel against the compiled emulator for each input packing, dequant variant and (format
    2) with synthesis; six = (uv, h2, d2) float32, packed here in each packing."""
    out = {}
    has_tables = emu.load(export).model.synthesis is not None
    for packing in kernel.PACKINGS:
        packed = kernel.pack_inputs(*six, packing)
        for synth in (False, True) if has_tables else (False,):
            em = emu.load(export, synthesis=synth)
            for dq in emu.DEQUANTS:
                want = em.infer(*kernel.unpack_inputs(packed), dequant=dq)
                for kname in kernel.KERNELS:
                    rgb, info = kernel.run_kernel(export, packed, dequant=dq, repeats=repeats, warmup=1,
                                                  synthesis=synth, kernel=kname, host=RUN["host"],
                                                  exe=RUN["exe"])
                    out[f"{kname}_{packing}_{dq}" + ("_synthesis" if synth else "")] = _agreement(rgb, want, info)
    return out


def _agreement(rgb: np.ndarray, want: np.ndarray, info: dict) -> dict:
    diff = rgb.view(np.uint32) != want.view(np.uint32)
    return {"values": int(diff.size), "differing_values": int(diff.sum()),
            "max_abs_diff": float(np.max(np.abs(rgb - want))) if diff.any() else 0.0,
            "kernel_ms_median": info.get("input_kernel_ms_median"), "device": info.get("device")}


def compare_directions(export: Path, uv: np.ndarray, wo: np.ndarray, wi: np.ndarray, repeats: int) -> dict:
    """The dirs packing (the kernel maps the directions itself) against the compiled
    emulator's evaluate, for each dequant variant and (format 2) with synthesis."""
    out = {}
    has_tables = emu.load(export).model.synthesis is not None
    packed = kernel.pack_directions(uv, wo, wi)
    for synth in (False, True) if has_tables else (False,):
        em = emu.load(export, synthesis=synth)
        for dq in emu.DEQUANTS:
            want = em.evaluate(uv, wo, wi, dequant=dq)
            for kname in kernel.KERNELS:
                rgb, info = kernel.run_kernel(export, packed, dequant=dq, repeats=repeats, warmup=1,
                                              synthesis=synth, lift=em.lift, kernel=kname,
                                              host=RUN["host"], exe=RUN["exe"])
                out[f"{kname}_dirs_{dq}" + ("_synthesis" if synth else "")] = _agreement(rgb, want, info)
    return out


def heldout_inputs(export: Path, k: int, resolution: int, seed: int) -> tuple:
    """Every texel of K held-out (view, light) pairs as (uv, h2, d2) float32."""
    em = emu.load(export)
    pairs = heldout_pairs(k, seed, lift=em.lift, dtype=np.float32)
    h2, d2 = network_inputs(pairs.wo, pairs.wi, em.lift)
    uv = texel_uv(resolution)
    n = len(uv)
    return (np.tile(uv, (k, 1)).astype(np.float32), np.repeat(h2, n, 0).astype(np.float32),
            np.repeat(d2, n, 0).astype(np.float32))


def shell_check(repeats: int) -> dict:
    """The CUDA shell tracer (shell_trace.cu) against the compiled CPU tracer, byte for byte on
    every output, and its kernel time, for a grazing 1920x1080 perspective camera over a random
    height field of 256² texels on the plane patch, the same camera over 8 periods of it tiled
    and synthesized (shell.Surface, docs/synthesis.md), and a camera across the cylinder
    (docs/shell.md); with and without the coarse level."""
    from infer_cuda import build, shell
    from infer_cuda.neural_render import Camera

    rng = np.random.default_rng(3)
    y, x = (np.mgrid[0:256, 0:256] + 0.5) / 256
    h = sum(rng.normal() * np.sin(2 * np.pi * (kx * x + ky * y) + rng.uniform(0, 6.3))
            for kx, ky in rng.integers(1, 9, (12, 2)))
    h = ((h - h.min()) / (h.max() - h.min()) * 0.05).astype(np.float32)
    pixels = (320, 180) if RUN["host"] else (1920, 1080)
    cam = Camera("perspective", (1.8, 1.2, 0.35), (0.5, 0.5, 0.0), fov=40.0, pixels=pixels)
    o, d = cam.rays()
    program = RUN["shell_exe"] or build.build_shell_cuda()
    host = RUN["host"]
    repeats = 0 if host else repeats
    out = {}
    for coarse in (True, False):
        want = shell.trace(h, float(h.max()), o, d, coarse=coarse, backend="compiled")
        got, timing = shell.run_cuda(program, h, float(h.max()), o, d, coarse=coarse,
                                     repeats=repeats, host=host)
        differ = ~_same_rays(want, got)
        out["two_level" if coarse else "fine_only"] = {
            **timing, "differing_rays": int(differ.sum()), "hit_share": float(want.hit.mean()),
            "fine_steps_per_ray": float(want.fine_steps.mean())}
    # A large surface of 8 periods (the relief scaled by 1/8), tiled and synthesized.
    from pipeline import synthesis as syn

    u = np.stack([h * (k + 1) + 0.01 * rng.standard_normal(h.shape) for k in range(8)]).astype(np.float32)
    tables = syn.prepare(u, 2.0, syn.IDENTITY, 0)
    h8 = (h / 8).astype(np.float32)
    hs = syn.synthesize_height(h8, tables)
    for name, surf in (("tiled_8", shell.Surface(8)), ("synthesized_8", shell.Surface(8, hs))):
        for coarse in (True, False):
            want = shell.trace(h8, float(h8.max()), o, d, coarse=coarse, backend="compiled",
                               surface=surf)
            got, timing = shell.run_cuda(program, h8, float(h8.max()), o, d, coarse=coarse,
                                         repeats=repeats, surface=surf, host=host)
            out[f"{name}_{'two_level' if coarse else 'fine_only'}"] = {
                **timing, "differing_rays": int((~_same_rays(want, got)).sum()),
                "hit_share": float(want.hit.mean()), "fine_steps_per_ray": float(want.fine_steps.mean())}
    # The cylinder scene: a camera across its axis, the same height field.
    cyl = shell.Cylinder()
    cam = Camera("perspective", (0.5, -2.0, 0.6), (0.5, 0.0, 0.0), fov=40.0, pixels=pixels)
    o, d = cam.rays()
    for coarse in (True, False):
        want = shell.trace_cylinder(h, float(h.max()), o, d, cyl, coarse=coarse, backend="compiled")
        got, timing = shell.run_cuda(program, h, float(h.max()), o, d, coarse=coarse,
                                     repeats=repeats, tiles_around=cyl.tiles_around, host=host)
        out["cylinder_two_level" if coarse else "cylinder_fine_only"] = {
            **timing, "differing_rays": int((~_same_rays(want, got)).sum()),
            "hit_share": float(want.hit.mean()), "fine_steps_per_ray": float(want.fine_steps.mean())}
    out["differing_rays"] = sum(v["differing_rays"] for v in out.values())
    return out


def _same_rays(a, b) -> np.ndarray:
    """Per ray: every output of shell.Hits a and b has the same bits."""
    return ((a.hit == b.hit) & (a.t.view(np.uint64) == b.t.view(np.uint64))
            & np.all(a.uvz.view(np.uint64) == b.uvz.view(np.uint64), axis=1)
            & (a.fine_steps == b.fine_steps) & (a.coarse_steps == b.coarse_steps))


def compute_capability() -> str | None:
    """The first GPU's compute capability as nvcc's arch digits ("90"), from nvidia-smi."""
    import shutil
    import subprocess

    smi = shutil.which("nvidia-smi")
    if not smi:
        return None
    r = subprocess.run([smi, "--query-gpu=compute_cap", "--format=csv,noheader"], capture_output=True,
                       text=True, timeout=30)
    cap = r.stdout.strip().splitlines()[0].strip() if r.returncode == 0 and r.stdout.strip() else ""
    return cap.replace(".", "") if cap.replace(".", "").isdigit() else None


def build_programs(host: bool, folder: Path, program: Path | None = None) -> dict:
    """The two CUDA programs for this check: for the GPU's own arch only, or (host) an sm_90
    compile-check build; with the build's wall time. `program`: a qtp_infer already built from
    these sources (make cuda's, or the test suite's compile check), used as it is."""
    import time

    from infer_cuda import build

    t0 = time.perf_counter()
    if host:
        arch = "90 (compile check, --host)"
        shell_exe = build.build_shell_cuda(archs=("90",), output=folder / "qtp_shell")
        exe = program or build.build_cuda(archs=("90",), output=folder / "qtp_infer", compile_check=True)
    else:
        arch = compute_capability() or "90"
        out = REPO_ROOT / "build" / "infer_cuda"
        shell_exe = build.build_shell_cuda(archs=(arch,), output=out / f"qtp_shell_sm{arch}")
        exe = program or build.build_cuda(archs=(arch,), output=out / f"qtp_infer_sm{arch}")
    if program is not None:
        arch += f"; qtp_infer given: {program}"
    return {"exe": exe, "shell_exe": shell_exe, "arch": arch, "build_s": time.perf_counter() - t0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.gpu_check", description=__doc__)
    ap.add_argument("--export", default=None, help="export folder (default: a seeded synthetic one)")
    ap.add_argument("--random", type=int, default=None,
                    help="random 6D inputs compared (default 2^22; 4096 with --host)")
    ap.add_argument("--heldout-pairs", type=int, default=None, help="default 16; 1 with --host")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--host", action="store_true",
                    help="no GPU: run the kernels' code on the CPU (qtp_infer --host), no timings")
    ap.add_argument("--widths", default="32",
                    help="hidden widths of the synthetic exports, comma-separated (16, 32, 64; "
                         "default 32): each in the three output spaces")
    ap.add_argument("--output-input-bits", default="8,12",
                    help="bits of the output layer's input of the synthetic exports, comma-separated "
                         "(8 to 12; default 8,12: int8 and the widest): each for every width and space")
    ap.add_argument("--out", default=str(REPO_ROOT / "build" / "benchmarks" / "gpu_check.json"))
    ap.add_argument("--program", default=None,
                    help="a qtp_infer built from these sources (e.g. make cuda's build/infer_cuda/"
                         "qtp_infer) to check instead of compiling one")
    args = ap.parse_args(argv)
    program = None
    if args.program is not None:
        program = Path(args.program)
        if not (program.is_file() and os.access(program, os.X_OK)):
            ap.error(f"--program {args.program}: not an executable file")
    try:
        widths = [int(w) for w in args.widths.split(",") if w.strip()]
    except ValueError:
        widths = []
    if not widths or any(w not in ref.HIDDEN_WIDTHS for w in widths):
        ap.error(f"--widths {args.widths!r}: a comma-separated list of {', '.join(map(str, ref.HIDDEN_WIDTHS))}")
    try:
        bits_list = [int(b) for b in args.output_input_bits.split(",") if b.strip()]
    except ValueError:
        bits_list = []
    if not bits_list or any(b not in ref.OUTPUT_INPUT_BITS for b in bits_list):
        ap.error(f"--output-input-bits {args.output_input_bits!r}: a comma-separated list of "
                 f"{', '.join(map(str, ref.OUTPUT_INPUT_BITS))}")
    if not args.host and not kernel.gpu_available():
        print("gpu_check: no NVIDIA GPU visible (nvidia-smi -L); nothing to check here "
              "(--host runs the comparisons on the CPU)", file=sys.stderr)
        return 3
    n_random = args.random if args.random is not None else (4096 if args.host else 1 << 22)
    n_heldout = args.heldout_pairs if args.heldout_pairs is not None else (1 if args.host else 16)
    res_plane = 32 if args.host else 128
    with tempfile.TemporaryDirectory(prefix="gpu-check-") as tmp:
        progs = build_programs(args.host, Path(tmp), program)
        RUN.update(host=args.host, exe=progs["exe"], shell_exe=progs["shell_exe"])
        res = {"mode": "host (the kernels' code on the CPU)" if args.host else "gpu",
               "arch": progs["arch"], "build_s": progs["build_s"], "exports": {}}
        write_json_atomic(args.out, res)
        exports = {}
        if args.export:
            exports["given"] = Path(args.export)
        for width in widths:            # width 32, int8 keeps its names (and seeds) of before
            for bits in bits_list:
                tag = ("" if width == 32 else f"_w{width}") + ("" if bits == ref.INPUT_BITS else f"_b{bits}")
                for seed, space in enumerate(("linear", "log1p", "sqrt"), start=1):
                    exports[f"synthetic_{space}{tag}"] = random_export(
                        Path(tmp) / f"{space}{tag}", seed=seed + (width != 32) * width + 100 * (bits - 8),
                        resolution=res_plane, hd_resolution=50, output_space=space,
                        sizes=ref.layer_sizes(width), output_input_bits=bits)
        rng = np.random.default_rng(0)
        for name, ex in exports.items():
            n = n_random
            # uv over several tiles, square coordinates slightly outside [0,1] (clamped), a few
            # non-finite values and poles.
            six = [rng.uniform(-4, 4, (n, 2)).astype(np.float32), rng.uniform(-0.05, 1.05, (n, 2)).astype(np.float32),
                   rng.uniform(0, 1, (n, 2)).astype(np.float32)]
            six[0][:3] = [[np.nan, 0.5], [np.inf, 1.0], [1e9, -3e8]]
            six[1][3:6] = [[np.nan, 0.5], [0.5, 0.5], [-np.inf, 1.0]]
            # Directions of every length and sign, with the contract's edge cases first.
            wo = rng.normal(size=(n, 3)).astype(np.float32)
            wi = rng.normal(size=(n, 3)).astype(np.float32)
            so, si = special_direction_pairs()
            k = min(len(so), n)
            wo[:k], wi[:k] = so[:k], si[:k]
            res["exports"][name] = {
                "random": compare(ex, tuple(six), args.repeats),
                "directions": compare_directions(ex, six[0], wo, wi, args.repeats),
                "heldout": compare(ex, heldout_inputs(ex, n_heldout, emu.load(ex).model.plane_u.shape[1], 7),
                                   args.repeats),
            }
            write_json_atomic(args.out, res)
        res["shell_tracer"] = shell_check(args.repeats)
        res["total_differing_values"] = sum(r["differing_values"] for e in res["exports"].values()
                                            for v in e.values() for r in v.values()) \
            + res["shell_tracer"]["differing_rays"]
        write_json_atomic(args.out, res)
        if not args.host:                       # the timings, after every comparison
            small = kernel.pack_inputs(*(a[:1024] for a in six))
            timed = next(k for k in exports if k.startswith("synthetic_linear"))
            _, info = kernel.run_kernel(exports[timed], small, repeats=args.repeats, warmup=3,
                                        frames="1920x1080,3840x2160", lift=emu.load(exports[timed]).lift,
                                        exe=RUN["exe"])
            res["frames"] = info.get("frames")
            res["device"] = info.get("device")
            res["sm"] = info.get("sm")
            write_json_atomic(args.out, res)
    print(json.dumps(res, indent=2))
    return 0 if res["total_differing_values"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
