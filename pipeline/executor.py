"""Where work runs: `pipeline.executor` local (this process, the default; Ray is never imported)
or ray (tasks on a Ray cluster, docs/cluster.md).

`ray_session(cfg)` joins the cluster at `ray.address`, or starts a local one for the run with
`ray.num_cpus` CPUs, and shuts down only what it started. Workers import the project from the
same path as the driver (a shared checkout on every node, as the build folder is shared), so the
session puts the repository on their PYTHONPATH.
"""
from __future__ import annotations

import contextlib
import os

from .config import REPO_ROOT
from .errors import UserError


class ExecutorError(UserError):
    """Ray is wanted but missing, or its cluster cannot be reached."""


def ray_module():
    try:
        import ray
    except ImportError:
        raise ExecutorError("pipeline.executor: ray needs the ray package; `make setup` installs "
                            "it (or pip install -r requirements-ray.txt into .venv)") from None
    return ray


@contextlib.contextmanager
def ray_session(cfg):
    """The ray module, connected for the block."""
    ray = ray_module()
    if ray.is_initialized():
        yield ray
        return
    rc = cfg.ray
    env = {"PYTHONPATH": os.pathsep.join(p for p in (str(REPO_ROOT), os.environ.get("PYTHONPATH"))
                                         if p)}
    for name in ("BTF_BUILD", "CI", "BTF_PROGRESS", "OMP_NUM_THREADS"):
        if name in os.environ:
            env[name] = os.environ[name]
    kw = dict(include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": env})
    try:
        if rc.address:
            ray.init(address=rc.address, **kw)
        else:
            ray.init(num_cpus=rc.num_cpus or None, **kw)
    except (ConnectionError, RuntimeError, ValueError) as e:
        where = f"ray.address {rc.address!r}" if rc.address else "a local Ray cluster"
        raise ExecutorError(f"{where}: could not connect or start ({e})") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def cluster_cpus(ray) -> int:
    return max(1, int(ray.cluster_resources().get("CPU", 1)))
