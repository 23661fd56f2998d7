"""Inference of an exported quantized triple-plane model: the dp4a CUDA kernel (qtp_device.cuh,
qtp_infer.cu) and its bit-exact CPU integer emulator (emulator.py, qtp_cpu.cpp)."""
