// CUDA path of the shell tracer (docs/shell.md): one thread per ray runs shell_trace.h's
// trace_one (plane patch) or trace_cylinder_one, the code the compiled CPU path runs, in float64
// with -fmad=false, so its bytes equal the numpy reference's (infer_cuda/shell.py).
//
//   qtp_shell IN OUT [REPEATS] [--host]
//
// IN and OUT are the files of shell.py's write_cuda_input / read_cuda_output. With REPEATS > 0
// the kernel is also launched REPEATS more times and one JSON line on stdout gives the median
// and spread in ms (kernel only, cudaEvent; the copies are not counted). --host runs the same
// header on this machine's CPU instead (no GPU needed): it checks the nvcc build and the file
// format where no GPU is lent.
#include <cuda_runtime.h>

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include "shell_trace.h"

namespace {

void fail(const char* what, const char* detail) {
    std::fprintf(stderr, "error: %s: %s\n", what, detail);
    std::exit(1);
}

void check(cudaError_t e, const char* what) {
    if (e != cudaSuccess) fail(what, cudaGetErrorString(e));
}

struct Input {
    int64_t r = 0, g = 0, n = 0, cap = 0, cell = 0, tiles_around = 0;
    int64_t periods = 1, mode = 0, lut_size = 0, n_offsets = 0;
    double cw = 0, h_max = 0, h_min = 0, tile_scale = 0;
    std::vector<float> height, cmax, synth_g, synth_lut, offsets;
    std::vector<double> origin, direction;
};

template <class T>
void read_exact(FILE* f, T* dst, size_t count, const char* path) {
    if (std::fread(dst, sizeof(T), count, f) != count) fail(path, "truncated input");
}

Input read_input(const char* path) {
    FILE* f = std::fopen(path, "rb");
    if (!f) fail(path, "cannot open");
    char magic[8];
    read_exact(f, magic, 8, path);
    if (std::memcmp(magic, "QTPSHIN2", 8) != 0) fail(path, "not a shell tracer input");
    Input in;
    read_exact(f, &in.r, 1, path);
    read_exact(f, &in.g, 1, path);
    read_exact(f, &in.n, 1, path);
    read_exact(f, &in.cw, 1, path);
    read_exact(f, &in.h_max, 1, path);
    read_exact(f, &in.h_min, 1, path);
    read_exact(f, &in.cap, 1, path);
    read_exact(f, &in.cell, 1, path);
    read_exact(f, &in.tiles_around, 1, path);
    read_exact(f, &in.periods, 1, path);
    read_exact(f, &in.mode, 1, path);
    read_exact(f, &in.lut_size, 1, path);
    read_exact(f, &in.n_offsets, 1, path);
    read_exact(f, &in.tile_scale, 1, path);
    const bool synth = in.mode == 2;
    if (in.r < 1 || in.r > (1 << 15) || in.periods < 1 || in.periods > 4096 || in.g < 1 ||
        in.g > in.r * in.periods + 1 || in.n < 0 || in.n > (int64_t(1) << 31) ||
        in.tiles_around < 0 || in.tiles_around > 1024 || in.mode < 0 || in.mode > 2 ||
        (in.mode == 0 && in.periods != 1) || (in.tiles_around && in.mode != 0) ||
        (synth && (in.lut_size < 1 || in.lut_size > (1 << 20) || in.n_offsets < 1 ||
                   in.n_offsets > (1 << 20) || (in.n_offsets & (in.n_offsets - 1)))) ||
        (!synth && (in.lut_size != 0 || in.n_offsets != 0)))
        fail(path, "sizes out of range");
    in.height.resize(size_t(in.r * in.r));
    in.cmax.resize(size_t(in.g * in.g));
    in.synth_g.resize(synth ? size_t(in.r * in.r) : 0);
    in.synth_lut.resize(size_t(in.lut_size));
    in.offsets.resize(size_t(2 * in.n_offsets));
    in.origin.resize(size_t(3 * in.n));
    in.direction.resize(size_t(3 * in.n));
    read_exact(f, in.height.data(), in.height.size(), path);
    read_exact(f, in.cmax.data(), in.cmax.size(), path);
    read_exact(f, in.synth_g.data(), in.synth_g.size(), path);
    read_exact(f, in.synth_lut.data(), in.synth_lut.size(), path);
    read_exact(f, in.offsets.data(), in.offsets.size(), path);
    read_exact(f, in.origin.data(), in.origin.size(), path);
    read_exact(f, in.direction.data(), in.direction.size(), path);
    if (std::fgetc(f) != EOF) fail(path, "extra bytes after the rays");
    std::fclose(f);
    return in;
}

struct Output {
    std::vector<int32_t> hit;
    std::vector<double> t, uvz;
    std::vector<int64_t> coarse, fine;
    explicit Output(int64_t n)
        : hit(size_t(n)), t(size_t(n)), uvz(size_t(3 * n)), coarse(size_t(n)), fine(size_t(n)) {}
};

QTP_HD void store(const qtp_shell::Hit& h, int64_t i, int32_t* hit, double* t, double* uvz,
                  int64_t* coarse, int64_t* fine) {
    hit[i] = h.hit;
    t[i] = h.t;
    for (int a = 0; a < 3; ++a) uvz[3 * i + a] = h.uvz[a];
    coarse[i] = h.coarse_steps;
    fine[i] = h.fine_steps;
}

QTP_HD qtp_shell::Hit trace_any(const qtp_shell::Field& f, const double* o, const double* d,
                                int64_t tiles_around) {
    return tiles_around ? qtp_shell::trace_cylinder_one(f, o, d, tiles_around)
                        : qtp_shell::trace_one(f, o, d);
}

__global__ void trace_kernel(qtp_shell::Field f, int64_t tiles_around, const double* origin,
                             const double* direction, int64_t n, int32_t* hit, double* t,
                             double* uvz, int64_t* coarse, int64_t* fine) {
    const int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
    if (i >= n) return;
    store(trace_any(f, origin + 3 * i, direction + 3 * i, tiles_around), i, hit, t, uvz, coarse,
          fine);
}

template <class T>
T* upload(const std::vector<T>& v) {
    T* p = nullptr;
    check(cudaMalloc(&p, std::max<size_t>(1, v.size()) * sizeof(T)), "cudaMalloc");
    if (!v.empty()) check(cudaMemcpy(p, v.data(), v.size() * sizeof(T), cudaMemcpyHostToDevice),
                          "copy to the device");
    return p;
}

template <class T>
T* device_zeros(size_t count) {
    T* p = nullptr;
    check(cudaMalloc(&p, std::max<size_t>(1, count) * sizeof(T)), "cudaMalloc");
    return p;
}

template <class T>
void download(std::vector<T>& dst, const T* src) {
    if (!dst.empty())
        check(cudaMemcpy(dst.data(), src, dst.size() * sizeof(T), cudaMemcpyDeviceToHost),
              "copy from the device");
}

void write_output(const char* path, const Output& o, int64_t n) {
    const std::string tmp = std::string(path) + ".tmp";
    FILE* f = std::fopen(tmp.c_str(), "wb");
    if (!f) fail(path, "cannot write");
    std::fwrite("QTPSHOT1", 1, 8, f);
    std::fwrite(&n, sizeof n, 1, f);
    std::fwrite(o.hit.data(), sizeof(int32_t), o.hit.size(), f);
    std::fwrite(o.t.data(), sizeof(double), o.t.size(), f);
    std::fwrite(o.uvz.data(), sizeof(double), o.uvz.size(), f);
    std::fwrite(o.coarse.data(), sizeof(int64_t), o.coarse.size(), f);
    std::fwrite(o.fine.data(), sizeof(int64_t), o.fine.size(), f);
    if (std::fclose(f) != 0 || std::rename(tmp.c_str(), path) != 0) fail(path, "write failed");
}

}  // namespace

int main(int argc, char** argv) {
    std::vector<const char*> pos;
    bool host = false;
    for (int i = 1; i < argc; ++i) {
        if (std::strcmp(argv[i], "--host") == 0) host = true;
        else pos.push_back(argv[i]);
    }
    if (pos.size() < 2 || pos.size() > 3) {
        std::fprintf(stderr, "usage: qtp_shell IN OUT [REPEATS] [--host]\n");
        return 2;
    }
    const int repeats = pos.size() == 3 ? std::atoi(pos[2]) : 0;
    Input in = read_input(pos[0]);
    Output out(in.n);
    qtp_shell::Field f{nullptr,    in.r,       nullptr,  in.g,    in.cw,
                       in.cap,     in.cell,    in.h_max, in.h_min, in.periods,
                       in.mode,    nullptr,    nullptr,  in.lut_size, nullptr,
                       in.n_offsets, (float)in.tile_scale};
    const bool synth = in.mode == 2;
    if (host) {
        f.height = in.height.data();
        f.cmax = in.cmax.data();
        if (synth) {
            f.synth_g = in.synth_g.data();
            f.synth_lut = in.synth_lut.data();
            f.offsets = in.offsets.data();
        }
        for (int64_t i = 0; i < in.n; ++i)
            store(trace_any(f, &in.origin[3 * i], &in.direction[3 * i], in.tiles_around), i,
                  out.hit.data(), out.t.data(), out.uvz.data(), out.coarse.data(),
                  out.fine.data());
        write_output(pos[1], out, in.n);
        return 0;
    }
    int devices = 0;
    check(cudaGetDeviceCount(&devices), "no CUDA device");
    float* d_height = upload(in.height);
    float* d_cmax = upload(in.cmax);
    float* d_synth_g = upload(in.synth_g);
    float* d_synth_lut = upload(in.synth_lut);
    float* d_offsets = upload(in.offsets);
    double* d_o = upload(in.origin);
    double* d_d = upload(in.direction);
    int32_t* d_hit = device_zeros<int32_t>(size_t(in.n));
    double* d_t = device_zeros<double>(size_t(in.n));
    double* d_uvz = device_zeros<double>(size_t(3 * in.n));
    int64_t* d_coarse = device_zeros<int64_t>(size_t(in.n));
    int64_t* d_fine = device_zeros<int64_t>(size_t(in.n));
    f.height = d_height;
    f.cmax = d_cmax;
    if (synth) {
        f.synth_g = d_synth_g;
        f.synth_lut = d_synth_lut;
        f.offsets = d_offsets;
    }
    const int block = 128;
    const unsigned grid = unsigned((in.n + block - 1) / block);
    auto launch = [&] {
        if (in.n)
            trace_kernel<<<grid, block>>>(f, in.tiles_around, d_o, d_d, in.n, d_hit, d_t, d_uvz,
                                          d_coarse, d_fine);
        check(cudaGetLastError(), "kernel launch");
    };
    launch();
    check(cudaDeviceSynchronize(), "kernel");
    download(out.hit, d_hit);
    download(out.t, d_t);
    download(out.uvz, d_uvz);
    download(out.coarse, d_coarse);
    download(out.fine, d_fine);
    write_output(pos[1], out, in.n);
    if (repeats > 0) {
        cudaEvent_t a, b;
        check(cudaEventCreate(&a), "event");
        check(cudaEventCreate(&b), "event");
        std::vector<float> ms;
        for (int k = 0; k < repeats; ++k) {
            check(cudaEventRecord(a), "record");
            launch();
            check(cudaEventRecord(b), "record");
            check(cudaEventSynchronize(b), "sync");
            float t = 0;
            check(cudaEventElapsedTime(&t, a, b), "elapsed");
            ms.push_back(t);
        }
        std::sort(ms.begin(), ms.end());
        std::printf("{\"rays\": %lld, \"repeats\": %d, \"median_ms\": %.6f, \"min_ms\": %.6f, "
                    "\"max_ms\": %.6f}\n", (long long)in.n, repeats, ms[ms.size() / 2], ms.front(),
                    ms.back());
        cudaEventDestroy(a);
        cudaEventDestroy(b);
    }
    for (void* p : {(void*)d_height, (void*)d_cmax, (void*)d_synth_g, (void*)d_synth_lut,
                    (void*)d_offsets, (void*)d_o, (void*)d_d, (void*)d_hit,
                    (void*)d_t, (void*)d_uvz, (void*)d_coarse, (void*)d_fine})
        cudaFree(p);
    return 0;
}
