"""The `blender` renderer: BTF images with Blender's Cycles (CPU) through bpy, in a worker
process of its own environment (synth/blender_env.py, synth/blender_worker.py).

The worker gets the scene once per renderer: the maps, and the very height-field mesh that the
Mitsuba renderer traces (synth/render.py height_field_mesh: same vertices, triangles, vertex
normals and neighbouring tiles), or one quad on z = 0 for a flat material. Then it renders pairs
on request. A view's lights are rendered in turn with the camera and the geometry unchanged, so
Cycles keeps its synced scene and BVH between them (persistent data). The value convention is
that of the Mitsuba renderer (docs/conventions.md, docs/blender.md): a sun of strength 1 is unit
irradiance, and direct light only, so a pixel is the footprint mean of f(wo, wi)·cos θi.

Where the two renderers' models differ (docs/blender.md): Cycles' Principled BSDF is not
Mitsuba's principled (a Disney 2015 model): its diffuse is Lambertian without Disney's
retro-reflection, its sheen and coat are other lobes, and its specular layer conserves energy
differently. `diffuse` and `conductor` are the same models in both.
"""
from __future__ import annotations

import atexit
import hashlib
import json
import math
import os
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from pipeline.config import ConfigError
from pipeline.console import get_logger
from pipeline.errors import UserError

from .materials import Maps
from .render import MAX_MARGIN, TOP_CLEARANCE, corner_heights, height_field_mesh, needed_margin

WORKER = Path(__file__).with_name("blender_worker.py")
UNMAPPED = ("sheen_tint", "spec_tint")   # Mitsuba principled lobes Cycles does not have
PAIRS_PER_REQUEST = 64     # images per worker request: bounds the answer file, keeps progress
# Temporary folders: qtp-blender-<pid>-<random>, <pid> the process that made it (the parent's
# log and HOME, the worker's render.exr). A process killed outright leaves its folder; the next
# worker started anywhere on the machine removes those whose process is gone.
TMP_PREFIX = "qtp-blender-"
log = get_logger("synth")


class BlenderError(UserError):
    """The Blender worker could not start, or a render failed."""


def specular_to_ior(specular: float) -> float:
    """Mitsuba's principled `specular` is F0/0.08 at normal incidence (0.5: F0 = 0.04, η 1.5);
    the IOR with that F0 for Cycles' Principled BSDF."""
    r = math.sqrt(max(0.0, min(0.999, 0.08 * float(specular))))
    return (1.0 + r) / (1.0 - r)


def _worker_digest() -> str:
    return hashlib.sha256(WORKER.read_bytes()).hexdigest()[:16]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:      # another user's process
        return True
    return True


def sweep_stale_folders(root=None) -> list:
    """Remove the temporary folders (TMP_PREFIX<pid>-...) whose process no longer runs: what a
    kill -9 of a parent or a worker left. A reused pid keeps a folder, which is harmless.
    Returns the folders removed."""
    removed = []
    for d in Path(root or tempfile.gettempdir()).glob(TMP_PREFIX + "*"):
        pid = d.name[len(TMP_PREFIX):].split("-", 1)[0]
        if not (pid.isdigit() and d.is_dir()) or _alive(int(pid)):
            continue
        shutil.rmtree(d, ignore_errors=True)
        removed.append(d)
    return removed


class _Worker:
    """One worker process: requests on its stdin, answers on a pipe, its output in a log file."""

    def __init__(self, python: Path, threads: int):
        self.python, self.threads = python, threads
        sweep_stale_folders()
        self.tmp = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{os.getpid()}-"))
        self.log_path = self.tmp / "blender.log"
        self._log = open(self.log_path, "wb")
        read_fd, write_fd = os.pipe()
        env = {**os.environ, "PYTHONNOUSERSITE": "1", "HOME": str(self.tmp)}  # thumbnails stay here
        env.pop("PYTHONPATH", None)          # the worker imports nothing of the project
        if threads:
            env["OMP_NUM_THREADS"] = str(threads)
        try:
            self.proc = subprocess.Popen([str(python), str(WORKER), "--reply", str(write_fd)],
                                         stdin=subprocess.PIPE, stdout=self._log,
                                         stderr=subprocess.STDOUT, pass_fds=(write_fd,), env=env)
        except OSError as e:
            raise BlenderError(f"{python}: could not start the Blender worker ({e})") from None
        finally:
            os.close(write_fd)
        self.replies = os.fdopen(read_fd, "r")
        self.lock = threading.Lock()
        hello = self._answer()
        self.info = hello

    def _tail(self) -> str:
        self._log.flush()
        try:
            return self.log_path.read_text(errors="replace")[-1500:]
        except OSError:
            return ""

    def _answer(self, on_progress=None) -> dict:
        while True:
            line = self.replies.readline()
            if not line:
                rc = self.proc.poll()
                raise BlenderError(f"the Blender worker exited (code {rc}); its output ends:\n"
                                   f"{self._tail()}")
            msg = json.loads(line)
            if "done" in msg:
                if on_progress:
                    on_progress(msg["done"])
                continue
            if not msg.get("ok"):
                raise BlenderError(f"Blender worker: {msg.get('error')}\n{msg.get('traceback', '')}")
            return msg

    def request(self, req: dict, on_progress=None) -> dict:
        with self.lock:
            try:
                self.proc.stdin.write((json.dumps(req) + "\n").encode())
                self.proc.stdin.flush()
            except (BrokenPipeError, OSError):
                raise BlenderError(f"the Blender worker is gone; its output ends:\n"
                                   f"{self._tail()}") from None
            return self._answer(on_progress)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(b'{"op": "quit"}\n')
                self.proc.stdin.flush()
                self.proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        self.replies.close()
        self._log.close()
        for p in sorted(self.tmp.rglob("*"), reverse=True):
            p.unlink() if p.is_file() or p.is_symlink() else p.rmdir()
        self.tmp.rmdir()


class BlenderRenderer:
    """Renderer `blender`: Cycles on the CPU (module doc). Arguments as MitsubaRenderer's, with
    `options` the blender: section (samples, threads, python)."""

    @classmethod
    def setup(cls, options: dict) -> dict:
        """The environment (made on first use) and the worker's identity: Blender's version and
        the worker's code, both of which decide the bytes."""
        from .blender_env import python_for

        python = python_for(options.get("python", ""))
        # A worker started here tells the versions in its first answer, then waits, idle, for
        # the renderer that the caller builds next (bpy is imported once).
        try:
            w = _checkout(python, int(options.get("threads") or 0))
        except BlenderError as e:
            raise BlenderError(f"{python}: {e}") from None
        _checkin(w)
        return {"blender": w.info["blender"], "numpy": w.info["numpy"], "worker": _worker_digest(),
                "python": str(python)}

    def __init__(self, maps: Maps, s: int, tan_max: float = 3.0, trace: bool | None = None,
                 options: dict | None = None, identity: dict | None = None,
                 parallax: str = "none"):
        options = dict(options or {})
        self.maps, self.r, self.s = maps, maps.resolution, int(s)
        self.trace = (not maps.flat) if trace is None else bool(trace)
        if parallax != "none" and self.trace:
            # The sheared camera sends every pixel's ray along one direction; a ray per texel
            # towards its own surface point is not a camera Cycles has.
            raise ConfigError(f"synth.parallax: {parallax!r} needs synth.renderer mitsuba; "
                              f"blender renders parallax 'none' only (docs/blender.md)")
        identity = identity or self.setup(options)
        self.spp = int(options.get("samples") or 0) or self.s * self.s
        self.identity = identity
        self.worker = _checkout(Path(identity["python"]), int(options.get("threads") or 0))
        payload = {"base_color": maps.base_color, "roughness": maps.roughness,
                   "metallic": maps.metallic}
        if self.trace:
            height = maps.height if maps.height is not None \
                else np.zeros((self.r, self.r), np.float32)
            margin = min(needed_margin(height, tan_max), MAX_MARGIN)
            pos, nrm, uv, faces = height_field_mesh(height, margin)
            payload.update(positions=pos, normals=nrm, uv=uv, faces=faces)
            z_top = float(corner_heights(height).max()) + TOP_CLEARANCE
        else:
            # One quad on z = 0, wide enough that no view of the tile sees past it.
            m = 1.0 + math.ceil(tan_max)
            pos = np.array([[-m, -m, 0], [1 + m, -m, 0], [1 + m, 1 + m, 0], [-m, 1 + m, 0]],
                           np.float32)
            payload.update(positions=pos, uv=pos[:, :2].copy(),
                           faces=np.array([[0, 1, 2], [0, 2, 3]], np.uint32))
            z_top = TOP_CLEARANCE
        npz = self.worker.tmp / "scene.npz"
        np.savez(npz, **payload)
        req = {"op": "scene", "npz": str(npz), "samples": self.spp, "seed": 0,
               "threads": int(options.get("threads") or 0), "z_top": z_top, "bsdf": maps.bsdf,
               "ior": specular_to_ior(maps.specular),
               "scalars": {k: v for k, v in maps.scalars.items() if k not in ("eta", "k")}}
        if maps.bsdf == "conductor":
            req.update(eta=list(maps.scalars["eta"]), k=list(maps.scalars["k"]))
        unmapped = [k for k in UNMAPPED if maps.scalars.get(k)]
        if unmapped and maps.bsdf == "principled":
            log.warning(f"blender: Cycles' Principled BSDF has no counterpart of "
                        f"{', '.join(unmapped)}; rendered without (docs/blender.md)")
        t0 = time.perf_counter()
        info = self.worker.request(req)
        npz.unlink()
        self.triangles = int(len(payload["faces"])) if self.trace else 0
        log.info(f"blender {info['blender']}: scene of {info['triangles']} faces built in "
                 f"{time.perf_counter() - t0:.1f} s, {self.spp} samples per pixel")

    @property
    def path(self) -> str:
        return "traced" if self.trace else "flat"

    def samples_per_image(self) -> int:
        return self.r * self.r * self.spp

    def versions(self) -> dict:
        return {"blender": self.identity["blender"], "bpy_numpy": self.identity["numpy"],
                "blender_worker": self.identity["worker"]}

    def _render(self, wo: np.ndarray, wi: np.ndarray, on_batch=None) -> np.ndarray:
        out = np.empty((len(wo), self.r, self.r, 3), np.float32)
        for b0 in range(0, len(wo), PAIRS_PER_REQUEST):
            b1 = min(len(wo), b0 + PAIRS_PER_REQUEST)
            path = self.worker.tmp / f"images_{b0}.npy"
            seen = [0]

            def progress(done, seen=seen):
                if on_batch:
                    on_batch(done - seen[0])
                seen[0] = done

            self.worker.request({"op": "render", "wo": wo[b0:b1].tolist(),
                                 "wi": wi[b0:b1].tolist(), "out": str(path)}, progress)
            out[b0:b1] = np.load(path)
            path.unlink()
        return out

    def render_view(self, wo: np.ndarray, wi: np.ndarray, on_batch=None) -> np.ndarray:
        """One view wo [3] under lights wi [L, 3] -> float32 [L, R, R, 3]; on_batch(n) after
        each n images."""
        wi = np.asarray(wi, np.float64).reshape(-1, 3)
        wo = np.repeat(np.asarray(wo, np.float64).reshape(1, 3), len(wi), axis=0)
        return self._render(wo, wi, on_batch)

    def render_pairs(self, wo: np.ndarray, wi: np.ndarray, on_batch=None) -> np.ndarray:
        return self._render(np.asarray(wo, np.float64).reshape(-1, 3),
                            np.asarray(wi, np.float64).reshape(-1, 3), on_batch)

    def close(self) -> None:
        """Give the worker back for the next renderer of this process (its scene is rebuilt
        from factory settings by the next scene request)."""
        w, self.worker = getattr(self, "worker", None), None
        if w is not None:
            _checkin(w)


# Idle workers by (python, threads): starting one costs about a second (bpy's import), so a
# process that builds many renderers (a benchmark, the tests) reuses them. They quit at exit.
_IDLE: dict = {}


def _checkout(python: Path, threads: int) -> "_Worker":
    pool = _IDLE.get((str(python), threads), [])
    while pool:
        w = pool.pop()
        if w.proc.poll() is None:
            return w
        w.close()
    return _Worker(python, threads)


def _checkin(w: "_Worker") -> None:
    _IDLE.setdefault((str(w.python), w.threads), []).append(w)


@atexit.register
def _close_idle() -> None:
    for pool in _IDLE.values():
        for w in pool:
            w.close()
    _IDLE.clear()
