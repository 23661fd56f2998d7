"""The export stage (`python -m train.export`): int8 weights, fp32 planes and the scales read
from the trained Brevitas quantizers, written by pipeline.formats.export.write_export (docs/formats.md)."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.config import section_hash
from pipeline.stage import Stage, StageContext, StageError, stage_main

from pipeline.reference import INPUT_BITS
from pipeline.formats.export import FORMAT_VERSION, ExportError, write_export
from pipeline.formats.export import load
from .files import MODEL_FILE

if TYPE_CHECKING:
    from .model import TriplePlaneModel

SECTIONS = ("material", "export", "synthesis")


def export_arrays(model: TriplePlaneModel) -> dict:
    """Everything write_export needs, taken from the Brevitas quantizers of `model` (eval mode):
    weights = quant_weight().int() as int8 [out,in]; s_w = quant_weight().scale, one per output
    row (train.weight_scale=row) or one for the layer, given to every row; s_in = the activation
    quantizer's scale (the learned parameter, or the statistics buffer if training stopped within
    the statistics phase). Checks that the integers times the scales give back Brevitas's
    fake-quant weights exactly."""
    import torch

    if model.quant != "int8":
        raise ExportError("export: the model was trained with train.quant=none; the int8 export "
                          "needs a quantization-aware model (train.quant=int8)")
    model.eval()
    with torch.no_grad():
        return _arrays(model)


def _arrays(model) -> dict:
    import torch
    from .model import row_scales

    weights, s_w = [], []
    for l, lin in enumerate(model.linears):
        qw = lin.quant_weight()
        w_int = qw.int()
        if int(w_int.abs().max()) > 127:
            raise ExportError(f"export: layer {l} weights exceed the narrow int8 range")
        n_out = w_int.shape[0]
        if qw.scale.numel() not in (1, n_out):
            raise ExportError(f"export: layer {l}: {qw.scale.numel()} weight scales for {n_out} output rows")
        scale = qw.scale.reshape(-1, 1)       # [1, 1] (the layer's) or [out, 1] (each row's)
        if not torch.equal(w_int.to(torch.float32) * scale, qw.value):
            raise ExportError(f"export: layer {l}: int8 weights x scale differ from Brevitas's "
                              f"quantized weights")
        weights.append(w_int.to(torch.int8).numpy().copy())
        s_w.append(row_scales(qw.scale, n_out))
    s_in, s_w2 = model.quant_scales()
    if not all(np.array_equal(a, b) for a, b in zip(s_w, s_w2)):
        raise ExportError("export: weight scales changed between reads")
    plane_u, plane_h, plane_d = model.planes_numpy()
    in_bits = [INPUT_BITS] * (len(weights) - 1) + [model.output_input_bits]
    return {"weights": weights, "s_in": s_in, "s_w": s_w, "in_bits": in_bits,
            "plane_u": plane_u, "plane_h": plane_h, "plane_d": plane_d}


def export_model(model: TriplePlaneModel, meta: dict, folder,
                 format_version: int = FORMAT_VERSION, synthesis_cfg=None, height=None) -> None:
    """Write the export folder; format 2 with synthesis tables prepared from the trained U plane
    and `synthesis_cfg` (pipeline.config.SynthesisConfig; None: write_export's defaults), and
    the material's height field when given (float [R, R], tile units)."""
    a = export_arrays(model)
    syn = None
    if format_version >= 2 and synthesis_cfg is not None:
        from pipeline.synthesis import prepare
        c = synthesis_cfg
        syn = prepare(a["plane_u"], c.tile_scale, c.curve, c.seed, c.n_offsets, c.lut_size)
    write_export(folder, a["weights"], a["s_in"], a["s_w"], a["plane_u"], a["plane_h"],
                 a["plane_d"], meta, format_version, syn, height=height, in_bits=a["in_bits"])


def height_map(ctx: StageContext) -> Path:
    """The dataset's height map (synth writes it for a material with relief)."""
    return ctx.dir("synth") / "maps" / "height.exr"


class ExportStage(Stage):
    """Export a trained model: model.json, weights.i8, plane_{u,h,d}.f32, quant_params.h (and,
    format 2, the synthesis tables synth_*.f32)."""

    name = "export"
    sections = SECTIONS

    def inputs(self, ctx: StageContext) -> list[Path]:
        height = height_map(ctx)
        return [ctx.dir("train") / MODEL_FILE, *([height] if height.is_file() else [])]

    def run(self, ctx: StageContext) -> None:
        from .model import load_model_file   # torch and Brevitas: only when the export runs

        try:
            model, tmeta = load_model_file(ctx.dir("train") / MODEL_FILE)
        except (FileNotFoundError, ValueError) as e:
            raise StageError(str(e)) from None
        meta = {"lift": tmeta["lift"], "output_space": tmeta["output_space"],
                "dataset_hash": tmeta["dataset_hash"],
                # The export's config hash covers what decided the weights (the train
                # config, recorded by training) and the export section itself.
                "config_hash": section_hash(ctx.cfg, SECTIONS + ("train",)),
                "train_config_hash": tmeta["config_hash"],
                "resolution": tmeta["resolution"], "material": tmeta.get("material")}
        hpath = height_map(ctx)
        height = None
        if hpath.is_file():      # a rendered material with relief (measured ones have none)
            from pipeline.io import read_exr
            try:
                height = read_exr(hpath)[..., 0]
            except (OSError, ValueError) as e:
                raise StageError(f"{hpath}: cannot read the height map ({e})") from None
        try:
            export_model(model, meta, ctx.out, ctx.cfg.export.format_version, ctx.cfg.synthesis,
                         height=height)
            load(ctx.out)
        except ExportError as e:
            raise StageError(str(e)) from None


STAGE = ExportStage()

if __name__ == "__main__":
    sys.exit(stage_main(STAGE))
