// CUDA host program and kernel of quantized triple-plane inference: one thread per sample,
// int8 weights in shared memory, packed inputs (fp32, fp16 or unorm16 network inputs, or fp32
// directions; the file's magic says which), fp32 or half dequantization (qtp_device.cuh).
//   qtp_infer --export DIR [--input IN.qtpin --output OUT.qtpout] [--dequant fp32|half]
//             [--frames 1920x1080,3840x2160] [--repeats 20] [--warmup 3] [--timing-json T.json]
//             [--synthesis] [--dry-run] [--decode-out D.f32] [--lift orthographic|equal_area]
//             [--kernel dp4a|mma]
// --kernel mma runs the tensor-core variant (qtp_mma.cuh, sm_80 and newer); frames time both.
// --lift is the export's (model.json) and is needed by the dirs packing, whose directions the
// kernel maps to (h2, d2) itself (docs/contract.md, "Directions").
// --synthesis synthesizes U (format-2 exports, docs/synthesis.md); frames are then timed both ways.
// --decode-out (with --dry-run) writes the decoded float32 inputs [n][6], decoded on the host by
// the kernel's own decode_input, for a byte comparison with infer_cuda/kernel.py's unpack_inputs.
// --dry-run loads and checks every file and prints a JSON summary without touching the GPU.
// --host (with --input/--output) runs the kernel's code on this machine's CPU: dp4a, its
// per-sample qtp::infer_sample compiled for the host with host __dp4a and intrinsics
// (qtp_device.cuh), sample by sample; mma, a warp of 32 samples at a time, each lane's features
// and stores by the kernel's functions and the warp's mma.sync by a host model written from the
// PTX ISA's fragment table (qtp_mma.cuh). The kernels' arithmetic is checked byte for byte against
// the emulator where no GPU is. Every width, dequant and synthesis variant is instantiated for it.
#include <cuda_fp16.h>
#include <cuda_runtime.h>

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

#include "host_io.h"
#include "qtp_device.cuh"
#include "qtp_mma.cuh"

namespace {

constexpr int kThreads = 128;

template <int HID, bool HALF, bool SYNTH>
__global__ void __launch_bounds__(kThreads) qtp_kernel(const unsigned char* __restrict__ in, int packing, int lift, long long n,
                                                       const int* __restrict__ weights, qtp::Plane pu,
                                                       qtp::Plane ph, qtp::Plane pd, qtp::Params prm,
                                                       qtp::Synth sy, float* __restrict__ out) {
    constexpr int kWords = qtp::Net<HID>::kWeightWords;
    __shared__ int w[kWords];
    for (int i = threadIdx.x; i < kWords; i += blockDim.x) w[i] = weights[i];
    // The scales in shared memory: the per-row deq arrays are read through pointers
    // (requantize_pack), which a kernel parameter would have copied to local memory.
    __shared__ qtp::Params sprm;
    if (threadIdx.x == 0) sprm = prm;
    __syncthreads();
    const long long i = static_cast<long long>(blockIdx.x) * blockDim.x + threadIdx.x;
    if (i >= n) return;
    // The packing is the same for every thread: a uniform branch.
    float in6[6];
    qtp::decode_input(in + i * qtp::record_bytes(packing), packing, lift, in6);
    const float3 rgb = qtp::infer_sample<HID, HALF, SYNTH>(in6, pu, ph, pd, w, sprm, sy);
    out[3 * i] = rgb.x;
    out[3 * i + 1] = rgb.y;
    out[3 * i + 2] = rgb.z;
}

// The same contract with the int8 layers on tensor cores (qtp_mma.cuh): 32 samples per warp.
template <int HID, bool HALF, bool SYNTH>
__global__ void __launch_bounds__(kThreads) qtp_kernel_mma(const unsigned char* __restrict__ in, int packing, int lift,
                                                           long long n, const int* __restrict__ weights, qtp::Plane pu,
                                                           qtp::Plane ph, qtp::Plane pd, qtp::Params prm,
                                                           qtp::Synth sy, float* __restrict__ out) {
    using M = qtp::MmaNet<HID>;
    using N = qtp::Net<HID>;
    constexpr int kWarps = kThreads / 32;
    __shared__ uint32_t w[M::kWords];
    __shared__ uint32_t act[kWarps][2][32 * M::kRow];
    __shared__ short wide[kWarps][32 * HID];   // the wide output-layer input (out_qmax > 127)
    qtp::load_padded(weights + N::kWordOffset0, HID, qtp::kIn / 4, HID, M::kK0, w + M::kW0);
    qtp::load_padded(weights + N::kWordOffset1, HID, HID / 4, HID, M::kKH, w + M::kW1);
    qtp::load_padded(weights + N::kWordOffset2, HID, HID / 4, HID, M::kKH, w + M::kW2);
    qtp::load_padded(weights + N::kWordOffset3, qtp::kOut, HID / 4, M::kOutPad, M::kKH, w + M::kW3);
    const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
    uint32_t* a = act[warp][0];
    uint32_t* b = act[warp][1];
    for (int k = lane; k < 32 * M::kRow; k += 32) a[k] = b[k] = 0u;   // padding columns: defined values
    // Each output row's deq, read by lane-dependent output index in mma_store: from shared
    // memory, not indexed into the kernel's parameter struct.
    __shared__ float deq[qtp::kLayers][qtp::kMaxHid];
    for (int k = threadIdx.x; k < qtp::kLayers * qtp::kMaxHid; k += blockDim.x)
        deq[k / qtp::kMaxHid][k % qtp::kMaxHid] = prm.deq[k / qtp::kMaxHid][k % qtp::kMaxHid];
    __syncthreads();
    // Every lane of a warp takes part in the mma, so a lane past the end computes the features
    // of a valid zero input and writes nothing.
    const long long base = static_cast<long long>(blockIdx.x) * blockDim.x + 32 * warp;
    const long long i = base + lane;
    float in6[6] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
    if (i < n) qtp::decode_input(in + i * qtp::record_bytes(packing), packing, lift, in6);
    uint32_t q0[qtp::kIn / 4];
    qtp::feature_words<SYNTH>(in6, pu, ph, pd, prm, sy, q0);
#pragma unroll
    for (int g = 0; g < qtp::kIn / 4; ++g) a[lane * M::kRow + g] = q0[g];
    __syncwarp();
    unsigned char* const bytes_a = reinterpret_cast<unsigned char*>(a);
    unsigned char* const bytes_b = reinterpret_cast<unsigned char*>(b);
    qtp::mma_layer<M::kKT0, HID / 8, M::kRow, HALF, false>(a, w + M::kW0, deq[0], prm.inv_s_in[1], bytes_b, prm,
                                                            out, base, n);
    qtp::mma_layer<M::kKTH, HID / 8, M::kRow, HALF, false>(b, w + M::kW1, deq[1], prm.inv_s_in[2], bytes_a, prm,
                                                            out, base, n);
    if (prm.out_qmax > 127) {   // uniform: the output layer on the wide input, per lane
        qtp::mma_layer<M::kKTH, HID / 8, M::kRow, HALF, false, HID>(a, w + M::kW2, deq[2], prm.inv_s_in[3],
                                                                     reinterpret_cast<unsigned char*>(wide[warp]),
                                                                     prm, out, base, n);
        qtp::mma_wide_output<HID, M::kKH>(wide[warp], w + M::kW3, deq[3], lane, prm, out, base, n);
        return;
    }
    qtp::mma_layer<M::kKTH, HID / 8, M::kRow, HALF, false>(a, w + M::kW2, deq[2], prm.inv_s_in[3], bytes_b, prm,
                                                            out, base, n);
    qtp::mma_layer<M::kKTH, 1, M::kRow, HALF, true>(b, w + M::kW3, deq[3], 0.0f, nullptr, prm, out, base, n);
}

void check(cudaError_t e, const char* what) {
    if (e != cudaSuccess) {
        std::fprintf(stderr, "error: %s: %s\n", what, cudaGetErrorString(e));
        std::exit(1);
    }
}

struct Args {
    std::string export_dir, input, output, dequant = "fp32", frames, timing_json, decode_out, lift, kernel = "dp4a";
    int repeats = 20, warmup = 3;
    bool dry_run = false, synthesis = false, host = false;
};

Args parse(int argc, char** argv) {
    Args a;
    for (int i = 1; i < argc; ++i) {
        const std::string k = argv[i];
        auto val = [&]() -> std::string {
            if (i + 1 >= argc) throw qtp_host::Error("option " + k + " needs a value");
            return argv[++i];
        };
        if (k == "--export") a.export_dir = val();
        else if (k == "--input") a.input = val();
        else if (k == "--output") a.output = val();
        else if (k == "--dequant") a.dequant = val();
        else if (k == "--frames") a.frames = val();
        else if (k == "--timing-json") a.timing_json = val();
        else if (k == "--repeats") a.repeats = std::atoi(val().c_str());
        else if (k == "--warmup") a.warmup = std::atoi(val().c_str());
        else if (k == "--dry-run") a.dry_run = true;
        else if (k == "--synthesis") a.synthesis = true;
        else if (k == "--decode-out") a.decode_out = val();
        else if (k == "--lift") a.lift = val();
        else if (k == "--kernel") a.kernel = val();
        else if (k == "--host") a.host = true;
        else throw qtp_host::Error("unknown option " + k);
    }
    if (a.export_dir.empty()) throw qtp_host::Error("--export DIR is required");
    if (a.dequant != "fp32" && a.dequant != "half") throw qtp_host::Error("--dequant must be fp32 or half, got " + a.dequant);
    if (a.input.empty() != a.output.empty()) throw qtp_host::Error("--input and --output go together");
    if (a.kernel != "dp4a" && a.kernel != "mma") throw qtp_host::Error("--kernel must be dp4a or mma, got " + a.kernel);
    if (!a.lift.empty() && a.lift != "orthographic" && a.lift != "equal_area")
        throw qtp_host::Error("--lift must be orthographic or equal_area, got " + a.lift);
    if (a.repeats < 1 || a.warmup < 0) throw qtp_host::Error("--repeats must be >= 1 and --warmup >= 0");
    return a;
}

std::vector<std::pair<int, int>> parse_frames(const std::string& s) {
    std::vector<std::pair<int, int>> out;
    size_t pos = 0;
    while (pos < s.size()) {
        size_t end = s.find(',', pos);
        if (end == std::string::npos) end = s.size();
        const std::string item = s.substr(pos, end - pos);
        const size_t x = item.find('x');
        const int w = x == std::string::npos ? 0 : std::atoi(item.substr(0, x).c_str());
        const int h = x == std::string::npos ? 0 : std::atoi(item.substr(x + 1).c_str());
        if (w < 1 || h < 1) throw qtp_host::Error("--frames: cannot parse '" + item + "' (expected WxH)");
        out.emplace_back(w, h);
        pos = end + 1;
    }
    return out;
}

// Deterministic inputs for timing frames in a packing (content does not change the work):
// uniform [0,1) coordinates, or for dirs, uv in [0,1) and directions with z in [0, 1).
std::vector<unsigned char> timing_inputs(long long n, int packing) {
    const uint64_t rec_bytes = qtp_host::kRecordBytes[packing];
    std::vector<unsigned char> b(static_cast<size_t>(n) * rec_bytes);
    uint32_t state = 12345u;
    auto next = [&state]() {
        state = state * 1664525u + 1013904223u;
        return static_cast<float>(state >> 8) * (1.0f / 16777216.0f);
    };
    for (long long i = 0; i < n; ++i) {
        unsigned char* rec = b.data() + i * rec_bytes;
        if (packing == 3) {
            for (int k = 0; k < 8; ++k) {
                float x = next();
                if (k >= 2 && (k - 2) % 3 != 2) x = 2.0f * x - 1.0f;   // x, y of wo and wi in [-1, 1)
                std::memcpy(rec + 4 * k, &x, 4);
            }
            continue;
        }
        for (int k = 0; k < 6; ++k) {
            const float x = next();
            if (packing == 0) std::memcpy(rec + 4 * k, &x, 4);
            else if (packing == 1) {
                const uint16_t h = __half_as_ushort(__float2half_rn(x));
                std::memcpy(rec + 2 * k, &h, 2);
            } else if (k < 2) std::memcpy(rec + 4 * k, &x, 4);
            else {
                const uint16_t q = static_cast<uint16_t>(x * 65535.0f + 0.5f);
                std::memcpy(rec + 8 + 2 * (k - 2), &q, 2);
            }
        }
    }
    return b;
}

struct Device {
    int hidden = 32;
    int* weights = nullptr;
    float4* planes[3] = {nullptr, nullptr, nullptr};
    qtp::Plane p[3];
    qtp::Params prm;
    bool has_synth = false;
    qtp::Synth sy{};
};

template <class T>
T* to_device(const void* host, size_t bytes, const char* what) {
    T* ptr = nullptr;
    check(cudaMalloc(&ptr, bytes), what);
    check(cudaMemcpy(ptr, host, bytes, cudaMemcpyHostToDevice), what);
    return ptr;
}

Device upload(const qtp_host::HostModel& m) {
    Device d;
    d.hidden = m.sizes[1];
    std::vector<int> words(m.weights.size() / 4);
    std::memcpy(words.data(), m.weights.data(), m.weights.size());   // little-endian: bytes == words
    check(cudaMalloc(&d.weights, words.size() * 4), "cudaMalloc weights");
    check(cudaMemcpy(d.weights, words.data(), words.size() * 4, cudaMemcpyHostToDevice), "copy weights");
    for (int k = 0; k < 3; ++k) {
        const auto& hp = m.plane[k];
        check(cudaMalloc(&d.planes[k], hp.data.size() * 4), "cudaMalloc plane");
        check(cudaMemcpy(d.planes[k], hp.data.data(), hp.data.size() * 4, cudaMemcpyHostToDevice), "copy plane");
        d.p[k] = qtp::Plane{d.planes[k], hp.rows, hp.cols};
    }
    for (int l = 0; l < 4; ++l) {
        d.prm.inv_s_in[l] = m.inv_s_in[l];
        for (int o = 0; o < qtp::kMaxHid; ++o) d.prm.deq[l][o] = m.deq[l][o];
    }
    d.prm.out_space = m.out_space;
    d.prm.out_qmax = m.out_qmax;
    if (m.version >= 2) {
        d.has_synth = true;
        d.sy.g = qtp::Plane{to_device<float4>(m.synth_g.data.data(), m.synth_g.data.size() * 4, "copy synth plane"),
                            m.synth_g.rows, m.synth_g.cols};
        d.sy.lut = to_device<float>(m.synth_lut.data(), m.synth_lut.size() * 4, "copy synth LUT");
        d.sy.off = to_device<float2>(m.synth_off.data(), m.synth_off.size() * 4, "copy synth offsets");
        d.sy.lut_size = m.synth_lut_size;
        d.sy.mask = static_cast<unsigned>(m.synth_n - 1);
        d.sy.tile_scale = m.synth_tile_scale;
    }
    return d;
}

struct Inputs {
    const unsigned char* data;
    int packing;
    int lift;
};

template <int HID, bool SYNTH>
void launch_synth(const Device& d, bool half, bool mma, Inputs in, long long n, float* out) {
    const unsigned blocks = static_cast<unsigned>((n + kThreads - 1) / kThreads);
#define QTP_LAUNCH(KERNEL, HALF) \
    KERNEL<HID, HALF, SYNTH><<<blocks, kThreads>>>(in.data, in.packing, in.lift, n, d.weights, d.p[0], d.p[1], d.p[2], \
                                                   d.prm, d.sy, out)
#ifdef QTP_COMPILE_CHECK
    (void)half;
    if (mma) QTP_LAUNCH(qtp_kernel_mma, true);
    else QTP_LAUNCH(qtp_kernel, true);
#else
    if (mma) {
        if (half) QTP_LAUNCH(qtp_kernel_mma, true);
        else QTP_LAUNCH(qtp_kernel_mma, false);
    } else {
        if (half) QTP_LAUNCH(qtp_kernel, true);
        else QTP_LAUNCH(qtp_kernel, false);
    }
#endif
#undef QTP_LAUNCH
}

template <int HID>
void launch_width(const Device& d, bool half, bool synth, bool mma, Inputs in, long long n, float* out) {
    if (synth) launch_synth<HID, true>(d, half, mma, in, n, out);
    else launch_synth<HID, false>(d, half, mma, in, n, out);
}

// One instantiation per hidden width the export format allows (host_io.h checks the width).
// mma: the tensor-core kernel (sm_80 and newer; run() checks).
void launch(const Device& d, bool half, bool synth, bool mma, Inputs in, long long n, float* out) {
#ifdef QTP_COMPILE_CHECK
    // The test suite's compile check (build_cuda(compile_check=True)): one instance of each kernel,
    // width 32 with half dequant and synthesis, whose code holds every branch of the others (they
    // differ by compile-time constants only), at a tenth of the compile time. make cuda builds all.
    if (d.hidden == 32 && half && synth) {
        if (mma) launch_synth<32, true>(d, true, true, in, n, out);
        else launch_synth<32, true>(d, true, false, in, n, out);
        return;
    }
    std::fprintf(stderr, "error: a compile-check build runs width 32, half, synthesis only (make cuda builds all)\n");
    std::exit(2);
#else

    switch (d.hidden) {
        case 16: launch_width<16>(d, half, synth, mma, in, n, out); break;
        case 32: launch_width<32>(d, half, synth, mma, in, n, out); break;
        case 64: launch_width<64>(d, half, synth, mma, in, n, out); break;
        default: std::fprintf(stderr, "error: hidden width %d not instantiated\n", d.hidden); std::exit(2);
    }
#endif
}

// Median over repeats of CUDA-event time of one launch, after warm-up launches.
double time_kernel(const Device& d, bool half, bool synth, bool mma, Inputs in, long long n, float* out, int warmup,
                   int repeats) {
    for (int i = 0; i < warmup; ++i) launch(d, half, synth, mma, in, n, out);
    check(cudaDeviceSynchronize(), "warm-up");
    cudaEvent_t a, b;
    check(cudaEventCreate(&a), "event");
    check(cudaEventCreate(&b), "event");
    std::vector<double> ms;
    for (int i = 0; i < repeats; ++i) {
        check(cudaEventRecord(a), "record");
        launch(d, half, synth, mma, in, n, out);
        check(cudaEventRecord(b), "record");
        check(cudaEventSynchronize(b), "sync");
        float t = 0;
        check(cudaEventElapsedTime(&t, a, b), "elapsed");
        ms.push_back(t);
    }
    check(cudaGetLastError(), "kernel");
    cudaEventDestroy(a);
    cudaEventDestroy(b);
    std::sort(ms.begin(), ms.end());
    const size_t k = ms.size();
    return k % 2 ? ms[k / 2] : 0.5 * (ms[k / 2 - 1] + ms[k / 2]);
}

// --host: the dp4a kernel's per-sample code on the CPU, one sample after another.
struct HostCtx {
    std::vector<int> words;
    qtp::Plane p[3];
    qtp::Params prm;
    qtp::Synth sy{};
};

HostCtx host_context(const qtp_host::HostModel& m) {
    HostCtx c;
    c.words.resize(m.weights.size() / 4);
    std::memcpy(c.words.data(), m.weights.data(), m.weights.size());   // little-endian: bytes == words
    for (int k = 0; k < 3; ++k)
        c.p[k] = qtp::Plane{reinterpret_cast<const float4*>(m.plane[k].data.data()), m.plane[k].rows, m.plane[k].cols};
    for (int l = 0; l < 4; ++l) {
        c.prm.inv_s_in[l] = m.inv_s_in[l];
        for (int o = 0; o < qtp::kMaxHid; ++o) c.prm.deq[l][o] = m.deq[l][o];
    }
    c.prm.out_space = m.out_space;
    c.prm.out_qmax = m.out_qmax;
    if (m.version >= 2) {
        c.sy.g = qtp::Plane{reinterpret_cast<const float4*>(m.synth_g.data.data()), m.synth_g.rows, m.synth_g.cols};
        c.sy.lut = m.synth_lut.data();
        c.sy.off = reinterpret_cast<const float2*>(m.synth_off.data());
        c.sy.lut_size = m.synth_lut_size;
        c.sy.mask = static_cast<unsigned>(m.synth_n - 1);
        c.sy.tile_scale = m.synth_tile_scale;
    }
    return c;
}

template <int HID, bool HALF, bool SYNTH>
void host_samples(const HostCtx& c, const uint8_t* in, int packing, int lift, uint64_t n, float* out) {
    for (uint64_t i = 0; i < n; ++i) {
        float in6[6];
        qtp::decode_input(in + i * qtp::record_bytes(packing), packing, lift, in6);
        const float3 rgb = qtp::infer_sample<HID, HALF, SYNTH>(in6, c.p[0], c.p[1], c.p[2], c.words.data(), c.prm, c.sy);
        out[3 * i] = rgb.x;
        out[3 * i + 1] = rgb.y;
        out[3 * i + 2] = rgb.z;
    }
}

// The mma kernel on the host, a warp of 32 samples at a time: each lane's features and stores as
// the kernel's (the same functions), the warp's mma by the host model of the PTX ISA's layout.
template <int HID, bool HALF, bool SYNTH>
void host_mma_samples(const HostCtx& c, const uint8_t* in, int packing, int lift, uint64_t n, float* out) {
    using M = qtp::MmaNet<HID>;
    using N = qtp::Net<HID>;
    std::vector<uint32_t> w(M::kWords);
    const int* words = c.words.data();
    qtp::load_padded_host(words + N::kWordOffset0, HID, qtp::kIn / 4, HID, M::kK0, w.data() + M::kW0);
    qtp::load_padded_host(words + N::kWordOffset1, HID, HID / 4, HID, M::kKH, w.data() + M::kW1);
    qtp::load_padded_host(words + N::kWordOffset2, HID, HID / 4, HID, M::kKH, w.data() + M::kW2);
    qtp::load_padded_host(words + N::kWordOffset3, qtp::kOut, HID / 4, M::kOutPad, M::kKH, w.data() + M::kW3);
    std::vector<uint32_t> a(32 * M::kRow), b(32 * M::kRow);
    std::vector<short> wide(32 * HID);
    const long long nn = static_cast<long long>(n);
    const qtp::Params& prm = c.prm;
    for (long long base = 0; base < nn; base += 32) {
        std::fill(a.begin(), a.end(), 0u);
        std::fill(b.begin(), b.end(), 0u);
        for (int lane = 0; lane < 32; ++lane) {
            float in6[6] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
            if (base + lane < nn) qtp::decode_input(in + (base + lane) * qtp::record_bytes(packing), packing, lift, in6);
            uint32_t q0[qtp::kIn / 4];
            qtp::feature_words<SYNTH>(in6, c.p[0], c.p[1], c.p[2], prm, c.sy, q0);
            for (int g = 0; g < qtp::kIn / 4; ++g) a[lane * M::kRow + g] = q0[g];
        }
        unsigned char* ba = reinterpret_cast<unsigned char*>(a.data());
        unsigned char* bb = reinterpret_cast<unsigned char*>(b.data());
        qtp::mma_layer_host<M::kKT0, HID / 8, M::kRow, HALF, false>(a.data(), w.data() + M::kW0, prm.deq[0],
                                                                     prm.inv_s_in[1], bb, prm, out, base, nn);
        qtp::mma_layer_host<M::kKTH, HID / 8, M::kRow, HALF, false>(b.data(), w.data() + M::kW1, prm.deq[1],
                                                                     prm.inv_s_in[2], ba, prm, out, base, nn);
        if (prm.out_qmax > 127) {
            qtp::mma_layer_host<M::kKTH, HID / 8, M::kRow, HALF, false, HID>(
                a.data(), w.data() + M::kW2, prm.deq[2], prm.inv_s_in[3], reinterpret_cast<unsigned char*>(wide.data()),
                prm, out, base, nn);
            for (int lane = 0; lane < 32; ++lane)
                qtp::mma_wide_output<HID, M::kKH>(wide.data(), w.data() + M::kW3, prm.deq[3], lane, prm, out, base, nn);
            continue;
        }
        qtp::mma_layer_host<M::kKTH, HID / 8, M::kRow, HALF, false>(a.data(), w.data() + M::kW2, prm.deq[2],
                                                                     prm.inv_s_in[3], bb, prm, out, base, nn);
        qtp::mma_layer_host<M::kKTH, 1, M::kRow, HALF, true>(b.data(), w.data() + M::kW3, prm.deq[3], 0.0f, nullptr, prm,
                                                              out, base, nn);
    }
}

template <int HID, bool HALF, bool SYNTH>
void host_kernel(const HostCtx& c, bool mma, const uint8_t* in, int packing, int lift, uint64_t n, float* out) {
    if (mma) host_mma_samples<HID, HALF, SYNTH>(c, in, packing, lift, n, out);
    else host_samples<HID, HALF, SYNTH>(c, in, packing, lift, n, out);
}

template <int HID>
void host_width(const HostCtx& c, bool half, bool synth, bool mma, const uint8_t* in, int packing, int lift,
                uint64_t n, float* out) {
    if (half) {
        if (synth) host_kernel<HID, true, true>(c, mma, in, packing, lift, n, out);
        else host_kernel<HID, true, false>(c, mma, in, packing, lift, n, out);
    } else {
        if (synth) host_kernel<HID, false, true>(c, mma, in, packing, lift, n, out);
        else host_kernel<HID, false, false>(c, mma, in, packing, lift, n, out);
    }
}

void host_run(const qtp_host::HostModel& m, bool half, bool synth, bool mma, const uint8_t* in, int packing,
              int lift, uint64_t n, float* out) {
    const HostCtx c = host_context(m);
    switch (m.sizes[1]) {
        case 16: host_width<16>(c, half, synth, mma, in, packing, lift, n, out); break;
        case 32: host_width<32>(c, half, synth, mma, in, packing, lift, n, out); break;
        case 64: host_width<64>(c, half, synth, mma, in, packing, lift, n, out); break;
        default: throw qtp_host::Error("hidden width " + std::to_string(m.sizes[1]) + " not instantiated");
    }
}

int run(int argc, char** argv) {
    const Args a = parse(argc, argv);
    const qtp_host::HostModel m = qtp_host::load_export(a.export_dir);
    if (a.synthesis && m.version < 2)
        throw qtp_host::Error(a.export_dir + ": --synthesis needs a format-2 export (this one is format " +
                              std::to_string(m.version) + ")");
    uint64_t n_in = 0;
    int packing = 0;
    std::vector<uint8_t> input;
    if (!a.input.empty()) input = qtp_host::read_input(a.input, n_in, packing);
    if (!a.decode_out.empty() && (a.input.empty() || !a.dry_run))
        throw qtp_host::Error("--decode-out goes with --dry-run and --input");
    if (packing == 3 && n_in && a.lift.empty())
        throw qtp_host::Error(a.input + ": the dirs packing needs --lift (the export's lift, model.json)");
    // Timing frames of the dirs packing use the given lift, or orthographic.
    const int lift = a.lift == "equal_area" ? 1 : 0;
    const auto frames = parse_frames(a.frames);

    std::string json = "{\n  \"export\": " + qtp_host::json_string(a.export_dir) + ",\n  \"dequant\": \"" + a.dequant + "\",\n";
    json += "  \"layer_sizes\": [";
    for (int l = 0; l < 5; ++l) json += std::string(l ? ", " : "") + std::to_string(m.sizes[l]);
    json += "],\n  \"planes\": {";
    const char* pn[3] = {"u", "h", "d"};
    for (int k = 0; k < 3; ++k)
        json += std::string(k ? ", " : "") + "\"" + pn[k] + "\": [" + std::to_string(m.plane[k].rows) + ", " +
                std::to_string(m.plane[k].cols) + "]";
    json += "},\n  \"inv_s_in_bits\": [";
    for (int l = 0; l < 4; ++l) json += std::string(l ? ", " : "") + "\"" + qtp_host::hex32(m.inv_s_in_bits[l]) + "\"";
    json += "],\n  \"deq_bits\": [";
    for (int l = 0; l < 4; ++l) {   // per layer, one per output row
        json += std::string(l ? ", " : "") + "[";
        for (int o = 0; o < m.sizes[l + 1]; ++o)
            json += std::string(o ? ", " : "") + "\"" + qtp_host::hex32(m.deq_bits[l][o]) + "\"";
        json += "]";
    }
    json += "],\n  \"out_space\": " + std::to_string(m.out_space) + ",\n  \"out_qmax\": " + std::to_string(m.out_qmax) +
            ",\n  \"n_input\": " + std::to_string(n_in) + ",\n";
    if (n_in) json += "  \"packing\": \"" + std::string(qtp_host::kPackingName[packing]) + "\",\n";
    json += "  \"weights_bytes\": " + std::to_string(m.weights.size()) + ",\n";
    json += "  \"format_version\": " + std::to_string(m.version) + ",\n  \"synthesis\": " +
            std::string(a.synthesis ? "true" : "false") + ",\n";
    if (m.version >= 2)
        json += "  \"synthesis_tables\": {\"lut_size\": " + std::to_string(m.synth_lut_size) + ", \"offsets\": " +
                std::to_string(m.synth_n) + ", \"tile_scale_bits\": \"" + qtp_host::hex32(m.synth_tile_scale_bits) + "\"},\n";
    if (a.dry_run) {
        if (!a.decode_out.empty()) {
            std::vector<float> dec(n_in * 6);
            for (uint64_t i = 0; i < n_in; ++i)
                qtp::decode_input(input.data() + i * qtp_host::kRecordBytes[packing], packing, lift, dec.data() + 6 * i);
            qtp_host::write_file_atomic(a.decode_out, dec.data(), dec.size() * 4);
        }
        json += "  \"dry_run\": true\n}\n";
        std::fputs(json.c_str(), stdout);
        return 0;
    }

    if (a.host) {
        if (!n_in) throw qtp_host::Error("--host needs --input and --output");
        std::vector<float> rgb(n_in * 3);
        host_run(m, a.dequant == "half", a.synthesis, a.kernel == "mma", input.data(), packing, lift, n_in, rgb.data());
        qtp_host::write_output(a.output, rgb);
        json += "  \"host\": true, \"kernel\": \"" + a.kernel + "\"\n}\n";
        std::fputs(json.c_str(), stdout);
        return 0;
    }
    cudaDeviceProp prop;
    int dev = 0;
    check(cudaGetDevice(&dev), "cudaGetDevice");
    check(cudaGetDeviceProperties(&prop, dev), "cudaGetDeviceProperties");
    json += "  \"device\": " + qtp_host::json_string(prop.name) + ",\n  \"sm\": \"" + std::to_string(prop.major) + "." +
            std::to_string(prop.minor) + "\",\n  \"repeats\": " + std::to_string(a.repeats) +
            ",\n  \"warmup\": " + std::to_string(a.warmup) + ",\n";
    const Device d = upload(m);
    const bool half = a.dequant == "half";
    const bool tensor_cores = prop.major >= 8;   // mma.sync m16n8k32 s8: sm_80 and newer
    if (a.kernel == "mma" && !tensor_cores)
        throw qtp_host::Error(std::string("--kernel mma needs sm_80 or newer; this GPU is sm_") +
                              std::to_string(prop.major) + std::to_string(prop.minor));
    const bool mma = a.kernel == "mma";
    json += "  \"kernel\": \"" + a.kernel + "\",\n";

    if (n_in) {
        unsigned char* din = nullptr;
        float* dout = nullptr;
        check(cudaMalloc(&din, input.size()), "cudaMalloc input");
        check(cudaMalloc(&dout, n_in * 12), "cudaMalloc output");
        check(cudaMemcpy(din, input.data(), input.size(), cudaMemcpyHostToDevice), "copy input");
        const double ms = time_kernel(d, half, a.synthesis, mma, Inputs{din, packing, lift}, static_cast<long long>(n_in),
                                      dout, a.warmup, a.repeats);
        std::vector<float> rgb(n_in * 3);
        check(cudaMemcpy(rgb.data(), dout, n_in * 12, cudaMemcpyDeviceToHost), "copy output");
        qtp_host::write_output(a.output, rgb);
        json += "  \"input_kernel_ms_median\": " + std::to_string(ms) + ",\n";
        cudaFree(din);
        cudaFree(dout);
    }
    json += "  \"frames\": [";
    bool first = true;
    for (size_t f = 0; f < frames.size(); ++f) {
        const long long n = static_cast<long long>(frames[f].first) * frames[f].second;
        for (int pk = 0; pk < qtp_host::kPackings; ++pk) {
            const std::vector<unsigned char> h = timing_inputs(n, pk);
            unsigned char* din = nullptr;
            float* dout = nullptr;
            check(cudaMalloc(&din, h.size()), "cudaMalloc frame input");
            check(cudaMalloc(&dout, n * 12), "cudaMalloc frame output");
            check(cudaMemcpy(din, h.data(), h.size(), cudaMemcpyHostToDevice), "copy frame input");
            const Inputs in{din, pk, lift};
            // Both kernels on the same inputs, side by side (the tensor-core one where the GPU has them).
            for (int kk = 0; kk < (tensor_cores ? 2 : 1); ++kk) {
                const bool km = kk == 1;
                const double t32 = time_kernel(d, false, false, km, in, n, dout, a.warmup, a.repeats);
                const double t16 = time_kernel(d, true, false, km, in, n, dout, a.warmup, a.repeats);
                json += std::string(first ? "" : ", ") + "{\"width\": " + std::to_string(frames[f].first) +
                        ", \"height\": " + std::to_string(frames[f].second) + ", \"kernel\": \"" +
                        (km ? "mma" : "dp4a") + "\", \"packing\": \"" + qtp_host::kPackingName[pk] +
                        "\", \"fp32_ms\": " + std::to_string(t32) + ", \"half_ms\": " + std::to_string(t16);
                first = false;
                if (d.has_synth) {
                    const double s32 = time_kernel(d, false, true, km, in, n, dout, a.warmup, a.repeats);
                    const double s16 = time_kernel(d, true, true, km, in, n, dout, a.warmup, a.repeats);
                    json += ", \"synth_fp32_ms\": " + std::to_string(s32) + ", \"synth_half_ms\": " + std::to_string(s16);
                }
                json += "}";
            }
            cudaFree(din);
            cudaFree(dout);
        }
    }
    json += "]\n}\n";
    if (!a.timing_json.empty()) qtp_host::write_file_atomic(a.timing_json, json.data(), json.size());
    std::fputs(json.c_str(), stdout);
    return 0;
}

}  // namespace

int main(int argc, char** argv) {
    try {
        return run(argc, argv);
    } catch (const qtp_host::Error& e) {
        std::fprintf(stderr, "error: %s\n", e.what());
        return 2;
    }
}
