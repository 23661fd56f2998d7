"""The backends compared by the benchmark, behind one call: predict(uv, wo, wi) -> linear RGB
[N,3] float32, and predict_net(uv, h2, d2) from the network's own inputs (the concentric-square
coordinates of the half and difference vectors: the kernel's work, without the direction
mapping). A registry keyed by name keeps the CLI, the JSON and the tables in step."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

# Order of the rows in every table and plot.
BACKENDS = ("fp32", "fake_quant", "emulator_fp32", "emulator_half", "cuda")

LABELS = {
    "fp32": "fp32 model (quantizers bypassed)",
    "fake_quant": "Brevitas fake-quant",
    "emulator_fp32": "integer emulator, fp32 dequant",
    "emulator_half": "integer emulator, half dequant",
    "cuda": "CUDA dp4a kernel (fp16 inputs)",
}


@dataclass
class Backend:
    """One way of evaluating the trained material; `skip` says why it cannot run here."""
    name: str
    label: str
    predict: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None
    skip: str = ""
    predict_net: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None
    # A backend that times itself (the CUDA program with CUDA events): (uv, h2, d2, warmup,
    # repeats) -> timing dict of predict_net's work; None: bench times it with perf_counter.
    timed_net: Callable | None = None


def gpu_present() -> bool:
    """True when nvidia-smi lists a GPU (the machine this was written on has none)."""
    from infer_cuda.kernel import gpu_available

    return gpu_available()


def _model_backend(train_dir: Path, mode: str, name: str) -> Backend:
    from train.model import load_trained
    from train.trainer import decode_output

    model = load_trained(train_dir)

    def predict(uv, wo, wi):
        return np.asarray(model.predict(uv, wo, wi, mode=mode), dtype=np.float32)

    def predict_net(uv, h2, d2):
        y = model.mlp_space(model.features(uv, h2, d2), mode)
        return np.asarray(decode_output(y, model.output_space), dtype=np.float32)

    return Backend(name, LABELS[name], predict, predict_net=predict_net)


def _emulator_backend(export_dir: Path, dequant: str, name: str, impl: str) -> Backend:
    from infer_cuda import emulator

    em = emulator.load(export_dir, impl=impl)

    def predict(uv, wo, wi):
        # The emulator takes (uv, wi, wo): light first, as the kernel's argument order.
        return np.asarray(em.evaluate(uv, wi, wo, dequant=dequant), dtype=np.float32)

    def predict_net(uv, h2, d2):
        return np.asarray(em.infer(uv, h2, d2, dequant=dequant), dtype=np.float32)

    return Backend(name, LABELS[name], predict, predict_net=predict_net)


def _cuda_backend(export_dir: Path, dequant: str) -> Backend:
    """The dp4a kernel through infer_cuda's host program. Its inputs are packed to fp16 (the
    kernel's input format), so its quality includes that rounding. Its time is the program's own
    CUDA-event median of one launch (inputs resident on the GPU), not the process round trip."""
    from infer_cuda import kernel

    if not kernel.gpu_available():
        return Backend("cuda", LABELS["cuda"], None, skip="no GPU on this machine")
    from infer_cuda import emulator

    em = emulator.load(export_dir, impl="numpy")  # only for the direction -> square mapping

    def predict_net(uv, h2, d2):
        out, _ = kernel.run_kernel(export_dir, kernel.pack_inputs(uv, h2, d2), dequant=dequant,
                                   repeats=1, warmup=0)
        return np.asarray(out, dtype=np.float32)

    def predict(uv, wo, wi):
        h2, d2 = em.squares(wi, wo)
        return predict_net(uv, h2, d2)

    def timed_net(uv, h2, d2, warmup: int, repeats: int) -> dict:
        _, info = kernel.run_kernel(export_dir, kernel.pack_inputs(uv, h2, d2), dequant=dequant,
                                    repeats=repeats, warmup=warmup,
                                    frames="1920x1080,3840x2160")
        median = float(info["input_kernel_ms_median"]) / 1e3
        n = uv.shape[0]
        return {"repeat_s": [], "median_s": median, "samples": n,
                "s_per_million": median * 1e6 / n, "device": info.get("device"),
                "source": "CUDA events in qtp_infer: median of one launch, inputs on the GPU",
                "frames": info.get("frames", [])}

    return Backend("cuda", LABELS["cuda"], predict, predict_net=predict_net, timed_net=timed_net)


def make_backends(train_dir: Path, export_dir: Path, impl: str = "compiled",
                  dequant_cuda: str = "fp32") -> list[Backend]:
    """All backends in table order; the CUDA one carries a skip reason where no GPU is present."""
    return [
        _model_backend(train_dir, "fp32", "fp32"),
        _model_backend(train_dir, "fake_quant", "fake_quant"),
        _emulator_backend(export_dir, "fp32", "emulator_fp32", impl),
        _emulator_backend(export_dir, "half", "emulator_half", impl),
        _cuda_backend(export_dir, dequant_cuda),
    ]


def heldout_samples(resolution: int, wo: np.ndarray, wi: np.ndarray):
    """Per-sample inputs of the held-out images [K,R,R,3]: sample index k·R² + y·R + x has
    uv = ((x+.5)/R, (y+.5)/R) and the pair's wo, wi. Returns float32 (uv, wo, wi) [K·R²,·]."""
    r = int(resolution)
    c = (np.arange(r, dtype=np.float64) + 0.5) / r
    u, v = np.meshgrid(c, c, indexing="xy")  # u varies along x (columns), v along y (rows)
    uv_img = np.stack([u, v], axis=-1).reshape(r * r, 2).astype(np.float32)
    k = np.asarray(wo).shape[0]
    uv = np.tile(uv_img, (k, 1))
    wo_s = np.repeat(np.asarray(wo, dtype=np.float32), r * r, axis=0)
    wi_s = np.repeat(np.asarray(wi, dtype=np.float32), r * r, axis=0)
    return uv, wo_s, wi_s


def network_inputs(lift: str, wo, wi):
    """(h2, d2) float32: concentric-square coordinates of the Rusinkiewicz h and d (DESIGN §2)."""
    from pipeline.directions import half_diff, hemisphere_to_square

    h, d = half_diff(np.asarray(wi, np.float32), np.asarray(wo, np.float32))
    return (hemisphere_to_square(h, lift).astype(np.float32),
            hemisphere_to_square(d, lift).astype(np.float32))


def predict_chunked(backend: Backend, uv, wo, wi, chunk: int = 1 << 18, net: bool = False):
    """Evaluate in fixed chunks (the same for every backend) to bound memory; net=True calls
    predict_net with (uv, h2, d2) in place of (uv, wo, wi)."""
    fn = backend.predict_net if net else backend.predict
    n = uv.shape[0]
    out = np.empty((n, 3), dtype=np.float32)
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        p = fn(uv[a:b], wo[a:b], wi[a:b])
        if p.shape != (b - a, 3):
            raise ValueError(f"backend {backend.name}: predict returned shape {p.shape}, "
                             f"expected {(b - a, 3)}")
        out[a:b] = p
    return out
