"""Every bad input a user can hand a stage ends in one line on stderr that names the file and
what to do, a non-zero exit (2 for config), no traceback and nothing written: the cases a
review reproduced, through the real CLIs on the session's smoke build."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REPO

from pipeline.formats import export as ef


def cli(module, build: Path, *args, material="leather", env=None):
    cmd = [sys.executable, "-m", module, "--material", material, "--profile", "smoke",
           "--build-dir", str(build), *args]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, **(env or {})))


def one_line(r, *needles, code=1):
    err = r.stderr.strip()
    assert r.returncode == code, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    assert len(err.splitlines()) == 1, err
    for n in needles:
        assert str(n) in err, (n, err)
    return err


@pytest.fixture()
def copy_build(smoke_build, tmp_path) -> Path:
    """A private copy of the smoke build that a test may corrupt (the intact export kept
    beside it as export.orig)."""
    dest = tmp_path / "build"
    shutil.copytree(smoke_build, dest, symlinks=True)
    return dest


@pytest.mark.parametrize("module", ["bench", "bench.stress"])
def test_missing_export_file(copy_build, module):
    export = copy_build / "smoke" / "leather" / "export"
    (export / ef.WEIGHTS_FILE).unlink()
    r = cli(module, copy_build, "--force", *(["--set", "bench.stress_glossy=0"]
                                             if module == "bench.stress" else []))
    assert r.returncode != 0
    assert "Traceback" not in r.stderr and ef.WEIGHTS_FILE in r.stderr


@pytest.mark.parametrize("module,case", [("bench", "files as a list"),
                                         ("infer_cuda", "null layer entry")])
def test_corrupt_model_json_types(copy_build, module, case):
    """model.json with `files` as a list, or a null layer entry: refused in one line."""
    export = copy_build / "smoke" / "leather" / "export"
    m = json.loads((export / ef.MODEL_JSON).read_text())
    if case == "files as a list":
        m["files"] = list(m["files"])
    else:
        m["layers"][1] = None
    (export / ef.MODEL_JSON).write_text(json.dumps(m))
    one_line(cli(module, copy_build, "--force"), export / ef.MODEL_JSON)


def test_config_errors_exit_2_with_hint(smoke_build):
    r = cli("bench", smoke_build, "--set", "train.hidden=48")
    one_line(r, "train.hidden", "16, 32, 64", code=2)
    r = cli("bench", smoke_build, material="lether")
    one_line(r, "lether", code=2)


def test_ctrl_c_says_what_was_kept(tmp_path):
    out = tmp_path / "smoke" / "leather" / "demo"
    p = subprocess.Popen([sys.executable, "-m", "tests.demo_stage", "--profile", "smoke",
                          "--build-dir", str(tmp_path)], cwd=REPO,
                         env=dict(os.environ, BTF_DEMO_SLEEP="30"), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True,
                         # A suite started in the background inherits SIGINT ignored, and Python
                         # then installs no KeyboardInterrupt handler: give the child the default.
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 60
    while not (out.parent / "demo_started").exists() and time.time() < deadline:
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "interrupted" in err and "resume" in err and str(out) in err
    assert not (out / ".stamp.json").exists()


def test_verify_finds_bit_rot_that_keeps_size_and_mtime(copy_build):
    """A byte flipped in the grid cache with its mtime restored is 'up to date' everywhere (size
    and mtime are trusted); `python -m pipeline.verify` (make verify) hashes it again and names
    it, exit 1; the intact build verifies, exit 0."""
    r = cli("pipeline.verify", copy_build)
    assert r.returncode == 0, r.stderr
    assert "synth" in r.stderr and "match their stamp" in r.stderr
    cache = copy_build / "smoke" / "leather" / "synth" / "cache_grid.f16.npy"
    st = cache.stat()
    raw = bytearray(cache.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    cache.write_bytes(bytes(raw))
    os.utime(cache, ns=(st.st_atime_ns, st.st_mtime_ns))
    r = cli("pipeline.verify", copy_build)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert "changed: cache_grid.f16.npy" in r.stderr and "make synth FORCE=1" in r.stderr
