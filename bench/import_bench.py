"""`make import-bench`: a measured BTF of real size through `make import`, with its peak memory,
time and disk, and a kill -9 halfway that must resume to the same cache bytes.

The source is a synthetic UBO2014 .btf file of UBO2014's dimensions: 151 views × 151 lights
(22,801 pairs), 400 × 400 texels, three channels of rank `--rank` in half precision (the format
of the database's files). Its values are a smooth positive BTF (an albedo texture times
cos θi plus a lobe), so the import has real work to do: every pair is decoded (one matrix
product per channel and chunk), area-resampled when asked and written into the float16 caches.

Two imports of the same file, one after the other, into a scratch build folder:

1. **uninterrupted**: wall time, CPU time, peak memory (VmHWM, and the peak of anonymous memory
   sampled every 0.2 s: the memory the import itself holds; file pages of the memory-mapped
   caches are the kernel's to reclaim), and the dataset's size on disk;
2. **killed**: SIGKILL once the journal says half the training pairs are written, then the same
   command again. It must say it resumes, and its caches must have the uninterrupted run's
   sha256.

The dataset of each run is deleted after it is measured (22 GB at 400²), and the source too.
Writes <build>/benchmarks/import.json and import.md.

    python -m bench.import_bench [--rank 128] [--resolution 0] [--scratch DIR] [--build-dir DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.results import commit, jsonable, machine, versions
from pipeline.config import REPO_ROOT, build_root
from pipeline.console import get_logger
from pipeline.io import write_json_atomic, write_text_atomic

log = get_logger("bench.import")

N_DIRS = 151          # UBO2014: 151 views, 151 lights
SIZE = 400            # UBO2014: 400 × 400 texels
MATERIAL = "import_bench"


# ---------------------------------------------------------------------------------------------
# The source file

def _directions(n: int) -> np.ndarray:
    """[n, 2] (θ, φ) radians: a spiral over the hemisphere up to θ = 75° (UBO2014's range)."""
    i = np.arange(n) + 0.5
    theta = np.arccos(1.0 - (i / n) * (1.0 - np.cos(np.radians(75.0))))
    phi = np.mod(i * np.pi * (3.0 - np.sqrt(5.0)), 2.0 * np.pi)
    return np.stack([theta, phi], axis=1).astype(np.float32)


def write_source(path: Path, rank: int, size: int = SIZE, n: int = N_DIRS) -> int:
    """A version-4 DFMF file (RGB, half precision) of rank `rank`; returns its size in bytes.
    Channel c of (view, light, texel) is Σₖ U[v·L + l][k] · SVᵀ[texel][k], built from a product
    of a direction basis and a texture basis, so that it is positive and smooth."""
    rng = np.random.default_rng(0)
    views = lights = _directions(n)
    wi_z = np.cos(lights[:, 0].astype(np.float64))
    # Direction basis: cos θi, then products of low-order cosines of the four angles.
    v, l = np.divmod(np.arange(n * n), n)
    feats = [np.tile(wi_z, n)]
    for k in range(1, rank):
        a, b = rng.uniform(0.5, 3.0, 2)
        feats.append(0.1 / k * np.tile(wi_z, n) * np.cos(a * views[v, 1] + b * lights[l, 1])
                     * np.cos(k * lights[l, 0]))
    u = np.stack(feats, axis=1)
    yy, xx = np.mgrid[0:size, 0:size] / size
    tex = [0.2 + 0.15 * np.sin(2 * np.pi * (3 * xx + 2 * yy))]
    for k in range(1, rank):
        fx, fy = rng.integers(1, 12, 2)
        tex.append(np.cos(2 * np.pi * (fx * xx + fy * yy) + rng.uniform(0, 6.28)))
    svt = np.stack([t.ravel() for t in tex], axis=1)
    tmp = path.with_suffix(".partial")
    with open(tmp, "wb") as f:
        names = [b"R", b"G", b"B"]
        body = struct.pack("<I", 4)
        for t in (b"import benchmark", b"synthetic", b"none"):
            body += t.ljust(80, b"\0")
        body += struct.pack("<4f", 10.0, 1.0, 1.0, 1.0) + struct.pack("<I", 1)   # cos θi included
        body += struct.pack("<I", 0)
        body += struct.pack("<I", 3) + b"".join(struct.pack("<I", len(s)) + s for s in names)
        f.write(b"!DFMF08FC" + struct.pack("<I", 4 + len(body)) + body)
        f.write(struct.pack("<I", n))
        for k in range(n):
            f.write(views[k].astype("<f4").tobytes() + struct.pack("<I", n) + lights.astype("<f4").tobytes())
        f.write(struct.pack("<II", size, size))
        f.write(struct.pack("<II", rank, 0) + np.zeros(3, "<f4").tobytes()
                + np.eye(3, dtype="<f4").tobytes())
        for c, tint in enumerate((1.0, 0.8, 0.6)):
            f.write(struct.pack("<B", 2) + struct.pack("<III", rank, n * n, size * size))
            f.write(np.linalg.norm(svt, axis=0).astype("<f2").tobytes())
            f.write((u * tint).astype("<f2").tobytes())
            f.write(svt.astype("<f2").tobytes())
    os.replace(tmp, path)
    return path.stat().st_size


# ---------------------------------------------------------------------------------------------
# One import, watched

class Watch:
    """Samples /proc/<pid>/status of the import every 0.2 s: peak VmRSS and RssAnon (bytes)."""

    def __init__(self, pid: int):
        self.pid, self.peak_rss, self.peak_anon, self.stop = pid, 0, 0, False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop:
            try:
                text = Path(f"/proc/{self.pid}/status").read_text()
            except OSError:
                break
            for line in text.splitlines():
                if line.startswith(("VmRSS:", "RssAnon:")):
                    kb = int(line.split()[1]) * 1024
                    if line.startswith("VmRSS:"):
                        self.peak_rss = max(self.peak_rss, kb)
                    else:
                        self.peak_anon = max(self.peak_anon, kb)
            time.sleep(0.2)

    def close(self):
        self.stop = True
        self.thread.join()


def _journal_done(dataset: Path) -> int:
    best = 0
    for p in (dataset / ".journal").glob("*.import.json"):
        try:
            best = max(best, int(json.loads(p.read_text()).get("done", 0)))
        except (OSError, ValueError):
            pass
    return best


def run_import(cmd: list[str], dataset: Path, kill_at: int | None = None) -> dict:
    """Run the import; with kill_at, SIGKILL it once a journal reaches that many pairs."""
    t0 = time.perf_counter()
    log_path = dataset.parent / f"import-{int(t0 * 1000)}.log"
    dataset.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "wb") as out:
        proc = subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=out, stderr=subprocess.STDOUT)
        watch = Watch(proc.pid)
        killed = False
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:                                 # it has ended
                break
            if kill_at is not None and not killed and _journal_done(dataset) >= kill_at:
                os.kill(proc.pid, signal.SIGKILL)
                killed = True
            time.sleep(0.02 if kill_at is not None and not killed else 0.2)
        returncode = os.waitstatus_to_exitcode(status)
        watch.close()
    wall = time.perf_counter() - t0
    text = log_path.read_text(errors="replace")
    if not killed and returncode:
        raise SystemExit(f"import_bench: the import failed ({returncode}):\n{text[-3000:]}")
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime,
            "max_rss_bytes": usage.ru_maxrss * 1024, "peak_rss_sampled_bytes": watch.peak_rss,
            "peak_anon_bytes": watch.peak_anon, "killed": killed, "returncode": returncode,
            "resumed": "resuming at pair" in text, "log_tail": text[-1500:]}


def dataset_bytes(dataset: Path) -> int:
    return sum(p.stat().st_size for p in dataset.rglob("*") if p.is_file())


def cache_digests(dataset: Path) -> dict:
    out = {}
    for p in sorted(dataset.glob("*.f16.npy.json")):
        out[p.name] = json.loads(p.read_text())["sha256"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.import_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--rank", type=int, default=128, help="components per channel of the source")
    ap.add_argument("--size", type=int, default=SIZE, help="texels per side of the source")
    ap.add_argument("--resolution", type=int, default=0, help="the import's --resolution")
    ap.add_argument("--scratch", default=None, help="folder for the source and the datasets "
                                                     "(default: a temporary folder beside build/)")
    ap.add_argument("--build-dir", default=None, help="where benchmarks/import.json goes")
    args = ap.parse_args(argv)
    bench_dir = build_root(args.build_dir) / "benchmarks"
    build_root(args.build_dir).mkdir(parents=True, exist_ok=True)
    scratch = Path(args.scratch) if args.scratch else Path(tempfile.mkdtemp(
        prefix="import-bench-", dir=build_root(args.build_dir)))
    scratch.mkdir(parents=True, exist_ok=True)
    try:
        src = scratch / "real_size.btf"
        t0 = time.perf_counter()
        src_bytes = write_source(src, args.rank, args.size)
        log.info(f"source: {src} ({src_bytes / 1e6:.0f} MB, rank {args.rank}, "
                 f"{time.perf_counter() - t0:.0f} s to write)")
        build = scratch / "build"
        cmd = [sys.executable, "-m", "synth.import_btf", str(src), "--material", MATERIAL,
               "--build-dir", str(build), "--resolution", str(args.resolution)]
        dataset = build / "default" / MATERIAL / "synth"
        results = {}
        log.info("import 1 of 2: uninterrupted")
        one = run_import(cmd, dataset)
        one["dataset_bytes"] = dataset_bytes(dataset)
        one["cache_sha256"] = cache_digests(dataset)
        manifest = json.loads((dataset / "manifest.json").read_text())
        n_train = int(manifest["grid"]["pairs"])
        results["uninterrupted"] = one
        shutil.rmtree(build)
        log.info(f"import 1: {one['wall_s']:.0f} s, peak anonymous memory "
                 f"{one['peak_anon_bytes'] / 2**30:.2f} GiB, {one['dataset_bytes'] / 1e9:.1f} GB")
        log.info(f"import 2 of 2: killed at {n_train // 2} training pairs, then resumed")
        killed = run_import(cmd, dataset, kill_at=n_train // 2)
        resumed = run_import(cmd, dataset)
        resumed["cache_sha256"] = cache_digests(dataset)
        results["killed"] = killed
        results["resumed"] = resumed
        same = resumed["cache_sha256"] == one["cache_sha256"]
        shutil.rmtree(build)
        doc = {"benchmark": "import", "machine": machine(), "versions": versions(),
               "commit": commit(), "source": {"views": N_DIRS, "lights": N_DIRS,
                                              "texels": [args.size, args.size], "rank": args.rank,
                                              "scalar": "half", "bytes": src_bytes},
               "resolution": args.resolution, "runs": results,
               "resume_same_bytes": same, "killed_then_resumed": bool(killed["killed"] and resumed["resumed"])}
        bench_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(bench_dir / "import.json", jsonable(doc))
        write_text_atomic(bench_dir / "import.md", markdown(doc))
        log.info(f"wrote {bench_dir / 'import.json'}; the resumed import gives "
                 f"{'the same' if same else 'DIFFERENT'} cache bytes")
        return 0 if same and doc["killed_then_resumed"] else 1
    finally:
        if not args.scratch:
            shutil.rmtree(scratch, ignore_errors=True)


def markdown(doc: dict) -> str:
    s, one, res = doc["source"], doc["runs"]["uninterrupted"], doc["runs"]["resumed"]
    gib = 2 ** 30
    rows = [
        ("source", f"{s['views']} views × {s['lights']} lights, {s['texels'][0]}² texels, "
                   f"rank {s['rank']}, half: {s['bytes'] / 1e6:.0f} MB"),
        ("wall time, uninterrupted", f"{one['wall_s']:.0f} s ({one['cpu_s']:.0f} s CPU)"),
        ("peak anonymous memory", f"{one['peak_anon_bytes'] / gib:.2f} GiB"),
        ("peak resident memory (VmHWM, with mapped file pages)", f"{one['max_rss_bytes'] / gib:.2f} GiB"),
        ("dataset on disk", f"{one['dataset_bytes'] / 1e9:.1f} GB"),
        ("killed at half, resumed", f"resumed: {res['resumed']}, {res['wall_s']:.0f} s to finish"),
        ("same cache bytes after the resume", str(doc["resume_same_bytes"])),
    ]
    m = doc["machine"]
    head = (f"# Importing a measured BTF of real size\n\n`python -m bench.import_bench` on {m['cpu']} "
            f"({m['cpu_count']} CPUs, {m['memory_gb']} GB), commit {doc['commit']['commit'][:7]}.\n\n"
            "| what | measured |\n|---|---|\n")
    return head + "".join(f"| {a} | {b} |\n" for a, b in rows)


if __name__ == "__main__":
    sys.exit(main())
