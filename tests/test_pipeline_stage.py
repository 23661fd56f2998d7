"""Stage runner: skip when unchanged, rerun on its own config section, input content or
--force, and a stage killed mid-way leaves no stamp and runs again."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def demo(tmp_path, *args, env=None):
    e = dict(os.environ, **(env or {}))
    r = subprocess.run([sys.executable, "-m", "tests.demo_stage", "--profile", "smoke",
                        "--build-dir", str(tmp_path), *args],
                       cwd=REPO, capture_output=True, text=True, timeout=120, env=e)
    assert r.returncode == 0, r.stderr
    return r


def runs(tmp_path):
    return int((tmp_path / "smoke" / "leather" / "demo" / "runs.txt").read_text())


def test_skip_and_rerun_rules(tmp_path):
    inp = tmp_path / "input.txt"
    inp.write_text("a")
    env = {"BTF_DEMO_INPUT": str(inp)}
    demo(tmp_path, env=env)
    assert runs(tmp_path) == 1
    out = tmp_path / "smoke" / "leather" / "demo"
    assert (out / ".stamp.json").is_file() and (out / "config.resolved.yaml").is_file()
    r = demo(tmp_path, env=env)
    assert runs(tmp_path) == 1 and "up to date" in r.stderr          # unchanged: no work
    demo(tmp_path, "--set", "train.epochs=5", env=env)                 # unrelated section
    assert runs(tmp_path) == 1
    demo(tmp_path, "--set", "bench.repeats=9", env=env)                # its own section
    assert runs(tmp_path) == 2
    os.utime(inp, None)                                                # touched, same content
    demo(tmp_path, "--set", "bench.repeats=9", env=env)
    assert runs(tmp_path) == 2
    inp.write_text("b")                                                # content changed
    demo(tmp_path, "--set", "bench.repeats=9", env=env)
    assert runs(tmp_path) == 3
    demo(tmp_path, "--set", "bench.repeats=9", "--force", env=env)
    assert runs(tmp_path) == 4
    (out / "summary.json").unlink()                                    # output lost
    demo(tmp_path, "--set", "bench.repeats=9", env=env)
    assert runs(tmp_path) == 5 and (out / "summary.json").is_file()
    summary = out / "summary.json"
    text = summary.read_text()
    os.utime(summary, None)                                            # touched, same content
    demo(tmp_path, "--set", "bench.repeats=9", env=env)
    assert runs(tmp_path) == 5
    summary.write_text(text.replace("9", "8"))                         # same size, new content
    demo(tmp_path, "--set", "bench.repeats=9", env=env)
    assert runs(tmp_path) == 6


def test_missing_input_is_a_clear_error(tmp_path):
    e = dict(os.environ, BTF_DEMO_INPUT=str(tmp_path / "nope.txt"))
    r = subprocess.run([sys.executable, "-m", "tests.demo_stage", "--profile", "smoke",
                        "--build-dir", str(tmp_path)], cwd=REPO, capture_output=True,
                       text=True, timeout=60, env=e)
    assert r.returncode == 1 and "nope.txt" in r.stderr


def test_killed_stage_leaves_no_stamp_and_reruns(tmp_path):
    demo(tmp_path)
    out = tmp_path / "smoke" / "leather" / "demo"
    env = dict(os.environ, BTF_DEMO_SLEEP="30")
    p = subprocess.Popen([sys.executable, "-m", "tests.demo_stage", "--profile", "smoke", "--force",
                          "--build-dir", str(tmp_path)], cwd=REPO, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while not (out / "started").exists() and time.time() < deadline:
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    assert not (out / ".stamp.json").exists()
    assert not [f for f in out.iterdir() if f.name.startswith(".tmp-")]
    n = runs(tmp_path)
    demo(tmp_path)
    assert runs(tmp_path) == n + 1 and (out / ".stamp.json").exists()


def test_atomic_write_keeps_old_file_on_error(tmp_path):
    from pipeline.io import atomic_write
    target = tmp_path / "f.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as f:
            f.write(b"new partial")
            raise RuntimeError("interrupted")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.bin"]


def test_make_help_lists_every_target():
    r = subprocess.run(["make", "-s", "help"], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0
    for target in ("setup", "synth", "train", "export", "infer", "bench", "all", "smoke", "test",
                   "clean", "report", "stress", "cuda"):
        assert f"make {target} " in r.stdout, target
