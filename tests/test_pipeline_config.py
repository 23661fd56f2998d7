"""Configuration loading: profiles, overrides, and one test per error class (exit code 2 and the
key path in the message, through a real stage CLI)."""
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.config import ConfigError, load_config, section_hash

REPO = Path(__file__).resolve().parent.parent


def test_profiles_and_overrides():
    smoke = load_config("smoke")
    assert smoke.synth.n_dirs == 2 and smoke.synth.resolution == 16
    default = load_config("default")
    assert default.synth.n_dirs == 10 and default.synth.resolution == 128
    paper = load_config("paper")
    assert paper.synth.resolution == 800 and paper.train.epochs == 300
    c = load_config("smoke", "metal", ["train.epochs=7", "material.seed=99", "train.lr_max=1e-3"])
    assert c.train.epochs == 7 and c.material.seed == 99 and c.train.lr_max == pytest.approx(1e-3)
    assert c.material.output_space == "sqrt"
    with pytest.raises(Exception):
        c.train.epochs = 3  # frozen


def test_section_hash_tracks_only_its_section():
    a = load_config("smoke")
    b = load_config("smoke", overrides=["bench.repeats=9"])
    assert section_hash(a, ["material", "synth"]) == section_hash(b, ["material", "synth"])
    assert section_hash(a, ["bench"]) != section_hash(b, ["bench"])


def _write(tmp_path, text):
    base = (REPO / "config.yaml").read_text()
    p = tmp_path / "config.yaml"
    p.write_text(base + text)
    return p


@pytest.mark.parametrize("overrides, key", [
    (["train.epochz=3"], "train.epochz"),                    # unknown key
    (["train.epochs=many"], "train.epochs"),                 # wrong type
    (["train.epochs=true"], "train.epochs"),                 # bool is not an int
    (["synth.resolution=0"], "synth.resolution"),            # out of range
    (["synth.lift=polar"], "synth.lift"),                    # not an allowed choice
    (["nosuch.key=1"], "nosuch"),                            # unknown section
    (["material.output_space=srgb"], "materials.leather.output_space"),
    (["train.lr_min=0.1", "train.lr_max=0.01"], "train.lr_min"),
    (["train.lr_max=nan"], "train.lr_max"),                  # NaN passes every comparison
    (["train.qat_start=1"], "train.qat_start"),              # no quantization-aware epoch left
    (["train.qat_lr=1e-5"], "train.qat_lr"),                 # below lr_min, where its cosine ends
    (["train.lr_min=.nan"], "train.lr_min"),
    (["synth.height_scale=nan"], "synth.height_scale"),
    (["material.params.specular=inf"], "materials.leather.params.specular"),   # a string 'inf'
    (["material.params.specular=.inf"], "materials.leather.params.specular"),  # YAML's float
    (["material.params.roughness=-.nan"], "materials.leather.params.roughness"),
])
def test_bad_values_name_the_key(overrides, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config("smoke", None, overrides)


def test_material_train_keys(tmp_path):
    p = _write(tmp_path, "")
    # flat's entry already holds a train table: the key goes in beside its keys
    flat = next(ln for ln in p.read_text().splitlines() if ln.strip().startswith("flat:"))
    assert "train: {" in flat and "plane_init" not in flat
    text = p.read_text().replace(flat, flat.replace("train: {", "train: {plane_init: 0.5, "))
    p.write_text(text)
    assert load_config("smoke", "flat", (), p).train.plane_init == 0.5
    assert load_config("smoke", "flat", ["train.plane_init=0.2"], p).train.plane_init == 0.2
    assert load_config("smoke", "leather", (), p).train.plane_init != 0.5
    p.write_text(text.replace("plane_init: 0.5", "plane_size: 0.5"))
    with pytest.raises(ConfigError, match=r"materials\.flat\.train\.plane_size"):
        load_config("smoke", "flat", (), p)


def test_material_synth_keys(tmp_path):
    p = _write(tmp_path, "")
    text = p.read_text()
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("leather:"))
    mine = line.replace("output_space: linear", "output_space: linear, synth: {parallax: none}")
    assert mine != line
    p.write_text(text.replace(line, mine))
    assert load_config("smoke", "leather", (), p).synth.parallax == "none"
    assert load_config("smoke", "leather", ["synth.parallax=corrected"], p).synth.parallax == "corrected"
    assert load_config("smoke", "fabric", (), p).synth.parallax == "auto"
    p.write_text(text.replace(line, line.replace("output_space: linear",
                                                 "output_space: linear, synth: {paralax: none}")))
    with pytest.raises(ConfigError, match=r"materials\.leather\.synth\.paralax.*did you mean 'parallax'"):
        load_config("smoke", "leather", (), p)


def test_unknown_material_and_profile():
    with pytest.raises(ConfigError, match="material: 'wood'.*leather"):
        load_config("smoke", "wood")
    with pytest.raises(ConfigError, match="profile: 'huge'.*smoke"):
        load_config("huge")


def test_unknown_key_in_file(tmp_path):
    p = _write(tmp_path, "\nbogus: 1\n")
    with pytest.raises(ConfigError, match="bogus"):
        load_config("smoke", None, (), p)


@pytest.mark.parametrize("args, key", [
    (["--set", "train.epochs=abc"], "train.epochs"),
    (["--set", "synth.n_dirs=1000"], "synth.n_dirs"),
    (["--material", "wood"], "material"),
    (["--set", "train.bogus=1"], "train.bogus"),
    (["--set", "train.lr_max=nan"], "train.lr_max"),
    (["--set", "material.params.specular=inf"], "params.specular"),
])
def test_cli_exit_code_2(tmp_path, args, key):
    # pipeline's own demo stage exercises the shared CLI without depending on the other stages.
    r = subprocess.run([sys.executable, "-m", "tests.demo_stage", "--profile", "smoke",
                        "--build-dir", str(tmp_path), *args],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert key in r.stderr
