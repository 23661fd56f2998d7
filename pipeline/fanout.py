"""`make all MATERIALS="leather fabric tiles"`: the whole pipeline of several materials, one after
the other (pipeline.executor local) or as Ray tasks side by side (ray; docs/cluster.md).

Each material's pipeline is the stage CLIs in order (synth, train, train.export, infer_cuda,
bench), each skipped when up to date as always; its output goes to
<build>/<profile>/<material>/pipeline.log. On Ray a material is one task that declares
`ray.cpus_per_material` CPUs and, where the cluster has GPUs, one GPU (training and the CUDA
kernel use it); inside it the stages run with the local executor. A driver killed midway is rerun
with the same command: the stamps skip what finished and each stage resumes its own work.
The summary (`make report`) reads every material's results afterwards.

A stage process dies with the process that started it (Linux's parent-death signal), so a
driver or Ray worker killed midway leaves no stage running on behind it to race the rerun.
"""
from __future__ import annotations

import argparse
import ctypes
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from .config import REPO_ROOT, ConfigError, build_root, load_config
from .console import get_logger
from .errors import UserError
from .io import write_json_atomic

STAGES = ("synth", "train", "train.export", "infer_cuda", "bench")
LOG = "pipeline.log"
log = get_logger("fanout")


def _die_with_parent() -> None:
    """In the child before exec: SIGKILL when the parent dies (prctl PR_SET_PDEATHSIG)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):    # not Linux: the child outlives a killed parent
        pass


def run_material(material: str, profile: str, overrides: list[str], build: str,
                 stages=STAGES, python: str = sys.executable) -> dict:
    """Run one material's stages as subprocesses; returns {material, rc, stage, seconds, log}."""
    root = Path(build) / profile / material
    root.mkdir(parents=True, exist_ok=True)
    sets = [a for o in [*overrides, "pipeline.executor=local"] for a in ("--set", o)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        p for p in (str(REPO_ROOT), os.environ.get("PYTHONPATH")) if p)}
    t0 = time.perf_counter()
    with open(root / LOG, "w", encoding="utf-8") as out:
        for stage in stages:
            cmd = [python, "-m", stage, "--material", material, "--profile", profile,
                   "--build-dir", str(build), *sets]
            out.write(f"$ {' '.join(cmd)}\n")
            out.flush()
            rc = subprocess.run(cmd, cwd=REPO_ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
                                preexec_fn=_die_with_parent if sys.platform == "linux" else None
                                ).returncode
            if rc:
                return {"material": material, "rc": rc, "stage": stage, "log": str(root / LOG),
                        "seconds": time.perf_counter() - t0, "host": os.uname().nodename}
    return {"material": material, "rc": 0, "stage": None, "log": str(root / LOG),
            "seconds": time.perf_counter() - t0, "host": os.uname().nodename}


def fan_out(materials: list[str], profile: str, overrides: list[str], build: Path, cfg,
            stages=STAGES) -> list[dict]:
    """Every material's pipeline (`stages` of it); results in the order given."""
    if cfg.pipeline.executor == "local":
        results = []
        for m in materials:
            log.info(f"{m}: pipeline started")
            r = run_material(m, profile, overrides, str(build), stages)
            log.info(_line(r))
            results.append(r)
        return results
    from .executor import ray_session

    with ray_session(cfg) as ray:
        gpus = ray.cluster_resources().get("GPU", 0)
        task = ray.remote(num_cpus=cfg.ray.cpus_per_material, num_gpus=1 if gpus else 0,
                          max_retries=1)(run_material)
        refs = {task.remote(m, profile, overrides, str(build), stages, sys.executable): m
                for m in materials}
        log.info(f"ray: {len(refs)} material pipelines as tasks ({cfg.ray.cpus_per_material} CPU"
                 f"{', 1 GPU' if gpus else ''} each; the cluster has "
                 f"{int(ray.cluster_resources().get('CPU', 0))} CPUs, {int(gpus)} GPUs)")
        done = {}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            r = ray.get(ready[0])
            done[refs[ready[0]]] = r
            log.info(_line(r) + f" ({len(done)}/{len(refs)})")
    return [done[m] for m in materials]


def _line(r: dict) -> str:
    if r["rc"]:
        return f"{r['material']}: failed in stage {r['stage']} (exit {r['rc']}); see {r['log']}"
    return f"{r['material']}: pipeline done in {r['seconds']:.1f} s on {r['host']}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.fanout", description=__doc__.split("\n\n")[0])
    ap.add_argument("--materials", required=True, help="space-separated material names")
    ap.add_argument("--profile", default="default")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--build-dir", default=None)
    ap.add_argument("--stages", default=",".join(STAGES),
                    help=f"comma-separated, in pipeline order (default: {','.join(STAGES)})")
    args = ap.parse_args(argv)
    try:
        stages = tuple(s.strip() for s in args.stages.split(",") if s.strip())
        bad = [s for s in stages if s not in STAGES]
        if bad or not stages or list(stages) != sorted(stages, key=STAGES.index) \
                or len(set(stages)) != len(stages):
            raise ConfigError(f"--stages {args.stages!r}: name stages of {', '.join(STAGES)}, "
                              f"each once, in that order")
        materials = args.materials.split()
        if not materials:
            raise ConfigError("MATERIALS: no material named")
        if len(set(materials)) != len(materials):
            raise ConfigError(f"MATERIALS: {args.materials!r} names a material twice")
        cfgs = [load_config(args.profile, m, args.overrides, build_dir=args.build_dir)
                for m in materials]                 # every name and setting checked first
        build = build_root(args.build_dir).resolve()
        t0 = time.perf_counter()
        results = fan_out(materials, args.profile, args.overrides, build, cfgs[0], stages)
        wall = time.perf_counter() - t0
        write_json_atomic(build / args.profile / "fanout.json",
                          {"executor": cfgs[0].pipeline.executor, "stages": list(stages),
                           "wall_s": wall,
                           "materials": results})
        failed = [r for r in results if r["rc"]]
        log.info(f"{len(results) - len(failed)} of {len(results)} pipelines done in {wall:.1f} s"
                 f" ({cfgs[0].pipeline.executor}); make report PROFILE={args.profile} summarizes them")
        return 1 if failed else 0
    except UserError as e:
        log.error(f"{'config error' if isinstance(e, ConfigError) else 'error'}: {e}")
        return e.exit_code
    except KeyboardInterrupt:
        log.error("fanout: interrupted; run the same command again to resume (stamps skip what "
                  "finished)")
        return 130


if __name__ == "__main__":
    sys.exit(main())
