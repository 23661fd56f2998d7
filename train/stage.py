"""The train stage: reads the synth dataset, trains the model of docs/model.md and writes
model.pt, log.csv (per epoch), train.json (summary) and checkpoint.pt (resume) into ctx.out."""
from __future__ import annotations

import platform
import time
from pathlib import Path

from pipeline.config import section_hash
from pipeline.console import get_logger
from pipeline.io import write_json_atomic
from pipeline.stage import Stage, StageContext, StageError

from .files import LOG_FILE, MODEL_FILE

SECTIONS = ("material", "train")


def load_dataset(folder: Path):
    """The dataset with its caches' checksums verified: a corrupted cache (NaN written over a
    block of it, say) is refused before a single step trains on it."""
    from pipeline.formats.dataset import load

    return load(folder, verify_caches=True)


class TrainStage(Stage):
    """Quantization-aware training (Brevitas int8, or fp32 with train.quant=none) of one material."""

    name = "train"
    sections = SECTIONS

    def inputs(self, ctx: StageContext) -> list[Path]:
        synth = ctx.dir("synth")
        from pipeline.formats.dataset import CACHE_GRID, CACHE_VALIDATION, MANIFEST
        return [synth / MANIFEST, synth / CACHE_GRID, synth / CACHE_VALIDATION]

    def run(self, ctx: StageContext) -> None:
        # torch and Brevitas only here: an up-to-date check never imports them.
        import torch

        from .model import save_trained
        from .trainer import TrainingError, train, write_log_csv

        log = get_logger(self.name)
        cfg = ctx.cfg
        tc = cfg.train
        dataset = load_dataset(ctx.dir("synth"))
        config_hash = section_hash(cfg, SECTIONS)
        resume_key = {"config": config_hash, "dataset": dataset.hash,
                      "code": self.code_key()}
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
        # The PSNR on every validation, test and sampled training pair is bench's (by the
        # integer emulator, once); the log holds the per-epoch validation curve.
        write_log_csv(ctx.out / LOG_FILE, res.log)
        final = res.log[-1] if res.log else {}
        write_json_atomic(ctx.out / "train.json", {
            "material": cfg.material_name, "profile": cfg.profile, "quant": tc.quant,
            "loop": tc.loop, "compiled_fake_quant": res.compiled, "native_kernels": res.native,
            "epochs": len(res.log),
            "samples": res.samples, "train_wall_s": round(res.wall_s, 3),
            "stage_wall_s": round(time.perf_counter() - t0, 3),
            "samples_per_s": round(res.samples / res.wall_s, 1) if res.wall_s > 0 else None,
            "final_loss": final.get("loss"), "val_psnr": final.get("val_psnr"),
            # train.select_epochs: the epoch whose weights model.pt holds, and its figure
            "selected_epoch": res.selected_epoch, "selected_val_psnr": res.selected_psnr,
            "val_pairs_evaluated": min(tc.eval_pairs, int(dataset.validation_images.shape[0])),
            "bad_steps": res.bad_steps, "resumed_from_epoch": res.resumed_from,
            "dataset_hash": dataset.hash, "config_hash": config_hash,
            "torch": torch.__version__, "threads": tc.threads, "machine": platform.processor() or platform.machine()})


STAGE = TrainStage()
