"""The ray executor (pipeline/executor.py, synth/ray_render.py) on a real local Ray cluster of two
worker CPUs: a dataset rendered through Ray is byte-identical to the local render, and a worker
killed (SIGKILL, from outside) in the middle of a render task is restarted, its task run again,
and the dataset still completes with the same bytes; an export trained inside a Ray task has the
bytes of the local one; a fan-out driver killed midway leaves nothing running, and its rerun
resumes and completes; and Blender's renders through Ray have the local bytes."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("ray")

from conftest import REPO                                   # noqa: E402
from pipeline.config import load_config                    # noqa: E402
from pipeline.formats import dataset as ds                 # noqa: E402
from pipeline.executor import ray_session                  # noqa: E402
from synth.stage import render_dataset                     # noqa: E402

SMALL = ["synth.n_dirs=2", "synth.resolution=16", "synth.samples_per_axis=1",
         "synth.heldout_pairs=4", "synth.validation_pairs=4"]
# Renders long enough (a few seconds per material) to be caught midway: LONGER's tasks are
# single views, DRIVER's whole datasets of 16 views. DRIVER's leather renders for about 7 s on a
# 2-core EPYC; at 80 texels it took 1.4 s, and a killed driver's stage process (which dies only
# once Ray tears its worker down) sometimes finished the dataset first.
LONGER = ["synth.n_dirs=3", "synth.resolution=48", "synth.samples_per_axis=2",
          "synth.heldout_pairs=2", "synth.validation_pairs=2"]
DRIVER = ["synth.n_dirs=4", "synth.resolution=176", "synth.samples_per_axis=4",
          "synth.heldout_pairs=2", "synth.validation_pairs=2"]


@pytest.fixture(scope="module")
def ray_cluster():
    cfg = load_config("smoke", "leather", ["ray.num_cpus=2"])
    with ray_session(cfg) as ray:
        yield ray


@pytest.fixture(scope="module")
def longer_local(tmp_path_factory) -> Path:
    """leather rendered locally with LONGER: the reference of the worker-kill test."""
    out = tmp_path_factory.mktemp("longer_local")
    render_dataset(load_config("smoke", "leather", LONGER), out)
    return out


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and (p.suffix in (".exr", ".npy") or p.name == "manifest.json")}


def _same(a: Path, b: Path) -> None:
    fa, fb = _files(a), _files(b)
    assert sorted(fa) == sorted(fb) and len(fa) > 10
    assert [k for k in fa if fa[k] != fb[k]] == []


def test_ray_render_is_byte_identical(ray_cluster, tmp_path):
    local = load_config("smoke", "leather", SMALL)
    remote = load_config("smoke", "leather", [*SMALL, "pipeline.executor=ray"])
    render_dataset(local, tmp_path / "local")
    render_dataset(remote, tmp_path / "ray")
    _same(tmp_path / "local", tmp_path / "ray")


def _render_task_pids() -> list[int]:
    """PIDs of Ray workers inside a render task (Ray titles them ray::Renderer.render)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if (d / "cmdline").read_bytes().startswith(b"ray::Renderer.render"):
                    out.append(int(d.name))
            except OSError:
                pass
    return out


def test_worker_killed_mid_render_is_retried(ray_cluster, longer_local, tmp_path):
    remote = load_config("smoke", "leather", [*LONGER, "pipeline.executor=ray"])
    killed, errors = [], []

    def render():
        try:
            render_dataset(remote, tmp_path / "ray")
        except BaseException as e:      # reported below, in the test's thread
            errors.append(e)

    t = threading.Thread(target=render)
    t.start()
    deadline = time.time() + 120
    while t.is_alive() and not killed and time.time() < deadline:
        pids = _render_task_pids()
        if pids:
            time.sleep(0.05)             # inside the task, not at its first instruction
            if pids[0] in _render_task_pids():
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
        time.sleep(0.01)
    t.join(timeout=300)
    assert not errors, errors
    assert killed, "no render task was caught running (renders too short to kill?)"
    _same(longer_local, tmp_path / "ray")


def test_material_pipelines_as_ray_tasks(ray_cluster, tmp_path):
    """make all MATERIALS=… on Ray: each material's stage CLIs run inside one task (here only
    synth, to stay short); the datasets are those of the local, one-after-the-other run."""
    from pipeline.fanout import fan_out

    for ex in ("local", "ray"):
        cfg = load_config("smoke", "leather", [*SMALL, f"pipeline.executor={ex}"])
        res = fan_out(["leather", "flat"], "smoke", SMALL, tmp_path / ex, cfg, stages=("synth",))
        assert [r["material"] for r in res] == ["leather", "flat"] and all(r["rc"] == 0 for r in res)
    for m in ("leather", "flat"):
        _same(tmp_path / "local" / "smoke" / m / "synth", tmp_path / "ray" / "smoke" / m / "synth")


def _procs_naming(text: str) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                if text.encode() in (d / "cmdline").read_bytes():
                    out.append(int(d.name))
            except OSError:
                pass
    return out


def test_driver_killed_midway_rerun_resumes(tmp_path):
    """`make all MATERIALS=…` on Ray (synth only, to stay short): the driver is SIGKILLed while
    the tasks render. Its Ray workers and their stage processes go with it, so nothing writes on
    behind it; the same command run again keeps every finished file, renders the rest and
    leaves complete datasets that pass the checksum checks."""
    build = tmp_path / "build"
    cmd = [sys.executable, "-m", "pipeline.fanout", "--materials", "leather flat",
           "--profile", "smoke", "--build-dir", str(build), "--stages", "synth",
           *(a for o in [*DRIVER, "pipeline.executor=ray", "ray.num_cpus=2"] for a in ("--set", o))]
    grids = [build / "smoke" / m / "synth" / "grid" for m in ("leather", "flat")]
    driver = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and driver.poll() is None:
        if grids[0].is_dir() and any(grids[0].glob("*.exr")):
            break
        time.sleep(0.05)
    assert driver.poll() is None, "the fan-out finished before it could be killed"
    driver.send_signal(signal.SIGKILL)
    driver.wait()
    deadline = time.time() + 60
    while _procs_naming(str(build)) and time.time() < deadline:
        time.sleep(0.2)
    assert _procs_naming(str(build)) == [], "stage processes outlived the killed driver"
    assert not (build / "smoke" / "leather" / "synth" / "manifest.json").exists()
    # Files with their journal record are complete and must be kept (a file whose record the
    # kill prevented is rendered again, by design).
    kept = {p: p.stat().st_mtime_ns for g in grids if g.is_dir() for p in g.glob("*.exr")
            if (g.parent / ds.JOURNAL / f"grid__{p.name}.json").is_file()}
    assert kept
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    for p, mtime in kept.items():
        assert p.stat().st_mtime_ns == mtime, f"{p} was rendered again"
    logs = "".join((build / "smoke" / m / "pipeline.log").read_text() for m in ("leather", "flat"))
    assert "resuming:" in logs, logs[-2000:]
    # Complete and consistent: every file against its journal and the manifest's checksums
    # (that Ray's bytes are the local ones is test_ray_render_is_byte_identical's check).
    for m in ("leather", "flat"):
        d = ds.load(build / "smoke" / m / "synth", verify=True)
        assert d.grid_images.shape[0] == 4 ** 4


def test_export_trained_in_a_ray_task_is_byte_identical(ray_cluster, smoke_build, tmp_path):
    """The smoke fixture's dataset, trained and exported again inside a Ray task (fan-out of one
    material): the export's files have the bytes of the fixture's local export."""
    from pipeline.fanout import fan_out

    build = tmp_path / "build"
    shutil.copytree(smoke_build, build, symlinks=True)
    root = build / "smoke" / "leather"
    for stage in ("train", "export"):
        shutil.rmtree(root / stage)
    cfg = load_config("smoke", "leather", ["pipeline.executor=ray"])
    res = fan_out(["leather"], "smoke", [], build, cfg, stages=("synth", "train", "train.export"))
    assert res[0]["rc"] == 0, (root / "pipeline.log").read_text()[-3000:]
    log = (root / "pipeline.log").read_text()
    assert "synth: up to date (" in log, log[-2000:]     # the dataset was reused, not rendered again
    from pipeline.stage import stage_files

    local, ray = smoke_build / "smoke" / "leather" / "export", root / "export"
    # The export's files; its stamp (paths, times) and resolved config are bookkeeping.
    fa = {p.relative_to(local).as_posix(): p.read_bytes() for p in stage_files(local)}
    fb = {p.relative_to(ray).as_posix(): p.read_bytes() for p in stage_files(ray)}
    assert sorted(fa) == sorted(fb) and len(fa) >= 3
    assert [k for k in fa if fa[k] != fb[k]] == []


def test_blender_render_through_ray_is_byte_identical(ray_cluster, tmp_path):
    """synth.renderer blender on Ray: each actor runs its own Cycles worker; same bytes."""
    sets = [*SMALL, "synth.renderer=blender"]
    render_dataset(load_config("smoke", "leather", sets), tmp_path / "local")
    render_dataset(load_config("smoke", "leather", [*sets, "pipeline.executor=ray"]),
                   tmp_path / "ray")
    _same(tmp_path / "local", tmp_path / "ray")


def test_two_concurrent_make_all_on_one_folder(smoke_build, tmp_path):
    """Two `make all PROFILE=smoke` at once on one empty build folder (the review's two runs
    both did all the work, interleaved): each stage runs once, the other run waits for it with
    one line and finds it up to date, and the export is the single run's, byte for byte.
    (Here, not in test_workflow.py: it keeps both cores busy, and --dist loadfile then runs it
    after, never beside, this file's kill-timing tests.)"""
    env = dict(os.environ, BTF_BUILD=str(tmp_path / "build"))
    cmd = ["make", "-s", "all", "PROFILE=smoke", "MATERIAL=leather"]
    runs = [subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True) for _ in range(2)]
    logs = [p.communicate(timeout=600)[0] for p in runs]
    assert [p.returncode for p in runs] == [0, 0], logs
    both = "\n".join(logs)
    assert "waiting for it" in both, both
    for stage in ("synth", "train"):   # done once: the other run found it up to date
        assert sum(f"{stage}: done in" in log for log in logs) == 1, (stage, both)
    ours, single = (f / "smoke" / "leather" / "export" for f in (tmp_path / "build", smoke_build))
    for f in ("weights.i8", "plane_u.f32", "plane_h.f32", "plane_d.f32"):
        assert (ours / f).read_bytes() == (single / f).read_bytes(), f
