"""`make ray-bench`: whole pipelines of two materials through Ray (side by side, as tasks) against
the same two run one after the other locally, on this machine. Wall time of the driver, from
empty build folders, repeats interleaved (local, ray, local, ray, …); the Ray figure includes
starting and stopping the local cluster. Writes <build>/benchmarks/ray.json and ray.md.

    python -m bench.ray_bench [--profile smoke] [--materials "leather flat"] [--repeats 3]
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.results import commit, jsonable, machine, versions
from pipeline.config import REPO_ROOT, build_root, load_config
from pipeline.console import get_logger
from pipeline.executor import ray_module
from pipeline.io import write_json_atomic, write_text_atomic

log = get_logger("bench.ray")


def one_run(materials: list[str], profile: str, executor: str, workdir: Path) -> float:
    """Wall seconds of `python -m pipeline.fanout` from an empty build folder."""
    build = workdir / f"build-{executor}"
    shutil.rmtree(build, ignore_errors=True)
    cmd = [sys.executable, "-m", "pipeline.fanout", "--materials", " ".join(materials),
           "--profile", profile, "--build-dir", str(build), "--set", f"pipeline.executor={executor}"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode:
        raise SystemExit(f"ray_bench: {executor} run failed:\n{r.stdout[-2000:]}{r.stderr[-2000:]}")
    shutil.rmtree(build, ignore_errors=True)
    return wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.ray_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="smoke")
    ap.add_argument("--materials", default="leather flat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--build-dir", default=None)
    args = ap.parse_args(argv)
    materials = args.materials.split()
    for m in materials:
        load_config(args.profile, m)
    out = build_root(args.build_dir) / "benchmarks" / "ray.json"
    runs = {"local": [], "ray": []}
    with tempfile.TemporaryDirectory(prefix="ray-bench-") as tmp:
        for i in range(args.repeats):
            for ex in ("local", "ray"):
                runs[ex].append(one_run(materials, args.profile, ex, Path(tmp)))
                log.info(f"repeat {i + 1}/{args.repeats}: {ex} {runs[ex][-1]:.1f} s")
    med = {k: statistics.median(v) for k, v in runs.items()}
    res = {"benchmark": "two material pipelines: Ray tasks side by side vs one after the other",
           "measures": "wall time of the driver from empty build folders; Ray includes starting "
                       "and stopping its local cluster",
           "profile": args.profile, "materials": materials, "repeats": args.repeats,
           "order": "interleaved: local, ray per repeat",
           "wall_s": runs, "median_s": med,
           "spread_s": {k: [min(v), max(v)] for k, v in runs.items()},
           "local_over_ray": med["local"] / med["ray"],
           "machine": machine(), "versions": {**versions(), "ray": ray_module().__version__},
           "commit": commit()}
    write_json_atomic(out, jsonable(res))
    md = ["# Two material pipelines: Ray against one after the other", "",
          f"Profile {args.profile}, materials {', '.join(materials)}, {args.repeats} repeats "
          f"interleaved; wall time of the driver from empty build folders.", "",
          "| executor | median s | min s | max s |", "|---|---:|---:|---:|"]
    md += [f"| {k} | {med[k]:.1f} | {min(v):.1f} | {max(v):.1f} |" for k, v in runs.items()]
    md += ["", f"local / ray: {res['local_over_ray']:.2f}×", ""]
    write_text_atomic(out.with_suffix(".md"), "\n".join(md))
    log.info(f"-> {out}: local {med['local']:.1f} s, ray {med['ray']:.1f} s (median), "
             f"local/ray {res['local_over_ray']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
