"""The roofline of the compiled emulator on this machine: how many samples per second the int8
network could reach if the dot-product instructions it issues ran at their measured peak and
nothing else cost anything.

The micro-benchmark (qtp_dot_bench in infer_cuda/qtp_cpu.cpp) runs the kernel's own instruction
sequences on register operands, on 1 thread and on all threads at once:
- "step": the hidden and output layers' dot product of four, 8 lanes (AVX2: vpmaddubsw +
  vpmaddwd + vpaddd; VNNI: vpdpbusd), 32 int8 multiply-adds;
- "pair": layer 1's dot product of two int16, 8 lanes (vpmaddwd + vpaddd; VNNI: vpdpwssd), 16;
each as independent chains (its throughput: the roofline) and as one dependent chain (its
latency), beside a dependent chain of scalar adds whose one-cycle latency gives the clock (not
vpaddd: two cycles on AMD Zen 5). AVX2 runs 6 chains (its accumulator chain is one vpaddd, 1
or 2 cycles); a VNNI instruction accumulates in place,
a chain of its own latency (5 cycles on a Xeon with two such instructions a cycle), so it runs 12.
The zmm path (avx512_vnni_zmm) measures the same instructions on 512-bit registers: 16 lanes,
a step 64 multiply-adds, a pair 32.

On AVX2 a sample of a 24-H-H-H-3 network issues 1.5 H pair operations (layer 1: H outputs x 12
int16 pairs, per 8 lanes) and H²/16 + 3H/32 steps; with VNNI layer 1 runs on unsigned bytes
(qtp_simd.h's words_of_rows), 0.75 H steps and no pairs. The roofline per thread is
1 / (pairs / pair rate + steps / step rate), and on T threads T times that at the per-thread
rates measured with T threads running. A figure's fraction of it is its samples per second over
the roofline's.

On the AVX-512 paths a third loop ("mixed") issues 8 fp32 multiplies beside each 12 steps. On a
core whose multiplies share the dot product's pipes (AMD Zen 5) a multiply then costs about a
step's time, and the kernel's own fp32 multiplies (the bilinear lerps, the quantization of the
features, the requantization's two scalings, the direction mapping: fp32_muls_per_sample)
compete with its products: multiply_pipe_peak is the bound that counts them too.
"""
from __future__ import annotations

import ctypes
import os

from infer_cuda import emulator as emu

KINDS = {"step": 0, "pair": 1, "clock": 2, "step_with_fp32_mul": 3}
# The mix of kind 3: fp32 multiplies beside each 12 steps (qtp_simd.h vnni_steps_with_mul).
MIX_MULS, MIX_STEPS = 8, 12
# Samples a vector of each ISA's MLP (every other SIMD path: 8, ymm).
LANES = {"avx512_vnni_zmm": 16}


def lanes(isa: str) -> int:
    return LANES.get(isa, 8)


def instruction_label(kind: str, n: int) -> str:
    """The roofline's instruction, named with its multiply-adds on n lanes (8 on ymm, 16 on the
    zmm path)."""
    reg = "zmm" if n == 16 else "ymm"
    if kind == "step":
        return f"int8 step on {reg} ({4 * n} multiply-adds)"
    if kind == "pair":
        return f"int16 pair step on {reg} ({2 * n} multiply-adds)"
    return kind


def _threads() -> int:
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, n)


def _rate(lib, isa: int, kind: int, dependent: bool, iters: int, threads: int, repeats: int) -> float:
    """Best of `repeats`: operations per second per thread."""
    best = 0.0
    ops = iters * (4 if kind == 2 else (1 if dependent else lib.qtp_dot_chains(isa)))
    for _ in range(repeats):
        s = ctypes.c_double(0.0)
        used = lib.qtp_dot_bench(isa, kind, int(dependent), iters, threads, ctypes.byref(s))
        if used < 0:
            raise RuntimeError(f"qtp_dot_bench: isa {emu.ISA_NAMES.get(isa, isa)} not available here")
        best = max(best, ops / max(s.value, 1e-12))
    return best


def measure(isa: str = "auto", iters: int = 20_000_000, repeats: int = 5, threads: int | None = None) -> dict:
    """The micro-benchmark's rates on 1 thread and on `threads` (default: the cores this process
    may use) at once, per thread; and the clock (from the add chain, 1 thread)."""
    lib = emu.native_library()
    code = lib.qtp_isa_resolve(emu.ISAS[isa])
    if code < 0 or emu.ISA_NAMES[code] == "scalar":
        raise RuntimeError(f"roofline: isa {isa!r} resolves to {emu.ISA_NAMES.get(code, code)}, which has no "
                           f"SIMD dot product to measure")
    threads = threads or _threads()
    chains = lib.qtp_dot_chains(code)
    name_ = emu.ISA_NAMES[code]
    out = {"isa": name_, "lanes": lanes(name_), "threads": threads, "iters": iters, "repeats": repeats,
           "independent_chains": chains, "instructions": {}}
    for name in ("step", "pair"):
        k = KINDS[name]
        e = {"dependent_per_s_1": _rate(lib, code, k, True, iters // 4, 1, repeats),
             "independent_per_s_1": _rate(lib, code, k, False, iters // chains, 1, repeats)}
        e[f"independent_per_s_{threads}"] = _rate(lib, code, k, False, iters // chains, threads, repeats)
        out["instructions"][name] = e
    clock = _rate(lib, code, KINDS["clock"], True, iters // 4, 1, repeats)
    out["clock_hz"] = clock
    s = ctypes.c_double(0.0)
    if lib.qtp_dot_bench(code, KINDS["step_with_fp32_mul"], 0, 1000, 1, ctypes.byref(s)) >= 0:
        out["mixed"] = _mixed(lib, code, iters // chains, threads, repeats, out["instructions"]["step"])
    for name, e in out["instructions"].items():
        e["cycles_per_op_independent_1"] = clock / e["independent_per_s_1"]
        e["latency_cycles"] = clock / e["dependent_per_s_1"]
    n = out["lanes"]
    out["note"] = (f"rates are operations per second per thread, best of the repeats; an operation covers {n} "
                   f"lanes: a step is {4 * n} int8 multiply-adds, a pair {2 * n}; clock_hz from a dependent chain "
                   f"of scalar adds")
    return out


def _mixed(lib, code: int, iters: int, threads: int, repeats: int, step: dict) -> dict:
    """The steps' rate with MIX_MULS fp32 multiplies issued beside each MIX_STEPS of them, and
    what one multiply then costs: its seconds (the mixed loop's time less the steps' alone, per
    multiply) and that in steps' time. About 1 where the multiplies issue on the dot product's
    pipes (AMD Zen 5), about 0 where they have pipes of their own."""
    e = {"muls_per_steps": [MIX_MULS, MIX_STEPS]}
    for t in sorted({1, threads}):
        rate = _rate(lib, code, KINDS["step_with_fp32_mul"], False, iters, t, repeats)
        alone = step[f"independent_per_s_{t}"]
        mul_s = max(0.0, (1 / rate - 1 / alone) * MIX_STEPS / MIX_MULS)
        e[f"steps_per_s_{t}"] = rate
        e[f"fp32_mul_s_{t}"] = mul_s
        e[f"fp32_mul_in_steps_{t}"] = mul_s * alone
    return e


def fp32_muls_per_sample(hidden: int, isa: str, from_directions: bool = True, lift: bool = True,
                         output_space: str = "linear") -> float:
    """The fp32 multiply instructions one sample issues in the compiled path (qtp_simd.h, tiled
    U), counted from the code: per plane 6 in bilerp and 1 in quant_row (a ymm a sample), and
    2 per 8 samples in taps_v; 2 per requantized value (requant4: y = a * deq, t = y * inv) and 1
    per output (relu_deq) on the MLP's vectors (lanes(isa) samples); sqrt's decode 3 and
    log1p's 33 (expm1_v: 11 a channel) per 8 samples; from directions, dirs_lanes' 56 (60 with the equal-area lift) per
    vector of lanes(isa) samples: normalize 3 x 6, the half-vector frame 10, to_square 2 x (14,
    16 lifted)."""
    n = lanes(isa)
    muls = 3 * (6 + 1) + 3 * 2 / 8
    muls += (3 * hidden * 2 + 3) / n
    muls += {"linear": 0.0, "sqrt": 3 / 8, "log1p": 33 / 8}.get(output_space, 0.0)
    if from_directions:
        muls += (60 if lift else 56) / n
    return muls


def multiply_pipe_peak(m: dict, hidden: int, threads: int = 1, out_bits: int = 8, from_directions: bool = True,
                       lift: bool = True, output_space: str = "linear") -> float | None:
    """A second bound, for cores whose fp32 multiplies issue on the dot product's pipes: the
    samples per second if the roofline's instructions and the kernel's fp32 multiplies
    (fp32_muls_per_sample) ran at the rates of the mixed micro-benchmark and nothing else cost
    anything. None where the mix was not measured (AVX2, AVX-VNNI)."""
    mx = m.get("mixed")
    key = "1" if threads == 1 else str(m["threads"])
    if not mx or f"fp32_mul_s_{key}" not in mx:
        return None
    base = threads / peak(m, hidden, threads, out_bits)
    per_sample_s = base + fp32_muls_per_sample(hidden, m["isa"], from_directions, lift, output_space) \
        * mx[f"fp32_mul_s_{key}"]
    return threads / per_sample_s


def ops_per_sample(hidden: int, isa: str = "avx2", out_bits: int = 8) -> dict:
    """The pair operations and steps one sample of a 24-H-H-H-3 network issues on `isa` (an
    operation covers lanes(isa) samples: 8 on ymm, 16 on zmm), and its multiply-adds. Per 8
    lanes: AVX2 runs layer 1 as int16 pairs (24 H / 16 of them); the VNNI paths as steps on
    unsigned bytes (24 H / 32). A wide output-layer input (out_bits > 8) runs the output layer
    as int16 pairs too (3 H / 16 of them, in place of 3 H / 32 steps). 16 lanes: half as many."""
    pairs = (24 * hidden / 16 if isa == "avx2" else 0.0) + (3 * hidden / 16 if out_bits > 8 else 0.0)
    steps = (0 if isa == "avx2" else 24 * hidden / 32) + hidden * hidden / 16 \
        + (0.0 if out_bits > 8 else 3 * hidden / 32)
    f = 8 / lanes(isa)
    return {"pair": pairs * f, "step": steps * f, "macs": 24 * hidden + 2 * hidden * hidden + 3 * hidden,
            "lanes": lanes(isa)}


def peak(m: dict, hidden: int, threads: int = 1, out_bits: int = 8) -> float:
    """The roofline in samples per second for width `hidden` (and output-layer input bits) on 1
    or m['threads'] threads."""
    key = "independent_per_s_1" if threads == 1 else f"independent_per_s_{threads}"
    ops = ops_per_sample(hidden, m["isa"], out_bits)
    ins = m["instructions"]
    per_sample_s = ops["pair"] / ins["pair"][key] + ops["step"] / ins["step"][key]
    return threads / per_sample_s


def summary(m: dict, widths=(16, 32, 64), out_bits: int = 8) -> dict:
    """Peak samples per second per width, on 1 thread and on all of them, for networks whose
    output layer's input has `out_bits` bits."""
    out = {}
    for h in widths:
        ops = ops_per_sample(h, m["isa"], out_bits)
        out[str(h)] = {"1": peak(m, h, 1, out_bits), str(m["threads"]): peak(m, h, m["threads"], out_bits),
                       "output_input_bits": out_bits,
                       "pairs_per_sample": ops["pair"], "steps_per_sample": ops["step"],
                       "macs_per_sample": ops["macs"]}
    return out
