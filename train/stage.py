"""The train stage: reads the synth dataset, trains the model of DESIGN §3 and writes
model.pt, log.csv (per epoch), train.json (summary) and checkpoint.pt (resume) into ctx.out."""
from __future__ import annotations

import platform
import time
from pathlib import Path

import torch

from pipeline.config import section_hash
from pipeline.console import get_logger
from pipeline.io import write_json_atomic
from pipeline.stage import Stage, StageContext, StageError, code_digest

from .model import MODEL_FILE, save_trained
from .data import EvalSet
from .trainer import TrainingError, eval_psnr, train, write_log_csv

SECTIONS = ("material", "train")
# Files of train/ that decide the trained weights; export*.py only change the export stage.
TRAIN_CODE = ("__init__.py", "data.py", "fastpath.py", "model.py", "stage.py", "trainer.py",
              "train_cpu.cpp")


def load_dataset(folder: Path):
    from synth.dataset import DatasetError, load

    try:
        return load(folder)
    except DatasetError as e:
        raise StageError(str(e)) from None


class TrainStage(Stage):
    """Quantization-aware training (Brevitas int8, or fp32 with train.quant=none) of one material."""

    name = "train"
    sections = SECTIONS

    def inputs(self, ctx: StageContext) -> list[Path]:
        synth = ctx.dir("synth")
        from synth.dataset import CACHE_GRID, CACHE_VALIDATION, MANIFEST
        return [synth / MANIFEST, synth / CACHE_GRID, synth / CACHE_VALIDATION]

    def code_files(self) -> list[Path]:
        here = Path(__file__).resolve().parent
        return [here / n for n in TRAIN_CODE]

    def run(self, ctx: StageContext) -> None:
        log = get_logger(self.name)
        cfg = ctx.cfg
        tc = cfg.train
        dataset = load_dataset(ctx.dir("synth"))
        config_hash = section_hash(cfg, SECTIONS)
        resume_key = {"config": config_hash, "dataset": dataset.hash,
                      "code": code_digest(self.code_files())}
        log.info(f"{cfg.material_name}: {tc.quant} {tc.loop} loop, {tc.epochs} epochs x "
                 f"{tc.samples_per_epoch} samples, batch {tc.batch_size}, {tc.threads} threads")
        t0 = time.perf_counter()
        try:
            res = train(dataset, tc, cfg.material.output_space, out=ctx.out, resume_key=resume_key)
        except TrainingError as e:
            raise StageError(f"{ctx.out}: {e}") from None
        meta = {"lift": dataset.lift, "output_space": cfg.material.output_space,
                "dataset_hash": dataset.hash, "config_hash": config_hash,
                "resolution": dataset.resolution, "material": cfg.material_name,
                "quant": tc.quant, "seed": tc.seed}
        save_trained(ctx.out / MODEL_FILE, res.model, meta)
        # The final model on every validation pair (the log's PSNR uses the first eval_pairs)
        # and on as many training pairs, drawn with a fixed seed: the gap between the two is
        # how well the model generalizes between grid directions. Test pairs are bench's.
        val_all = EvalSet(dataset, "validation")
        grid_sample = EvalSet(dataset, "grid", val_all.k)
        psnr_val = eval_psnr(res.model, val_all, cfg.material.output_space)
        psnr_grid = eval_psnr(res.model, grid_sample, cfg.material.output_space)
        write_log_csv(ctx.out / "log.csv", res.log)
        final = res.log[-1] if res.log else {}
        write_json_atomic(ctx.out / "train.json", {
            "material": cfg.material_name, "profile": cfg.profile, "quant": tc.quant,
            "loop": tc.loop, "compiled_fake_quant": res.compiled, "native_kernels": res.native,
            "epochs": len(res.log),
            "samples": res.samples, "train_wall_s": round(res.wall_s, 3),
            "stage_wall_s": round(time.perf_counter() - t0, 3),
            "samples_per_s": round(res.samples / res.wall_s, 1) if res.wall_s > 0 else None,
            "final_loss": final.get("loss"), "val_psnr": final.get("val_psnr"),
            "val_pairs_evaluated": min(tc.eval_pairs, val_all.k),
            "val_psnr_all_pairs": round(psnr_val, 4), "val_pairs_all": val_all.k,
            "grid_psnr": round(psnr_grid, 4), "grid_pairs": grid_sample.k,
            "bad_steps": res.bad_steps, "resumed_from_epoch": res.resumed_from,
            "dataset_hash": dataset.hash, "config_hash": config_hash,
            "torch": torch.__version__, "threads": tc.threads, "machine": platform.processor() or platform.machine()})


STAGE = TrainStage()
