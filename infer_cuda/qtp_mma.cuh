// The tensor-core variant of the kernel: the same contract (docs/contract.md) and the same bytes
// as the dp4a kernel, with the int8 layers computed by mma.sync.m16n8k32 (s8 x s8 -> s32, sm_80
// and newer). Only the matrix products change: each accumulator is the same exact int32 sum
// (|acc| < 2^24, no overflow, so the order of the additions does not matter), and the features,
// the requantization and the output are the dp4a kernel's own device functions.
//
// One warp evaluates 32 samples: each lane computes the feature words of its own sample, then the
// warp runs every layer as two M tiles of 16 samples (rows) by N tiles of 8 outputs (columns) by
// K tiles of 32 inputs. Activations pass between layers through shared memory, one row of int8 per
// sample, because an mma's output fragment (two outputs of a sample per lane) is not the next
// layer's input fragment (four consecutive inputs of a sample per lane).
//
// A wide output-layer input (Params.out_qmax > 127): the last hidden layer stores its requantized
// outputs as int16, a row of HID per sample, in a buffer of their own (WROW = HID), and each lane
// then computes its own sample's three outputs from that row (mma_wide_output, the dp4a
// kernel's layer_wide): the output layer is 3 x HID products, no tile.
//
// Padding: K is rounded up to a multiple of 32 (24 -> 32 for layer 1, 16 -> 32 for H = 16) and the
// output layer's N from 3 to 8; the padded weights are zero, so whatever the activation buffer
// holds in the padded columns adds nothing.
//
// Fragments of mma.m16n8k32 .s8 (PTX ISA; g = lane / 4, q = lane % 4), in 32-bit words of 4 int8:
//   A (16 x 32, row major): a0 = (row g, k 4q..4q+3), a1 = (g+8, 4q..), a2 = (g, 16+4q..),
//                           a3 = (g+8, 16+4q..)
//   B (32 x 8, column major, i.e. weights w[n][k]): b0 = (k 4q..4q+3, column g), b1 = (k 16+4q.., g)
//   C (16 x 8, int32): c0 = (row g, column 2q), c1 = (g, 2q+1), c2 = (g+8, 2q), c3 = (g+8, 2q+1)
#pragma once

#include "qtp_device.cuh"

namespace qtp {

// Fragment coordinates: the row (sample) and the word of 4 k of A register r, the column and
// the k word of B register r, the row and column of C register r.
__host__ __device__ constexpr int frag_a_row(int lane, int r) { return (lane >> 2) + ((r & 1) ? 8 : 0); }
__host__ __device__ constexpr int frag_a_kword(int lane, int r) { return (lane & 3) + ((r & 2) ? 4 : 0); }
__host__ __device__ constexpr int frag_b_col(int lane) { return lane >> 2; }
__host__ __device__ constexpr int frag_b_kword(int lane, int r) { return (lane & 3) + (r ? 4 : 0); }
#ifndef QTP_FRAG_SWAP_TEST
__host__ __device__ constexpr int frag_c_row(int lane, int r) { return (lane >> 2) + ((r & 2) ? 8 : 0); }
__host__ __device__ constexpr int frag_c_col(int lane, int r) { return 2 * (lane & 3) + (r & 1); }
#else
// The test suite's deliberately wrong layout (c1 and c2 swapped): the static_asserts below still
// hold, and only the host model's bytes can tell.
__host__ __device__ constexpr int frag_c_row(int lane, int r) { return (lane >> 2) + ((r & 1) ? 8 : 0); }
__host__ __device__ constexpr int frag_c_col(int lane, int r) { return 2 * (lane & 3) + ((r & 2) ? 1 : 0); }
#endif

// Checked when this header compiles (make cuda, and the test suite's compile check): over the 32
// lanes the registers cover each tile exactly once, and a few entries of the PTX table.
__host__ __device__ constexpr bool fragments_cover_tiles() {
    int a[16][8] = {}, b[8][8] = {}, c[16][8] = {};
    for (int lane = 0; lane < 32; ++lane) {
        for (int r = 0; r < 4; ++r) {
            ++a[frag_a_row(lane, r)][frag_a_kword(lane, r)];
            ++c[frag_c_row(lane, r)][frag_c_col(lane, r)];
        }
        for (int r = 0; r < 2; ++r) ++b[frag_b_col(lane)][frag_b_kword(lane, r)];
    }
    for (int i = 0; i < 16; ++i)
        for (int j = 0; j < 8; ++j)
            if (a[i][j] != 1 || c[i][j] != 1 || (i < 8 && b[i][j] != 1)) return false;
    return true;
}
static_assert(fragments_cover_tiles(), "mma fragments: every tile element once");
// Lane 5 (g = 1, q = 1): a0 = A(1, k 4..7), a3 = A(9, k 20..23), b1 = B(k 20..23, n 1), c3 = C(9, 3).
static_assert(frag_a_row(5, 0) == 1 && frag_a_kword(5, 0) == 1 && frag_a_row(5, 3) == 9 && frag_a_kword(5, 3) == 5,
              "mma fragments: A as in the PTX ISA");
static_assert(frag_b_col(5) == 1 && frag_b_kword(5, 1) == 5, "mma fragments: B as in the PTX ISA");
static_assert(frag_c_row(5, 3) == 9 && frag_c_col(5, 3) == 3, "mma fragments: C as in the PTX ISA");

// Padded shapes of the network for one hidden width, in 32-bit words of 4 int8.
template <int HID>
struct MmaNet {
    static constexpr int kK0 = 8;                             // layer 1: 24 inputs -> 32
    static constexpr int kKH = HID <= 32 ? 8 : HID / 4;       // hidden inputs: 16, 32 -> 32; 64
    static constexpr int kKT0 = kK0 / 8, kKTH = kKH / 8;       // K tiles of 32
    static constexpr int kRow = kKH > kK0 ? kKH : kK0;        // activation row of a sample
    static constexpr int kOutPad = 8;                         // the output layer's 3 -> 8
    // Offsets of the four padded weight matrices [N][K words] in shared memory.
    static constexpr int kW0 = 0, kW1 = kW0 + HID * kK0, kW2 = kW1 + HID * kKH, kW3 = kW2 + HID * kKH;
    static constexpr int kWords = kW3 + kOutPad * kKH;
};

__device__ __forceinline__ void mma_s8(int (&c)[4], const uint32_t (&a)[4], uint32_t b0, uint32_t b1) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
    asm volatile(
        "mma.sync.aligned.m16n8k32.row.col.s32.s8.s8.s32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};\n"
        : "+r"(c[0]), "+r"(c[1]), "+r"(c[2]), "+r"(c[3])
        : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
#else
    (void)c; (void)a; (void)b0; (void)b1;
    __trap();   // the host program launches this kernel only on sm_80 and newer
#endif
}

// Copy one layer's weights (words o * in_words + g of weights.i8) into the padded [n_pad][k_pad]
// matrix, zeros elsewhere; all threads of the block take part.
__device__ __forceinline__ void load_padded(const int* __restrict__ w, int out, int in_words, int n_pad, int k_pad,
                                            uint32_t* dst) {
    for (int i = threadIdx.x; i < n_pad * k_pad; i += blockDim.x) {
        const int o = i / k_pad, g = i % k_pad;
        dst[i] = (o < out && g < in_words) ? static_cast<uint32_t>(__ldg(w + o * in_words + g)) : 0u;
    }
}

// The per-lane pieces of a layer, shared by the kernel (mma_layer) and the host model
// (mma_layer_host): lane's A word r of tile (mt, kt), its B word r of tile (nt, kt), and the
// store of its accumulator r of tile (mt, nt).
template <int ROW>
QTP_DEV uint32_t mma_a_word(const uint32_t* act_in, int lane, int mt, int kt, int r) {
    return act_in[(16 * mt + frag_a_row(lane, r)) * ROW + 8 * kt + frag_a_kword(lane, r)];
}

template <int KT>
QTP_DEV uint32_t mma_b_word(const uint32_t* W, int lane, int nt, int kt, int r) {
    return W[(8 * nt + frag_b_col(lane)) * (8 * KT) + 8 * kt + frag_b_kword(lane, r)];
}

// WROW > 0: the wide output-layer input, int16 rows of WROW values (act_out holds them).
template <int ROW, bool HALF, bool LAST, int WROW = 0>
QTP_DEV void mma_store(int acc, int lane, int mt, int nt, int r, const float* deq, float inv_s, unsigned char* act_out,
                       const Params& prm, float* __restrict__ out, long long base, long long n) {
    const int sample = 16 * mt + frag_c_row(lane, r), o = 8 * nt + frag_c_col(lane, r);
    if (LAST) {
        if (o < kOut && base + sample < n) out[3 * (base + sample) + o] = output_value(acc, deq[o], prm);
    } else if (WROW > 0) {
        // requantize gives [0, out_qmax], out_qmax <= 2047: an int16.
        reinterpret_cast<short*>(act_out)[sample * WROW + o] =
            static_cast<short>(requantize<HALF>(acc, deq[o], inv_s, static_cast<float>(prm.out_qmax)));
    } else {
        // requantize gives [0, 127]: its byte is the int8 of the next layer's input.
        act_out[sample * ROW * 4 + o] = static_cast<unsigned char>(requantize<HALF>(acc, deq[o], inv_s));
    }
}

// One layer for the warp's 32 samples: act_in rows [32][kRow] words -> act_out rows (hidden: int8
// of the requantized outputs) or rgb (last layer). KT: K tiles; NT: N tiles.
template <int KT, int NT, int ROW, bool HALF, bool LAST, int WROW = 0>
__device__ __forceinline__ void mma_layer(const uint32_t* act_in, const uint32_t* W, const float* deq, float inv_s,
                                          unsigned char* act_out, const Params& prm, float* __restrict__ out,
                                          long long base, long long n) {
    const int lane = threadIdx.x & 31;
#pragma unroll
    for (int mt = 0; mt < 2; ++mt) {
        uint32_t a[KT][4];
#pragma unroll
        for (int kt = 0; kt < KT; ++kt)
#pragma unroll
            for (int r = 0; r < 4; ++r) a[kt][r] = mma_a_word<ROW>(act_in, lane, mt, kt, r);
#pragma unroll
        for (int nt = 0; nt < NT; ++nt) {
            int c[4] = {0, 0, 0, 0};
#pragma unroll
            for (int kt = 0; kt < KT; ++kt)
                mma_s8(c, a[kt], mma_b_word<KT>(W, lane, nt, kt, 0), mma_b_word<KT>(W, lane, nt, kt, 1));
#pragma unroll
            for (int r = 0; r < 4; ++r)
                mma_store<ROW, HALF, LAST, WROW>(c[r], lane, mt, nt, r, deq, inv_s, act_out, prm, out, base, n);
        }
    }
    __syncwarp();
}

// The output layer on the wide input, for the lane's own sample: its int16 row act[lane][HID]
// against the padded output weights W3 ([8][KW] words, row o at byte 4 KW o), then the decode.
template <int HID, int KW>
QTP_DEV void mma_wide_output(const short* act, const uint32_t* W3, const float* deq, int lane, const Params& prm,
                             float* __restrict__ out, long long base, long long n) {
    int q[HID];
QTP_UNROLL
    for (int i = 0; i < HID; ++i) q[i] = act[lane * HID + i];
    int acc[kOut];
    layer_wide<HID, kOut>(reinterpret_cast<const signed char*>(W3), 4 * KW, q, acc);
    if (base + lane < n)
QTP_UNROLL
        for (int o = 0; o < kOut; ++o) out[3 * (base + lane) + o] = output_value(acc[o], deq[o], prm);
}

// -- the host model (qtp_infer --host --kernel mma); host functions only ------------------------------------------
// mma.sync.aligned.m16n8k32.row.col.s32.s8.s8.s32 for a whole warp, written from the PTX ISA's
// table for .s8 (matrix fragments of mma.m16n8k32), not from frag_* above, so that a layout
// wrong there gives wrong bytes here. g = lane >> 2, q = lane & 3; byte j of a word is k + j.
//   A: a0 row g, k 4q; a1 row g+8, k 4q; a2 row g, k 16+4q; a3 row g+8, k 16+4q.
//   B: b0 k 4q, column g; b1 k 16+4q, column g.
//   C: c0 (g, 2q), c1 (g, 2q+1), c2 (g+8, 2q), c3 (g+8, 2q+1).
inline void mma_s8_warp_model(int (&c)[32][4], const uint32_t (&a)[32][4], const uint32_t (&b)[32][2]) {
    int A[16][32], B[32][8];
    for (int lane = 0; lane < 32; ++lane) {
        const int g = lane >> 2, q = lane & 3;
        const int a_row[4] = {g, g + 8, g, g + 8}, a_k[4] = {4 * q, 4 * q, 16 + 4 * q, 16 + 4 * q};
        for (int r = 0; r < 4; ++r)
            for (int j = 0; j < 4; ++j) A[a_row[r]][a_k[r] + j] = static_cast<int8_t>(a[lane][r] >> (8 * j));
        const int b_k[2] = {4 * q, 16 + 4 * q};
        for (int r = 0; r < 2; ++r)
            for (int j = 0; j < 4; ++j) B[b_k[r] + j][g] = static_cast<int8_t>(b[lane][r] >> (8 * j));
    }
    for (int lane = 0; lane < 32; ++lane) {
        const int g = lane >> 2, q = lane & 3;
        const int c_row[4] = {g, g, g + 8, g + 8}, c_col[4] = {2 * q, 2 * q + 1, 2 * q, 2 * q + 1};
        for (int r = 0; r < 4; ++r) {
            int sum = c[lane][r];
            for (int k = 0; k < 32; ++k) sum += A[c_row[r]][k] * B[k][c_col[r]];
            c[lane][r] = sum;
        }
    }
}

// mma_layer for a warp on the host: every lane's fragments, the warp's mma, every lane's stores.
template <int KT, int NT, int ROW, bool HALF, bool LAST, int WROW = 0>
void mma_layer_host(const uint32_t* act_in, const uint32_t* W, const float* deq, float inv_s, unsigned char* act_out,
                    const Params& prm, float* out, long long base, long long n) {
    for (int mt = 0; mt < 2; ++mt) {
        uint32_t a[KT][32][4];
        for (int kt = 0; kt < KT; ++kt)
            for (int lane = 0; lane < 32; ++lane)
                for (int r = 0; r < 4; ++r) a[kt][lane][r] = mma_a_word<ROW>(act_in, lane, mt, kt, r);
        for (int nt = 0; nt < NT; ++nt) {
            int c[32][4] = {};
            for (int kt = 0; kt < KT; ++kt) {
                uint32_t b[32][2];
                for (int lane = 0; lane < 32; ++lane)
                    for (int r = 0; r < 2; ++r) b[lane][r] = mma_b_word<KT>(W, lane, nt, kt, r);
                mma_s8_warp_model(c, a[kt], b);
            }
            for (int lane = 0; lane < 32; ++lane)
                for (int r = 0; r < 4; ++r)
                    mma_store<ROW, HALF, LAST, WROW>(c[lane][r], lane, mt, nt, r, deq, inv_s, act_out, prm, out, base,
                                                     n);
        }
    }
}

// load_padded on the host.
inline void load_padded_host(const int* w, int out, int in_words, int n_pad, int k_pad, uint32_t* dst) {
    for (int i = 0; i < n_pad * k_pad; ++i) {
        const int o = i / k_pad, g = i % k_pad;
        dst[i] = (o < out && g < in_words) ? static_cast<uint32_t>(w[o * in_words + g]) : 0u;
    }
}

}  // namespace qtp
