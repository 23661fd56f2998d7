"""Typed configuration: config.yaml, a profile and CLI overrides resolved into frozen dataclasses.

Resolution order: the top-level sections of config.yaml, then `profiles.<profile>` (which may
override any key of any section), then the selected material's own `train:` keys, then
`--set section.key=value` overrides (`material.key=value` edits the selected material). Unknown keys, wrong types, out-of-range values and unknown
material or profile names raise ConfigError naming the key path and what is allowed; the CLIs
turn it into exit code 2.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import yaml

from .directions import GRID_PLACEMENTS, LIFTS
from .errors import EXIT_CONFIG, UserError
from .formats.export import FORMAT_VERSIONS
from .reference import (CHANNELS, DEQUANTS, EMULATORS, HIDDEN_WIDTHS, OUTPUT_INPUT_BITS, OUTPUT_SPACES,
                        PACKINGS, WEIGHT_SCALES)

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = REPO_ROOT / "config.yaml"

# Names the stages register, written here once so that config can validate them without
# importing the stages (each registry asserts it holds exactly these).
GENERATORS = ("leather", "fabric", "tiles", "metal", "flat", "image",  # synth/materials.py
              "measured")      # imported, not rendered: synth/importer.py
RENDERERS = ("mitsuba", "blender")                                    # synth/renderers.py
PARALLAX = ("auto", "none", "corrected")                              # synth/renderers.py
TRACERS = ("compiled", "numpy")                                       # infer_cuda/shell.py
VARIANTS = ("auto", "llvm_ad_rgb", "scalar_rgb")                      # synth/mitsuba_env.py
QUANTS = ("int8", "none")            # train: Brevitas QAT, or the same network in fp32
LOOPS = ("fused", "brevitas")        # train/trainer.py
LOSSES = ("l1", "display", "display_l2")           # train/fastpath.py LOSS_SPACES
BACKENDS = ("auto", "emulator", "cuda")                               # infer_cuda/stage.py
EXECUTORS = ("local", "ray")         # pipeline/executor.py


class ConfigError(UserError):
    """A configuration problem; the message names the key path and what is allowed."""

    exit_code = EXIT_CONFIG


def spec(*, choices=None, lo=None, hi=None):
    """Field metadata: allowed values (choices) or an inclusive numeric range [lo, hi]."""
    return field(metadata={"choices": choices, "lo": lo, "hi": hi})


@dataclass(frozen=True)
class SynthConfig:
    renderer: str = spec(choices=RENDERERS)     # its settings: the section of the same name
    n_dirs: int = spec(lo=1, hi=64)
    resolution: int = spec(lo=1, hi=8192)
    samples_per_axis: int = spec(lo=1, hi=16)
    heldout_pairs: int = spec(lo=0, hi=1_000_000)
    heldout_seed: int = spec(lo=0)
    validation_pairs: int = spec(lo=0, hi=1_000_000)
    validation_seed: int = spec(lo=0)
    grid_placement: str = spec(choices=GRID_PLACEMENTS)
    mirror_pairs: int = spec(lo=0, hi=1_000_000)
    mirror_deg: float = spec(lo=0.0, hi=60.0)
    mirror_seed: int = spec(lo=0)
    edge_pairs: int = spec(lo=0, hi=1_000_000)
    edge_seed: int = spec(lo=0)
    lift: str = spec(choices=LIFTS)
    height_scale: float = spec(lo=0.0, hi=100.0)
    parallax: str = spec(choices=PARALLAX)      # corrected: values at the surface point's uv


@dataclass(frozen=True)
class MitsubaConfig:
    variant: str = spec(choices=VARIANTS)


@dataclass(frozen=True)
class BlenderConfig:
    samples: int = spec(lo=0, hi=1 << 20)    # Cycles samples per pixel; 0: s² (synth's count)
    threads: int = spec(lo=0, hi=1024)       # Cycles' render threads; 0: every core
    python: str = spec()                     # "": .venv-blender; else an interpreter with bpy


@dataclass(frozen=True)
class TrainConfig:
    quant: str = spec(choices=QUANTS)
    loop: str = spec(choices=LOOPS)
    loss: str = spec(choices=LOSSES)
    interp: float = spec(lo=0.0, hi=1.0)
    interp_cosine: bool = spec()
    channels: int = spec(choices=(CHANNELS,))
    hd_resolution: int = spec(lo=2, hi=4096)
    u_resolution: int = spec(lo=0, hi=8192)
    plane_init: float = spec(lo=0.0, hi=10.0)
    hidden: int = spec(choices=HIDDEN_WIDTHS)
    output_input_bits: int = spec(choices=OUTPUT_INPUT_BITS)
    weight_scale: str = spec(choices=WEIGHT_SCALES)   # one weight scale per layer, or per output row
    epochs: int = spec(lo=1, hi=100_000)
    qat_start: float = spec(lo=0.0, hi=0.9)  # share of the epochs that train the float network first
    qat_lr: float = spec(lo=0.0, hi=1.0)     # >0: the quantization-aware epochs' own cosine from it
    samples_per_epoch: int = spec(lo=1)
    batch_size: int = spec(lo=1, hi=1 << 24)
    lr_max: float = spec(lo=0.0, hi=1.0)
    lr_min: float = spec(lo=0.0, hi=1.0)
    restart_first: int = spec(lo=1)
    restart_mult: int = spec(lo=1, hi=16)
    weight_decay: float = spec(lo=0.0, hi=10.0)
    ema: float = spec(lo=0.0, hi=0.99999)   # decay per step of the weights' average; 0: none
    select_epochs: int = spec(lo=0, hi=100_000)   # the best of the last K epochs on validation pairs
    mirror_share: float = spec(lo=0.0, hi=1.0)
    edge_share: float = spec(lo=0.0, hi=1.0)
    interp_within_ring: bool = spec()
    plane_lr: float = spec(lo=0.0, hi=1000.0)
    plane_decay: float = spec(lo=0.0, hi=10.0)
    scale_lr: float = spec(lo=0.0, hi=1000.0)   # the learned activation scales' rate, a multiple
    seed: int = spec(lo=0)
    eval_every: int = spec(lo=1)
    eval_pairs: int = spec(lo=1)
    max_bad_steps: int = spec(lo=1)
    threads: int = spec(lo=1, hi=256)


@dataclass(frozen=True)
class ExportConfig:
    format_version: int = spec(choices=FORMAT_VERSIONS)


@dataclass(frozen=True)
class InferConfig:
    backend: str = spec(choices=BACKENDS)
    dequant: str = spec(choices=DEQUANTS)
    emulator: str = spec(choices=EMULATORS)
    packing: str = spec(choices=PACKINGS)


@dataclass(frozen=True)
class SynthesisConfig:
    tile_scale: float = spec(lo=1.0 / 64, hi=64.0)
    curve: tuple = spec()
    seed: int = spec(lo=0)
    n_offsets: int = spec(choices=tuple(1 << k for k in range(4, 21)))
    lut_size: int = spec(lo=2, hi=65536)


@dataclass(frozen=True)
class SynthesizeConfig:
    wo: tuple = spec()
    wi: tuple = spec()
    size: int = spec(lo=16, hi=8192)
    periods: int = spec(lo=1, hi=64)


@dataclass(frozen=True)
class RenderConfig:
    width: int = spec(lo=8, hi=8192)
    height: int = spec(lo=8, hi=8192)
    fov: float = spec(lo=1.0, hi=120.0)
    view_elevation: float = spec(lo=1.0, hi=90.0)
    view_azimuth: float = spec(lo=-360.0, hi=360.0)
    light: tuple = spec()
    cylinder_light: tuple = spec()
    shadows: bool = spec()
    tracer: str = spec(choices=TRACERS)
    spp: int = spec(lo=1, hi=1 << 16)
    repeats: int = spec(lo=1, hi=100)
    periods: int = spec(lo=1, hi=64)
    synthesis: bool = spec()
    surface_elevation: float = spec(lo=1.0, hi=90.0)


@dataclass(frozen=True)
class SweepConfig:
    points: str = spec()
    workers: int = spec(lo=1, hi=256)
    sets: Mapping[str, Any] = field(default_factory=lambda: types.MappingProxyType({}))


@dataclass(frozen=True)
class PipelineConfig:
    executor: str = spec(choices=EXECUTORS)


@dataclass(frozen=True)
class RayConfig:
    address: str = spec()                 # "": start a local cluster for the run; else join it
    num_cpus: int = spec(lo=0, hi=1 << 16)   # the local cluster's CPUs; 0: this machine's
    workers: int = spec(lo=0, hi=1 << 16)    # synth's renderer actors; 0: one per cluster CPU
    cpus_per_material: float = spec(lo=0.01, hi=1 << 16)   # what a material's pipeline task declares


@dataclass(frozen=True)
class BenchConfig:
    repeats: int = spec(lo=1, hi=1000)
    warmup: int = spec(lo=0, hi=100)
    samples: int = spec(lo=1)
    slow_samples: int = spec(lo=1)
    report_pairs: int = spec(lo=0, hi=64)
    stress_glossy: int = spec(lo=0, hi=1)
    stress_max_saturation: float = spec(lo=0.0, hi=1.0)


@dataclass(frozen=True)
class MaterialConfig:
    name: str
    generator: str = spec(choices=GENERATORS)
    seed: int = spec(lo=0)
    output_space: str = spec(choices=OUTPUT_SPACES)
    params: Mapping[str, Any] = field(default_factory=lambda: types.MappingProxyType({}))


# Keys that moved, with where they are now: a clear error instead of "unknown key".
MOVED = {("synth", "variant"): "mitsuba.variant"}

SECTIONS = {"synth": SynthConfig, "mitsuba": MitsubaConfig, "blender": BlenderConfig,
            "train": TrainConfig, "export": ExportConfig,
            "infer": InferConfig, "synthesis": SynthesisConfig,
            "synthesize": SynthesizeConfig, "render": RenderConfig, "bench": BenchConfig, "sweep": SweepConfig,
            "pipeline": PipelineConfig, "ray": RayConfig}


@dataclass(frozen=True)
class Config:
    profile: str
    material_name: str
    material: MaterialConfig
    synth: SynthConfig
    mitsuba: MitsubaConfig
    blender: BlenderConfig
    train: TrainConfig
    export: ExportConfig
    infer: InferConfig
    synthesis: SynthesisConfig
    synthesize: SynthesizeConfig
    render: RenderConfig
    bench: BenchConfig
    sweep: SweepConfig
    pipeline: PipelineConfig
    ray: RayConfig
    materials: tuple[str, ...]
    source: str

    def section_dict(self, name: str) -> dict:
        """Plain-dict view of one section ('material' included), for hashing and writing."""
        if name == "material":
            return _plain(self.material)
        if name not in SECTIONS:
            raise KeyError(f"unknown config section {name!r}")
        return _plain(getattr(self, name))

    def to_dict(self) -> dict:
        d = {name: self.section_dict(name) for name in SECTIONS}
        d["material"] = self.section_dict("material")
        d["profile"] = self.profile
        return d


def _plain(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _freeze(obj):
    if isinstance(obj, Mapping):
        return types.MappingProxyType({str(k): _freeze(v) for k, v in obj.items()})
    if isinstance(obj, list):
        return tuple(_freeze(v) for v in obj)
    return obj


def section_hash(cfg: Config, names) -> str:
    """sha256 of the canonical JSON of the named sections."""
    blob = json.dumps({n: cfg.section_dict(n) for n in sorted(names)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _type_name(t) -> str:
    return {int: "an integer", float: "a number", str: "a string", bool: "true/false"}.get(t, str(t))


def _coerce(path: str, value, ftype):
    """Check one scalar against its annotated type; ints are accepted where floats are."""
    t = {"int": int, "float": float, "str": str, "bool": bool}.get(ftype, ftype)
    if t is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if t is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if t is float and isinstance(value, str):
        try:  # YAML 1.1 reads "1e-4" (no dot) as a string
            return float(value)
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, t):
        raise ConfigError(f"{path}: expected {_type_name(t)}, got {value!r} "
                          f"({type(value).__name__})")
    return value


def _points(key: str, name: str, value):
    """synthesis.curve (four control points, checked by pipeline.synthesis) or a direction
    (three numbers, normalized later) as nested tuples of floats."""
    from .synthesis import SynthesisError, check_curve

    if name == "curve":
        try:
            return check_curve(value, key)
        except SynthesisError as e:
            raise ConfigError(str(e)) from None
    if not (isinstance(value, (list, tuple)) and len(value) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise ConfigError(f"{key}: expected a direction [x, y, z] of three numbers, got {value!r}")
    v = tuple(float(x) for x in value)
    n = sum(x * x for x in v) ** 0.5
    if not (n > 0 and v[2] > 0 and all(abs(x) < 1e30 for x in v)):
        raise ConfigError(f"{key}: {list(value)} must be a direction above the surface (z > 0)")
    return v


def did_you_mean(name, allowed) -> str:
    """' (did you mean 'x'?)' for the closest allowed name, or '' when none is close."""
    import difflib

    close = difflib.get_close_matches(str(name), [str(a) for a in allowed], n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _build(cls, path: str, data, extra: Mapping | None = None):
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping of keys, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    given = dict(extra or {})
    given.update(data)
    unknown = sorted(set(given) - set(fields))
    if unknown:
        allowed = [n for n in fields if n not in (extra or {})]
        raise ConfigError(f"{path}.{unknown[0]}: unknown key{did_you_mean(unknown[0], allowed)}; "
                          f"allowed keys: {', '.join(allowed)}")
    kwargs = {}
    for name, f in fields.items():
        key = f"{path}.{name}"
        if name not in given:
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                continue
            raise ConfigError(f"{key}: missing required key")
        value = given[name]
        if name in ("params", "sets"):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{key}: expected a mapping, got {value!r}")
            _check_finite_leaves(key, value)
            kwargs[name] = _freeze(value)
            continue
        if f.type == "tuple":
            kwargs[name] = _points(key, name, value)
            continue
        value = _coerce(key, value, f.type)
        meta = f.metadata
        if meta.get("choices") is not None and value not in meta["choices"]:
            raise ConfigError(f"{key}: {value!r} is not allowed; choose one of "
                              f"{', '.join(map(str, meta['choices']))}")
        lo, hi = meta.get("lo"), meta.get("hi")
        if isinstance(value, float) and value != value:   # NaN compares False with every bound
            raise ConfigError(f"{key}: nan is not a number; give a finite value"
                              + (f" in [{lo}, {hi}]" if lo is not None and hi is not None else ""))
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            rng = f"[{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
            raise ConfigError(f"{key}: {value!r} is out of range; allowed {rng}")
        kwargs[name] = value
    return cls(**kwargs)


def _check_finite_leaves(path: str, value) -> None:
    """Every number in a free-form mapping (material.params) is finite: a NaN or infinite
    parameter would render a dataset of non-finite samples."""
    if isinstance(value, Mapping):
        for k, v in value.items():
            _check_finite_leaves(f"{path}.{k}", v)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_finite_leaves(f"{path}[{i}]", v)
    elif isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{path}: {value!r} is not a finite number")
    elif isinstance(value, str) and value.strip().lower().lstrip("+-.") in ("nan", "inf", "infinity"):
        raise ConfigError(f"{path}: {value!r} is not a finite number")


def _merge(base: dict, over: Mapping, path: str) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v, f"{path}.{k}")
        else:
            out[k] = v
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """'train.epochs=20' -> (['train', 'epochs'], 20); the value is read as YAML."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    key, raw = text.split("=", 1)
    parts = [p for p in key.strip().split(".")]
    if len(parts) < 2 or not all(parts):
        raise ConfigError(f"--set {text!r}: key must be section.key (e.g. train.epochs)")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as e:
        raise ConfigError(f"--set {text!r}: value is not valid YAML ({e})") from None
    return parts, value


# Materials that `python -m synth.import_btf` registered: <build>/materials/<name>.yaml, each
# {name: entry} as under config.yaml's materials (generator "measured"). They live with the
# outputs (make clean forgets them with their datasets); config.yaml's own names come first.
IMPORTED_DIR = "materials"
_NAME = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}")


def build_root(build_dir=None) -> Path:
    """The output root: --build-dir, else $BTF_BUILD, else build/ in the repository."""
    return Path(build_dir) if build_dir else Path(os.environ.get("BTF_BUILD") or REPO_ROOT / "build")


def check_material_name(name: str) -> str:
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ConfigError(f"material: {name!r} is not a usable material name; use lower-case "
                          f"letters, digits, '_' and '-' (at most 64, starting with a letter or digit)")
    return name


def imported_materials(build_dir=None) -> dict:
    """{name: entry} of the materials registered under <build>/materials/."""
    folder = build_root(build_dir) / IMPORTED_DIR
    out = {}
    for path in sorted(folder.glob("*.yaml")) if folder.is_dir() else []:
        try:
            rec = yaml.safe_load(path.read_text(encoding="utf-8"))
        except (OSError, yaml.YAMLError) as e:
            raise ConfigError(f"{path}: not a readable material record ({e}); import the BTF "
                              f"again or delete the file") from None
        if not (isinstance(rec, Mapping) and list(rec) == [path.stem]
                and isinstance(rec[path.stem], Mapping)):
            raise ConfigError(f"{path}: expected one mapping {{{path.stem}: {{...}}}}; import the "
                              f"BTF again or delete the file")
        out[path.stem] = dict(rec[path.stem])
    return out


def load_config(profile: str = "default", material: str | None = None, overrides=(),
                path=None, build_dir=None, imported: bool = True) -> Config:
    """The settings of one material and profile: config.yaml (or `path`), the profile, the
    material's own train keys, then `overrides`. Materials registered by an import under the
    build root count too, unless imported=False."""
    path = Path(path) if path else DEFAULT_CONFIG
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{path}: top level must be a mapping")
    allowed_top = set(SECTIONS) | {"materials", "profiles", "default_material"}
    unknown = sorted(set(raw) - allowed_top)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown top-level key"
                          f"{did_you_mean(unknown[0], allowed_top)}; allowed: "
                          f"{', '.join(sorted(allowed_top))}")

    profiles = raw.get("profiles") or {}
    if not isinstance(profiles, Mapping):
        raise ConfigError("profiles: expected a mapping of profile names")
    if profile not in profiles:
        raise ConfigError(f"profile: {profile!r} is not defined{did_you_mean(profile, profiles)}; "
                          f"choose one of "
                          f"{', '.join(profiles)}")
    prof = profiles[profile] or {}
    if not isinstance(prof, Mapping):
        raise ConfigError(f"profiles.{profile}: expected a mapping of sections")
    bad = sorted(set(prof) - set(SECTIONS) - {"materials"})
    if bad:
        raise ConfigError(f"profiles.{profile}.{bad[0]}: unknown section"
                          f"{did_you_mean(bad[0], [*SECTIONS, 'materials'])}; allowed: "
                          f"{', '.join(SECTIONS)}, materials")

    data = {name: dict(raw.get(name) or {}) for name in SECTIONS}
    materials = dict(raw.get("materials") or {})
    for name in SECTIONS:
        if name in prof:
            if not isinstance(prof[name], Mapping):
                raise ConfigError(f"profiles.{profile}.{name}: expected a mapping")
            data[name] = _merge(data[name], prof[name], f"profiles.{profile}.{name}")
    if "materials" in prof:
        materials = _merge(materials, prof["materials"], f"profiles.{profile}.materials")
    if not materials:
        raise ConfigError("materials: at least one material must be defined")
    for name, entry in (imported_materials(build_dir) if imported else {}).items():
        materials.setdefault(name, entry)

    mat_name = material or raw.get("default_material")
    if mat_name not in materials:
        raise ConfigError(f"material: {mat_name!r} is not defined"
                          f"{did_you_mean(mat_name, materials)}; choose one of "
                          f"{', '.join(materials)}")
    mat_data = dict(materials[mat_name] or {})
    # A material may set its own synth and train keys (materials.<m>.synth, materials.<m>.train);
    # they apply after the profile and before --set.
    for section, cls in (("synth", SynthConfig), ("train", TrainConfig)):
        own = mat_data.pop(section, None)
        if own is None:
            continue
        where = f"materials.{mat_name}.{section}"
        if not isinstance(own, Mapping):
            raise ConfigError(f"{where}: expected a mapping of {section} keys")
        allowed = [f.name for f in dataclasses.fields(cls)]
        bad = sorted(set(own) - set(allowed))
        if bad:
            raise ConfigError(f"{where}.{bad[0]}: unknown key{did_you_mean(bad[0], allowed)}; "
                              f"allowed keys: {', '.join(allowed)}")
        data[section] = _merge(data[section], own, where)

    for text in overrides:
        parts, value = parse_override(text)
        section = parts[0]
        if section == "material":
            target = mat_data
        elif section in SECTIONS:
            target = data[section]
        else:
            raise ConfigError(f"--set {text}: unknown section {section!r}"
                              f"{did_you_mean(section, [*SECTIONS, 'material'])}; allowed: "
                              f"{', '.join(SECTIONS)}, material")
        for p in parts[1:-1]:
            if not isinstance(target.get(p), dict):
                target[p] = dict(target.get(p) or {})
            target = target[p]
        target[parts[-1]] = value

    for (section, key), now in MOVED.items():
        if key in data[section]:
            raise ConfigError(f"{section}.{key}: moved to {now} (each renderer's settings are in "
                              f"its own section)")
    sections = {name: _build(cls, name, data[name]) for name, cls in SECTIONS.items()}
    mat = _build(MaterialConfig, f"materials.{mat_name}", mat_data, extra={"name": mat_name})
    cfg = Config(profile=profile, material_name=mat_name, material=mat,
                 materials=tuple(materials), source=str(path), **sections)
    _check_relations(cfg)
    return cfg


def _check_relations(cfg: Config) -> None:
    s = cfg.synth
    if s.validation_pairs and s.heldout_pairs and s.validation_seed == s.heldout_seed:
        raise ConfigError(f"synth.validation_seed: {s.validation_seed} equals synth.heldout_seed; "
                          f"the validation and test pairs must come from different seeds")
    t = cfg.train
    if t.lr_min > t.lr_max:
        raise ConfigError(f"train.lr_min: {t.lr_min} must not exceed train.lr_max ({t.lr_max})")
    if 0 < t.qat_lr < t.lr_min:
        raise ConfigError(f"train.qat_lr: {t.qat_lr} is below train.lr_min ({t.lr_min}), where its "
                          f"cosine ends (0: the schedule's rate)")


def main(argv=None) -> int:
    """`python -m pipeline.config --material M --profile P [--set k=v]`: check names and
    settings (what make runs before any target); exit 0, or one line and exit 2."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m pipeline.config", description=main.__doc__)
    ap.add_argument("--material", default=None)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--build-dir", default=None)
    args = ap.parse_args(argv)
    try:
        load_config(args.profile, args.material or None, args.overrides, build_dir=args.build_dir)
    except ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        return e.exit_code
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
