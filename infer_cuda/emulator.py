"""Bit-exact CPU emulator of the dp4a kernel (DESIGN §4): a vectorized numpy reference and the
compiled path (qtp_cpu.cpp through ctypes), the same contract and the same bytes.

Every step mirrors qtp_device.cuh (the one place that writes the interpolation order down):
fetch_bilinear -> quantize -> layer_int8 (int32 dot products) -> relu -> dequantize (fp32 or
half) -> requantize -> ... -> float(a4) * deq4 (-> exp(y)-1 for log1p models, by the fixed fp32
sequence qtp_expm1).

Input handling, for any batch size (the arrays broadcast over leading dims):
- uv wraps for any finite value (u - floor(u)); h2/d2 are clamped to [0, 1];
- a non-finite coordinate makes the 8 features of that plane 0 (DESIGN §4: non-finite features
  become 0), and so does a non-finite interpolated feature;
- evaluate() maps directions with pipeline.directions (half_diff, hemisphere_to_square), which sends
  a zero or non-finite direction to the pole: every input gives a defined, finite output.
"""
from __future__ import annotations

import ctypes
import os
from pathlib import Path

import numpy as np

from pipeline.directions import half_diff, hemisphere_to_square
from train.export_format import ExportedModel, load as load_export, plane_to_file_layout

DEQUANTS = ("fp32", "half")
IMPLS = ("compiled", "numpy")
ISAS = {"auto": 0, "scalar": 1, "avx2": 2, "avx512_vnni": 3}
ISA_NAMES = {v: k for k, v in ISAS.items()}
SUPPORTED_SIZES = (24, 32, 32, 32, 3)


def _threads() -> int:
    """Cores this process may run on (the compiled path splits a batch over them)."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(n, 64))


def _as_points(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float32)
    if a.shape[-1:] != (2,):
        raise ValueError(f"{name}: expected [...,2] coordinates, got shape {a.shape}")
    return a


# ------------------------------------------------------------------ numpy reference, step by step
def fetch_bilinear(plane: np.ndarray, s: np.ndarray, wrap: bool) -> np.ndarray:
    """plane [C, rows, cols] float32, s [N,2] float32 -> [N, C] float32 (order of qtp_device.cuh)."""
    f32 = np.float32
    c, rows, cols = plane.shape
    s0, s1 = s[:, 0].copy(), s[:, 1].copy()
    valid = np.isfinite(s0) & np.isfinite(s1)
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
    p = np.ascontiguousarray(plane.transpose(1, 2, 0))          # [rows, cols, C]
    ux, tx, uy, ty = ux[:, None], tx[:, None], uy[:, None], ty[:, None]
    top = p[y0, x0] * ux + p[y0, x1] * tx
    bot = p[y1, x0] * ux + p[y1, x1] * tx
    f = top * uy + bot * ty
    ok = valid[:, None] & np.isfinite(f)
    return np.where(ok, f, f32(0)).astype(np.float32, copy=False)


def quantize_f32(y: np.ndarray, inv_s: np.float32) -> np.ndarray:
    """rint(clamp(y * inv_s, -127, 127)) as float32 integers; y finite (the caller zeroes the rest).
    A product that overflows to inf is meant to clamp to 127."""
    with np.errstate(over="ignore"):
        t = y * inv_s
    np.clip(t, np.float32(-127), np.float32(127), out=t)
    return np.rint(t, out=t)


def quantize(y: np.ndarray, inv_s: np.float32) -> np.ndarray:
    """clamp(rint(y * inv_s), -127, 127) as int8."""
    return quantize_f32(y, inv_s).astype(np.int8)


def layer_int8(q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """int32 acc = sum_i q[i] * w[o][i]. Done as a float32 matmul, which is exact here: every
    product and partial sum is an integer of magnitude <= 32*127*127 = 516128 < 2^24."""
    return (q.astype(np.float32) @ w.astype(np.float32).T).astype(np.int32)


def dequantize(a: np.ndarray, deq: np.float32, dequant: str) -> np.ndarray:
    y = a.astype(np.float32) * deq
    return y.astype(np.float16).astype(np.float32) if dequant == "half" else y


def qtp_expm1(y: np.ndarray) -> np.ndarray:
    """exp(y) - 1 as the fixed fp32 operation sequence of qtp_device.cuh (qtp_expm1): library exp
    functions differ in the last bit between numpy, libm and CUDA, this one does not."""
    f32 = np.float32
    y = np.minimum(np.maximum(y.astype(np.float32), f32(-87.0)), f32(88.0))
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
    """log1p models: exp(y) - 1 (qtp_expm1); linear: y."""
    return qtp_expm1(y) if output_space == "log1p" else y


# ------------------------------------------------------------------ compiled path binding
class _QtpModel(ctypes.Structure):
    """Mirrors struct QtpModel in qtp_cpu.cpp."""
    _fields_ = [("plane", ctypes.c_void_p * 3), ("rows", ctypes.c_int32 * 3), ("cols", ctypes.c_int32 * 3),
                ("weights", ctypes.c_void_p), ("inv_s_in", ctypes.c_float * 4), ("deq", ctypes.c_float * 4),
                ("log1p", ctypes.c_int32)]


_LIB = None


def native_library():
    """The compiled emulator, built on first use when missing or stale (same rule as `make setup`)."""
    global _LIB
    if _LIB is None:
        from infer_cuda.build import build_cpu
        lib = ctypes.CDLL(str(build_cpu()))
        P, I64, I32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
        lib.qtp_features.argtypes = [P, P, P, P, I64, P, I32]
        lib.qtp_features.restype = I32
        lib.qtp_run.argtypes = [P, P, P, P, P, I64, I32, P, I32, I32]
        lib.qtp_run.restype = I32
        lib.qtp_isa_supported.argtypes = [I32]
        lib.qtp_isa_supported.restype = I32
        lib.qtp_isa_resolve.argtypes = [I32]
        lib.qtp_isa_resolve.restype = I32
        _LIB = lib
    return _LIB


def supported_isas() -> list:
    lib = native_library()
    return [n for n, v in ISAS.items() if v and lib.qtp_isa_supported(v)]


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.c_void_p)


class Emulator:
    """Integer inference of one export folder; impl 'numpy' (reference) or 'compiled'."""

    def __init__(self, model: ExportedModel, impl: str = "compiled", isa: str = "auto", threads: int | None = None):
        if impl not in IMPLS:
            raise ValueError(f"emulator impl={impl!r}, allowed {IMPLS}")
        if isa not in ISAS:
            raise ValueError(f"emulator isa={isa!r}, allowed {tuple(ISAS)}")
        self.model = model
        self.impl = impl
        self.isa = isa
        self.threads = threads or _threads()
        self.output_space = model.output_space
        self.lift = model.lift
        self._w_f32 = [np.ascontiguousarray(w.astype(np.float32).T) for w in model.weights]
        if impl == "compiled":
            if tuple(model.layer_sizes) != SUPPORTED_SIZES or any(
                    p.shape[0] != 8 for p in (model.plane_u, model.plane_h, model.plane_d)):
                raise ValueError(f"{model.folder}: compiled emulator supports layer sizes {SUPPORTED_SIZES} "
                                 f"with 8-channel planes, got {model.layer_sizes}; use impl='numpy'")
            lib = native_library()
            if isa != "auto" and not lib.qtp_isa_supported(ISAS[isa]):
                raise ValueError(f"emulator isa={isa!r} is not supported by this CPU (have {supported_isas()})")
            self._lib = lib
            # File layout [2][rows][cols][4], kept alive for the C side.
            self._planes = [plane_to_file_layout(p) for p in (model.plane_u, model.plane_h, model.plane_d)]
            self._weights = np.frombuffer(model.weights_bytes, dtype=np.int8).copy()
            m = _QtpModel()
            for k, p in enumerate(self._planes):
                m.plane[k] = p.ctypes.data
                m.rows[k], m.cols[k] = p.shape[1], p.shape[2]
            m.weights = self._weights.ctypes.data
            for l in range(4):
                m.inv_s_in[l] = float(model.inv_s_in[l])
                m.deq[l] = float(model.deq[l])
            m.log1p = 1 if model.output_space == "log1p" else 0
            self._cmodel = m

    @property
    def isa_used(self) -> str:
        if self.impl != "compiled":
            return "numpy"
        return ISA_NAMES[self._lib.qtp_isa_resolve(ISAS[self.isa])]

    # -------------------------------------------------------------- features
    def features(self, uv, h2, d2) -> np.ndarray:
        """[..., 24] float32 features [H(8), U(8), D(8)] sampled at uv, h2, d2 (square coords)."""
        uv, h2, d2 = (_as_points(a, n) for a, n in ((uv, "uv"), (h2, "h2"), (d2, "d2")))
        shape = np.broadcast_shapes(uv.shape, h2.shape, d2.shape)[:-1]
        uv, h2, d2 = (np.ascontiguousarray(np.broadcast_to(a, shape + (2,)).reshape(-1, 2)) for a in (uv, h2, d2))
        n = uv.shape[0]
        m = self.model
        if self.impl == "numpy":
            f = np.concatenate([fetch_bilinear(m.plane_h, h2, False), fetch_bilinear(m.plane_u, uv, True),
                                fetch_bilinear(m.plane_d, d2, False)], axis=1)
        else:
            f = np.empty((n, 24), np.float32)
            if n:
                self._lib.qtp_features(ctypes.byref(self._cmodel), _ptr(uv), _ptr(h2), _ptr(d2), n, _ptr(f),
                                       self.threads)
        return f.reshape(shape + (f.shape[-1],))

    # -------------------------------------------------------------- MLP
    def _check_dequant(self, dequant):
        if dequant not in DEQUANTS:
            raise ValueError(f"dequant={dequant!r}, allowed {DEQUANTS}")

    def _mlp_numpy(self, f: np.ndarray, dequant: str) -> np.ndarray:
        """mlp_trace's arithmetic without the bookkeeping: q and acc stay float32, which holds
        them exactly (integers below 2^24), so float(a) * deq is the same operation."""
        m = self.model
        f = np.where(np.isfinite(f), f, np.float32(0))
        q = quantize_f32(f, m.inv_s_in[0])
        last = len(m.weights) - 1
        for l, w in enumerate(m.weights):
            a = q @ self._w_f32[l]
            np.maximum(a, np.float32(0), out=a)
            a *= m.deq[l]
            if l == last:
                return decode(a, m.output_space)
            if dequant == "half":
                a = a.astype(np.float16).astype(np.float32)
            q = quantize_f32(a, m.inv_s_in[l + 1])

    def mlp_trace(self, features, dequant: str = "fp32") -> dict:
        """Numpy reference with every intermediate: q[l] int8 inputs of layer l, acc[l] int32,
        y[l] dequantized hidden outputs, half overflow/underflow counts per hidden layer, rgb."""
        self._check_dequant(dequant)
        m = self.model
        f = np.asarray(features, dtype=np.float32).reshape(-1, m.layer_sizes[0])
        f = np.where(np.isfinite(f), f, np.float32(0))
        q = quantize(f, m.inv_s_in[0])
        qs, accs, ys, over, under, sub = [], [], [], [], [], []
        n_layers = len(m.weights)
        for l, w in enumerate(m.weights):
            qs.append(q)
            acc = layer_int8(q, w)
            accs.append(acc)
            a = np.maximum(acc, 0)
            if l == n_layers - 1:
                rgb = decode(a.astype(np.float32) * m.deq[l], m.output_space)
                break
            y32 = a.astype(np.float32) * m.deq[l]
            y16 = y32.astype(np.float16)
            over.append(int(np.count_nonzero(np.isinf(y16))))
            under.append(int(np.count_nonzero((y32 != 0) & (y16 == 0))))
            sub.append(int(np.count_nonzero((y16 != 0) & (np.abs(y16) < np.float16(2.0 ** -14)))))
            y = y16.astype(np.float32) if dequant == "half" else y32
            ys.append(y)
            q = quantize(y, m.inv_s_in[l + 1])
        return {"q": qs, "acc": accs, "y": ys, "rgb": rgb, "half_overflow": over, "half_underflow": under,
                "half_subnormal": sub, "acc_bound": 32 * 127 * 127}

    def mlp(self, features, dequant: str = "fp32") -> np.ndarray:
        """[..., 24] features -> [..., 3] float32 RGB (decoded from log1p where the model says)."""
        self._check_dequant(dequant)
        f = np.asarray(features, dtype=np.float32)
        if f.shape[-1:] != (self.model.layer_sizes[0],):
            raise ValueError(f"mlp: expected [..., {self.model.layer_sizes[0]}] features, got {f.shape}")
        shape = f.shape[:-1]
        if self.impl == "numpy":
            return self._mlp_numpy(f.reshape(-1, f.shape[-1]), dequant).reshape(shape + (3,))
        f = np.ascontiguousarray(f.reshape(-1, f.shape[-1]))
        out = np.empty((f.shape[0], 3), np.float32)
        self._run(None, None, None, f, out, dequant)
        return out.reshape(shape + (3,))

    def _run(self, uv, h2, d2, f, out, dequant):
        n = out.shape[0]
        if not n:
            return
        p = (lambda a: None if a is None else _ptr(a))
        used = self._lib.qtp_run(ctypes.byref(self._cmodel), p(uv), p(h2), p(d2), p(f), n,
                                 1 if dequant == "half" else 0, _ptr(out), self.threads, ISAS[self.isa])
        if used < 0:
            raise RuntimeError(f"qtp_run: isa {self.isa!r} not supported here")

    def infer(self, uv, h2, d2, dequant: str = "fp32") -> np.ndarray:
        """6D inputs (uv, h2, d2) -> RGB, fused (the kernel's work per sample; the compiled path
        never materializes the features)."""
        self._check_dequant(dequant)
        if self.impl == "numpy":
            return self.mlp(self.features(uv, h2, d2), dequant)
        uv, h2, d2 = (_as_points(a, n) for a, n in ((uv, "uv"), (h2, "h2"), (d2, "d2")))
        shape = np.broadcast_shapes(uv.shape, h2.shape, d2.shape)[:-1]
        uv, h2, d2 = (np.ascontiguousarray(np.broadcast_to(a, shape + (2,)).reshape(-1, 2)) for a in (uv, h2, d2))
        out = np.empty((uv.shape[0], 3), np.float32)
        self._run(uv, h2, d2, None, out, dequant)
        return out.reshape(shape + (3,))

    # -------------------------------------------------------------- directions
    def squares(self, wi, wo):
        """(h2, d2) concentric-square coordinates of the half and difference vectors (float32)."""
        wi = np.asarray(wi, dtype=np.float32)
        wo = np.asarray(wo, dtype=np.float32)
        h, d = half_diff(wi, wo)
        return (hemisphere_to_square(h, self.lift).astype(np.float32),
                hemisphere_to_square(d, self.lift).astype(np.float32))

    def evaluate(self, uv, wi, wo, dequant: str = "fp32") -> np.ndarray:
        """RGB at texel coords uv [...,2] for light wi and view wo [...,3] (float32)."""
        h2, d2 = self.squares(wi, wo)
        return self.infer(uv, h2, d2, dequant)


def load(export_folder, impl: str = "compiled", isa: str = "auto", threads: int | None = None) -> Emulator:
    """Emulator of a validated export folder (train/export_format.py)."""
    return Emulator(load_export(Path(export_folder)), impl=impl, isa=isa, threads=threads)
