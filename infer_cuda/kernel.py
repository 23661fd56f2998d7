"""Thin Python side of the CUDA host program (build/infer_cuda/qtp_infer): writes its fp16 input
file, runs it, reads outputs and timings. No math here; formats are described in host_io.h."""
from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from pipeline.errors import UserError
from pipeline.io import atomic_write

INPUT_MAGIC = b"QTPIN16\0"
OUTPUT_MAGIC = b"QTPOUT32"


class KernelError(UserError, RuntimeError):
    """The CUDA host program is missing, failed, or gave malformed output."""


def pack_inputs(uv, h2, d2) -> np.ndarray:
    """[N,6] float16 (u, v, h2x, h2y, d2x, d2y): the kernel's packed inputs. The emulator must be
    given the same values (unpack_inputs) for a byte comparison."""
    uv, h2, d2 = (np.asarray(a, dtype=np.float32).reshape(-1, 2) for a in (uv, h2, d2))
    return np.concatenate([uv, h2, d2], axis=1).astype(np.float16)


def unpack_inputs(packed: np.ndarray):
    f = np.asarray(packed, dtype=np.float16).astype(np.float32)
    return f[:, 0:2], f[:, 2:4], f[:, 4:6]


def write_input(path, packed: np.ndarray) -> None:
    packed = np.ascontiguousarray(packed, dtype="<f2")
    if packed.ndim != 2 or packed.shape[1] != 6:
        raise ValueError(f"{path}: kernel input must be [N,6] float16, got {packed.shape}")
    with atomic_write(path) as f:
        f.write(INPUT_MAGIC)
        f.write(np.uint64(packed.shape[0]).tobytes())
        f.write(packed.tobytes())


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


def run_binary(args, timeout: float = 600) -> dict:
    from infer_cuda.build import build_cuda
    exe = build_cuda()
    r = subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise KernelError(f"{exe} {' '.join(map(str, args))}: exit {r.returncode}: {r.stderr.strip()}")
    return json.loads(r.stdout)


def run_kernel(export_folder, packed: np.ndarray, dequant: str = "fp32", repeats: int = 5, warmup: int = 1,
               frames: str = "", synthesis: bool = False) -> tuple[np.ndarray, dict]:
    """Kernel outputs [N,3] float32 for packed fp16 inputs, and the program's JSON (timings).
    synthesis: U synthesized from the export's own tables (format 2)."""
    with tempfile.TemporaryDirectory(prefix="qtp-kernel-") as tmp:
        inp, out = Path(tmp) / "in.qtpin", Path(tmp) / "out.qtpout"
        write_input(inp, packed)
        args = ["--export", export_folder, "--input", inp, "--output", out, "--dequant", dequant,
                "--repeats", repeats, "--warmup", warmup]
        if frames:
            args += ["--frames", frames]
        if synthesis:
            args.append("--synthesis")
        info = run_binary(args)
        return read_output(out), info
