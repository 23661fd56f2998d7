"""Stage runner: skip when unchanged, rerun on its own config section, input content or
--force; --force works from nothing and swaps the outputs in at the end; a stage killed mid-way
leaves no stamp and runs again, a forced run killed mid-way leaves the previous outputs; named
runs keep apart."""
import errno
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.stage import stage_main

REPO = Path(__file__).resolve().parent.parent


def demo(tmp_path, *args, env=None):
    e = dict(os.environ, **(env or {}))
    r = subprocess.run([sys.executable, "-m", "tests.demo_stage", "--profile", "smoke",
                        "--build-dir", str(tmp_path), *args],
                       cwd=REPO, capture_output=True, text=True, timeout=120, env=e)
    assert r.returncode == 0, r.stderr
    return r


def runs(tmp_path, root=None):
    return int(((root or tmp_path / "smoke" / "leather") / "demo_runs.txt").read_text())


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
    assert runs(tmp_path) == 4 and (out / "run_number.txt").read_text() == "4"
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


def _kill_mid_run(tmp_path, *args):
    """Start the demo stage with a sleep half-way and SIGKILL it there."""
    root = tmp_path / "smoke" / "leather"
    (root / "demo_started").unlink(missing_ok=True)
    env = dict(os.environ, BTF_DEMO_SLEEP="30")
    p = subprocess.Popen([sys.executable, "-m", "tests.demo_stage", "--profile", "smoke", *args,
                          "--build-dir", str(tmp_path)], cwd=REPO, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while not (root / "demo_started").exists() and time.time() < deadline:
        time.sleep(0.05)
    assert (root / "demo_started").exists(), "the demo stage did not start"
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)


def test_killed_stage_leaves_no_stamp_and_reruns(tmp_path):
    demo(tmp_path)
    out = tmp_path / "smoke" / "leather" / "demo"
    _kill_mid_run(tmp_path, "--set", "bench.repeats=7")     # a changed setting: a normal rerun
    assert not (out / ".stamp.json").exists()
    assert not [f for f in out.iterdir() if f.name.startswith(".tmp-")]
    n = runs(tmp_path)
    demo(tmp_path)
    assert runs(tmp_path) == n + 1 and (out / ".stamp.json").exists()


def test_force_starts_from_nothing_and_swaps_at_the_end(tmp_path):
    root = tmp_path / "smoke" / "leather"
    out = root / "demo"
    demo(tmp_path)
    (out / "leftover.txt").write_text("from an earlier run")
    stamp = (out / ".stamp.json").read_bytes()
    r = demo(tmp_path, "--force")
    assert "from nothing" in r.stderr
    assert runs(tmp_path) == 2 and (out / "run_number.txt").read_text() == "2"
    assert not (out / "leftover.txt").exists()                   # nothing carried over
    assert (out / ".stamp.json").read_bytes() != stamp           # a new stamp (new mtimes)
    assert sorted(p.name for p in root.iterdir() if p.name != ".lock") == ["demo", "demo_runs.txt"]
    # Killed mid-way through a forced run: the previous outputs and their stamp stay usable.
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    _kill_mid_run(tmp_path, "--force")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    r = demo(tmp_path)
    assert "up to date" in r.stderr and runs(tmp_path) == 3      # the killed run counted once
    assert sorted(p.name for p in root.iterdir() if p.name != ".lock") == ["demo", "demo_runs.txt", "demo_started"]


def test_swap_interrupted_between_renames_is_undone(tmp_path):
    """A kill between moving the old outputs aside and renaming the new ones in: the next run
    puts the old outputs back and finds them up to date."""
    root = tmp_path / "smoke" / "leather"
    demo(tmp_path)
    (root / "demo").rename(root / ".tmp-demo.old")
    (root / ".tmp-demo.force").mkdir()
    r = demo(tmp_path)
    assert "restored the previous outputs" in r.stderr and "up to date" in r.stderr
    assert sorted(p.name for p in root.iterdir() if p.name != ".lock") == ["demo", "demo_runs.txt"]


def test_outputs_linked_from_elsewhere_are_replaced_not_deleted(tmp_path):
    """A stage's folder that is a link to outputs kept elsewhere (a dataset shared between
    runs): a forced run swaps its new outputs in for the link, and the folder it pointed to
    keeps every file."""
    root = tmp_path / "smoke" / "leather"
    demo(tmp_path)
    shared = tmp_path / "shared"
    (root / "demo").rename(shared)
    (root / "demo").symlink_to(shared, target_is_directory=True)
    kept = {p.name: p.read_bytes() for p in shared.iterdir()}
    demo(tmp_path, "--force")
    assert (root / "demo").is_dir() and not (root / "demo").is_symlink()
    assert (root / "demo" / "run_number.txt").read_text() == "2"
    assert {p.name: p.read_bytes() for p in shared.iterdir()} == kept
    assert not [p.name for p in root.iterdir() if p.name.startswith(".tmp-")]
    # a link whose folder has gone is replaced the same way
    shutil.rmtree(root / "demo")
    (root / "demo").symlink_to(tmp_path / "gone", target_is_directory=True)
    demo(tmp_path, "--force")
    assert (root / "demo").is_dir() and not (root / "demo").is_symlink()
    assert not [p.name for p in root.iterdir() if p.name.startswith(".tmp-")]


def test_named_runs_keep_apart(tmp_path):
    """Two named runs with different settings, and the default run, leave each other's outputs
    untouched byte for byte; each named run records its overrides."""
    import json

    def snapshot(folder):
        return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
                if p.is_file()}

    demo(tmp_path)
    default = tmp_path / "smoke" / "leather"
    a = tmp_path / "runs" / "a" / "smoke" / "leather"
    b = tmp_path / "runs" / "b" / "smoke" / "leather"
    demo(tmp_path, "--run", "a", "--set", "bench.repeats=3")
    snap_default, snap_a = snapshot(default), snapshot(a)
    demo(tmp_path, "--run", "b", "--set", "bench.repeats=11")
    demo(tmp_path, "--run", "b", "--set", "bench.repeats=11", "--force")
    assert snapshot(default) == snap_default and snapshot(a) == snap_a
    assert json.loads((a / "demo" / "summary.json").read_text())["repeats"] == 3
    assert json.loads((b / "demo" / "summary.json").read_text())["repeats"] == 11
    rec = json.loads((b / "run.json").read_text())
    assert rec["run"] == "b" and rec["overrides"] == ["bench.repeats=11"]
    r = subprocess.run([sys.executable, "-m", "tests.demo_stage", "--profile", "smoke",
                        "--build-dir", str(tmp_path), "--run", "../x"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a usable run name" in r.stderr


def test_a_run_with_the_same_key_links_another_runs_outputs(tmp_path):
    """A named run whose stage has the default run's key (inputs, settings, code) takes the
    default's outputs as hard links and says from where; when its settings change it runs, and
    its rerun (which writes run_number.txt in place, over a private copy of the link) leaves the
    default's files as they were; a third run links from the named one."""
    default = tmp_path / "smoke" / "leather"
    x = tmp_path / "runs" / "x" / "smoke" / "leather"
    y = tmp_path / "runs" / "y" / "smoke" / "leather"
    demo(tmp_path)
    before = {p.name: p.read_bytes() for p in (default / "demo").iterdir()}
    r = demo(tmp_path, "--run", "x", "--set", "train.epochs=3")       # another section only
    assert "linked its outputs" in r.stderr and str(default / "demo") in r.stderr
    assert not (x / "demo_runs.txt").exists()                          # nothing ran
    for name in ("summary.json", "run_number.txt"):
        assert os.stat(x / "demo" / name).st_ino == os.stat(default / "demo" / name).st_ino
    assert "up to date" in demo(tmp_path, "--run", "x", "--set", "train.epochs=3").stderr
    demo(tmp_path, "--run", "x", "--set", "bench.repeats=7")           # its own section: runs
    assert runs(tmp_path, x) == 1
    assert {p.name: p.read_bytes() for p in (default / "demo").iterdir()} == before
    assert os.stat(x / "demo" / "run_number.txt").st_nlink == 1
    r = demo(tmp_path, "--run", "y", "--set", "bench.repeats=7")
    assert "linked its outputs" in r.stderr and str(x / "demo") in r.stderr
    assert not (y / "demo_runs.txt").exists()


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


def test_a_moved_build_folder_stays_up_to_date(tmp_path):
    """Stamps name other stages' files relative to the material folder: a copied or moved
    build is still up to date instead of rerunning every stage."""
    import shutil

    inp = tmp_path / "a" / "smoke" / "leather" / "extra.txt"
    inp.parent.mkdir(parents=True)
    inp.write_text("x")
    env = {"BTF_DEMO_INPUT": str(inp)}
    demo(tmp_path / "a", env=env)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    moved = tmp_path / "b" / "smoke" / "leather" / "extra.txt"
    r = demo(tmp_path / "b", env={"BTF_DEMO_INPUT": str(moved)})
    assert "up to date" in r.stderr and runs(tmp_path / "b") == 1


def test_ctrl_c_swallowed_by_a_bare_except_still_stops(tmp_path):
    """A Ctrl-C that lands in a library's bare `except:` (Brevitas' import has one; bench ran to
    the end and exited 0) is raised again until it gets through: exit 130 within seconds, one
    line, no traceback, no stamp."""
    root = tmp_path / "smoke" / "leather"
    env = dict(os.environ, BTF_DEMO_SLEEP="20", BTF_DEMO_SWALLOW="1")
    p = subprocess.Popen([sys.executable, "-m", "tests.demo_stage", "--profile", "smoke",
                          "--build-dir", str(tmp_path)], cwd=REPO, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (root / "demo_started").exists() and time.time() < deadline:
        time.sleep(0.05)
    assert (root / "demo_started").exists(), "the demo stage did not start"
    time.sleep(0.3)
    t0 = time.time()
    p.send_signal(signal.SIGINT)
    err = p.communicate(timeout=15)[1]
    assert p.returncode == 130, err
    assert time.time() - t0 < 5
    assert "Traceback" not in err and "interrupted" in err
    assert not (root / "demo" / ".stamp.json").exists()


def test_ctrl_c_of_a_forced_run_says_the_previous_outputs_stay(tmp_path):
    """Ctrl-C during --force: a forced run has nothing to resume (its staging folder is
    dropped), so the line says the previous outputs are as they were, not 'resume'."""
    root = tmp_path / "smoke" / "leather"
    demo(tmp_path)
    before = (root / "demo" / "run_number.txt").read_text()
    env = dict(os.environ, BTF_DEMO_SLEEP="20")
    p = subprocess.Popen([sys.executable, "-m", "tests.demo_stage", "--profile", "smoke",
                          "--build-dir", str(tmp_path), "--force"], cwd=REPO, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (root / "demo_started").exists() and time.time() < deadline:
        time.sleep(0.05)
    assert (root / "demo_started").exists(), "the demo stage did not start"
    p.send_signal(signal.SIGINT)
    err = p.communicate(timeout=15)[1]
    assert p.returncode == 130, err
    assert "previous outputs" in err and "as they were" in err and "resume" not in err, err
    assert (root / "demo" / "run_number.txt").read_text() == before


@pytest.mark.parametrize("code, advice", [(errno.ENOSPC, "free some disk space"),
                                          (errno.EROFS, "make the folder writable")])
def test_failed_write_is_one_line(tmp_path, monkeypatch, capfd, code, advice):
    """A full disk or a read-only folder while a stage writes (the review saw tracebacks from
    config.resolved.yaml and save_torch_atomic): one line naming the file and what to do, exit 1,
    no stamp; the next run, with space again, completes."""
    from pipeline import io as pio
    from tests.demo_stage import STAGE

    def fail(fd):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(pio.os, "fsync", fail)
    rc = stage_main(STAGE, ["--profile", "smoke", "--build-dir", str(tmp_path)])
    err = capfd.readouterr().err.strip()
    assert rc == 1
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert os.strerror(code) in err and advice in err and str(tmp_path) in err
    out = tmp_path / "smoke" / "leather" / "demo"
    assert not (out / ".stamp.json").exists()
    monkeypatch.undo()
    assert stage_main(STAGE, ["--profile", "smoke", "--build-dir", str(tmp_path)]) == 0
    assert (out / "summary.json").is_file() and (out / ".stamp.json").is_file()


def test_two_runs_on_one_folder_do_not_interleave(tmp_path):
    """Two runs of a stage on one material folder (the review's two concurrent make all both
    did all the work): the second waits with one line while the first holds the folder's lock,
    then finds the stage up to date."""
    root = tmp_path / "smoke" / "leather"
    env = dict(os.environ, BTF_DEMO_SLEEP="3")
    cmd = [sys.executable, "-m", "tests.demo_stage", "--profile", "smoke", "--build-dir", str(tmp_path)]
    a = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (root / "demo_started").exists() and time.time() < deadline:
        time.sleep(0.05)
    b = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    a_err = a.communicate(timeout=60)[1]
    assert a.returncode == 0 and b.returncode == 0, (a_err, b.stderr)
    assert f"pid {a.pid}" in b.stderr and "waiting for it" in b.stderr
    assert "up to date" in b.stderr
    assert (root / "demo_runs.txt").read_text() == "1"
