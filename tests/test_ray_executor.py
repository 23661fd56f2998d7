"""The ray executor (pipeline/executor.py, synth/ray_render.py) on a real local Ray cluster of two
worker CPUs: a dataset rendered through Ray is byte-identical to the local render, and a worker
killed (SIGKILL, from outside) in the middle of a render task is restarted, its task run again,
and the dataset still completes with the same bytes."""
from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("ray")

from pipeline.config import load_config                    # noqa: E402
from pipeline.executor import ray_session                  # noqa: E402
from synth.stage import render_dataset                     # noqa: E402

SMALL = ["synth.n_dirs=2", "synth.resolution=16", "synth.samples_per_axis=1",
         "synth.heldout_pairs=4", "synth.validation_pairs=4"]


@pytest.fixture(scope="module")
def ray_cluster():
    cfg = load_config("smoke", "leather", ["ray.num_cpus=2"])
    with ray_session(cfg) as ray:
        yield ray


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


def test_worker_killed_mid_render_is_retried(ray_cluster, tmp_path):
    sets = ["synth.n_dirs=3", "synth.resolution=48", "synth.samples_per_axis=2",
            "synth.heldout_pairs=2", "synth.validation_pairs=2"]
    remote = load_config("smoke", "leather", [*sets, "pipeline.executor=ray"])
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
    render_dataset(load_config("smoke", "leather", sets), tmp_path / "local")
    _same(tmp_path / "local", tmp_path / "ray")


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
