"""The native parts of infer_cuda: `python -m infer_cuda.build cpu` (the compiled emulator and
the compiled shell tracer, shared libraries loaded through ctypes) and `python -m
infer_cuda.build cuda` (the nvcc host programs of the inference kernels and of the shell tracer
for sm_80, sm_89, sm_90). Outputs go to build/infer_cuda/, written atomically
(pipeline/native.py)."""
from __future__ import annotations

import sys
from pathlib import Path

from pipeline.native import (CXX_FLAGS, OUT_ROOT, BuildError, NativeTarget,  # noqa: F401
                             build_cli, nvcc_path)

HERE = Path(__file__).resolve().parent
OUT_DIR = OUT_ROOT / "infer_cuda"
CUDA_ARCHS = ("80", "89", "90")
NVCC_FLAGS = ("-O3", "-std=c++17", "-fmad=false", "-Werror", "all-warnings", "-Xcompiler",
              "-Wall,-Wextra,-ffp-contract=off")


def cuda_flags(archs=CUDA_ARCHS) -> tuple:
    gencode = []
    for a in archs:
        gencode += ["-gencode", f"arch=compute_{a},code=sm_{a}"]
    return (*NVCC_FLAGS, *gencode)


CPU = NativeTarget("compiled emulator", OUT_DIR / "libqtp_cpu.so", (HERE / "qtp_cpu.cpp",),
                   (HERE / "qtp_cpu.cpp", HERE / "qtp_simd.h", HERE / "qtp_synth_scalar.h"))
SHELL_CPU = NativeTarget("compiled shell tracer", OUT_DIR / "libqtp_shell.so",
                         (HERE / "shell_cpu.cpp",),
                         (HERE / "shell_cpu.cpp", HERE / "shell_trace.h", HERE / "qtp_synth_scalar.h"))
SHELL_CUDA = NativeTarget("CUDA shell tracer", OUT_DIR / "qtp_shell", (HERE / "shell_trace.cu",),
                          (HERE / "shell_trace.cu", HERE / "shell_trace.h", HERE / "qtp_synth_scalar.h"),
                          flags=cuda_flags(), compiler="nvcc")
CUDA = NativeTarget("CUDA host program", OUT_DIR / "qtp_infer", (HERE / "qtp_infer.cu",),
                    (HERE / "qtp_infer.cu", HERE / "qtp_device.cuh", HERE / "qtp_mma.cuh", HERE / "host_io.h",
                     HERE / "qtp_synth_scalar.h"),
                    flags=cuda_flags(), compiler="nvcc")
CPU_SOURCES, CUDA_SOURCES = CPU.sources, CUDA.sources


def build_cpu(force: bool = False) -> Path:
    return CPU.build(force)


def build_shell_cuda(force: bool = False, archs=CUDA_ARCHS, output: Path | None = None) -> Path:
    """The CUDA shell tracer for `archs` (default: all three, at build/infer_cuda/qtp_shell)."""
    if tuple(archs) == CUDA_ARCHS and output is None:
        return SHELL_CUDA.build(force)
    return NativeTarget(SHELL_CUDA.name, Path(output) if output else SHELL_CUDA.output,
                        SHELL_CUDA.compiled, SHELL_CUDA.sources, cuda_flags(archs),
                        "nvcc").build(force)


def build_cuda(force: bool = False, archs=CUDA_ARCHS, output: Path | None = None,
               compile_check: bool = False, defines=(), host_opt: str | None = None) -> Path:
    """The host program for `archs` (default: all three, at build/infer_cuda/qtp_infer), or
    for fewer archs at `output` (a compile check that costs a third per arch left out). With
    compile_check, one instance of each kernel (width 32, half, synthesis: every branch of the
    source compiled and warning-checked, nothing else); its --dry-run and --host work for any
    export (the host paths hold every width). defines: extra -D macros (a test build).
    host_opt: another host optimization level than NVCC_FLAGS' -O3 ("-O0": a test build whose
    host code only runs a few hundred samples, compiled in a third of the time; the device
    code's ptxas level is its own and unchanged)."""
    if (tuple(archs) == CUDA_ARCHS and output is None and not compile_check and not defines
            and host_opt is None):
        return CUDA.build(force)
    flags = cuda_flags(archs)
    if host_opt is not None:
        if host_opt not in ("-O0", "-O1", "-O2", "-O3"):
            raise ValueError(f"build_cuda: host_opt {host_opt!r} is not -O0..-O3")
        flags = tuple(host_opt if f.startswith("-O") else f for f in flags)
    flags += (("-DQTP_COMPILE_CHECK=1",) if compile_check else ()) + tuple(f"-D{d}" for d in defines)
    target = NativeTarget(CUDA.name, Path(output) if output else CUDA.output, CUDA.compiled,
                          CUDA.sources, flags, "nvcc")
    return target.build(force)


def main(argv=None) -> int:
    return build_cli("python -m infer_cuda.build", __doc__,
                     {"cpu": (CPU, SHELL_CPU), "cuda": (CUDA, SHELL_CUDA),
                      "all": (CPU, SHELL_CPU, CUDA, SHELL_CUDA)}, argv)


if __name__ == "__main__":
    sys.exit(main())
