"""synth's renders as Ray tasks (pipeline.executor ray; docs/cluster.md).

A pool of actors, each building the material's maps and the renderer once, renders grid views
and chunks of off-grid pairs. A task writes its EXR and journal record itself, atomically, as a
local render does (pipeline/formats/dataset.write_images) and returns the sha256: the driver
only gathers the checksums, then builds the caches and the manifest. An actor that dies is
restarted and its unfinished task run again; a file is either complete with its record or
absent, so a retried task writes the same bytes once.
"""
from __future__ import annotations

import os
import time
import types

import numpy as np

from pipeline.console import get_logger, progress
from pipeline.executor import cluster_cpus

log = get_logger("synth")
MAX_RESTARTS = 4           # per actor: a worker killed more often fails the render


class Renderer:
    """The body of a render actor: maps and renderer built once, in the worker."""

    def __init__(self, material: dict, synth: dict, options: dict, tan_max: float, out: str,
                 key: str):
        from pipeline.config import MaterialConfig
        from synth.materials import generate
        from synth.renderers import effective_parallax, renderer_class

        cls = renderer_class(synth["renderer"])
        identity = cls.setup(options)            # the same library (variant) as the driver's
        params = types.MappingProxyType(dict(material.get("params") or {}))
        mat = MaterialConfig(**{**material, "params": params})
        maps = generate(mat, synth["resolution"], synth["height_scale"])
        self.renderer = cls(maps, synth["samples_per_axis"], tan_max=tan_max, options=options,
                            identity=identity,
                            parallax=effective_parallax(synth["renderer"], synth["parallax"]))
        self.out, self.key = out, key

    def render(self, rels: list[str], wo: np.ndarray, wi: np.ndarray, view: bool,
               key: str | None = None):
        """Render one grid view (view=True: wo [3] against every wi) or pairs (wo, wi [m, 3]),
        write one EXR per rel under `key` (default: the dataset's); returns ({rel: sha256},
        non-finite count, clamped count, pid)."""
        key = key or self.key
        from pathlib import Path

        from pipeline.formats import dataset as ds

        t0 = time.perf_counter()
        images = (self.renderer.render_view(wo, wi) if view
                  else self.renderer.render_pairs(wo, wi))
        images, bad, over = ds.to_half_range(images)
        if bad:   # not written: the driver stops synth with one line (synth/stage.py)
            return {}, bad, over, os.getpid(), time.perf_counter() - t0
        out = Path(self.out)
        if view:
            digests = {rels[0]: ds.write_images(out, rels[0], images, key)}
        else:
            digests = {rel: ds.write_images(out, rel, images[j:j + 1], key)
                       for j, rel in enumerate(rels)}
        return digests, bad, over, os.getpid(), time.perf_counter() - t0


def render_remote(cfg, out, identity: dict, key: str, tan_max: float, jobs: list, samples: list,
                  total_samples: int, desc: str) -> tuple[dict, int, int]:
    """Run `jobs` [(rels, wo, wi, view[, key])] on a pool of render actors; `samples[j]` is job j's
    texel samples (for the bar). Returns ({rel: sha256}, non-finite, clamped)."""
    from pipeline.executor import ray_session

    checksums, clamped = {}, [0, 0]
    if not jobs:
        return checksums, 0, 0
    with ray_session(cfg) as ray:
        n = cfg.ray.workers or cluster_cpus(ray)
        n = max(1, min(n, len(jobs)))
        actor = ray.remote(num_cpus=1, max_restarts=MAX_RESTARTS, max_task_retries=MAX_RESTARTS)(Renderer)
        # Each actor loads the same library as the driver: Mitsuba's variant in use (not
        # "auto", which could resolve otherwise on another node); Blender's python.
        options = cfg.section_dict(cfg.synth.renderer)
        if cfg.synth.renderer == "mitsuba":
            options["variant"] = identity["variant"]
        pool = [actor.remote(cfg.section_dict("material"), cfg.section_dict("synth"), options,
                             tan_max, str(out), key) for _ in range(n)]
        log.info(f"ray: {len(jobs)} render tasks on {n} actors ({cluster_cpus(ray)} CPUs in the "
                 f"cluster)")
        pending, queue = {}, list(range(len(jobs)))
        done = done_samples = 0
        t0 = time.perf_counter()
        with progress(total=total_samples, desc=desc, unit="sample", unit_scale=True) as bar:
            def submit(a):
                j = queue.pop(0)
                rels, wo, wi, view, *key = jobs[j]
                ref = pool[a].render.remote(rels, wo, wi, view, *key)
                pending[ref] = (j, a)

            for a in range(n):
                if queue:
                    submit(a)
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                j, a = pending.pop(ready[0])
                try:
                    digests, bad, over, pid, seconds = ray.get(ready[0])
                except ray.exceptions.RayError as e:
                    raise RuntimeError(f"ray: render task {jobs[j][0][0]} failed after "
                                       f"{MAX_RESTARTS} retries ({type(e).__name__})") from e
                checksums.update(digests)
                clamped[0] += bad
                clamped[1] += over
                done += 1
                bar.update(samples[j])
                done_samples += samples[j]
                rate = done_samples / max(time.perf_counter() - t0, 1e-9) / 1e6
                log.info(f"ray: {jobs[j][0][0]}{' …' if len(jobs[j][0]) > 1 else ''} done on "
                         f"pid {pid} in {seconds:.1f} s ({done}/{len(jobs)} tasks, "
                         f"{rate:.3g} M samples/s overall)")
                if queue:
                    submit(a)
        for a in pool:
            ray.kill(a)
    return checksums, clamped[0], clamped[1]
