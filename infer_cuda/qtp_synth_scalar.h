// The two scalar pieces of U's synthesis that are plain float and integer code on every path
// (docs/synthesis.md, steps 4): sin(pi x) as reference.qtp_sinpi's fixed sequence, and
// reference.synth_hash. The compiled emulator (qtp_cpu.cpp) and the shell tracer (shell_trace.h,
// on the CPU and in CUDA) include both, the CUDA inference kernel (qtp_device.cuh) the hash; build
// with no FMA contraction (-ffp-contract=off; nvcc -fmad=false). The kernel spells sin(pi x) with
// explicit intrinsics instead. A change here is a change to pipeline/reference.py.
#pragma once

#include <cstdint>

#ifdef __CUDACC__
#define QTP_SYNTH_HD __host__ __device__ inline
#else
#define QTP_SYNTH_HD inline
#endif

namespace qtp_synth {

// sin(pi x) for x in [0, 1]: r = min(1 - x, x), s = r·r, Horner over the odd Taylor terms.
QTP_SYNTH_HD float sinpi(float x) {
    const float one_minus = 1.0f - x;
    const float r = one_minus < x ? one_minus : x;
    const float s = r * r;
    float p = -7.37043097615242e-3f;
    p = p * s + 8.214588463306427e-2f;
    p = p * s + -0.5992645025253296f;
    p = p * s + 2.550163984298706f;
    p = p * s + -5.167712688446045f;
    p = p * s + 3.1415927410125732f;
    return p * r;
}

// uint32 hash of an int32 tile id and the lattice (0 or 1), wrapping arithmetic.
QTP_SYNTH_HD uint32_t hash(int32_t ix, int32_t iy, uint32_t lattice) {
    uint32_t h = static_cast<uint32_t>(ix) * 0x9E3779B1u + static_cast<uint32_t>(iy) * 0x85EBCA77u +
                 lattice * 0xC2B2AE3Du;
    h ^= h >> 16;
    h *= 0x7FEB352Du;
    h ^= h >> 15;
    h *= 0x846CA68Bu;
    h ^= h >> 16;
    return h;
}

}  // namespace qtp_synth
