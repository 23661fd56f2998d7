"""The infer stage: predictions of the exported int8 model for every held-out (view, light) pair,
by the CUDA kernel where a GPU is present (backend auto|cuda) or else the CPU emulator.

Outputs in build/<profile>/<material>/infer/:
  pred_heldout.f32.npy  float32 [K, R, R, 3], [pair, y, x, rgb] like synth's cache_heldout
  meta.json             backend, dequant, emulator impl and ISA, input precision, hashes, timing
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from pipeline.console import get_logger, progress
from pipeline.io import save_npy_atomic, write_json_atomic
from pipeline.stage import Stage, StageContext, StageError
from pipeline.formats.dataset import MANIFEST
from pipeline.formats.export import EXPORT_FILES
from pipeline.reference import network_inputs, texel_uv

from . import emulator as emu
from . import kernel
from .build import BuildError

PRED_FILE = "pred_heldout.f32.npy"
META_FILE = "meta.json"

log = get_logger("infer")


def choose_backend(requested: str) -> str:
    if requested == "auto":
        return "cuda" if kernel.gpu_available() else "emulator"
    if requested == "cuda" and not kernel.gpu_available():
        raise StageError("infer.backend=cuda but no GPU is visible (nvidia-smi -L); use auto or emulator")
    return requested


def predict_heldout(em: emu.Emulator, wo, wi, resolution: int, backend: str,
                    dequant: str, packing: str = "fp32") -> tuple[np.ndarray, dict]:
    """[K, R, R, 3] predictions. The emulator takes the fp32 6D inputs; the kernel takes them
    packed in `packing` (fp32: the same values)."""
    uv = texel_uv(resolution)
    h2, d2 = network_inputs(wo, wi, em.lift)                       # [K, 2] each
    k = len(wo)
    pred = np.empty((k, resolution, resolution, 3), np.float32)
    info = {"backend": backend, "dequant": dequant}
    t0 = time.perf_counter()
    if backend == "cuda":
        n = uv.shape[0]
        packed = kernel.pack_inputs(np.tile(uv, (k, 1)), np.repeat(h2, n, axis=0), np.repeat(d2, n, axis=0),
                                    packing)
        rgb, kinfo = kernel.run_kernel(em.model.folder, packed, dequant=dequant)
        pred[:] = rgb.reshape(k, resolution, resolution, 3)
        info.update(inputs=packing, device=kinfo.get("device"), kernel_ms=kinfo.get("input_kernel_ms_median"))
    else:
        for j in progress(range(k), total=k, desc="infer held-out", unit="pair"):
            pred[j] = em.infer(uv, h2[j:j + 1], d2[j:j + 1], dequant).reshape(resolution, resolution, 3)
        info.update(inputs="fp32", emulator=em.impl, isa=em.isa_used)
    info["seconds"] = round(time.perf_counter() - t0, 4)
    return pred, info


class InferStage(Stage):
    """Held-out predictions of the exported int8 model (kernel or bit-exact emulator)."""

    name = "infer"
    sections = ("infer",)

    def inputs(self, ctx: StageContext) -> list[Path]:
        export = ctx.dir("export")
        return [export / f for f in EXPORT_FILES] + [ctx.dir("synth") / MANIFEST]

    def run(self, ctx: StageContext) -> None:
        from pipeline.formats.dataset import DatasetError, load as load_dataset
        from pipeline.formats.export import ExportError

        icfg = ctx.cfg.infer
        try:
            ds = load_dataset(ctx.dir("synth"))
        except DatasetError as e:
            raise StageError(str(e)) from None
        backend = choose_backend(icfg.backend)
        try:
            em = emu.load(ctx.dir("export"), impl=icfg.emulator)
            pred, info = predict_heldout(em, ds.heldout_wo, ds.heldout_wi, ds.resolution, backend, icfg.dequant,
                                         icfg.packing)
        except (ExportError, ValueError, kernel.KernelError) as e:
            raise StageError(str(e)) from None
        except BuildError as e:
            raise StageError(f"{e}\n(the numpy reference needs no compiler: --set infer.emulator=numpy)") from None
        if pred.shape != ds.heldout_images.shape:
            raise StageError(f"{ctx.out / PRED_FILE}: predictions {pred.shape} do not match held-out images "
                             f"{ds.heldout_images.shape}")
        save_npy_atomic(ctx.out / PRED_FILE, pred)
        model = em.model
        info.update(shape=list(pred.shape), dataset_hash=ds.hash, export_config_hash=model.model_json["config_hash"],
                    export_dataset_hash=model.model_json["dataset_hash"], output_space=model.output_space,
                    lift=model.lift, samples=int(np.prod(pred.shape[:3])))
        if model.lift != ds.lift:
            log.warning(f"export lift {model.lift!r} differs from dataset lift {ds.lift!r}")
        write_json_atomic(ctx.out / META_FILE, info)
        log.info(f"infer: {pred.shape[0]} held-out pairs by {backend} ({icfg.dequant}) in {info['seconds']} s")


STAGE = InferStage()
