"""Bit-exact CPU emulator of the dp4a kernel (docs/contract.md): the numpy reference of
pipeline/reference.py and the compiled path (qtp_cpu.cpp through ctypes), the same contract and
the same bytes.

Input handling, for any batch size (the arrays broadcast over leading dims):
- uv wraps for any finite value (u - floor(u)); h2/d2 are clamped to [0, 1];
- a non-finite coordinate makes the 8 features of that plane 0 (non-finite features become 0),
  and so does a non-finite interpolated feature;
- evaluate(uv, wo, wi) maps directions by the contract's fixed fp32 sequence
  (pipeline.reference.network_inputs; compiled: per block of 16 samples inside the C++ path, with
  AVX2 where the CPU has it), which sends a zero or non-finite direction to the pole: every input
  gives a defined, finite output.
"""
from __future__ import annotations

import ctypes
import os
from pathlib import Path

import numpy as np

from pipeline import reference as ref
from pipeline.formats.export import ExportedModel, load as load_export, plane_to_file_layout
from pipeline.reference import DEQUANTS, EMULATORS as IMPLS, OUT_SPACE_CODES
ISAS = {"auto": 0, "scalar": 1, "avx2": 2, "avx512_vnni": 3, "avx_vnni": 4, "avx512_vnni_zmm": 5}
ISA_NAMES = {v: k for k, v in ISAS.items()}


def compiled_supports(layer_sizes) -> bool:
    """The compiled path is instantiated for 24-H-H-H-3 with H in HIDDEN_WIDTHS."""
    return tuple(layer_sizes) in {ref.layer_sizes(h) for h in ref.HIDDEN_WIDTHS}


def _threads() -> int:
    """Cores this process may run on (the compiled path splits a batch over them)."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(n, 64))


def _out_array(out, shape: tuple) -> np.ndarray:
    """A fresh [*shape, 3] float32 result, or the caller's `out` once checked."""
    if out is None:
        return np.empty(shape + (3,), np.float32)
    if not isinstance(out, np.ndarray) or out.dtype != np.float32 or out.shape != shape + (3,) \
            or not out.flags.c_contiguous or not out.flags.writeable:
        raise ValueError(f"out: expected a writeable C-contiguous float32 array of shape {shape + (3,)}, got "
                         f"{getattr(out, 'dtype', type(out).__name__)} {getattr(out, 'shape', '')}")
    return out


def _as_points(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float32)
    if a.shape[-1:] != (2,):
        raise ValueError(f"{name}: expected [...,2] coordinates, got shape {a.shape}")
    return a


# ------------------------------------------------------------------ compiled path binding
MAX_HIDDEN = max(ref.HIDDEN_WIDTHS)   # kMaxHid: each layer's deq row in QtpModel


class _QtpModel(ctypes.Structure):
    """Mirrors struct QtpModel in qtp_cpu.cpp."""
    _fields_ = [("plane", ctypes.c_void_p * 3), ("rows", ctypes.c_int32 * 3), ("cols", ctypes.c_int32 * 3),
                ("weights", ctypes.c_void_p), ("inv_s_in", ctypes.c_float * 4),
                ("deq", (ctypes.c_float * MAX_HIDDEN) * 4),
                ("out_space", ctypes.c_int32), ("hidden", ctypes.c_int32),
                ("synth_g", ctypes.c_void_p), ("synth_lut", ctypes.c_void_p), ("synth_off", ctypes.c_void_p),
                ("synth_lut_size", ctypes.c_int32), ("synth_mask", ctypes.c_int32),
                ("synth_tile_scale", ctypes.c_float), ("plane8", ctypes.c_void_p * 3), ("synth_g8", ctypes.c_void_p),
                ("flags", ctypes.c_int32), ("synth_lut1", ctypes.c_void_p), ("out_qmax", ctypes.c_int32)]


# QtpModel.flags bit 0: every table value is finite with |v| <= 2^100, so an interpolated
# feature cannot be non-finite and the SIMD path skips that check (qtp_simd.h quant_row).
# Bit 1: every table a feature is interpolated from (the planes, and with synthesis U's inverse
# look-up tables) times layer 1's input scale stays within 2^30 in magnitude, so f * inv_s
# rounds to an int32 and the VNNI paths clamp the integers instead of the floats.
FLAG_FINITE_TABLES = 1
FLAG_FEATURES_BOUNDED = 2
_FINITE_BOUND = np.float32(2.0 ** 100)
_FEATURE_BOUND = 2.0 ** 30


def _simd_layout(plane: np.ndarray, wrap: bool) -> tuple[np.ndarray, int]:
    """[C=8, rows, cols] -> [rows + 2, cols + 2, 8] float32, 32-byte aligned, and the address
    of texel (0, 0) inside it: the SIMD path loads a texel's 8 channels at once, and its
    border of one texel (wrapped around for a tiled plane, the edge repeated for a clamped
    one) holds the texels a bilinear footprint reads past the edge (qtp_simd.h Plane8)."""
    c, r, k = plane.shape
    padded = np.pad(np.transpose(np.asarray(plane, np.float32), (1, 2, 0)), ((1, 1), (1, 1), (0, 0)),
                    mode="wrap" if wrap else "edge")
    n = padded.size
    buf = np.empty(n + 8, np.float32)
    start = (-buf.ctypes.data % 32) // 4
    out = buf[start:start + n].reshape(padded.shape)
    out[...] = padded
    return out, out.ctypes.data + 4 * c * (k + 2 + 1)


def _finite_bounded(*arrays) -> bool:
    return all(bool(np.all(np.abs(a) <= _FINITE_BOUND)) for a in arrays)   # NaN compares False


def _features_bounded(inv_s: float, *arrays) -> bool:
    """Whether every feature interpolated from `arrays` (a bilinear or linear blend: within
    their largest magnitude, up to rounding) times inv_s is below 2^30 in magnitude."""
    top = max(float(np.max(np.abs(a))) if a.size else 0.0 for a in arrays)
    return bool(np.isfinite(top)) and top * abs(float(inv_s)) * (1 + 2.0 ** -20) < _FEATURE_BOUND


_LIB = None


def native_library():
    """The compiled emulator, built on first use when missing or stale (same rule as `make setup`)."""
    global _LIB
    if _LIB is None:
        from infer_cuda.build import CPU
        lib = ctypes.CDLL(str(CPU.build()))
        P, I64, I32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
        lib.qtp_features.argtypes = [P, P, P, P, I64, P, I32]
        lib.qtp_features.restype = I32
        lib.qtp_run.argtypes = [P, P, P, P, P, I64, I32, P, I32, I32]
        lib.qtp_run.restype = I32
        lib.qtp_run_dirs.argtypes = [P, P, P, P, I64, I32, I32, P, I32, I32]
        lib.qtp_run_dirs.restype = I32
        lib.qtp_dir_inputs.argtypes = [P, P, I64, I32, P, P, I32, I32]
        lib.qtp_dir_inputs.restype = I32
        lib.qtp_isa_supported.argtypes = [I32]
        lib.qtp_isa_supported.restype = I32
        lib.qtp_isa_resolve.argtypes = [I32]
        lib.qtp_isa_resolve.restype = I32
        lib.qtp_dot_bench.argtypes = [I32, I32, I32, I64, I32, ctypes.POINTER(ctypes.c_double)]
        lib.qtp_dot_bench.restype = I32
        lib.qtp_dot_chains.argtypes = [I32]
        lib.qtp_dot_chains.restype = I32
        _LIB = lib
    return _LIB


def supported_isas() -> list:
    lib = native_library()
    return [n for n, v in ISAS.items() if v and lib.qtp_isa_supported(v)]


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.c_void_p)


def resolve_synthesis(model: ExportedModel, synthesis):
    """None/False: U is tiled. True: the export's own synthesis tables (format 2). A
    pipeline.synthesis.Synthesis: those tables (e.g. offsets drawn for another curve)."""
    if synthesis is None or synthesis is False:
        return None
    if synthesis is True:
        if model.synthesis is None:
            raise ValueError(f"{model.folder}: export format {model.format_version} holds no synthesis "
                             f"tables; export again with export.format_version=2")
        return model.synthesis
    if tuple(synthesis.plane_g.shape) != tuple(model.plane_u.shape):
        raise ValueError(f"synthesis tables for a U plane of shape {synthesis.plane_g.shape}, the export's "
                         f"is {model.plane_u.shape}")
    return synthesis


class Emulator:
    """Integer inference of one export folder; impl 'numpy' (reference) or 'compiled'. With
    `synthesis` (see resolve_synthesis), U is synthesized instead of tiled (docs/synthesis.md)."""

    def __init__(self, model: ExportedModel, impl: str = "compiled", isa: str = "auto", threads: int | None = None,
                 synthesis=None):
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
        self.synthesis = resolve_synthesis(model, synthesis)
        if impl == "compiled":
            if not compiled_supports(model.layer_sizes) or any(
                    p.shape[0] != ref.CHANNELS for p in (model.plane_u, model.plane_h, model.plane_d)):
                raise ValueError(f"{model.folder}: the compiled emulator supports layer sizes 24-H-H-H-3 "
                                 f"with H in {ref.HIDDEN_WIDTHS} and 8-channel planes, got "
                                 f"{model.layer_sizes}; use impl='numpy'")
            lib = native_library()
            if isa != "auto" and not lib.qtp_isa_supported(ISAS[isa]):
                raise ValueError(f"emulator isa={isa!r} is not supported by this CPU (have {supported_isas()})")
            self._lib = lib
            # File layout [2][rows][cols][4] (the scalar path) and [rows + 2][cols + 2][8] with
            # a border (the SIMD path), kept alive for the C side.
            planes = (model.plane_u, model.plane_h, model.plane_d)
            self._planes = [plane_to_file_layout(p) for p in planes]
            self._planes8 = [_simd_layout(p, wrap=k == 0) for k, p in enumerate(planes)]   # U tiles
            self._weights = np.frombuffer(model.weights_bytes, dtype=np.int8).copy()
            m = _QtpModel()
            for k, p in enumerate(self._planes):
                m.plane[k] = p.ctypes.data
                m.rows[k], m.cols[k] = p.shape[1], p.shape[2]
            m.weights = self._weights.ctypes.data
            for l in range(4):
                m.inv_s_in[l] = float(model.inv_s_in[l])
                for j, d in enumerate(np.asarray(model.deq[l], np.float32)):   # output row j's
                    m.deq[l][j] = float(d)
            for k, (_, origin) in enumerate(self._planes8):
                m.plane8[k] = origin
            m.out_space = OUT_SPACE_CODES[model.output_space]
            m.hidden = model.layer_sizes[1]
            m.out_qmax = ref.qmax_of(ref.output_input_bits(model))
            tables = list(planes)
            feature_tables = list(planes)
            if self.synthesis is not None:
                syn = self.synthesis
                g8, g8_origin = _simd_layout(syn.plane_g, wrap=True)
                self._synth = (plane_to_file_layout(syn.plane_g), np.ascontiguousarray(syn.lut, np.float32),
                               np.ascontiguousarray(syn.offsets, np.float32), g8)
                lut = self._synth[1]
                self._synth += (np.ascontiguousarray(np.concatenate([lut, lut[:, -1:]], 1)),)
                m.synth_g, m.synth_lut, m.synth_off, _, m.synth_lut1 = (a.ctypes.data for a in self._synth)
                m.synth_g8 = g8_origin
                tables += [syn.plane_g, syn.lut]
                feature_tables.append(syn.lut)
                m.synth_lut_size = syn.lut.shape[1]
                m.synth_mask = syn.offsets.shape[0] - 1
                m.synth_tile_scale = float(syn.tile_scale)
            m.flags = FLAG_FINITE_TABLES if _finite_bounded(*tables) else 0
            if m.flags and _features_bounded(m.inv_s_in[0], *feature_tables):
                m.flags |= FLAG_FEATURES_BOUNDED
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
            f = ref.features({"u": m.plane_u, "h": m.plane_h, "d": m.plane_d}, uv, h2, d2, self.synthesis)
        else:
            f = np.empty((n, m.layer_sizes[0]), np.float32)
            if n:
                self._lib.qtp_features(ctypes.byref(self._cmodel), _ptr(uv), _ptr(h2), _ptr(d2), n, _ptr(f),
                                       self.threads)
        return f.reshape(shape + (f.shape[-1],))

    # -------------------------------------------------------------- MLP
    def _check_dequant(self, dequant):
        if dequant not in DEQUANTS:
            raise ValueError(f"dequant={dequant!r}, allowed {DEQUANTS}")

    def mlp_trace(self, features, dequant: str = "fp32") -> dict:
        """The reference's arithmetic with every intermediate: q[l] integer inputs of layer l
        (int8; int16 for a wide output-layer input), acc[l] int32, y[l] dequantized hidden
        outputs, half overflow/underflow counts per hidden layer, rgb; qmax[l] each input's
        clamp."""
        self._check_dequant(dequant)
        m = self.model
        f = np.asarray(features, dtype=np.float32).reshape(-1, m.layer_sizes[0])
        q = ref.quantize(np.where(ref.is_finite(f), f, np.float32(0)), m.inv_s_in[0])
        qs, accs, ys, over, under, sub = [], [], [], [], [], []
        n_layers = len(m.weights)
        qmax = [ref.qmax_of(b) for b in m.in_bits]
        for l, w in enumerate(m.weights):
            wide = qmax[l] > ref.QMAX
            qs.append(q.astype(np.int16 if wide else np.int8))
            acc = ref.layer_wide(w, q) if wide else ref.layer_int8(ref.pack_int8x4(w), ref.pack_int8x4(q))
            accs.append(acc)
            a = np.maximum(acc, 0)
            if l == n_layers - 1:
                rgb = ref.decode(a.astype(np.float32) * m.deq[l], m.output_space)
                break
            y32 = a.astype(np.float32) * m.deq[l]
            with np.errstate(over="ignore"):
                y16 = y32.astype(np.float16)
            over.append(int(np.count_nonzero(np.isinf(y16))))
            under.append(int(np.count_nonzero((y32 != 0) & (y16 == 0))))
            sub.append(int(np.count_nonzero((y16 != 0) & (np.abs(y16) < np.float16(2.0 ** -14)))))
            ys.append(y16.astype(np.float32) if dequant == "half" else y32)
            q = ref.requantize(acc, m.deq[l], m.inv_s_in[l + 1], dequant == "half", qmax[l + 1])
        bound = max(ref.acc_bound(n, b) for n, b in zip(m.layer_sizes[:-1], m.in_bits))
        return {"q": qs, "acc": accs, "y": ys, "rgb": rgb, "half_overflow": over, "half_underflow": under,
                "half_subnormal": sub, "acc_bound": bound, "qmax": qmax}

    def mlp(self, features, dequant: str = "fp32", out: np.ndarray | None = None) -> np.ndarray:
        """[..., 24] features -> [..., 3] float32 RGB (decoded from log1p or sqrt where the model
        says). `out` (compiled path): a C-contiguous float32 array of the result's shape to write
        into, so that repeated calls (a renderer's frames) allocate nothing."""
        self._check_dequant(dequant)
        f = np.asarray(features, dtype=np.float32)
        if f.shape[-1:] != (self.model.layer_sizes[0],):
            raise ValueError(f"mlp: expected [..., {self.model.layer_sizes[0]}] features, got {f.shape}")
        shape = f.shape[:-1]
        if self.impl == "numpy":
            rgb = ref.mlp_from_features(self.model, f.reshape(-1, f.shape[-1]), dequant).reshape(shape + (3,))
            if out is None:
                return rgb
            _out_array(out, shape)[...] = rgb
            return out
        f = np.ascontiguousarray(f.reshape(-1, f.shape[-1]))
        out = _out_array(out, shape)
        self._run(None, None, None, f, out.reshape(-1, 3), dequant)
        return out

    def _run(self, uv, h2, d2, f, out, dequant):
        n = out.shape[0]
        if not n:
            return
        p = (lambda a: None if a is None else _ptr(a))
        self._check_used("qtp_run", self._lib.qtp_run(ctypes.byref(self._cmodel), p(uv), p(h2), p(d2), p(f), n,
                                                       1 if dequant == "half" else 0, _ptr(out), self.threads,
                                                       ISAS[self.isa]))

    def _check_used(self, fn: str, used: int) -> None:
        """The compiled entry points return the ISA used, -1 for an ISA this CPU lacks, -2 for a
        hidden width not compiled."""
        if used == -2:
            raise RuntimeError(f"{fn}: hidden width {self.model.layer_sizes[1]} not compiled")
        if used == -3:
            raise RuntimeError(f"{fn}: output-layer input clamp {self._cmodel.out_qmax} outside [127, 2047]")
        if used < 0:
            raise RuntimeError(f"{fn}: isa {self.isa!r} not supported here")

    def infer(self, uv, h2, d2, dequant: str = "fp32", out: np.ndarray | None = None) -> np.ndarray:
        """6D inputs (uv, h2, d2) -> RGB, fused (the kernel's work per sample; the compiled path
        never materializes the features). `out`: as in mlp."""
        self._check_dequant(dequant)
        if self.impl == "numpy":
            return self.mlp(self.features(uv, h2, d2), dequant, out=out)
        uv, h2, d2 = (_as_points(a, n) for a, n in ((uv, "uv"), (h2, "h2"), (d2, "d2")))
        shape = np.broadcast_shapes(uv.shape, h2.shape, d2.shape)[:-1]
        uv, h2, d2 = (np.ascontiguousarray(np.broadcast_to(a, shape + (2,)).reshape(-1, 2)) for a in (uv, h2, d2))
        out = _out_array(out, shape)
        self._run(uv, h2, d2, None, out.reshape(-1, 3), dequant)
        return out

    # -------------------------------------------------------------- directions
    def _directions(self, uv, wo, wi):
        uv = _as_points(uv, "uv")
        wo, wi = (np.asarray(a, dtype=np.float32) for a in (wo, wi))
        for a, name in ((wo, "wo"), (wi, "wi")):
            if a.shape[-1:] != (3,):
                raise ValueError(f"{name}: expected [...,3] directions, got shape {a.shape}")
        shape = np.broadcast_shapes(uv.shape[:-1], wo.shape[:-1], wi.shape[:-1])
        flat = (lambda a, k: np.ascontiguousarray(np.broadcast_to(a, shape + (k,)).reshape(-1, k)))
        return shape, flat(uv, 2), flat(wo, 3), flat(wi, 3)

    def network_inputs(self, wo, wi):
        """(h2, d2) float32 [..., 2] of directions wo, wi [..., 3]: the contract's sequence
        (pipeline.reference.network_inputs), computed by this implementation."""
        if self.impl == "numpy":
            return ref.network_inputs(wo, wi, self.lift)
        shape, _, wo_f, wi_f = self._directions(np.zeros(2, np.float32), wo, wi)   # uv () broadcasts
        h2 = np.empty((wo_f.shape[0], 2), np.float32)
        d2 = np.empty_like(h2)
        if wo_f.shape[0]:
            self._check_used("qtp_dir_inputs", self._lib.qtp_dir_inputs(
                _ptr(wo_f), _ptr(wi_f), wo_f.shape[0], ref.LIFT_CODES[self.lift], _ptr(h2), _ptr(d2),
                self.threads, ISAS[self.isa]))
        return h2.reshape(shape + (2,)), d2.reshape(shape + (2,))

    def evaluate(self, uv, wo, wi, dequant: str = "fp32", out: np.ndarray | None = None) -> np.ndarray:
        """RGB at texel coords uv [...,2] for view wo and light wi [...,3] (float32; normalized
        here, zero or non-finite directions are the pole). The compiled path maps the directions
        inside the C++ loop, so the batch is read once. `out`: as in mlp."""
        self._check_dequant(dequant)
        if self.impl == "numpy":
            h2, d2 = ref.network_inputs(wo, wi, self.lift)
            return self.infer(uv, h2, d2, dequant, out=out)
        shape, uv, wo, wi = self._directions(uv, wo, wi)
        out = _out_array(out, shape)
        if uv.shape[0]:
            self._check_used("qtp_run_dirs", self._lib.qtp_run_dirs(
                ctypes.byref(self._cmodel), _ptr(uv), _ptr(wo), _ptr(wi), uv.shape[0], ref.LIFT_CODES[self.lift],
                1 if dequant == "half" else 0, _ptr(out), self.threads, ISAS[self.isa]))
        return out


def load(export_folder, impl: str = "compiled", isa: str = "auto", threads: int | None = None,
         synthesis=None) -> Emulator:
    """Emulator of a validated export folder (pipeline/formats/export.py)."""
    return Emulator(load_export(Path(export_folder)), impl=impl, isa=isa, threads=threads, synthesis=synthesis)
