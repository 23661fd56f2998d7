"""Run-time measurement: warm-up calls, then repeats, median time per million samples; several
calls with their repeats interleaved."""
from __future__ import annotations

import time

import numpy as np


def timing_inputs(uv, wo, wi, samples: int):
    """The first `samples` held-out samples, cycled when there are fewer (deterministic)."""
    n = uv.shape[0]
    if n == 0:
        raise ValueError("timing_inputs: no held-out samples to time on")
    idx = np.arange(int(samples)) % n
    return (np.ascontiguousarray(uv[idx]), np.ascontiguousarray(wo[idx]),
            np.ascontiguousarray(wi[idx]))


def time_per_million(fn, n_samples: int, warmup: int, repeats: int) -> dict:
    """Call fn() warmup times untimed, then `repeats` times timed (perf_counter). Returns the
    repeat times and the median scaled to seconds per million samples."""
    if repeats < 1:
        raise ValueError(f"bench.repeats: must be >= 1, got {repeats}")
    for _ in range(int(warmup)):
        fn()
    times = []
    for _ in range(int(repeats)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    median = float(np.median(times))
    return {"repeat_s": times, "median_s": median, "samples": int(n_samples),
            "s_per_million": median * 1e6 / int(n_samples)}


def interleaved(fns, warmup: int, repeats: int) -> list[dict]:
    """Warm-up calls of every fn, then `repeats` rounds calling each once, so that drift of the
    machine hits all alike. Per fn: wall-time repeats and median, and the median CPU time of the
    process (all threads)."""
    for _ in range(int(warmup)):
        for fn in fns:
            fn()
    ts, cs = [[] for _ in fns], [[] for _ in fns]
    for _ in range(int(repeats)):
        for j, fn in enumerate(fns):
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            ts[j].append(time.perf_counter() - t0)
            cs[j].append(time.process_time() - c0)
    return [{"median_s": float(np.median(t)), "repeat_s": t, "median_cpu_s": float(np.median(c))}
            for t, c in zip(ts, cs)]
