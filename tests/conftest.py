"""Shared fixtures: one real smoke-profile pipeline run per test session, reused by the tests of
later stages (synth -> train -> export -> infer -> bench on the 2x2x2x2, 16x16 profile)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SMOKE_STAGES = ("synth", "train", "train.export", "infer_cuda", "bench")


def run_stage_cli(module: str, build_dir: Path, *args: str, material: str = "leather",
                  profile: str = "smoke", timeout: float = 600, check: bool = True):
    """Run `python -m <module>` like make does; returns the CompletedProcess."""
    cmd = [sys.executable, "-m", module, "--material", material, "--profile", profile,
           "--build-dir", str(build_dir), *args]
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout,
                       env=dict(os.environ))
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
    return r


# The CUDA compile check takes over a minute of nvcc; when the session will run
# tests/test_infer_native.py it starts right after collection, in its own process, so that it
# runs beside the other tests on the second core (the test's fixture waits for it).
_CUDA_CHECK: dict = {}


def pytest_collection_finish(session):
    from infer_cuda import build, kernel

    if not any(Path(str(item.fspath)).name == "test_infer_native.py" for item in session.items):
        return
    if build.nvcc_path() is None or kernel.gpu_available() or build.CUDA.is_current():
        return
    import tempfile
    folder = Path(tempfile.mkdtemp(prefix="qtp-cuda-check-"))
    out = folder / "qtp_infer"
    code = ("import sys; from infer_cuda.build import build_cuda; "
            f"build_cuda(archs=('90',), output={str(out)!r}, compile_check=True)")
    log = open(folder / "nvcc.log", "w+")
    _CUDA_CHECK.update(output=out, log=log, folder=folder, proc=subprocess.Popen(
        [sys.executable, "-c", code], cwd=REPO, stdout=log, stderr=subprocess.STDOUT))


def background_cuda_build():
    """The sm_90 compile check started with the session: (path, None) once it built, (None,
    its output) if it failed, None where it was not started (no nvcc, a GPU, a current build)."""
    if not _CUDA_CHECK:
        return None
    rc = _CUDA_CHECK["proc"].wait()
    if rc != 0:
        _CUDA_CHECK["log"].seek(0)
        return None, _CUDA_CHECK["log"].read()
    return _CUDA_CHECK["output"], None


def pytest_sessionfinish(session, exitstatus):
    if _CUDA_CHECK:
        import shutil
        _CUDA_CHECK["proc"].kill()
        _CUDA_CHECK["proc"].wait()
        _CUDA_CHECK["log"].close()
        shutil.rmtree(_CUDA_CHECK["folder"], ignore_errors=True)


def _available(module: str) -> bool:
    path = REPO / Path(*module.split("."))
    return (path / "__main__.py").is_file() or path.with_suffix(".py").is_file()


@pytest.fixture(scope="session")
def smoke_build(tmp_path_factory) -> Path:
    """Build folder holding a complete smoke run of the default material; the material's stage
    folders are under <build>/smoke/leather/."""
    build = tmp_path_factory.mktemp("smoke_build")
    for module in SMOKE_STAGES:
        if not _available(module):
            pytest.fail(f"stage module {module} is missing")
        run_stage_cli(module, build)
    return build


@pytest.fixture(scope="session")
def smoke_root(smoke_build) -> Path:
    return smoke_build / "smoke" / "leather"
