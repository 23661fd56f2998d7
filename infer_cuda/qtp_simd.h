// The fused 256-bit path of the compiled emulator: directions -> network inputs -> plane fetches
// -> int8 MLP -> RGB, 16 samples a block, with the bytes of the scalar path (docs/contract.md).
//
// This file is included by qtp_cpu.cpp once per instruction set, inside its own namespace and
// under `#pragma GCC target`, with QTP_DOT naming how an int8 dot product of four is done:
//   0  AVX2: vpmaddubsw (u8 x s8, adjacent pairs to int16) + vpmaddwd by ones + vpaddd;
//      layer 1 (signed inputs) vpmaddwd on int16 pairs + vpaddd;
//   1  AVX-VNNI (VEX): vpdpbusd, layer 1 vpdpwssd;
//   2  AVX-512 VNNI with VL: the same two instructions on ymm registers;
//   3  AVX-512 VNNI, the MLP on zmm registers (16 samples a vector, mlp_step512 below): where
//      the core issues a 512-bit vpdpbusd as fast as a 256-bit one (AMD Zen 5), twice the
//      multiply-adds a cycle. Everything before layer 1 is path 2's, on ymm.
// No include guard: it is meant to be included several times.
//
// Layout. Samples sit in lanes: a block is two groups of 8 samples, and every weight broadcast
// serves both groups (two independent accumulators per output, four outputs at a time, so eight
// accumulator chains hide the multiply latency).
// - Layer 1 on AVX2 reads 12 vectors per group, lane s holding two int16 features of sample s:
//   pair k is features (2k, 2k+1) of [H(8), U(8), D(8)]. The planes are fetched one sample at a
//   time (8 channels in a ymm: float4 of layer 0 | float4 of layer 1), quantized there, and 8
//   samples' rows are turned into the 4 pair vectors of that plane by vpackssdw and three
//   shuffle stages (pairs_of_rows); AVX2 runs layer 1 on those pairs (vpmaddwd). The VNNI paths
//   pack the rows on to bytes instead, two words a plane of unsigned bytes q + 128 (6 a group,
//   words_of_rows), and run vpdpbusd from a corrected accumulator.
// - Hidden layers read H/4 words per group, lane s holding 4 uint8 activations of sample s (the
//   dp4a word of outputs 4j..4j+3). Requantization works on four outputs at once: float, scale,
//   round (MXCSR round-to-nearest-even, set by the caller), vpackssdw + vpackuswb (the unsigned
//   saturation is the ReLU: a negative accumulator gives a negative t, which rounds to <= 0 and
//   saturates to 0, as relu-then-requantize does), the clamp to 127 (requant4) and one vpshufb
//   that transposes the 4x4 bytes of each 128-bit lane into per-sample words.
// - A wider output-layer input (model.json in_bits 9-12, QtpModel.out_qmax > 127): the last
//   hidden layer requantizes to int32 clamped to [0, out_qmax] and stores int16 pairs, lane s
//   holding outputs (2j, 2j+1) of sample s (requant4_wide); the output layer reads those H/2
//   pair words with the int16-pair product of layer 1 (dot2) against the output weights as
//   int16 pairs (FastModel.w4p).

using Vf = __m256;
using Vi = __m256i;

// ---------------------------------------------------------------- small helpers
inline Vf finite_mask(Vf v) {
    const Vf absmask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
    const Vf inf = _mm256_castsi256_ps(_mm256_set1_epi32(0x7f800000));
    return _mm256_cmp_ps(_mm256_and_ps(v, absmask), inf, _CMP_LT_OQ);
}

// 8 interleaved (s0, s1) pairs -> s0 of the 8 samples, s1 of the 8 samples.
inline void deinterleave2(const float* s, Vf& s0, Vf& s1) {
    const Vf a = _mm256_loadu_ps(s), b = _mm256_loadu_ps(s + 8);
    const Vi order = _mm256_setr_epi32(0, 1, 4, 5, 2, 3, 6, 7);
    s0 = _mm256_permutevar8x32_ps(_mm256_shuffle_ps(a, b, _MM_SHUFFLE(2, 0, 2, 0)), order);
    s1 = _mm256_permutevar8x32_ps(_mm256_shuffle_ps(a, b, _MM_SHUFFLE(3, 1, 3, 1)), order);
}

// 8 vectors [8][3] -> x, y, z of the 8 samples: three 128-bit loads with three inserted ones
// put points 0-3 in the low and 4-7 in the high halves alike, then five in-lane shuffles.
inline void deinterleave3(const float* p, Vf& x, Vf& y, Vf& z) {
    auto pair = [p](int lo) {
        return _mm256_insertf128_ps(_mm256_castps128_ps256(_mm_loadu_ps(p + lo)), _mm_loadu_ps(p + lo + 12), 1);
    };
    // Per half: m0 = x0 y0 z0 x1, m1 = y1 z1 x2 y2, m2 = z2 x3 y3 z3 (points 0-3 of the half).
    const Vf m0 = pair(0), m1 = pair(4), m2 = pair(8);
    const Vf xy = _mm256_shuffle_ps(m1, m2, _MM_SHUFFLE(2, 1, 3, 2));   // x2 y2 x3 y3
    const Vf yz = _mm256_shuffle_ps(m0, m1, _MM_SHUFFLE(1, 0, 2, 1));   // y0 z0 y1 z1
    x = _mm256_shuffle_ps(m0, xy, _MM_SHUFFLE(2, 0, 3, 0));             // x0 x1 x2 x3
    y = _mm256_shuffle_ps(yz, xy, _MM_SHUFFLE(3, 1, 2, 0));             // y0 y1 y2 y3
    z = _mm256_shuffle_ps(yz, m2, _MM_SHUFFLE(3, 0, 3, 1));             // z0 z1 z2 z3
}

// r, g, b of 8 samples -> 24 interleaved floats at out (three permutes, six blends).
inline void store_rgb(float* out, Vf r, Vf g, Vf b) {
    const Vf pr = _mm256_permutevar8x32_ps(r, _mm256_setr_epi32(0, 3, 6, 1, 4, 7, 2, 5));
    const Vf pg = _mm256_permutevar8x32_ps(g, _mm256_setr_epi32(5, 0, 3, 6, 1, 4, 7, 2));
    const Vf pb = _mm256_permutevar8x32_ps(b, _mm256_setr_epi32(2, 5, 0, 3, 6, 1, 4, 7));
    // out0 = r0 g0 b0 r1 g1 b1 r2 g2: r at 0,3,6; g at 1,4,7; b at 2,5.
    _mm256_storeu_ps(out, _mm256_blend_ps(_mm256_blend_ps(pr, pg, 0x92), pb, 0x24));
    // out1 = b2 r3 g3 b3 r4 g4 b4 r5: r at 1,4,7; g at 2,5; b at 0,3,6.
    _mm256_storeu_ps(out + 8, _mm256_blend_ps(_mm256_blend_ps(pr, pg, 0x24), pb, 0x49));
    // out2 = g5 b5 r6 g6 b6 r7 g7 b7: r at 2,5; g at 0,3,6; b at 1,4,7.
    _mm256_storeu_ps(out + 16, _mm256_blend_ps(_mm256_blend_ps(pr, pg, 0x49), pb, 0x92));
}

// ---------------------------------------------------------------- directions (dir_inputs)
// The mapping is written once over the float vector width: F256 (8 samples a vector, every
// path) or, on path 3, F512 (16: where the core divides and takes square roots of 512 bits at
// the rate of 256, as AMD Zen 5 does, half the divider's time a sample). A mask M is a vector of
// all-ones lanes on F256 and a mask register on F512; select(m, a, b) is b where m holds, a
// elsewhere (blendv, or a mask blend), keep(m, v) is v where m holds and +0.0 elsewhere (an
// `and`, or zero-masking): the same lanes either way.
struct F256 {
    using F = __m256;
    using M = __m256;
    static constexpr int kLanes = 8;
    static F set1(float x) { return _mm256_set1_ps(x); }
    static F zero() { return _mm256_setzero_ps(); }
    static F bits(int32_t b) { return _mm256_castsi256_ps(_mm256_set1_epi32(b)); }
    static F add(F a, F b) { return _mm256_add_ps(a, b); }
    static F sub(F a, F b) { return _mm256_sub_ps(a, b); }
    static F mul(F a, F b) { return _mm256_mul_ps(a, b); }
    static F div(F a, F b) { return _mm256_div_ps(a, b); }
    static F sqrt(F a) { return _mm256_sqrt_ps(a); }
    static F min(F a, F b) { return _mm256_min_ps(a, b); }
    static F max(F a, F b) { return _mm256_max_ps(a, b); }
    static F abs(F a) { return _mm256_and_ps(a, bits(0x7fffffff)); }
    static F neg(F a) { return _mm256_xor_ps(a, bits(static_cast<int32_t>(0x80000000u))); }
    static M gt(F a, F b) { return _mm256_cmp_ps(a, b, _CMP_GT_OQ); }
    static M lt(F a, F b) { return _mm256_cmp_ps(a, b, _CMP_LT_OQ); }
    static M eq(F a, F b) { return _mm256_cmp_ps(a, b, _CMP_EQ_OQ); }
    static M both(M a, M b) { return _mm256_and_ps(a, b); }
    static bool any(M m) { return _mm256_movemask_ps(m) != 0; }
    static F select(M m, F a, F b) { return _mm256_blendv_ps(a, b, m); }
    static F keep(M m, F v) { return _mm256_and_ps(v, m); }
    // [kLanes][3] floats at p -> x, y, z; (a, b) of kLanes samples -> [kLanes][2] at p.
    static void load3(const float* p, F& x, F& y, F& z) { deinterleave3(p, x, y, z); }
    static void store2(float* p, F a, F b) {
        const F l = _mm256_unpacklo_ps(a, b), h = _mm256_unpackhi_ps(a, b);
        _mm256_storeu_ps(p, _mm256_permute2f128_ps(l, h, 0x20));
        _mm256_storeu_ps(p + 8, _mm256_permute2f128_ps(l, h, 0x31));
    }
};

#if QTP_DOT == 3
struct F512 {
    using F = __m512;
    using M = __mmask16;
    static constexpr int kLanes = 16;
    static F set1(float x) { return _mm512_set1_ps(x); }
    static F zero() { return _mm512_setzero_ps(); }
    static F bits(int32_t b) { return _mm512_castsi512_ps(_mm512_set1_epi32(b)); }
    static F add(F a, F b) { return _mm512_add_ps(a, b); }
    static F sub(F a, F b) { return _mm512_sub_ps(a, b); }
    static F mul(F a, F b) { return _mm512_mul_ps(a, b); }
    static F div(F a, F b) { return _mm512_div_ps(a, b); }
    static F sqrt(F a) { return _mm512_sqrt_ps(a); }
    static F min(F a, F b) { return _mm512_min_ps(a, b); }
    static F max(F a, F b) { return _mm512_max_ps(a, b); }
    static F abs(F a) { return _mm512_abs_ps(a); }
    static F neg(F a) {   // integer xor: _mm512_xor_ps needs AVX-512 DQ
        return _mm512_castsi512_ps(_mm512_xor_si512(_mm512_castps_si512(a), _mm512_set1_epi32(static_cast<int32_t>(0x80000000u))));
    }
    static M gt(F a, F b) { return _mm512_cmp_ps_mask(a, b, _CMP_GT_OQ); }
    static M lt(F a, F b) { return _mm512_cmp_ps_mask(a, b, _CMP_LT_OQ); }
    static M eq(F a, F b) { return _mm512_cmp_ps_mask(a, b, _CMP_EQ_OQ); }
    static M both(M a, M b) { return a & b; }
    static bool any(M m) { return m != 0; }
    static F select(M m, F a, F b) { return _mm512_mask_blend_ps(m, a, b); }
    static F keep(M m, F v) { return _mm512_maskz_mov_ps(m, v); }
    static F join(Vf lo, Vf hi) {
        return _mm512_castpd_ps(_mm512_insertf64x4(_mm512_castpd256_pd512(_mm256_castps_pd(lo)), _mm256_castps_pd(hi), 1));
    }
    static void load3(const float* p, F& x, F& y, F& z) {
        Vf a[3], b[3];
        deinterleave3(p, a[0], a[1], a[2]);
        deinterleave3(p + 24, b[0], b[1], b[2]);
        x = join(a[0], b[0]);
        y = join(a[1], b[1]);
        z = join(a[2], b[2]);
    }
    static void store2(float* p, F a, F b) {
        // unpacklo's 128-bit lane j: samples 4j, 4j + 1 interleaved; unpackhi's: 4j + 2, 4j + 3.
        const F l = _mm512_unpacklo_ps(a, b), h = _mm512_unpackhi_ps(a, b);
        const __m512i first = _mm512_setr_epi32(0, 1, 2, 3, 16, 17, 18, 19, 4, 5, 6, 7, 20, 21, 22, 23);
        const __m512i second = _mm512_setr_epi32(8, 9, 10, 11, 24, 25, 26, 27, 12, 13, 14, 15, 28, 29, 30, 31);
        _mm512_storeu_ps(p, _mm512_permutex2var_ps(l, first, h));
        _mm512_storeu_ps(p + 16, _mm512_permutex2var_ps(l, second, h));
    }
};
#endif

template <class V>
inline typename V::F atan4(typename V::F q) {
    const typename V::F s = V::mul(q, q);
    typename V::F p = V::set1(kAtan4[0]);
    for (int k = 1; k < 8; ++k) p = V::add(V::mul(p, s), V::set1(kAtan4[k]));
    return V::mul(p, q);
}

// The direction mapping is one long chain of dependent divisions, square roots and the atan
// polynomial per vector of samples, too long for the out-of-order window to overlap two of
// them. So every step below is written for N vectors side by side (x[k], k < N): N
// independent chains in flight, each lane's operations those of the scalar path.
template <class V, int N>
inline void normalize_n(typename V::F* x, typename V::F* y, typename V::F* z) {
    using F = typename V::F;
    const F inf = V::bits(0x7f800000), one = V::set1(1.0f), zero = V::zero();
    for (int k = 0; k < N; ++k) {
        const F n2 = V::add(V::add(V::mul(x[k], x[k]), V::mul(y[k], y[k])), V::mul(z[k], z[k]));
        const typename V::M good = V::both(V::gt(n2, zero), V::lt(n2, inf));
        const F inv = V::div(one, V::sqrt(V::select(good, one, n2)));
        x[k] = V::keep(good, V::mul(x[k], inv));
        y[k] = V::keep(good, V::mul(y[k], inv));
        z[k] = V::select(good, one, V::mul(z[k], inv));
    }
}

template <class V, int N>
inline void to_square_n(typename V::F* x, typename V::F* y, const typename V::F* z, int lift, typename V::F* s0,
                        typename V::F* s1) {
    using F = typename V::F;
    using M = typename V::M;
    const F one = V::set1(1.0f), zero = V::zero(), half = V::set1(0.5f);
    F rho[N], major[N], minor[N], t[N];
    M xmaj[N];
    for (int k = 0; k < N; ++k) {
        if (lift) {
            const F kk = V::div(one, V::sqrt(V::add(one, V::abs(z[k]))));
            x[k] = V::mul(x[k], kk);
            y[k] = V::mul(y[k], kk);
        }
        rho[k] = V::sqrt(V::add(V::mul(x[k], x[k]), V::mul(y[k], y[k])));
        const M out = V::gt(rho[k], one);
        if (V::any(out)) {   // rare (rounding past the disk's edge): the divisions only then
            const F safe = V::select(out, one, rho[k]);
            x[k] = V::select(out, x[k], V::div(x[k], safe));
            y[k] = V::select(out, y[k], V::div(y[k], safe));
            rho[k] = V::select(out, rho[k], one);
        }
        xmaj[k] = V::gt(V::abs(x[k]), V::abs(y[k]));
        major[k] = V::select(xmaj[k], y[k], x[k]);
        minor[k] = V::select(xmaj[k], x[k], y[k]);
        const F den = V::select(V::eq(major[k], zero), major[k], one);
        t[k] = V::div(minor[k], den);
    }
    for (int k = 0; k < N; ++k) t[k] = atan4<V>(t[k]);
    for (int k = 0; k < N; ++k) {
        const F r = V::select(V::lt(major[k], zero), rho[k], V::neg(rho[k]));
        const F rt = V::mul(r, t[k]);
        const F a0 = V::select(xmaj[k], rt, r), a1 = V::select(xmaj[k], r, rt);
        s0[k] = V::min(V::max(V::mul(V::add(a0, one), half), zero), one);
        s1[k] = V::min(V::max(V::mul(V::add(a1, one), half), zero), one);
    }
}

// dir_inputs of N x V::kLanes samples (vector k's wo, wi [kLanes][3] at 3 kLanes k), lane for
// lane the scalar operations, written as h2, d2 [N kLanes][2].
template <class V, int N>
inline void dirs_lanes(const float* wo, const float* wi, int lift, float* h2, float* d2) {
    using F = typename V::F;
    constexpr int L = V::kLanes;
    F ox[N], oy[N], oz[N], ix[N], iy[N], iz[N], hx[N], hy[N], hz[N];
    for (int k = 0; k < N; ++k) {
        V::load3(wo + 3 * L * k, ox[k], oy[k], oz[k]);
        V::load3(wi + 3 * L * k, ix[k], iy[k], iz[k]);
    }
    normalize_n<V, N>(ox, oy, oz);
    normalize_n<V, N>(ix, iy, iz);
    for (int k = 0; k < N; ++k) {
        hx[k] = V::add(ox[k], ix[k]);
        hy[k] = V::add(oy[k], iy[k]);
        hz[k] = V::add(oz[k], iz[k]);
    }
    normalize_n<V, N>(hx, hy, hz);
    const F one = V::set1(1.0f), zero = V::zero();
    F dx[N], dy[N], dz[N];
    for (int k = 0; k < N; ++k) {
        const F rho = V::sqrt(V::add(V::mul(hx[k], hx[k]), V::mul(hy[k], hy[k])));
        const typename V::M ok = V::gt(rho, zero);
        const F safe = V::select(ok, one, rho);
        const F cp = V::select(ok, one, V::div(hx[k], safe));
        const F sp = V::keep(ok, V::div(hy[k], safe));
        const F x = V::add(V::mul(ix[k], cp), V::mul(iy[k], sp));
        dy[k] = V::sub(V::mul(iy[k], cp), V::mul(ix[k], sp));
        dx[k] = V::sub(V::mul(x, hz[k]), V::mul(iz[k], rho));
        dz[k] = V::add(V::mul(x, rho), V::mul(iz[k], hz[k]));
    }
    F h0[N], h1[N], d0[N], d1[N];
    to_square_n<V, N>(hx, hy, hz, lift, h0, h1);
    to_square_n<V, N>(dx, dy, dz, lift, d0, d1);
    for (int k = 0; k < N; ++k) {
        V::store2(h2 + 2 * L * k, h0[k], h1[k]);
        V::store2(d2 + 2 * L * k, d0[k], d1[k]);
    }
}

// N groups of 8 samples (ymm; every path's, qtp_dir_inputs' too).
template <int N>
inline void dirs_n(const float* wo, const float* wi, int lift, float* h2, float* d2) {
    dirs_lanes<F256, N>(wo, wi, lift, h2, d2);
}

#if QTP_DOT == 3
// N groups of 16 samples (zmm, path 3).
template <int N>
inline void zdirs_n(const float* wo, const float* wi, int lift, float* h2, float* d2) {
    dirs_lanes<F512, N>(wo, wi, lift, h2, d2);
}
#endif

// ---------------------------------------------------------------- plane fetches (fetch8)
// A plane in the SIMD layout (QtpModel.plane8): texels [rows + 2][cols + 2][8] with a border of
// one texel, U and the Gaussianized U wrapped around, H and D their edge texels repeated. A
// bilinear footprint's top-left texel (x0, y0) is then (floor(x), floor(y)) itself, in
// [-1, cols - 1] x [-1, rows - 1], and its other three are the next texel and the next row:
// fetch8's wrap and clamp of the four taps are already in the border. One offset a sample,
// and its four loads are [p0 + off], [p0 + off + 32], [p1 + off], [p1 + off + 32].
struct Plane8 {
    const char* p0;   // texel (0, 0), inside the border
    const char* p1;   // texel (0, 1): p0 one padded row on
};

inline Plane8 plane8(const float* origin, int cols) {
    const char* p = reinterpret_cast<const char*>(origin);
    return {p, p + 32 * static_cast<int64_t>(cols + 2)};
}

struct Taps {
    alignas(32) int32_t off[8];   // byte offset of texel (x0, y0) from the plane's p0
    alignas(32) float w[4][8];    // ux, tx, uy, ty
};

// fetch8's coordinate steps for 8 samples; returns the lanes whose coordinates were finite.
__attribute__((always_inline)) inline Vf taps_v(Vf s0, Vf s1, int rows, int cols, bool wrap, Taps& c) {
    const Vf zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f);
    const Vf valid = _mm256_and_ps(finite_mask(s0), finite_mask(s1));
    s0 = _mm256_and_ps(s0, valid);
    s1 = _mm256_and_ps(s1, valid);
    if (wrap) {
        s0 = _mm256_sub_ps(s0, _mm256_floor_ps(s0));
        s1 = _mm256_sub_ps(s1, _mm256_floor_ps(s1));
    } else {
        s0 = _mm256_min_ps(_mm256_max_ps(s0, zero), one);
        s1 = _mm256_min_ps(_mm256_max_ps(s1, zero), one);
    }
    // s in [0, 1] (s - floor(s) can round up to 1), so x = s * cols - 0.5 lies in
    // [-0.5, cols - 0.5] and floor(x) in [-1, cols - 1]: inside the border.
    const Vf half = _mm256_set1_ps(0.5f);
    const Vf x = _mm256_sub_ps(_mm256_mul_ps(s0, _mm256_set1_ps(static_cast<float>(cols))), half);
    const Vf y = _mm256_sub_ps(_mm256_mul_ps(s1, _mm256_set1_ps(static_cast<float>(rows))), half);
    const Vf xf = _mm256_floor_ps(x), yf = _mm256_floor_ps(y);
    const Vf tx = _mm256_sub_ps(x, xf), ty = _mm256_sub_ps(y, yf);
    _mm256_store_ps(c.w[0], _mm256_sub_ps(one, tx));
    _mm256_store_ps(c.w[1], tx);
    _mm256_store_ps(c.w[2], _mm256_sub_ps(one, ty));
    _mm256_store_ps(c.w[3], ty);
    const Vi ix = _mm256_cvttps_epi32(xf), iy = _mm256_cvttps_epi32(yf);
    const Vi texel = _mm256_add_epi32(_mm256_mullo_epi32(iy, _mm256_set1_epi32(cols + 2)), ix);
    _mm256_store_si256(reinterpret_cast<Vi*>(c.off), _mm256_slli_epi32(texel, 5));
    return valid;
}

// Sample j's 8 channels (one 32-byte load a texel), fetch8's lerps in its order.
inline Vf bilerp(const Plane8& P, const Taps& c, int j) {
    const Vf ux = _mm256_broadcast_ss(&c.w[0][j]), tx = _mm256_broadcast_ss(&c.w[1][j]);
    const Vf uy = _mm256_broadcast_ss(&c.w[2][j]), ty = _mm256_broadcast_ss(&c.w[3][j]);
    const int64_t o = c.off[j];
    const Vf top = _mm256_add_ps(_mm256_mul_ps(_mm256_load_ps(reinterpret_cast<const float*>(P.p0 + o)), ux),
                                 _mm256_mul_ps(_mm256_load_ps(reinterpret_cast<const float*>(P.p0 + o + 32)), tx));
    const Vf bot = _mm256_add_ps(_mm256_mul_ps(_mm256_load_ps(reinterpret_cast<const float*>(P.p1 + o)), ux),
                                 _mm256_mul_ps(_mm256_load_ps(reinterpret_cast<const float*>(P.p1 + o + 32)), tx));
    return _mm256_add_ps(_mm256_mul_ps(top, uy), _mm256_mul_ps(bot, ty));
}

// One row of 8 features: non-finite -> 0 (FINITE: the model's tables are known finite and
// bounded, so every interpolated feature is finite and the check is skipped), then
// q = clamp(rint(f * inv), -127, 127) as int32. On the VNNI paths with FINITE the clamp is left
// to words_of_rows, after the packs: FINITE there also means that the loader bounded every
// feature, |f * inv| < 2^30 (QtpModel.flags bit 1), so rint(t) fits an int32, and rint is
// monotone, so clamping the integer is clamping t.
template <bool FINITE>
inline Vi quant_row(Vf f, Vf inv) {
    if (!FINITE) f = _mm256_and_ps(f, finite_mask(f));
#if QTP_DOT != 0
    if (FINITE) return _mm256_cvtps_epi32(_mm256_mul_ps(f, inv));
#endif
    const Vf t = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(f, inv), _mm256_set1_ps(-127.0f)), _mm256_set1_ps(127.0f));
    return _mm256_cvtps_epi32(t);
}

#if QTP_DOT == 0
// AVX2's layer 1 reads int16 pairs. Rows packed two by two (P[m] = packs(row 2m, row 2m+1):
// dwords are int16 channel pairs of one sample) -> the plane's 4 pair vectors, lanes = samples
// 0..7, masked by keep (lanes whose coordinates were not finite get zero features).
inline void pairs_of_rows(const Vi P[4], Vi keep, Vi* X) {
    // P[m] = [2m:k0 2m:k1 2m+1:k0 2m+1:k1 | 2m:k2 2m:k3 2m+1:k2 2m+1:k3], k = channel pair.
    const Vi l01 = _mm256_unpacklo_epi32(P[0], P[1]), h01 = _mm256_unpackhi_epi32(P[0], P[1]);
    const Vi l23 = _mm256_unpacklo_epi32(P[2], P[3]), h23 = _mm256_unpackhi_epi32(P[2], P[3]);
    const Vi a = _mm256_unpacklo_epi32(l01, h01), b = _mm256_unpackhi_epi32(l01, h01);  // 0-3: k0|k2, k1|k3
    const Vi c = _mm256_unpacklo_epi32(l23, h23), d = _mm256_unpackhi_epi32(l23, h23);  // 4-7
    X[0] = _mm256_and_si256(_mm256_permute2x128_si256(a, c, 0x20), keep);
    X[1] = _mm256_and_si256(_mm256_permute2x128_si256(b, d, 0x20), keep);
    X[2] = _mm256_and_si256(_mm256_permute2x128_si256(a, c, 0x31), keep);
    X[3] = _mm256_and_si256(_mm256_permute2x128_si256(b, d, 0x31), keep);
}
// Layer 1's input vectors a plane gives a group of 8 samples: 4 int16 pairs.
constexpr int kPlaneVecs = 4;
#else
// The VNNI paths' layer 1 reads unsigned bytes: vpdpbusd multiplies unsigned by signed bytes
// and sums the four products into int32 without an intermediate saturation, so the signed
// features q in [-127, 127] go in as u = q + 128 in [1, 255] and each accumulator starts at
// -128 * sum_k w_k: sum_k u_k w_k - 128 sum_k w_k = sum_k q_k w_k, exactly (|each sum| < 2^31).
// Half the instructions of int16 pairs (vpdpwssd: two products each). AVX2 has no such form:
// vpmaddubsw saturates its pair sums at int16, which 2 * 255 * 127 passes.
// Rows packed two by two (P[m] = packs(row 2m, row 2m+1)) -> the plane's 2 words (lane s:
// features 4j..4j+3 of sample s as q + 128), lanes masked by keep to q = 0. The int16 rows are
// packed again to int8 with signed saturation (monotone) and clamped to -127 (the saturation
// is the clamp to 127), then q + 128 is q ^ 0x80 on a byte.
inline void words_of_rows(const Vi P[4], Vi keep, Vi* W) {
    // packs: [s0 c0-3, s1 c0-3, s2 c0-3, s3 c0-3 | s0 c4-7, ..., s3 c4-7] (a dword a sample),
    // samples 0-3 from P[0], P[1] and 4-7 from P[2], P[3].
    const Vi lo = _mm256_set1_epi8(-127), bias = _mm256_set1_epi8(static_cast<char>(0x80));
    const Vi a = _mm256_max_epi8(_mm256_packs_epi16(P[0], P[1]), lo);
    const Vi b = _mm256_max_epi8(_mm256_packs_epi16(P[2], P[3]), lo);
    W[0] = _mm256_xor_si256(_mm256_and_si256(_mm256_permute2x128_si256(a, b, 0x20), keep), bias);
    W[1] = _mm256_xor_si256(_mm256_and_si256(_mm256_permute2x128_si256(a, b, 0x31), keep), bias);
}
// Layer 1's input vectors a plane gives a group of 8 samples: 2 words.
constexpr int kPlaneVecs = 2;
#endif

// Rows packed two by two -> the plane's kPlaneVecs input vectors, lanes masked by keep.
inline void plane_vecs_of_rows(const Vi P[4], Vi keep, Vi* X) {
#if QTP_DOT != 0
    words_of_rows(P, keep, X);
#else
    pairs_of_rows(P, keep, X);
#endif
}

// The rows of a tiled or clamped plane at 8 samples (their taps computed) -> its input vectors.
template <bool FINITE>
inline void plane_pairs(const Plane8& plane, const Taps& c, Vf valid, Vf inv, Vi* X) {
    Vi P[4];
    for (int m = 0; m < 4; ++m)
        P[m] = _mm256_packs_epi32(quant_row<FINITE>(bilerp(plane, c, 2 * m), inv),
                                  quant_row<FINITE>(bilerp(plane, c, 2 * m + 1), inv));
    plane_vecs_of_rows(P, _mm256_castps_si256(valid), X);
}

// Rows already given as floats (the mlp entry point): features f + 24 s + 8 p of sample s.
inline void feature_pairs(const float* f, int p, Vf inv, Vi* X) {
    Vi P[4];
    for (int m = 0; m < 4; ++m)
        P[m] = _mm256_packs_epi32(quant_row<false>(_mm256_loadu_ps(f + (2 * m) * kIn + 8 * p), inv),
                                  quant_row<false>(_mm256_loadu_ps(f + (2 * m + 1) * kIn + 8 * p), inv));
    plane_vecs_of_rows(P, _mm256_set1_epi32(-1), X);
}

// ---------------------------------------------------------------- synthesized U (synth_fetch8)
// Eight pairs of adjacent floats, pair k at T + idx[k] (one unaligned 64-bit load each), split
// into the first and the second float of each pair, in lane order. The indices are read from
// memory as scalars (load ports), not extracted from a vector register (two shuffle-port
// operations an index); eight scalar loads instead of two 8-element gathers, which on Zen 3
// cost several times more for the same floats.
inline void load_pairs8(const float* T, const int32_t* idx, Vf& first, Vf& second) {
    __m128 p[4];
    for (int k = 0; k < 4; ++k)
        p[k] = _mm_loadh_pi(_mm_castsi128_ps(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(T + idx[2 * k]))),
                            reinterpret_cast<const __m64*>(T + idx[2 * k + 1]));
    // p = pairs (0, 1), (2, 3), (4, 5), (6, 7); x = [0 1 | 4 5], y = [2 3 | 6 7]: the even floats
    // of x and y, lane by lane, are the first floats of pairs 0-3 | 4-7, the odd floats the second.
    const Vf x = _mm256_insertf128_ps(_mm256_castps128_ps256(p[0]), p[2], 1);
    const Vf y = _mm256_insertf128_ps(_mm256_castps128_ps256(p[1]), p[3], 1);
    first = _mm256_shuffle_ps(x, y, _MM_SHUFFLE(2, 0, 2, 0));
    second = _mm256_shuffle_ps(x, y, _MM_SHUFFLE(3, 1, 3, 1));
}

inline Vf sinpi_v(Vf x) {
    const Vf r = _mm256_min_ps(_mm256_sub_ps(_mm256_set1_ps(1.0f), x), x);
    const Vf s = _mm256_mul_ps(r, r);
    Vf p = _mm256_set1_ps(-7.37043097615242e-3f);
    p = _mm256_add_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(8.214588463306427e-2f));
    p = _mm256_add_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(-0.5992645025253296f));
    p = _mm256_add_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(2.550163984298706f));
    p = _mm256_add_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(-5.167712688446045f));
    p = _mm256_add_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(3.1415927410125732f));
    return _mm256_mul_ps(p, r);
}

inline Vi hash_v(Vi ix, Vi iy, uint32_t lattice) {
    Vi h = _mm256_add_epi32(
        _mm256_add_epi32(_mm256_mullo_epi32(ix, _mm256_set1_epi32(static_cast<int>(0x9E3779B1u))),
                         _mm256_mullo_epi32(iy, _mm256_set1_epi32(static_cast<int>(0x85EBCA77u)))),
        _mm256_set1_epi32(static_cast<int>(lattice * 0xC2B2AE3Du)));
    h = _mm256_xor_si256(h, _mm256_srli_epi32(h, 16));
    h = _mm256_mullo_epi32(h, _mm256_set1_epi32(static_cast<int>(0x7FEB352Du)));
    h = _mm256_xor_si256(h, _mm256_srli_epi32(h, 15));
    h = _mm256_mullo_epi32(h, _mm256_set1_epi32(static_cast<int>(0x846CA68Bu)));
    return _mm256_xor_si256(h, _mm256_srli_epi32(h, 16));
}

// U's synthesized features of 8 samples at (u, v), in two parts so that a block can set up both
// groups' lattices before it fetches: lanes are samples for the tiling, the hash and the
// weights (synth_setup), channels for the blend and the look-up (synth_pairs).
struct SynthSetup {
    Taps c[2];                  // the two lattices' taps into the Gaussianized U
    alignas(32) float wa[8], wb[8], winv[8];
    alignas(32) int32_t idx[8][8];  // synth_index: per sample, each channel's pair index
    alignas(32) float t[8][8];      // and lerp weight
    Vf valid;
};

inline void synth_setup(const QtpModel& m, Vf u, Vf v, SynthSetup& S) {
    const Vf valid = _mm256_and_ps(finite_mask(u), finite_mask(v));
    u = _mm256_and_ps(u, valid);
    v = _mm256_and_ps(v, valid);
    const Vf lim = _mm256_set1_ps(16777216.0f), nlim = _mm256_set1_ps(-16777216.0f);
    const Vf scale = _mm256_set1_ps(m.synth_tile_scale), half = _mm256_set1_ps(0.5f);
    const Vf t0 = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(u, scale), nlim), lim);
    const Vf t1 = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(v, scale), nlim), lim);
    const Vf fu = _mm256_sub_ps(u, _mm256_floor_ps(u)), fv = _mm256_sub_ps(v, _mm256_floor_ps(v));
    const Vi mask = _mm256_set1_epi32(m.synth_mask);
    Vf w[2];
    for (int k = 0; k < 2; ++k) {
        const Vf a0 = k ? _mm256_add_ps(t0, half) : t0, a1 = k ? _mm256_add_ps(t1, half) : t1;
        const Vf c0 = _mm256_floor_ps(a0), c1 = _mm256_floor_ps(a1);
        w[k] = _mm256_mul_ps(sinpi_v(_mm256_sub_ps(a0, c0)), sinpi_v(_mm256_sub_ps(a1, c1)));
        const Vi j = _mm256_and_si256(hash_v(_mm256_cvttps_epi32(c0), _mm256_cvttps_epi32(c1), k), mask);
        alignas(32) int32_t jj[8];
        _mm256_store_si256(reinterpret_cast<Vi*>(jj), _mm256_slli_epi32(j, 1));
        Vf ox, oy;
        load_pairs8(m.synth_off, jj, ox, oy);
        taps_v(_mm256_add_ps(fu, ox), _mm256_add_ps(fv, oy), m.rows[0], m.cols[0], true, S.c[k]);
    }
    const Vf n2 = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(w[0], w[0]), _mm256_mul_ps(w[1], w[1])),
                                _mm256_set1_ps(1e-4f));
    _mm256_store_ps(S.wa, w[0]);
    _mm256_store_ps(S.wb, w[1]);
    _mm256_store_ps(S.winv, _mm256_div_ps(_mm256_set1_ps(1.0f), _mm256_sqrt_ps(n2)));
    S.valid = valid;
}

// First half of U's look-up for 8 samples: the blend of the two lattices and the position in
// the inverse LUTs (pair index and lerp weight per channel), kept in S. synth_span runs this for
// two groups before either's look-ups, so that the 16 samples' chains (texel loads, blend,
// index) overlap and the look-ups' loads are then all independent of each other.
inline void synth_index(const QtpModel& m, SynthSetup& S) {
    const Plane8 G = plane8(m.synth_g8, m.cols[0]);
    const int n = m.synth_lut_size;
    const Vf zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f), half = _mm256_set1_ps(0.5f);
    const Vf nf = _mm256_set1_ps(static_cast<float>(n)), last = _mm256_set1_ps(static_cast<float>(n - 1));
    const Vi chan = _mm256_mullo_epi32(_mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7), _mm256_set1_epi32(n + 1));
    for (int j = 0; j < 8; ++j) {
        const Vf ga = bilerp(G, S.c[0], j), gb = bilerp(G, S.c[1], j);
        Vf z = _mm256_add_ps(_mm256_mul_ps(_mm256_add_ps(_mm256_mul_ps(_mm256_broadcast_ss(&S.wa[j]), _mm256_sub_ps(ga, half)),
                                                         _mm256_mul_ps(_mm256_broadcast_ss(&S.wb[j]), _mm256_sub_ps(gb, half))),
                                           _mm256_broadcast_ss(&S.winv[j])), half);
        z = _mm256_min_ps(_mm256_max_ps(z, zero), one);
        const Vf x = _mm256_min_ps(_mm256_max_ps(_mm256_sub_ps(_mm256_mul_ps(z, nf), half), zero), last);
        const Vf xf = _mm256_floor_ps(x);
        _mm256_store_ps(S.t[j], _mm256_sub_ps(x, xf));
        _mm256_store_si256(reinterpret_cast<Vi*>(S.idx[j]), _mm256_add_epi32(_mm256_cvttps_epi32(xf), chan));
    }
}

// Second half: the look-ups and lerps of synth_index's positions, quantized, as U's 4 pair vectors.
template <bool FINITE>
inline void synth_pairs(const QtpModel& m, const SynthSetup& S, Vf inv_q, Vi* X) {
    const Vf one = _mm256_set1_ps(1.0f);
    Vi rows[2];
    Vi P[4];
    for (int j = 0; j < 8; ++j) {
        // Channel c's row of the padded table is lut[c] and lut[c][n - 1] again, so the two
        // entries a lerp reads, i and min(i + 1, n - 1), are adjacent: one 64-bit load.
        Vf l0, l1;
        load_pairs8(m.synth_lut1, S.idx[j], l0, l1);
        const Vf t = _mm256_load_ps(S.t[j]);
        const Vf f = _mm256_add_ps(_mm256_mul_ps(l0, _mm256_sub_ps(one, t)), _mm256_mul_ps(l1, t));
        rows[j & 1] = quant_row<FINITE>(f, inv_q);
        if (j & 1) P[j >> 1] = _mm256_packs_epi32(rows[0], rows[1]);
    }
    plane_vecs_of_rows(P, _mm256_castps_si256(S.valid), X);
}

// ---------------------------------------------------------------- the int8 MLP
// One int8 dot product of four per lane, accumulated: acc + sum_k x_k * w_k, x unsigned (hidden
// activations in [0, 127]), w signed. Exact in int32 on every path.
inline Vi dot4(Vi acc, Vi x, Vi w) {
#if QTP_DOT == 0
    // |pair| <= 2 * 127 * 127 = 32258: vpmaddubsw never saturates here.
    return _mm256_add_epi32(acc, _mm256_madd_epi16(_mm256_maddubs_epi16(x, w), _mm256_set1_epi16(1)));
#elif QTP_DOT == 1
    return _mm256_dpbusd_avx_epi32(acc, x, w);
#else
    return _mm256_dpbusd_epi32(acc, x, w);
#endif
}

// An empty asm that takes v in a register: it keeps each accumulator one serial chain in the
// order written (GCC otherwise reassociates the integer sums into trees whose partial sums it
// spills to the stack). "v", not "x": with AVX-512 any of the 32 vector registers ("x" is only
// the first 16, and GCC then moves the accumulators into them, a move per product).
template <class T>
inline void pin(T& v) { asm("" : "+v"(v)); }

// Layer 1: int16 pairs, both signed.
inline Vi dot2(Vi acc, Vi x, Vi w) {
#if QTP_DOT == 0
    return _mm256_add_epi32(acc, _mm256_madd_epi16(x, w));
#elif QTP_DOT == 1
    return _mm256_dpwssd_avx_epi32(acc, x, w);
#else
    return _mm256_dpwssd_epi32(acc, x, w);
#endif
}

inline Vf expm1_v(Vf y) {
    y = _mm256_min_ps(_mm256_max_ps(y, _mm256_set1_ps(-87.0f)), _mm256_set1_ps(88.0f));
    const Vf k = _mm256_round_ps(_mm256_mul_ps(y, _mm256_set1_ps(1.44269504f)), _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    Vf r = _mm256_sub_ps(y, _mm256_mul_ps(k, _mm256_set1_ps(0.693359375f)));
    r = _mm256_sub_ps(r, _mm256_mul_ps(k, _mm256_set1_ps(-2.12194440e-4f)));
    Vf p = _mm256_set1_ps(1.9875691500e-4f);
    p = _mm256_add_ps(_mm256_mul_ps(p, r), _mm256_set1_ps(1.3981999507e-3f));
    p = _mm256_add_ps(_mm256_mul_ps(p, r), _mm256_set1_ps(8.3334519073e-3f));
    p = _mm256_add_ps(_mm256_mul_ps(p, r), _mm256_set1_ps(4.1665795894e-2f));
    p = _mm256_add_ps(_mm256_mul_ps(p, r), _mm256_set1_ps(1.6666665459e-1f));
    p = _mm256_add_ps(_mm256_mul_ps(p, r), _mm256_set1_ps(5.0000001201e-1f));
    const Vf e = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(p, _mm256_mul_ps(r, r)), r), _mm256_set1_ps(1.0f));
    const Vi ki = _mm256_cvttps_epi32(k);   // k is integral already
    const Vf scale = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(ki, _mm256_set1_epi32(127)), 23));
    return _mm256_sub_ps(_mm256_mul_ps(e, scale), _mm256_set1_ps(1.0f));
}

template <int OUT_SPACE>
inline Vf decode_v(Vf y) {
    if (OUT_SPACE == 1) return expm1_v(y);
    if (OUT_SPACE == 2) return _mm256_mul_ps(y, y);
    return y;
}

// The MLP's vector width, the layers below written once against it: V256, 8 samples a vector
// (every path), and on path 3 V512, 16 (after fetch16). Lane for lane the same operations.
struct V256 {
    using I = __m256i;
    using F = __m256;
    static constexpr int kLanes = 8;
    static I load(const I* p) { return _mm256_load_si256(p); }
    static void store(I* p, I v) { _mm256_store_si256(p, v); }
    static I set1(int32_t x) { return _mm256_set1_epi32(x); }
    static I zero() { return _mm256_setzero_si256(); }
    static F set1f(float x) { return _mm256_set1_ps(x); }
    static F mulf(F a, F b) { return _mm256_mul_ps(a, b); }
    static I madd4(I acc, I x, I w) { return dot4(acc, x, w); }
    static I madd2(I acc, I x, I w) { return dot2(acc, x, w); }
    static I bxor(I a, I b) { return _mm256_xor_si256(a, b); }
    static int32_t first(I a) { return _mm256_extract_epi32(a, 0); }
    // rint(float(acc) * deq (half-rounded: HALF) * inv), t clamped to cap first unless BOUNDED.
    template <bool HALF, bool BOUNDED>
    static I rescale(I acc, F deq, F inv, F cap) {
        F y = _mm256_mul_ps(_mm256_cvtepi32_ps(acc), deq);
        if (HALF) y = _mm256_cvtph_ps(_mm256_cvtps_ph(y, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
        const F t = _mm256_mul_ps(y, inv);
        return _mm256_cvtps_epi32(BOUNDED ? t : _mm256_min_ps(t, cap));
    }
    static I packs32(I a, I b) { return _mm256_packs_epi32(a, b); }
    static I packus16(I a, I b) { return _mm256_packus_epi16(a, b); }
    static I min127_u8(I b) { return _mm256_min_epu8(b, _mm256_set1_epi8(127)); }
    static I clamp16(I p, int qmax) {
        return _mm256_min_epi16(_mm256_max_epi16(p, zero()), _mm256_set1_epi16(static_cast<int16_t>(qmax)));
    }
    // The byte shuffle `order` in every 128-bit lane.
    static I shuffle_lanes(I b, const int8_t (&order)[16]) {
        return _mm256_shuffle_epi8(b, _mm256_broadcastsi128_si256(_mm_loadu_si128(reinterpret_cast<const __m128i*>(order))));
    }
    // max(acc, 0) * deq as float.
    static F relu_deq(I acc, float deq) { return _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_max_epi32(acc, zero())), set1f(deq)); }
    template <int OUT_SPACE>
    static void decode_store(float* rgb, F r, F g, F b) {
        store_rgb(rgb, decode_v<OUT_SPACE>(r), decode_v<OUT_SPACE>(g), decode_v<OUT_SPACE>(b));
    }
};

#if QTP_DOT == 3
struct V512 {
    using I = __m512i;
    using F = __m512;
    static constexpr int kLanes = 16;
    static I load(const I* p) { return _mm512_load_si512(p); }
    static void store(I* p, I v) { _mm512_store_si512(p, v); }
    static I set1(int32_t x) { return _mm512_set1_epi32(x); }
    static I zero() { return _mm512_setzero_si512(); }
    static F set1f(float x) { return _mm512_set1_ps(x); }
    static F mulf(F a, F b) { return _mm512_mul_ps(a, b); }
    static I madd4(I acc, I x, I w) { return _mm512_dpbusd_epi32(acc, x, w); }
    static I madd2(I acc, I x, I w) { return _mm512_dpwssd_epi32(acc, x, w); }
    static I bxor(I a, I b) { return _mm512_xor_si512(a, b); }
    static int32_t first(I a) { return _mm_cvtsi128_si32(_mm512_castsi512_si128(a)); }
    template <bool HALF, bool BOUNDED>
    static I rescale(I acc, F deq, F inv, F cap) {
        F y = _mm512_mul_ps(_mm512_cvtepi32_ps(acc), deq);
        if (HALF) y = _mm512_cvtph_ps(_mm512_cvtps_ph(y, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
        const F t = _mm512_mul_ps(y, inv);
        return _mm512_cvtps_epi32(BOUNDED ? t : _mm512_min_ps(t, cap));
    }
    static I packs32(I a, I b) { return _mm512_packs_epi32(a, b); }
    static I packus16(I a, I b) { return _mm512_packus_epi16(a, b); }
    static I min127_u8(I b) { return _mm512_min_epu8(b, _mm512_set1_epi8(127)); }
    static I clamp16(I p, int qmax) {
        return _mm512_min_epi16(_mm512_max_epi16(p, zero()), _mm512_set1_epi16(static_cast<int16_t>(qmax)));
    }
    static I shuffle_lanes(I b, const int8_t (&order)[16]) {
        return _mm512_shuffle_epi8(b, _mm512_broadcast_i32x4(_mm_loadu_si128(reinterpret_cast<const __m128i*>(order))));
    }
    static F relu_deq(I acc, float deq) { return _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_max_epi32(acc, zero())), set1f(deq)); }
    // Samples 0-7 of the group, then 8-15, each decoded and stored as path 2 stores its groups.
    static Vf half(F v, int k) {
        return k ? _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(v), 1)) : _mm512_castps512_ps256(v);
    }
    template <int OUT_SPACE>
    static void decode_store(float* rgb, F r, F g, F b) {
        for (int k = 0; k < 2; ++k)
            V256::decode_store<OUT_SPACE>(rgb + 24 * k, half(r, k), half(g, k), half(b, k));
    }
};
#endif

// Four accumulators of one group (outputs 4j..4j+3) -> the group's activation word vector.
// BOUNDED (the loader's requant_bounded: every |t| < 2^30, so rint(t) fits an int32): round
// first and clamp to 127 once, on the packed bytes (one vpminub for 32 values instead of a
// vminps per 8); rint is monotone, so min(rint(t), 127) = rint(min(t, 127)). Otherwise clamp
// each t before rounding, where a t past 2^31 would round to the integer indefinite.
// deq: the four outputs' dequantization factors (deq[k] for output 4j + k). Packs, unsigned
// packs and byte shuffles work within 128-bit lanes, so the transpose is the same on zmm.
template <class V, bool HALF, bool BOUNDED>
inline typename V::I requant4(const typename V::I acc[4], const typename V::F deq[4], typename V::F inv) {
    // packus: [o0 s0-3, o1 s0-3, o2 s0-3, o3 s0-3] in each 128-bit lane (samples 4l..4l+3);
    // the shuffle makes dword s = (o0, o1, o2, o3) of sample s.
    static const int8_t order[16] = {0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15};
    const typename V::F cap = V::set1f(127.0f);
    typename V::I q[4];
    for (int k = 0; k < 4; ++k) q[k] = V::template rescale<HALF, BOUNDED>(acc[k], deq[k], inv, cap);
    typename V::I b = V::packus16(V::packs32(q[0], q[1]), V::packs32(q[2], q[3]));
    if (BOUNDED) b = V::min127_u8(b);
    return V::shuffle_lanes(b, order);
}

// The same four accumulators -> two int16-pair vectors (the wide output-layer input): dword s
// of out[0] is (o0, o1) of sample s, of out[1] (o2, o3). The int32 values are packed to int16
// with signed saturation first (monotone, and qmax <= 2047 lies inside int16), then
// q = min(max(q, 0), qmax) on 16 values at once: the max is the ReLU (a negative accumulator
// gives t <= 0), and the min after rounding is the clamp whenever rint(t) fits an int32
// (BOUNDED; otherwise t is clamped to qmax before it is rounded).
template <class V, bool HALF, bool BOUNDED>
inline void requant4_wide(const typename V::I acc[4], const typename V::F deq[4], typename V::F inv, int qmax,
                          typename V::I out[2]) {
    // packs: [o0 s0-3, o1 s0-3] in each 128-bit lane; the shuffle makes dword s = (o0, o1) of s.
    static const int8_t order[16] = {0, 1, 8, 9, 2, 3, 10, 11, 4, 5, 12, 13, 6, 7, 14, 15};
    const typename V::F cap = V::set1f(static_cast<float>(qmax));
    typename V::I q[4];
    for (int k = 0; k < 4; ++k) q[k] = V::template rescale<HALF, BOUNDED>(acc[k], deq[k], inv, cap);
    for (int k = 0; k < 2; ++k) out[k] = V::shuffle_lanes(V::clamp16(V::packs32(q[2 * k], q[2 * k + 1]), qmax), order);
}

// Groups of 8 samples whose MLPs run together, every weight broadcast serving all of them: two
// where 16 vector registers must hold the 4 x G accumulator chains and the G activation
// words; with AVX-512's 32 registers, four from width 32 on (the 16 chains keep
// two VNNI instructions a cycle busy through their 5-cycle latency, and halve the broadcasts
// per product and the layer boundaries per sample; at width 16, whose layers are a few
// products long, the wider step measured slower).
#if QTP_DOT == 3
// zmm groups of 16 samples whose MLPs run together (mlp_step512): 16 accumulator chains, for
// two vpdpbusd a cycle through their 4-5 cycles of latency. At width 16, two groups measured
// the same as four (Zen 5, 2026-12-25), so every width takes four.
template <int H>
constexpr int zgroups_for() { return 4; }
#endif

template <int H>
constexpr int groups_for() {
#if QTP_DOT == 3
    return 2 * zgroups_for<H>();   // ymm groups of the zmm step: two a zmm group
#else
    return QTP_DOT == 2 && H >= 32 ? 4 : 2;
#endif
}

// A layer of H outputs over IN words per group (x[grp][w]), for G groups of V::kLanes samples:
// layer 1 (PAIRS, int16) or hidden. Its outputs as the next layer's words y[grp][o4] (H/4 of
// them), or, WIDE (the output layer's wide input), as int16 pairs y[grp][2 o4], y[grp][2 o4 + 1]
// (H/2 of them) clamped to qmax. Every weight broadcast serves all G groups.
// deq_row: each output's dequantization factor (deq_row[o], H of them).
// bias: each output's accumulator start (VNNI layer 1's offset correction), or null for 0.
template <class V, int H, int IN, bool PAIRS, bool HALF, bool BOUNDED, int G, bool WIDE = false, int YW = 16>
inline void layer(const int32_t* W, const typename V::I (*x)[16], typename V::I (*y)[YW], const float* deq_row,
                  float inv_s, const int32_t* bias = nullptr, int qmax = 127) {
    using I = typename V::I;
    const typename V::F inv = V::set1f(inv_s);
    static_assert(YW >= (WIDE ? H / 2 : H / 4), "room for the layer's output words");
    for (int o4 = 0; o4 < H / 4; ++o4) {
        I a[G][4];
        for (int grp = 0; grp < G; ++grp)
            for (int k = 0; k < 4; ++k) a[grp][k] = bias ? V::set1(bias[4 * o4 + k]) : V::zero();
        const int32_t* w = W + 4 * o4 * IN;
#pragma GCC unroll 16
        for (int g = 0; g < IN; ++g) {
            I xs[G];
            for (int grp = 0; grp < G; ++grp) xs[grp] = V::load(&x[grp][g]);
            for (int k = 0; k < 4; ++k) {
                const I wk = V::set1(w[k * IN + g]);
                for (int grp = 0; grp < G; ++grp) {
                    a[grp][k] = PAIRS ? V::madd2(a[grp][k], xs[grp], wk) : V::madd4(a[grp][k], xs[grp], wk);
                    pin(a[grp][k]);
                }
            }
        }
        const typename V::F deq[4] = {V::set1f(deq_row[4 * o4]), V::set1f(deq_row[4 * o4 + 1]),
                                      V::set1f(deq_row[4 * o4 + 2]), V::set1f(deq_row[4 * o4 + 3])};
        for (int grp = 0; grp < G; ++grp) {
            if (WIDE) {
                I w2[2];
                requant4_wide<V, HALF, BOUNDED>(a[grp], deq, inv, qmax, w2);
                V::store(&y[grp][2 * o4], w2[0]);
                V::store(&y[grp][2 * o4 + 1], w2[1]);
            } else {
                V::store(&y[grp][o4], requant4<V, HALF, BOUNDED>(a[grp], deq, inv));
            }
        }
    }
}

// The output layer: 3 outputs of G groups, decoded, stored as RGB of V::kLanes G samples. IN
// words of four uint8 activations (dot4), or, PAIRS, IN words of two int16 ones (dot2: the
// wide input).
template <class V, int IN, int OUT_SPACE, int G, bool PAIRS = false, int XW = 16>
inline void output_layer(const int32_t* W, const typename V::I (*x)[XW], const float* deq_row, float* rgb) {
    using I = typename V::I;
    I a[G][3];
    for (int grp = 0; grp < G; ++grp)
        for (int k = 0; k < 3; ++k) a[grp][k] = V::zero();
#pragma GCC unroll 16
    for (int g = 0; g < IN; ++g) {
        I xs[G];
        for (int grp = 0; grp < G; ++grp) xs[grp] = V::load(&x[grp][g]);
        for (int k = 0; k < 3; ++k) {
            const I wk = V::set1(W[k * IN + g]);
            for (int grp = 0; grp < G; ++grp) {
                a[grp][k] = PAIRS ? V::madd2(a[grp][k], xs[grp], wk) : V::madd4(a[grp][k], xs[grp], wk);
                pin(a[grp][k]);
            }
        }
    }
    for (int grp = 0; grp < G; ++grp)
        V::template decode_store<OUT_SPACE>(rgb + 3 * V::kLanes * grp, V::relu_deq(a[grp][0], deq_row[0]),
                                            V::relu_deq(a[grp][1], deq_row[1]), V::relu_deq(a[grp][2], deq_row[2]));
}

// ---------------------------------------------------------------- one block of 16 samples
// Where a block's inputs come from: features [16][24], or uv, h2, d2 [16][2] (pointing at the
// block's first sample, whole blocks: the caller pads).
struct BlockIn {
    const float *uv, *h2, *d2, *features;
    const Vi* upairs;   // synthesized U: both groups' 4 pair vectors, computed already (or null)
};

// Layer 1's inputs of a block of 16 samples (two groups): x1[0], x1[1].
template <bool FINITE>
void fetch16(const FastModel& F, const BlockIn& in, Vi (*x1)[16]) {
    const QtpModel& m = *F.m;
    const Vf inv0 = _mm256_set1_ps(m.inv_s_in[0]);
    if (in.features) {
        for (int grp = 0; grp < 2; ++grp)
            for (int p = 0; p < 3; ++p) feature_pairs(in.features + 8 * grp * kIn, p, inv0, x1[grp] + kPlaneVecs * p);
    } else {
        // Every plane's taps for both groups first, then the fetches: the loads of six
        // independent (plane, group) fetches are in flight together instead of one after the
        // other behind their address arithmetic.
        Taps t[2][3];
        Vf valid[2][3];
        const bool synth = in.upairs != nullptr;
        for (int grp = 0; grp < 2; ++grp) {
            const int s = 8 * grp;
            Vf h0, h1, d0, d1;
            deinterleave2(in.h2 + 2 * s, h0, h1);
            deinterleave2(in.d2 + 2 * s, d0, d1);
            valid[grp][0] = taps_v(h0, h1, m.rows[1], m.cols[1], false, t[grp][0]);
            valid[grp][2] = taps_v(d0, d1, m.rows[2], m.cols[2], false, t[grp][2]);
            if (!synth) {
                Vf u0, u1;
                deinterleave2(in.uv + 2 * s, u0, u1);
                valid[grp][1] = taps_v(u0, u1, m.rows[0], m.cols[0], true, t[grp][1]);
            }
        }
        for (int grp = 0; grp < 2; ++grp) {
            Vi* X = x1[grp];
            plane_pairs<FINITE>(plane8(m.plane8[1], m.cols[1]), t[grp][0], valid[grp][0], inv0, X);
            if (synth) {
                for (int k = 0; k < kPlaneVecs; ++k) X[kPlaneVecs + k] = _mm256_load_si256(in.upairs + 4 * grp + k);
            } else {
                plane_pairs<FINITE>(plane8(m.plane8[0], m.cols[0]), t[grp][1], valid[grp][1], inv0, X + kPlaneVecs);
            }
            plane_pairs<FINITE>(plane8(m.plane8[2], m.cols[2]), t[grp][2], valid[grp][2], inv0, X + 2 * kPlaneVecs);
        }
    }
}

// The MLP of G groups (layer 1's inputs x1[grp]: 12 pair vectors, or on VNNI 6 words) -> RGB of
// their 8 G samples.
template <int H, bool HALF, int OUT_SPACE, bool BOUNDED, int G>
void mlp_step(const FastModel& F, Vi (*x1)[16], float* rgb) {
    const QtpModel& m = *F.m;
    alignas(32) Vi ya[G][16], yb[G][16];
#if QTP_DOT == 0
    layer<V256, H, kIn / 2, true, HALF, BOUNDED, G>(F.w1, x1, ya, m.deq[0], m.inv_s_in[1]);
#else
    layer<V256, H, kIn / 4, false, HALF, BOUNDED, G>(F.wl[0], x1, ya, m.deq[0], m.inv_s_in[1], F.b1);
#endif
    layer<V256, H, H / 4, false, HALF, BOUNDED, G>(F.wl[1], ya, yb, m.deq[1], m.inv_s_in[2]);
    if (m.out_qmax > 127) {   // the wide output-layer input: int16 pairs
        constexpr int XW = H / 2 > 16 ? H / 2 : 16;
        alignas(32) Vi yw[G][XW];
        layer<V256, H, H / 4, false, HALF, BOUNDED, G, true, XW>(F.wl[2], yb, yw, m.deq[2], m.inv_s_in[3], nullptr,
                                                                 m.out_qmax);
        output_layer<V256, H / 2, OUT_SPACE, G, true, XW>(F.w4p, yw, m.deq[3], rgb);
        return;
    }
    layer<V256, H, H / 4, false, HALF, BOUNDED, G>(F.wl[2], yb, ya, m.deq[2], m.inv_s_in[3]);
    output_layer<V256, H / 4, OUT_SPACE, G>(F.wl[3], ya, m.deq[3], rgb);
}

#if QTP_DOT == 3
// ---------------------------------------------------------------- the MLP on zmm (path 3)
// mlp_step on V512: zmm group g is ymm groups 2g (lanes 0-7) and 2g + 1 (lanes 8-15), so lane s
// is sample 16 g + s.
using Zi = __m512i;

template <int H, bool HALF, int OUT_SPACE, bool BOUNDED, int G>
void mlp_step512(const FastModel& F, Vi (*x1)[16], float* rgb) {
    const QtpModel& m = *F.m;
    alignas(64) Zi z1[G][16], ya[G][16], yb[G][16];
    for (int grp = 0; grp < G; ++grp)
        for (int w = 0; w < kIn / 4; ++w)
            z1[grp][w] = _mm512_inserti64x4(_mm512_castsi256_si512(x1[2 * grp][w]), x1[2 * grp + 1][w], 1);
    layer<V512, H, kIn / 4, false, HALF, BOUNDED, G>(F.wl[0], z1, ya, m.deq[0], m.inv_s_in[1], F.b1);
    layer<V512, H, H / 4, false, HALF, BOUNDED, G>(F.wl[1], ya, yb, m.deq[1], m.inv_s_in[2]);
    if (m.out_qmax > 127) {   // the wide output-layer input: int16 pairs
        constexpr int XW = H / 2 > 16 ? H / 2 : 16;
        alignas(64) Zi yw[G][XW];
        layer<V512, H, H / 4, false, HALF, BOUNDED, G, true, XW>(F.wl[2], yb, yw, m.deq[2], m.inv_s_in[3], nullptr,
                                                                 m.out_qmax);
        output_layer<V512, H / 2, OUT_SPACE, G, true, XW>(F.w4p, yw, m.deq[3], rgb);
        return;
    }
    layer<V512, H, H / 4, false, HALF, BOUNDED, G>(F.wl[2], yb, ya, m.deq[2], m.inv_s_in[3]);
    output_layer<V512, H / 4, OUT_SPACE, G>(F.wl[3], ya, m.deq[3], rgb);
}
#endif

// The network inputs alone (qtp_dir_inputs' tail), h2, d2 of all 16 samples of n <= 16
// directions: a short block goes through a zero-padded copy (zero directions are the pole).
inline void dir_block_n(const float* wo, const float* wi, int n, int lift, float* h2, float* d2) {
    alignas(32) float pad[2][3 * kBlock];
    if (n < kBlock) {
        std::memset(pad, 0, sizeof(pad));
        std::memcpy(pad[0], wo, sizeof(float) * 3 * n);
        std::memcpy(pad[1], wi, sizeof(float) * 3 * n);
        wo = pad[0];
        wi = pad[1];
    }
    dirs_n<2>(wo, wi, lift, h2, d2);
}

// Synthesized U's pair vectors of `groups` groups of 8 samples (uv [8 groups][2], whole groups),
// two groups at a time in stages (both groups' taps, then both groups' blends and LUT
// positions, then the look-ups): run for a whole span before its blocks' MLPs, the span's
// look-ups, which miss the L1 and often the L2 (the Gaussianized plane and the LUTs together
// exceed it), are in flight together instead of one block's at a time behind its MLP.
template <bool FINITE>
inline void synth_span(const QtpModel& m, const float* uv, int groups, Vi (*X)[4]) {
    const Vf inv0 = _mm256_set1_ps(m.inv_s_in[0]);
    for (int g = 0; g < groups; g += 2) {
        SynthSetup S[2];
        for (int k = 0; k < 2; ++k) {
            Vf u0, u1;
            deinterleave2(uv + 16 * (g + k), u0, u1);
            synth_setup(m, u0, u1, S[k]);
        }
        for (int k = 0; k < 2; ++k) synth_index(m, S[k]);
        for (int k = 0; k < 2; ++k) synth_pairs<FINITE>(m, S[k], inv0, X[g + k]);
    }
}

// Samples [b, e) of a batch, kSpan at a time. Directions are mapped for a whole span first
// (into h2, d2 on the stack), 32 at a time (dirs_n<4>: four independent chains of divisions,
// square roots and polynomials, which one at a time would leave the divider and the window
// idle); the plane fetches of the span's blocks then find their coordinates ready. A short
// last block goes through zero-padded copies (zero directions are the pole).
constexpr int kSpan = 128;

// Samples [b, e) of a [n][k] float array (null: none) into the cache, a line at a time.
inline void prefetch_span(const float* p, int k, int64_t b, int64_t e) {
    if (!p || b >= e) return;
    const char* lo = reinterpret_cast<const char*>(p + k * b);
    const char* hi = reinterpret_cast<const char*>(p + k * e);
    for (const char* q = lo; q < hi; q += 64) _mm_prefetch(q, _MM_HINT_T0);
}

template <int H, bool HALF, int OUT_SPACE, bool FINITE>
void range(const FastModel& F, const BatchIn& in, int64_t b, int64_t e, float* rgb) {
    constexpr int G = groups_for<H>(), kStep = 8 * G;   // samples per MLP step
    static_assert(kSpan % kStep == 0 && kStep % kBlock == 0, "a span is whole MLP steps of whole blocks");
    alignas(32) float span_h2[2 * kSpan], span_d2[2 * kSpan];
    alignas(32) Vi span_u[kSpan / 8][4];
    alignas(32) float uv_pad[2 * kBlock];
    const bool synth = F.m->synth_g != nullptr && !in.features;
    for (int64_t s0 = b; s0 < e; s0 += kSpan) {
        const int64_t s1 = s0 + kSpan < e ? s0 + kSpan : e;
        // The next span's inputs into the cache while this one computes: the batch's arrays
        // stream from memory, and a span's first loads otherwise wait for them.
        const int64_t n1 = s1 + kSpan < e ? s1 + kSpan : e;
        prefetch_span(in.uv, 2, s1, n1);
        prefetch_span(in.wo, 3, s1, n1);
        prefetch_span(in.wi, 3, s1, n1);
        prefetch_span(in.h2, 2, s1, n1);
        prefetch_span(in.d2, 2, s1, n1);
        // Whole MLP steps: a short last one is zero-padded (zero directions are the pole).
        const int64_t r1 = s0 + (s1 - s0 + kStep - 1) / kStep * kStep;
        auto short_n = [s1](int64_t i) { return static_cast<int>(s1 - i < 0 ? 0 : (s1 - i < kBlock ? s1 - i : kBlock)); };
        if (in.wo) {
            int64_t i = s0;
            for (; i + 32 <= s1; i += 32)
#if QTP_DOT == 3
                zdirs_n<2>(in.wo + 3 * i, in.wi + 3 * i, F.lift, span_h2 + 2 * (i - s0), span_d2 + 2 * (i - s0));
#else
                dirs_n<4>(in.wo + 3 * i, in.wi + 3 * i, F.lift, span_h2 + 2 * (i - s0), span_d2 + 2 * (i - s0));
#endif
            for (; i < r1; i += kBlock)
                dir_block_n(in.wo + 3 * i, in.wi + 3 * i, short_n(i), F.lift, span_h2 + 2 * (i - s0),
                            span_d2 + 2 * (i - s0));
        }
        if (synth) {
            const int64_t whole = s0 + (s1 - s0) / kBlock * kBlock;
            const int g = static_cast<int>(whole - s0) / 8;
            synth_span<FINITE>(*F.m, in.uv + 2 * s0, g, span_u);
            for (int64_t i = whole; i < r1; i += kBlock) {   // the short or absent blocks: zero-padded uv
                std::memset(uv_pad, 0, sizeof(uv_pad));
                std::memcpy(uv_pad, in.uv + 2 * i, sizeof(float) * 2 * short_n(i));
                synth_span<FINITE>(*F.m, uv_pad, 2, span_u + (i - s0) / 8);
            }
        }
        for (int64_t i = s0; i < r1; i += kStep) {
            const int n = static_cast<int>(s1 - i < kStep ? s1 - i : kStep);
            alignas(32) float pad[3][2 * kStep];
            alignas(32) float fpad[kIn * kStep];
            alignas(32) float out[3 * kStep];
            const float *uv = in.uv ? in.uv + 2 * i : nullptr, *h2 = in.h2 ? in.h2 + 2 * i : nullptr;
            const float *d2 = in.d2 ? in.d2 + 2 * i : nullptr;
            const float* ft = in.features ? in.features + static_cast<int64_t>(kIn) * i : nullptr;
            if (n < kStep) {   // a short last step: its inputs through zero-padded copies
                std::memset(pad, 0, sizeof(pad));
                std::memset(fpad, 0, sizeof(fpad));
                auto copy = [&](const float*& p, int k, float* dst) {
                    if (!p) return;
                    std::memcpy(dst, p, sizeof(float) * k * n);
                    p = dst;
                };
                copy(uv, 2, pad[0]);
                copy(h2, 2, pad[1]);
                copy(d2, 2, pad[2]);
                copy(ft, kIn, fpad);
            }
            alignas(32) Vi x1[G][16];
            for (int k = 0; k < kStep; k += kBlock) {
                BlockIn bi{uv ? uv + 2 * k : nullptr, h2 ? h2 + 2 * k : nullptr, d2 ? d2 + 2 * k : nullptr,
                           ft ? ft + kIn * k : nullptr, nullptr};
                if (in.wo) {   // whole padded blocks already
                    bi.h2 = span_h2 + 2 * (i + k - s0);
                    bi.d2 = span_d2 + 2 * (i + k - s0);
                }
                if (synth) bi.upairs = span_u[(i + k - s0) / 8];
                fetch16<FINITE>(F, bi, x1 + k / 8);
            }
#if QTP_DOT == 3
            auto step = mlp_step512<H, HALF, OUT_SPACE, FINITE, G / 2>;
#else
            auto step = mlp_step<H, HALF, OUT_SPACE, FINITE, G>;
#endif
            if (n == kStep) {
                step(F, x1, rgb + 3 * i);
            } else {
                step(F, x1, out);
                std::memcpy(rgb + 3 * i, out, sizeof(float) * 3 * n);
            }
        }
    }
}

template <int H, bool HALF, int OUT_SPACE>
RangeFn range_fn_finite(bool finite) {
    return finite ? range<H, HALF, OUT_SPACE, true> : range<H, HALF, OUT_SPACE, false>;
}

template <int H, bool HALF>
RangeFn range_fn_space(int out_space, bool finite) {
    if (out_space == 1) return range_fn_finite<H, HALF, 1>(finite);
    if (out_space == 2) return range_fn_finite<H, HALF, 2>(finite);
    return range_fn_finite<H, HALF, 0>(finite);
}

template <int H>
RangeFn range_fn_width(int half, int out_space, bool finite) {
    return half ? range_fn_space<H, true>(out_space, finite) : range_fn_space<H, false>(out_space, finite);
}

// The specialized range function: width, dequant, output space and whether the model is tame
// (FINITE: every table finite and bounded, so the features' finite check is skipped, and every
// requantized value within int32, so the clamp to 127 comes after the packs; qtp_cpu.cpp's
// flags and requant_bounded) are compile-time constants in it.
RangeFn range_fn(int hidden, int half, int out_space, bool finite) {
    switch (hidden) {
        case 16: return range_fn_width<16>(half, out_space, finite);
        case 32: return range_fn_width<32>(half, out_space, finite);
        case 64: return range_fn_width<64>(half, out_space, finite);
        default: return nullptr;
    }
}


// ---------------------------------------------------------------- the roofline's micro-benchmark
// Independent chains of the throughput loop: AVX2's accumulator chain is one vpaddd (1 cycle),
// so 6 keep its multiplies busy; a VNNI instruction is a chain of its own latency.
#if QTP_DOT == 0
constexpr int kDotChains = 6;
#else
constexpr int kDotChains = 12;
#endif

// `iters` rounds of the dot steps the kernel issues, on register operands: KIND 0 the hidden
// layers' step (dot4: 32 int8 MACs per 256-bit step), KIND 1 layer 1's (dot2: 16 MACs).
// Independent: kDotChains accumulators whose products do not depend on them (the step's
// throughput, the roofline); dependent: one accumulator that is also the next step's
// activation operand (the step's latency). AVX2's loops are written in assembly so that the compiler can neither share
// the products between chains nor spill the accumulators; the VNNI forms are one instruction
// and go through their intrinsics.
#if QTP_DOT != 0
// The VNNI paths' steps, on the MLP's vector width (ymm, or zmm on path 3: 64 and 32 MACs). One
// instruction that accumulates in place, so each chain is bound by its latency (4-5 cycles
// here): 12 chains, enough for two such instructions a cycle.
#if QTP_DOT == 3
using VMlp = V512;
#else
using VMlp = V256;
#endif

// KIND 3: the throughput loop of KIND 0 with 8 independent fp32 multiplies beside each 12
// steps (on the same vector width: the requantization's and the lerps' multiplies), so that
// its rate against KIND 0's says whether the two share their pipes (on AMD Zen 5 they do:
// vpdpbusd and vmulps issue on the same two). Steps done: 12 an iteration, as KIND 0. The
// AVX-512 paths only (qtp_dot_bench): 23 live vectors.
template <class V>
inline int64_t vnni_steps_with_mul(int64_t iters) {
    using I = typename V::I;
    using F = typename V::F;
    I x = V::set1(0x01020304), w = V::set1(0x05060708);
    I a0 = V::set1(1), a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0, c6 = a0, c7 = a0, c8 = a0, c9 = a0, c10 = a0,
      c11 = a0;
    const F m = V::set1f(1.0000001f);
    F f0 = V::set1f(1.0f), f1 = f0, f2 = f0, f3 = f0, f4 = f0, f5 = f0, f6 = f0, f7 = f0;
    for (int64_t i = 0; i < iters; ++i) {
#define QTP_STEP(c) c = V::madd4(c, x, w)
#define QTP_MUL(f) f = V::mulf(f, m)
        QTP_STEP(a0); QTP_MUL(f0); QTP_STEP(a1); QTP_STEP(a2); QTP_MUL(f1); QTP_STEP(a3);
        QTP_STEP(a4); QTP_MUL(f2); QTP_STEP(a5); QTP_MUL(f3); QTP_STEP(c6); QTP_STEP(c7); QTP_MUL(f4);
        QTP_STEP(c8); QTP_STEP(c9); QTP_MUL(f5); QTP_STEP(c10); QTP_MUL(f6); QTP_STEP(c11); QTP_MUL(f7);
#undef QTP_MUL
#undef QTP_STEP
        asm("" : "+v"(a0), "+v"(a1), "+v"(a2), "+v"(a3), "+v"(a4), "+v"(a5), "+v"(c6), "+v"(c7),
            "+v"(c8), "+v"(c9), "+v"(c10), "+v"(c11), "+v"(x));
        asm("" : "+v"(f0), "+v"(f1), "+v"(f2), "+v"(f3), "+v"(f4), "+v"(f5), "+v"(f6), "+v"(f7));
    }
    const I s = V::bxor(V::bxor(V::bxor(a0, a1), V::bxor(a2, a3)), V::bxor(V::bxor(a4, a5), V::bxor(c6, c7)));
    const F p = V::mulf(V::mulf(V::mulf(f0, f1), V::mulf(f2, f3)), V::mulf(V::mulf(f4, f5), V::mulf(f6, f7)));
    int32_t bits;
    std::memcpy(&bits, &p, sizeof(bits));
    return V::first(V::bxor(s, V::bxor(V::bxor(c8, c9), V::bxor(c10, c11)))) ^ bits;
}

template <class V, int KIND>
inline int64_t vnni_steps(int64_t iters, bool dependent) {
    using I = typename V::I;
    I x = V::set1(0x01020304), w = V::set1(0x05060708);
    I a0 = V::set1(1);
    if (dependent) {
        for (int64_t i = 0; i < iters; ++i) {
            a0 = KIND == 0 ? V::madd4(a0, a0, w) : V::madd2(a0, a0, w);
            pin(a0);
        }
        return V::first(a0);
    }
    // Twelve named accumulators (an array would live on the stack).
    I a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0, c6 = a0, c7 = a0, c8 = a0, c9 = a0, c10 = a0, c11 = a0;
    static_assert(kDotChains == 12, "the loop below runs 12 chains");
    for (int64_t i = 0; i < iters; ++i) {
#define QTP_STEP(c) c = KIND == 0 ? V::madd4(c, x, w) : V::madd2(c, x, w)
        QTP_STEP(a0); QTP_STEP(a1); QTP_STEP(a2); QTP_STEP(a3); QTP_STEP(a4); QTP_STEP(a5);
        QTP_STEP(c6); QTP_STEP(c7); QTP_STEP(c8); QTP_STEP(c9); QTP_STEP(c10); QTP_STEP(c11);
#undef QTP_STEP
        asm("" : "+v"(a0), "+v"(a1), "+v"(a2), "+v"(a3), "+v"(a4), "+v"(a5), "+v"(c6), "+v"(c7),
            "+v"(c8), "+v"(c9), "+v"(c10), "+v"(c11), "+v"(x));
    }
    const I s = V::bxor(V::bxor(V::bxor(a0, a1), V::bxor(a2, a3)), V::bxor(V::bxor(a4, a5), V::bxor(c6, c7)));
    return V::first(V::bxor(s, V::bxor(V::bxor(c8, c9), V::bxor(c10, c11))));
}
#endif

template <int KIND>
inline int64_t dot_steps(int64_t iters, bool dependent) {
#if QTP_DOT != 0
    return vnni_steps<VMlp, KIND>(iters, dependent);
#else
    Vi x = _mm256_set1_epi32(0x01020304), w = _mm256_set1_epi32(0x05060708);
    Vi a0 = _mm256_set1_epi32(1), a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0;
    const Vi ones = _mm256_set1_epi16(1);
    if (dependent) {
        for (int64_t i = 0; i < iters; ++i) {
            if (KIND == 0)
                asm volatile("vpmaddubsw %[w], %[a], %%ymm8\n\tvpmaddwd %[o], %%ymm8, %%ymm8\n\tvpaddd %%ymm8, %[a], %[a]"
                             : [a] "+x"(a0) : [w] "x"(w), [o] "x"(ones) : "xmm8");
            else
                asm volatile("vpmaddwd %[w], %[a], %%ymm8\n\tvpaddd %%ymm8, %[a], %[a]" : [a] "+x"(a0) : [w] "x"(w) : "xmm8");
        }
    } else if (KIND == 0) {
        // Six chains, each with its own temporary, grouped by instruction: the schedule that
        // reached the highest rate here (interleaving the three instructions per chain, or
        // sharing temporaries, measured up to 25% slower).
        for (int64_t i = 0; i < iters; ++i)
            asm volatile(
                "vpmaddubsw %[w], %[x], %%ymm8\n\tvpmaddubsw %[w], %[x], %%ymm9\n\tvpmaddubsw %[w], %[x], %%ymm10\n\t"
                "vpmaddubsw %[w], %[x], %%ymm11\n\tvpmaddubsw %[w], %[x], %%ymm12\n\tvpmaddubsw %[w], %[x], %%ymm13\n\t"
                "vpmaddwd %[o], %%ymm8, %%ymm8\n\tvpmaddwd %[o], %%ymm9, %%ymm9\n\tvpmaddwd %[o], %%ymm10, %%ymm10\n\t"
                "vpmaddwd %[o], %%ymm11, %%ymm11\n\tvpmaddwd %[o], %%ymm12, %%ymm12\n\tvpmaddwd %[o], %%ymm13, %%ymm13\n\t"
                "vpaddd %%ymm8, %[a0], %[a0]\n\tvpaddd %%ymm9, %[a1], %[a1]\n\tvpaddd %%ymm10, %[a2], %[a2]\n\t"
                "vpaddd %%ymm11, %[a3], %[a3]\n\tvpaddd %%ymm12, %[a4], %[a4]\n\tvpaddd %%ymm13, %[a5], %[a5]"
                : [a0] "+x"(a0), [a1] "+x"(a1), [a2] "+x"(a2), [a3] "+x"(a3), [a4] "+x"(a4), [a5] "+x"(a5)
                : [x] "x"(x), [w] "x"(w), [o] "x"(ones)
                : "xmm8", "xmm9", "xmm10", "xmm11", "xmm12", "xmm13");
    } else {
        for (int64_t i = 0; i < iters; ++i)
            asm volatile(
                "vpmaddwd %[w], %[x], %%ymm8\n\tvpmaddwd %[w], %[x], %%ymm9\n\tvpmaddwd %[w], %[x], %%ymm10\n\t"
                "vpmaddwd %[w], %[x], %%ymm11\n\tvpmaddwd %[w], %[x], %%ymm12\n\tvpmaddwd %[w], %[x], %%ymm13\n\t"
                "vpaddd %%ymm8, %[a0], %[a0]\n\tvpaddd %%ymm9, %[a1], %[a1]\n\tvpaddd %%ymm10, %[a2], %[a2]\n\t"
                "vpaddd %%ymm11, %[a3], %[a3]\n\tvpaddd %%ymm12, %[a4], %[a4]\n\tvpaddd %%ymm13, %[a5], %[a5]"
                : [a0] "+x"(a0), [a1] "+x"(a1), [a2] "+x"(a2), [a3] "+x"(a3), [a4] "+x"(a4), [a5] "+x"(a5)
                : [x] "x"(x), [w] "x"(w)
                : "xmm8", "xmm9", "xmm10", "xmm11", "xmm12", "xmm13");
    }
    const Vi s = _mm256_xor_si256(_mm256_xor_si256(_mm256_xor_si256(a0, a1), _mm256_xor_si256(a2, a3)),
                                  _mm256_xor_si256(a4, a5));
    return _mm256_extract_epi32(s, 0);
#endif
}

// A dependent chain of scalar integer adds (one cycle of latency on every x86 core): the clock
// the other figures run at. iters * 4 additions. Not vpaddd: its latency is two cycles on some
// cores (AMD Zen 5), which would read half the clock.
inline int64_t add_chain(int64_t iters) {
    uint64_t a = 1;
    const uint64_t b = 3;
    for (int64_t i = 0; i < iters; ++i)
        asm volatile("add %[b], %[a]\n\tadd %[b], %[a]\n\tadd %[b], %[a]\n\tadd %[b], %[a]"
                     : [a] "+r"(a) : [b] "r"(b));
    return static_cast<int64_t>(a);
}

// Steps done: iters (dependent) or kDotChains * iters; kind 2: the clock's add chain (4 * iters);
// kind 3 (AVX-512 paths only, qtp_dot_bench refuses the others): kind 0's independent loop
// with 8 fp32 multiplies beside each 12 steps (12 * iters steps).
inline int64_t dot_bench(int kind, bool dependent, int64_t iters) {
    if (kind == 2) return add_chain(iters);
#if QTP_DOT != 0
    if (kind == 3) return vnni_steps_with_mul<VMlp>(iters);
#endif
    return kind == 0 ? dot_steps<0>(iters, dependent) : dot_steps<1>(iters, dependent);
}
