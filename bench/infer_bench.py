"""Inference speed of the same int8 network on one set of inputs, in one run: numpy emulator,
compiled emulator (each ISA, fp32 and half dequant), onnxruntime (an integer graph of
MatMulInteger, and a QCDQ graph), and the CUDA
kernel where a GPU is present. `python -m bench.infer_bench [--profile P] [--material M]` ->
<build>/benchmarks/infer.json and infer.md, on the export of that profile and material (a random
export of the same shape when none is trained). Smoke sizes are a check that it runs.

"end_to_end" = 6D inputs (uv, h2, d2) -> RGB, the kernel's work per sample; "mlp" = 24 features
-> RGB (what onnxruntime runs); "evaluate" starts from directions (uv, wo, wi), mapped to (h2, d2)
inside the compiled path by the contract's fp32 sequence.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import roofline
from bench.results import commit, jsonable, machine, output_json, sized, versions
from bench.readme_tables import ratio_sets
from bench.timing import interleaved
from infer_cuda import emulator as emu
from bench import onnx_peer
from infer_cuda import kernel
from bench.synthetic import random_export
from pipeline.reference import layer_sizes as ref_layer_sizes, output_input_bits as ref_output_input_bits
from pipeline.config import load_config
from pipeline.console import get_logger
from pipeline.io import write_json_atomic, write_text_atomic
from pipeline.stage import build_root, cli_main

log = get_logger("bench.infer")
FRAME_1080P = 1920 * 1080
TARGET_SAMPLES_PER_S = 20e6       # issue 5: a 1920x1080 frame in at most 0.1 s on this machine


def find_export(build: Path, profile: str, material: str) -> Path | None:
    """The trained export of that profile and material, when there is one."""
    p = Path(build) / profile / material / "export"
    return p if (p / "model.json").is_file() else None


def timed(fn, warmup: int, repeats: int) -> dict:
    """Wall time (median of repeats after warm-up) and CPU time of the process (all threads):
    on a shared machine the second says what the code costs, the first what a user waits."""
    return interleaved([fn], warmup, repeats)[0]


def rate(entry: dict, n: int) -> dict:
    entry["samples"] = n
    entry["samples_per_s"] = n / entry["median_s"]
    entry["samples_per_cpu_s"] = n / max(entry["median_cpu_s"], 1e-9)
    return entry


def bit_diff(a, b) -> int:
    return int(np.count_nonzero(np.ascontiguousarray(a, np.float32).view(np.uint32)
                                != np.ascontiguousarray(b, np.float32).view(np.uint32)))


def scene_frame(w: int, h: int, tiles: float = 8.0, light=(-0.35, 0.5, 0.6)):
    """What a renderer asks of the material in one frame: the plane z = 0 under a perspective
    camera 30° above it, the material tiled `tiles` times across the visible patch, one
    directional light. uv [N, 2] (coherent, raster order), wo towards the camera per pixel,
    wi constant; float32."""
    el = math.radians(30.0)
    o = np.array([0.0, -math.cos(el), math.sin(el)]) * 2.0
    f = -o / np.linalg.norm(o)
    left = np.cross([0.0, 0.0, 1.0], f)
    left /= np.linalg.norm(left)
    up = np.cross(f, left)
    tx = math.tan(math.radians(40.0) / 2)
    gx, gy = np.meshgrid(1 - 2 * (np.arange(w) + 0.5) / w, 1 - 2 * (np.arange(h) + 0.5) / h)
    d = f + left * (gx.reshape(-1, 1) * tx) + up * (gy.reshape(-1, 1) * tx * h / w)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = -o[2] / np.minimum(d[:, 2], -1e-6)
    p = o + d * t[:, None]
    uv = (p[:, :2] * tiles / 2.0).astype(np.float32)
    wi = np.broadcast_to(np.asarray(light, np.float64) / np.linalg.norm(light), d.shape)
    return uv, np.ascontiguousarray(-d, np.float32), np.ascontiguousarray(wi, np.float32)


def _ratios(em, export: Path, frames: dict, out: np.ndarray, warmup: int, repeats: int) -> dict:
    """Per frame: evaluate from directions against infer from the same network inputs, and
    with synthesis on against tiled (exports with synthesis tables), interleaved."""
    syn = {}
    width = em.model.layer_sizes[1]
    for name, (uv, wo, wi) in frames.items():
        h2, d2 = em.network_inputs(wo, wi)
        fns = [lambda: em.evaluate(uv, wo, wi, out=out), lambda: em.infer(uv, h2, d2, out=out)]
        ratios = {}
        if em.model.synthesis is not None:
            es = emu.load(export, synthesis=True)
            fns.append(lambda: es.evaluate(uv, wo, wi, out=out))
        t_ = [rate(e, len(uv)) for e in interleaved(fns, warmup, repeats)]
        ratios["evaluate_over_network_inputs"] = t_[0]["median_s"] / t_[1]["median_s"]
        if len(t_) > 2:
            ratios["synthesized_over_tiled"] = t_[2]["median_s"] / t_[0]["median_s"]
            ratios["synthesized"] = t_[2]
        ratios["evaluate"], ratios["network_inputs"] = t_[0], t_[1]
        syn[name] = ratios
        log.info(f"fast path: width {width}, {name} frame: from directions "
                 f"{ratios['evaluate_over_network_inputs']:.2f}x the time from network inputs"
                 + (f", synthesized U {ratios['synthesized_over_tiled']:.2f}x tiled" if "synthesized_over_tiled" in ratios else ""))
    return syn


def fast_path(export: Path, n: int, warmup: int, repeats: int, seed: int = 0, threads=(1, 2)) -> dict:
    """The compiled emulator against this machine's roofline (bench/roofline.py): evaluate from
    directions on a frame of random inputs and on a rendered plane (coherent uv, one light), for
    widths 16, 32 (the export's, or a random one of its shape) and 64, on 1 and on all threads;
    from directions against from network inputs; synthesized U against tiled. Wall time,
    median of `repeats` interleaved, the output array preallocated (what a renderer reusing its
    buffers sees; a fresh array adds its page faults)."""
    m = roofline.measure()
    base = emu.load(export)
    res = {"roofline": m, "roofline_samples_per_s": roofline.summary(m, out_bits=ref_output_input_bits(base.model))}
    side = int(math.sqrt(n / (16 / 9)))
    w, h = (1920, 1080) if n >= FRAME_1080P else (int(side * 16 / 9), side)
    rng = np.random.default_rng(seed)
    k = w * h
    frames = {
        "random": (rng.uniform(0, 1, (k, 2)).astype(np.float32), rng.normal(size=(k, 3)).astype(np.float32),
                   rng.normal(size=(k, 3)).astype(np.float32)),
        "scene": scene_frame(w, h)}
    res["frame_pixels"] = [w, h]
    out = np.empty((k, 3), np.float32)
    hidden = base.model.layer_sizes[1]
    tmp = tempfile.TemporaryDirectory(prefix="infer-fast-")
    exports = {}
    for width in (16, 32, 64):
        exports[width] = export if width == hidden else random_export(
            Path(tmp.name) / f"w{width}", seed=seed, resolution=base.model.plane_u.shape[1],
            hd_resolution=base.model.plane_h.shape[1], sizes=ref_layer_sizes(width),
            output_input_bits=ref_output_input_bits(base.model))   # the same network shape but width
    rows = []
    for width, ex in exports.items():
        for t in threads:
            em = emu.load(ex, threads=t)
            bits = ref_output_input_bits(em.model)
            peak = roofline.peak(m, width, t, bits) if t in (1, m["threads"]) else None
            mul_peak = roofline.multiply_pipe_peak(m, width, t, bits, True, em.model.lift != "orthographic",
                                                   em.model.output_space) if peak else None
            calls = {name: (lambda f=f: em.evaluate(*f, out=out)) for name, f in frames.items()}
            timed_ = interleaved(list(calls.values()), warmup, repeats)
            for (name, _), e in zip(calls.items(), timed_):
                rate(e, k)
                e["roofline_samples_per_s"] = peak
                e["fraction_of_roofline"] = e["samples_per_s"] / peak if peak else None
                e["multiply_pipe_bound_samples_per_s"] = mul_peak
                e["fraction_of_multiply_pipe_bound"] = e["samples_per_s"] / mul_peak if mul_peak else None
                rows.append({"width": width, "threads": t, "frame": name, "output_input_bits": bits, **e})
                log.info(f"fast path: width {width}, {t} thread(s), {name} frame: {e['samples_per_s'] / 1e6:.1f} M "
                         f"samples/s from directions, {100 * (e['fraction_of_roofline'] or 0):.0f}% of the roofline "
                         f"({(peak or 0) / 1e6:.1f} M/s)")
    res["evaluate"] = rows
    # Every SIMD path at the shipped width on all threads, interleaved, each against the
    # roofline of its own instructions: what the run-time choice of ISA buys here.
    isas = [i for i in emu.supported_isas() if i != "scalar"]
    per_isa = {i: emu.load(export, isa=i) for i in isas}
    roofs = {i: (m if i == m["isa"] else roofline.measure(i)) for i in isas}
    comp = []
    for name, f in frames.items():
        timed_ = interleaved([lambda em=em, f=f: em.evaluate(*f, out=out) for em in per_isa.values()], warmup, repeats)
        for i, e in zip(isas, timed_):
            rate(e, k)
            em = per_isa[i]
            peak = roofline.peak(roofs[i], hidden, em.threads, ref_output_input_bits(em.model)) \
                if em.threads in (1, roofs[i]["threads"]) else None
            e.update(isa=i, frame=name, width=hidden, threads=em.threads, roofline_samples_per_s=peak,
                     fraction_of_roofline=e["samples_per_s"] / peak if peak else None)
            comp.append(e)
    res["isa_comparison"] = {"rows": comp, "rooflines": {i: roofs[i] for i in isas}}
    # From directions against from network inputs, and synthesized U against tiled, at all threads:
    # at the shipped width and, where that is not 32 (the paper's network), at 32 too, since
    # the per-sample cost of the directions and of the synthesis is the same at every width and
    # a wider network's longer MLP lowers both ratios.
    syn = _ratios(base, export, frames, out, warmup, repeats)
    if hidden != 32:
        res["ratios_width32"] = _ratios(emu.load(exports[32]), exports[32], frames, out, warmup, repeats)
    res["ratios"] = syn
    res["ratios_width"] = hidden
    res["threads"] = base.threads
    # What the output layer's input bits cost: the same random export of the shipped width at 8
    # and at 12 bits, interleaved, from directions on the random frame, all threads.
    uv, wo, wi = frames["random"]
    by_bits = {b: emu.load(random_export(Path(tmp.name) / f"bits{b}", seed=seed,
                                         resolution=base.model.plane_u.shape[1],
                                         hd_resolution=base.model.plane_h.shape[1],
                                         sizes=ref_layer_sizes(hidden), output_input_bits=b))
               for b in (8, 12)}
    t_ = [rate(e, k) for e in interleaved([lambda em=e: em.evaluate(uv, wo, wi, out=out)
                                           for e in by_bits.values()], warmup, repeats)]
    res["output_input_bits_cost"] = {"width": hidden, "8": t_[0], "12": t_[1],
                                     "time_12_over_8": t_[1]["median_s"] / t_[0]["median_s"]}
    log.info(f"fast path: width {hidden}, the output layer's input at 12 bits "
             f"{res['output_input_bits_cost']['time_12_over_8']:.3f}x the time of 8 bits")
    tmp.cleanup()
    return res


def traced_frame(export: Path, w: int, h: int, repeats: int) -> dict | None:
    """Wall time of a traced w x h render of the patch (bench/render.py's camera and light,
    compiled shell tracer, no shadow rays): the neural renderer end to end, and its parts."""
    from bench.render import camera
    from infer_cuda import neural_render as nr
    from pipeline.config import load_config

    em = emu.load(export)
    height = em.model.height
    if height is None:
        return None
    rc = load_config("default").render
    cam = camera(rc)
    cam = nr.Camera(cam.kind, cam.origin, cam.target, cam.up, cam.fov, pixels=(w, h))
    wi = np.asarray(rc.light, np.float64) / np.linalg.norm(rc.light)
    runs = []
    # One render first, not counted: the first frame's fresh arrays fault their pages in
    # (measured 0.7 s against 0.1 s for the shading of the next ones).
    for k in range(max(1, repeats) + 1):
        im = nr.render(em.evaluate, height, cam, wi, trace=True, shadows=False, tracer="compiled")
        if k:
            runs.append(im.seconds)
    med = {key: float(np.median([r[key] for r in runs])) for key in runs[0]}
    return {"pixels": [w, h], "hit_pixels": int(im.mask.sum()), "seconds_median": med,
            "runs": runs, "threads": em.threads,
            "note": "nr.render: camera rays (numpy), compiled shell tracer, then the emulator's evaluate on the hits "
                    "and numpy around it; wall seconds"}


def run(export: Path | None, samples: int, numpy_samples: int, warmup: int, repeats: int, seed: int = 0) -> dict:
    tmp = None
    source = "trained"
    if export is None:
        tmp = tempfile.TemporaryDirectory(prefix="infer-bench-")
        export = random_export(Path(tmp.name) / "export", seed=seed, resolution=128, hd_resolution=50)
        source = "synthetic (no trained export found)"
    rng = np.random.default_rng(seed)
    uv = rng.uniform(0, 1, (samples, 2)).astype(np.float32)
    h2 = rng.uniform(0, 1, (samples, 2)).astype(np.float32)
    d2 = rng.uniform(0, 1, (samples, 2)).astype(np.float32)
    compiled = emu.load(export)
    features = compiled.features(uv, h2, d2)
    res = {"export": str(export), "export_source": source, "samples": samples, "warmup": warmup,
           "repeats": repeats, "load_average_before": list(os.getloadavg()), "backends": {}}
    B = res["backends"]

    ref = {dq: compiled.infer(uv, h2, d2, dq) for dq in emu.DEQUANTS}
    for isa in emu.supported_isas():
        em = emu.load(export, isa=isa)
        # The portable scalar fallback is timed on the numpy reference's smaller sample.
        k = min(numpy_samples, samples) if isa == "scalar" else samples
        for dq in emu.DEQUANTS:
            e2e = rate(timed(lambda: em.infer(uv[:k], h2[:k], d2[:k], dq), warmup, repeats), k)
            mlp = rate(timed(lambda: em.mlp(features[:k], dq), warmup, repeats), k)
            e2e["bit_diff_vs_auto"] = bit_diff(em.infer(uv[:k], h2[:k], d2[:k], dq), ref[dq][:k])
            B[f"compiled_{isa}_{dq}"] = {"end_to_end": e2e, "mlp": mlp, "threads": em.threads}
            log.info(f"compiled {isa:12s} {dq}: end to end {e2e['samples_per_s'] / 1e6:7.1f} M samples/s "
                     f"({e2e['samples_per_cpu_s'] / 1e6:.1f} M/CPU-s), mlp {mlp['samples_per_s'] / 1e6:7.1f} M/s")

    en = emu.load(export, impl="numpy")
    k = min(numpy_samples, samples)
    for dq in emu.DEQUANTS:
        e2e = rate(timed(lambda: en.infer(uv[:k], h2[:k], d2[:k], dq), min(warmup, 1), max(1, repeats // 2)), k)
        e2e["bit_diff_vs_compiled"] = bit_diff(en.infer(uv[:k], h2[:k], d2[:k], dq), ref[dq][:k])
        mlp = rate(timed(lambda: en.mlp(features[:k], dq), min(warmup, 1), max(1, repeats // 2)), k)
        B[f"numpy_{dq}"] = {"end_to_end": e2e, "mlp": mlp}
        log.info(f"numpy reference {dq}: end to end {e2e['samples_per_s'] / 1e6:.2f} M samples/s")

    # evaluate(): directions in (random, every length), mapped inside the compiled path; beside
    # it, infer on those pairs' own network inputs, the same network work, repeats interleaved:
    # their ratio is the cost of the mapping.
    pairs_wo = rng.normal(size=(samples, 3)).astype(np.float32)
    pairs_wi = rng.normal(size=(samples, 3)).astype(np.float32)
    dh2, dd2 = compiled.network_inputs(pairs_wo, pairs_wi)
    ev, net = (rate(t, samples) for t in interleaved(
        [lambda: compiled.evaluate(uv, pairs_wo, pairs_wi, "fp32"), lambda: compiled.infer(uv, dh2, dd2, "fp32")],
        warmup, repeats))
    ev["bit_diff_vs_infer"] = bit_diff(compiled.evaluate(uv, pairs_wo, pairs_wi, "fp32"),
                                       compiled.infer(uv, dh2, dd2, "fp32"))
    B["compiled_auto_fp32_evaluate"] = {
        "end_to_end": ev, "network_inputs_same_pairs": net, "threads": compiled.threads,
        "evaluate_time_over_network_inputs": net["samples_per_s"] / ev["samples_per_s"],
        "note": "evaluate(uv, wo, wi): the direction mapping inside the compiled loop, then the network; "
                "network_inputs_same_pairs: infer(uv, h2, d2) on those pairs' inputs, in the same run"}
    log.info(f"compiled evaluate from directions: {ev['samples_per_s'] / 1e6:.1f} M samples/s, "
             f"{B['compiled_auto_fp32_evaluate']['evaluate_time_over_network_inputs']:.2f}x the time from "
             f"network inputs")

    for graph in onnx_peer.GRAPHS:
        key = f"onnxruntime_{graph}"
        try:
            sess = onnx_peer.session(compiled.model, threads=compiled.threads, graph=graph)
            run_ort = lambda: sess.run(None, {"features": features})[0]
            ort_out = run_ort()
            o = rate(timed(run_ort, warmup, repeats), samples)
            step = np.asarray(compiled.model.deq[-1], np.float32)   # each output channel's step
            r = compiled.mlp(features, "fp32")
            o["equal_fraction_vs_emulator_fp32"] = float(np.mean(ort_out == r))
            o["within_one_step_fraction"] = float(np.mean(np.abs(ort_out - r) <= step * 1.001)) \
                if compiled.model.output_space == "linear" else None
            B[key] = {"mlp": o, "threads": compiled.threads,
                      "optimized_graph_ops": onnx_peer.optimized_op_types(compiled.model, threads=compiled.threads,
                                                                          graph=graph)}
            log.info(f"onnxruntime {graph}: mlp {o['samples_per_s'] / 1e6:.1f} M samples/s "
                     f"({o['samples_per_cpu_s'] / 1e6:.1f} M/CPU-s), "
                     f"{o['equal_fraction_vs_emulator_fp32']:.4%} equal to the emulator")
        except Exception as e:  # a missing or failing onnxruntime is reported, not fatal
            B[key] = {"error": f"{type(e).__name__}: {e}"}

    # Thread scaling of the compiled path: the same calls at 1 and at 2 threads.
    for name, call in (("end_to_end_fp32", lambda et: et.infer(uv, h2, d2, "fp32")),
                       ("evaluate_fp32", lambda et: et.evaluate(uv, pairs_wo, pairs_wi, "fp32"))):
        scaling = {}
        for t in (1, 2):
            et = emu.load(export, threads=t)
            scaling[str(t)] = rate(timed(lambda: call(et), warmup, repeats), samples)
        scaling["speedup_2_over_1"] = scaling["2"]["samples_per_s"] / scaling["1"]["samples_per_s"]
        res[f"thread_scaling_{name}"] = scaling
        log.info(f"compiled {name}: 1 thread {scaling['1']['samples_per_s'] / 1e6:.1f} M/s, "
                 f"2 threads {scaling['2']['samples_per_s'] / 1e6:.1f} M/s ({scaling['speedup_2_over_1']:.2f}x)")

    best = max((v["end_to_end"]["samples_per_s"], k) for k, v in B.items() if k.startswith("compiled_") and "evaluate" not in k)
    auto = B[f"compiled_{compiled.isa_used}_fp32"]
    ort = B["onnxruntime_integer"].get("mlp", {}).get("samples_per_s")
    evaluate = B["compiled_auto_fp32_evaluate"]
    cores = min(compiled.threads, os.cpu_count() or 1)
    res["summary"] = {
        "auto_isa": compiled.isa_used,
        "compiled_end_to_end_samples_per_cpu_s": auto["end_to_end"]["samples_per_cpu_s"],
        # What the wall clock gives when nothing else runs: CPU-time rate times the cores used.
        "compiled_end_to_end_projected_idle_samples_per_s": auto["end_to_end"]["samples_per_cpu_s"] * cores,
        "onnxruntime_integer_mlp_samples_per_cpu_s": B["onnxruntime_integer"].get("mlp", {}).get("samples_per_cpu_s"),
        "onnxruntime_qcdq_mlp_samples_per_cpu_s": B["onnxruntime_qcdq"].get("mlp", {}).get("samples_per_cpu_s"),
        "compiled_evaluate_samples_per_s": evaluate["end_to_end"]["samples_per_s"],
        "evaluate_time_over_network_inputs": evaluate["evaluate_time_over_network_inputs"],
        "compiled_mlp_samples_per_cpu_s": auto["mlp"]["samples_per_cpu_s"],
        "compiled_end_to_end_samples_per_s": auto["end_to_end"]["samples_per_s"],
        "compiled_1080p_frame_s": FRAME_1080P / auto["end_to_end"]["samples_per_s"],
        "target_samples_per_s": TARGET_SAMPLES_PER_S,
        "target_met_wall": auto["end_to_end"]["samples_per_s"] >= TARGET_SAMPLES_PER_S,
        "target_met_projected_idle": auto["end_to_end"]["samples_per_cpu_s"] * cores >= TARGET_SAMPLES_PER_S,
        "best": best[1],
        "compiled_mlp_vs_onnxruntime": (auto["mlp"]["samples_per_s"] / ort) if ort else None,
        "compiled_mlp_vs_onnxruntime_cpu": (auto["mlp"]["samples_per_cpu_s"]
                                            / B["onnxruntime_integer"]["mlp"]["samples_per_cpu_s"]) if ort else None,
        "onnxruntime_peer": "integer (MatMulInteger) graph",
        "compiled_end_to_end_vs_onnxruntime_mlp": (auto["end_to_end"]["samples_per_s"] / ort) if ort else None,
        "numpy_vs_compiled_bit_diffs": {dq: B[f"numpy_{dq}"]["end_to_end"]["bit_diff_vs_compiled"] for dq in emu.DEQUANTS},
    }

    if kernel.gpu_available():
        try:
            packed = kernel.pack_inputs(uv, h2, d2)
            gpu = {}
            for dq in emu.DEQUANTS:
                rgb, info = kernel.run_kernel(export, packed, dequant=dq, repeats=repeats, warmup=warmup,
                                              frames="1920x1080,3840x2160" if dq == "fp32" else "")
                want = compiled.infer(*kernel.unpack_inputs(packed), dequant=dq)
                gpu[dq] = {"bit_diff_vs_emulator": bit_diff(rgb, want), "info": info}
            res["gpu"] = gpu
        except Exception as e:
            res["gpu"] = {"error": f"{type(e).__name__}: {e}"}
    else:
        res["gpu"] = {"available": False, "note": "no NVIDIA GPU on this machine: kernel not run (it compiles; "
                                                  "see infer_cuda/gpu_check.sh)"}
    res["fast_path"] = fast_path(export, samples, warmup, repeats, seed)
    res["traced_frame"] = traced_frame(export, *res["fast_path"]["frame_pixels"], repeats)
    res["load_average_after"] = list(os.getloadavg())
    res["machine"] = machine()
    res["versions"] = versions()
    try:
        import onnxruntime
        res["versions"]["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        pass
    res.update(commit(), created_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    if tmp is not None:
        tmp.cleanup()
    return res


def main(argv=None) -> int:
    return cli_main("bench.infer", _main, argv)


def _main(argv) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.infer_bench", description=__doc__)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--material", default=None, help="default: config.yaml's default material")
    ap.add_argument("--build-dir", default=None, help="output root (default: $BTF_BUILD, else build/)")
    ap.add_argument("--export", default=None,
                    help="export folder (default: <build>/<profile>/<material>/export)")
    ap.add_argument("--samples", type=int, default=None, help="default a 1080p frame (smoke: 2^15)")
    ap.add_argument("--numpy-samples", type=int, default=None,
                    help="the numpy reference is timed on fewer: default 2^18 (smoke: 2^13)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=None, help="default 7 (smoke: 2)")
    ap.add_argument("--out", default=None, help="JSON path (default <build>/benchmarks/infer.json)")
    args = ap.parse_args(argv)
    sized(args, {"samples": (FRAME_1080P, 1 << 15), "numpy_samples": (1 << 18, 1 << 13),
                 "repeats": (7, 2)})
    cfg = load_config(args.profile, args.material, build_dir=args.build_dir)
    build = build_root(args.build_dir)
    out = output_json(args, "infer")
    export = Path(args.export) if args.export else find_export(build, cfg.profile, cfg.material_name)
    if export is None:
        log.warning(f"no trained export in {build / cfg.profile / cfg.material_name / 'export'} "
                    f"(make export PROFILE={cfg.profile} MATERIAL={cfg.material_name}): timing a "
                    f"random export of the same shape")
    res = run(export, args.samples, args.numpy_samples, args.warmup, args.repeats)
    res["profile"], res["material"] = cfg.profile, cfg.material_name
    write_json_atomic(out, jsonable(res))
    write_text_atomic(out.with_suffix(".md"), markdown(res))
    s = res["summary"]
    log.info(f"-> {out}: compiled ({s['auto_isa']}) {s['compiled_end_to_end_samples_per_s'] / 1e6:.1f} M samples/s "
             f"end to end (wall, load {res['load_average_before'][0]:.1f}), "
             f"{s['compiled_end_to_end_samples_per_cpu_s'] / 1e6:.1f} M per CPU-second, "
             f"1080p frame {s['compiled_1080p_frame_s'] * 1e3:.1f} ms, "
             f"evaluate from directions {s['compiled_evaluate_samples_per_s'] / 1e6:.1f} M samples/s "
             f"({s['evaluate_time_over_network_inputs']:.2f}x the time), "
             f"vs onnxruntime's integer graph x{(s['compiled_mlp_vs_onnxruntime'] or float('nan')):.1f}")
    return 0


def markdown(res: dict) -> str:
    """infer.md: per backend the median rate of the repeats, their spread, and CPU time."""
    import pandas as pd

    from bench import tables

    rows = []
    for name, b in res["backends"].items():
        for part in ("end_to_end", "mlp"):
            e = b.get(part) if isinstance(b, dict) else None
            if not e or "samples_per_s" not in e:
                continue
            rows.append({"backend": name, "measures": part, "samples": e["samples"],
                         "median_M_samples_per_s": e["samples_per_s"] / 1e6,
                         "spread_ms": tables.spread([t * 1e3 for t in e.get("repeat_s", [])]),
                         "M_samples_per_cpu_s": (e.get("samples_per_cpu_s") or math.nan) / 1e6,
                         "bit_diff": e.get("bit_diff_vs_auto", e.get("bit_diff_vs_compiled", ""))})
    s = res["summary"]
    summary = pd.DataFrame([{
        "auto_isa": s["auto_isa"], "1080p_frame_ms": s["compiled_1080p_frame_s"] * 1e3,
        "end_to_end_M_per_s": s["compiled_end_to_end_samples_per_s"] / 1e6,
        "evaluate_M_per_s": s["compiled_evaluate_samples_per_s"] / 1e6,
        "evaluate_time_ratio": s["evaluate_time_over_network_inputs"],
        "projected_idle_M_per_s": s["compiled_end_to_end_projected_idle_samples_per_s"] / 1e6,
        "target_M_per_s": s["target_samples_per_s"] / 1e6,
        "mlp_vs_onnxruntime_integer": s["compiled_mlp_vs_onnxruntime"] or math.nan}])
    sections_extra = []
    for name, title in (("end_to_end_fp32", "from network inputs"), ("evaluate_fp32", "from directions")):
        sc = res.get(f"thread_scaling_{name}")
        if sc:
            sections_extra.append((f"Thread scaling (compiled, fp32 dequant, {title})", pd.DataFrame([
                {"threads": t, "median_M_samples_per_s": sc[t]["samples_per_s"] / 1e6,
                 "spread_ms": tables.spread([x * 1e3 for x in sc[t]["repeat_s"]]),
                 "M_samples_per_cpu_s": sc[t]["samples_per_cpu_s"] / 1e6} for t in ("1", "2")])))
    fp = res.get("fast_path")
    if fp:
        rl = fp["roofline"]
        sections_extra.append(("Roofline: the kernel's dot-product instructions (bench/roofline.py)", pd.DataFrame([
            {"instruction": roofline.instruction_label(k, rl.get("lanes", 8)),
             "G per s, 1 thread": e["independent_per_s_1"] / 1e9,
             f"G per s per thread, {rl['threads']} threads": e[f"independent_per_s_{rl['threads']}"] / 1e9,
             "cycles each (1 thread)": e["cycles_per_op_independent_1"], "latency cycles": e["latency_cycles"]}
            for k, e in rl["instructions"].items()])))
        sections_extra.append(("Compiled emulator against the roofline: evaluate(uv, wo, wi) from directions, "
                               f"{fp['frame_pixels'][0]}x{fp['frame_pixels'][1]} frame", pd.DataFrame([
            {"width": r["width"], "threads": r["threads"], "frame": r["frame"],
             "M samples/s (median)": r["samples_per_s"] / 1e6,
             "spread ms": tables.spread([x * 1e3 for x in r["repeat_s"]]),
             "roofline M samples/s": (r["roofline_samples_per_s"] or math.nan) / 1e6,
             "fraction of roofline": r["fraction_of_roofline"] if r["fraction_of_roofline"] is not None else math.nan,
             "multiply-pipe bound M samples/s": (r.get("multiply_pipe_bound_samples_per_s") or math.nan) / 1e6,
             "fraction of it": r.get("fraction_of_multiply_pipe_bound") or math.nan}
            for r in fp["evaluate"]])))
        ic = (fp.get("isa_comparison") or {}).get("rows")
        if ic:
            sections_extra.append(("Every SIMD path at the shipped width, all threads, interleaved, each against "
                                   "its own roofline", pd.DataFrame([
                {"isa": r["isa"], "frame": r["frame"], "M samples/s (median)": r["samples_per_s"] / 1e6,
                 "spread ms": tables.spread([x * 1e3 for x in r["repeat_s"]]),
                 "roofline M samples/s": (r["roofline_samples_per_s"] or math.nan) / 1e6,
                 "fraction of roofline": r["fraction_of_roofline"] or math.nan} for r in ic])))
        sections_extra.append(("Ratios of wall time (all threads, interleaved)", pd.DataFrame([
            {"width": w, "frame": name, "from directions / from network inputs": v["evaluate_over_network_inputs"],
             "synthesized U / tiled U": v.get("synthesized_over_tiled", math.nan)}
            for w, rs in ratio_sets(fp) for name, v in rs.items()])))
        mx = rl.get("mixed")
        if mx:
            sections_extra.append(("The roofline's steps with fp32 multiplies beside them (bench/roofline.py)",
                                   pd.DataFrame([{
                "fp32 multiplies per int8 steps": f"{mx['muls_per_steps'][0]} per {mx['muls_per_steps'][1]}",
                "threads": t, "G steps per s per thread": mx[f"steps_per_s_{t}"] / 1e9,
                "one multiply in steps' time": mx[f"fp32_mul_in_steps_{t}"]}
                for t in sorted({1, rl["threads"]})])))
    tf = res.get("traced_frame")
    if tf:
        sections_extra.append((f"Traced render, {tf['pixels'][0]}x{tf['pixels'][1]} (neural_render, compiled tracer)",
                                pd.DataFrame([{"part": k, "ms (median)": v * 1e3} for k, v in tf["seconds_median"].items()])))
    ops = {g: res["backends"].get(f"onnxruntime_{g}", {}).get("optimized_graph_ops") for g in onnx_peer.GRAPHS}
    gpu = res.get("gpu", {})
    notes = ["end_to_end: from network inputs (uv, h2, d2) to RGB, the kernel's work; mlp: 24 "
             "features to RGB (what onnxruntime runs); evaluate: from directions (wo, wi), mapped "
             "inside the compiled path. Wall time unless named CPU.",
             f"Export: {res['export_source']} ({res['export']}).",
             f"Load average before: {', '.join(f'{x:.2f}' for x in res['load_average_before'])}.",
             "Roofline: the samples per second the int8 network would reach if its dot-product instructions ran "
             "at the rate this machine's micro-benchmark measured and nothing else cost anything "
             "(docs/benchmarks.md); a fraction is a measured rate over it. The multiply-pipe bound counts the "
             "kernel's fp32 multiplies too, at their measured cost beside the steps (AVX-512 paths). The scene "
             "frame is a tiled plane "
             "under a perspective camera (coherent uv, one light), the random frame uniform inputs.",
             "GPU: " + (gpu.get("note") or ("ran" if "error" not in gpu else gpu["error"]))]
    for g, o in ops.items():
        if o:
            notes.append(f"onnxruntime's optimized {g} graph (what ran): "
                         + ", ".join(f"{k} ×{v}" for k, v in o.items())
                         + (". Float MatMul after DequantizeLinear means that layer ran in float, "
                            "not as an integer kernel." if g == "qcdq" else "."))
    return tables.benchmark_markdown("Inference benchmark (make benchmarks)", res,
                                     [("Summary", summary), ("Backends", pd.DataFrame(rows)),
                                      *sections_extra], notes)


if __name__ == "__main__":
    sys.exit(main())
