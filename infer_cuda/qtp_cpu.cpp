// Compiled CPU path of the integer emulator (docs/contract.md): the contract of qtp_device.cuh.
// Two paths with the same bytes: portable scalar code, one sample at a time, and the fused
// 256-bit path of qtp_simd.h (directions, plane fetches and the int8 MLP in one pass over blocks
// of 16 samples), compiled for AVX2, AVX-VNNI and AVX-512 VNNI and picked at run time. Batches
// are split into small chunks taken dynamically by a persistent thread pool. Built by
// `python -m infer_cuda.build cpu` with -ffp-contract=off; called through ctypes from
// infer_cuda/emulator.py (QtpModel mirrors it).
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <mutex>
#include <thread>
#include <vector>

#include <unistd.h>

#include "qtp_synth_scalar.h"

#if defined(__x86_64__) || defined(__i386__)
// GCC 12's _mm512_undefined_ps() is written `__m512 __Y = __Y;`, which its own -Wuninitialized
// flags once inlined; the value is never read (all lanes are written), so silence just that.
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#include <immintrin.h>
#define QTP_X86 1
#endif

namespace {

// The network 24 = 3 planes x 8 channels -> H -> H -> H -> 3, H in {16, 32, 64}: each block
// function is a template on H, instantiated for those widths and chosen at run time.
constexpr int kIn = 24, kOut = 3, kLayers = 4, kBlock = 16, kMaxHid = 64;
constexpr int kGroups0 = kIn / 4, kMaxGroupsH = kMaxHid / 4;  // int32 words of 4 int8 inputs

}  // namespace

extern "C" {

// Mirrors infer_cuda/emulator.py::_QtpModel.
struct QtpModel {
    const float* plane[3];  // u, h, d in file layout [2][rows][cols][4] (train/export_format.py)
    int32_t rows[3];
    int32_t cols[3];
    const int8_t* weights;  // 24H + 2H² + 3H bytes, w_l[o][i] at off_l + o*IN_l + i
    float inv_s_in[kLayers];
    float deq[kLayers][kMaxHid];  // deq[l][j]: output row j of layer l (format 4; one per layer before: every row's)
    int32_t out_space;      // 0 linear, 1 log1p (decode qtp_expm1), 2 sqrt (decode y*y)
    int32_t hidden;         // H: 16, 32 or 64
    // Synthesis of U (docs/synthesis.md); synth_g == NULL: U is tiled.
    const float* synth_g;   // Gaussianized U, U's rows and cols, file layout
    const float* synth_lut; // [8][synth_lut_size] inverse look-up tables
    const float* synth_off; // [synth_mask + 1][2] patch offsets
    int32_t synth_lut_size;
    int32_t synth_mask;     // offsets - 1 (a power of two minus one)
    float synth_tile_scale;
    // The SIMD path's copies: u, h, d and the Gaussianized U as [rows + 2][cols + 2][8] (a
    // texel's 8 channels in one 32-byte load), 32-byte aligned, with a border of one texel (U
    // and the Gaussianized U wrapped around, H and D their edges repeated; qtp_simd.h Plane8).
    // Each pointer is at texel (0, 0), inside the border.
    const float* plane8[3];
    const float* synth_g8;
    // Bit 0: every plane (and synthesis table) value is finite with |v| <= 2^100, so no
    // interpolated feature can be non-finite (qtp_simd.h skips that check). Bit 1: every
    // feature times inv_s_in[0] is below 2^30 in magnitude (the VNNI paths clamp it as an
    // integer, qtp_simd.h quant_row). The fast specialization needs both.
    int32_t flags;
    // The SIMD path's inverse look-up tables, each row padded with its last entry again
    // ([8][synth_lut_size + 1]), so that the two entries a lerp reads are adjacent.
    const float* synth_lut1;
    // The output layer input's clamp: 127 (int8), or 2^(b-1) - 1 for a b-bit input, b <= 12
    // (model.json in_bits); its values then travel as int16.
    int32_t out_qmax;
};

}  // extern "C"

namespace {

inline uint32_t f2u(float f) { uint32_t u; std::memcpy(&u, &f, 4); return u; }
inline float u2f(uint32_t u) { float f; std::memcpy(&f, &u, 4); return f; }
inline bool finite(float f) { return (f2u(f) & 0x7f800000u) != 0x7f800000u; }

// fp32 -> fp16 -> fp32 with round to nearest even, overflow to inf (bit exact with numpy's
// astype(float16) and __float2half_rn); used by the scalar path only.
inline float half_round(float f) {
    uint32_t x = f2u(f);
    const uint32_t sign = x & 0x80000000u;
    x ^= sign;
    uint32_t h;
    if (x >= 0x47800000u) {                       // >= 2^16 (or inf/nan)
        h = x > 0x7f800000u ? 0x7e00u : 0x7c00u;
    } else if (x < 0x38800000u) {                 // below 2^-14: half subnormal or zero
        const uint32_t magic = 126u << 23;        // 0.5: adding it rounds to a multiple of 2^-24
        h = f2u(u2f(x) + u2f(magic)) - magic;
    } else {                                      // normal: round the 13 dropped mantissa bits
        const uint32_t odd = (x >> 13) & 1u;
        x += 0xc8000fffu + odd;                   // rebias exponent (15-127)<<23 plus rounding
        h = x >> 13;
    }
    // half -> float (exact).
    const uint32_t e = (h >> 10) & 0x1f, m = h & 0x3ff;
    float r;
    if (e == 0) r = static_cast<float>(m) * u2f(0x33800000u);   // m * 2^-24
    else if (e == 31) r = u2f(0x7f800000u | (m << 13));
    else r = u2f(((e + 112u) << 23) | (m << 13));
    return u2f(f2u(r) | sign);
}

inline int32_t quantize(float y, float inv_s, float qmax = 127.0f) {
    float t = y * inv_s;
    t = t < -qmax ? -qmax : (t > qmax ? qmax : t);
    return static_cast<int32_t>(std::nearbyint(t));   // rounding mode is nearest-even
}

// Bilinear fetch of 8 channels, in exactly the order written in qtp_device.cuh.
inline void fetch8(const float* plane, int rows, int cols, float s0, float s1, bool wrap,
                   float out[8]) {
    const bool valid = finite(s0) && finite(s1);
    if (!valid) { s0 = 0.0f; s1 = 0.0f; }
    if (wrap) {
        s0 = s0 - std::floor(s0);
        s1 = s1 - std::floor(s1);
    } else {
        s0 = s0 < 0.0f ? 0.0f : (s0 > 1.0f ? 1.0f : s0);
        s1 = s1 < 0.0f ? 0.0f : (s1 > 1.0f ? 1.0f : s1);
    }
    const float x = s0 * static_cast<float>(cols) - 0.5f;
    const float y = s1 * static_cast<float>(rows) - 0.5f;
    const float xf = std::floor(x), yf = std::floor(y);
    const float tx = x - xf, ty = y - yf;
    const float ux = 1.0f - tx, uy = 1.0f - ty;
    const int ix = static_cast<int>(xf), iy = static_cast<int>(yf);
    int x0, x1, y0, y1;
    if (wrap) {
        x0 = ix < 0 ? cols - 1 : ix; x1 = ix + 1 >= cols ? 0 : ix + 1;
        y0 = iy < 0 ? rows - 1 : iy; y1 = iy + 1 >= rows ? 0 : iy + 1;
    } else {
        x0 = ix < 0 ? 0 : ix; x1 = ix + 1 > cols - 1 ? cols - 1 : ix + 1;
        y0 = iy < 0 ? 0 : iy; y1 = iy + 1 > rows - 1 ? rows - 1 : iy + 1;
    }
    const size_t layer = static_cast<size_t>(rows) * cols * 4;
    for (int L = 0; L < 2; ++L) {
        const float* p = plane + L * layer;
        const float* v00 = p + (static_cast<size_t>(y0) * cols + x0) * 4;
        const float* v01 = p + (static_cast<size_t>(y0) * cols + x1) * 4;
        const float* v10 = p + (static_cast<size_t>(y1) * cols + x0) * 4;
        const float* v11 = p + (static_cast<size_t>(y1) * cols + x1) * 4;
        for (int k = 0; k < 4; ++k) {
            const float top = v00[k] * ux + v01[k] * tx;
            const float bot = v10[k] * ux + v11[k] * tx;
            const float f = top * uy + bot * ty;
            out[L * 4 + k] = (valid && finite(f)) ? f : 0.0f;
        }
    }
}

// sin(pi x) and the tile hash are qtp_synth_scalar.h's, shared with the shell tracer.
// U's 8 synthesized features at (u, v): reference.synth_fetch, the same order of operations.
inline void synth_fetch8(const QtpModel& m, float u, float v, float out[8]) {
    const bool valid = finite(u) && finite(v);
    if (!valid) { u = 0.0f; v = 0.0f; }
    const float lim = 16777216.0f;
    float t0 = u * m.synth_tile_scale, t1 = v * m.synth_tile_scale;
    t0 = t0 < -lim ? -lim : (t0 > lim ? lim : t0);
    t1 = t1 < -lim ? -lim : (t1 > lim ? lim : t1);
    const float fu = u - std::floor(u), fv = v - std::floor(v);
    float w[2], g[2][8];
    for (int k = 0; k < 2; ++k) {
        const float a0 = k ? t0 + 0.5f : t0, a1 = k ? t1 + 0.5f : t1;
        const float c0 = std::floor(a0), c1 = std::floor(a1);
        w[k] = qtp_synth::sinpi(a0 - c0) * qtp_synth::sinpi(a1 - c1);
        const uint32_t j = qtp_synth::hash(static_cast<int32_t>(c0), static_cast<int32_t>(c1), k) &
                           static_cast<uint32_t>(m.synth_mask);
        fetch8(m.synth_g, m.rows[0], m.cols[0], fu + m.synth_off[2 * j], fv + m.synth_off[2 * j + 1], true,
               g[k]);
    }
    const float inv = 1.0f / std::sqrt((w[0] * w[0] + w[1] * w[1]) + 1e-4f);
    const int n = m.synth_lut_size;
    for (int c = 0; c < 8; ++c) {
        float z = (w[0] * (g[0][c] - 0.5f) + w[1] * (g[1][c] - 0.5f)) * inv + 0.5f;
        z = z < 0.0f ? 0.0f : (z > 1.0f ? 1.0f : z);
        float x = z * static_cast<float>(n) - 0.5f;
        x = x < 0.0f ? 0.0f : (x > static_cast<float>(n - 1) ? static_cast<float>(n - 1) : x);
        const float xf = std::floor(x);
        const float t = x - xf;
        const int i0 = static_cast<int>(xf), i1 = i0 + 1 > n - 1 ? n - 1 : i0 + 1;
        const float* lut = m.synth_lut + static_cast<size_t>(c) * n;
        const float f = lut[i0] * (1.0f - t) + lut[i1] * t;
        out[c] = (valid && finite(f)) ? f : 0.0f;
    }
}

inline void features24(const QtpModel& m, const float* uv, const float* h2, const float* d2,
                       float f[kIn]) {
    fetch8(m.plane[1], m.rows[1], m.cols[1], h2[0], h2[1], false, f);        // H(8)
    if (m.synth_g) synth_fetch8(m, uv[0], uv[1], f + 8);                     // U(8), synthesized
    else fetch8(m.plane[0], m.rows[0], m.cols[0], uv[0], uv[1], true, f + 8); // U(8), tiled
    fetch8(m.plane[2], m.rows[2], m.cols[2], d2[0], d2[1], false, f + 16);   // D(8)
}

// ---------------------------------------------------------------- directions -> (h2, d2)
// reference.network_inputs, the same fixed fp32 sequence (docs/contract.md, "Directions").
constexpr float kAtan4[8] = {-0.005061422009021044f, 0.027485523372888565f, -0.07070459425449371f,
                             0.12242978811264038f, -0.17696498334407806f, 0.2539440989494324f,
                             -0.4243670701980591f, 1.2732386589050293f};

// (4/pi) atan(q), q in [-1, 1]: reference.qtp_atan4.
inline float qtp_atan4(float q) {
    const float s = q * q;
    float p = kAtan4[0];
    for (int k = 1; k < 8; ++k) p = p * s + kAtan4[k];
    return p * q;
}

// reference.qtp_normalize: zero, overflowing or non-finite vectors become the pole.
inline void normalize3(float& x, float& y, float& z) {
    const float n2 = (x * x + y * y) + z * z;
    if (finite(n2) && n2 > 0.0f) {
        const float inv = 1.0f / std::sqrt(n2);
        x = x * inv; y = y * inv; z = z * inv;
    } else {
        x = 0.0f; y = 0.0f; z = 1.0f;
    }
}

inline float clamp01(float v) { return v < 0.0f ? 0.0f : (v > 1.0f ? 1.0f : v); }

// reference.qtp_to_square: the inverse concentric map, lift 0 orthographic, 1 equal-area.
inline void to_square(float x, float y, float z, int lift, float s[2]) {
    if (lift) {
        const float k = 1.0f / std::sqrt(1.0f + std::fabs(z));
        x = x * k; y = y * k;
    }
    float rho = std::sqrt(x * x + y * y);
    if (rho > 1.0f) { x = x / rho; y = y / rho; rho = 1.0f; }
    const bool xmaj = std::fabs(x) > std::fabs(y);
    const float major = xmaj ? x : y, minor = xmaj ? y : x;
    const float t = qtp_atan4(minor / (major == 0.0f ? 1.0f : major));
    const float r = major < 0.0f ? -rho : rho;
    const float rt = r * t;
    s[0] = clamp01(((xmaj ? r : rt) + 1.0f) * 0.5f);
    s[1] = clamp01(((xmaj ? rt : r) + 1.0f) * 0.5f);
}

// (wo, wi) -> h2, d2 of one sample: reference.network_inputs.
inline void dir_inputs(const float* wo, const float* wi, int lift, float h2[2], float d2[2]) {
    float ox = wo[0], oy = wo[1], oz = wo[2], ix = wi[0], iy = wi[1], iz = wi[2];
    normalize3(ox, oy, oz);
    normalize3(ix, iy, iz);
    float hx = ox + ix, hy = oy + iy, hz = oz + iz;
    normalize3(hx, hy, hz);
    const float rho = std::sqrt(hx * hx + hy * hy);
    const bool pole = !(rho > 0.0f);
    const float cp = pole ? 1.0f : hx / rho, sp = pole ? 0.0f : hy / rho;
    const float x = ix * cp + iy * sp;
    const float y = iy * cp - ix * sp;
    const float dx = x * hz - iz * rho;
    const float dz = x * rho + iz * hz;
    to_square(hx, hy, hz, lift, h2);
    to_square(dx, y, dz, lift, d2);
}

inline uint32_t pack_int8x4(int32_t a, int32_t b, int32_t c, int32_t d) {
    return (static_cast<uint32_t>(a) & 0xffu) | ((static_cast<uint32_t>(b) & 0xffu) << 8) |
           ((static_cast<uint32_t>(c) & 0xffu) << 16) | ((static_cast<uint32_t>(d) & 0xffu) << 24);
}

// Layer-1 input words of one block: q1 = clamp(rint(f * inv_s_in_0)); non-finite f -> 0.
inline void quantize_features(const float f[kIn], float inv_s, uint32_t words[kGroups0][kBlock], int s) {
    for (int g = 0; g < kGroups0; ++g) {
        int32_t q[4];
        for (int k = 0; k < 4; ++k) {
            const float v = f[4 * g + k];
            q[k] = quantize(finite(v) ? v : 0.0f, inv_s);
        }
        words[g][s] = pack_int8x4(q[0], q[1], q[2], q[3]);
    }
}

constexpr int kMaxWords = kMaxHid * kMaxGroupsH * 3 + kOut * kMaxGroupsH;
struct Prepared {
    const QtpModel* m;
    int32_t w32[kMaxWords];                   // weights as dp4a words
    const int32_t* wl[kLayers];               // per layer: word (o*IN/4 + g)
    int32_t w1[kMaxHid * kIn / 2];            // SIMD layer 1: int16 pairs (w[o][2k], w[o][2k+1])
    int32_t b1[kMaxHid];                      // VNNI layer 1: -128 * sum_k w[o][k] (see qtp_simd.h)
    int32_t w4p[kOut * kMaxHid / 2];          // SIMD output layer on a wide input: int16 pairs
    int half;
};

// exp(y) - 1 for log1p models, as the fixed fp32 sequence of qtp_device.cuh (qtp_expm1).
inline float qtp_expm1(float y) {
    y = y > 88.0f ? 88.0f : (y < -87.0f ? -87.0f : y);
    const float k = std::nearbyint(y * 1.44269504f);
    float r = y - k * 0.693359375f;
    r = r - k * -2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    const float e = p * (r * r) + r + 1.0f;
    const float scale = u2f(static_cast<uint32_t>(static_cast<int32_t>(k) + 127) << 23);
    return e * scale - 1.0f;
}

// The output space's decode (step 5): linear y, log1p qtp_expm1(y), sqrt y*y.
inline float decode(float y, int out_space) {
    return out_space == 1 ? qtp_expm1(y) : (out_space == 2 ? y * y : y);
}

// ---------------------------------------------------------------- portable scalar block
template <int H>
void mlp_block_scalar(const Prepared& P, const uint32_t in0[kGroups0][kBlock], int n, float* rgb) {
    const QtpModel& m = *P.m;
    for (int s = 0; s < n; ++s) {
        int32_t q[H > kIn ? H : kIn];
        for (int g = 0; g < kGroups0; ++g)
            for (int k = 0; k < 4; ++k) q[4 * g + k] = static_cast<int8_t>((in0[g][s] >> (8 * k)) & 0xffu);
        int n_in = kIn;
        const int8_t* w = m.weights;
        for (int l = 0; l < kLayers; ++l) {
            const int n_out = l == kLayers - 1 ? kOut : H;
            int32_t next[H];
            for (int o = 0; o < n_out; ++o) {
                int32_t acc = 0;
                for (int i = 0; i < n_in; ++i) acc += q[i] * static_cast<int32_t>(w[o * n_in + i]);
                const int32_t a = acc > 0 ? acc : 0;
                float y = static_cast<float>(a) * m.deq[l][o];
                if (l == kLayers - 1) {
                    rgb[s * 3 + o] = decode(y, m.out_space);
                } else {
                    if (P.half) y = half_round(y);
                    next[o] = quantize(y, m.inv_s_in[l + 1],
                                       l == kLayers - 2 ? static_cast<float>(m.out_qmax) : 127.0f);
                }
            }
            w += n_out * n_in;
            if (l < kLayers - 1) { std::memcpy(q, next, sizeof(next)); n_in = n_out; }
        }
    }
}


// ---------------------------------------------------------------- the fused SIMD paths
// What qtp_simd.h reads: the model, the lift of a direction batch and the weights as words.
struct FastModel {
    const QtpModel* m;
    int lift;
    const int32_t* w1;          // layer 1: [H][12] int16 pairs (AVX2)
    const int32_t* wl[kLayers]; // dp4a words per layer (wl[0]: layer 1's, for VNNI)
    const int32_t* b1;          // VNNI layer 1's accumulator start: -128 * sum of each row
    const int32_t* w4p;         // output layer: [3][H/2] int16 pairs (its wide input)
};
struct BatchIn {
    const float *uv, *h2, *d2, *wo, *wi, *features;
};
using RangeFn = void (*)(const FastModel&, const BatchIn&, int64_t, int64_t, float*);

#ifdef QTP_X86
// One copy of qtp_simd.h per instruction set, each compiled for its own target.
#pragma GCC push_options
#pragma GCC target("avx2,f16c")
namespace simd_avx2 {
#define QTP_DOT 0
#include "qtp_simd.h"
#undef QTP_DOT
}  // namespace simd_avx2
#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx2,f16c,avxvnni")
namespace simd_avxvnni {
#define QTP_DOT 1
#include "qtp_simd.h"
#undef QTP_DOT
}  // namespace simd_avxvnni
#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx2,f16c,avx512f,avx512bw,avx512vl,avx512vnni")
namespace simd_vnni {
#define QTP_DOT 2
#include "qtp_simd.h"
#undef QTP_DOT
}  // namespace simd_vnni
#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx2,f16c,avx512f,avx512bw,avx512vl,avx512vnni")
namespace simd_vnni512 {
#define QTP_DOT 3
#include "qtp_simd.h"
#undef QTP_DOT
}  // namespace simd_vnni512
#pragma GCC pop_options
#endif

// kVnni: AVX-512 VNNI (its 256-bit forms, EVEX); kAvxVnni: AVX-VNNI (VEX); kVnni512: AVX-512
// VNNI with the MLP on zmm registers.
enum Isa { kAuto = 0, kScalar = 1, kAvx2 = 2, kVnni = 3, kAvxVnni = 4, kVnni512 = 5 };

bool isa_ok(int isa) {
    if (isa == kScalar) return true;
#ifdef QTP_X86
    __builtin_cpu_init();
    const bool avx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("f16c");
    if (isa == kAvx2) return avx2;
    if (isa == kAvxVnni) return avx2 && __builtin_cpu_supports("avxvnni");
    if (isa == kVnni || isa == kVnni512)
        return avx2 && __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
               __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512vnni");
#endif
    return false;
}

int resolve_isa(int isa) {
    if (isa != kAuto) return isa_ok(isa) ? isa : -1;
    if (isa_ok(kVnni512)) return kVnni512;
    if (isa_ok(kAvxVnni)) return kAvxVnni;
    if (isa_ok(kAvx2)) return kAvx2;
    return kScalar;
}

void prepare(Prepared& P, const QtpModel* m, int half) {
    P.m = m;
    P.half = half;
    const int hid = m->hidden;
    const int ins[kLayers] = {kIn, hid, hid, hid}, outs[kLayers] = {hid, hid, hid, kOut};
    size_t off = 0, woff = 0;
    for (int l = 0; l < kLayers; ++l) {
        P.wl[l] = P.w32 + woff;
        for (int o = 0; o < outs[l]; ++o)
            for (int g = 0; g < ins[l] / 4; ++g) {
                const int8_t* b = m->weights + off + o * ins[l] + 4 * g;
                P.w32[woff + o * (ins[l] / 4) + g] = static_cast<int32_t>(pack_int8x4(b[0], b[1], b[2], b[3]));
            }
        off += static_cast<size_t>(outs[l]) * ins[l];
        woff += static_cast<size_t>(outs[l]) * (ins[l] / 4);
    }
    for (int o = 0; o < hid; ++o) {
        int32_t sum = 0;
        for (int k = 0; k < kIn; ++k) sum += m->weights[o * kIn + k];
        P.b1[o] = -128 * sum;
    }
    auto pair = [](const int8_t* b) {
        return static_cast<int32_t>(static_cast<uint32_t>(static_cast<uint16_t>(b[0])) |
                                    (static_cast<uint32_t>(static_cast<uint16_t>(b[1])) << 16));
    };
    for (int o = 0; o < hid; ++o)
        for (int k = 0; k < kIn / 2; ++k) P.w1[o * (kIn / 2) + k] = pair(m->weights + o * kIn + 2 * k);
    const int8_t* w4 = m->weights + off - static_cast<size_t>(kOut) * hid;   // the output layer
    for (int o = 0; o < kOut; ++o)
        for (int k = 0; k < hid / 2; ++k) P.w4p[o * (hid / 2) + k] = pair(w4 + o * hid + 2 * k);
}

using BlockFn = void (*)(const Prepared&, const uint32_t[kGroups0][kBlock], int, float*);

BlockFn scalar_block_fn(int hid) {
    switch (hid) {
        case 16: return mlp_block_scalar<16>;
        case 32: return mlp_block_scalar<32>;
        case 64: return mlp_block_scalar<64>;
        default: return nullptr;
    }
}

RangeFn simd_range_fn(int isa, int hid, int half, int out_space, bool finite) {
#ifdef QTP_X86
    if (isa == kAvx2) return simd_avx2::range_fn(hid, half, out_space, finite);
    if (isa == kAvxVnni) return simd_avxvnni::range_fn(hid, half, out_space, finite);
    if (isa == kVnni) return simd_vnni::range_fn(hid, half, out_space, finite);
    if (isa == kVnni512) return simd_vnni512::range_fn(hid, half, out_space, finite);
#endif
    (void)isa; (void)hid; (void)half; (void)out_space; (void)finite;
    return nullptr;
}

// A batch's inputs: features [n][24], or uv [n][2] with either (h2, d2) [n][2] or directions
// (wo, wi) [n][3], mapped per block by dir_inputs (lift 0 orthographic, 1 equal-area).
struct Inputs {
    const float *uv, *h2, *d2, *wo, *wi, *features;
    int lift;
};

// Scalar path: samples [begin, end), 16 a block.
void run_range_scalar(const Prepared& P, BlockFn fn, const Inputs& in, int64_t begin, int64_t end, float* rgb) {
    alignas(64) uint32_t words[kGroups0][kBlock];
    for (int64_t b = begin; b < end; b += kBlock) {
        const int n = static_cast<int>(end - b < kBlock ? end - b : kBlock);
        for (int s = 0; s < kBlock; ++s) {
            float f[kIn];
            if (s < n) {
                const int64_t i = b + s;
                if (in.features) {
                    std::memcpy(f, in.features + i * kIn, sizeof(f));
                } else if (in.wo) {
                    float h2[2], d2[2];
                    dir_inputs(in.wo + 3 * i, in.wi + 3 * i, in.lift, h2, d2);
                    features24(*P.m, in.uv + 2 * i, h2, d2, f);
                } else {
                    features24(*P.m, in.uv + 2 * i, in.h2 + 2 * i, in.d2 + 2 * i, f);
                }
            } else {
                std::memset(f, 0, sizeof(f));   // padding lanes, never written out
            }
            quantize_features(f, P.m->inv_s_in[0], words, s);
        }
        fn(P, words, n, rgb + 3 * b);
    }
}

// ---------------------------------------------------------------- thread pool
// Persistent workers; a batch is cut into chunks of whole blocks taken from an atomic counter,
// so a core that is busy elsewhere takes fewer chunks instead of holding the batch. One batch at
// a time: a second caller (another Python thread) runs its batch alone on its own thread. A
// forked child (its workers are not copied) starts a fresh pool.
class Pool {
public:
    using Body = void (*)(void*, int64_t, int64_t);

    void parallel(int64_t n, int nthreads, Body body, void* ctx) {
        const int64_t min_chunk = 1024;
        if (nthreads > 64) nthreads = 64;
        if (nthreads <= 1 || n < 4 * min_chunk) { body(ctx, 0, n); return; }
        std::unique_lock<std::mutex> call(call_, std::try_to_lock);
        if (!call.owns_lock()) { body(ctx, 0, n); return; }
        while (static_cast<int>(spawned_) < nthreads - 1) {
            const int idx = spawned_++;
            std::thread([this, idx] { worker(idx); }).detach();
        }
        int64_t chunk = n / (static_cast<int64_t>(nthreads) * 16);
        chunk = chunk < min_chunk ? min_chunk : (chunk > 16384 ? 16384 : chunk);
        chunk = (chunk + kBlock - 1) / kBlock * kBlock;
        Job job{body, ctx, n, chunk, {0}};
        {
            std::lock_guard<std::mutex> lk(mu_);
            job_ = &job;
            want_ = nthreads - 1;
            busy_ = want_;
            ++gen_;
        }
        wake_.notify_all();
        drain(job);
        std::unique_lock<std::mutex> lk(mu_);
        done_.wait(lk, [this] { return busy_ == 0; });
        job_ = nullptr;
    }

private:
    struct Job {
        Body body;
        void* ctx;
        int64_t n, chunk;
        std::atomic<int64_t> next;
    };

    static void drain(Job& j) {
        for (;;) {
            const int64_t b = j.next.fetch_add(j.chunk, std::memory_order_relaxed);
            if (b >= j.n) return;
            j.body(j.ctx, b, b + j.chunk < j.n ? b + j.chunk : j.n);
        }
    }

    void worker(int idx) {
        uint64_t seen = 0;
        std::unique_lock<std::mutex> lk(mu_);
        for (;;) {
            wake_.wait(lk, [&] { return gen_ != seen; });
            seen = gen_;
            if (idx >= want_) continue;
            Job* j = job_;
            lk.unlock();
            drain(*j);
            lk.lock();
            if (--busy_ == 0) done_.notify_all();
        }
    }

    std::mutex call_, mu_;
    std::condition_variable wake_, done_;
    Job* job_ = nullptr;
    uint64_t gen_ = 0;
    int want_ = 0, busy_ = 0, spawned_ = 0;
};

Pool& pool() {
    static std::mutex guard;
    static Pool* p = nullptr;
    static pid_t owner = 0;
    std::lock_guard<std::mutex> lk(guard);
    if (p == nullptr || owner != getpid()) {   // never freed: detached workers wait on it
        p = new Pool();
        owner = getpid();
    }
    return *p;
}

// The contract's arithmetic needs round-to-nearest-even without flush-to-zero: every chunk runs
// under the default MXCSR, whatever the caller's (a library may have set FTZ/DAZ).
struct FpEnv {
#ifdef QTP_X86
    unsigned saved;
    FpEnv() : saved(_mm_getcsr()) { _mm_setcsr(0x1F80u); }
    ~FpEnv() { _mm_setcsr(saved); }
#endif
};

template <class F>
void parallel(int64_t n, int nthreads, F&& body) {
    auto call = [](void* ctx, int64_t b, int64_t e) {
        FpEnv env;
        (*static_cast<F*>(ctx))(b, e);
    };
    pool().parallel(n, nthreads, call, &body);
}
// The SIMD path's fast requantization (qtp_simd.h requant4<HALF, true>) rounds before it
// clamps to 127, which equals clamping first whenever rint(t) fits an int32. That holds when
// every hidden layer's largest t = (|acc| bound * deq[o], half-rounded in the half variant) * inv
// is finite and below 2^30 (t is monotone in acc); a model whose scales break it takes the
// checked path (FINITE false), whose requantization clamps first.
bool requant_bounded(const QtpModel& m, int half) {
    int64_t in = kIn;
    for (int l = 0; l < 3; ++l) {
        for (int o = 0; o < m.hidden; ++o) {
            float y = static_cast<float>(in * 127 * 127) * m.deq[l][o];
            if (half) y = half_round(y);
            const float t = y * m.inv_s_in[l + 1];
            if (!(std::fabs(t) < 1073741824.0f)) return false;
        }
        in = m.hidden;
    }
    return true;
}


// RGB [n][3] of a batch. Returns the ISA used,
// -1 where the requested ISA is not supported by this CPU, -2 for a hidden width not compiled,
// -3 for an output-layer input clamp outside [127, 2047].
int run(const QtpModel* m, const Inputs& in, int64_t n, int half, float* rgb, int nthreads, int isa) {
    int used = resolve_isa(isa);
    if (used < 0) return -1;
    // The SIMD path addresses a plane's texels by int32 byte offsets (qtp_simd.h Taps): a
    // plane of more than 2^31 bytes in its padded layout (about 8190 x 8190) runs scalar.
    for (int k = 0; k < 3; ++k)
        if ((static_cast<int64_t>(m->rows[k]) + 2) * (m->cols[k] + 2) * 32 > INT32_MAX) used = kScalar;
    if (scalar_block_fn(m->hidden) == nullptr) return -2;
    if (m->out_qmax < 127 || m->out_qmax > 2047) return -3;
    Prepared P;
    prepare(P, m, half);
    if (used == kScalar) {
        const BlockFn fn = scalar_block_fn(m->hidden);
        parallel(n, nthreads, [&](int64_t b, int64_t e) { run_range_scalar(P, fn, in, b, e, rgb); });
        return used;
    }
    const RangeFn fn = simd_range_fn(used, m->hidden, half, m->out_space,
                                     (m->flags & 3) == 3 && requant_bounded(*m, half));
    if (fn == nullptr) return -2;
    const FastModel F{m, in.lift, P.w1, {P.wl[0], P.wl[1], P.wl[2], P.wl[3]}, P.b1, P.w4p};
    const BatchIn bin{in.uv, in.h2, in.d2, in.wo, in.wi, in.features};
    parallel(n, nthreads, [&](int64_t b, int64_t e) { fn(F, bin, b, e, rgb); });
    return used;
}

}  // namespace

extern "C" {

int qtp_isa_supported(int isa) { return isa_ok(isa) ? 1 : 0; }

int qtp_isa_resolve(int isa) { return resolve_isa(isa); }

// The independent chains of qtp_dot_bench's throughput loop for an ISA (0 if it has none).
int qtp_dot_chains(int isa) {
    const int used = resolve_isa(isa);
#ifdef QTP_X86
    if (used == kAvx2) return simd_avx2::kDotChains;
    if (used == kAvxVnni) return simd_avxvnni::kDotChains;
    if (used == kVnni) return simd_vnni::kDotChains;
    if (used == kVnni512) return simd_vnni512::kDotChains;
#endif
    (void)used;
    return 0;
}

// 24 features per sample [H(8), U(8), D(8)] into out[n][24].
int qtp_features(const QtpModel* m, const float* uv, const float* h2, const float* d2, int64_t n,
                 float* out, int nthreads) {
    parallel(n, nthreads, [&](int64_t b, int64_t e) {
        for (int64_t i = b; i < e; ++i) features24(*m, uv + 2 * i, h2 + 2 * i, d2 + 2 * i, out + kIn * i);
    });
    return 0;
}

// RGB [n][3] from 6D inputs (features == NULL) or from features [n][24] (see run).
int qtp_run(const QtpModel* m, const float* uv, const float* h2, const float* d2, const float* features,
            int64_t n, int half, float* rgb, int nthreads, int isa) {
    const Inputs in{uv, h2, d2, nullptr, nullptr, features, 0};
    return run(m, in, n, half, rgb, nthreads, isa);
}

// RGB [n][3] from texel coordinates uv [n][2] and directions wo, wi [n][3] (Emulator.evaluate):
// the directions are mapped per block of 16 samples, never stored.
int qtp_run_dirs(const QtpModel* m, const float* uv, const float* wo, const float* wi, int64_t n, int lift,
                 int half, float* rgb, int nthreads, int isa) {
    const Inputs in{uv, nullptr, nullptr, wo, wi, nullptr, lift};
    return run(m, in, n, half, rgb, nthreads, isa);
}

// The network inputs alone: h2, d2 [n][2] of directions wo, wi [n][3], by the scalar (isa 1) or
// a SIMD sequence (the others). Returns the ISA used or -1.
int qtp_dir_inputs(const float* wo, const float* wi, int64_t n, int lift, float* h2, float* d2, int nthreads,
                   int isa) {
    const int used = resolve_isa(isa);
    if (used < 0) return -1;
    parallel(n, nthreads, [&](int64_t b, int64_t e) {
        int64_t i = b;
#ifdef QTP_X86
        // Each ISA's copy computes the same lanes; AVX2's serves all three. 32 directions at a
        // time straight into h2, d2; a short tail through dir_block_n's padded copy.
        if (used != kScalar)
            for (; i + 32 <= e; i += 32) simd_avx2::dirs_n<4>(wo + 3 * i, wi + 3 * i, lift, h2 + 2 * i, d2 + 2 * i);
#endif
        for (; i < e; i += kBlock) {
            const int k = static_cast<int>(e - i < kBlock ? e - i : kBlock);
#ifdef QTP_X86
            if (used != kScalar) {
                alignas(32) float bh[2 * kBlock], bd[2 * kBlock];
                simd_avx2::dir_block_n(wo + 3 * i, wi + 3 * i, k, lift, bh, bd);
                std::memcpy(h2 + 2 * i, bh, sizeof(float) * 2 * k);
                std::memcpy(d2 + 2 * i, bd, sizeof(float) * 2 * k);
                continue;
            }
#endif
            for (int s = 0; s < k; ++s) dir_inputs(wo + 3 * (i + s), wi + 3 * (i + s), lift, h2 + 2 * (i + s),
                                                   d2 + 2 * (i + s));
        }
    });
    return used;
}

// The roofline's micro-benchmark (qtp_simd.h dot_bench) on `nthreads` threads at once, each
// running `iters` rounds of dot step `kind` (0: the hidden layers' int8 step, 1: layer 1's
// int16 step, 2: a dependent chain of scalar adds, 4 * iters additions, that measures the clock;
// 3, AVX-512 paths only: kind 0's independent chains with 8 independent fp32 multiplies beside
// each 12 steps, 23 live vectors, which 16 registers would spill) with the ISA's instructions,
// as one dependent chain (dependent = 1: iters steps) or qtp_dot_chains(isa) independent ones
// (that many times iters steps). Writes the wall seconds of the slowest thread; returns the ISA
// used, -1 if unsupported or scalar, -2 for kind 3 on a path with 16 vector registers.
int qtp_dot_bench(int isa, int kind, int dependent, int64_t iters, int nthreads, double* seconds) {
    const int used = resolve_isa(isa);
    if (used < 0 || used == kScalar) return -1;
    if (kind == 3 && used != kVnni && used != kVnni512) return -2;
#ifdef QTP_X86
    if (nthreads < 1) nthreads = 1;
    std::vector<double> secs(static_cast<size_t>(nthreads), 0.0);
    std::vector<int64_t> sink(static_cast<size_t>(nthreads), 0);
    std::atomic<int> ready{0};
    auto body = [&](int t) {
        ready.fetch_add(1);
        while (ready.load() < nthreads) {}
        const auto t0 = std::chrono::steady_clock::now();
        int64_t r = 0;
        if (used == kAvx2) r = simd_avx2::dot_bench(kind, dependent != 0, iters);
        else if (used == kAvxVnni) r = simd_avxvnni::dot_bench(kind, dependent != 0, iters);
        else if (used == kVnni) r = simd_vnni::dot_bench(kind, dependent != 0, iters);
        else r = simd_vnni512::dot_bench(kind, dependent != 0, iters);
        secs[t] = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
        sink[t] = r;
    };
    std::vector<std::thread> threads;
    for (int t = 1; t < nthreads; ++t) threads.emplace_back(body, t);
    body(0);
    for (auto& th : threads) th.join();
    double worst = 0.0;
    for (double v : secs) worst = v > worst ? v : worst;
    *seconds = worst;
    volatile int64_t keep = 0;
    for (int64_t v : sink) keep = keep + v;
    (void)keep;
    return used;
#else
    (void)kind; (void)dependent; (void)iters; (void)nthreads; (void)seconds;
    return -1;
#endif
}

}  // extern "C"
