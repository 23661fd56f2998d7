"""The model's arithmetic, once, in numpy: the reference every stage shares (docs/contract.md).

What lives here is a contract between stages, so no stage keeps its own copy:
- the network's shape (three 8-channel planes, a bias-free ReLU MLP 24 -> H -> H -> H -> 3 with
  H in HIDDEN_WIDTHS) and the allowed output spaces and dequant variants;
- texel_uv: the texel centres of a resolution-R image (docs/conventions.md);
- network_inputs: directions (wo, wi) -> the concentric-square coordinates (h2, d2) of the
  Rusinkiewicz half and difference vectors, as a fixed float32 sequence (qtp_normalize,
  qtp_to_square, qtp_atan4) that the compiled path and the kernel follow too;
- the integer inference contract (docs/contract.md), one numpy function per device helper of
  infer_cuda/qtp_device.cuh, with the same name and the same order of operations:

  | qtp_device.cuh        | here                  | infer_cuda/qtp_cpu.cpp           |
  |-----------------------|-----------------------|----------------------------------|
  | is_finite             | is_finite             | finite                           |
  | lerp4                 | lerp4                 | (inline in fetch8)               |
  | keep_finite           | keep_finite           | (inline in fetch8)               |
  | fetch_bilinear        | fetch_bilinear        | fetch8                           |
  | quantize              | quantize              | quantize                         |
  | pack_int8x4           | pack_int8x4           | pack_int8x4                      |
  | quantize_pack         | quantize_pack         | quantize_features                |
  | requantize            | requantize            | requant_* (per ISA)              |
  | layer_int8            | layer_int8            | mlp_block_* (per ISA)            |
  | requantize_pack       | requantize_pack       | mlp_block_* (per ISA)            |
  | layer_wide            | layer_wide            | output_layer (int16 pairs)       |
  | qtp_expm1             | qtp_expm1             | qtp_expm1, expm1_* (per ISA)     |
  | infer_sample          | infer_sample          | run_range                        |
  | qtp_sinpi             | qtp_sinpi             | qtp_sinpi                        |
  | synth_hash            | synth_hash            | synth_hash                       |
  | synth_fetch           | synth_fetch           | synth_fetch8                     |
  | qtp_atan4             | qtp_atan4             | qtp_atan4, atan4_8               |
  | qtp_normalize         | qtp_normalize         | normalize3, normalize8           |
  | qtp_to_square         | qtp_to_square         | to_square, to_square8            |
  | dir_inputs            | network_inputs        | dir_inputs, dir_inputs8          |

Every function is vectorized over samples (axis 0) and works in float32/int32 exactly as the
kernel does per sample; argument order of directions is always (wo, wi): view, then light.
"""
from __future__ import annotations

import numpy as np


CHANNELS = 8                      # per plane: two float4 layers (docs/formats.md)
PLANES = ("h", "u", "d")          # feature order [H(8), U(8), D(8)]
WRAPS = {"h": False, "u": True, "d": False}
HIDDEN_WIDTHS = (16, 32, 64)      # what the native and CUDA kernels are instantiated for
N_LAYERS = 4
QMAX = 127                        # narrow signed int8 [-127, 127]
# The output layer's input may be wider (train.output_input_bits; model.json layers[-1].in_bits):
# narrow signed b-bit integers [-(2^(b-1)-1), 2^(b-1)-1], held as int16. 12 bits at most, so that
# every accumulator of a layer of up to 64 inputs stays below 2^24 (64·2047·127 < 2^24): exact in
# int32 and in fp32 on every path. Every other layer input is int8.
INPUT_BITS = 8
OUTPUT_INPUT_BITS = (8, 9, 10, 11, 12)
# The granularity of a layer's weight scale (train.weight_scale): one per layer ("tensor"), or one
# per output row ("row"). Either way model.json stores s_w and deq per output row (format 4), so
# every path dequantizes output j of layer l with deq_l[j].
WEIGHT_SCALES = ("tensor", "row")


def qmax_of(bits: int) -> int:
    """Largest magnitude of a narrow signed `bits`-bit integer: 2^(bits-1) - 1."""
    return (1 << (int(bits) - 1)) - 1
OUTPUT_SPACES = ("linear", "log1p", "sqrt")
# The native code's number for each (QTP_OUTPUT_SPACE in quant_params.h, out_space in the kernels).
OUT_SPACE_CODES = {"linear": 0, "log1p": 1, "sqrt": 2}
DEQUANTS = ("fp32", "half")
EMULATORS = ("compiled", "numpy")  # implementations of this contract on the CPU (infer_cuda)
PACKINGS = ("fp32", "fp16", "unorm16")  # the kernel's packed inputs (infer_cuda/kernel.py)


def layer_sizes(hidden: int, channels: int = CHANNELS) -> tuple[int, ...]:
    """(3·C, H, H, H, 3): the network's layer widths."""
    return (len(PLANES) * channels, hidden, hidden, hidden, 3)


def acc_bound(fan_in: int, in_bits: int = INPUT_BITS) -> int:
    """Largest |int32 accumulator| of a layer with fan_in inputs of in_bits bits against int8
    weights: fan_in·qmax·127 (fan_in·127·127 for int8 inputs)."""
    return int(fan_in) * qmax_of(in_bits) * QMAX


def texel_uv(resolution: int) -> np.ndarray:
    """[R·R, 2] float32; row y·R + x holds ((x+0.5)/R, (y+0.5)/R) in float32 arithmetic."""
    r = int(resolution)
    c = (np.arange(r, dtype=np.float32) + np.float32(0.5)) / np.float32(r)
    uu, vv = np.meshgrid(c, c, indexing="xy")   # uu[y, x] = c[x], vv[y, x] = c[y]
    return np.stack([uu.reshape(-1), vv.reshape(-1)], axis=1).astype(np.float32)


# ------------------------------------------------------------------ directions -> network inputs
# (4/π)·atan(q) = q·P(q²) for q in [-1, 1], coefficients of P high to low; fitted here (weighted
# least squares towards minimax) with P(1) = 1 imposed, so that atan4(±1) = ±1 exactly in float32
# and the two branches of the concentric map meet on the diagonals. Max error 1.7e-7 (in units of
# π/4), monotone on every float32 in [0, 1].
ATAN4_COEFFS = (-0.005061422009021044, 0.027485523372888565, -0.07070459425449371, 0.12242978811264038,
                -0.17696498334407806, 0.2539440989494324, -0.4243670701980591, 1.2732386589050293)
LIFT_CODES = {"orthographic": 0, "equal_area": 1}


def qtp_atan4(q: np.ndarray) -> np.ndarray:
    """(4/π)·atan(q) for q in [-1, 1] as a fixed fp32 sequence: s = q·q, p = c15; p = p·s + c
    for c in (c13, ..., c1); return p·q."""
    f32 = np.float32
    q = np.asarray(q, np.float32)
    s = q * q
    p = np.full_like(q, f32(ATAN4_COEFFS[0]))
    for c in ATAN4_COEFFS[1:]:
        p = p * s + f32(c)
    return p * q


def qtp_normalize(x, y, z):
    """Unit vector of (x, y, z) in fp32: n2 = (x·x + y·y) + z·z; inv = 1 / sqrt(n2); each
    component times inv. Where n2 is 0, not finite (a component is not finite, or |w| ≳ 1.8e19
    overflows) the result is the pole (0, 0, 1)."""
    f32 = np.float32
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        n2 = (x * x + y * y) + z * z
        good = is_finite(n2) & (n2 > f32(0))
        inv = f32(1) / np.sqrt(np.where(good, n2, f32(1)))
        return (np.where(good, x * inv, f32(0)), np.where(good, y * inv, f32(0)),
                np.where(good, z * inv, f32(1)))


def qtp_to_square(x, y, z, lift_code: int) -> np.ndarray:
    """Inverse concentric map of a unit direction [..., 2] in fp32 (docs/contract.md):
    equal-area: k = 1 / sqrt(1 + |z|), x = x·k, y = y·k; rho = sqrt(x·x + y·y); rho > 1: x = x/rho,
    y = y/rho, rho = 1; major = |x| > |y| ? x : y, minor = the other; q = minor / (major == 0 ?
    1 : major); t = atan4(q); r = major < 0 ? -rho : rho; x major: (a0, a1) = (r, r·t), else
    (r·t, r); s = min(max((a + 1)·0.5, 0), 1)."""
    f32 = np.float32
    if lift_code == 1:
        k = f32(1) / np.sqrt(f32(1) + np.abs(z))
        x, y = x * k, y * k
    rho = np.sqrt(x * x + y * y)
    out = rho > f32(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(out, x / np.where(out, rho, f32(1)), x)
        y = np.where(out, y / np.where(out, rho, f32(1)), y)
        rho = np.where(out, f32(1), rho)
        xmaj = np.abs(x) > np.abs(y)
        major = np.where(xmaj, x, y)
        minor = np.where(xmaj, y, x)
        t = qtp_atan4(minor / np.where(major == f32(0), f32(1), major))
    r = np.where(major < f32(0), -rho, rho)
    rt = r * t
    a0 = np.where(xmaj, r, rt)
    a1 = np.where(xmaj, rt, r)
    s = np.empty(np.shape(x) + (2,), np.float32)
    s[..., 0] = np.minimum(np.maximum((a0 + f32(1)) * f32(0.5), f32(0)), f32(1))
    s[..., 1] = np.minimum(np.maximum((a1 + f32(1)) * f32(0.5), f32(0)), f32(1))
    return s


def network_inputs(wo, wi, lift: str):
    """(h2, d2) float32 [..., 2]: concentric-square coordinates of the Rusinkiewicz half and
    difference vectors of view wo and light wi [..., 3], as the fixed fp32 sequence of the
    contract (docs/contract.md, "Directions"), which the compiled emulator and the kernel follow
    too. wo and wi are normalized first; a zero or non-finite direction, and wo + wi = 0, give
    the pole. pipeline.directions computes the same maps in float64: they agree to 2e-6 for h2
    and to 1e-5 for d2 away from the pole of h (tests/test_infer_directions.py)."""
    if lift not in LIFT_CODES:
        raise ValueError(f"lift {lift!r} is not one of {', '.join(LIFT_CODES)}")
    f32 = np.float32
    wo, wi = np.broadcast_arrays(np.asarray(wo, np.float32), np.asarray(wi, np.float32))
    if wo.shape[-1:] != (3,):
        raise ValueError(f"network_inputs: directions must be [..., 3], got shape {wo.shape}")
    ox, oy, oz = qtp_normalize(wo[..., 0], wo[..., 1], wo[..., 2])
    ix, iy, iz = qtp_normalize(wi[..., 0], wi[..., 1], wi[..., 2])
    hx, hy, hz = qtp_normalize(ox + ix, oy + iy, oz + iz)
    rho = np.sqrt(hx * hx + hy * hy)
    pole = ~(rho > f32(0))
    with np.errstate(divide="ignore", invalid="ignore"):
        safe = np.where(pole, f32(1), rho)
        cp = np.where(pole, f32(1), hx / safe)
        sp = np.where(pole, f32(0), hy / safe)
    x = ix * cp + iy * sp
    y = iy * cp - ix * sp
    dx = x * hz - iz * rho
    dz = x * rho + iz * hz
    code = LIFT_CODES[lift]
    return qtp_to_square(hx, hy, hz, code), qtp_to_square(dx, y, dz, code)


# ------------------------------------------------------------------ the integer contract
def is_finite(f: np.ndarray) -> np.ndarray:
    """Exponent bits not all ones (the kernel's test, no float compare)."""
    return (np.asarray(f, np.float32).view(np.uint32) & np.uint32(0x7F800000)) != np.uint32(0x7F800000)


def lerp4(a: np.ndarray, wa: np.ndarray, b: np.ndarray, wb: np.ndarray) -> np.ndarray:
    """(a·wa) + (b·wb), two products and one sum, each rounded to float32."""
    return a * wa + b * wb


def keep_finite(f: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """f where the coordinate was valid and f is finite, else 0."""
    return np.where(valid[:, None] & is_finite(f), f, np.float32(0)).astype(np.float32, copy=False)


def fetch_bilinear(plane: np.ndarray, s: np.ndarray, wrap: bool) -> np.ndarray:
    """plane [C, rows, cols] float32, s [N, 2] float32 -> [N, C] float32 (steps 1-7 of the
    contract): texel centres at (i+0.5)/N, wrap (U) or clamp to edge (H, D)."""
    f32 = np.float32
    c, rows, cols = plane.shape
    s = np.asarray(s, np.float32)
    s0, s1 = s[:, 0].copy(), s[:, 1].copy()
    valid = is_finite(s0) & is_finite(s1)
    s0[~valid] = 0
    s1[~valid] = 0
    if wrap:
        s0 = s0 - np.floor(s0)
        s1 = s1 - np.floor(s1)
    else:
        s0 = np.minimum(np.maximum(s0, f32(0)), f32(1))
        s1 = np.minimum(np.maximum(s1, f32(0)), f32(1))
    x = s0 * f32(cols) - f32(0.5)
    y = s1 * f32(rows) - f32(0.5)
    xf, yf = np.floor(x), np.floor(y)
    tx, ty = x - xf, y - yf
    ux, uy = f32(1) - tx, f32(1) - ty
    ix, iy = xf.astype(np.int64), yf.astype(np.int64)
    if wrap:
        x0 = np.where(ix < 0, cols - 1, ix)
        x1 = np.where(ix + 1 >= cols, 0, ix + 1)
        y0 = np.where(iy < 0, rows - 1, iy)
        y1 = np.where(iy + 1 >= rows, 0, iy + 1)
    else:
        x0, x1 = np.maximum(ix, 0), np.minimum(ix + 1, cols - 1)
        y0, y1 = np.maximum(iy, 0), np.minimum(iy + 1, rows - 1)
    p = np.ascontiguousarray(plane.transpose(1, 2, 0), dtype=np.float32)    # [rows, cols, C]
    ux, tx, uy, ty = ux[:, None], tx[:, None], uy[:, None], ty[:, None]
    top = lerp4(p[y0, x0], ux, p[y0, x1], tx)
    bot = lerp4(p[y1, x0], ux, p[y1, x1], tx)
    return keep_finite(lerp4(top, uy, bot, ty), valid)


def features(planes: dict, uv, h2, d2, synthesis=None) -> np.ndarray:
    """[N, 3C] = [H at h2, U at uv, D at d2]; planes {'u','h','d'} -> [C, rows, cols]. With
    `synthesis` (pipeline.synthesis.Synthesis), U's features come from synth_fetch instead."""
    coords = {"h": h2, "u": uv, "d": d2}
    out = []
    for p in PLANES:
        s = np.asarray(coords[p], np.float32).reshape(-1, 2)
        if p == "u" and synthesis is not None:
            out.append(synth_fetch(synthesis.plane_g, synthesis.lut, synthesis.offsets,
                                   synthesis.tile_scale, s))
        else:
            out.append(fetch_bilinear(planes[p], s, WRAPS[p]))
    return np.concatenate(out, axis=1)


# ------------------------------------------------------------------ synthesis of U (docs/synthesis.md)
SINPI_COEFFS = (-7.37043097615242e-3, 8.214588463306427e-2, -0.5992645025253296, 2.550163984298706,
                -5.167712688446045, 3.1415927410125732)   # sin(πr) = r·P(r²), Taylor, high to low
SYNTH_EPS2 = np.float32(1e-4)     # the third term: weight² of the Gaussian mean, where both are 0
TILE_LIMIT = np.float32(16777216.0)   # 2^24: tile coordinates are clamped to ±this before int()
HASH_MUL = (0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D)       # per tile x, tile y, lattice
HASH_MIX = (0x7FEB352D, 0x846CA68B)


def qtp_sinpi(x: np.ndarray) -> np.ndarray:
    """sin(π·x) for x in [0, 1] as a fixed fp32 sequence: r = min(x, 1 - x), s = r·r,
    p = c11; p = p·s + c for c in (c9, c7, c5, c3, c1); return p·r."""
    f32 = np.float32
    x = np.asarray(x, np.float32)
    r = np.minimum(x, f32(1) - x)
    s = r * r
    p = np.full_like(r, f32(SINPI_COEFFS[0]))
    for c in SINPI_COEFFS[1:]:
        p = p * s + f32(c)
    return p * r


def synth_hash(ix: np.ndarray, iy: np.ndarray, lattice: int) -> np.ndarray:
    """uint32 hash of an int32 tile id and the lattice (0 or 1), wrapping arithmetic:
    h = x·M0 + y·M1 + k·M2; h ^= h >> 16; h *= X0; h ^= h >> 15; h *= X1; h ^= h >> 16."""
    u32 = np.uint32
    h = (np.asarray(ix).astype(np.int32).view(np.uint32) * u32(HASH_MUL[0])
         + np.asarray(iy).astype(np.int32).view(np.uint32) * u32(HASH_MUL[1])
         + u32(lattice) * u32(HASH_MUL[2]))
    h = h.astype(np.uint32)
    h ^= h >> u32(16)
    h *= u32(HASH_MIX[0])
    h ^= h >> u32(15)
    h *= u32(HASH_MIX[1])
    h ^= h >> u32(16)
    return h


def synth_fetch(plane_g: np.ndarray, lut: np.ndarray, offsets: np.ndarray, tile_scale, uv) -> np.ndarray:
    """U's synthesized features at uv [N, 2] -> [N, C] float32 (docs/contract.md, synthesis):
    two lattices of tiles (the second shifted by half a tile), one offset per tile from the
    hash, the Gaussianized plane fetched at fract(uv) + offset for each, blended with weights
    sinpi·sinpi normalized by their L2 norm (with the third term SYNTH_EPS2), then each channel's
    inverse LUT."""
    f32 = np.float32
    uv = np.asarray(uv, np.float32)
    u, v = uv[:, 0].copy(), uv[:, 1].copy()
    valid = is_finite(u) & is_finite(v)
    u[~valid] = 0
    v[~valid] = 0
    s = f32(tile_scale)
    t0 = np.minimum(np.maximum(u * s, -TILE_LIMIT), TILE_LIMIT)
    t1 = np.minimum(np.maximum(v * s, -TILE_LIMIT), TILE_LIMIT)
    fu, fv = u - np.floor(u), v - np.floor(v)
    mask = np.uint32(len(offsets) - 1)
    offsets = np.asarray(offsets, np.float32)
    w, g = [], []
    for k in (0, 1):
        a0 = t0 + f32(0.5) if k else t0
        a1 = t1 + f32(0.5) if k else t1
        c0, c1 = np.floor(a0), np.floor(a1)
        w.append(qtp_sinpi(a0 - c0) * qtp_sinpi(a1 - c1))
        j = (synth_hash(c0.astype(np.int32), c1.astype(np.int32), k) & mask).astype(np.int64)
        pos = np.stack([fu + offsets[j, 0], fv + offsets[j, 1]], axis=1)
        g.append(fetch_bilinear(plane_g, pos, True))
    wa, wb = w[0][:, None], w[1][:, None]
    inv = f32(1) / np.sqrt((w[0] * w[0] + w[1] * w[1]) + SYNTH_EPS2)
    half = f32(0.5)
    z = (wa * (g[0] - half) + wb * (g[1] - half)) * inv[:, None] + half
    z = np.minimum(np.maximum(z, f32(0)), f32(1))
    n_lut = lut.shape[1]
    x = np.minimum(np.maximum(z * f32(n_lut) - half, f32(0)), f32(n_lut - 1))
    xf = np.floor(x)
    t = x - xf
    i0 = xf.astype(np.int64)
    i1 = np.minimum(i0 + 1, n_lut - 1)
    ch = np.arange(lut.shape[0])[None, :]
    lut = np.asarray(lut, np.float32)
    out = lut[ch, i0] * (f32(1) - t) + lut[ch, i1] * t
    return keep_finite(out, valid)


def quantize(y: np.ndarray, inv_s: np.float32, qmax: int = QMAX) -> np.ndarray:
    """int(rint(clamp(y·inv_s, -qmax, qmax))) as int32 (qmax 127: int8); a product that
    overflows to inf clamps."""
    with np.errstate(over="ignore", invalid="ignore"):
        t = np.asarray(y, np.float32) * np.float32(inv_s)
    t = np.minimum(np.maximum(t, np.float32(-qmax)), np.float32(qmax))
    return np.rint(t).astype(np.int32)


def pack_int8x4(q: np.ndarray) -> np.ndarray:
    """[..., 4k] integers in [-127, 127] -> [..., k] uint32 words, byte j of word g = q[4g + j]
    (little-endian: the operand layout of dp4a)."""
    b = np.ascontiguousarray(np.asarray(q).astype(np.int8))
    return b.view("<u4").astype(np.uint32)


def unpack_int8x4(words: np.ndarray) -> np.ndarray:
    """Inverse of pack_int8x4: [..., k] uint32 -> [..., 4k] int8."""
    return np.ascontiguousarray(np.asarray(words, "<u4")).view(np.int8)


def quantize_pack(f: np.ndarray, inv_s: np.float32) -> np.ndarray:
    """Layer-1 input words: quantize then pack, 4 channels per word ([N, 4k] -> [N, k])."""
    return pack_int8x4(quantize(f, inv_s))


def dequantize(acc: np.ndarray, deq) -> np.ndarray:
    """relu and dequantize: y[n, o] = float(max(acc[n, o], 0))·deq[o] in fp32, deq the layer's
    float32 [OUT] (one per output row; a scalar serves every row)."""
    return np.maximum(acc, 0).astype(np.float32) * np.asarray(deq, np.float32)


def requantize(acc: np.ndarray, deq, inv_s: np.float32, half: bool,
               qmax: int = QMAX) -> np.ndarray:
    """relu, dequantize (fp32, or rounded through half), requantize: y = float(max(acc, 0))·deq
    (deq[o] for output o); half: y = float(half_rn(y)); q = quantize(y, inv_s, qmax)."""
    y = dequantize(acc, deq)
    if half:
        with np.errstate(over="ignore"):
            y = y.astype(np.float16).astype(np.float32)
    return quantize(y, inv_s, qmax)


def layer_int8(w_words: np.ndarray, in_words: np.ndarray) -> np.ndarray:
    """acc[n, o] = Σ_i q[n, i]·w[o, i] in int32 over the packed words (w_words [OUT, IN/4],
    in_words [N, IN/4]). Computed as a float32 matmul, which is exact here: every partial sum
    is an integer of magnitude <= IN·127² < 2^24 for IN <= 64."""
    q = unpack_int8x4(in_words).astype(np.float32)
    w = unpack_int8x4(w_words).astype(np.float32)
    return (q @ w.T).astype(np.int32)


def layer_wide(w: np.ndarray, q: np.ndarray) -> np.ndarray:
    """acc[n, o] = Σ_i q[n, i]·w[o, i] in int32 for inputs wider than int8 (w int8 [OUT, IN], q
    integers [N, IN] of at most 12 bits). A float32 matmul, exact: every partial sum is an
    integer of magnitude <= IN·2047·127 < 2^24 for IN <= 64."""
    return (np.asarray(q, np.float32) @ np.asarray(w, np.float32).T).astype(np.int32)


def requantize_pack(acc: np.ndarray, deq, inv_s: np.float32, half: bool) -> np.ndarray:
    """A hidden layer's output as the next layer's input words."""
    return pack_int8x4(requantize(acc, deq, inv_s, half))


def qtp_expm1(y: np.ndarray) -> np.ndarray:
    """exp(y) - 1 as the fixed fp32 operation sequence of the contract (library exp functions
    differ in the last bit between numpy, libm and CUDA; this one does not)."""
    f32 = np.float32
    y = np.minimum(np.maximum(np.asarray(y, np.float32), f32(-87.0)), f32(88.0))
    k = np.rint(y * f32(1.44269504))
    r = y - k * f32(0.693359375)
    r = r - k * f32(-2.12194440e-4)
    p = np.full_like(r, f32(1.9875691500e-4))
    for c in (1.3981999507e-3, 8.3334519073e-3, 4.1665795894e-2, 1.6666665459e-1, 5.0000001201e-1):
        p = p * r + f32(c)
    e = p * (r * r) + r + f32(1.0)
    scale = ((k.astype(np.int32) + 127) << 23).view(np.float32)
    return e * scale - f32(1.0)


def decode(y: np.ndarray, output_space: str) -> np.ndarray:
    """Network output -> linear RGB float32: qtp_expm1(y) for log1p models, y·y (one fp32
    multiply, exact everywhere) for sqrt models, y for linear."""
    if output_space not in OUTPUT_SPACES:
        raise ValueError(f"output space {output_space!r} is not one of {', '.join(OUTPUT_SPACES)}")
    y = np.asarray(y, np.float32)
    if output_space == "log1p":
        return qtp_expm1(y)
    return y * y if output_space == "sqrt" else y


def mlp_from_features(model, f: np.ndarray, dequant: str = "fp32") -> np.ndarray:
    """The network part of the contract: features [N, 3C] -> RGB [N, 3] float32 (non-finite
    features count as 0). `model` is a pipeline.formats.export.ExportedModel."""
    if dequant not in DEQUANTS:
        raise ValueError(f"dequant {dequant!r} is not one of {', '.join(DEQUANTS)}")
    half = dequant == "half"
    f = np.asarray(f, np.float32)
    q = quantize_pack(np.where(is_finite(f), f, np.float32(0)), model.inv_s_in[0])
    last = len(model.weights) - 1
    out_bits = output_input_bits(model)
    for l, w in enumerate(model.weights):
        acc = layer_wide(w, q) if l == last and out_bits > INPUT_BITS else layer_int8(pack_int8x4(w), q)
        if l == last:
            rgb = dequantize(acc, model.deq[l])
            return decode(rgb, model.output_space)
        if l + 1 == last and out_bits > INPUT_BITS:
            q = requantize(acc, model.deq[l], model.inv_s_in[l + 1], half, qmax_of(out_bits))
        else:
            q = requantize_pack(acc, model.deq[l], model.inv_s_in[l + 1], half)


def output_input_bits(model) -> int:
    """The bits of the output layer's input (an ExportedModel's in_bits[-1]; 8 before format 3)."""
    return int(model.in_bits[-1])


def infer_sample(model, uv, h2, d2, dequant: str = "fp32", synthesis=None) -> np.ndarray:
    """The whole contract for N samples: [N, 2] coordinates (uv, h2, d2) -> RGB [N, 3] float32
    (U synthesized where `synthesis` is given)."""
    planes = {"u": model.plane_u, "h": model.plane_h, "d": model.plane_d}
    return mlp_from_features(model, features(planes, uv, h2, d2, synthesis), dequant)
