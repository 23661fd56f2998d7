"""Native code of the stages, built on first use: a C++ shared library loaded through ctypes, or
an nvcc program. A stage names each of its binaries as a NativeTarget (train/native.py,
infer_cuda/build.py); the target's digest covers its sources and flags, so a stage key that
includes it reruns the stage when either changes, and a stale binary is rebuilt.

Builds are atomic: the compiler writes a temporary file next to the target, which is renamed
over it, and a stamp holding the digest is written last. A compiler warning fails the build
(the flags say -Werror; a warning the compiler prints anyway is treated the same).
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from pipeline.config import REPO_ROOT
from pipeline.console import get_logger
from pipeline.errors import UserError

log = get_logger("native")

OUT_ROOT = REPO_ROOT / "build"
# No FMA contraction in the contract arithmetic (docs/contract.md); -O3 vectorizes the per-channel
# lerps, which IEEE semantics permit without -ffast-math.
CXX_FLAGS = ("-O3", "-std=c++17", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math",
             "-Wall", "-Wextra", "-Werror", "-pthread")


class BuildError(UserError, RuntimeError):
    """A compiler is missing or failed; the message says which and shows its output."""


def _rel(p: Path) -> str:
    try:
        return str(Path(p).resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(p)


@dataclass(frozen=True)
class NativeTarget:
    """One binary: `compiled` go on the command line, `sources` are every file that decides
    the bytes (compiled files and the headers they include)."""

    name: str
    output: Path
    compiled: tuple[Path, ...]
    sources: tuple[Path, ...]
    flags: tuple[str, ...] = CXX_FLAGS
    compiler: str = "cxx"          # cxx | nvcc

    def digest(self) -> str:
        """sha256 over the sources (repository paths and bytes) and the flags."""
        h = hashlib.sha256()
        for s in self.sources:
            h.update(_rel(s).encode() + b"\0" + Path(s).read_bytes() + b"\0")
        h.update(" ".join(self.flags).encode())
        return h.hexdigest()

    @property
    def stamp(self) -> Path:
        return self.output.with_name(self.output.name + ".sha256")

    def is_current(self) -> bool:
        return (self.output.is_file() and self.stamp.is_file()
                and self.stamp.read_text().strip() == self.digest())

    def build(self, force: bool = False) -> Path:
        """The binary, compiled when missing, stale or forced."""
        if not force and self.is_current():
            return self.output
        tool = _compiler(self.compiler)
        self.output.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-" + self.output.name + ".", dir=self.output.parent)
        os.close(fd)
        try:
            cmd = [tool, *self.flags, *map(str, self.compiled), "-o", tmp]
            log.info("compiling %s", " ".join(cmd))
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0 or r.stderr.strip():
                raise BuildError(f"{self.output}: compiler failed or warned (rc={r.returncode}):\n"
                                 f"{r.stderr}{r.stdout}")
            os.chmod(tmp, 0o755)
            os.replace(tmp, self.output)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        tmp_stamp = self.stamp.with_name(".tmp-" + self.stamp.name + f".{os.getpid()}")
        tmp_stamp.write_text(self.digest() + "\n")
        os.replace(tmp_stamp, self.stamp)
        return self.output


def _compiler(kind: str) -> str:
    if kind == "cxx":
        cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
        if not cxx:
            raise BuildError("no C++ compiler found (set CXX or install g++)")
        return cxx
    if kind == "nvcc":
        nvcc = nvcc_path()
        if not nvcc:
            raise BuildError("nvcc not found (set NVCC or put the CUDA toolkit on PATH)")
        return nvcc
    raise BuildError(f"unknown compiler kind {kind!r}")


def nvcc_path() -> str | None:
    return os.environ.get("NVCC") or shutil.which("nvcc") or (
        "/usr/local/cuda/bin/nvcc" if Path("/usr/local/cuda/bin/nvcc").is_file() else None)


def build_cli(prog: str, description: str, targets: dict, argv=None) -> int:
    """`prog TARGET [--force]` for a stage's binaries: targets maps a name (or 'all') to the
    NativeTargets it builds; prints each binary's path, or one line on a build error."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog=prog, description=description)
    ap.add_argument("target", choices=tuple(targets), nargs="?" if len(targets) == 1 else None,
                    default=next(iter(targets)))
    ap.add_argument("--force", action="store_true", help="rebuild even when sources are unchanged")
    args = ap.parse_args(argv)
    try:
        for t in targets[args.target]:
            print(t.build(args.force))
    except BuildError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0
