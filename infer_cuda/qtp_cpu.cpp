// Compiled CPU path of the integer emulator (docs/contract.md): the contract of qtp_device.cuh, one
// sample at a time for the features and 16 samples per block for the int8 MLP, with AVX-512 VNNI,
// AVX2 or portable scalar code picked at run time. Built by `python -m infer_cuda.build cpu` with
// -ffp-contract=off; called through ctypes from infer_cuda/emulator.py (QtpModel mirrors it).
#include <cmath>
#include <cstdint>
#include <cstring>
#include <thread>
#include <vector>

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
    float deq[kLayers];
    int32_t out_space;      // 0 linear, 1 log1p (decode qtp_expm1), 2 sqrt (decode y*y)
    int32_t hidden;         // H: 16, 32 or 64
    // Synthesis of U (docs/synthesis.md); synth_g == NULL: U is tiled.
    const float* synth_g;   // Gaussianized U, U's rows and cols, file layout
    const float* synth_lut; // [8][synth_lut_size] inverse look-up tables
    const float* synth_off; // [synth_mask + 1][2] patch offsets
    int32_t synth_lut_size;
    int32_t synth_mask;     // offsets - 1 (a power of two minus one)
    float synth_tile_scale;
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

inline int32_t quantize(float y, float inv_s) {
    float t = y * inv_s;
    t = t < -127.0f ? -127.0f : (t > 127.0f ? 127.0f : t);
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

// sin(pi x) for x in [0, 1], the fixed sequence of reference.qtp_sinpi.
inline float qtp_sinpi(float x) {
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

inline uint32_t synth_hash(int32_t ix, int32_t iy, uint32_t lattice) {
    uint32_t h = static_cast<uint32_t>(ix) * 0x9E3779B1u + static_cast<uint32_t>(iy) * 0x85EBCA77u +
                 lattice * 0xC2B2AE3Du;
    h ^= h >> 16;
    h *= 0x7FEB352Du;
    h ^= h >> 15;
    h *= 0x846CA68Bu;
    h ^= h >> 16;
    return h;
}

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
        w[k] = qtp_sinpi(a0 - c0) * qtp_sinpi(a1 - c1);
        const uint32_t j = synth_hash(static_cast<int32_t>(c0), static_cast<int32_t>(c1), k) &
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
    int32_t rowsum0[kMaxHid];                 // sum_i w_0[o][i] (VNNI offset trick)
    int16_t w16e[2 * kMaxWords];              // AVX2: even/odd byte pairs
    int16_t w16o[2 * kMaxWords];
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
                float y = static_cast<float>(a) * m.deq[l];
                if (l == kLayers - 1) {
                    rgb[s * 3 + o] = decode(y, m.out_space);
                } else {
                    if (P.half) y = half_round(y);
                    next[o] = quantize(y, m.inv_s_in[l + 1]);
                }
            }
            w += n_out * n_in;
            if (l < kLayers - 1) { std::memcpy(q, next, sizeof(next)); n_in = n_out; }
        }
    }
}

#ifdef QTP_X86
// ---------------------------------------------------------------- AVX-512 VNNI block
#define QTP_TARGET_VNNI __attribute__((target("avx512f,avx512bw,avx512vl,avx512vnni,f16c")))
#define QTP_TARGET_AVX2 __attribute__((target("avx2,f16c")))

// relu, dequantize (fp32, or rounded to half), requantize to [0, 127] (t >= 0 after relu).
QTP_TARGET_VNNI inline __m512i requant_vnni(__m512i acc, __m512 deq, __m512 inv, int half) {
    const __m512i a = _mm512_max_epi32(acc, _mm512_setzero_si512());
    __m512 y = _mm512_mul_ps(_mm512_cvtepi32_ps(a), deq);
    if (half) y = _mm512_cvtph_ps(_mm512_cvtps_ph(y, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
    const __m512 t = _mm512_min_ps(_mm512_mul_ps(y, inv), _mm512_set1_ps(127.0f));
    return _mm512_cvt_roundps_epi32(t, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
}

// qtp_expm1, 16 lanes, same operations in the same order.
QTP_TARGET_VNNI inline __m512 expm1_vnni(__m512 y) {
    y = _mm512_min_ps(_mm512_max_ps(y, _mm512_set1_ps(-87.0f)), _mm512_set1_ps(88.0f));
    const __m512 k = _mm512_roundscale_ps(_mm512_mul_ps(y, _mm512_set1_ps(1.44269504f)),
                                          _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    __m512 r = _mm512_sub_ps(y, _mm512_mul_ps(k, _mm512_set1_ps(0.693359375f)));
    r = _mm512_sub_ps(r, _mm512_mul_ps(k, _mm512_set1_ps(-2.12194440e-4f)));
    __m512 p = _mm512_set1_ps(1.9875691500e-4f);
    p = _mm512_add_ps(_mm512_mul_ps(p, r), _mm512_set1_ps(1.3981999507e-3f));
    p = _mm512_add_ps(_mm512_mul_ps(p, r), _mm512_set1_ps(8.3334519073e-3f));
    p = _mm512_add_ps(_mm512_mul_ps(p, r), _mm512_set1_ps(4.1665795894e-2f));
    p = _mm512_add_ps(_mm512_mul_ps(p, r), _mm512_set1_ps(1.6666665459e-1f));
    p = _mm512_add_ps(_mm512_mul_ps(p, r), _mm512_set1_ps(5.0000001201e-1f));
    const __m512 e = _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(p, _mm512_mul_ps(r, r)), r), _mm512_set1_ps(1.0f));
    const __m512i ki = _mm512_cvt_roundps_epi32(k, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    const __m512 scale = _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_add_epi32(ki, _mm512_set1_epi32(127)), 23));
    return _mm512_sub_ps(_mm512_mul_ps(e, scale), _mm512_set1_ps(1.0f));
}

template <int H>
QTP_TARGET_VNNI void mlp_block_vnni(const Prepared& P, const uint32_t in0[kGroups0][kBlock], int n, float* rgb) {
    constexpr int kGroupsH = H / 4;
    const QtpModel& m = *P.m;
    alignas(64) uint32_t buf_a[kGroupsH][kBlock], buf_b[kGroupsH][kBlock];
    const __m512i zero = _mm512_setzero_si512();
    // Layer 1: vpdpbusd multiplies unsigned by signed bytes, so the signed q1 is offset by 128
    // (q ^ 0x80) and 128 * rowsum is subtracted: exact in int32.
    __m512i x[kGroups0];
    for (int g = 0; g < kGroups0; ++g)
        x[g] = _mm512_xor_si512(_mm512_load_si512(in0[g]), _mm512_set1_epi32(static_cast<int>(0x80808080u)));
    const __m512 deq0 = _mm512_set1_ps(m.deq[0]), inv1 = _mm512_set1_ps(m.inv_s_in[1]);
    for (int o4 = 0; o4 < kGroupsH; ++o4) {
        __m512i word = zero, acc[4];
        for (int k = 0; k < 4; ++k) {
            const int o = 4 * o4 + k;
            acc[k] = _mm512_set1_epi32(-128 * P.rowsum0[o]);
        }
        // Four independent accumulator chains hide the dpbusd latency.
        for (int g = 0; g < kGroups0; ++g)
            for (int k = 0; k < 4; ++k)
                acc[k] = _mm512_dpbusd_epi32(acc[k], x[g], _mm512_set1_epi32(P.wl[0][(4 * o4 + k) * kGroups0 + g]));
        for (int k = 0; k < 4; ++k)
            word = _mm512_or_si512(word, _mm512_slli_epi32(requant_vnni(acc[k], deq0, inv1, P.half), 8 * k));
        _mm512_store_si512(buf_a[o4], word);
    }
    // Hidden layers 2 and 3: inputs are in [0, 127], valid unsigned bytes as they are.
    uint32_t (*src)[kBlock] = buf_a;
    uint32_t (*dst)[kBlock] = buf_b;
    for (int l = 1; l < kLayers - 1; ++l) {
        __m512i xin[kGroupsH];
        for (int g = 0; g < kGroupsH; ++g) xin[g] = _mm512_load_si512(src[g]);
        const __m512 deq = _mm512_set1_ps(m.deq[l]), inv = _mm512_set1_ps(m.inv_s_in[l + 1]);
        for (int o4 = 0; o4 < kGroupsH; ++o4) {
            __m512i word = zero, acc[4] = {zero, zero, zero, zero};
            for (int g = 0; g < kGroupsH; ++g)
                for (int k = 0; k < 4; ++k)
                    acc[k] = _mm512_dpbusd_epi32(acc[k], xin[g], _mm512_set1_epi32(P.wl[l][(4 * o4 + k) * kGroupsH + g]));
            for (int k = 0; k < 4; ++k)
                word = _mm512_or_si512(word, _mm512_slli_epi32(requant_vnni(acc[k], deq, inv, P.half), 8 * k));
            _mm512_store_si512(dst[o4], word);
        }
        std::swap(src, dst);
    }
    __m512i xin[kGroupsH];
    for (int g = 0; g < kGroupsH; ++g) xin[g] = _mm512_load_si512(src[g]);
    alignas(64) float out[kOut][kBlock];
    const __m512 deq3 = _mm512_set1_ps(m.deq[kLayers - 1]);
    for (int o = 0; o < kOut; ++o) {
        const int32_t* w = P.wl[kLayers - 1] + o * kGroupsH;
        __m512i acc = zero;
        for (int g = 0; g < kGroupsH; ++g) acc = _mm512_dpbusd_epi32(acc, xin[g], _mm512_set1_epi32(w[g]));
        __m512 y = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_max_epi32(acc, zero)), deq3);
        if (m.out_space == 1) y = expm1_vnni(y);
        else if (m.out_space == 2) y = _mm512_mul_ps(y, y);
        _mm512_store_ps(out[o], y);
    }
    for (int s = 0; s < n; ++s)
        for (int o = 0; o < kOut; ++o) rgb[s * 3 + o] = out[o][s];
}

// ---------------------------------------------------------------- AVX2 block
// Without VNNI, a dp4a is two vpmaddwd on sign-extended byte pairs: even bytes (0, 2) and odd
// bytes (1, 3) of each word, against the weights split the same way; exact in int32.
QTP_TARGET_AVX2 inline __m256i requant_avx2(__m256i acc, __m256 deq, __m256 inv, int half) {
    const __m256i a = _mm256_max_epi32(acc, _mm256_setzero_si256());
    __m256 y = _mm256_mul_ps(_mm256_cvtepi32_ps(a), deq);
    if (half) y = _mm256_cvtph_ps(_mm256_cvtps_ph(y, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
    const __m256 t = _mm256_round_ps(_mm256_min_ps(_mm256_mul_ps(y, inv), _mm256_set1_ps(127.0f)),
                                     _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    return _mm256_cvtps_epi32(t);
}

// Sign-extended even bytes (0, 2) and odd bytes (1, 3) of each word as int16 pairs.
QTP_TARGET_AVX2 inline void split_avx2(__m256i w, __m256i& e, __m256i& o) {
    e = _mm256_srai_epi16(_mm256_slli_epi16(w, 8), 8);
    o = _mm256_srai_epi16(w, 8);
}

template <int H>
QTP_TARGET_AVX2 void mlp_block_avx2(const Prepared& P, const uint32_t in0[kGroups0][kBlock], int n, float* rgb) {
    constexpr int kGroupsH = H / 4;
    const QtpModel& m = *P.m;
    alignas(32) uint32_t buf_a[kGroupsH][kBlock], buf_b[kGroupsH][kBlock];
    const __m256i zero = _mm256_setzero_si256();
    size_t woff = 0;
    const uint32_t (*src)[kBlock] = in0;
    uint32_t (*bufs[2])[kBlock] = {buf_a, buf_b};
    for (int l = 0; l < kLayers; ++l) {
        const int groups = l == 0 ? kGroups0 : kGroupsH;
        const int n_out = l == kLayers - 1 ? kOut : H;
        uint32_t (*dst)[kBlock] = bufs[l & 1];
        for (int half8 = 0; half8 < 2; ++half8) {
            constexpr int kG = kGroupsH > kGroups0 ? kGroupsH : kGroups0;
            __m256i xe[kG], xo[kG], xw[kG];
            // Layer 1's inputs are signed: sign-extended byte pairs through vpmaddwd. The hidden
            // layers' inputs are requantized ReLU outputs in [0, 127], so vpmaddubsw (unsigned
            // times signed bytes, adjacent pairs summed to int16: at most 2·127·127 = 32258, never
            // saturating) and vpmaddwd by ones give the dp4a word in two steps.
            for (int g = 0; g < groups; ++g) {
                xw[g] = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(src[g] + 8 * half8));
                if (l == 0) split_avx2(xw[g], xe[g], xo[g]);
            }
            const __m256i ones16 = _mm256_set1_epi16(1);
            const __m256 deq = _mm256_set1_ps(m.deq[l]);
            const __m256 inv = _mm256_set1_ps(l < kLayers - 1 ? m.inv_s_in[l + 1] : 0.0f);
            __m256i word = zero;
            for (int o = 0; o < n_out; ++o) {
                __m256i acc = zero;
                const size_t base = woff + static_cast<size_t>(o) * groups;
                if (l == 0) {
                    for (int g = 0; g < groups; ++g) {
                        int32_t we, wo;
                        std::memcpy(&we, &P.w16e[2 * (base + g)], 4);
                        std::memcpy(&wo, &P.w16o[2 * (base + g)], 4);
                        acc = _mm256_add_epi32(acc, _mm256_madd_epi16(xe[g], _mm256_set1_epi32(we)));
                        acc = _mm256_add_epi32(acc, _mm256_madd_epi16(xo[g], _mm256_set1_epi32(wo)));
                    }
                } else {
                    for (int g = 0; g < groups; ++g) {
                        const __m256i pairs = _mm256_maddubs_epi16(xw[g], _mm256_set1_epi32(P.w32[base + g]));
                        acc = _mm256_add_epi32(acc, _mm256_madd_epi16(pairs, ones16));
                    }
                }
                if (l == kLayers - 1) {
                    alignas(32) float y[8];
                    _mm256_store_ps(y, _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_max_epi32(acc, zero)), deq));
                    for (int s = 0; s < 8 && 8 * half8 + s < n; ++s)
                        rgb[(8 * half8 + s) * 3 + o] = decode(y[s], m.out_space);
                } else {
                    word = _mm256_or_si256(word, _mm256_slli_epi32(requant_avx2(acc, deq, inv, P.half), 8 * (o & 3)));
                    if ((o & 3) == 3) {
                        _mm256_storeu_si256(reinterpret_cast<__m256i*>(dst[o >> 2] + 8 * half8), word);
                        word = zero;
                    }
                }
            }
        }
        woff += static_cast<size_t>(n_out) * groups;
        src = dst;
    }
}
// ---------------------------------------------------------------- AVX2 feature words
// Coordinates of 8 samples at a time (fetch8's steps, 8 lanes), then per sample the 8 channels of
// a plane as one ymm (float4 layer 0 | float4 layer 1): the lerps, the finite check, quantize and
// pack give words 2p and 2p+1 (channels 0-3 and 4-7 of plane p in the order H, U, D).
struct Coords8 {
    alignas(32) int32_t off[4][8];   // float offsets of taps (y0,x0) (y0,x1) (y1,x0) (y1,x1)
    alignas(32) float w[4][8];       // ux, tx, uy, ty
    alignas(32) int32_t valid[8];    // all ones where both coordinates were finite
};

// 8 interleaved (s0, s1) pairs -> s0 of the 8 samples, s1 of the 8 samples.
QTP_TARGET_AVX2 inline void deinterleave8(const float* s, __m256& s0, __m256& s1) {
    const __m256 a = _mm256_loadu_ps(s), b = _mm256_loadu_ps(s + 8);
    const __m256i order = _mm256_setr_epi32(0, 1, 4, 5, 2, 3, 6, 7);
    s0 = _mm256_permutevar8x32_ps(_mm256_shuffle_ps(a, b, _MM_SHUFFLE(2, 0, 2, 0)), order);
    s1 = _mm256_permutevar8x32_ps(_mm256_shuffle_ps(a, b, _MM_SHUFFLE(3, 1, 3, 1)), order);
}

QTP_TARGET_AVX2 void coords8v(__m256 s0, __m256 s1, int rows, int cols, bool wrap, Coords8& c) {
    const __m256 absmask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
    const __m256 inf = _mm256_castsi256_ps(_mm256_set1_epi32(0x7f800000));
    const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f);
    const __m256 valid = _mm256_and_ps(_mm256_cmp_ps(_mm256_and_ps(s0, absmask), inf, _CMP_LT_OQ),
                                       _mm256_cmp_ps(_mm256_and_ps(s1, absmask), inf, _CMP_LT_OQ));
    s0 = _mm256_and_ps(s0, valid);
    s1 = _mm256_and_ps(s1, valid);
    if (wrap) {
        s0 = _mm256_sub_ps(s0, _mm256_floor_ps(s0));
        s1 = _mm256_sub_ps(s1, _mm256_floor_ps(s1));
    } else {
        s0 = _mm256_min_ps(_mm256_max_ps(s0, zero), one);
        s1 = _mm256_min_ps(_mm256_max_ps(s1, zero), one);
    }
    const __m256 half = _mm256_set1_ps(0.5f);
    const __m256 x = _mm256_sub_ps(_mm256_mul_ps(s0, _mm256_set1_ps(static_cast<float>(cols))), half);
    const __m256 y = _mm256_sub_ps(_mm256_mul_ps(s1, _mm256_set1_ps(static_cast<float>(rows))), half);
    const __m256 xf = _mm256_floor_ps(x), yf = _mm256_floor_ps(y);
    const __m256 tx = _mm256_sub_ps(x, xf), ty = _mm256_sub_ps(y, yf);
    _mm256_store_ps(c.w[0], _mm256_sub_ps(one, tx));
    _mm256_store_ps(c.w[1], tx);
    _mm256_store_ps(c.w[2], _mm256_sub_ps(one, ty));
    _mm256_store_ps(c.w[3], ty);
    const __m256i ix = _mm256_cvttps_epi32(xf), iy = _mm256_cvttps_epi32(yf);
    const __m256i one_i = _mm256_set1_epi32(1), zero_i = _mm256_setzero_si256();
    const __m256i colsv = _mm256_set1_epi32(cols), rowsv = _mm256_set1_epi32(rows);
    __m256i x0, x1, y0, y1;
    const __m256i ix1 = _mm256_add_epi32(ix, one_i), iy1 = _mm256_add_epi32(iy, one_i);
    if (wrap) {
        x0 = _mm256_blendv_epi8(ix, _mm256_sub_epi32(colsv, one_i), _mm256_cmpgt_epi32(zero_i, ix));
        x1 = _mm256_and_si256(_mm256_cmpgt_epi32(colsv, ix1), ix1);        // ix+1 >= cols -> 0
        y0 = _mm256_blendv_epi8(iy, _mm256_sub_epi32(rowsv, one_i), _mm256_cmpgt_epi32(zero_i, iy));
        y1 = _mm256_and_si256(_mm256_cmpgt_epi32(rowsv, iy1), iy1);
    } else {
        x0 = _mm256_max_epi32(ix, zero_i);
        x1 = _mm256_min_epi32(ix1, _mm256_sub_epi32(colsv, one_i));
        y0 = _mm256_max_epi32(iy, zero_i);
        y1 = _mm256_min_epi32(iy1, _mm256_sub_epi32(rowsv, one_i));
    }
    const __m256i r0 = _mm256_mullo_epi32(y0, colsv), r1 = _mm256_mullo_epi32(y1, colsv);
    _mm256_store_si256(reinterpret_cast<__m256i*>(c.off[0]), _mm256_slli_epi32(_mm256_add_epi32(r0, x0), 2));
    _mm256_store_si256(reinterpret_cast<__m256i*>(c.off[1]), _mm256_slli_epi32(_mm256_add_epi32(r0, x1), 2));
    _mm256_store_si256(reinterpret_cast<__m256i*>(c.off[2]), _mm256_slli_epi32(_mm256_add_epi32(r1, x0), 2));
    _mm256_store_si256(reinterpret_cast<__m256i*>(c.off[3]), _mm256_slli_epi32(_mm256_add_epi32(r1, x1), 2));
    _mm256_store_si256(reinterpret_cast<__m256i*>(c.valid), _mm256_castps_si256(valid));
}

QTP_TARGET_AVX2 void coords8(const float* s, int rows, int cols, bool wrap, Coords8& c) {
    __m256 s0, s1;
    deinterleave8(s, s0, s1);
    coords8v(s0, s1, rows, cols, wrap, c);
}

// Finite check, quantize and pack 8 channels (ymm) into two dp4a words.
QTP_TARGET_AVX2 inline void quantize8(__m256 f, __m256 keep, __m256 inv, uint32_t& w_lo, uint32_t& w_hi) {
    const __m256 absmask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
    const __m256 inf = _mm256_castsi256_ps(_mm256_set1_epi32(0x7f800000));
    f = _mm256_and_ps(f, _mm256_and_ps(keep, _mm256_cmp_ps(_mm256_and_ps(f, absmask), inf, _CMP_LT_OQ)));
    __m256 t = _mm256_mul_ps(f, inv);
    t = _mm256_min_ps(_mm256_max_ps(t, _mm256_set1_ps(-127.0f)), _mm256_set1_ps(127.0f));
    const __m256i i = _mm256_cvtps_epi32(_mm256_round_ps(t, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
    const __m256i i16 = _mm256_packs_epi32(i, i);
    const __m256i i8 = _mm256_packs_epi16(i16, i16);
    w_lo = static_cast<uint32_t>(_mm_cvtsi128_si32(_mm256_castsi256_si128(i8)));
    w_hi = static_cast<uint32_t>(_mm_cvtsi128_si32(_mm256_extracti128_si256(i8, 1)));
}

// The 8 channels of one texel: float4 of layer 0 | float4 of layer 1.
QTP_TARGET_AVX2 inline __m256 tap8(const float* L0, const float* L1, int32_t o) {
    return _mm256_insertf128_ps(_mm256_castps128_ps256(_mm_loadu_ps(L0 + o)), _mm_loadu_ps(L1 + o), 1);
}

// sin(pi x) of 8 lanes, qtp_sinpi's sequence.
QTP_TARGET_AVX2 inline __m256 sinpi8(__m256 x) {
    const __m256 r = _mm256_min_ps(_mm256_sub_ps(_mm256_set1_ps(1.0f), x), x);
    const __m256 s = _mm256_mul_ps(r, r);
    __m256 p = _mm256_set1_ps(-7.37043097615242e-3f);
    p = _mm256_add_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(8.214588463306427e-2f));
    p = _mm256_add_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(-0.5992645025253296f));
    p = _mm256_add_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(2.550163984298706f));
    p = _mm256_add_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(-5.167712688446045f));
    p = _mm256_add_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(3.1415927410125732f));
    return _mm256_mul_ps(p, r);
}

QTP_TARGET_AVX2 inline __m256i hash8(__m256i ix, __m256i iy, uint32_t lattice) {
    __m256i h = _mm256_add_epi32(
        _mm256_add_epi32(_mm256_mullo_epi32(ix, _mm256_set1_epi32(static_cast<int>(0x9E3779B1u))),
                         _mm256_mullo_epi32(iy, _mm256_set1_epi32(static_cast<int>(0x85EBCA77u)))),
        _mm256_set1_epi32(static_cast<int>(lattice * 0xC2B2AE3Du)));
    h = _mm256_xor_si256(h, _mm256_srli_epi32(h, 16));
    h = _mm256_mullo_epi32(h, _mm256_set1_epi32(static_cast<int>(0x7FEB352Du)));
    h = _mm256_xor_si256(h, _mm256_srli_epi32(h, 15));
    h = _mm256_mullo_epi32(h, _mm256_set1_epi32(static_cast<int>(0x846CA68Bu)));
    return _mm256_xor_si256(h, _mm256_srli_epi32(h, 16));
}

// Bilinear fetch of one sample's 8 channels from precomputed coordinates (fetch8's order).
QTP_TARGET_AVX2 inline __m256 bilinear8(const float* L0, const float* L1, const Coords8& c, int j) {
    const __m256 ux = _mm256_broadcast_ss(&c.w[0][j]), tx = _mm256_broadcast_ss(&c.w[1][j]);
    const __m256 uy = _mm256_broadcast_ss(&c.w[2][j]), ty = _mm256_broadcast_ss(&c.w[3][j]);
    const __m256 top = _mm256_add_ps(_mm256_mul_ps(tap8(L0, L1, c.off[0][j]), ux), _mm256_mul_ps(tap8(L0, L1, c.off[1][j]), tx));
    const __m256 bot = _mm256_add_ps(_mm256_mul_ps(tap8(L0, L1, c.off[2][j]), ux), _mm256_mul_ps(tap8(L0, L1, c.off[3][j]), tx));
    return _mm256_add_ps(_mm256_mul_ps(top, uy), _mm256_mul_ps(bot, ty));
}

// Synthesized U of 8 samples (synth_fetch8, bit for bit): lanes are samples for the tiling,
// the hash and the weights, then channels for the blend and the look-up; quantized into the
// words of U (2 and 3).
QTP_TARGET_AVX2 void synth_words_avx2(const QtpModel& m, const float* uv, __m256 inv_q,
                                      uint32_t words[kGroups0][kBlock], int first) {
    __m256 u, v;
    deinterleave8(uv, u, v);
    const __m256 absmask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
    const __m256 inf = _mm256_castsi256_ps(_mm256_set1_epi32(0x7f800000));
    const __m256 valid = _mm256_and_ps(_mm256_cmp_ps(_mm256_and_ps(u, absmask), inf, _CMP_LT_OQ),
                                       _mm256_cmp_ps(_mm256_and_ps(v, absmask), inf, _CMP_LT_OQ));
    u = _mm256_and_ps(u, valid);
    v = _mm256_and_ps(v, valid);
    const __m256 lim = _mm256_set1_ps(16777216.0f), nlim = _mm256_set1_ps(-16777216.0f);
    const __m256 scale = _mm256_set1_ps(m.synth_tile_scale), half = _mm256_set1_ps(0.5f);
    const __m256 t0 = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(u, scale), nlim), lim);
    const __m256 t1 = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(v, scale), nlim), lim);
    const __m256 fu = _mm256_sub_ps(u, _mm256_floor_ps(u)), fv = _mm256_sub_ps(v, _mm256_floor_ps(v));
    const __m256i mask = _mm256_set1_epi32(m.synth_mask);
    Coords8 c[2];
    __m256 w[2];
    for (int k = 0; k < 2; ++k) {
        const __m256 a0 = k ? _mm256_add_ps(t0, half) : t0, a1 = k ? _mm256_add_ps(t1, half) : t1;
        const __m256 c0 = _mm256_floor_ps(a0), c1 = _mm256_floor_ps(a1);
        w[k] = _mm256_mul_ps(sinpi8(_mm256_sub_ps(a0, c0)), sinpi8(_mm256_sub_ps(a1, c1)));
        const __m256i j = _mm256_and_si256(hash8(_mm256_cvttps_epi32(c0), _mm256_cvttps_epi32(c1), k), mask);
        const __m256i j2 = _mm256_slli_epi32(j, 1);
        const __m256 ox = _mm256_i32gather_ps(m.synth_off, j2, 4);
        const __m256 oy = _mm256_i32gather_ps(m.synth_off, _mm256_add_epi32(j2, _mm256_set1_epi32(1)), 4);
        coords8v(_mm256_add_ps(fu, ox), _mm256_add_ps(fv, oy), m.rows[0], m.cols[0], true, c[k]);
    }
    const __m256 n2 = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(w[0], w[0]), _mm256_mul_ps(w[1], w[1])),
                                    _mm256_set1_ps(1e-4f));
    alignas(32) float wa[8], wb[8], inv[8];
    alignas(32) int32_t keep[8];
    _mm256_store_ps(wa, w[0]);
    _mm256_store_ps(wb, w[1]);
    _mm256_store_ps(inv, _mm256_div_ps(_mm256_set1_ps(1.0f), _mm256_sqrt_ps(n2)));
    _mm256_store_si256(reinterpret_cast<__m256i*>(keep), _mm256_castps_si256(valid));
    const float* L0 = m.synth_g;
    const float* L1 = L0 + static_cast<size_t>(m.rows[0]) * m.cols[0] * 4;
    const int n = m.synth_lut_size;
    const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f);
    const __m256 nf = _mm256_set1_ps(static_cast<float>(n)), last = _mm256_set1_ps(static_cast<float>(n - 1));
    const __m256i lasti = _mm256_set1_epi32(n - 1);
    const __m256i chan = _mm256_mullo_epi32(_mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7), _mm256_set1_epi32(n));
    for (int j = 0; j < 8; ++j) {
        const __m256 ga = bilinear8(L0, L1, c[0], j), gb = bilinear8(L0, L1, c[1], j);
        __m256 z = _mm256_add_ps(_mm256_mul_ps(_mm256_add_ps(_mm256_mul_ps(_mm256_broadcast_ss(&wa[j]), _mm256_sub_ps(ga, half)),
                                                             _mm256_mul_ps(_mm256_broadcast_ss(&wb[j]), _mm256_sub_ps(gb, half))),
                                               _mm256_broadcast_ss(&inv[j])), half);
        z = _mm256_min_ps(_mm256_max_ps(z, zero), one);
        const __m256 x = _mm256_min_ps(_mm256_max_ps(_mm256_sub_ps(_mm256_mul_ps(z, nf), half), zero), last);
        const __m256 xf = _mm256_floor_ps(x);
        const __m256 t = _mm256_sub_ps(x, xf);
        const __m256i i0 = _mm256_cvttps_epi32(xf);
        const __m256i i1 = _mm256_min_epi32(_mm256_add_epi32(i0, _mm256_set1_epi32(1)), lasti);
        const __m256 l0 = _mm256_i32gather_ps(m.synth_lut, _mm256_add_epi32(i0, chan), 4);
        const __m256 l1 = _mm256_i32gather_ps(m.synth_lut, _mm256_add_epi32(i1, chan), 4);
        const __m256 f = _mm256_add_ps(_mm256_mul_ps(l0, _mm256_sub_ps(one, t)), _mm256_mul_ps(l1, t));
        quantize8(f, _mm256_castsi256_ps(_mm256_set1_epi32(keep[j])), inv_q, words[2][first + j], words[3][first + j]);
    }
}

QTP_TARGET_AVX2 void feature_words_avx2(const QtpModel& m, const float* uv, const float* h2, const float* d2,
                                        uint32_t words[kGroups0][kBlock]) {
    const float* pts[3] = {h2, uv, d2};
    const int plane_of[3] = {1, 0, 2};            // features [H, U, D]; m.plane is (u, h, d)
    const __m256 inv = _mm256_set1_ps(m.inv_s_in[0]);
    Coords8 c;
    for (int p = 0; p < 3; ++p) {
        const int k = plane_of[p];
        if (k == 0 && m.synth_g) {
            synth_words_avx2(m, uv, inv, words, 0);
            synth_words_avx2(m, uv + 16, inv, words, 8);
            continue;
        }
        const float* L0 = m.plane[k];
        const float* L1 = L0 + static_cast<size_t>(m.rows[k]) * m.cols[k] * 4;
        for (int h = 0; h < 2; ++h) {
            coords8(pts[p] + 16 * h, m.rows[k], m.cols[k], k == 0, c);
            for (int j = 0; j < 8; ++j) {
                const __m256 ux = _mm256_broadcast_ss(&c.w[0][j]), tx = _mm256_broadcast_ss(&c.w[1][j]);
                const __m256 uy = _mm256_broadcast_ss(&c.w[2][j]), ty = _mm256_broadcast_ss(&c.w[3][j]);
                const __m256 top = _mm256_add_ps(_mm256_mul_ps(tap8(L0, L1, c.off[0][j]), ux), _mm256_mul_ps(tap8(L0, L1, c.off[1][j]), tx));
                const __m256 bot = _mm256_add_ps(_mm256_mul_ps(tap8(L0, L1, c.off[2][j]), ux), _mm256_mul_ps(tap8(L0, L1, c.off[3][j]), tx));
                const __m256 f = _mm256_add_ps(_mm256_mul_ps(top, uy), _mm256_mul_ps(bot, ty));
                const __m256 keep = _mm256_castsi256_ps(_mm256_set1_epi32(c.valid[j]));
                quantize8(f, keep, inv, words[2 * p][8 * h + j], words[2 * p + 1][8 * h + j]);
            }
        }
    }
}

QTP_TARGET_AVX2 void quantize_words_avx2(const QtpModel& m, const float* f, uint32_t words[kGroups0][kBlock]) {
    const __m256 inv = _mm256_set1_ps(m.inv_s_in[0]);
    const __m256 all = _mm256_castsi256_ps(_mm256_set1_epi32(-1));
    for (int s = 0; s < kBlock; ++s)
        for (int p = 0; p < 3; ++p)
            quantize8(_mm256_loadu_ps(f + s * kIn + 8 * p), all, inv, words[2 * p][s], words[2 * p + 1][s]);
}

// ---------------------------------------------------------------- AVX2 directions
// dir_inputs of 8 samples, lane for lane the same operations (compares and blends for the branches).
QTP_TARGET_AVX2 inline __m256 atan4_8(__m256 q) {
    const __m256 s = _mm256_mul_ps(q, q);
    __m256 p = _mm256_set1_ps(kAtan4[0]);
    for (int k = 1; k < 8; ++k) p = _mm256_add_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(kAtan4[k]));
    return _mm256_mul_ps(p, q);
}

QTP_TARGET_AVX2 inline void normalize8(__m256& x, __m256& y, __m256& z) {
    const __m256 n2 = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(x, x), _mm256_mul_ps(y, y)), _mm256_mul_ps(z, z));
    const __m256 inf = _mm256_castsi256_ps(_mm256_set1_epi32(0x7f800000));
    const __m256 one = _mm256_set1_ps(1.0f), zero = _mm256_setzero_ps();
    const __m256 good = _mm256_and_ps(_mm256_cmp_ps(n2, zero, _CMP_GT_OQ), _mm256_cmp_ps(n2, inf, _CMP_LT_OQ));
    const __m256 inv = _mm256_div_ps(one, _mm256_sqrt_ps(_mm256_blendv_ps(one, n2, good)));
    x = _mm256_and_ps(_mm256_mul_ps(x, inv), good);
    y = _mm256_and_ps(_mm256_mul_ps(y, inv), good);
    z = _mm256_blendv_ps(one, _mm256_mul_ps(z, inv), good);
}

QTP_TARGET_AVX2 inline void to_square8(__m256 x, __m256 y, __m256 z, int lift, __m256& s0, __m256& s1) {
    const __m256 absmask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
    const __m256 signbit = _mm256_castsi256_ps(_mm256_set1_epi32(static_cast<int>(0x80000000u)));
    const __m256 one = _mm256_set1_ps(1.0f), zero = _mm256_setzero_ps(), half = _mm256_set1_ps(0.5f);
    if (lift) {
        const __m256 k = _mm256_div_ps(one, _mm256_sqrt_ps(_mm256_add_ps(one, _mm256_and_ps(z, absmask))));
        x = _mm256_mul_ps(x, k);
        y = _mm256_mul_ps(y, k);
    }
    __m256 rho = _mm256_sqrt_ps(_mm256_add_ps(_mm256_mul_ps(x, x), _mm256_mul_ps(y, y)));
    const __m256 out = _mm256_cmp_ps(rho, one, _CMP_GT_OQ);
    const __m256 safe = _mm256_blendv_ps(one, rho, out);
    x = _mm256_blendv_ps(x, _mm256_div_ps(x, safe), out);
    y = _mm256_blendv_ps(y, _mm256_div_ps(y, safe), out);
    rho = _mm256_blendv_ps(rho, one, out);
    const __m256 xmaj = _mm256_cmp_ps(_mm256_and_ps(x, absmask), _mm256_and_ps(y, absmask), _CMP_GT_OQ);
    const __m256 major = _mm256_blendv_ps(y, x, xmaj), minor = _mm256_blendv_ps(x, y, xmaj);
    const __m256 den = _mm256_blendv_ps(major, one, _mm256_cmp_ps(major, zero, _CMP_EQ_OQ));
    const __m256 t = atan4_8(_mm256_div_ps(minor, den));
    const __m256 r = _mm256_blendv_ps(rho, _mm256_xor_ps(rho, signbit), _mm256_cmp_ps(major, zero, _CMP_LT_OQ));
    const __m256 rt = _mm256_mul_ps(r, t);
    const __m256 a0 = _mm256_blendv_ps(rt, r, xmaj), a1 = _mm256_blendv_ps(r, rt, xmaj);
    s0 = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(_mm256_add_ps(a0, one), half), zero), one);
    s1 = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(_mm256_add_ps(a1, one), half), zero), one);
}

// 8 samples of wo, wi [8][3] -> h2, d2 as 8 interleaved pairs each.
QTP_TARGET_AVX2 void dir_inputs8(const float* wo, const float* wi, int lift, float* h2, float* d2) {
    alignas(32) float a[6][8];
    for (int j = 0; j < 8; ++j)
        for (int k = 0; k < 3; ++k) { a[k][j] = wo[3 * j + k]; a[3 + k][j] = wi[3 * j + k]; }
    __m256 ox = _mm256_load_ps(a[0]), oy = _mm256_load_ps(a[1]), oz = _mm256_load_ps(a[2]);
    __m256 ix = _mm256_load_ps(a[3]), iy = _mm256_load_ps(a[4]), iz = _mm256_load_ps(a[5]);
    normalize8(ox, oy, oz);
    normalize8(ix, iy, iz);
    __m256 hx = _mm256_add_ps(ox, ix), hy = _mm256_add_ps(oy, iy), hz = _mm256_add_ps(oz, iz);
    normalize8(hx, hy, hz);
    const __m256 one = _mm256_set1_ps(1.0f), zero = _mm256_setzero_ps();
    const __m256 rho = _mm256_sqrt_ps(_mm256_add_ps(_mm256_mul_ps(hx, hx), _mm256_mul_ps(hy, hy)));
    const __m256 ok = _mm256_cmp_ps(rho, zero, _CMP_GT_OQ);
    const __m256 safe = _mm256_blendv_ps(one, rho, ok);
    const __m256 cp = _mm256_blendv_ps(one, _mm256_div_ps(hx, safe), ok);
    const __m256 sp = _mm256_and_ps(_mm256_div_ps(hy, safe), ok);
    const __m256 x = _mm256_add_ps(_mm256_mul_ps(ix, cp), _mm256_mul_ps(iy, sp));
    const __m256 y = _mm256_sub_ps(_mm256_mul_ps(iy, cp), _mm256_mul_ps(ix, sp));
    const __m256 dx = _mm256_sub_ps(_mm256_mul_ps(x, hz), _mm256_mul_ps(iz, rho));
    const __m256 dz = _mm256_add_ps(_mm256_mul_ps(x, rho), _mm256_mul_ps(iz, hz));
    __m256 s[4];
    to_square8(hx, hy, hz, lift, s[0], s[1]);
    to_square8(dx, y, dz, lift, s[2], s[3]);
    alignas(32) float b[4][8];
    for (int k = 0; k < 4; ++k) _mm256_store_ps(b[k], s[k]);
    for (int j = 0; j < 8; ++j) {
        h2[2 * j] = b[0][j]; h2[2 * j + 1] = b[1][j];
        d2[2 * j] = b[2][j]; d2[2 * j + 1] = b[3][j];
    }
}
#endif

enum Isa { kAuto = 0, kScalar = 1, kAvx2 = 2, kVnni = 3 };

bool isa_ok(int isa) {
    if (isa == kScalar) return true;
#ifdef QTP_X86
    __builtin_cpu_init();
    if (isa == kAvx2) return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("f16c");
    if (isa == kVnni)
        return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
               __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512vnni") &&
               __builtin_cpu_supports("f16c");
#endif
    return false;
}

int resolve_isa(int isa) {
    if (isa != kAuto) return isa_ok(isa) ? isa : -1;
    if (isa_ok(kVnni)) return kVnni;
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
                const size_t idx = woff + o * (ins[l] / 4) + g;
                P.w32[idx] = static_cast<int32_t>(pack_int8x4(b[0], b[1], b[2], b[3]));
                P.w16e[2 * idx] = b[0]; P.w16e[2 * idx + 1] = b[2];
                P.w16o[2 * idx] = b[1]; P.w16o[2 * idx + 1] = b[3];
            }
        off += static_cast<size_t>(outs[l]) * ins[l];
        woff += static_cast<size_t>(outs[l]) * (ins[l] / 4);
    }
    for (int o = 0; o < hid; ++o) {
        int32_t s = 0;
        for (int i = 0; i < kIn; ++i) s += m->weights[o * kIn + i];
        P.rowsum0[o] = s;
    }
}

using BlockFn = void (*)(const Prepared&, const uint32_t[kGroups0][kBlock], int, float*);

template <int H>
BlockFn block_fn_width(int isa) {
#ifdef QTP_X86
    if (isa == kVnni) return mlp_block_vnni<H>;
    if (isa == kAvx2) return mlp_block_avx2<H>;
#endif
    return mlp_block_scalar<H>;
}

BlockFn block_fn(int isa, int hid) {
    switch (hid) {
        case 16: return block_fn_width<16>(isa);
        case 32: return block_fn_width<32>(isa);
        case 64: return block_fn_width<64>(isa);
        default: return nullptr;
    }
}

// A batch's inputs: features [n][24], or uv [n][2] with either (h2, d2) [n][2] or directions
// (wo, wi) [n][3], mapped per block by dir_inputs (lift 0 orthographic, 1 equal-area).
struct Inputs {
    const float *uv, *h2, *d2, *wo, *wi, *features;
    int lift;
};

// The square coordinates of samples [b, b + n) of a direction batch into h2, d2 [kBlock][2]; a
// short last block is padded with the pole (zero directions), never written out.
void block_dirs(const Inputs& in, int64_t b, int n, bool simd, float* h2, float* d2) {
#ifdef QTP_X86
    if (simd) {
        alignas(32) float pad[2][3 * kBlock];
        const float* wo = in.wo + 3 * b;
        const float* wi = in.wi + 3 * b;
        if (n < kBlock) {
            std::memset(pad, 0, sizeof(pad));
            std::memcpy(pad[0], wo, sizeof(float) * 3 * n);
            std::memcpy(pad[1], wi, sizeof(float) * 3 * n);
            wo = pad[0];
            wi = pad[1];
        }
        for (int h = 0; h < kBlock; h += 8)
            dir_inputs8(wo + 3 * h, wi + 3 * h, in.lift, h2 + 2 * h, d2 + 2 * h);
        return;
    }
#endif
    (void)simd;
    const float zero3[3] = {0.0f, 0.0f, 0.0f};
    for (int s = 0; s < kBlock; ++s) {
        const bool real = s < n;
        dir_inputs(real ? in.wo + 3 * (b + s) : zero3, real ? in.wi + 3 * (b + s) : zero3, in.lift, h2 + 2 * s,
                   d2 + 2 * s);
    }
}

// One worker: samples [begin, end).
void run_range(const Prepared& P, BlockFn fn, bool simd_features, const Inputs& in, int64_t begin, int64_t end,
               float* rgb) {
    alignas(64) uint32_t words[kGroups0][kBlock];
    alignas(32) float dir_h2[2 * kBlock], dir_d2[2 * kBlock];
    for (int64_t b = begin; b < end; b += kBlock) {
        const int n = static_cast<int>(end - b < kBlock ? end - b : kBlock);
        // Per-sample pointers of this block: h2 and d2 from the batch, or mapped from directions
        // (then indexed from the block's first sample).
        const float* h2 = in.h2 ? in.h2 + 2 * b : nullptr;
        const float* d2 = in.d2 ? in.d2 + 2 * b : nullptr;
        if (in.wo) {
            block_dirs(in, b, n, simd_features, dir_h2, dir_d2);
            h2 = dir_h2;
            d2 = dir_d2;
        }
#ifdef QTP_X86
        if (simd_features) {
            // A short last block is copied into zero padding (valid coordinates, never written out).
            alignas(32) float pad[3][2 * kBlock];
            alignas(32) float fpad[kBlock * kIn];
            if (in.features) {
                const float* src = in.features + b * kIn;
                if (n < kBlock) {
                    std::memset(fpad, 0, sizeof(fpad));
                    std::memcpy(fpad, src, sizeof(float) * kIn * n);
                    src = fpad;
                }
                quantize_words_avx2(*P.m, src, words);
            } else {
                const float* q[3] = {in.uv + 2 * b, h2, d2};
                if (n < kBlock) {
                    for (int k = 0; k < 3; ++k) {
                        if (k > 0 && in.wo) continue;   // already a whole padded block
                        std::memset(pad[k], 0, sizeof(pad[k]));
                        std::memcpy(pad[k], q[k], sizeof(float) * 2 * n);
                        q[k] = pad[k];
                    }
                }
                feature_words_avx2(*P.m, q[0], q[1], q[2], words);
            }
            fn(P, words, n, rgb + 3 * b);
            continue;
        }
#endif
        for (int s = 0; s < kBlock; ++s) {
            float f[kIn];
            if (s < n) {
                const int64_t i = b + s;
                if (in.features) std::memcpy(f, in.features + i * kIn, sizeof(f));
                else features24(*P.m, in.uv + 2 * i, h2 + 2 * s, d2 + 2 * s, f);
            } else {
                std::memset(f, 0, sizeof(f));   // padding lanes, never written out
            }
            quantize_features(f, P.m->inv_s_in[0], words, s);
        }
        fn(P, words, n, rgb + 3 * b);
    }
}

template <class F>
void parallel(int64_t n, int nthreads, F&& body) {
    if (nthreads < 1) nthreads = 1;
    const int64_t min_chunk = 4096;
    if (n < 2 * min_chunk || nthreads == 1) { body(int64_t{0}, n); return; }
    if (n / nthreads < min_chunk) nthreads = static_cast<int>(n / min_chunk);
    // Chunks aligned to whole blocks so that every worker starts a block at its first sample.
    const int64_t chunk = ((n + nthreads - 1) / nthreads + kBlock - 1) / kBlock * kBlock;
    std::vector<std::thread> pool;
    for (int t = 1; t < nthreads; ++t) {
        const int64_t b = t * chunk, e = b + chunk < n ? b + chunk : n;
        if (b < e) pool.emplace_back([&body, b, e] { body(b, e); });
    }
    body(int64_t{0}, chunk < n ? chunk : n);
    for (auto& th : pool) th.join();
}

// RGB [n][3] of a batch. Returns the ISA used,
// -1 where the requested ISA is not supported by this CPU, -2 for a hidden width not compiled.
int run(const QtpModel* m, const Inputs& in, int64_t n, int half, float* rgb, int nthreads, int isa) {
    const int used = resolve_isa(isa);
    if (used < 0) return -1;
    const BlockFn fn = block_fn(used, m->hidden);
    if (fn == nullptr) return -2;
    Prepared P;
    prepare(P, m, half);
    const bool simd_features = used != kScalar;   // AVX2 feature words serve the AVX2 and VNNI paths
    parallel(n, nthreads, [&](int64_t b, int64_t e) { run_range(P, fn, simd_features, in, b, e, rgb); });
    return used;
}

}  // namespace

extern "C" {

int qtp_isa_supported(int isa) { return isa_ok(isa) ? 1 : 0; }

int qtp_isa_resolve(int isa) { return resolve_isa(isa); }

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
// the AVX2 (isa 2 or 3) sequence. Returns the ISA used or -1.
int qtp_dir_inputs(const float* wo, const float* wi, int64_t n, int lift, float* h2, float* d2, int nthreads,
                   int isa) {
    const int used = resolve_isa(isa);
    if (used < 0) return -1;
    const Inputs in{nullptr, nullptr, nullptr, wo, wi, nullptr, lift};
    parallel(n, nthreads, [&](int64_t b, int64_t e) {
        alignas(32) float bh[2 * kBlock], bd[2 * kBlock];
        for (int64_t i = b; i < e; i += kBlock) {
            const int k = static_cast<int>(e - i < kBlock ? e - i : kBlock);
            block_dirs(in, i, k, used != kScalar, bh, bd);
            std::memcpy(h2 + 2 * i, bh, sizeof(float) * 2 * k);
            std::memcpy(d2 + 2 * i, bd, sizeof(float) * 2 * k);
        }
    });
    return used;
}

}  // extern "C"
