"""The Blender worker's virtual environment, .venv-blender (requirements-blender.txt).

bpy pins numpy<2, so it lives apart from .venv, and only the worker (synth/blender_worker.py)
imports it. `ensure()` creates or updates the environment when it is missing or its
requirements changed (a stamp holds their sha256), under a file lock so that parallel workers
wait for one install; `make setup` runs it too (`python -m synth.blender_env`).
`blender.python` names another interpreter that has bpy instead.
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

from pipeline.config import REPO_ROOT
from pipeline.console import get_logger
from pipeline.errors import UserError

VENV = REPO_ROOT / ".venv-blender"
REQUIREMENTS = REPO_ROOT / "requirements-blender.txt"
STAMP = ".requirements.sha256"
log = get_logger("blender")


class BlenderEnvError(UserError):
    """The Blender environment is missing and could not be made, or bpy does not import."""


def _digest() -> str:
    return hashlib.sha256(REQUIREMENTS.read_bytes()).hexdigest()


def venv_python(venv: Path = VENV) -> Path:
    return venv / "bin" / "python"


def is_current(venv: Path = VENV) -> bool:
    stamp = venv / STAMP
    return venv_python(venv).is_file() and stamp.is_file() and stamp.read_text().strip() == _digest()


def _base_python() -> str:
    """A CPython 3.11 to create the environment with (bpy 5.0.1's wheels are cp311)."""
    if sys.version_info[:2] == (3, 11):
        return sys.executable
    found = shutil.which("python3.11")
    if not found:
        raise BlenderEnvError("synth.renderer blender: bpy needs CPython 3.11 (python3.11 not found "
                              "on PATH)")
    return found


def ensure(venv: Path = VENV) -> Path:
    """The environment's python, created or updated first if needed (minutes, once)."""
    if is_current(venv):
        return venv_python(venv)
    venv.parent.mkdir(parents=True, exist_ok=True)
    with open(venv.parent / f"{venv.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if is_current(venv):                  # another process made it while we waited
            return venv_python(venv)
        log.info(f"creating {venv.name} for the Blender worker ({REQUIREMENTS.name}: bpy is a "
                 f"~375 MB download on first use; later runs reuse it)")
        steps = []
        if not venv_python(venv).is_file():
            steps.append([_base_python(), "-m", "venv", str(venv)])
        steps.append([str(venv_python(venv)), "-m", "pip", "install", "--disable-pip-version-check",
                      "-q", "-r", str(REQUIREMENTS)])
        for cmd in steps:
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                raise BlenderEnvError(f"{venv}: `{' '.join(cmd)}` failed (exit {r.returncode}): "
                                      f"{(r.stderr or r.stdout).strip()[-800:]}")
        tmp = venv / f"{STAMP}.tmp"
        tmp.write_text(_digest() + "\n")
        os.replace(tmp, venv / STAMP)
        log.info(f"{venv.name} ready")
    return venv_python(venv)


def python_for(option: str) -> Path:
    """The interpreter that runs the worker: blender.python, or the project's environment."""
    if option:
        p = Path(option).expanduser()
        if not p.is_file():
            raise BlenderEnvError(f"blender.python: {option!r} is not a file")
        return p
    return ensure()


def main() -> int:
    try:
        py = ensure()
    except UserError as e:
        log.error(str(e))
        return e.exit_code
    r = subprocess.run([str(py), "-c", "import bpy; print(bpy.app.version_string)"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        log.error(f"{py}: bpy does not import: {r.stderr.strip()[-800:]}")
        return 1
    log.info(f"{VENV.name}: Blender {r.stdout.strip().splitlines()[-1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
