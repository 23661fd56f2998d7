"""Thin Python side of the CUDA host program (build/infer_cuda/qtp_infer): packs its inputs
(network inputs as fp32, fp16 or unorm16, or directions as fp32), writes the input file, runs
it, reads outputs and timings. Formats are described in host_io.h and docs/contract.md."""
from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from pipeline.errors import UserError
from pipeline.io import atomic_write
from pipeline.reference import LIFT_CODES, PACKINGS, network_inputs

OUTPUT_MAGIC = b"QTPOUT32"
# The two CUDA kernels of one contract: dp4a (any sm_61+, one sample per thread) and the tensor-core
# one (mma.sync m16n8k32 s8, sm_80+, 32 samples per warp; infer_cuda/qtp_mma.cuh).
KERNELS = ("dp4a", "mma")


class KernelError(UserError, RuntimeError):
    """The CUDA host program is missing, failed, or gave malformed output."""


# Packed input formats of the kernel (docs/contract.md, "Packed inputs"); the emulator is given
# exactly the values the kernel decodes (unpack_inputs), so the two compare byte for byte.
#   fp32     6 x float32 per sample (u, v, h2x, h2y, d2x, d2y): exact
#   fp16     6 x binary16, rounded to nearest even from float32 (the paper's packing)
#   unorm16  u, v as float32 (uv wraps and synthesis reaches far outside [0, 1)), then h2x,
#            h2y, d2x, d2y as uint16 q = rint(clamp(x, 0, 1) * 65535) (nearest even), decoded
#            as float(q) / 65535 in float32; a non-finite square coordinate packs as the pole's
#            0.5 (q = 32768)
#   dirs     8 x float32 per sample (u, v, wo x y z, wi x y z): the kernel maps the directions
#            itself by the contract's sequence (reference.network_inputs), with the export's lift
DIRECTIONS = "dirs"
KERNEL_PACKINGS = PACKINGS + (DIRECTIONS,)
INPUT_MAGIC = {"fp32": b"QTPIN32\0", "fp16": b"QTPIN16\0", "unorm16": b"QTPINU16", DIRECTIONS: b"QTPINDIR"}
RECORD_BYTES = {"fp32": 24, "fp16": 12, "unorm16": 16, DIRECTIONS: 32}
_UNORM16 = np.dtype([("uv", "<f4", (2,)), ("hd", "<u2", (4,))])


def _check_packing(packing: str) -> None:
    if packing not in PACKINGS:
        raise ValueError(f"input packing {packing!r} is not one of {', '.join(PACKINGS)}")


def pack_inputs(uv, h2, d2, packing: str = "fp32") -> np.ndarray:
    """The kernel's packed inputs of N samples in `packing`: a [N,6] float32 or float16 array,
    or a structured unorm16 array [N] (uv float32, four uint16)."""
    _check_packing(packing)
    uv, h2, d2 = (np.asarray(a, dtype=np.float32).reshape(-1, 2) for a in (uv, h2, d2))
    six = np.concatenate([uv, h2, d2], axis=1)
    if packing == "fp32":
        return np.ascontiguousarray(six)
    if packing == "fp16":
        with np.errstate(over="ignore"):
            return six.astype(np.float16)
    hd = np.concatenate([h2, d2], axis=1)
    hd = np.where(np.isfinite(hd), hd, np.float32(0.5))
    q = np.rint(np.clip(hd, np.float32(0), np.float32(1)) * np.float32(65535)).astype(np.uint16)
    out = np.empty(len(uv), _UNORM16)
    out["uv"], out["hd"] = uv, q
    return out


def pack_directions(uv, wo, wi) -> np.ndarray:
    """The dirs packing of N samples: [N, 8] float32 (u, v, wo, wi) as they are."""
    uv = np.asarray(uv, dtype=np.float32).reshape(-1, 2)
    wo, wi = (np.asarray(a, dtype=np.float32).reshape(-1, 3) for a in (wo, wi))
    if not len(uv) == len(wo) == len(wi):
        raise ValueError(f"pack_directions: {len(uv)} uv, {len(wo)} wo and {len(wi)} wi")
    return np.ascontiguousarray(np.concatenate([uv, wo, wi], axis=1))


def packing_of(packed: np.ndarray) -> str:
    if packed.dtype == _UNORM16:
        return "unorm16"
    if packed.dtype == np.float16:
        return "fp16"
    if packed.dtype == np.float32:
        return DIRECTIONS if packed.ndim == 2 and packed.shape[1] == 8 else "fp32"
    raise ValueError(f"packed inputs of dtype {packed.dtype} are not one of {', '.join(KERNEL_PACKINGS)}")


def unpack_inputs(packed: np.ndarray, lift: str | None = None):
    """(uv, h2, d2) float32 [N,2]: the values the kernel decodes from `packed` (any packing;
    the dirs packing needs the export's lift)."""
    packing = packing_of(packed)
    if packing == DIRECTIONS:
        if lift not in LIFT_CODES:
            raise ValueError(f"unpack_inputs: the dirs packing needs the lift, got {lift!r}")
        h2, d2 = network_inputs(packed[:, 2:5], packed[:, 5:8], lift)
        return np.ascontiguousarray(packed[:, 0:2]), h2, d2
    if packing == "unorm16":
        hd = packed["hd"].astype(np.float32) / np.float32(65535)
        return np.ascontiguousarray(packed["uv"], np.float32), hd[:, 0:2].copy(), hd[:, 2:4].copy()
    f = np.asarray(packed).astype(np.float32)
    if packing == "fp16":   # the kernel's decode: every NaN is the quiet NaN 0x7fc00000
        f[np.isnan(f)] = np.uint32(0x7FC00000).view(np.float32)
    return f[:, 0:2].copy(), f[:, 2:4].copy(), f[:, 4:6].copy()


def write_input(path, packed: np.ndarray) -> None:
    """The input file of qtp_infer: 8-byte magic of the packing, uint64 n, n records."""
    packing = packing_of(packed)
    if packing in ("fp32", "fp16") and (packed.ndim != 2 or packed.shape[1] != 6):
        raise ValueError(f"{path}: kernel input must be [N,6] (or [N,8] directions), got {packed.shape}")
    data = np.ascontiguousarray(packed)
    if packing != "unorm16":
        data = data.astype("<f2" if packing == "fp16" else "<f4")
    with atomic_write(path) as f:
        f.write(INPUT_MAGIC[packing])
        f.write(np.uint64(len(data)).tobytes())
        f.write(data.tobytes())


def read_output(path) -> np.ndarray:
    b = Path(path).read_bytes()
    if len(b) < 16 or b[:8] != OUTPUT_MAGIC:
        raise KernelError(f"{path}: not a QTPOUT32 file")
    n = int(np.frombuffer(b, dtype="<u8", count=1, offset=8)[0])
    if len(b) != 16 + 12 * n:
        raise KernelError(f"{path}: {len(b)} bytes for n = {n}")
    return np.frombuffer(b, dtype="<f4", offset=16).reshape(n, 3).copy()


def gpu_available() -> bool:
    """True where nvidia-smi lists a GPU (the kernel needs one; compiling does not)."""
    smi = shutil.which("nvidia-smi")
    if not smi:
        return False
    try:
        r = subprocess.run([smi, "-L"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0 and "GPU" in r.stdout


def run_binary(args, timeout: float = 600, exe=None) -> dict:
    """Run the host program (`exe`, default the three-arch build) with args; its JSON."""
    if exe is None:
        from infer_cuda.build import build_cuda
        exe = build_cuda()
    r = subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise KernelError(f"{exe} {' '.join(map(str, args))}: exit {r.returncode}: {r.stderr.strip()}")
    return json.loads(r.stdout)


def run_kernel(export_folder, packed: np.ndarray, dequant: str = "fp32", repeats: int = 5, warmup: int = 1,
               frames: str = "", synthesis: bool = False, lift: str | None = None,
               kernel: str = "dp4a", host: bool = False, exe=None) -> tuple[np.ndarray, dict]:
    """Kernel outputs [N,3] float32 for packed inputs (pack_inputs or pack_directions), and the
    program's JSON (timings). synthesis: U synthesized from the export's own tables (format 2).
    lift: the export's, for the dirs packing (and its timing frames). kernel: one of KERNELS.
    host: the kernel's code on this CPU (qtp_infer --host: no GPU, no timings, no frames).
    exe: the host program to run (default: the three-arch build)."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel {kernel!r} is not one of {', '.join(KERNELS)}")
    with tempfile.TemporaryDirectory(prefix="qtp-kernel-") as tmp:
        inp, out = Path(tmp) / "in.qtpin", Path(tmp) / "out.qtpout"
        write_input(inp, packed)
        args = ["--export", export_folder, "--input", inp, "--output", out, "--dequant", dequant,
                "--repeats", repeats, "--warmup", warmup]
        if frames:
            args += ["--frames", frames]
        if synthesis:
            args.append("--synthesis")
        if lift is not None:
            args += ["--lift", lift]
        args += ["--kernel", kernel]
        if host:
            args.append("--host")
        info = run_binary(args, exe=exe)
        return read_output(out), info
