"""The everyday workflow on a copy of the session's smoke run: --force at every stage redoes its
work from nothing, log lines never land inside a progress bar, `make benchmarks` on the smoke
profile writes its JSON and Markdown, and make refuses unknown names before doing anything."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import run_stage_cli

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def smoke_copy(smoke_build, tmp_path_factory) -> Path:
    """A private copy of the smoke build, so that forced runs leave the shared one alone."""
    dst = tmp_path_factory.mktemp("workflow") / "build"
    shutil.copytree(smoke_build / "smoke", dst / "smoke", symlinks=True)
    return dst


def _journal_times(synth: Path) -> dict:
    """mtime of each file's journal record: a re-rendered file gets a new one."""
    return {str(p.relative_to(synth)): p.stat().st_mtime_ns
            for p in sorted((synth / ".journal").rglob("*.json"))}


def _sha(folder: Path) -> dict:
    import hashlib

    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != ".stamp.json"}


def test_force_redoes_every_stage_from_nothing(smoke_copy):
    root = smoke_copy / "smoke" / "leather"
    journals = _journal_times(root / "synth")
    stamps = {s: (root / s / ".stamp.json").read_bytes()
              for s in ("synth", "train", "export", "infer")}
    synth_before = _sha(root / "synth")
    r = run_stage_cli("synth", smoke_copy, "--force")
    assert "resuming" not in r.stderr and "from nothing" in r.stderr
    after = _journal_times(root / "synth")
    assert after.keys() == journals.keys()
    assert all(after[k] != journals[k] for k in journals), "every file rendered again"
    # The renderer is deterministic: the same bytes again, so later stages stay up to date.
    synth_after = _sha(root / "synth")
    assert {k: v for k, v in synth_after.items() if ".journal" not in k} == \
        {k: v for k, v in synth_before.items() if ".journal" not in k}
    r = run_stage_cli("train", smoke_copy, "--force")
    assert "from nothing" in r.stderr and "resum" not in r.stderr
    train = json.loads((root / "train" / "train.json").read_text())
    assert train["resumed_from_epoch"] == 0
    epochs = (root / "train" / "log.csv").read_text().strip().splitlines()[1:]
    assert [int(e.split(",")[0]) for e in epochs] == list(range(1, train["epochs"] + 1))
    for stage in ("train.export", "infer_cuda"):
        r = run_stage_cli(stage, smoke_copy, "--force")
        assert "from nothing" in r.stderr, stage
    for s, old in stamps.items():
        assert (root / s / ".stamp.json").read_bytes() != old, f"{s}: not rewritten"
    assert not [p.name for p in root.iterdir() if p.name.startswith(".tmp-")]


def test_a_training_experiment_renders_nothing(smoke_build, tmp_path):
    """`make all RUN=x SET='train.epochs=3'` after the default run: synth (the real renderer's
    stage) finds the default run's dataset by its key and links it, saying from where; training
    then runs in the named run on those files."""
    build = tmp_path / "build"
    shutil.copytree(smoke_build / "smoke", build / "smoke", symlinks=True)
    default = build / "smoke" / "leather" / "synth"
    run = build / "runs" / "x" / "smoke" / "leather"
    r = run_stage_cli("synth", build, "--run", "x", "--set", "train.epochs=3")
    assert f"as {default}; linked its outputs" in r.stderr and "render" not in r.stderr.lower()
    files = [p for p in default.rglob("*") if p.is_file() and p.name != ".stamp.json"
             and p.name != "config.resolved.yaml"]
    assert files and all(os.stat(run / "synth" / p.relative_to(default)).st_ino == p.stat().st_ino
                         for p in files)
    r = run_stage_cli("train", build, "--run", "x", "--set", "train.epochs=3")
    assert json.loads((run / "train" / "train.json").read_text())["epochs"] == 3


def test_progress_without_a_terminal_prints_lines(capfd):
    """Piped (no terminal, not CI) progress is a line every EVERY_S after a first one at
    FIRST_LINE_S, with done/total, percentage, rate and time left; a loop that printed none
    prints its count and time when it ends."""
    from pipeline.console import EVERY_S, FIRST_LINE_S, LineProgress

    now = [0.0]
    bar = LineProgress(total=1000, desc="synth leather", unit="sample", clock=lambda: now[0])
    for t in (0.5, FIRST_LINE_S, FIRST_LINE_S + 1, FIRST_LINE_S + EVERY_S):
        now[0] = t
        bar.update(100)
    bar.close()
    lines = [x for x in capfd.readouterr().err.splitlines() if x]
    assert lines == [
        f"[btf.synth] synth leather: 200/1k samples (20%), {200 / FIRST_LINE_S:.3g} samples/s, "
        f"{round(800 / (200 / FIRST_LINE_S))}s left",
        f"[btf.synth] synth leather: 400/1k samples (40%), "
        f"{400 / (FIRST_LINE_S + EVERY_S):.3g} samples/s, "
        f"{round(600 / (400 / (FIRST_LINE_S + EVERY_S)))}s left"]
    quick = LineProgress(range(3), desc="bench quality", unit="backend", clock=lambda: 0.0)
    assert list(quick) == [0, 1, 2]
    quick.close()
    assert capfd.readouterr().err.strip() == "[btf.bench] bench quality: 3 backends in 0.0 s"


def test_a_piped_smoke_run_prints_progress_lines(smoke_copy):
    """make all PROFILE=smoke | cat: synth and train print progress lines although stderr is a
    pipe (CI unset, as a user's shell)."""
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "BTF_PROGRESS")}
    for module, want in (("synth", "[btf.synth] synth leather: "), ("train", "[btf.train] train: ")):
        r = subprocess.run([sys.executable, "-m", module, "--material", "leather", "--profile",
                            "smoke", "--build-dir", str(smoke_copy), "--force"], cwd=REPO,
                           capture_output=True, text=True, timeout=300, env=env)
        assert r.returncode == 0, r.stderr
        assert any(x.startswith(want) and (" samples" in x or " steps" in x)
                   for x in r.stderr.splitlines()), r.stderr


def test_log_lines_never_share_a_line_with_a_progress_bar(smoke_copy):
    """The bench stage logs one line per backend while its progress bar is open; with bars
    forced on, each log line must start its own line (tqdm clears the bar and draws it again
    below), not follow the bar's text."""
    env = dict(os.environ, BTF_PROGRESS="1")
    env.pop("CI", None)
    cmd = [sys.executable, "-m", "bench", "--material", "leather", "--profile", "smoke",
           "--build-dir", str(smoke_copy), "--force", "--set", "bench.repeats=1",
           "--set", "bench.samples=32768", "--set", "bench.slow_samples=4096"]
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr
    assert "bench quality" in r.stderr, "no progress bar was drawn"
    logged = 0
    for line in r.stderr.split("\n"):
        if "[btf." not in line:
            continue
        visible = line.split("\r")[-1]
        assert visible.startswith("[btf."), f"log line drawn after a bar: {line!r}"
        assert visible.count("[btf.") == 1, line
        logged += 1
    assert logged >= 4


def test_make_benchmarks_on_smoke(smoke_build):
    """make benchmarks PROFILE=smoke: the three benchmarks run on small sizes, each writes JSON
    and a Markdown table beside it, with the profile and material passed through."""
    env = dict(os.environ, BTF_BUILD=str(smoke_build))
    r = subprocess.run(["make", "-s", "benchmarks", "PROFILE=smoke", "MATERIAL=leather"], cwd=REPO,
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    out = smoke_build / "benchmarks"
    for name in ("synth", "train", "infer"):
        res = json.loads((out / f"{name}.json").read_text())
        md = (out / f"{name}.md").read_text()
        assert res["profile"] == "smoke", name
        assert md.startswith("# ") and "\n|" in md and "---|" in md.replace(":", "-"), name
    infer = json.loads((out / "infer.json").read_text())
    assert infer["export_source"] == "trained" and infer["material"] == "leather"
    ort = infer["backends"]["onnxruntime_qcdq"]
    assert "error" in ort or sum(ort["optimized_graph_ops"].values()) > 0
    # The integer peer: every int8 matrix product of the graph that ran is an integer op; a
    # wide output-layer input (the default, 12 bits) is a float product of integers.
    ops = infer["backends"]["onnxruntime_integer"]["optimized_graph_ops"]
    from infer_cuda import emulator as emu
    wide = emu.load(smoke_build / "smoke" / "leather" / "export").model.in_bits[-1] > 8
    assert ops.get("MatMulInteger", 0) + ops.get("com.microsoft.MatMulIntegerToFloat", 0) == 4 - wide
    assert ops.get("MatMul", 0) == wide and "DequantizeLinear" not in ops
    assert infer["backends"]["onnxruntime_integer"]["mlp"]["equal_fraction_vs_emulator_fp32"] > 0.99
    ev = infer["backends"]["compiled_auto_fp32_evaluate"]
    assert ev["end_to_end"]["bit_diff_vs_infer"] == 0 and ev["evaluate_time_over_network_inputs"] > 0
    sc = infer["thread_scaling_end_to_end_fp32"]
    assert sc["1"]["samples_per_s"] > 0 and sc["2"]["samples_per_s"] > 0
    assert json.loads((out / "train.json").read_text())["material"] == "leather"
    # The README's inference block, made from this JSON: every width and thread count against
    # its roofline, the ratios, and where and when it was measured.
    from bench.readme_tables import inference_block
    block = inference_block(infer, path=out / "infer.json")
    assert infer["created_utc"][:10] in block and str(infer["commit"])[:7] in block
    for r in infer["fast_path"]["evaluate"]:
        assert f"| {r['width']} | {r['threads']} | {r['frame']} |" in block
        if r["fraction_of_roofline"] is not None:
            assert f"{r['fraction_of_roofline'] * 100:.0f}%" in block
    assert "from directions / from network inputs" in block and "synthesized U / tiled U" in block
    # The ratios at the shipped width, and at the paper's width 32 where the export is another.
    fp = infer["fast_path"]
    shipped = emu.load(smoke_build / "smoke" / "leather" / "export").model.layer_sizes[1]
    assert fp["ratios_width"] == shipped and set(fp["ratios"]) == {"random", "scene"}
    if shipped != 32:
        assert set(fp["ratios_width32"]) == {"random", "scene"}
        assert "random frame, width 32 |" in block and f"random frame, width {shipped} |" in block
    # Every SIMD path this CPU has, on both frames, against the roofline of its own instructions.
    ic = infer["fast_path"]["isa_comparison"]
    simd = [i for i in emu.supported_isas() if i != "scalar"]
    assert sorted((r["isa"], r["frame"]) for r in ic["rows"]) == sorted((i, f) for i in simd for f in ("random", "scene"))
    for r in ic["rows"]:
        assert ic["rooflines"][r["isa"]]["isa"] == r["isa"] and r["samples_per_s"] > 0
        assert f"| {r['isa']} | {r['frame']} |" in block


def _make(*args, env=None):
    e = dict(os.environ, **(env or {}))
    return subprocess.run(["make", "-s", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=120, env=e)


@pytest.mark.parametrize("args, expect", [
    (("report", "MATERIAL=lether"), "did you mean 'leather'"),
    (("synth", "PROFILE=smok"), "did you mean 'smoke'"),
    (("train", "SET=train.epoch=3"), "did you mean 'epochs'"),
    (("smoke", "PROFILE=default"), "make smoke runs PROFILE=smoke"),
])
def test_make_refuses_unknown_names(args, expect):
    r = _make(*args)
    assert r.returncode != 0 and expect in r.stderr, r.stderr


def test_make_force_goes_to_the_named_stage_only():
    """FORCE=1 adds --force to the stages named on the command line, not their prerequisites;
    BTF_BUILD moves what make clean removes."""
    r = _make("-n", "train", "FORCE=1", "PROFILE=smoke")
    lines = [ln for ln in r.stdout.splitlines() if " -m synth " in ln or " -m train " in ln]
    assert len(lines) == 2, r.stdout
    assert "--force" not in lines[0] and lines[1].rstrip().endswith("--force")
    r = _make("-n", "train", "PROFILE=smoke")
    assert "--force" not in r.stdout
    r = _make("-n", "clean", env={"BTF_BUILD": "/tmp/somewhere-else"})
    assert 'rm -rf -- "/tmp/somewhere-else"' in r.stdout


@pytest.mark.parametrize("module", ["synth.stage", "train.stage", "train.export",
                                    "infer_cuda.stage", "bench.stage", "bench.stress", "bench.synthesize"])
def test_help_names_the_real_command(module, capsys):
    """In-process: each stage's --help names `python -m <package or module>`."""
    import importlib

    from pipeline.stage import stage_main

    mod = importlib.import_module(module)
    with pytest.raises(SystemExit) as e:
        if hasattr(mod, "STAGE"):
            stage_main(mod.STAGE, ["--help"])
        else:
            mod.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    want = module[:-len(".stage")] if module.endswith(".stage") else module
    assert out.startswith(f"usage: python -m {want} "), out[:200]
    assert "--force" in out and "--run" in out


def test_help_of_a_module_run_as_main():
    """A stage defined in the module that `python -m` runs is named __main__ by Python: its
    --help (and its stage key) must still use the real module name."""
    r = subprocess.run([sys.executable, "-m", "train.export", "--help"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: python -m train.export "), r.stdout[:200]

