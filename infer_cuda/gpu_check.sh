#!/usr/bin/env bash
# For a machine with an NVIDIA GPU: build the CPU emulator, and the CUDA programs for the GPU found
# (nvidia-smi's compute capability) and nothing else, then compare the kernels (dp4a and
# tensor-core mma) with the emulator byte for byte (random and held-out network inputs in each
# packing, and directions; tiled and synthesized U), the shell tracer on the patch, on a surface of
# 8 periods tiled and synthesized (height with U) and on the cylinder against the compiled tracer,
# and only then time 1920x1080 and 3840x2160 frames for both kernels, every packing, fp32 and half
# dequant, tiled and synthesized U. JSON on stdout and in build/benchmarks/gpu_check.json, written
# after each part (a check cut short keeps its comparisons).
# Needs only a Python with numpy and PyYAML (and SciPy for the synthesis tables): the project's
# .venv when there is one, else python3. Building for one arch takes about 50 s of nvcc on the
# 2-core development machine (sm_90, qtp_infer; the shell tracer 5 s); the three-arch make cuda
# about 6 minutes.
# Usage: infer_cuda/gpu_check.sh [--export DIR] [--random N] [--repeats R]
#        infer_cuda/gpu_check.sh --host ...   the same comparisons on the CPU (make gpu-check-dry)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
case " $* " in
  *" --host "*) ;;
  *) nvidia-smi -L ;;
esac
"$PY" -m infer_cuda.build cpu
exec "$PY" -m bench.gpu_check "$@"
