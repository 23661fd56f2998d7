"""Shared fixtures: one real smoke-profile pipeline run per test session, reused by the tests of
later stages (synth -> train -> export -> infer -> bench on the 2x2x2x2, 16x16 profile)."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SMOKE_STAGES = ("synth", "train", "train.export", "infer_cuda", "bench")


def python_block(doc: str) -> str:
    """The one ```python block of docs/<doc> (a test runs it as written)."""
    import re

    blocks = re.findall(r"```python\n(.*?)```", (REPO / "docs" / doc).read_text(), re.S)
    assert len(blocks) == 1, f"docs/{doc}: {len(blocks)} python blocks, expected one"
    return blocks[0]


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
# tests/test_infer_native.py it starts before the tests, in its own process, so that it runs
# beside them (the test's fixture waits for it). Under pytest-xdist (`make test` runs two
# workers) the controller starts it once and the workers find it through CUDA_CHECK_ENV.
CUDA_CHECK_ENV = "QTP_TEST_CUDA_CHECK"
_CUDA_CHECK: dict = {}


def _selects_native_tests(config) -> bool:
    target = (REPO / "tests" / "test_infer_native.py").resolve()
    for arg in config.args or ["."]:
        path = (Path(config.invocation_params.dir) / str(arg).split("::")[0]).resolve()
        if path == target or (path.is_dir() and target.is_relative_to(path)):
            return True
    return False


def pytest_configure(config):
    # pytest-xdist hands out files in the collection's order (SLOW_FILES below), not re-sorted
    # by how many tests each holds (its default for --dist loadfile/loadscope)
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False
    if hasattr(config, "workerinput") or os.environ.get(CUDA_CHECK_ENV):
        return                     # an xdist worker, or a pytest run inside a test
    from infer_cuda import build, kernel

    if config.option.collectonly or not _selects_native_tests(config):
        return
    if build.nvcc_path() is None or kernel.gpu_available() or build.CUDA.is_current():
        return
    import tempfile
    folder = Path(tempfile.mkdtemp(prefix="qtp-cuda-check-"))
    out = folder / "qtp_infer"
    # The exit code lands in folder/rc (written last, atomically): any process can wait for it.
    code = ("import os, sys, traceback\n"
            "from infer_cuda.build import build_cuda\n"
            "rc = 0\n"
            "try:\n"
            f"    build_cuda(archs=('90',), output={str(out)!r}, compile_check=True)\n"
            "except BaseException:\n"
            "    traceback.print_exc(); rc = 1\n"
            f"open({str(folder / 'rc.tmp')!r}, 'w').write(str(rc))\n"
            f"os.replace({str(folder / 'rc.tmp')!r}, {str(folder / 'rc')!r})\n")
    log = open(folder / "nvcc.log", "w")
    _CUDA_CHECK.update(folder=folder, log=log, proc=subprocess.Popen(
        [sys.executable, "-c", code], cwd=REPO, stdout=log, stderr=subprocess.STDOUT))
    os.environ[CUDA_CHECK_ENV] = str(folder)


def background_cuda_build():
    """The sm_90 compile check started with the session: (path, None) once it built, (None,
    its output) if it failed, None where it was not started (no nvcc, a GPU, a current build)."""
    folder = os.environ.get(CUDA_CHECK_ENV)
    if not folder:
        return None
    folder = Path(folder)
    deadline = time.time() + 1800
    while not (folder / "rc").is_file():
        if time.time() > deadline:
            return None, "the background CUDA compile check did not finish in 30 minutes"
        time.sleep(0.5)
    if (folder / "rc").read_text().strip() != "0":
        return None, (folder / "nvcc.log").read_text()
    return folder / "qtp_infer", None


def pytest_unconfigure(config):
    if _CUDA_CHECK:
        import shutil
        _CUDA_CHECK["proc"].kill()
        _CUDA_CHECK["proc"].wait()
        _CUDA_CHECK["log"].close()
        shutil.rmtree(_CUDA_CHECK["folder"], ignore_errors=True)
        os.environ.pop(CUDA_CHECK_ENV, None)


# Files that take over about 10 s, longest first (measured on this 2-core machine in a fresh
# clone: pytest --durations=0, summed per file). They are collected first, and pytest-xdist hands
# files out in that order (pytest_configure turns off its own re-sorting by test count, which
# had left a 55 s file for the end while the other worker idled), so the short files fill in at
# the end. test_workflow.py makes the shared smoke build for the files after it; the first
# tests of test_ray_executor.py, beside it, do not need it.
SLOW_FILES = ("test_ray_executor.py", "test_workflow.py", "test_infer_native.py", "test_train_stage.py",
              "test_train_model.py", "test_infer_fast.py", "test_blender_render.py", "test_sweep.py",
              "test_mitsuba_plugin.py", "test_measured_import.py", "test_bench_accuracy.py",
              "test_shell_render.py", "test_bench_stress.py", "test_pipeline_stage.py",
              "test_synth_dataset.py", "test_user_errors.py", "test_synthesis.py", "test_import_bench.py",
              "test_infer_emulator.py", "test_shell_synthesis.py", "test_bench_report.py",
              "test_shell_trace.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: k for k, name in enumerate(SLOW_FILES)}
    items.sort(key=lambda item: rank.get(Path(str(item.fspath)).name, len(SLOW_FILES)))


def _available(module: str) -> bool:
    path = REPO / Path(*module.split("."))
    return (path / "__main__.py").is_file() or path.with_suffix(".py").is_file()


@pytest.fixture(scope="session")
def smoke_build(tmp_path_factory) -> Path:
    """Build folder holding a complete smoke run of the default material; the material's stage
    folders are under <build>/smoke/leather/."""
    def make(build: Path) -> None:
        for module in SMOKE_STAGES:
            if not _available(module):
                pytest.fail(f"stage module {module} is missing")
            run_stage_cli(module, build)

    return shared_build(tmp_path_factory, "smoke_build", make)


def shared_build(tmp_path_factory, name: str, make) -> Path:
    """A folder made once per test session by make(folder). Under pytest-xdist the workers
    share it: the first one makes it under a lock in the session's common temporary folder,
    the others wait and reuse it (tests only read it, or copy it first)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        folder = tmp_path_factory.mktemp(name)
        make(folder)
        return folder
    import fcntl
    root = tmp_path_factory.getbasetemp().parent
    folder, done = root / name, root / f"{name}.done"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if done.is_file():
            if done.read_text() != "ok":
                pytest.fail(f"{name}: making it failed in another worker:\n{done.read_text()}")
            return folder
        try:
            folder.mkdir()
            make(folder)
        except BaseException as e:
            done.write_text(f"{type(e).__name__}: {e}"[-4000:])
            raise
        done.write_text("ok")
    return folder


@pytest.fixture(scope="session")
def smoke_root(smoke_build) -> Path:
    return smoke_build / "smoke" / "leather"
