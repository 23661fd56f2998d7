// Native training kernels of train/fastpath.py, called through ctypes; built with
// -ffp-contract=off by `python -m infer_cuda.build cpu`.
//
// 1. Bilinear plane fetch, forward and backward. The forward is the emulator's fetch
//    (infer_cuda/emulator.py fetch_bilinear, the order of qtp_device.cuh) for finite
//    coordinates, so training sees the kernel's features bit for bit; the backward spreads each
//    gradient over the four texels with the same blend weights. Planes are channels last,
//    [n*n][c] row-major (row = second coordinate). On purpose unlike the inference fetch, a
//    non-finite plane value propagates (a diverging plane must show up as a non-finite loss);
//    a non-finite coordinate gives zero features and no gradient, as in the kernel.
// 2. One int8 QAT step of the MLP (24 -> H -> H -> H -> 3, H in {16, 32, 64}) with its L1 loss:
//    forward, loss and backward for blocks of samples that stay in the L1/L2 cache, where torch
//    makes a pass over a 2 MB activation per op. The arithmetic is Brevitas's fake quantization
//    with learned scales (see the comment above qtp_train_mlp_l1_step).
#include <cmath>
#include <cstdint>
#include <cstring>
#include <thread>
#include <utility>
#include <vector>

namespace {

struct Taps {
    int64_t i00, i01, i10, i11;  // texel indices (y0,x0) (y0,x1) (y1,x0) (y1,x1)
    float ux, tx, uy, ty;
    bool valid;
};

inline void axis(float s, int n, bool wrap, int64_t* i0, int64_t* i1, float* u, float* t) {
    if (wrap) {
        s = s - std::floor(s);
    } else {
        s = std::fmin(std::fmax(s, 0.0f), 1.0f);
    }
    const float p = s * static_cast<float>(n) - 0.5f;
    const float pf = std::floor(p);
    *t = p - pf;
    *u = 1.0f - *t;
    const int64_t ip = static_cast<int64_t>(pf);
    if (wrap) {
        *i0 = ip < 0 ? n - 1 : ip;
        *i1 = ip + 1 >= n ? 0 : ip + 1;
    } else {
        *i0 = ip < 0 ? 0 : ip;
        *i1 = ip + 1 > n - 1 ? n - 1 : ip + 1;
    }
}

inline Taps taps_of(const float* st, int n, bool wrap) {
    Taps k{};
    const float s0 = st[0], s1 = st[1];
    k.valid = std::isfinite(s0) && std::isfinite(s1);
    int64_t x0, x1, y0, y1;
    axis(k.valid ? s0 : 0.0f, n, wrap, &x0, &x1, &k.ux, &k.tx);
    axis(k.valid ? s1 : 0.0f, n, wrap, &y0, &y1, &k.uy, &k.ty);
    k.i00 = y0 * n + x0;
    k.i01 = y0 * n + x1;
    k.i10 = y1 * n + x0;
    k.i11 = y1 * n + x1;
    return k;
}

}  // namespace

// floor and the float->int conversions are single instructions from SSE4.1 on; the clones let
// the loader pick the best the CPU has (GCC ifunc), the default clone runs anywhere.
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define QTP_CLONES __attribute__((target_clones("avx2", "sse4.1", "default")))
#else
#define QTP_CLONES
#endif

extern "C" {

// out[i*out_stride + ch] = fetch of plane rows at coords[i] (ch < c).
QTP_CLONES void qtp_train_fetch_forward(const float* rows, int32_t n, int32_t c, int32_t wrap,
                             const float* coords, int64_t count, float* out, int64_t out_stride) {
    for (int64_t i = 0; i < count; ++i) {
        const Taps k = taps_of(coords + 2 * i, n, wrap != 0);
        float* o = out + i * out_stride;
        if (!k.valid) {
            for (int32_t ch = 0; ch < c; ++ch) o[ch] = 0.0f;
            continue;
        }
        const float* p00 = rows + k.i00 * c;
        const float* p01 = rows + k.i01 * c;
        const float* p10 = rows + k.i10 * c;
        const float* p11 = rows + k.i11 * c;
        for (int32_t ch = 0; ch < c; ++ch) {
            const float top = p00[ch] * k.ux + p01[ch] * k.tx;
            const float bot = p10[ch] * k.ux + p11[ch] * k.tx;
            o[ch] = top * k.uy + bot * k.ty;
        }
    }
}

// grad_rows[texel*c + ch] += blend weight * grad[i*grad_stride + ch], samples in order (the
// result does not depend on anything but the inputs).
QTP_CLONES void qtp_train_fetch_backward(const float* grad, int64_t grad_stride, int32_t n, int32_t c,
                              int32_t wrap, const float* coords, int64_t count,
                              float* grad_rows) {
    for (int64_t i = 0; i < count; ++i) {
        const Taps k = taps_of(coords + 2 * i, n, wrap != 0);
        if (!k.valid) continue;
        const float* g = grad + i * grad_stride;
        float* q00 = grad_rows + k.i00 * c;
        float* q01 = grad_rows + k.i01 * c;
        float* q10 = grad_rows + k.i10 * c;
        float* q11 = grad_rows + k.i11 * c;
        for (int32_t ch = 0; ch < c; ++ch) {
            const float gt = g[ch] * k.uy;
            const float gb = g[ch] * k.ty;
            q00[ch] += gt * k.ux;
            q01[ch] += gt * k.tx;
            q10[ch] += gb * k.ux;
            q11[ch] += gb * k.tx;
        }
    }
}

}  // extern "C"

// ------------------------------------------------------------------------------------------
// 3. Targets at continuous directions (train.interp): the grid BTF blended multilinearly in
//    concentric-square coordinates, in the space the loss is taken in:
//    out[i][c] = sum_k w[j][k] * table[cache[pair[j][k]][texel[i]][c]] with j = which[i], over
//    the K = 16 grid pairs around direction pair j (pipeline/gridlookup.py gives the pairs and
//    weights), summed in k order in float32. The cache is float16 [P][texels][3] as synth packs
//    it (in RAM or memory-mapped); `table` maps each of the 65536 half bit patterns to its value
//    in the loss's space (train/data.py), so a highlight in one corner image is blended as the
//    loss sees it, not as a linear value 20x the others.
// ------------------------------------------------------------------------------------------
extern "C" {

void qtp_train_blend_targets(const uint16_t* cache, int64_t n_texels, const float* table,
                             const int64_t* pairs, const float* weights, int32_t k,
                             const int64_t* which, const int64_t* texels, int64_t count,
                             float* out) {
    constexpr int64_t kAhead = 8;   // samples whose reads are prefetched while one is summed
    auto prefetch = [&](int64_t i) {
        const int64_t* p = pairs + which[i] * k;
        for (int32_t j = 0; j < k; ++j) __builtin_prefetch(cache + (p[j] * n_texels + texels[i]) * 3);
    };
    for (int64_t i = 0; i < kAhead && i < count; ++i) prefetch(i);
    for (int64_t i = 0; i < count; ++i) {
        if (i + kAhead < count) prefetch(i + kAhead);
        float acc[3] = {0.0f, 0.0f, 0.0f};
        const int64_t t = texels[i];
        const int64_t* p = pairs + which[i] * k;
        const float* wt = weights + which[i] * k;
        for (int32_t j = 0; j < k; ++j) {
            if (wt[j] == 0.0f) continue;
            const uint16_t* v = cache + (p[j] * n_texels + t) * 3;
            for (int c = 0; c < 3; ++c) acc[c] += wt[j] * table[v[c]];
        }
        for (int c = 0; c < 3; ++c) out[i * 3 + c] = acc[c];
    }
}

}  // extern "C"

// ------------------------------------------------------------------------------------------
// 2. The MLP step. Multiply-adds may contract to FMA here (this is training arithmetic, not the
//    inference contract; torch's own matmuls use FMA too); divisions, roundings and clamps are
//    the exact IEEE operations of Brevitas's fake quantization.
// ------------------------------------------------------------------------------------------
#pragma GCC push_options
#pragma GCC optimize("fp-contract=fast")
// The 8-float vectors below are passed between inline functions of this file only; the
// default (SSE) clone passing them differently from an AVX build is no ABI concern.
#pragma GCC diagnostic ignored "-Wpsabi"
#define QTP_INLINE inline __attribute__((always_inline))

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define QTP_MLP_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define QTP_MLP_CLONES
#endif

namespace {

constexpr int kIn = 24, kOut = 3, kLayers = 4, kBlock = 64, kMaxHid = 64;

// Eight floats; GCC lowers the operators to one AVX register (x86-64-v3/v4 clones) or two
// SSE registers (default clone). Rows of 24 and 32 values are 3 and 4 of them.
typedef float V8 __attribute__((vector_size(32)));
typedef int32_t I8 __attribute__((vector_size(32)));
constexpr int kLanes = 8;

QTP_INLINE V8 load8(const float* p) {
    V8 v;
    std::memcpy(&v, p, sizeof v);
    return v;
}
QTP_INLINE void store8(float* p, const V8& v) { std::memcpy(p, &v, sizeof v); }
QTP_INLINE V8 splat(float x) { return V8{x, x, x, x, x, x, x, x}; }
QTP_INLINE V8 select(const I8& m, const V8& a, const V8& b) { return m ? a : b; }   // m lanes are 0 or -1

// torch.relu and torch.clamp keep NaN; so do these (a NaN must reach the loss): a comparison
// with NaN is false, so the NaN lane passes through.
QTP_INLINE V8 relu_nan(const V8& x) { return select(x < splat(0.0f), splat(0.0f), x); }
QTP_INLINE V8 clamp_abs(const V8& x, float m) {
    return select(x > splat(m), splat(m), select(x < splat(-m), splat(-m), x));
}

// Round half to even, as std::nearbyint in the default rounding mode, for |x| <= 2^22 (callers
// clamp to ±128 first): adding 1.5*2^23, an even integer, rounds x at the unit with the same
// parity. The sign is copied back so that -0.3 gives -0.0, as nearbyint does.
QTP_INLINE V8 round_even(const V8& x) {
    const V8 magic = splat(12582912.0f);
    V8 r = (x + magic) - magic;
    I8 ri, xi;
    std::memcpy(&ri, &r, sizeof r);
    std::memcpy(&xi, &x, sizeof x);
    const I8 sign = I8{} + static_cast<int32_t>(0x80000000u);
    ri = (ri & ~sign) | (xi & sign);
    std::memcpy(&r, &ri, sizeof r);
    return r;
}

// Brevitas's fake quantization: clamp(round_half_even(x / s), -qmax, qmax) * s, qmax 127 (int8)
// or, for a wider output-layer input (train.output_input_bits), up to 2047. Clamping z to
// ±(qmax + 1) before rounding gives the same value (anything beyond rounds to at least qmax + 1
// and is clamped to qmax).
QTP_INLINE V8 quantize(const V8& z, float qmax = 127.0f) {
    return clamp_abs(round_even(clamp_abs(z, qmax + 1.0f)), qmax);
}

template <int N, bool Relu>
QTP_INLINE void fake_quant_row(const float* x, float s, float* xq, float qmax = 127.0f) {
    for (int k = 0; k < N; k += kLanes) {
        V8 v = load8(x + k);
        if (Relu) v = relu_nan(v);
        store8(xq + k, quantize(v / s, qmax) * s);
    }
}

// The loops below keep two rows (samples, or output channels) in flight so that eight or six
// independent multiply-add chains hide the FMA latency; the order of every sum is fixed.

// a[r][o] = sum_i xq[r][i] * w[o][i] for Out outputs (a multiple of 8) and rows r0, r1; w given
// transposed ([In][Out]).
template <int In, int Out>
QTP_INLINE void matvec_x2(const float* xa, const float* xb, const float* wt, float* aa, float* ab) {
    constexpr int kV = Out / kLanes;
    V8 acc_a[kV] = {}, acc_b[kV] = {};
    for (int i = 0; i < In; ++i) {
        const float va = xa[i], vb = xb[i];
        for (int k = 0; k < kV; ++k) {
            const V8 w = load8(wt + i * Out + k * kLanes);
            acc_a[k] += va * w;
            acc_b[k] += vb * w;
        }
    }
    for (int k = 0; k < kV; ++k) {
        store8(aa + k * kLanes, acc_a[k]);
        store8(ab + k * kLanes, acc_b[k]);
    }
}

// gw[o][i] += sum_r g[r][o] * xq[r][i] for the rows o0 and o1 (o1 may equal o0: counted once).
template <int In, int Out>
QTP_INLINE void grad_weight_x2(int n, const float (*g)[Out], const float (*xq)[In], int o0, int o1,
                           float* gw) {
    constexpr int kV = In / kLanes;
    V8 acc0[kV], acc1[kV];
    for (int k = 0; k < kV; ++k) {
        acc0[k] = load8(gw + o0 * In + k * kLanes);
        acc1[k] = load8(gw + o1 * In + k * kLanes);
    }
    for (int r = 0; r < n; ++r) {
        const float g0 = g[r][o0], g1 = g[r][o1];
        for (int k = 0; k < kV; ++k) {
            const V8 x = load8(xq[r] + k * kLanes);
            acc0[k] += g0 * x;
            acc1[k] += g1 * x;
        }
    }
    for (int k = 0; k < kV; ++k) store8(gw + o0 * In + k * kLanes, acc0[k]);
    if (o1 != o0)
        for (int k = 0; k < kV; ++k) store8(gw + o1 * In + k * kLanes, acc1[k]);
}

// gxq[i] = sum_o g[o] * w[o][i] for two rows ga, gb at once.
template <int In, int Out>
QTP_INLINE void grad_input_x2(const float* ga, const float* gb, const float* w, V8* out_a, V8* out_b) {
    constexpr int kV = In / kLanes;
    for (int k = 0; k < kV; ++k) out_a[k] = out_b[k] = V8{};
    for (int o = 0; o < Out; ++o) {
        const float fa = ga[o], fb = gb[o];
        for (int k = 0; k < kV; ++k) {
            const V8 wv = load8(w + o * In + k * kLanes);
            out_a[k] += fa * wv;
            out_b[k] += fb * wv;
        }
    }
}

// The fake-quant backward of one row: z = relu(x)/s, q = clamp(round(z)), inside = |z| < qmax +
// 0.5 (exactly when |round(z)| <= qmax): gx = gxq * inside (* [x > 0] when Relu),
// lane += gxq * (inside ? q - z : q) (the scale's gradient, summed per lane).
template <int In, bool Relu>
QTP_INLINE void fq_backward_row(const V8* gxq, const float* x, float s, float* gx, V8* lane,
                                float qmax) {
    constexpr int kV = In / kLanes;
    const V8 zero = splat(0.0f), edge = splat(qmax + 0.5f);
    for (int k = 0; k < kV; ++k) {
        const V8 xv = load8(x + k * kLanes);
        const V8 z = (Relu ? relu_nan(xv) : xv) / s;
        const V8 q = quantize(z, qmax);
        const I8 inside = (z < edge) & (z > -edge);
        const I8 pass = Relu ? (inside & (xv > zero)) : inside;
        store8(gx + k * kLanes, select(pass, gxq[k], zero));
        lane[k] += gxq[k] * select(inside, q - z, q);
    }
}

// Backward of layer a = xq . w^T (w [Out][In]) over a block of n samples, from g = dL/da
// ([n][Out]); x is the layer's input before fake quantization ([n][In]): gw += g^T . xq,
// gxq = g . w, then the fake-quant backward into gx and *gs (lanes summed in a fixed order).
template <int In, int Out, bool Relu>
QTP_INLINE void layer_backward(int n, const float (*g)[Out], const float (*x)[In],
                           const float (*xq)[In], const float* w, float s, float* gw,
                           float (*gx)[In], double* gs, float qmax = 127.0f) {
    constexpr int kV = In / kLanes;
    for (int o = 0; o < Out; o += 2)
        grad_weight_x2<In, Out>(n, g, xq, o, o + 1 < Out ? o + 1 : o, gw);
    V8 lane[kV] = {};
    for (int r = 0; r < n; r += 2) {
        const int rb = r + 1 < n ? r + 1 : r;   // an odd last row is computed twice, kept once
        V8 ga[kV], gb[kV];
        grad_input_x2<In, Out>(g[r], g[rb], w, ga, gb);
        fq_backward_row<In, Relu>(ga, x[r], s, gx[r], lane, qmax);
        if (rb != r) fq_backward_row<In, Relu>(gb, x[rb], s, gx[rb], lane, qmax);
    }
    double sum = 0.0;
    for (int k = 0; k < kV; ++k)
        for (int j = 0; j < kLanes; ++j) sum += lane[k][j];
    *gs += sum;
}

// a = fq(x, s) . W^T for two rows (fq of relu(x) when relu), as the step's forward does it.
template <int In, int H>
QTP_INLINE void forward_pair(const float* xa, const float* xb, bool relu, float s, const float* wt,
                         float* aa, float* ab) {
    alignas(64) float xq[2][In];
    if (relu) {
        fake_quant_row<In, true>(xa, s, xq[0]);
        fake_quant_row<In, true>(xb, s, xq[1]);
    } else {
        fake_quant_row<In, false>(xa, s, xq[0]);
        fake_quant_row<In, false>(xb, s, xq[1]);
    }
    matvec_x2<In, H>(xq[0], xq[1], wt, aa, ab);
}

// One training step's MLP part, loss L = mean |map(relu(x_4)) - target| over count*3 values
// (map: loss_map below, loss_space & 3; target already mapped by the caller), or the mean of
// its square when loss_space & 4 (train.loss display_l2):
//   x_0 = features [count][24]; for l = 0..3: xq_l = fq(x_l, s[l]) (fq of relu for l > 0),
//   x_{l+1} = xq_l . W_l^T; pred = relu(x_4). fq clamps to ±127 steps, and xq_3 (the output
//   layer's input) to ±qmax_out (127, or more for a wider input: train.output_input_bits).
// W_l are the Brevitas-quantized weights, row-major [out][in], packed one after the other
// (24*H + H*H + H*H + H*3 floats); s[l] the activation scales.
// Outputs: the sum of |map(pred) - target| (double), grad_features [count][24] = dL/dx_0,
// grad_w (same packing as w) = dL/dW_l, grad_s[l] = dL/ds[l]. The loss gradient is
// sign(map(pred) - target)·map'(pred) / (3 count) (sign(0) = 0; squared: 2·(map(pred) -
// target) in place of the sign), through relu as [x_4 > 0]:
// the gradients
// autograd computes through Brevitas's modules (round straight-through, the clamp passing
// gradient inside, the scale's path), compared with them in tests/test_train_model.py.
// Blocks go in order and every sum has a fixed order: the result depends on the inputs only.
// The loss's map of a prediction p >= 0 (train.loss, fastpath.LOSS_MAPS): 0 = p itself (L1 in
// the output space); 1 = display(p), 2 = display(expm1(p)) for a log1p model, 3 = display(p·p)
// for a sqrt model, where display(x) is the sRGB transfer for x <= 1 continued by
// 1 + (1.055/2.4)·ln(x) above (same value and slope at 1, so a highlight still pulls a
// prediction up, gently). *t = map, *dt = its derivative.
QTP_INLINE void loss_map(float p, int space, float* t, float* dt) {
    float x = p, dx = 1.0f;
    if (space == 2) {
        x = std::expm1(p);
        dx = x + 1.0f;
    } else if (space == 3) {
        x = p * p;
        dx = 2.0f * p;
    }
    if (x <= 0.0031308f) {
        *t = 12.92f * x;
        *dt = 12.92f * dx;
    } else if (x <= 1.0f) {
        const float e = std::pow(x, 1.0f / 2.4f);
        *t = 1.055f * e - 0.055f;
        *dt = (1.055f / 2.4f) * (e / x) * dx;
    } else {
        *t = 1.0f + (1.055f / 2.4f) * std::log(x);
        *dt = (1.055f / 2.4f) / x * dx;
    }
}

template <int kHid>
QTP_INLINE void mlp_l1_step(const float* features, const float* target, int64_t begin,
                            int64_t end, int64_t count, const float* w, const float* s,
                            double* loss_sum, float* grad_features, float* grad_w,
                            double* grad_s, int loss_space, float qmax_out) {
    constexpr int kW0 = kIn * kHid, kW1 = kHid * kHid, kW3 = kHid * kOut;
    constexpr int kWAll = kW0 + 2 * kW1 + kW3;
    const float* w0 = w;
    const float* w1 = w0 + kW0;
    const float* w2 = w1 + kW1;
    const float* w3 = w2 + kW1;
    alignas(64) float wt0[kW0], wt1[kW1], wt2[kW1];  // transposed, [in][out]
    for (int o = 0; o < kHid; ++o)
        for (int i = 0; i < kIn; ++i) wt0[i * kHid + o] = w0[o * kIn + i];
    for (int o = 0; o < kHid; ++o)
        for (int i = 0; i < kHid; ++i) {
            wt1[i * kHid + o] = w1[o * kHid + i];
            wt2[i * kHid + o] = w2[o * kHid + i];
        }
    alignas(64) float gw[kWAll] = {};
    double gs[kLayers] = {0.0, 0.0, 0.0, 0.0};
    double loss = 0.0;
    const float inv_n = 1.0f / (3.0f * static_cast<float>(count));

    alignas(64) float xq0[kBlock][kIn];
    alignas(64) float a1[kBlock][kHid], xq1[kBlock][kHid];
    alignas(64) float a2[kBlock][kHid], xq2[kBlock][kHid];
    alignas(64) float a3[kBlock][kHid], xq3[kBlock][kHid];
    alignas(64) float a4[kBlock][kOut], g4[kBlock][kOut];
    alignas(64) float g3[kBlock][kHid], g2[kBlock][kHid], g1[kBlock][kHid];
    for (int64_t base = begin; base < end; base += kBlock) {
        const int n = static_cast<int>(end - base < kBlock ? end - base : kBlock);
        const float (*f)[kIn] = reinterpret_cast<const float (*)[kIn]>(features + base * kIn);
        for (int r = 0; r < n; ++r) fake_quant_row<kIn, false>(f[r], s[0], xq0[r]);
        for (int r = 0; r < n; r += 2) {
            const int rb = r + 1 < n ? r + 1 : r;
            matvec_x2<kIn, kHid>(xq0[r], xq0[rb], wt0, a1[r], a1[rb]);
        }
        for (int r = 0; r < n; ++r) fake_quant_row<kHid, true>(a1[r], s[1], xq1[r]);
        for (int r = 0; r < n; r += 2) {
            const int rb = r + 1 < n ? r + 1 : r;
            matvec_x2<kHid, kHid>(xq1[r], xq1[rb], wt1, a2[r], a2[rb]);
        }
        for (int r = 0; r < n; ++r) fake_quant_row<kHid, true>(a2[r], s[2], xq2[r]);
        for (int r = 0; r < n; r += 2) {
            const int rb = r + 1 < n ? r + 1 : r;
            matvec_x2<kHid, kHid>(xq2[r], xq2[rb], wt2, a3[r], a3[rb]);
        }
        for (int r = 0; r < n; ++r) {
            fake_quant_row<kHid, true>(a3[r], s[3], xq3[r], qmax_out);
            for (int o = 0; o < kOut; ++o) {          // 32 -> 3: a dot product per output
                V8 acc = V8{};
                for (int k = 0; k < kHid; k += kLanes) acc += load8(xq3[r] + k) * load8(w3 + o * kHid + k);
                float sum = 0.0f;
                for (int j = 0; j < kLanes; ++j) sum += acc[j];
                a4[r][o] = sum;
            }
        }
        double block_loss = 0.0;
        const int map = loss_space & 3;
        const bool squared = (loss_space & 4) != 0;
        for (int r = 0; r < n; ++r) {
            const float* t = target + (base + r) * kOut;
            for (int o = 0; o < kOut; ++o) {
                const float p = a4[r][o] < 0.0f ? 0.0f : a4[r][o];
                float m = p, dm = 1.0f;
                if (map) loss_map(p, map, &m, &dm);
                const float d = m - t[o];
                // L1: sign(d); squared (loss_space bit 2): 2d.
                const float g = squared ? 2.0f * d : (d > 0.0f ? 1.0f : (d < 0.0f ? -1.0f : 0.0f));
                block_loss += squared ? static_cast<double>(d) * d : std::fabs(d);
                g4[r][o] = a4[r][o] > 0.0f ? g * dm * inv_n : 0.0f;
            }
        }
        loss += block_loss;
        layer_backward<kHid, kOut, true>(n, g4, a3, xq3, w3, s[3], gw + kW0 + 2 * kW1, g3, &gs[3],
                                         qmax_out);
        layer_backward<kHid, kHid, true>(n, g3, a2, xq2, w2, s[2], gw + kW0 + kW1, g2, &gs[2]);
        layer_backward<kHid, kHid, true>(n, g2, a1, xq1, w1, s[1], gw + kW0, g1, &gs[1]);
        layer_backward<kIn, kHid, false>(
            n, g1, f, xq0, w0, s[0], gw,
            reinterpret_cast<float (*)[kIn]>(grad_features + base * kIn), &gs[0]);
    }
    std::memcpy(grad_w, gw, sizeof(gw));
    *loss_sum = loss;
    for (int l = 0; l < kLayers; ++l) grad_s[l] = gs[l];
}

// One layer's forward for Brevitas's statistics phase, with the statistic the next layer's
// quantizer needs: a = fq(x, s) . W^T (fq of relu(x) when relu_in; W [H][in_dim], in_dim 24
// or H), the same arithmetic as qtp_train_mlp_l1_step (same functions, so the same bits),
// and the m largest values of relu(a) over all count*32 elements with their flat indices,
// largest first (top_val[m-1] is the m-th largest; ties keep the lower index first). A NaN is
// never selected (a NaN input still reaches the loss through the full step).
template <int kHid>
QTP_INLINE void layer_forward(const float* x, int64_t count, int32_t in_dim, int32_t relu_in,
                              float s, const float* w, float* a_out, int32_t m, float* top_val,
                              int64_t* top_idx) {
    alignas(64) float wt[kHid * kHid > kIn * kHid ? kHid * kHid : kIn * kHid];
    for (int o = 0; o < kHid; ++o)
        for (int i = 0; i < in_dim; ++i) wt[i * kHid + o] = w[o * in_dim + i];
    for (int j = 0; j < m; ++j) {
        top_val[j] = -1.0f;   // below any relu output
        top_idx[j] = -1;
    }
    for (int64_t r = 0; r < count; r += 2) {
        const int64_t rb = r + 1 < count ? r + 1 : r;
        if (in_dim == kIn)
            forward_pair<kIn, kHid>(x + r * in_dim, x + rb * in_dim, relu_in != 0, s, wt,
                                    a_out + r * kHid, a_out + rb * kHid);
        else
            forward_pair<kHid, kHid>(x + r * in_dim, x + rb * in_dim, relu_in != 0, s, wt,
                                     a_out + r * kHid, a_out + rb * kHid);
        for (int64_t rr = r; rr <= rb; ++rr) {
            const float* a = a_out + rr * kHid;
            for (int o = 0; o < kHid; ++o) {
                const float v = a[o] < 0.0f ? 0.0f : a[o];
                if (!(v > top_val[m - 1])) continue;   // also skips NaN
                int j = m - 1;                          // insertion into the sorted top m
                while (j > 0 && v > top_val[j - 1]) {
                    top_val[j] = top_val[j - 1];
                    top_idx[j] = top_idx[j - 1];
                    --j;
                }
                top_val[j] = v;
                top_idx[j] = rr * kHid + o;
            }
            if (rb == r) break;
        }
    }
}

// One clone set per width (each a function of its own, so that the inlined step is compiled
// for the ISA of the clone; one function holding all three would exceed the inliner's budget).
#define QTP_WIDTH(H)                                                                           \
    QTP_MLP_CLONES void mlp_l1_step_##H(const float* f, const float* t, int64_t b, int64_t e,   \
                                        int64_t n, const float* w, const float* s, double* l,   \
                                        float* gf, float* gw, double* gs, int ls, float q) {    \
        mlp_l1_step<H>(f, t, b, e, n, w, s, l, gf, gw, gs, ls, q);                             \
    }                                                                                          \
    QTP_MLP_CLONES void layer_forward_##H(const float* x, int64_t n, int32_t in_dim, int32_t relu,\
                                          float s, const float* w, float* a, int32_t m,         \
                                          float* tv, int64_t* ti) {                              \
        layer_forward<H>(x, n, in_dim, relu, s, w, a, m, tv, ti);                              \
    }
QTP_WIDTH(16)
QTP_WIDTH(32)
QTP_WIDTH(64)
#undef QTP_WIDTH

using StepFn = void (*)(const float*, const float*, int64_t, int64_t, int64_t, const float*,
                        const float*, double*, float*, float*, double*, int, float);

}  // namespace

extern "C" {

// The C entry points take the hidden width H and run the instantiation for it (16, 32 or 64);
// another width (or loss space, or a qmax_out outside [127, 2047]) leaves the outputs untouched
// and returns a negative code. qmax_out: the output layer's input clamp (127 for int8).
// The step splits its samples over `threads` threads in whole blocks: thread t takes the t-th
// contiguous part into gradient buffers of its own, which are then summed in thread order, so
// the result depends on the inputs and the thread count only.
int32_t qtp_train_mlp_l1_step(const float* features, const float* target, int64_t count,
                              const float* w, const float* s, double* loss_sum,
                              float* grad_features, float* grad_w, double* grad_s,
                              int32_t hidden, int32_t loss_space, int32_t threads, float qmax_out) {
    if (loss_space < 0 || loss_space > 7) return -2;
    if (!(qmax_out >= 127.0f && qmax_out <= 2047.0f)) return -3;
    StepFn fn = hidden == 16 ? mlp_l1_step_16 : hidden == 32 ? mlp_l1_step_32
              : hidden == 64 ? mlp_l1_step_64 : nullptr;
    if (fn == nullptr) return -1;
    const int64_t n_words = static_cast<int64_t>(kIn) * hidden + 2LL * hidden * hidden + hidden * kOut;
    const int64_t blocks = (count + kBlock - 1) / kBlock;
    int t_count = threads < 1 ? 1 : threads;
    if (t_count > blocks) t_count = static_cast<int>(blocks > 0 ? blocks : 1);
    if (t_count == 1) {
        fn(features, target, 0, count, count, w, s, loss_sum, grad_features, grad_w, grad_s, loss_space,
           qmax_out);
        return 0;
    }
    std::vector<float> gw(static_cast<size_t>(t_count) * n_words);
    std::vector<double> gs(static_cast<size_t>(t_count) * kLayers), loss(t_count);
    std::vector<std::thread> pool;
    auto range = [&](int t) {
        const int64_t b = blocks * t / t_count * kBlock;
        const int64_t e = blocks * (t + 1) / t_count * kBlock;
        return std::pair<int64_t, int64_t>(b, e < count ? e : count);
    };
    for (int t = 1; t < t_count; ++t) {
        const auto [b, e] = range(t);
        pool.emplace_back(fn, features, target, b, e, count, w, s, &loss[t], grad_features,
                          gw.data() + t * n_words, gs.data() + t * kLayers, loss_space, qmax_out);
    }
    {
        const auto [b, e] = range(0);
        fn(features, target, b, e, count, w, s, &loss[0], grad_features, gw.data(), gs.data(), loss_space,
           qmax_out);
    }
    for (auto& th : pool) th.join();
    *loss_sum = 0.0;
    for (int l = 0; l < kLayers; ++l) grad_s[l] = 0.0;
    for (int64_t i = 0; i < n_words; ++i) grad_w[i] = 0.0f;
    for (int t = 0; t < t_count; ++t) {
        *loss_sum += loss[t];
        for (int l = 0; l < kLayers; ++l) grad_s[l] += gs[t * kLayers + l];
        for (int64_t i = 0; i < n_words; ++i) grad_w[i] += gw[t * n_words + i];
    }
    return 0;
}

int32_t qtp_train_layer_forward(const float* x, int64_t count, int32_t in_dim, int32_t relu_in,
                                float s, const float* w, float* a_out, int32_t m, float* top_val,
                                int64_t* top_idx, int32_t hidden) {
    switch (hidden) {
        case 16: layer_forward_16(x, count, in_dim, relu_in, s, w, a_out, m, top_val, top_idx); return 0;
        case 32: layer_forward_32(x, count, in_dim, relu_in, s, w, a_out, m, top_val, top_idx); return 0;
        case 64: layer_forward_64(x, count, in_dim, relu_in, s, w, a_out, m, top_val, top_idx); return 0;
        default: return -1;
    }
}

}  // extern "C"

#pragma GCC pop_options
