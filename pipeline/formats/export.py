"""Writer and validating loader of the export folder of one material (docs/formats.md): int8 weights,
fp32 feature planes, quantization scales, generated C header, and (format 2) the tables of the U
plane's synthesis. Pure numpy: no torch here.

Export folder, format versions 1 and 2 (this block is the one description of the format)
=======================================================================================

File            Content (all little-endian)
--------------  ---------------------------------------------------------------------------------
model.json      format_version; layers[l] = {in, out, weight_offset, s_in, s_w, inv_s_in, deq} with
                each scale as a float and as its IEEE-754 binary32 bit pattern ("*_hex", "0x%08x");
                planes {u,h,d} = {file, channels, rows, cols, layout, addressing}; input_order
                ["h","u","d"]; lift; output_space; cosine_convention; files {name: {sha256, size}}
                for every other file; dataset_hash; config_hash; resolution; meta (all writer meta);
                format 2 also: synthesis = {tile_scale, tile_scale_hex, curve, seed, lut_size,
                n_offsets, files} (docs/synthesis.md). Format 3 (format 2 and) layers[l].in_bits:
                the bits of layer l's input, 8 for every layer but the output layer, whose input
                may have 8 to 12 (pipeline.reference.OUTPUT_INPUT_BITS; int8 otherwise: formats
                1 and 2 hold int8 inputs only). Format 4 (format 3 and) a weight scale per
                output row: layers[l].s_w, s_w_hex, deq and deq_hex are lists of OUT_l values,
                entry j for output j (formats 1-3: one number for the whole layer, which the
                loader gives every row).
weights.i8      int8, layers back to back. Layer l (IN_l inputs, OUT_l outputs) starts at byte
                off_l = sum_{k<l} OUT_k*IN_k, and w_l[o][i] is byte  off_l + o*IN_l + i  (PyTorch's
                [out][in]). For 24-32-32-32-3: off = 0, 768, 1792, 2816; total
                2912 = 24*32 + 32*32 + 32*32 + 32*3 bytes. Every IN_l and off_l is a multiple of 4,
                so the int32 word  (off_l + o*IN_l)/4 + g  holds w_l[o][4g..4g+3], byte k = input
                4g+k (little-endian): the operand of __dp4a / vpdpbusd, same bytes.
plane_X.f32     float32 [2][N_rows][N_cols][4], X in {u, h, d}: channel c of texel (row y, col x) is
                float  ((c/4)*N_rows + y)*N_cols*4 + x*4 + c%4   (two float4 layers, as a 2-layer
                float4 CUDA texture wants). In memory (ExportedModel) planes are channel-first
                [C, N_rows, N_cols]: plane[c, y, x]. The first sampling coordinate picks the column
                x, the second the row y; texel centres at (i+0.5)/N. U wraps, H and D clamp to edge.
quant_params.h  generated C/C++/CUDA header: sizes, and every scale as a #define of its bit pattern
                (QTP_INV_S_IN_<l>_BITS, QTP_DEQ_<l>_BITS; format 4 QTP_DEQ_<l>_<j>_BITS and
                QTP_S_W_<l>_<j>_BITS for output row j) plus constexpr floats in C++ through a bit
                cast (qtp_params::inv_s_in[l]; deq[l], or format 4 deq_<l>[j]).
synth_u.f32     (format 2) the Gaussianized U plane, U's shape and plane_u.f32's layout; wraps.
synth_lut.f32   (format 2) float32 [C][L]: channel c's inverse look-up table, L = lut_size.
synth_offsets.f32  (format 2) float32 [n][2]: patch offsets (x, y) in periods of U, n a power of 2.
height.f32      (optional, any format) float32 [R][R]: the material's height field in tile units
                (the patch is 1×1), texel (row y, col x) at u = ((x+0.5)/R, (y+0.5)/R), row 0 is v
                smallest; the shell tracer (docs/shell.md) samples it bilinearly, clamped at edges.
height_coarse.f32  (with height.f32) float32 [G][G], G = ceil(R/cell): per cell of cell×cell
                texels the largest height its bilinear surface reads (pipeline/heightfield.py);
                model.json height = {file, coarse_file, rows, cols, coarse_cell, coarse_rows,
                coarse_cols, h_min, h_max (+ *_hex), units, layout, addressing}. The loader
                recomputes the coarse level and refuses a file that differs.
height_synth.f32, height_synth_lut.f32  (format 2 with height.f32) float32 [R][R] and [L]: the
                height's own Gaussianized field and inverse LUT (pipeline.synthesis.height_tables),
                for the height synthesized with U's offsets (docs/synthesis.md); model.json height
                adds synth_file, synth_lut_file, synth_lut_size. The loader recomputes them and
                refuses files that differ. Exports written before them load; their tables are
                then computed from height.f32 (the same arrays).

Readers and writers
-------------------
pipeline/formats/export.py  write_export (writes all files), load (reads and validates all files)
train/export.py         builds the arrays from a trained Brevitas model, calls write_export
bench/synthetic.py      seeded random exports (test and benchmark fixtures), calls write_export
infer_cuda/emulator.py  load -> numpy reference and compiled CPU path (infer_cuda/qtp_cpu.cpp)
infer_cuda/host_io.h    C++ reader of weights.i8, plane_*.f32, synth_*.f32, quant_params.h
infer_cuda/qtp_device.cuh  consumes the weight words and plane layout on the GPU
bench/onnx_peer.py      load -> ONNX graph of the same int8 network (bench/infer_bench.py)

The scales: inv_s_in = float32(1 / s_in) and deq = float32(s_in * s_w) (per output row j:
deq[j] = float32(s_in * s_w[j])), computed here once in fp32; every consumer reads the stored bit
patterns and never recomputes them (docs/contract.md). In memory (ExportedModel) s_w[l] and deq[l]
are float32 [OUT_l] in every format.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.directions import LIFTS
from pipeline.errors import UserError
from pipeline.reference import INPUT_BITS, OUT_SPACE_CODES, OUTPUT_INPUT_BITS, OUTPUT_SPACES, qmax_of
from pipeline.io import atomic_write, canonical_json, sha256_bytes, sha256_file, write_json_atomic

FORMAT_VERSION = 4                 # what write_export writes unless told otherwise
FORMAT_VERSIONS = (1, 2, 3, 4)     # what this module can write and read (export.format_version)
IN_BITS_VERSION = 3                # the first format whose layers say their input's bits
ROW_SCALES_VERSION = 4             # the first format with a weight scale per output row
MODEL_JSON = "model.json"
WEIGHTS_FILE = "weights.i8"
HEADER_FILE = "quant_params.h"
PLANE_NAMES = ("u", "h", "d")
PLANE_FILES = {p: f"plane_{p}.f32" for p in PLANE_NAMES}
PLANE_ADDRESSING = {"u": "wrap", "h": "clamp", "d": "clamp"}
EXPORT_FILES = (MODEL_JSON, WEIGHTS_FILE, *PLANE_FILES.values(), HEADER_FILE)   # every version's files
SYNTH_FILES = {"plane_g": "synth_u.f32", "lut": "synth_lut.f32", "offsets": "synth_offsets.f32"}
HEIGHT_FILES = {"height": "height.f32", "coarse": "height_coarse.f32"}
HEIGHT_SYNTH_FILES = {"synth_file": "height_synth.f32", "synth_lut_file": "height_synth_lut.f32"}
HEIGHT_ADDRESSING = "bilinear between texel centres (i+0.5)/N, clamped to edge"
INPUT_ORDER = ("h", "u", "d")  # features [H(8), U(8), D(8)] (docs/model.md)

COSINE_CONVENTION = "includes_cos_theta_i"  # BTF value, unit irradiance (docs/conventions.md)
REQUIRED_META = ("lift", "output_space", "dataset_hash", "config_hash", "resolution")
MAX_WIDTH = 4096          # a layer wider than this is not a model of this project: refuse it
MAX_PLANE = 1 << 16       # texels per side


class ExportError(UserError, ValueError):
    """A bad export folder or bad arrays given to the writer; the message names file and problem."""


@dataclass(frozen=True)
class ExportedModel:
    """A validated export folder in memory. Planes are channel-first float32 [C, rows, cols]."""
    folder: Path
    format_version: int
    layer_sizes: tuple            # (24, H, H, H, 3), pipeline.reference.layer_sizes
    weights: list                 # int8 [out, in] per layer
    in_bits: tuple                # bits of each layer's input (8, ..., 8, 8 to 12)
    s_in: np.ndarray              # float32 [L]
    s_w: tuple                    # float32 [OUT_l] per layer: output row j's weight scale
    inv_s_in: np.ndarray          # float32 [L], as stored
    deq: tuple                    # float32 [OUT_l] per layer, as stored (s_in[l] * s_w[l][j])
    plane_u: np.ndarray
    plane_h: np.ndarray
    plane_d: np.ndarray
    lift: str
    output_space: str
    meta: dict
    model_json: dict = field(repr=False)
    synthesis: object = field(default=None, repr=False)   # pipeline.synthesis.Synthesis (format 2)
    height: np.ndarray | None = field(default=None, repr=False)          # float32 [R, R] or None
    height_coarse: np.ndarray | None = field(default=None, repr=False)   # float32 [G, G] or None
    height_synth: tuple | None = field(default=None, repr=False)   # (g [R, R], lut [L]) float32

    def height_synthesis(self, synthesis=None):
        """The height synthesized with U (pipeline.synthesis.HeightSynthesis): the export's
        height tables with `synthesis`'s offsets and tile scale (None: the export's own)."""
        from pipeline.synthesis import synthesize_height
        syn = synthesis if synthesis is not None else self.synthesis
        if self.height is None or syn is None:
            raise ExportError(f"{self.folder}: the export holds no height field or no synthesis "
                              f"tables (format {self.format_version}); run the export again")
        return synthesize_height(self.height, syn, self.height_synth)

    @property
    def weights_bytes(self) -> bytes:
        return b"".join(np.ascontiguousarray(w, dtype=np.int8).tobytes() for w in self.weights)


def f32_hex(x) -> str:
    """IEEE-754 binary32 bit pattern of x as '0x%08x'."""
    return "0x%08x" % struct.unpack("<I", struct.pack("<f", float(np.float32(x))))[0]


def hex_f32(h: str) -> np.float32:
    return np.frombuffer(struct.pack("<I", int(h, 16)), dtype="<f4")[0]


def plane_file_index(c: int, y: int, x: int, rows: int, cols: int) -> int:
    """Index of channel c of texel (row y, col x) among the floats of a plane_X.f32 file."""
    return ((c // 4) * rows + y) * cols * 4 + x * 4 + c % 4


def plane_to_file_layout(plane: np.ndarray) -> np.ndarray:
    """[C, rows, cols] channel-first -> [C/4, rows, cols, 4] (the file's float4 layers)."""
    c, r, k = plane.shape
    return np.ascontiguousarray(plane.reshape(c // 4, 4, r, k).transpose(0, 2, 3, 1), dtype="<f4")


def plane_from_file_layout(data: np.ndarray, channels: int, rows: int, cols: int) -> np.ndarray:
    return np.ascontiguousarray(
        data.reshape(channels // 4, rows, cols, 4).transpose(0, 3, 1, 2).reshape(channels, rows, cols),
        dtype=np.float32)


def _scales(s_in, s_w, sizes, version: int):
    """(s_in, s_w, inv_s_in, deq): s_in and inv_s_in float32 [L]; s_w and deq tuples of float32
    [OUT_l]. Each layer's s_w is one number (the whole layer) or OUT_l numbers (one per output
    row); a format before ROW_SCALES_VERSION holds one per layer only."""
    n_layers = len(sizes) - 1
    s_in = np.asarray(s_in, dtype=np.float32).reshape(-1)
    if s_in.size != n_layers:
        raise ExportError(f"write_export: s_in has {s_in.size} values for {n_layers} layers")
    if not (np.all(np.isfinite(s_in)) and np.all(s_in > 0)):
        raise ExportError(f"write_export: s_in must be finite and > 0, got {s_in.tolist()}")
    if isinstance(s_w, np.ndarray):
        s_w = list(s_w.reshape(-1)) if s_w.ndim <= 1 else list(s_w)
    s_w = list(s_w)
    if len(s_w) != n_layers:
        raise ExportError(f"write_export: s_w has {len(s_w)} entries for {n_layers} layers")
    rows = []
    for l, sw in enumerate(s_w):
        sw = np.asarray(sw, dtype=np.float32).reshape(-1)
        n_out = sizes[l + 1]
        if sw.size == 1:
            sw = np.full(n_out, sw[0], np.float32)
        if sw.size != n_out:
            raise ExportError(f"write_export: layer {l} s_w has {sw.size} values for {n_out} output rows")
        if not (np.all(np.isfinite(sw)) and np.all(sw > 0)):
            raise ExportError(f"write_export: layer {l} s_w must be finite and > 0, got {sw.tolist()}")
        if version < ROW_SCALES_VERSION and np.any(sw != sw[0]):
            raise ExportError(f"write_export: layer {l} has a weight scale per output row; format "
                              f"{version} holds one per layer (write format {ROW_SCALES_VERSION})")
        rows.append(sw)
    inv_s_in = (np.float32(1.0) / s_in).astype(np.float32)   # fp32 division, stored as is
    deq = tuple((s_in[l] * sw).astype(np.float32) for l, sw in enumerate(rows))  # fp32 products
    if not (np.all(np.isfinite(inv_s_in)) and all(np.all(np.isfinite(d)) and np.all(d > 0) for d in deq)):
        raise ExportError(f"write_export: scales give non-finite or zero inv_s_in={inv_s_in.tolist()} "
                          f"deq={[d.tolist() for d in deq]}")
    return s_in, tuple(rows), inv_s_in, deq


def _check_weights(weights) -> tuple:
    if len(weights) < 1:
        raise ExportError("write_export: no layers given")
    ws = []
    for l, w in enumerate(weights):
        w = np.asarray(w)
        if w.dtype != np.int8 or w.ndim != 2:
            raise ExportError(f"write_export: layer {l} weights must be int8 [out,in], got {w.dtype} {w.shape}")
        if w.min(initial=0) < -127:
            raise ExportError(f"write_export: layer {l} weights hold -128 (narrow range is [-127,127])")
        if w.shape[1] % 4:
            raise ExportError(f"write_export: layer {l} input size {w.shape[1]} is not a multiple of 4")
        if l and w.shape[1] != ws[-1].shape[0]:
            raise ExportError(f"write_export: layer {l} takes {w.shape[1]} inputs, layer {l-1} gives "
                              f"{ws[-1].shape[0]}")
        ws.append(np.ascontiguousarray(w))
    sizes = (ws[0].shape[1],) + tuple(w.shape[0] for w in ws)
    return ws, sizes


def _check_in_bits(in_bits, n_layers: int, version: int, where: str) -> tuple:
    """The bits of every layer's input: 8 for all but the output layer's, which takes one of
    OUTPUT_INPUT_BITS from format 3 on. None: all 8."""
    bits = tuple(int(b) if _is_int(b) else b for b in (in_bits or (INPUT_BITS,) * n_layers))
    if len(bits) != n_layers:
        raise ExportError(f"{where}: in_bits has {len(bits)} values for {n_layers} layers")
    if any(b != INPUT_BITS for b in bits[:-1]):
        raise ExportError(f"{where}: in_bits={list(bits)}: every layer but the output layer takes "
                          f"{INPUT_BITS}-bit inputs")
    if bits[-1] not in OUTPUT_INPUT_BITS:
        raise ExportError(f"{where}: in_bits={list(bits)}: the output layer's input takes one of "
                          f"{', '.join(map(str, OUTPUT_INPUT_BITS))} bits")
    if bits[-1] != INPUT_BITS and version < IN_BITS_VERSION:
        raise ExportError(f"{where}: a {bits[-1]}-bit output-layer input needs format "
                          f"{IN_BITS_VERSION} (format {version} holds int8 inputs only)")
    return bits


def _header_text(sizes, planes_shape: dict, inv_s_in, deq, s_in, s_w, output_space: str,
                 version: int, synthesis=None, in_bits=None) -> str:
    n_layers = len(sizes) - 1
    lines = [
        "/* Generated by train/export_format.py (format version %d). Do not edit: re-export. */" % version,
        "/* Scales as IEEE-754 binary32 bit patterns; read them with a bit cast, never retype them. */",
        "#ifndef QTP_QUANT_PARAMS_H",
        "#define QTP_QUANT_PARAMS_H",
        "",
        "#define QTP_FORMAT_VERSION %d" % version,
        "#define QTP_NUM_LAYERS %d" % n_layers,
    ]
    for l in range(n_layers + 1):
        lines.append("#define QTP_SIZE_%d %d" % (l, sizes[l]))
    lines.append("#define QTP_WEIGHT_BYTES %d" % sum(sizes[l] * sizes[l + 1] for l in range(n_layers)))
    if version >= IN_BITS_VERSION:
        # A reader that knows only int8 inputs refuses format 3 by its version.
        bits = in_bits or (INPUT_BITS,) * n_layers
        for l in range(n_layers):
            lines.append("#define QTP_IN_BITS_%d %d" % (l, bits[l]))
    for p in PLANE_NAMES:
        c, r, k = planes_shape[p]
        P = p.upper()
        lines += ["#define QTP_PLANE_%s_CHANNELS %d" % (P, c), "#define QTP_PLANE_%s_ROWS %d" % (P, r),
                  "#define QTP_PLANE_%s_COLS %d" % (P, k)]
    if output_space == "sqrt":
        # A newer space gets its own define and no QTP_OUTPUT_LOG1P, so that a reader that only
        # knows linear and log1p refuses the file instead of reading it as linear.
        lines.append("#define QTP_OUTPUT_SPACE %d" % OUT_SPACE_CODES[output_space])
    else:
        lines.append("#define QTP_OUTPUT_LOG1P %d" % (1 if output_space == "log1p" else 0))
    if synthesis is not None:
        lines += ["#define QTP_SYNTH_LUT_SIZE %d" % synthesis.lut.shape[1],
                  "#define QTP_SYNTH_OFFSETS %d" % synthesis.offsets.shape[0],
                  "#define QTP_SYNTH_TILE_SCALE_BITS %su /* %r */" % (f32_hex(synthesis.tile_scale),
                                                                  float(synthesis.tile_scale))]
    rows = version >= ROW_SCALES_VERSION
    for l in range(n_layers):
        s_in_def = "#define QTP_S_IN_%d_BITS %su /* %r */" % (l, f32_hex(s_in[l]), float(s_in[l]))
        inv_def = "#define QTP_INV_S_IN_%d_BITS %su /* %r */" % (l, f32_hex(inv_s_in[l]), float(inv_s_in[l]))
        if rows:     # format 4: one weight scale and one deq per output row j
            lines += [s_in_def, inv_def]
            for j in range(sizes[l + 1]):
                lines += ["#define QTP_S_W_%d_%d_BITS %su /* %r */" % (l, j, f32_hex(s_w[l][j]), float(s_w[l][j])),
                          "#define QTP_DEQ_%d_%d_BITS %su /* %r */" % (l, j, f32_hex(deq[l][j]), float(deq[l][j]))]
        else:        # formats 1-3, in their own order (the loader compares the header byte for byte)
            lines += [s_in_def,
                      "#define QTP_S_W_%d_BITS %su /* %r */" % (l, f32_hex(s_w[l][0]), float(s_w[l][0])),
                      inv_def,
                      "#define QTP_DEQ_%d_BITS %su /* %r */" % (l, f32_hex(deq[l][0]), float(deq[l][0]))]
    lines += [
        "",
        "#if defined(__cplusplus) && __cplusplus >= 202002L",
        "#include <bit>",
        "namespace qtp_params {",
    ]
    vals = ", ".join("std::bit_cast<float>(QTP_INV_S_IN_%d_BITS)" % l for l in range(n_layers))
    lines.append("inline constexpr float inv_s_in[%d] = {%s};" % (n_layers, vals))
    if rows:
        for l in range(n_layers):
            vals = ", ".join("std::bit_cast<float>(QTP_DEQ_%d_%d_BITS)" % (l, j) for j in range(sizes[l + 1]))
            lines.append("inline constexpr float deq_%d[%d] = {%s};" % (l, sizes[l + 1], vals))
    else:
        vals = ", ".join("std::bit_cast<float>(QTP_DEQ_%d_BITS)" % l for l in range(n_layers))
        lines.append("inline constexpr float deq[%d] = {%s};" % (n_layers, vals))
    lines += ["}  // namespace qtp_params", "#endif", "", "#endif /* QTP_QUANT_PARAMS_H */", ""]
    return "\n".join(lines)


def write_export(folder, weights, s_in, s_w, plane_u, plane_h, plane_d, meta: dict,
                 format_version: int = FORMAT_VERSION, synthesis=None, height=None,
                 in_bits=None) -> None:
    """Write an export folder (every file atomic; model.json, which holds the checksums, last)
    in format `format_version` (one of FORMAT_VERSIONS). Format 2 adds the synthesis tables of
    `synthesis` (pipeline.synthesis.Synthesis, prepared from plane_u); None prepares them with
    the identity curve, 2 tiles per period and seed 0. Format 1 takes no synthesis. `height`
    (float [R, R] in tile units, or None) adds height.f32 and its coarse level. `in_bits`: the
    bits of each layer's input (None: all 8; the output layer's may be 8-12 from format 3 on)."""
    folder = Path(folder)
    if format_version not in FORMAT_VERSIONS:
        raise ExportError(f"write_export: format version {format_version!r} is not one this writer "
                          f"knows ({', '.join(map(str, FORMAT_VERSIONS))})")
    ws, sizes = _check_weights(weights)
    n_layers = len(ws)
    s_in, s_w, inv_s_in, deq = _scales(s_in, s_w, sizes, format_version)
    in_bits = _check_in_bits(in_bits, n_layers, format_version, "write_export")
    meta = dict(meta)
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise ExportError(f"write_export: meta lacks {missing}")
    if meta["output_space"] not in OUTPUT_SPACES:
        raise ExportError(f"write_export: meta output_space={meta['output_space']!r}, allowed {OUTPUT_SPACES}")
    if meta["lift"] not in LIFTS:
        raise ExportError(f"write_export: meta lift={meta['lift']!r}, allowed {LIFTS}")
    planes = {"u": plane_u, "h": plane_h, "d": plane_d}
    shapes = {}
    for p in PLANE_NAMES:
        a = np.asarray(planes[p])
        if a.ndim != 3 or a.shape[0] % 4 or a.shape[1] < 1 or a.shape[2] < 1:
            raise ExportError(f"write_export: plane_{p} must be float [C,rows,cols] with C a multiple of 4, "
                              f"got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ExportError(f"write_export: plane_{p} holds non-finite values")
        planes[p] = a.astype(np.float32)
        shapes[p] = tuple(int(x) for x in a.shape)
    n_feat = sum(shapes[p][0] for p in PLANE_NAMES)
    if n_feat != sizes[0]:
        raise ExportError(f"write_export: planes give {n_feat} features, layer 0 takes {sizes[0]}")

    if format_version == 1 and synthesis is not None:
        raise ExportError("write_export: format version 1 holds no synthesis tables; write version 2")
    if format_version >= 2:
        if synthesis is None:
            from pipeline import synthesis as syn
            synthesis = syn.prepare(planes["u"], 2.0, syn.IDENTITY, 0)
        _check_synthesis(synthesis, shapes["u"], "write_export")

    if height is not None:
        from pipeline.heightfield import COARSE, coarse_max
        height = np.asarray(height, np.float32)
        if height.ndim != 2 or height.shape[0] != height.shape[1] or height.shape[0] < 1:
            raise ExportError(f"write_export: height must be float [R, R], got {height.shape}")
        if not np.all(np.isfinite(height)):
            raise ExportError("write_export: height holds non-finite values")
        coarse = coarse_max(height, COARSE)
        if synthesis is not None:
            from pipeline.synthesis import height_tables
            height_g, height_lut = height_tables(height, synthesis.lut.shape[1])

    folder.mkdir(parents=True, exist_ok=True)
    blobs = {WEIGHTS_FILE: b"".join(w.tobytes() for w in ws)}
    if height is not None:
        blobs[HEIGHT_FILES["height"]] = np.ascontiguousarray(height, "<f4").tobytes()
        blobs[HEIGHT_FILES["coarse"]] = np.ascontiguousarray(coarse, "<f4").tobytes()
        if synthesis is not None:
            blobs[HEIGHT_SYNTH_FILES["synth_file"]] = np.ascontiguousarray(height_g, "<f4").tobytes()
            blobs[HEIGHT_SYNTH_FILES["synth_lut_file"]] = np.ascontiguousarray(height_lut, "<f4").tobytes()
    for p in PLANE_NAMES:
        blobs[PLANE_FILES[p]] = plane_to_file_layout(planes[p]).tobytes()
    if synthesis is not None:
        blobs[SYNTH_FILES["plane_g"]] = plane_to_file_layout(synthesis.plane_g).tobytes()
        blobs[SYNTH_FILES["lut"]] = np.ascontiguousarray(synthesis.lut, "<f4").tobytes()
        blobs[SYNTH_FILES["offsets"]] = np.ascontiguousarray(synthesis.offsets, "<f4").tobytes()
    blobs[HEADER_FILE] = _header_text(sizes, shapes, inv_s_in, deq, s_in, s_w, meta["output_space"],
                                      format_version, synthesis, in_bits).encode("ascii")
    for name, b in blobs.items():
        with atomic_write(folder / name) as f:
            f.write(b)

    layers, off = [], 0
    for l, w in enumerate(ws):
        layers.append({
            "in": int(w.shape[1]), "out": int(w.shape[0]), "weight_offset": off,
            "s_in": float(s_in[l]), "s_in_hex": f32_hex(s_in[l]),
            "inv_s_in": float(inv_s_in[l]), "inv_s_in_hex": f32_hex(inv_s_in[l]),
        })
        if format_version >= ROW_SCALES_VERSION:
            layers[-1].update({"s_w": [float(x) for x in s_w[l]], "s_w_hex": [f32_hex(x) for x in s_w[l]],
                               "deq": [float(x) for x in deq[l]], "deq_hex": [f32_hex(x) for x in deq[l]]})
        else:
            layers[-1].update({"s_w": float(s_w[l][0]), "s_w_hex": f32_hex(s_w[l][0]),
                               "deq": float(deq[l][0]), "deq_hex": f32_hex(deq[l][0])})
        if format_version >= IN_BITS_VERSION:
            layers[-1]["in_bits"] = in_bits[l]
        off += w.size
    model = {
        "format_version": format_version,
        "layer_sizes": list(sizes),
        "layers": layers,
        "activation": "relu after every layer, including the last",
        "quantization": ("symmetric int8, narrow range [-127,127], round half to even; one input "
                         "scale per layer, " + ("a weight scale per output row"
                                                if any(np.any(w != w[0]) for w in s_w) else
                                                "one weight scale per layer"))
                        + ("" if in_bits[-1] == INPUT_BITS else
                           f"; the output layer's input {in_bits[-1]}-bit, narrow range "
                           f"[-{qmax_of(in_bits[-1])},{qmax_of(in_bits[-1])}]"),
        "planes": {p: {"file": PLANE_FILES[p], "channels": shapes[p][0], "rows": shapes[p][1],
                       "cols": shapes[p][2], "layout": "[C/4][rows][cols][4] float32 little-endian",
                       "addressing": PLANE_ADDRESSING[p], "texel_centres": "(i+0.5)/N"}
                   for p in PLANE_NAMES},
        "input_order": list(INPUT_ORDER),
        "lift": meta["lift"],
        "output_space": meta["output_space"],
        "cosine_convention": COSINE_CONVENTION,
        "dataset_hash": str(meta["dataset_hash"]),
        "config_hash": str(meta["config_hash"]),
        "resolution": int(meta["resolution"]),
        "meta": meta,
        "files": {name: {"sha256": sha256_bytes(b), "size": len(b)} for name, b in blobs.items()},
    }
    if synthesis is not None:
        model["synthesis"] = {
            "tile_scale": float(synthesis.tile_scale), "tile_scale_hex": f32_hex(synthesis.tile_scale),
            "curve": [list(p) for p in synthesis.curve], "seed": int(synthesis.seed),
            "lut_size": int(synthesis.lut.shape[1]), "n_offsets": int(synthesis.offsets.shape[0]),
            "files": dict(SYNTH_FILES),
            "method": "dual square tiling, hash lowbias32 of (tile x, tile y, lattice), Gaussian-space "
                      "blend normalized by the L2 norm of the weights (docs/synthesis.md)"}
    if height is not None:
        lo, hi = np.float32(height.min()), np.float32(height.max())
        model["height"] = {
            "file": HEIGHT_FILES["height"], "coarse_file": HEIGHT_FILES["coarse"],
            "rows": int(height.shape[0]), "cols": int(height.shape[1]),
            "coarse_cell": COARSE, "coarse_rows": int(coarse.shape[0]),
            "coarse_cols": int(coarse.shape[1]),
            "h_min": float(lo), "h_min_hex": f32_hex(lo), "h_max": float(hi), "h_max_hex": f32_hex(hi),
            "units": "tile units: the patch is 1x1", "layout": "[rows][cols] float32 little-endian, "
            "row 0 is v smallest", "addressing": HEIGHT_ADDRESSING}
        if synthesis is not None:
            model["height"].update(HEIGHT_SYNTH_FILES, synth_lut_size=int(height_lut.shape[0]))
    try:
        canonical_json(model)
    except (TypeError, ValueError) as e:
        raise ExportError(f"write_export: meta is not plain JSON ({e})") from None
    write_json_atomic(folder / MODEL_JSON, model)


def _fail(path, msg):
    raise ExportError(f"{path}: {msg}")


def _check_synthesis(synthesis, u_shape, where) -> None:
    """The synthesis tables fit plane U and the kernels: shapes, finite values, a power-of-two
    offset table with offsets in [0, 1), a tile scale in range."""
    from pipeline import synthesis as syn
    g, lut, off = (np.asarray(a) for a in (synthesis.plane_g, synthesis.lut, synthesis.offsets))
    if g.shape != tuple(u_shape):
        raise ExportError(f"{where}: the Gaussianized U has shape {g.shape}, plane U {tuple(u_shape)}")
    if lut.ndim != 2 or lut.shape[0] != u_shape[0] or not 2 <= lut.shape[1] <= 1 << 16:
        raise ExportError(f"{where}: the synthesis LUT has shape {lut.shape}, expected [{u_shape[0]}, L] "
                          f"with 2 <= L <= 65536")
    n = off.shape[0] if off.ndim == 2 else 0
    if off.ndim != 2 or off.shape[1] != 2 or n < 1 or n & (n - 1) or n > 1 << 20:
        raise ExportError(f"{where}: the synthesis offsets have shape {off.shape}, expected [n, 2] with "
                          f"n a power of two up to 2^20")
    for name, a in (("Gaussianized U", g), ("LUT", lut), ("offsets", off)):
        if not np.all(np.isfinite(a)):
            raise ExportError(f"{where}: the synthesis {name} holds non-finite values")
    if off.min() < 0 or off.max() >= 1:
        raise ExportError(f"{where}: the synthesis offsets must lie in [0, 1)")
    try:
        syn.check_curve(synthesis.curve, f"{where}: synthesis curve")
        syn.check_tile_scale(synthesis.tile_scale, f"{where}: synthesis tile_scale")
    except syn.SynthesisError as e:
        raise ExportError(str(e)) from None


def _scale_from(entry: dict, key: str, path, label: str | None = None) -> np.float32:
    """entry[key] as float32, checked against its bit pattern entry[key + '_hex']; `label`
    names it in a message (default: key)."""
    name = label or key
    try:
        v = hex_f32(entry[key + "_hex"])
        f = np.float32(entry[key])
    except (KeyError, ValueError, TypeError, AttributeError) as e:
        _fail(path, f"layer entry lacks a valid {name}/{name}_hex ({e})")
    if v != f:
        _fail(path, f"{name}={entry[key]!r} disagrees with {name}_hex={entry[key + '_hex']}")
    if not (np.isfinite(v) and v > 0):
        _fail(path, f"{name}={float(v)!r} must be finite and > 0")
    return v


def _row_scales_from(entry: dict, key: str, n_out: int, path, layer: int) -> np.ndarray:
    """Format 4's per-row scale list (key, key_hex): float32 [n_out], each finite, > 0 and its
    float equal to its bit pattern."""
    vals, hexes = entry.get(key), entry.get(key + "_hex")
    if not (isinstance(vals, list) and isinstance(hexes, list) and len(vals) == n_out == len(hexes)):
        _fail(path, f"layer {layer}: {key}/{key}_hex must be lists of {n_out} values (one per output row)")
    out = np.empty(n_out, np.float32)
    for j, (f, h) in enumerate(zip(vals, hexes)):
        out[j] = _scale_from({key: f, key + "_hex": h}, key, path, f"layer {layer} {key}[{j}]")
    return out


def load(folder) -> ExportedModel:
    """Read and validate an export folder: version, sizes, checksums of every file."""
    folder = Path(folder)
    mpath = folder / MODEL_JSON
    if not mpath.is_file():
        _fail(mpath, "missing (not an export folder?)")
    try:
        model = json.loads(mpath.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        _fail(mpath, f"not valid JSON ({e})")
    if not isinstance(model, dict):
        _fail(mpath, "top level is not an object")
    version = model.get("format_version")
    if isinstance(version, bool) or version not in FORMAT_VERSIONS:
        _fail(mpath, f"format_version={version!r}, this loader reads "
                     f"{', '.join(map(str, FORMAT_VERSIONS))}")
    try:
        return _load_checked(folder, mpath, model, version)
    except ExportError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError) as e:
        _fail(mpath, f"missing or malformed entry ({type(e).__name__}: {e}); export again")


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _load_checked(folder: Path, mpath: Path, model: dict, version: int) -> ExportedModel:
    """The body of load() once model.json parsed as a JSON object."""
    sizes_raw = model.get("layer_sizes")
    if not (isinstance(sizes_raw, list) and len(sizes_raw) >= 2
            and all(_is_int(x) and 0 < x <= MAX_WIDTH for x in sizes_raw)):
        _fail(mpath, f"layer_sizes={sizes_raw!r} must be a list of integers in [1, {MAX_WIDTH}]")
    sizes = tuple(sizes_raw)
    layers, files, planes_meta = model.get("layers"), model.get("files"), model.get("planes")
    if not (isinstance(layers, list) and all(isinstance(e, dict) for e in layers)):
        _fail(mpath, "layers must be a list of objects, one per layer")
    if not (isinstance(files, dict) and all(isinstance(v, dict) for v in files.values())):
        _fail(mpath, "files must be an object of {sha256, size} records")
    if not (isinstance(planes_meta, dict) and all(isinstance(planes_meta.get(p), dict)
                                                  for p in PLANE_NAMES)):
        _fail(mpath, f"planes must hold an object for each of {', '.join(PLANE_NAMES)}")
    lift, output_space = model.get("lift"), model.get("output_space")
    if output_space not in OUTPUT_SPACES:
        _fail(mpath, f"output_space={output_space!r}, allowed {OUTPUT_SPACES}")
    if lift not in LIFTS:
        _fail(mpath, f"lift={lift!r}, allowed {LIFTS}")
    if len(layers) != len(sizes) - 1 or len(layers) < 1:
        _fail(mpath, f"{len(layers)} layer entries for layer_sizes {list(sizes)}")
    if list(model.get("input_order", [])) != list(INPUT_ORDER):
        _fail(mpath, f"input_order={model.get('input_order')!r}, expected {list(INPUT_ORDER)}")

    expected = {WEIGHTS_FILE, HEADER_FILE, *PLANE_FILES.values()}
    if version >= 2:
        expected |= set(SYNTH_FILES.values())
    hmeta = model.get("height")
    if hmeta is not None:
        if not isinstance(hmeta, dict):
            _fail(mpath, "height must be an object")
        expected |= set(HEIGHT_FILES.values())
        if "synth_file" in hmeta:
            expected |= set(HEIGHT_SYNTH_FILES.values())
    if set(files) != expected:
        _fail(mpath, f"files lists {sorted(files)}, expected {sorted(expected)}")
    raw = {}
    for name in sorted(expected):
        p = folder / name
        if not p.is_file():
            _fail(p, "missing")
        size = p.stat().st_size
        if size != files[name].get("size"):
            _fail(p, f"size {size} bytes, model.json says {files[name].get('size')}")
        digest = sha256_file(p)
        if digest != files[name].get("sha256"):
            _fail(p, f"sha256 {digest} does not match model.json ({files[name].get('sha256')})")
        raw[name] = p.read_bytes()

    s_in, s_w, inv_s_in, deq, weights = [], [], [], [], []
    off = 0
    wbytes = raw[WEIGHTS_FILE]
    for l, e in enumerate(layers):
        n_in, n_out = sizes[l], sizes[l + 1]
        if e.get("in") != n_in or e.get("out") != n_out or e.get("weight_offset") != off \
                or not all(_is_int(e.get(k)) for k in ("in", "out", "weight_offset")):
            _fail(mpath, f"layer {l} entry {e.get('in')}x{e.get('out')} at {e.get('weight_offset')} "
                         f"disagrees with layer_sizes (expected {n_in}x{n_out} at {off})")
        s_in.append(_scale_from(e, "s_in", mpath))
        inv_s_in.append(_scale_from(e, "inv_s_in", mpath))
        if version >= ROW_SCALES_VERSION:
            s_w.append(_row_scales_from(e, "s_w", n_out, mpath, l))
            deq.append(_row_scales_from(e, "deq", n_out, mpath, l))
        else:     # one scale for the whole layer: every row's
            s_w.append(np.full(n_out, _scale_from(e, "s_w", mpath), np.float32))
            deq.append(np.full(n_out, _scale_from(e, "deq", mpath), np.float32))
        weights.append(np.frombuffer(wbytes, dtype=np.int8, count=n_in * n_out, offset=off)
                       .reshape(n_out, n_in).copy())
        off += n_in * n_out
    if version >= IN_BITS_VERSION:
        raw_bits = [e.get("in_bits") for e in layers]
        if not all(_is_int(b) for b in raw_bits):
            _fail(mpath, f"layers[].in_bits={raw_bits!r}: format {version} gives every layer's input bits")
        in_bits = _check_in_bits(raw_bits, len(layers), version, str(mpath))
    else:
        in_bits = (INPUT_BITS,) * len(layers)
    if off != len(wbytes):
        _fail(folder / WEIGHTS_FILE, f"{len(wbytes)} bytes, layer sizes {list(sizes)} need {off}")
    if any(int(w.min()) < -127 for w in weights):
        _fail(folder / WEIGHTS_FILE, "holds -128 (narrow range is [-127,127])")

    planes = {}
    for p in PLANE_NAMES:
        pm = planes_meta[p]
        c, r, k = pm.get("channels"), pm.get("rows"), pm.get("cols")
        if not all(_is_int(x) and 0 < x <= MAX_PLANE for x in (c, r, k)):
            _fail(mpath, f"planes.{p} channels/rows/cols {c!r}/{r!r}/{k!r} must be integers in "
                         f"[1, {MAX_PLANE}]")
        if pm.get("addressing") != PLANE_ADDRESSING[p] or pm.get("file") != PLANE_FILES[p]:
            _fail(mpath, f"planes.{p} addressing/file {pm.get('addressing')!r}/{pm.get('file')!r}, expected "
                         f"{PLANE_ADDRESSING[p]!r}/{PLANE_FILES[p]!r}")
        data = raw[PLANE_FILES[p]]
        if c % 4 or c * r * k * 4 != len(data) or r < 1 or k < 1:
            _fail(folder / PLANE_FILES[p], f"{len(data)} bytes, model.json shape [{c},{r},{k}] needs {c * r * k * 4}")
        planes[p] = plane_from_file_layout(np.frombuffer(data, dtype="<f4"), c, r, k)
    n_feat = sum(planes[p].shape[0] for p in PLANE_NAMES)
    if n_feat != sizes[0]:
        _fail(mpath, f"planes give {n_feat} features, layer 0 takes {sizes[0]}")

    synthesis = _load_synthesis(folder, mpath, model, raw, planes["u"].shape) if version >= 2 else None
    height, coarse = _load_height(folder, mpath, hmeta, raw) if hmeta is not None else (None, None)
    height_synth = None
    if height is not None and synthesis is not None:
        height_synth = _load_height_synth(folder, mpath, hmeta, raw, height, synthesis)

    s_in, inv_s_in = np.array(s_in, np.float32), np.array(inv_s_in, np.float32)
    s_w, deq = tuple(s_w), tuple(deq)
    # The header is generated from the same values: any difference means it was edited or stale.
    header = _header_text(sizes, {p: planes[p].shape for p in PLANE_NAMES}, inv_s_in, deq, s_in, s_w,
                          output_space, version, synthesis, in_bits).encode("ascii")
    if header != raw[HEADER_FILE]:
        _fail(folder / HEADER_FILE, "does not match the scales and sizes in model.json")

    return ExportedModel(
        folder=folder, format_version=version, layer_sizes=sizes, weights=weights, in_bits=in_bits,
        s_in=s_in, s_w=s_w, inv_s_in=inv_s_in, deq=deq,
        plane_u=planes["u"], plane_h=planes["h"], plane_d=planes["d"],
        lift=lift, output_space=output_space, meta=dict(model.get("meta", {})), model_json=model,
        synthesis=synthesis, height=height, height_coarse=coarse, height_synth=height_synth)


def _load_height_synth(folder: Path, mpath: Path, hm: dict, raw: dict, height, synthesis):
    """height_synth.f32 and its LUT, recomputed from height.f32 and checked byte for byte (an
    export written before them: the computed tables)."""
    from pipeline.synthesis import height_tables
    if "synth_file" not in hm:
        return height_tables(height, synthesis.lut.shape[1])
    n = hm.get("synth_lut_size")
    if any(hm.get(k) != v for k, v in HEIGHT_SYNTH_FILES.items()) or not _is_int(n) or n < 1:
        _fail(mpath, f"height synth_file/synth_lut_file/synth_lut_size {hm.get('synth_file')!r}/"
                     f"{hm.get('synth_lut_file')!r}/{n!r}, expected "
                     f"{HEIGHT_SYNTH_FILES['synth_file']!r}/{HEIGHT_SYNTH_FILES['synth_lut_file']!r}"
                     f"/a positive integer")
    g, lut = height_tables(height, n)
    for key, arr in (("synth_file", g), ("synth_lut_file", lut)):
        name = HEIGHT_SYNTH_FILES[key]
        if raw[name] != np.ascontiguousarray(arr, "<f4").tobytes():
            _fail(folder / name, "is not the synthesis table of height.f32 (pipeline.synthesis."
                                 "height_tables); run the export again")
    return g, lut


def _load_height(folder: Path, mpath: Path, hm: dict, raw: dict):
    """height.f32 and height_coarse.f32, checked against model.json and each other."""
    from pipeline.heightfield import coarse_max

    r, k, cell = hm.get("rows"), hm.get("cols"), hm.get("coarse_cell")
    if not all(_is_int(x) and 0 < x <= MAX_PLANE for x in (r, k, cell)) or r != k:
        _fail(mpath, f"height rows/cols/coarse_cell {r!r}/{k!r}/{cell!r} must be integers in "
                     f"[1, {MAX_PLANE}], rows = cols")
    if hm.get("file") != HEIGHT_FILES["height"] or hm.get("coarse_file") != HEIGHT_FILES["coarse"] \
            or hm.get("addressing") != HEIGHT_ADDRESSING:
        _fail(mpath, f"height file/coarse_file/addressing {hm.get('file')!r}/"
                     f"{hm.get('coarse_file')!r}/{hm.get('addressing')!r}, expected "
                     f"{HEIGHT_FILES['height']!r}/{HEIGHT_FILES['coarse']!r}/{HEIGHT_ADDRESSING!r}")
    data = raw[HEIGHT_FILES["height"]]
    if len(data) != r * k * 4:
        _fail(folder / HEIGHT_FILES["height"], f"{len(data)} bytes, model.json shape [{r},{k}] "
                                               f"needs {r * k * 4}")
    height = np.frombuffer(data, "<f4").reshape(r, k).astype(np.float32)
    if not np.all(np.isfinite(height)):
        _fail(folder / HEIGHT_FILES["height"], "holds non-finite values")
    if hex_f32(hm.get("h_min_hex", "")) != height.min() or hex_f32(hm.get("h_max_hex", "")) != height.max():
        _fail(mpath, "height h_min/h_max do not match height.f32")
    coarse = coarse_max(height, cell)
    got = raw[HEIGHT_FILES["coarse"]]
    if got != np.ascontiguousarray(coarse, "<f4").tobytes():
        _fail(folder / HEIGHT_FILES["coarse"], f"is not the coarse level of height.f32 (cells of "
                                               f"{cell} texels, shape {list(coarse.shape)})")
    return height, coarse


def _load_synthesis(folder: Path, mpath: Path, model: dict, raw: dict, u_shape):
    """The synthesis tables of a format-2 export, checked against model.json and plane U."""
    from pipeline.synthesis import Synthesis
    sm = model.get("synthesis")
    if not isinstance(sm, dict):
        _fail(mpath, "format 2 needs a synthesis object")
    if sm.get("files") != SYNTH_FILES:
        _fail(mpath, f"synthesis.files={sm.get('files')!r}, expected {SYNTH_FILES}")
    lut_size, n_off = sm.get("lut_size"), sm.get("n_offsets")
    if not (_is_int(lut_size) and _is_int(n_off) and lut_size > 0 and n_off > 0):
        _fail(mpath, f"synthesis lut_size/n_offsets {lut_size!r}/{n_off!r} must be positive integers")
    c, r, k = u_shape
    sizes = {"plane_g": c * r * k * 4, "lut": c * lut_size * 4, "offsets": n_off * 2 * 4}
    for key, name in SYNTH_FILES.items():
        if len(raw[name]) != sizes[key]:
            _fail(folder / name, f"{len(raw[name])} bytes, model.json's synthesis entries need {sizes[key]}")
    tile_scale = _scale_from(sm, "tile_scale", mpath)
    if not _is_int(sm.get("seed")):
        _fail(mpath, f"synthesis.seed={sm.get('seed')!r} must be an integer")
    syn = Synthesis(
        plane_g=plane_from_file_layout(np.frombuffer(raw[SYNTH_FILES["plane_g"]], "<f4"), c, r, k),
        lut=np.frombuffer(raw[SYNTH_FILES["lut"]], "<f4").reshape(c, lut_size).astype(np.float32),
        offsets=np.frombuffer(raw[SYNTH_FILES["offsets"]], "<f4").reshape(n_off, 2).astype(np.float32),
        tile_scale=tile_scale, curve=tuple(tuple(float(v) for v in p) for p in sm.get("curve", ())),
        seed=int(sm["seed"]))
    _check_synthesis(syn, u_shape, str(mpath))
    return syn
