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
