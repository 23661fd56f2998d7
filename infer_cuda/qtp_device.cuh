// Device helpers of the quantized triple-plane kernel (docs/contract.md): bilinear fetch, quantize,
// pack_int8x4, layer_int8<IN,OUT> with __dp4a. The numpy reference (pipeline/reference.py)
// mirrors each helper one for one, with the same name and the same order of operations; the
// compiled emulator (qtp_cpu.cpp) fuses them per ISA (docs/contract.md has the table).
//
// ============================ The integer inference contract, step by step =====================
// All float arithmetic is IEEE binary32, round to nearest even, one rounding per operation, no
// fused multiply-add (here __fmul_rn/__fadd_rn/__fsub_rn, which nvcc never contracts; the build
// also passes -fmad=false; the C++ side compiles with -ffp-contract=off).
//
// fetch_bilinear(plane, rows, cols, s0, s1, wrap) -> 8 channels   (the interpolation order)
//   1. valid = isfinite(s0) && isfinite(s1); if !valid: s0 = s1 = 0.
//   2. wrap (plane U):  s = s - floor(s)            (any finite uv; result in [0, 1])
//      clamp (H, D):    s = min(max(s, 0), 1)
//   3. x = s0 * cols - 0.5;  y = s1 * rows - 0.5    (texel centres at (i + 0.5) / N)
//   4. xf = floor(x); tx = x - xf; ux = 1 - tx;  yf = floor(y); ty = y - yf; uy = 1 - ty
//      ix = int(xf), iy = int(yf)                   (ix in [-1, cols-1], iy in [-1, rows-1])
//   5. wrap:  x0 = ix < 0 ? cols-1 : ix;   x1 = ix+1 >= cols ? 0 : ix+1      (same for y)
//      clamp: x0 = max(ix, 0);             x1 = min(ix+1, cols-1)             (same for y)
//   6. per channel c, with v_yx = plane[c][y][x]:
//        top = v00*ux + v01*tx;   bot = v10*ux + v11*tx;   f = top*uy + bot*ty
//      evaluated exactly in this order: (v00*ux) + (v01*tx), (v10*ux) + (v11*tx),
//      (top*uy) + (bot*ty).
//   7. f = (valid && isfinite(f)) ? f : 0           (docs/contract.md: non-finite features become 0)
//   The first coordinate picks the column x, the second the row y; the plane is stored as
//   [2][rows][cols][4] (train/export_format.py), so channels 0-3 and 4-7 of a texel are one
//   float4 each. Hardware texture filtering (8-bit weights) is not used.
// features = [H(8) at h2, U(8) at uv, D(8) at d2]
// quantize(y, inv_s) = int(rint(clamp(y * inv_s, -127, 127)))           (rint: nearest even)
// layer l: acc[o] = sum_i q[i] * w[o][i] in int32 (dp4a over words of 4 int8); a = max(acc, 0)
//   hidden: y = float(a) * deq_l[o];  half variant: y = float(half_rn(y));  q' = quantize(y, inv_s_{l+1})
//   a wide output-layer input (model.json in_bits b in 9..12, Params.out_qmax = 2^(b-1) - 1): the
//   last hidden layer's q' = int(rint(clamp(y * inv_s_3, -out_qmax, out_qmax))), and the output
//   layer's acc[o] = sum_i q'[i] * w[o][i] in int32 (layer_wide; |acc| <= 64 * 2047 * 127 < 2^24)
//   last:   rgb = float(a) * deq_last[o];  log1p models: rgb = qtp_expm1(rgb); sqrt: rgb = rgb * rgb
// qtp_expm1(y): y = min(max(y, -87), 88); k = rint(y * 1.44269504); r = (y - k*0.693359375)
//   - k*(-2.12194440e-4); p = 1.9875691500e-4, then p = p*r + c for c in (1.3981999507e-3,
//   8.3334519073e-3, 4.1665795894e-2, 1.6666665459e-1, 5.0000001201e-1); e = (p*(r*r) + r) + 1;
//   return e * 2^k - 1. A fixed sequence, because expf differs in the last bit between libraries.
// dir_inputs (directions -> h2, d2; the dirs packing): normalize wo, wi; h = normalize(wo + wi);
//   d = wi in h's frame; inverse concentric map with a fixed atan polynomial (docs/contract.md).
// synth_fetch (synthesis of U, docs/synthesis.md) replaces U's fetch when synthesis is on: two
//   lattices of tiles, a hashed offset per tile, two fetches of the Gaussianized U, a blend
//   normalized by the L2 norm of the sinpi weights, each channel's inverse LUT.
// ===============================================================================================
#pragma once

#include <cstdint>
#include <cmath>
#include <cstring>
#include <cuda_fp16.h>

#include "qtp_synth_scalar.h"

namespace qtp {

constexpr int kIn = 24, kOut = 3, kLayers = 4;

// The network 24 -> HID -> HID -> HID -> 3 for one hidden width (16, 32 or 64: the widths the
// host program instantiates, pipeline/reference.py HIDDEN_WIDTHS). Weight words as in weights.i8.
template <int HID>
struct Net {
    static_assert(HID % 4 == 0 && HID <= 64, "hidden width: a multiple of 4, at most 64");
    // int32 weight words, e.g. 728 = (24*32 + 32*32 + 32*32 + 32*3) / 4 for HID = 32.
    static constexpr int kWeightWords = (kIn * HID + HID * HID * 2 + HID * kOut) / 4;
    // First word of each layer (0, 192, 448, 704 for HID = 32).
    static constexpr int kWordOffset0 = 0, kWordOffset1 = kIn * HID / 4,
                         kWordOffset2 = (kIn * HID + HID * HID) / 4,
                         kWordOffset3 = (kIn * HID + 2 * HID * HID) / 4;
};

struct Plane {
    const float4* data;  // [2][rows][cols] float4
    int rows, cols;
};

constexpr int kMaxHid = 64;

struct Params {
    float inv_s_in[kLayers];
    float deq[kLayers][kMaxHid];  // deq[l][o]: output o of layer l (one weight scale per output row)
    int out_space;  // 0 linear, 1 log1p, 2 sqrt
    int out_qmax;   // the output layer input's clamp: 127 (int8), or 2^(b-1) - 1 for b <= 12 bits
};

// Directions -> (h2, d2) (reference.network_inputs, docs/contract.md "Directions"): one host and
// device function, so that the host's decode (--decode-out) and the GPU's are the same sequence.
// On the device every operation is an explicit IEEE round-to-nearest intrinsic; the host side is
// plain float arithmetic compiled with -ffp-contract=off (sqrtf and / are correctly rounded).
#ifdef __CUDA_ARCH__
#define QTP_ADD(a, b) __fadd_rn(a, b)
#define QTP_SUB(a, b) __fsub_rn(a, b)
#define QTP_MUL(a, b) __fmul_rn(a, b)
#define QTP_DIV(a, b) __fdiv_rn(a, b)
#define QTP_SQRT(a) __fsqrt_rn(a)
#else
#define QTP_ADD(a, b) ((a) + (b))
#define QTP_SUB(a, b) ((a) - (b))
#define QTP_MUL(a, b) ((a) * (b))
#define QTP_DIV(a, b) ((a) / (b))
#define QTP_SQRT(a) sqrtf(a)
#endif

__host__ __device__ inline bool finite_bits(float f) {
    uint32_t u;
    memcpy(&u, &f, 4);
    return (u & 0x7f800000u) != 0x7f800000u;
}

// (4/pi) atan(q) for q in [-1, 1]: reference.qtp_atan4 (P(1) = 1 exactly).
__host__ __device__ inline float qtp_atan4(float q) {
    const float c[8] = {-0.005061422009021044f, 0.027485523372888565f, -0.07070459425449371f, 0.12242978811264038f,
                        -0.17696498334407806f, 0.2539440989494324f, -0.4243670701980591f, 1.2732386589050293f};
    const float s = QTP_MUL(q, q);
    float p = c[0];
    for (int k = 1; k < 8; ++k) p = QTP_ADD(QTP_MUL(p, s), c[k]);
    return QTP_MUL(p, q);
}

// reference.qtp_normalize: zero, overflowing or non-finite vectors become the pole (0, 0, 1).
__host__ __device__ inline void qtp_normalize(float& x, float& y, float& z) {
    const float n2 = QTP_ADD(QTP_ADD(QTP_MUL(x, x), QTP_MUL(y, y)), QTP_MUL(z, z));
    if (finite_bits(n2) && n2 > 0.0f) {
        const float inv = QTP_DIV(1.0f, QTP_SQRT(n2));
        x = QTP_MUL(x, inv); y = QTP_MUL(y, inv); z = QTP_MUL(z, inv);
    } else {
        x = 0.0f; y = 0.0f; z = 1.0f;
    }
}

__host__ __device__ inline float qtp_clamp01(float v) { return v < 0.0f ? 0.0f : (v > 1.0f ? 1.0f : v); }

// reference.qtp_to_square: inverse concentric map, lift 0 orthographic, 1 equal-area.
__host__ __device__ inline void qtp_to_square(float x, float y, float z, int lift, float& s0, float& s1) {
    if (lift) {
        const float k = QTP_DIV(1.0f, QTP_SQRT(QTP_ADD(1.0f, fabsf(z))));
        x = QTP_MUL(x, k); y = QTP_MUL(y, k);
    }
    float rho = QTP_SQRT(QTP_ADD(QTP_MUL(x, x), QTP_MUL(y, y)));
    if (rho > 1.0f) { x = QTP_DIV(x, rho); y = QTP_DIV(y, rho); rho = 1.0f; }
    const bool xmaj = fabsf(x) > fabsf(y);
    const float major = xmaj ? x : y, minor = xmaj ? y : x;
    const float t = qtp_atan4(QTP_DIV(minor, major == 0.0f ? 1.0f : major));
    const float r = major < 0.0f ? -rho : rho;
    const float rt = QTP_MUL(r, t);
    s0 = qtp_clamp01(QTP_MUL(QTP_ADD(xmaj ? r : rt, 1.0f), 0.5f));
    s1 = qtp_clamp01(QTP_MUL(QTP_ADD(xmaj ? rt : r, 1.0f), 0.5f));
}

// (wo, wi) -> h2 = (in4[0], in4[1]), d2 = (in4[2], in4[3]): reference.network_inputs.
__host__ __device__ inline void dir_inputs(const float wo[3], const float wi[3], int lift, float in4[4]) {
    float ox = wo[0], oy = wo[1], oz = wo[2], ix = wi[0], iy = wi[1], iz = wi[2];
    qtp_normalize(ox, oy, oz);
    qtp_normalize(ix, iy, iz);
    float hx = QTP_ADD(ox, ix), hy = QTP_ADD(oy, iy), hz = QTP_ADD(oz, iz);
    qtp_normalize(hx, hy, hz);
    const float rho = QTP_SQRT(QTP_ADD(QTP_MUL(hx, hx), QTP_MUL(hy, hy)));
    const bool pole = !(rho > 0.0f);
    const float cp = pole ? 1.0f : QTP_DIV(hx, rho), sp = pole ? 0.0f : QTP_DIV(hy, rho);
    const float x = QTP_ADD(QTP_MUL(ix, cp), QTP_MUL(iy, sp));
    const float y = QTP_SUB(QTP_MUL(iy, cp), QTP_MUL(ix, sp));
    const float dx = QTP_SUB(QTP_MUL(x, hz), QTP_MUL(iz, rho));
    const float dz = QTP_ADD(QTP_MUL(x, rho), QTP_MUL(iz, hz));
    qtp_to_square(hx, hy, hz, lift, in4[0], in4[1]);
    qtp_to_square(dx, y, dz, lift, in4[2], in4[3]);
}

// Bytes per packed record, by packing (0 fp32, 1 fp16, 2 unorm16, 3 dirs; host_io.h kRecordBytes).
__host__ __device__ constexpr int record_bytes(int packing) {
    return packing == 0 ? 24 : (packing == 1 ? 12 : (packing == 2 ? 16 : 32));
}

// One packed input record -> the 6 float32 inputs (docs/contract.md, "Packed inputs"); the same
// function decodes on the host (qtp_infer --decode-out) and on the GPU.
// packing 0: 6 x float32; 1: 6 x binary16 (exact conversion); 2: u, v float32, then 4 x uint16
// unorm decoded as float(q) / 65535 (one IEEE division); 3: u, v, wo (3), wi (3) float32, the
// directions mapped by dir_inputs with the export's lift (0 orthographic, 1 equal-area).
__host__ __device__ inline void decode_input(const unsigned char* rec, int packing, int lift, float in6[6]) {
    if (packing == 0) {
        const float* f = reinterpret_cast<const float*>(rec);
        for (int k = 0; k < 6; ++k) in6[k] = f[k];
    } else if (packing == 1) {
        // Exact conversion; every NaN becomes the one quiet NaN 0x7fc00000 (host and device
        // conversions keep different payloads otherwise).
        const __half* h = reinterpret_cast<const __half*>(rec);
        const uint16_t* bits = reinterpret_cast<const uint16_t*>(rec);
        for (int k = 0; k < 6; ++k) {
            if ((bits[k] & 0x7fffu) > 0x7c00u) {
                const uint32_t qnan = 0x7fc00000u;
                float f;
                memcpy(&f, &qnan, 4);
                in6[k] = f;
            } else {
                in6[k] = __half2float(h[k]);
            }
        }
    } else if (packing == 2) {
        const float* f = reinterpret_cast<const float*>(rec);
        const uint16_t* q = reinterpret_cast<const uint16_t*>(rec + 8);
        in6[0] = f[0];
        in6[1] = f[1];
        for (int k = 0; k < 4; ++k) in6[2 + k] = QTP_DIV(static_cast<float>(q[k]), 65535.0f);
    } else {
        const float* f = reinterpret_cast<const float*>(rec);
        in6[0] = f[0];
        in6[1] = f[1];
        dir_inputs(f + 2, f + 5, lift, in6 + 2);
    }
}

struct Synth {
    Plane g;              // Gaussianized U, U's shape
    const float* lut;     // [8][lut_size]
    const float2* off;    // [mask + 1] offsets (x, y)
    int lut_size;
    unsigned mask;
    float tile_scale;
};

// The per-sample contract below runs on the GPU and, compiled for the host, in the program's
// --host mode (docs/contract.md): every operation is a macro that is the explicit IEEE
// round-to-nearest intrinsic on the device and the same operation in plain host code (compiled
// with -ffp-contract=off); __dp4a is defined on the host by its PTX semantics (four signed byte
// products added to the accumulator, wrapping), __ldg is a plain load.
#define QTP_DEV __host__ __device__ __forceinline__
#ifdef __CUDA_ARCH__
#define QTP_UNROLL _Pragma("unroll")
#else
#define QTP_UNROLL
#endif
#ifdef __CUDA_ARCH__
#define QTP_F2I_RN(x) __float2int_rn(x)
#define QTP_I2F_RN(i) __int2float_rn(i)
#define QTP_LDG(p) __ldg(p)
#define QTP_DP4A(a, b, c) __dp4a(a, b, c)
#else
#define QTP_F2I_RN(x) static_cast<int>(nearbyintf(x))
#define QTP_I2F_RN(i) static_cast<float>(i)
#define QTP_LDG(p) (*(p))
#define QTP_DP4A(a, b, c) qtp_host_dp4a(a, b, c)
inline int qtp_host_dp4a(int a, int b, int c) {
    uint32_t acc = static_cast<uint32_t>(c);
    for (int k = 0; k < 4; ++k) {
        const int x = static_cast<int8_t>(static_cast<uint32_t>(a) >> (8 * k));
        const int y = static_cast<int8_t>(static_cast<uint32_t>(b) >> (8 * k));
        acc += static_cast<uint32_t>(x * y);
    }
    return static_cast<int>(acc);
}
#endif

QTP_DEV uint32_t qtp_float_as_uint(float f) {
#ifdef __CUDA_ARCH__
    return __float_as_uint(f);
#else
    uint32_t u;
    std::memcpy(&u, &f, 4);
    return u;
#endif
}

QTP_DEV float qtp_uint_as_float(uint32_t u) {
#ifdef __CUDA_ARCH__
    return __uint_as_float(u);
#else
    float f;
    std::memcpy(&f, &u, 4);
    return f;
#endif
}

QTP_DEV int qtp_imax(int a, int b) { return a > b ? a : b; }
QTP_DEV int qtp_imin(int a, int b) { return a < b ? a : b; }

QTP_DEV bool is_finite(float f) {
    return (qtp_float_as_uint(f) & 0x7f800000u) != 0x7f800000u;
}

QTP_DEV float4 lerp4(float4 a, float wa, float4 b, float wb) {
    return make_float4(QTP_ADD(QTP_MUL(a.x, wa), QTP_MUL(b.x, wb)),
                       QTP_ADD(QTP_MUL(a.y, wa), QTP_MUL(b.y, wb)),
                       QTP_ADD(QTP_MUL(a.z, wa), QTP_MUL(b.z, wb)),
                       QTP_ADD(QTP_MUL(a.w, wa), QTP_MUL(b.w, wb)));
}

QTP_DEV float4 keep_finite(float4 f, bool valid) {
    return make_float4(valid && is_finite(f.x) ? f.x : 0.0f, valid && is_finite(f.y) ? f.y : 0.0f,
                       valid && is_finite(f.z) ? f.z : 0.0f, valid && is_finite(f.w) ? f.w : 0.0f);
}

// Steps 1-7 above; out[0] = channels 0-3, out[1] = channels 4-7.
template <bool WRAP>
QTP_DEV void fetch_bilinear(const Plane& p, float s0, float s1, float4 out[2]) {
    const bool valid = is_finite(s0) && is_finite(s1);
    if (!valid) { s0 = 0.0f; s1 = 0.0f; }
    if (WRAP) {
        s0 = QTP_SUB(s0, floorf(s0));
        s1 = QTP_SUB(s1, floorf(s1));
    } else {
        s0 = fminf(fmaxf(s0, 0.0f), 1.0f);
        s1 = fminf(fmaxf(s1, 0.0f), 1.0f);
    }
    const float x = QTP_SUB(QTP_MUL(s0, static_cast<float>(p.cols)), 0.5f);
    const float y = QTP_SUB(QTP_MUL(s1, static_cast<float>(p.rows)), 0.5f);
    const float xf = floorf(x), yf = floorf(y);
    const float tx = QTP_SUB(x, xf), ty = QTP_SUB(y, yf);
    const float ux = QTP_SUB(1.0f, tx), uy = QTP_SUB(1.0f, ty);
    const int ix = static_cast<int>(xf), iy = static_cast<int>(yf);
    int x0, x1, y0, y1;
    if (WRAP) {
        x0 = ix < 0 ? p.cols - 1 : ix; x1 = ix + 1 >= p.cols ? 0 : ix + 1;
        y0 = iy < 0 ? p.rows - 1 : iy; y1 = iy + 1 >= p.rows ? 0 : iy + 1;
    } else {
        x0 = qtp_imax(ix, 0); x1 = qtp_imin(ix + 1, p.cols - 1);
        y0 = qtp_imax(iy, 0); y1 = qtp_imin(iy + 1, p.rows - 1);
    }
    const int layer = p.rows * p.cols;
QTP_UNROLL
    for (int L = 0; L < 2; ++L) {
        const float4* d = p.data + L * layer;
        const float4 v00 = QTP_LDG(d + y0 * p.cols + x0), v01 = QTP_LDG(d + y0 * p.cols + x1);
        const float4 v10 = QTP_LDG(d + y1 * p.cols + x0), v11 = QTP_LDG(d + y1 * p.cols + x1);
        const float4 top = lerp4(v00, ux, v01, tx);
        const float4 bot = lerp4(v10, ux, v11, tx);
        out[L] = keep_finite(lerp4(top, uy, bot, ty), valid);
    }
}

QTP_DEV int quantize(float y, float inv_s, float qmax = 127.0f) {
    const float t = fminf(fmaxf(QTP_MUL(y, inv_s), -qmax), qmax);
    return QTP_F2I_RN(t);
}

QTP_DEV uint32_t pack_int8x4(int a, int b, int c, int d) {
    return (static_cast<uint32_t>(a) & 0xffu) | ((static_cast<uint32_t>(b) & 0xffu) << 8) |
           ((static_cast<uint32_t>(c) & 0xffu) << 16) | ((static_cast<uint32_t>(d) & 0xffu) << 24);
}

QTP_DEV uint32_t quantize_pack(float4 f, float inv_s) {
    return pack_int8x4(quantize(f.x, inv_s), quantize(f.y, inv_s), quantize(f.z, inv_s), quantize(f.w, inv_s));
}

// relu, dequantize (fp32 or through half), requantize.
template <bool HALF>
QTP_DEV int requantize(int acc, float deq, float inv_s, float qmax = 127.0f) {
    float y = QTP_MUL(QTP_I2F_RN(qtp_imax(acc, 0)), deq);
    if (HALF) y = __half2float(__float2half_rn(y));
    return quantize(y, inv_s, qmax);
}

// acc[o] = sum_g dp4a(in[g], w[o*IN/4 + g]); w in shared memory, words as in weights.i8.
template <int IN, int OUT>
QTP_DEV void layer_int8(const int* __restrict__ w, const uint32_t (&in)[IN / 4], int (&acc)[OUT]) {
QTP_UNROLL
    for (int o = 0; o < OUT; ++o) {
        int a = 0;
QTP_UNROLL
        for (int g = 0; g < IN / 4; ++g) a = QTP_DP4A(static_cast<int>(in[g]), w[o * (IN / 4) + g], a);
        acc[o] = a;
    }
}

// The output layer on a wide input: acc[o] = sum_i q[i] * w[o * stride + i] over the layer's
// int8 weight bytes (row o at byte o * stride), q of at most 12 bits; exact in int32.
template <int IN, int OUT>
QTP_DEV void layer_wide(const signed char* __restrict__ w, int stride, const int (&q)[IN], int (&acc)[OUT]) {
QTP_UNROLL
    for (int o = 0; o < OUT; ++o) {
        int a = 0;
QTP_UNROLL
        for (int i = 0; i < IN; ++i) a += q[i] * static_cast<int>(w[o * stride + i]);
        acc[o] = a;
    }
}

template <int OUT, bool HALF>
QTP_DEV void requantize_pack(const int (&acc)[OUT], const float* deq, float inv_s, uint32_t (&out)[OUT / 4]) {
QTP_UNROLL
    for (int o4 = 0; o4 < OUT / 4; ++o4)
        out[o4] = pack_int8x4(requantize<HALF>(acc[4 * o4], deq[4 * o4], inv_s),
                              requantize<HALF>(acc[4 * o4 + 1], deq[4 * o4 + 1], inv_s),
                              requantize<HALF>(acc[4 * o4 + 2], deq[4 * o4 + 2], inv_s),
                              requantize<HALF>(acc[4 * o4 + 3], deq[4 * o4 + 3], inv_s));
}

QTP_DEV float qtp_expm1(float y) {
    y = fminf(fmaxf(y, -87.0f), 88.0f);
    const float k = rintf(QTP_MUL(y, 1.44269504f));
    float r = QTP_SUB(y, QTP_MUL(k, 0.693359375f));
    r = QTP_SUB(r, QTP_MUL(k, -2.12194440e-4f));
    float p = 1.9875691500e-4f;
    p = QTP_ADD(QTP_MUL(p, r), 1.3981999507e-3f);
    p = QTP_ADD(QTP_MUL(p, r), 8.3334519073e-3f);
    p = QTP_ADD(QTP_MUL(p, r), 4.1665795894e-2f);
    p = QTP_ADD(QTP_MUL(p, r), 1.6666665459e-1f);
    p = QTP_ADD(QTP_MUL(p, r), 5.0000001201e-1f);
    const float e = QTP_ADD(QTP_ADD(QTP_MUL(p, QTP_MUL(r, r)), r), 1.0f);
    const float scale = qtp_uint_as_float(static_cast<uint32_t>(static_cast<int>(k) + 127) << 23);
    return QTP_SUB(QTP_MUL(e, scale), 1.0f);
}

// sin(pi x), x in [0, 1]: reference.qtp_sinpi's sequence.
QTP_DEV float qtp_sinpi(float x) {
    const float r = fminf(QTP_SUB(1.0f, x), x);
    const float s = QTP_MUL(r, r);
    float p = -7.37043097615242e-3f;
    p = QTP_ADD(QTP_MUL(p, s), 8.214588463306427e-2f);
    p = QTP_ADD(QTP_MUL(p, s), -0.5992645025253296f);
    p = QTP_ADD(QTP_MUL(p, s), 2.550163984298706f);
    p = QTP_ADD(QTP_MUL(p, s), -5.167712688446045f);
    p = QTP_ADD(QTP_MUL(p, s), 3.1415927410125732f);
    return QTP_MUL(p, r);
}


QTP_DEV float clampf(float x, float lo, float hi) { return fminf(fmaxf(x, lo), hi); }

// U's synthesized features at (u, v) (reference.synth_fetch); out as fetch_bilinear's.
QTP_DEV void synth_fetch(const Synth& sy, float u, float v, float4 out[2]) {
    const bool valid = is_finite(u) && is_finite(v);
    if (!valid) { u = 0.0f; v = 0.0f; }
    const float t0 = clampf(QTP_MUL(u, sy.tile_scale), -16777216.0f, 16777216.0f);
    const float t1 = clampf(QTP_MUL(v, sy.tile_scale), -16777216.0f, 16777216.0f);
    const float fu = QTP_SUB(u, floorf(u)), fv = QTP_SUB(v, floorf(v));
    float w[2];
    float4 g[2][2];
QTP_UNROLL
    for (int k = 0; k < 2; ++k) {
        const float a0 = k ? QTP_ADD(t0, 0.5f) : t0, a1 = k ? QTP_ADD(t1, 0.5f) : t1;
        const float c0 = floorf(a0), c1 = floorf(a1);
        w[k] = QTP_MUL(qtp_sinpi(QTP_SUB(a0, c0)), qtp_sinpi(QTP_SUB(a1, c1)));
        const uint32_t j = qtp_synth::hash(static_cast<int>(c0), static_cast<int>(c1), k) & sy.mask;
        const float2 o = QTP_LDG(sy.off + j);
        fetch_bilinear<true>(sy.g, QTP_ADD(fu, o.x), QTP_ADD(fv, o.y), g[k]);
    }
    const float n2 = QTP_ADD(QTP_ADD(QTP_MUL(w[0], w[0]), QTP_MUL(w[1], w[1])), 1e-4f);
    const float inv = QTP_DIV(1.0f, QTP_SQRT(n2));
    const int n = sy.lut_size;
    float f[8];
QTP_UNROLL
    for (int c = 0; c < 8; ++c) {
        const float ga = c < 4 ? (&g[0][0].x)[c] : (&g[0][1].x)[c - 4];
        const float gb = c < 4 ? (&g[1][0].x)[c] : (&g[1][1].x)[c - 4];
        float z = QTP_ADD(QTP_MUL(QTP_ADD(QTP_MUL(w[0], QTP_SUB(ga, 0.5f)), QTP_MUL(w[1], QTP_SUB(gb, 0.5f))),
                                      inv), 0.5f);
        z = clampf(z, 0.0f, 1.0f);
        const float x = clampf(QTP_SUB(QTP_MUL(z, static_cast<float>(n)), 0.5f), 0.0f, static_cast<float>(n - 1));
        const float xf = floorf(x);
        const float t = QTP_SUB(x, xf);
        const int i0 = static_cast<int>(xf), i1 = qtp_imin(i0 + 1, n - 1);
        const float* lut = sy.lut + c * n;
        const float val = QTP_ADD(QTP_MUL(QTP_LDG(lut + i0), QTP_SUB(1.0f, t)), QTP_MUL(QTP_LDG(lut + i1), t));
        f[c] = valid && is_finite(val) ? val : 0.0f;
    }
    out[0] = make_float4(f[0], f[1], f[2], f[3]);
    out[1] = make_float4(f[4], f[5], f[6], f[7]);
}

// Steps 1-2 of the contract: 6D input (u, v, h2x, h2y, d2x, d2y) -> layer 1's six input words
// [H(8), U(8), D(8)]; SYNTH: U synthesized.
template <bool SYNTH>
QTP_DEV void feature_words(const float in6[6], const Plane& pu, const Plane& ph, const Plane& pd,
                                              const Params& prm, const Synth& sy, uint32_t (&q0)[kIn / 4]) {
    float4 f[2];
    fetch_bilinear<false>(ph, in6[2], in6[3], f);
    q0[0] = quantize_pack(f[0], prm.inv_s_in[0]); q0[1] = quantize_pack(f[1], prm.inv_s_in[0]);
    if (SYNTH) synth_fetch(sy, in6[0], in6[1], f);
    else fetch_bilinear<true>(pu, in6[0], in6[1], f);
    q0[2] = quantize_pack(f[0], prm.inv_s_in[0]); q0[3] = quantize_pack(f[1], prm.inv_s_in[0]);
    fetch_bilinear<false>(pd, in6[4], in6[5], f);
    q0[4] = quantize_pack(f[0], prm.inv_s_in[0]); q0[5] = quantize_pack(f[1], prm.inv_s_in[0]);
}

// The output layer's dequantize and decode of one output's accumulator (step 5); deq: that
// output's factor (prm.deq[kLayers - 1][o]).
QTP_DEV float output_value(int acc, float deq, const Params& prm) {
    const float y = QTP_MUL(QTP_I2F_RN(qtp_imax(acc, 0)), deq);
    return prm.out_space == 1 ? qtp_expm1(y) : (prm.out_space == 2 ? QTP_MUL(y, y) : y);
}

// The whole per-sample contract: 6D input (u, v, h2x, h2y, d2x, d2y) -> rgb; SYNTH: U synthesized.
template <int HID, bool HALF, bool SYNTH>
QTP_DEV float3 infer_sample(const float in6[6], const Plane& pu, const Plane& ph, const Plane& pd,
                                               const int* __restrict__ w, const Params& prm, const Synth& sy) {
    using N = Net<HID>;
    uint32_t q0[kIn / 4];
    feature_words<SYNTH>(in6, pu, ph, pd, prm, sy, q0);

    int acc[HID];
    uint32_t q[HID / 4];
    layer_int8<kIn, HID>(w + N::kWordOffset0, q0, acc);
    requantize_pack<HID, HALF>(acc, prm.deq[0], prm.inv_s_in[1], q);
    layer_int8<HID, HID>(w + N::kWordOffset1, q, acc);
    requantize_pack<HID, HALF>(acc, prm.deq[1], prm.inv_s_in[2], q);
    layer_int8<HID, HID>(w + N::kWordOffset2, q, acc);
    int out[kOut];
    if (prm.out_qmax > 127) {   // a wide output-layer input (a uniform branch)
        int qw[HID];
QTP_UNROLL
        for (int o = 0; o < HID; ++o)
            qw[o] = requantize<HALF>(acc[o], prm.deq[2][o], prm.inv_s_in[3], static_cast<float>(prm.out_qmax));
        layer_wide<HID, kOut>(reinterpret_cast<const signed char*>(w + N::kWordOffset3), HID, qw, out);
    } else {
        requantize_pack<HID, HALF>(acc, prm.deq[2], prm.inv_s_in[3], q);
        layer_int8<HID, kOut>(w + N::kWordOffset3, q, out);
    }
    const float* d = prm.deq[kLayers - 1];
    return make_float3(output_value(out[0], d[0], prm), output_value(out[1], d[1], prm), output_value(out[2], d[2], prm));
}

}  // namespace qtp
