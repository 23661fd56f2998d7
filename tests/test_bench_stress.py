"""The stress suite on a copy of the shared smoke run: it passes on the intact export, and each
planted fault makes it fail with the case named."""
import shutil

import pytest

from tests.conftest import run_stage_cli

NO_GLOSSY = ("--set", "bench.stress_glossy=0")


@pytest.fixture(scope="module")
def stress_build(smoke_root, tmp_path_factory):
    build = tmp_path_factory.mktemp("stress_build")
    dst = build / "smoke" / "leather"
    for stage in ("synth", "train", "export", "infer"):
        shutil.copytree(smoke_root / stage, dst / stage)
    return build


def test_stress_passes_on_intact_export(stress_build):
    r = run_stage_cli("bench.stress", stress_build, *NO_GLOSSY, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    table = (stress_build / "smoke" / "leather" / "stress" / "stress.md").read_text()
    assert "FAIL" not in table and table.count("| pass") >= 13


@pytest.mark.parametrize("plant, cases", [
    ("nan_feature", ["export validation", "non-finite features on real data"]),
    ("zero_scale", ["export validation", "int8 saturation on real data", "emulator vs fake-quant"]),
])
def test_planted_fault_fails_naming_case(stress_build, plant, cases):
    r = run_stage_cli("bench.stress", stress_build, *NO_GLOSSY, "--plant", plant, check=False)
    assert r.returncode == 1, r.stdout + r.stderr
    for c in cases:
        assert c in r.stderr, (c, r.stderr)
    # The intact export is untouched by the plant.
    from pipeline.formats import export as export_format
    export_format.load(stress_build / "smoke" / "leather" / "export")


# --- the cases on a seeded synthetic export (no training needed) --------------------------

@pytest.fixture(scope="module")
def synthetic_export(tmp_path_factory):
    from bench.synthetic import random_export
    return random_export(tmp_path_factory.mktemp("export") / "export", seed=3, resolution=16,
                         hd_resolution=8)


def _emulator(model):
    from infer_cuda.emulator import Emulator
    return Emulator(model, impl="numpy")


def test_direction_and_input_cases_pass_on_intact_export(synthetic_export):
    import numpy as np

    from bench import stress
    from pipeline.formats import export as export_format

    em = _emulator(export_format.load(synthetic_export))
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        cases = [stress.case_pole(em), stress.case_diagonals(em), stress.case_grazing(em),
                 stress.case_below_horizon(em), stress.case_nonfinite_inputs(em),
                 stress.case_uv_far(em)]
    assert all(c.passed for c in cases), [c for c in cases if not c.passed]


def test_plants_corrupt_a_copy(synthetic_export, tmp_path):
    import numpy as np

    from bench import stress
    from pipeline.formats import export as export_format

    nan_dir = stress.plant_fault(synthetic_export, tmp_path / "nan", "nan_feature")
    c, model = stress.case_export_valid(nan_dir)
    assert not c.passed and "u/h/d = 1/0/0" in c.observation
    assert np.isnan(model.plane_u).sum() == 1
    zero_dir = stress.plant_fault(synthetic_export, tmp_path / "zero", "zero_scale")
    c, model = stress.case_export_valid(zero_dir)
    assert not c.passed and model is None and "s_in=0.0" in c.observation
    c, _ = stress.case_export_valid(synthetic_export)
    assert c.passed
    # In memory, a zero input scale saturates every non-zero layer-0 input.
    bad = _emulator(stress.plant_in_memory(export_format.load(synthetic_export), "zero_scale"))
    f = np.random.default_rng(0).normal(size=(256, 24)).astype(np.float32)
    with np.errstate(invalid="ignore", over="ignore"):
        traces = {dq: bad.mlp_trace(f, dq) for dq in ("fp32", "half")}
    sat, acc = stress.case_saturation_and_acc(bad, f, traces)
    assert not sat.passed and acc.passed
