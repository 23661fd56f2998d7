// Two-level height-field shell tracing, one ray at a time (docs/shell.md): the compiled CPU path
// (shell_cpu.cpp) and the CUDA kernel (shell_trace.cu) both include this file, so they run the
// same float64 operations in the same order as the numpy reference infer_cuda/shell.py::trace,
// which is what makes the three agree byte for byte. Build with no FMA contraction
// (-ffp-contract=off; nvcc -fmad=false): every line below is one IEEE-754 operation, rounded to
// nearest even. Keep this file and shell.py in step: a change to one is a change to both.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

#include "qtp_synth_scalar.h"

#ifdef __CUDACC__
#define QTP_HD __host__ __device__ inline
#else
#define QTP_HD inline
#endif

namespace qtp_shell {

struct Field {
    const float* height;  // [r][r], tile units, row y (v) then column x (u)
    int64_t r;
    const float* cmax;    // [g][g] coarse maxima (pipeline/heightfield.py); one +inf cell without
    int64_t g;            // the coarse level
    double cw;            // coarse cell width in uv (1.0 without the coarse level)
    int64_t cap;          // fine steps per cell at most
    int64_t cell;         // texels per coarse cell (the step count of a ray with no footprint)
    double h_max;
    double h_min;         // the shell's bottom: min(0, lowest height)
    // How the patch [0, 1]² shows the material (shell.py::Surface): mode 0, one period clamped at
    // the edges (the fields below unused); 1, `periods` periods, tiled (the height wraps); 2,
    // `periods` periods, synthesized with U's lattices and offsets (docs/synthesis.md).
    int64_t periods;
    int64_t mode;
    const float* synth_g;    // [r][r] Gaussianized height (mode 2)
    const float* synth_lut;  // [lut_size] its inverse look-up table
    int64_t lut_size;
    const float* offsets;    // [n_offsets][2] U's patch offsets
    int64_t n_offsets;       // a power of two
    float tile_scale;        // tiles per exemplar period
};

struct Hit {
    int32_t hit;
    double t;             // +inf for a miss
    double uvz[3];        // NaN for a miss
    int64_t coarse_steps;
    int64_t fine_steps;
};

// numpy's minimum, maximum and clip, signed zeros included (of two equal values minimum and
// maximum return the second; clip returns x itself unless it is strictly outside).
QTP_HD double dmin(double a, double b) { return a < b ? a : b; }
QTP_HD double dmax(double a, double b) { return a > b ? a : b; }
QTP_HD double clampd(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

// shell.py::bilinear for one point.
QTP_HD double bilinear(const Field& f, double u, double v) {
    const int64_t r = f.r;
    const double x = clampd(u * (double)r - 0.5, 0.0, (double)r - 1.0);
    const double y = clampd(v * (double)r - 0.5, 0.0, (double)r - 1.0);
    int64_t x0 = 0, y0 = 0;
    if (r > 1) {
        x0 = (int64_t)floor(x);
        y0 = (int64_t)floor(y);
        if (x0 > r - 2) x0 = r - 2;
        if (y0 > r - 2) y0 = r - 2;
    }
    const double fx = x - (double)x0, fy = y - (double)y0;
    const int64_t x1 = x0 + 1 < r - 1 ? x0 + 1 : r - 1, y1 = y0 + 1 < r - 1 ? y0 + 1 : r - 1;
    const float* h = f.height;
    const double top = (double)h[y0 * r + x0] * (1.0 - fx) + (double)h[y0 * r + x1] * fx;
    const double bot = (double)h[y1 * r + x0] * (1.0 - fx) + (double)h[y1 * r + x1] * fx;
    return top * (1.0 - fy) + bot * fy;
}

// -- the height of a surface of several periods, float32 as U's fetch (pipeline/reference.py) --

QTP_HD bool finite32(float x) {
    uint32_t b;
    memcpy(&b, &x, 4);
    return (b & 0x7F800000u) != 0x7F800000u;
}

// reference.fetch_bilinear with wrap, for one channel [rows][cols].
QTP_HD float fetch_wrap1(const float* p, int64_t rows, int64_t cols, float s0, float s1) {
    const bool valid = finite32(s0) && finite32(s1);
    if (!valid) s0 = s1 = 0.0f;
    s0 = s0 - floorf(s0);
    s1 = s1 - floorf(s1);
    const float x = s0 * (float)cols - 0.5f, y = s1 * (float)rows - 0.5f;
    const float xf = floorf(x), yf = floorf(y);
    const float tx = x - xf, ty = y - yf;
    const float ux = 1.0f - tx, uy = 1.0f - ty;
    const int64_t ix = (int64_t)xf, iy = (int64_t)yf;
    const int64_t x0 = ix < 0 ? cols - 1 : ix, x1 = ix + 1 >= cols ? 0 : ix + 1;
    const int64_t y0 = iy < 0 ? rows - 1 : iy, y1 = iy + 1 >= rows ? 0 : iy + 1;
    const float top = p[y0 * cols + x0] * ux + p[y0 * cols + x1] * tx;
    const float bot = p[y1 * cols + x0] * ux + p[y1 * cols + x1] * tx;
    const float out = top * uy + bot * ty;
    return (valid && finite32(out)) ? out : 0.0f;
}

// reference.synth_fetch for one channel: the synthesized height at (u, v) in periods.
QTP_HD float synth_height(const Field& f, float u, float v) {
    const bool valid = finite32(u) && finite32(v);
    if (!valid) u = v = 0.0f;
    const float lim = 16777216.0f;
    float t0 = u * f.tile_scale, t1 = v * f.tile_scale;
    t0 = t0 < -lim ? -lim : (t0 > lim ? lim : t0);
    t1 = t1 < -lim ? -lim : (t1 > lim ? lim : t1);
    const float fu = u - floorf(u), fv = v - floorf(v);
    float w[2], g[2];
    for (int k = 0; k < 2; ++k) {
        const float a0 = k ? t0 + 0.5f : t0, a1 = k ? t1 + 0.5f : t1;
        const float c0 = floorf(a0), c1 = floorf(a1);
        w[k] = qtp_synth::sinpi(a0 - c0) * qtp_synth::sinpi(a1 - c1);
        const uint32_t j = qtp_synth::hash((int32_t)c0, (int32_t)c1, (uint32_t)k) &
                           (uint32_t)(f.n_offsets - 1);
        g[k] = fetch_wrap1(f.synth_g, f.r, f.r, fu + f.offsets[2 * j], fv + f.offsets[2 * j + 1]);
    }
    const float inv = 1.0f / sqrtf((w[0] * w[0] + w[1] * w[1]) + 1e-4f);
    float z = (w[0] * (g[0] - 0.5f) + w[1] * (g[1] - 0.5f)) * inv + 0.5f;
    z = z < 0.0f ? 0.0f : (z > 1.0f ? 1.0f : z);
    const int64_t n = f.lut_size;
    float x = z * (float)n - 0.5f;
    x = x < 0.0f ? 0.0f : (x > (float)(n - 1) ? (float)(n - 1) : x);
    const float xf = floorf(x);
    const float t = x - xf;
    const int64_t i0 = (int64_t)xf, i1 = i0 + 1 > n - 1 ? n - 1 : i0 + 1;
    const float out = f.synth_lut[i0] * (1.0f - t) + f.synth_lut[i1] * t;
    return (valid && finite32(out)) ? out : 0.0f;
}

// shell.py::surface_height: the patch's height at (u, v) in [0, 1]².
QTP_HD double surface_height(const Field& f, double u, double v) {
    if (f.mode == 0) return bilinear(f, u, v);
    const float mu = (float)(u * (double)f.periods), mv = (float)(v * (double)f.periods);
    if (f.mode == 1) return (double)fetch_wrap1(f.height, f.r, f.r, mu, mv);
    return (double)synth_height(f, mu, mv);
}

// shell.py::shell_interval for one ray: false when the ray misses the box.
QTP_HD bool shell_interval(const double o[3], const double d[3], double h_max, double h_min,
                           double* enter, double* leave) {
    const double lo[3] = {0.0, 0.0, h_min}, hi[3] = {1.0, 1.0, h_max};
    double t0m = -INFINITY, t1m = INFINITY;
    for (int a = 0; a < 3; ++a) {
        double t0, t1;
        if (d[a] == 0.0) {  // parallel to the slab: inside it for all t or for none
            const bool in = o[a] >= lo[a] && o[a] <= hi[a];
            t0 = in ? -INFINITY : INFINITY;
            t1 = in ? INFINITY : -INFINITY;
        } else {
            const double inv = 1.0 / d[a];
            const double ta = (lo[a] - o[a]) * inv, tb = (hi[a] - o[a]) * inv;
            t0 = dmin(ta, tb);
            t1 = dmax(ta, tb);
        }
        t0m = dmax(t0m, t0);
        t1m = dmin(t1m, t1);
    }
    *enter = dmax(t0m, 0.0);
    *leave = t1m;
    return *enter < *leave;
}

// Height of the ray above the surface at t (shell.py::trace's `below`).
QTP_HD double above(const Field& f, const double o[3], const double d[3], double t) {
    const double qx = o[0] + d[0] * t, qy = o[1] + d[1] * t, qz = o[2] + d[2] * t;
    return qz - surface_height(f, qx, qy);
}

QTP_HD Hit trace_one(const Field& f, const double o[3], const double d[3]) {
    Hit out;
    out.hit = 0;
    out.t = INFINITY;
    out.uvz[0] = out.uvz[1] = out.uvz[2] = NAN;
    out.coarse_steps = 0;
    out.fine_steps = 0;
    double t_in, t_out;
    if (!shell_interval(o, d, f.h_max, f.h_min, &t_in, &t_out)) return out;
    const int64_t g = f.g;
    const double cw = f.cw;
    const bool has_foot = d[0] != 0.0 || d[1] != 0.0;
    const double texel = 1.0 / (double)(f.r * f.periods);  // one texel of the patch, in uv
    const double dt_texel = has_foot ? texel / dmax(fabs(d[0]), fabs(d[1])) : INFINITY;
    const double px = o[0] + d[0] * t_in, py = o[1] + d[1] * t_in;
    int64_t cx = (int64_t)clampd(floor(px / cw), 0.0, (double)(g - 1));
    int64_t cy = (int64_t)clampd(floor(py / cw), 0.0, (double)(g - 1));
    const int64_t step_x = d[0] >= 0.0 ? 1 : -1, step_y = d[1] >= 0.0 ? 1 : -1;
    const double next_x = d[0] > 0.0 ? (double)(cx + 1) * cw : (double)cx * cw;
    const double next_y = d[1] > 0.0 ? (double)(cy + 1) * cw : (double)cy * cw;
    double tmax_x = d[0] != 0.0 ? (next_x - o[0]) / d[0] : INFINITY;
    double tmax_y = d[1] != 0.0 ? (next_y - o[1]) / d[1] : INFINITY;
    const double tdel_x = d[0] != 0.0 ? cw / fabs(d[0]) : INFINITY;
    const double tdel_y = d[1] != 0.0 ? cw / fabs(d[1]) : INFINITY;
    double ta = t_in;
    for (;;) {
        double tb = dmin(dmin(tmax_x, tmax_y), t_out);
        out.coarse_steps += 1;
        const double za = o[2] + d[2] * ta, zb = o[2] + d[2] * tb;
        if (dmin(za, zb) <= (double)f.cmax[cy * g + cx]) {
            const double a = ta, b = tb;
            double steps_f = dt_texel < INFINITY ? ceil((b - a) / dt_texel) : (double)f.cell;
            steps_f = clampd(steps_f, 1.0, (double)f.cap);
            const int64_t steps = (int64_t)steps_f;
            const double dt = (b - a) / (double)steps;
            double t_prev = a;
            double f_prev = above(f, o, d, t_prev);
            out.fine_steps += 1;
            bool found = f_prev <= 0.0;  // entered below the surface: a side wall
            double t_found = found ? t_prev : INFINITY;
            for (int64_t k = 1; !found && k <= steps; ++k) {
                const double t_k = a + dt * (double)k;
                const double f_k = above(f, o, d, t_k);
                out.fine_steps += 1;
                if (f_k <= 0.0) {  // secant between the last step above and the first below
                    t_found = t_prev + (t_k - t_prev) * f_prev / (f_prev - f_k);
                    found = true;
                }
                t_prev = t_k;
                f_prev = f_k;
            }
            if (found) {
                out.hit = 1;
                out.t = t_found;
                for (int a3 = 0; a3 < 3; ++a3) out.uvz[a3] = o[a3] + d[a3] * t_found;
                return out;
            }
        }
        tb = dmin(dmin(tmax_x, tmax_y), t_out);
        if (tb >= t_out) return out;
        if (tmax_x <= tmax_y) {
            cx += step_x;
            tmax_x = tmax_x + tdel_x;
        } else {
            cy += step_y;
            tmax_y = tmax_y + tdel_y;
        }
        ta = tb;
        if (cx < 0 || cx >= g || cy < 0 || cy >= g) return out;
    }
}

// -- the cylinder (shell.py: Cylinder, atan2, trace_cylinder) --------------------------------

constexpr double kPi = 3.141592653589793;
constexpr double kTanPi12 = 0.2679491924311227;
constexpr double kSqrt3 = 1.7320508075688772;

// shell.py::atan2: the odd series of atan to x^23 after reduction to [0, tan(π/12)].
QTP_HD double atan2_series(double z, double y) {
    const double coef[12] = {1.0 / 1.0,  -1.0 / 3.0,  1.0 / 5.0,  -1.0 / 7.0,
                             1.0 / 9.0,  -1.0 / 11.0, 1.0 / 13.0, -1.0 / 15.0,
                             1.0 / 17.0, -1.0 / 19.0, 1.0 / 21.0, -1.0 / 23.0};
    const double ay = fabs(y), az = fabs(z);
    const bool swap = az > ay;
    const double num = swap ? ay : az, den = swap ? az : ay;
    const double x = den > 0.0 ? num / den : 0.0;
    const bool big = x > kTanPi12;
    const double xr = big ? (x * kSqrt3 - 1.0) / (x + kSqrt3) : x;
    const double x2 = xr * xr;
    double p = coef[11];
    for (int k = 10; k >= 0; --k) p = p * x2 + coef[k];
    double a = (big ? kPi / 6.0 : 0.0) + xr * p;
    if (swap) a = kPi / 2.0 - a;
    if (y < 0.0) a = kPi - a;
    return z < 0.0 ? -a : a;
}

// shell.py::_bilinear_periodic_v: clamped in u, periodic in v.
QTP_HD double bilinear_periodic_v(const Field& f, double u, double v) {
    const int64_t r = f.r;
    const double x = clampd(u * (double)r - 0.5, 0.0, (double)r - 1.0);
    int64_t x0 = 0;
    if (r > 1) {
        x0 = (int64_t)floor(x);
        if (x0 > r - 2) x0 = r - 2;
    }
    const double fx = x - (double)x0;
    const int64_t x1 = x0 + 1 < r - 1 ? x0 + 1 : r - 1;
    const double y = v * (double)r - 0.5;
    const double yf = floor(y);
    const double fy = y - yf;
    int64_t y0 = ((int64_t)yf) % r;
    if (y0 < 0) y0 += r;
    const int64_t y1 = (y0 + 1) % r;
    const float* h = f.height;
    const double top = (double)h[y0 * r + x0] * (1.0 - fx) + (double)h[y0 * r + x1] * fx;
    const double bot = (double)h[y1 * r + x0] * (1.0 - fx) + (double)h[y1 * r + x1] * fx;
    return top * (1.0 - fy) + bot * fy;
}

struct CylinderPoint {
    double p[3], u, v;
};

QTP_HD CylinderPoint cylinder_at(const double o[3], const double d[3], double t, double k_over) {
    CylinderPoint c;
    for (int a = 0; a < 3; ++a) c.p[a] = o[a] + d[a] * t;
    const double v = (-k_over) * atan2_series(c.p[2], c.p[1]);
    c.u = c.p[0];
    c.v = v - floor(v);
    return c;
}

QTP_HD double cylinder_above(const Field& f, const double o[3], const double d[3], double t,
                             double k_over, double r0) {
    const CylinderPoint c = cylinder_at(o, d, t, k_over);
    const double rad = sqrt(c.p[1] * c.p[1] + c.p[2] * c.p[2]);
    return (rad - r0) - bilinear_periodic_v(f, c.u, c.v);
}

// shell.py::trace_cylinder for one ray. f.cmax holds the periodic, dilated bound
// (coarse_max_periodic_v); r0 = k/(2π).
QTP_HD Hit trace_cylinder_one(const Field& f, const double o[3], const double d[3], int64_t k) {
    Hit out;
    out.hit = 0;
    out.t = INFINITY;
    out.uvz[0] = out.uvz[1] = out.uvz[2] = NAN;
    out.coarse_steps = 0;
    out.fine_steps = 0;
    const double r0 = (double)k / (2.0 * kPi);
    const double k_over = (double)k / (2.0 * kPi);
    const double r1 = r0 + f.h_max;
    const double r_bottom = r0 + f.h_min;
    const double a2 = d[1] * d[1] + d[2] * d[2];
    const double b2 = o[1] * d[1] + o[2] * d[2];
    const double c_out = o[1] * o[1] + o[2] * o[2] - r1 * r1;
    const double c_in = o[1] * o[1] + o[2] * o[2] - r_bottom * r_bottom;
    const double disc_out = b2 * b2 - a2 * c_out;
    const double disc_in = b2 * b2 - a2 * c_in;
    const double sq_out = sqrt(dmax(disc_out, 0.0));
    const double sq_in = sqrt(dmax(disc_in, 0.0));
    const double t_enter = (-b2 - sq_out) / a2;
    const double t_leave = (-b2 + sq_out) / a2;
    const double t_base = (-b2 - sq_in) / a2;
    double tx_lo, tx_hi;
    if (d[0] == 0.0) {
        const bool in = o[0] >= 0.0 && o[0] <= 1.0;
        tx_lo = in ? -INFINITY : INFINITY;
        tx_hi = in ? INFINITY : -INFINITY;
    } else {
        const double inv = 1.0 / d[0];
        const double tx0 = (0.0 - o[0]) * inv, tx1 = (1.0 - o[0]) * inv;
        tx_lo = dmin(tx0, tx1);
        tx_hi = dmax(tx0, tx1);
    }
    if (!(a2 > 0.0 && disc_out > 0.0)) return out;
    const double t_in = dmax(dmax(t_enter, tx_lo), 0.0);
    double t_out = dmin(t_leave, tx_hi);
    if (disc_in > 0.0 && t_base > t_in) t_out = dmin(t_out, t_base);
    const double length = sqrt(d[0] * d[0] + a2);
    if (!(t_in < t_out) || !(length > 0.0) || !(length < INFINITY)) return out;
    const double dt_fine = (1.0 / (double)f.r) / (length > 0.0 ? length : 1.0);
    const double dt_coarse = f.cw / (length > 0.0 ? length : 1.0);
    const int64_t g = f.g;
    double ta = t_in;
    for (;;) {
        const double a = ta;
        const double b = dmin(a + dt_coarse, t_out);
        out.coarse_steps += 1;
        const double ts = clampd((-b2) / a2, a, b);
        const double qy = o[1] + d[1] * ts, qz = o[2] + d[2] * ts;
        const double r_low = sqrt(qy * qy + qz * qz);
        const CylinderPoint ca = cylinder_at(o, d, a, k_over);
        const int64_t cu = (int64_t)clampd(floor(ca.u / f.cw), 0.0, (double)(g - 1));
        const int64_t cv = (int64_t)clampd(floor(ca.v / f.cw), 0.0, (double)(g - 1));
        if ((r_low - r0) <= (double)f.cmax[cv * g + cu]) {
            const double steps_f = clampd(ceil((b - a) / dt_fine), 1.0, (double)f.cap);
            const int64_t steps = (int64_t)steps_f;
            const double dt = (b - a) / (double)steps;
            double t_prev = a;
            double f_prev = cylinder_above(f, o, d, t_prev, k_over, r0);
            out.fine_steps += 1;
            bool found = f_prev <= 0.0;  // entered below the surface: an end face
            double t_found = found ? t_prev : INFINITY;
            for (int64_t s = 1; !found && s <= steps; ++s) {
                const double t_k = a + dt * (double)s;
                const double f_k = cylinder_above(f, o, d, t_k, k_over, r0);
                out.fine_steps += 1;
                if (f_k <= 0.0) {
                    t_found = t_prev + (t_k - t_prev) * f_prev / (f_prev - f_k);
                    found = true;
                }
                t_prev = t_k;
                f_prev = f_k;
            }
            if (found) {
                const CylinderPoint c = cylinder_at(o, d, t_found, k_over);
                const double rad = sqrt(c.p[1] * c.p[1] + c.p[2] * c.p[2]);
                out.hit = 1;
                out.t = t_found;
                out.uvz[0] = c.u;
                out.uvz[1] = c.v;
                out.uvz[2] = rad - r0;
                return out;
            }
        }
        const double b_all = dmin(ta + dt_coarse, t_out);
        if (b_all >= t_out || b_all <= ta) return out;  // the last: a step too small for t
        ta = b_all;
    }
}

}  // namespace qtp_shell
