#!/usr/bin/env bash
# For a machine with an NVIDIA GPU: build the CPU emulator and the CUDA program, then compare the
# kernels (dp4a and tensor-core mma) with the emulator byte for byte (random and held-out network
# inputs in each packing, and directions) and time 1920x1080 and 3840x2160 frames for both kernels,
# every packing, fp32 and half dequant, tiled and synthesized U; the shell tracer on the patch, on a
# surface of 8 periods tiled and synthesized (height with U), and on the cylinder, against the
# compiled tracer byte for byte. JSON on stdout and in build/benchmarks/gpu_check.json.
# Usage: infer_cuda/gpu_check.sh [--export DIR] [--random N] [--repeats R]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
nvidia-smi -L
"$PY" -m infer_cuda.build cpu
"$PY" -m infer_cuda.build cuda
exec "$PY" -m bench.gpu_check "$@"
