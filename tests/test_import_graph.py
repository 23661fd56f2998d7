"""The import graph of the project's packages (read from the sources by pipeline/codegraph.py):
imports only run down the layers pipeline -> synth -> train -> infer_cuda -> bench, and no two
modules import each other, directly or in a longer circle."""
from __future__ import annotations

from pipeline import codegraph


def _graph():
    return {m: codegraph.direct_imports(m) for m in codegraph.all_modules()}


def test_imports_run_down_the_layers():
    bad = [f"{m} imports {t}" for m, targets in _graph().items() for t in targets
           if codegraph.layer_of(t) > codegraph.layer_of(m)]
    assert not bad, "imports from a stage above:\n" + "\n".join(bad)


def _cycles(graph: dict) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_circular_imports():
    assert _cycles(_graph()) == []


def test_the_checks_can_fail():
    """The two checks on a made-up graph: an upward import and a circle are found."""
    assert _cycles({"a": ("b",), "b": ("c",), "c": ("a",), "d": ("a",)}) == [["a", "b", "c"]]
    assert codegraph.layer_of("train.model") > codegraph.layer_of("synth.stage")
    # The reader sees imports inside functions too.
    assert "pipeline.formats.export" in codegraph.direct_imports("infer_cuda.stage")
    assert "train.native" in codegraph.direct_imports("train.fastpath")


def test_stage_keys_on_disk_hold_the_stages_code(smoke_root):
    """The code part of each stamp written by the smoke run (stages run as `python -m ...`, as
    make runs them) equals the digest of the stage's import closure computed here: a stage run
    as __main__ must still key on its own module's closure, not on an empty one."""
    import importlib
    import json

    from pipeline import codegraph

    for folder, module in (("synth", "synth.stage"), ("train", "train.stage"),
                           ("export", "train.export"), ("infer", "infer_cuda.stage"),
                           ("bench", "bench.stage")):
        stage = importlib.import_module(module).STAGE
        assert stage.module() == module
        files = codegraph.closure_files(module)
        assert any(f.name == module.split(".")[-1] + ".py" for f in files), module
        stamp = json.loads((smoke_root / folder / ".stamp.json").read_text())
        assert stamp["key"]["code"] == stage.code_key(), folder
