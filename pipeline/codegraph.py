"""The project's import graph, read from the sources (no module is executed): which project
modules each module imports, at module level or inside functions, and the closure a module
pulls in. Stage keys hash exactly that closure (pipeline/stage.py), and a test holds the graph
to the layering pipeline -> synth -> train -> infer_cuda -> bench with no circles.
"""
from __future__ import annotations

import ast
import functools
from pathlib import Path

from pipeline.config import REPO_ROOT

# Packages in layer order: a module may import from its own package and from those before it.
LAYERS = ("pipeline", "synth", "train", "infer_cuda", "bench")


def module_file(name: str) -> Path | None:
    """The source of a project module (or package __init__), None when it is not the project's."""
    parts = name.split(".")
    if parts[0] not in LAYERS:
        return None
    base = REPO_ROOT.joinpath(*parts)
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


def module_name(path: Path) -> str:
    rel = Path(path).resolve().relative_to(REPO_ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve_relative(module: str, is_package: bool, level: int, target: str | None) -> str:
    base = module.split(".") if is_package else module.split(".")[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


@functools.lru_cache(maxsize=None)
def direct_imports(name: str) -> tuple[str, ...]:
    """Project modules that module `name` imports (sorted; `from pkg import sub` counts sub when
    it is a module, else pkg)."""
    path = module_file(name)
    if path is None:
        return ()
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_package = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if module_file(alias.name):
                    found.add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            target = (_resolve_relative(name, is_package, node.level, node.module)
                      if node.level else node.module)
            if not target or target.split(".")[0] not in LAYERS:
                continue
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if module_file(sub):
                    found.add(sub)
                elif module_file(target):
                    found.add(target)
    found.discard(name)
    return tuple(sorted(found))


def _with_parents(name: str) -> list[str]:
    """A module and the packages above it (their __init__ runs on import)."""
    parts = name.split(".")
    return [".".join(parts[:k]) for k in range(1, len(parts) + 1)]


def closure(name: str) -> list[str]:
    """Every project module that importing `name` can execute, itself included, sorted."""
    seen: set[str] = set()
    todo = [name]
    while todo:
        m = todo.pop()
        for x in _with_parents(m):
            if x not in seen and module_file(x):
                seen.add(x)
                todo.extend(direct_imports(x))
    return sorted(seen)


def closure_files(name: str) -> list[Path]:
    return [module_file(m) for m in closure(name)]


def all_modules() -> list[str]:
    """Every module of the project's packages."""
    out = []
    for pkg in LAYERS:
        for p in sorted((REPO_ROOT / pkg).rglob("*.py")):
            if "__pycache__" not in p.parts:
                out.append(module_name(p))
    return out


def layer_of(name: str) -> int:
    return LAYERS.index(name.split(".")[0])
