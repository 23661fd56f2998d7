"""The training loop: AdamW, L1, cosine annealing with warm restarts, per-epoch CSV log with the
held-out PSNR, checkpoints with resume, and skipping (and counting) non-finite steps."""
from __future__ import annotations

import csv
import io
import math
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pipeline.config import LOOPS
from pipeline.console import duration_text, get_logger, progress
from pipeline.errors import UserError
from pipeline.io import atomic_write
from pipeline.metrics import display, psnr
from pipeline.reference import decode

from .data import EvalSet, TrainSamples
from .fastpath import LOSS_SPACES
from .model import (FUSED, NATIVE, DamagedFile, TriplePlaneModel, load_torch_checked, quantizer_state,
                    restore_quantizer_state, save_torch_atomic)

from .files import LOG_FILE  # noqa: E402
LOG_COLUMNS = ("epoch", "samples", "wall_s", "loss", "lr", "val_psnr", "bad_steps")
from .files import CHECKPOINT, CHECKPOINT_PREV  # noqa: E402
CHECKPOINT_FORMAT = "qtp-train-checkpoint"


class TrainingError(UserError, RuntimeError):
    """Training cannot go on (diverged, bad input); the message says why and what to change."""


def lr_at(t_epochs: float, lr_max: float, lr_min: float, first: int, mult: int) -> float:
    """Cosine annealing with warm restarts (SGDR) at fractional epoch t: restarts at first,
    first·(1+mult), ... (20, 60, 140, 300 for first=20, mult=2)."""
    period, t = float(first), float(t_epochs)
    while t >= period:
        t -= period
        period *= mult
    return lr_min + (lr_max - lr_min) * 0.5 * (1.0 + math.cos(math.pi * t / period))


def schedule_lr(tc, t_epochs: float, qat_start: int) -> float:
    """The learning rate at fractional epoch t: the SGDR schedule (lr_at), except that with
    train.qat_lr > 0 and float pretraining (qat_start > 0) the quantization-aware epochs
    [qat_start, epochs) follow one cosine of their own, from qat_lr down to lr_min: a fine-tune
    of the pretrained float network at a rate of its own instead of the schedule's."""
    if qat_start > 0 and tc.qat_lr > 0 and t_epochs >= qat_start:
        span = max(tc.epochs - qat_start, 1)
        c = 0.5 * (1.0 + math.cos(math.pi * min((t_epochs - qat_start) / span, 1.0)))
        return tc.lr_min + (tc.qat_lr - tc.lr_min) * c
    return lr_at(t_epochs, tc.lr_max, tc.lr_min, tc.restart_first, tc.restart_mult)


def qat_start_epoch(tc) -> int:
    """The first quantization-aware epoch: train.qat_start (a share of train.epochs) rounded to
    an epoch, and at least one epoch before the end; 0 for quant=none."""
    if tc.quant != "int8":
        return 0
    return min(int(round(float(tc.qat_start) * tc.epochs)), tc.epochs - 1)


def period_start(epoch: int, first: int, mult: int) -> int:
    """The epoch at which the cosine period holding `epoch` starts (0, first, first·(1+mult), ...)."""
    start, period = 0, int(first)
    while epoch >= start + period:
        start += period
        period *= int(mult)
    return start


class WeightAverage:
    """An exponential moving average of the trainable parameters (train.ema, the decay per step),
    kept from the start of the current cosine period: a warm restart, and the first
    quantization-aware step whose activation scales are learned, start it again from the
    parameters as they are, so the average never mixes a restart's jump or Brevitas's statistics
    phase (whose scale is overwritten when it ends) into the weights it ships. n updates into a
    period the decay is min(decay, (1 + n) / (10 + n)): the first steps do not hold the start."""

    def __init__(self, params, decay: float):
        self.params, self.decay = list(params), float(decay)
        self.avg: list | None = None
        self.n = 0

    @torch.no_grad()
    def reset(self) -> None:
        self.avg, self.n = None, 0

    @torch.no_grad()
    def update(self) -> None:
        if self.avg is None:
            self.avg, self.n = [p.detach().clone() for p in self.params], 0
            return
        self.n += 1
        d = min(self.decay, (1.0 + self.n) / (10.0 + self.n))
        torch._foreach_lerp_(self.avg, [p.detach() for p in self.params], 1.0 - d)

    @torch.no_grad()
    def swap(self) -> None:
        """Exchange the parameters and the average (twice: back as they were)."""
        if self.avg is None:
            return
        for p, a in zip(self.params, self.avg):
            t = p.detach().clone()
            p.copy_(a)
            a.copy_(t)

    def state(self) -> dict:
        return {"avg": None if self.avg is None else [a.clone() for a in self.avg], "n": self.n}

    def load(self, state: dict | None) -> None:
        if not state or state.get("avg") is None:
            self.reset()
            return
        if len(state["avg"]) != len(self.params) or any(
                a.shape != p.shape for a, p in zip(state["avg"], self.params)):
            raise TrainingError("checkpoint's weight average does not match the model")
        self.avg, self.n = [a.clone() for a in state["avg"]], int(state["n"])


class Selection:
    """train.select_epochs: each of the run's last K epochs is evaluated on the validation pairs
    and the run keeps the weights of the best (the later one on a tie). An int8 network's figure
    moves by several tenths of a dB from one epoch to the next even at the schedule's floor (a
    step flips some weights' and activations' roundings), so its last epoch is one draw of that;
    early stopping on validation pairs picks among the last draws instead. Only epochs whose
    weights the export would ship count: quantization-aware (for an int8 model) with learned
    scales."""

    def __init__(self, params, epochs: int, k: int):
        self.params, self.first = list(params), max(0, int(epochs) - int(k))
        self.k = int(k)
        self.best: list | None = None
        self.psnr: float | None = None
        self.epoch: int | None = None

    def wants(self, epoch: int) -> bool:
        return self.k > 0 and epoch >= self.first

    @torch.no_grad()
    def offer(self, epoch: int, psnr: float) -> None:
        if self.psnr is None or psnr >= self.psnr:
            self.best = [p.detach().clone() for p in self.params]
            self.psnr, self.epoch = float(psnr), int(epoch) + 1

    @torch.no_grad()
    def restore(self) -> bool:
        if self.best is None:
            return False
        for p, b in zip(self.params, self.best):
            p.copy_(b)
        return True

    def state(self) -> dict:
        return {"best": None if self.best is None else [b.clone() for b in self.best],
                "psnr": self.psnr, "epoch": self.epoch}

    def load(self, state: dict | None) -> None:
        if not state or state.get("best") is None:
            return
        if len(state["best"]) != len(self.params) or any(
                b.shape != p.shape for b, p in zip(state["best"], self.params)):
            raise TrainingError("checkpoint's selected weights do not match the model")
        self.best = [b.clone() for b in state["best"]]
        self.psnr, self.epoch = float(state["psnr"]), int(state["epoch"])


def epoch_seed(seed: int, epoch: int) -> int:
    """Batches of epoch e depend on (seed, e) only, so a resumed run draws the same batches."""
    return (int(seed) * 1_000_003 + int(epoch) * 7919 + 12345) % (1 << 62)


def build_optimizer(model: TriplePlaneModel, tc) -> torch.optim.Optimizer:
    """AdamW; weight decay on planes and MLP weights, none on the quantizers' scale parameters
    (decaying them would shrink the learned scales, and during the statistics phase it would
    scale the initial value that Brevitas multiplies the statistics into)."""
    decay, no_decay, planes = [], [], []
    for name, p in model.named_parameters():
        if name.startswith("plane_"):
            planes.append(p)
        else:
            (no_decay if ("act_quant" in name or "scaling_impl" in name) else decay).append(p)
    # lr_scale: each group's multiple of the schedule's learning rate (train.plane_lr for the
    # planes, whose features each see a small share of the batch's samples; train.scale_lr for
    # the activation quantizers' learned scales).
    groups = [{"params": decay, "weight_decay": tc.weight_decay, "lr_scale": 1.0},
              {"params": planes, "weight_decay": tc.plane_decay, "lr_scale": float(tc.plane_lr)}]
    if no_decay:
        groups.append({"params": no_decay, "weight_decay": 0.0, "lr_scale": float(tc.scale_lr)})
    try:   # the fused CPU kernel (one pass per parameter): half the time of the foreach one here
        return torch.optim.AdamW(groups, lr=tc.lr_max, betas=(0.9, 0.999), eps=1e-8, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.AdamW(groups, lr=tc.lr_max, betas=(0.9, 0.999), eps=1e-8)


def setup_training(dataset, tc, mode: str, log=None, checkpoint: dict | None = None):
    """(model, optimizer) for a run in `mode` ('fused', 'brevitas' or 'fp32'), from the
    checkpoint when one is given. The optimizer and the fast percentile come after loading:
    Brevitas rebuilds its activation quantizers on load_state_dict, so their scale parameters
    are new objects (an optimizer built before would step the old ones and freeze the learned
    scales), and the percentile would silently be Brevitas's own again (same value, another
    tie-breaking)."""
    model = TriplePlaneModel(tc.u_resolution or dataset.resolution, tc.hd_resolution, tc.channels, tc.hidden,
                             tc.quant, tc.seed, tc.plane_init, tc.output_input_bits,
                             tc.weight_scale)
    if mode == "fused":
        FUSED.ensure(True, log)
    if mode in ("fused", "fp32"):
        NATIVE.load(log)
    if checkpoint is not None:
        # Brevitas leaves a scale out of state_dict until its statistics phase has seen a step
        # (train.qat_start's float epochs): only those may be missing; restore_quantizer_state
        # then sets every scale's counter, buffer and value from the checkpoint's own copy.
        missing, unexpected = model.load_state_dict(checkpoint["model"], strict=False)
        bad = [k for k in missing if not k.endswith("scaling_impl.value")] + list(unexpected)
        if bad:
            raise TrainingError(f"checkpoint does not match the model: {', '.join(bad[:4])}")
        restore_quantizer_state(model, checkpoint["quantizers"])
    if mode == "fused":
        model.use_fast_stats(True)
    opt = build_optimizer(model, tc)
    if checkpoint is not None:
        opt.load_state_dict(checkpoint["optimizer"])
    return model, opt


@dataclass
class TrainResult:
    model: TriplePlaneModel
    log: list = field(default_factory=list)
    samples: int = 0
    wall_s: float = 0.0
    bad_steps: int = 0
    resumed_from: int = 0
    selected_epoch: int | None = None   # train.select_epochs: the epoch whose weights the run keeps
    selected_psnr: float | None = None
    compiled: bool = False
    native: bool = False       # the native fetch and MLP step were used
    optimizer: object = None


def prefetched(make, count: int, depth: int = 2):
    """Yield make() `count` times, each made on a worker thread while the caller works on the
    one before (the batch's gathers and direction maps overlap the native step, which releases
    the GIL): the second core's share of a step. make() runs in order on one thread, so the
    batches are those of a plain loop, byte for byte."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def work():
        try:
            for _ in range(count):
                if stop.is_set():
                    return
                q.put(("ok", make()))
        except BaseException as e:      # handed to the consumer, raised there
            q.put(("error", e))

    t = threading.Thread(target=work, name="batches", daemon=True)
    t.start()
    try:
        for _ in range(count):
            kind, value = q.get()
            if kind == "error":
                raise value
            yield value
    finally:
        stop.set()
        while t.is_alive():             # unblock a worker waiting on a full queue
            try:
                q.get_nowait()
            except queue.Empty:
                t.join(0.01)


def grads_finite(params) -> bool:
    for p in params:
        if p.grad is not None and not bool(torch.isfinite(p.grad).all()):
            return False
    return True


@torch.no_grad()
def predict_space(model: TriplePlaneModel, uv, hs, ds, mode: str, chunk: int = 1 << 16) -> np.ndarray:
    """Network output (training space) for numpy inputs, in chunks, model in eval mode; the
    features are the emulator's (gather sampler) whichever loop trained the model."""
    was = model.training
    model.eval()
    out = []
    try:
        for a in range(0, len(uv), chunk):
            b = a + chunk
            out.append(model(torch.from_numpy(np.ascontiguousarray(uv[a:b])),
                             torch.from_numpy(np.ascontiguousarray(hs[a:b])),
                             torch.from_numpy(np.ascontiguousarray(ds[a:b])), mode=mode,
                             sampler="gather").numpy())
    finally:
        model.train(was)
    return np.concatenate(out, axis=0) if out else np.zeros((0, 3), np.float32)


def eval_psnr(model: TriplePlaneModel, held: EvalSet, output_space: str,
              mode: str = "brevitas") -> float:
    """Mean over the set's pairs of the display-transform PSNR (docs/benchmarks.md)."""
    y = predict_space(model, held.uv, held.hs, held.ds, mode)
    pred = decode(y, output_space).reshape(held.images.shape)
    vals = [psnr(display(held.images[k]), display(pred[k])) for k in range(held.k)]
    return float(np.mean(vals))


def _load_checkpoint(path: Path, resume_key: dict, log):
    """The newest checkpoint that is intact and of this run; a damaged one (checksum) falls
    back to the one before it (CHECKPOINT_PREV), then to epoch 0, with one line each."""
    if not path.is_file():
        return None
    try:
        ck = load_torch_checked(path)
    except DamagedFile as e:
        prev = path.with_name(CHECKPOINT_PREV)
        if prev.is_file() and path.name != CHECKPOINT_PREV:
            log.warning(f"{e}; resuming from the one before it, {prev.name}")
            return _load_checkpoint(prev, resume_key, log)
        log.warning(f"{e}; starting from epoch 0")
        return None
    except Exception as e:  # truncated or foreign file: start over, say so
        log.warning(f"{path}: unreadable checkpoint ({type(e).__name__}: {e}); starting from epoch 0")
        return None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        log.warning(f"{path}: not a training checkpoint; starting from epoch 0")
        return None
    if ck.get("resume_key") != resume_key:
        log.info(f"{path}: checkpoint is of another config or dataset; starting from epoch 0")
        return None
    return ck


def write_log_csv(path: Path, rows: list) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=LOG_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r[k]) for k in LOG_COLUMNS})
    with atomic_write(path, "wb") as f:
        f.write(buf.getvalue().encode("utf-8"))


def train(dataset, tc, output_space: str, out: Path | None = None, resume_key: dict | None = None,
          loop: str | None = None, stop_after_epochs: int | None = None,
          time_budget_s: float | None = None, log_name: str = "train") -> TrainResult:
    """Train a model on `dataset` with the train config `tc`. With `out`, write a checkpoint
    after every epoch and the CSV log, and resume from a checkpoint whose resume_key matches.
    loop: 'fused' (fast path) or 'brevitas' (Brevitas modules as they are); default tc.loop.
    stop_after_epochs / time_budget_s end the run early (tests, benchmarks)."""
    log = get_logger(log_name)
    # torch's own ops stay on one thread: on 2 shared cores its OpenMP barriers stall when
    # another process holds a core (measured 4x slower); the native step splits its batch.
    torch.set_num_threads(1)
    NATIVE.threads = int(tc.threads)
    loop = loop or getattr(tc, "loop", "fused")
    if loop not in LOOPS:
        raise TrainingError(f"train.loop: {loop!r} is not one of {', '.join(LOOPS)}")
    mode = "fp32" if tc.quant == "none" else loop
    # train.qat_start: an int8 model's first epochs train its float network (mode fp32: nothing
    # rounded or clamped, the activation quantizers not called, so their statistics phase starts
    # with the first quantization-aware epoch, on the pretrained network's activations).
    qat_start = qat_start_epoch(tc)
    loss_space = LOSS_SPACES[(tc.loss, output_space)]
    samples = TrainSamples(dataset, output_space, loss_space, tc.interp, tc.mirror_share,
                           tc.interp_cosine, tc.edge_share, tc.interp_within_ring)
    held = EvalSet(dataset, "validation", tc.eval_pairs)
    steps = max(1, math.ceil(tc.samples_per_epoch / tc.batch_size))
    resume_key = dict(resume_key or {})
    ck_path = Path(out) / CHECKPOINT if out is not None else None
    ck = _load_checkpoint(ck_path, resume_key, log) if ck_path is not None else None
    model, opt = setup_training(dataset, tc, mode, log, ck)
    params = [p for g in opt.param_groups for p in g["params"]]
    ema = WeightAverage(params, tc.ema) if tc.ema > 0 else None
    select = Selection(params, tc.epochs, tc.select_epochs)
    res = TrainResult(model=model, compiled=FUSED.compiled and mode == "fused",
                      native=NATIVE.lib is not None and mode in ("fused", "fp32"))
    start_epoch, wall, bad_run = 0, 0.0, 0
    if ck is not None:
        start_epoch, wall = int(ck["epoch"]), float(ck["wall_s"])
        res.log, res.samples, res.bad_steps = list(ck["log"]), int(ck["samples"]), int(ck["bad_steps"])
        bad_run = int(ck["bad_run"])
        if ema is not None:
            ema.load(ck.get("ema"))
        select.load(ck.get("selection"))
        res.resumed_from = start_epoch
        log.info(f"resuming from {ck_path} after epoch {start_epoch}")
    end_epoch = tc.epochs if stop_after_epochs is None else min(tc.epochs, stop_after_epochs)
    model.train()
    # One bar for the whole run (its time left covers every epoch), the epoch in its postfix.
    bar = progress(total=tc.epochs * steps, initial=start_epoch * steps, desc="train",
                   unit="step", name="train")
    t_run = time.perf_counter()
    for epoch in range(start_epoch, end_epoch):
        model.float_phase = epoch < qat_start
        if ema is not None and epoch in (qat_start, period_start(epoch, tc.restart_first, tc.restart_mult)):
            ema.reset()
        epoch_mode = "fp32" if model.float_phase else mode
        # A candidate of the selection: an epoch of the window whose weights an export would ship,
        # quantization-aware with scales learned before it began (Brevitas sets the learned scale
        # from its statistics at the first step after the phase: an epoch that ends the phase
        # would be evaluated with the statistics, and shipped with the scale).
        candidate = select.wants(epoch) and (tc.quant == "none" or (not model.float_phase
                                                                     and model.scales_learned()))
        gen = torch.Generator().manual_seed(epoch_seed(tc.seed, epoch))
        t0 = time.perf_counter()
        loss_sum, loss_n = 0.0, 0
        lr = tc.lr_max
        batches = prefetched(lambda: samples.batch(gen, tc.batch_size), steps)
        for step in _counted(range(steps), bar):
            lr = schedule_lr(tc, epoch + step / steps, qat_start)
            for g in opt.param_groups:
                g["lr"] = lr * g.get("lr_scale", 1.0)
            uv, hs, ds, target = next(batches)
            qstate = quantizer_state(model)
            loss = model.l1_loss(uv, hs, ds, target, mode=epoch_mode, loss_space=loss_space)
            opt.zero_grad(set_to_none=True)
            ok = bool(torch.isfinite(loss))
            if ok:
                loss.backward()
                ok = grads_finite(params)
            if not ok:
                # Skip: no update, and undo what the statistics phase took from this batch.
                opt.zero_grad(set_to_none=True)
                restore_quantizer_state(model, qstate)
                res.bad_steps += 1
                bad_run += 1
                if bad_run >= tc.max_bad_steps:
                    raise TrainingError(
                        f"{bad_run} consecutive training steps had a non-finite loss or gradient "
                        f"(epoch {epoch + 1}, step {step + 1}, lr {lr:.3g}); stopping. Check the "
                        f"dataset for inf/NaN values or lower train.lr_max")
                continue
            bad_run = 0
            opt.step()
            # The average starts once the scales no longer read the batch (statistics phase).
            if ema is not None and (ema.avg is not None or model.float_phase or tc.quant == "none"
                                    or model.scales_learned()):
                ema.update()
            loss_sum += float(loss.detach())
            loss_n += 1
            res.samples += tc.batch_size
            if step % 8 == 0:
                el = time.perf_counter() - t0
                bar.set_postfix_str(f"epoch {epoch + 1}/{tc.epochs}, loss "
                                    f"{loss_sum / max(loss_n, 1):.4g}, "
                                    f"{(step + 1) * tc.batch_size / max(el, 1e-9) / 1e3:.0f} k samples/s")
        wall += time.perf_counter() - t0
        last = epoch + 1 == tc.epochs or epoch + 1 == end_epoch
        psnr = None
        if (epoch + 1) % tc.eval_every == 0 or last or candidate:
            if ema is not None:
                ema.swap()
            psnr = eval_psnr(model, held, output_space, "fp32" if model.float_phase else "brevitas")
            if candidate:
                select.offer(epoch, psnr)
            if ema is not None:
                ema.swap()
        row = {"epoch": epoch + 1, "samples": res.samples, "wall_s": round(wall, 3),
               "loss": float(loss_sum / loss_n) if loss_n else float("nan"),
               "lr": lr,  # of the epoch's last step
               "val_psnr": None if psnr is None else round(psnr, 4), "bad_steps": res.bad_steps}
        res.log.append(row)
        left = (end_epoch - epoch - 1) * (time.perf_counter() - t_run) / (epoch + 1 - start_epoch)
        log.info(f"epoch {epoch + 1}/{tc.epochs}: loss {row['loss']:.5g}, "
                 f"{steps * tc.batch_size / max(time.perf_counter() - t0, 1e-9) / 1e3:.0f} k samples/s"
                 + (f", validation PSNR {psnr:.2f} dB" if psnr is not None else "")
                 + (f", about {duration_text(left)} left" if epoch + 1 < end_epoch and left >= 1 else ""))
        if out is not None:
            write_log_csv(Path(out) / LOG_FILE, res.log)
            if ck_path.is_file():   # kept: resumed from if the new one is ever found damaged
                os.replace(ck_path, ck_path.with_name(CHECKPOINT_PREV))
            save_torch_atomic(ck_path, {
                "format": CHECKPOINT_FORMAT, "resume_key": resume_key, "epoch": epoch + 1,
                "model": model.state_dict(), "quantizers": quantizer_state(model),
                "optimizer": opt.state_dict(), "wall_s": wall, "log": res.log,
                "samples": res.samples, "bad_steps": res.bad_steps, "bad_run": bad_run,
                "ema": None if ema is None else ema.state(), "selection": select.state()})
        if time_budget_s is not None and wall >= time_budget_s:
            break
    bar.close()
    if select.restore():    # the best of the last epochs (train.select_epochs)
        res.selected_epoch, res.selected_psnr = select.epoch, select.psnr
        log.info(f"kept the weights of epoch {select.epoch} of the last {select.k} "
                 f"(validation PSNR {select.psnr:.2f} dB)")
    elif ema is not None:
        ema.swap()      # the run's weights are the average (train.ema)
    model.float_phase = False
    res.wall_s = wall
    res.optimizer = opt
    return res


def _counted(steps, bar):
    """The steps, each counted on the bar once it is done (a skipped step too)."""
    for step in steps:
        yield step
        bar.update(1)
