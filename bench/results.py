"""results.json: what was measured, on which machine, with which versions and commit. Tables
and plots are rendered only from this file."""
from __future__ import annotations

import math
import os
import platform
import subprocess
from importlib import metadata

from pathlib import Path

from pipeline.config import REPO_ROOT

RESULTS_VERSION = 1
_PACKAGES = ("numpy", "torch", "brevitas", "scikit-image", "flip-evaluator", "pandas",
             "matplotlib", "mitsuba", "drjit")


def jsonable(x):
    """Floats that JSON cannot hold become the strings 'inf', '-inf', 'nan' (read back by
    number()); containers are converted recursively, numpy scalars to Python numbers."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if hasattr(x, "item") and not isinstance(x, (str, bytes)):
        try:
            x = x.item()
        except (TypeError, ValueError):
            pass
    if isinstance(x, float) and not math.isfinite(x):
        return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def number(x) -> float:
    """Inverse of jsonable for one value: 'inf' -> inf, None -> nan."""
    if x is None:
        return math.nan
    return float(x)


def machine() -> dict:
    """CPU model, core count, memory and GPU (via nvidia-smi when present)."""
    info = {"platform": platform.platform(), "machine": platform.machine(),
            "python": platform.python_version(), "cpu": _cpu_model(),
            "cpu_count": os.cpu_count(), "memory_gb": _memory_gb(), "gpu": _gpu_name(),
            "torch_threads": _torch_threads()}
    return info


def versions() -> dict:
    out = {}
    for p in _PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = None
    return out


def commit() -> dict:
    """HEAD commit of the repository and whether the tree differs from it ('none' before the
    first commit)."""
    def git(*args):
        try:
            r = subprocess.run(["git", "-C", str(REPO_ROOT), *args], capture_output=True,
                               text=True, timeout=30)
        except (OSError, subprocess.SubprocessError):
            return None
        return r.stdout.strip() if r.returncode == 0 else None

    head = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": head or "none", "dirty": bool(status) if status is not None else None}


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _memory_gb():
    try:
        with open("/proc/meminfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 1024 / 1024, 1)
    except OSError:
        pass
    return None


def _gpu_name():
    try:
        r = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                           capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() or None if r.returncode == 0 else None


def _torch_threads():
    try:
        import torch
    except ImportError:
        return None
    return torch.get_num_threads()


def sized(args, sizes: dict) -> None:
    """Fill the benchmark options left unset (None) from {option: (full, smoke)}: the smoke
    profile gets sizes that only check the benchmark runs."""
    small = args.profile == "smoke"
    for name, (full, quick) in sizes.items():
        if getattr(args, name) is None:
            setattr(args, name, quick if small else full)


def output_json(args, name: str) -> Path:
    """--out, else <build>/benchmarks/<name>.json (build: --build-dir, $BTF_BUILD, build/)."""
    from pipeline.stage import build_root

    return Path(args.out) if args.out else build_root(args.build_dir) / "benchmarks" / f"{name}.json"
