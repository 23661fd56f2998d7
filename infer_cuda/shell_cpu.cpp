// Compiled CPU path of the shell tracer (docs/shell.md): shell_trace.h's trace_one over a batch of
// rays on `threads` threads. Built by `python -m infer_cuda.build shell` with -ffp-contract=off
// and called through ctypes from infer_cuda/shell.py (trace(..., backend="compiled")).
#include <cstdint>
#include <thread>
#include <vector>

#include "shell_trace.h"

extern "C" {

// origin, direction: [n][3] float64. Outputs: hit [n] int32, t [n], uvz [n][3] float64, coarse
// and fine step counts [n] int64. cmax [g][g] (g = 1 and one +inf cell: no coarse level).
// tiles_around 0: the plane patch (trace_one); k > 0: the cylinder with k tiles around
// (trace_cylinder_one; cmax is then its periodic, dilated bound). periods, mode and the synth_*
// tables: the patch's surface (shell_trace.h's Field; the cylinder takes periods 1, mode 0).
int qtp_shell_trace(const float* height, int64_t r, const float* cmax, int64_t g, double cw,
                    int64_t cap, int64_t cell, double h_max, double h_min, int64_t tiles_around,
                    int64_t periods, int64_t mode, const float* synth_g, const float* synth_lut,
                    int64_t lut_size, const float* offsets, int64_t n_offsets, float tile_scale,
                    const double* origin, const double* direction, int64_t n, int threads,
                    int32_t* hit, double* t, double* uvz, int64_t* coarse_steps,
                    int64_t* fine_steps) {
    if (r < 1 || g < 1 || n < 0 || threads < 1 || tiles_around < 0 || periods < 1 || mode < 0 ||
        mode > 2 || (mode == 0 && periods != 1) || (tiles_around && mode != 0))
        return 1;
    if (mode == 2 && (!synth_g || !synth_lut || lut_size < 1 || !offsets || n_offsets < 1 ||
                      (n_offsets & (n_offsets - 1))))
        return 1;
    const qtp_shell::Field f{height, r,       cmax,     g,        cw,      cap,       cell,
                             h_max,  h_min,   periods,  mode,     synth_g, synth_lut, lut_size,
                             offsets, n_offsets, tile_scale};
    auto run = [&](int64_t lo, int64_t hi) {
        for (int64_t i = lo; i < hi; ++i) {
            const qtp_shell::Hit h =
                tiles_around ? qtp_shell::trace_cylinder_one(f, origin + 3 * i, direction + 3 * i,
                                                             tiles_around)
                             : qtp_shell::trace_one(f, origin + 3 * i, direction + 3 * i);
            hit[i] = h.hit;
            t[i] = h.t;
            for (int a = 0; a < 3; ++a) uvz[3 * i + a] = h.uvz[a];
            coarse_steps[i] = h.coarse_steps;
            fine_steps[i] = h.fine_steps;
        }
    };
    // Interleaved chunks: grazing rays take many more steps than steep ones, and they cluster.
    const int64_t chunk = 256;
    std::vector<std::thread> pool;
    for (int w = 1; w < threads; ++w)
        pool.emplace_back([&, w] {
            for (int64_t lo = w * chunk; lo < n; lo += threads * chunk)
                run(lo, lo + chunk < n ? lo + chunk : n);
        });
    for (int64_t lo = 0; lo < n; lo += threads * chunk) run(lo, lo + chunk < n ? lo + chunk : n);
    for (auto& p : pool) p.join();
    return 0;
}

}  // extern "C"

extern "C" {

// shell_trace.h's synth_height at n points uv [n][2] (float32, in exemplar periods) -> out [n]:
// the synthesized height exactly as the tracer evaluates it (tested against
// pipeline.reference.synth_fetch on arbitrary uv, non-finite ones included).
int qtp_shell_synth_height(const float* synth_g, int64_t r, const float* synth_lut,
                           int64_t lut_size, const float* offsets, int64_t n_offsets,
                           float tile_scale, const float* uv, int64_t n, float* out) {
    if (r < 1 || lut_size < 1 || n_offsets < 1 || (n_offsets & (n_offsets - 1)) || n < 0) return 1;
    qtp_shell::Field f{};
    f.r = r;
    f.periods = 1;
    f.mode = 2;
    f.synth_g = synth_g;
    f.synth_lut = synth_lut;
    f.lut_size = lut_size;
    f.offsets = offsets;
    f.n_offsets = n_offsets;
    f.tile_scale = tile_scale;
    for (int64_t i = 0; i < n; ++i) out[i] = qtp_shell::synth_height(f, uv[2 * i], uv[2 * i + 1]);
    return 0;
}

}  // extern "C"
