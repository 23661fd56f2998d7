"""Builds the native parts of infer_cuda: `python -m infer_cuda.build cpu` (the compiled emulator,
a shared library loaded through ctypes) and `python -m infer_cuda.build cuda` (the nvcc host
program for sm_80, sm_89, sm_90). Outputs go to build/infer_cuda/, written atomically."""
from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from pipeline.console import get_logger

log = get_logger("infer_cuda.build")

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
OUT_DIR = ROOT / "build" / "infer_cuda"
CPU_SOURCES = (HERE / "qtp_cpu.cpp",)
CUDA_SOURCES = (HERE / "qtp_infer.cu", HERE / "qtp_device.cuh", HERE / "host_io.h")
CPU_LIB = OUT_DIR / "libqtp_cpu.so"
# The training kernels (train/train_cpu.cpp: plane fetch, int8 MLP step) are built here too,
# with the same flags, so one command (`python -m infer_cuda.build cpu`, run by setup) builds
# every native CPU part.
TRAIN_SOURCES = (ROOT / "train" / "train_cpu.cpp",)
TRAIN_LIB = ROOT / "build" / "train" / "libqtp_train.so"
CUDA_BIN = OUT_DIR / "qtp_infer"
CUDA_ARCHS = ("80", "89", "90")
# No FMA contraction anywhere in the contract arithmetic (DESIGN §4); -O3 vectorizes the
# per-channel lerps, which IEEE semantics permit without -ffast-math.
CXX_FLAGS = ("-O3", "-std=c++17", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math",
             "-Wall", "-Wextra", "-Werror", "-pthread")
NVCC_FLAGS = ("-O3", "-std=c++17", "-fmad=false", "-Werror", "all-warnings", "-Xcompiler",
              "-Wall,-Wextra,-ffp-contract=off")


class BuildError(RuntimeError):
    pass


def _digest(sources, flags) -> str:
    h = hashlib.sha256()
    for s in sources:
        h.update(s.name.encode())
        h.update(s.read_bytes())
    h.update(" ".join(flags).encode())
    return h.hexdigest()


def _stamp(target: Path) -> Path:
    return target.with_name(target.name + ".sha256")


def is_current(target: Path, sources, flags) -> bool:
    st = _stamp(target)
    return target.is_file() and st.is_file() and st.read_text().strip() == _digest(sources, flags)


def _compile(cmd_of, target: Path, sources, flags) -> Path:
    """Compile into a temporary file next to target, then rename (a reader never sees half a
    library); the stamp, written last, holds the digest of sources and flags."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-" + target.name + ".", dir=target.parent)
    os.close(fd)
    try:
        cmd = cmd_of(tmp)
        log.info("compiling %s", " ".join(cmd))
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0 or r.stderr.strip():
            raise BuildError(f"{target}: compiler failed or warned (rc={r.returncode}):\n{r.stderr}{r.stdout}")
        os.chmod(tmp, 0o755)
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    stamp = _stamp(target)
    tmp_stamp = stamp.with_name(".tmp-" + stamp.name + f".{os.getpid()}")
    tmp_stamp.write_text(_digest(sources, flags) + "\n")
    os.replace(tmp_stamp, stamp)
    return target


def _build_shared(target: Path, sources, force: bool) -> Path:
    if not force and is_current(target, sources, CXX_FLAGS):
        return target
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if not cxx:
        raise BuildError("no C++ compiler found (set CXX or install g++)")
    return _compile(lambda out: [cxx, *CXX_FLAGS, *map(str, sources), "-o", out],
                    target, sources, CXX_FLAGS)


def build_cpu(force: bool = False) -> Path:
    """The compiled emulator (infer_cuda/qtp_cpu.cpp)."""
    return _build_shared(CPU_LIB, CPU_SOURCES, force)


def build_train_cpu(force: bool = False) -> Path:
    """The training kernels (train/train_cpu.cpp)."""
    return _build_shared(TRAIN_LIB, TRAIN_SOURCES, force)


def nvcc_path() -> str | None:
    return os.environ.get("NVCC") or shutil.which("nvcc") or (
        "/usr/local/cuda/bin/nvcc" if Path("/usr/local/cuda/bin/nvcc").is_file() else None)


def cuda_flags(archs=CUDA_ARCHS) -> tuple:
    gencode = []
    for a in archs:
        gencode += ["-gencode", f"arch=compute_{a},code=sm_{a}"]
    return (*NVCC_FLAGS, *gencode)


def build_cuda(force: bool = False, archs=CUDA_ARCHS) -> Path:
    flags = cuda_flags(archs)
    if not force and is_current(CUDA_BIN, CUDA_SOURCES, flags):
        return CUDA_BIN
    nvcc = nvcc_path()
    if not nvcc:
        raise BuildError("nvcc not found (set NVCC or put the CUDA toolkit on PATH)")
    return _compile(lambda out: [nvcc, *flags, str(HERE / "qtp_infer.cu"), "-o", out],
                    CUDA_BIN, CUDA_SOURCES, flags)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m infer_cuda.build", description=__doc__)
    ap.add_argument("target", choices=("cpu", "cuda", "all"))
    ap.add_argument("--force", action="store_true", help="rebuild even when sources are unchanged")
    args = ap.parse_args(argv)
    try:
        if args.target in ("cpu", "all"):
            print(build_cpu(args.force))
            print(build_train_cpu(args.force))
        if args.target in ("cuda", "all"):
            print(build_cuda(args.force))
    except BuildError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
