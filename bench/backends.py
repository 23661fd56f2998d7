"""The backends compared by the benchmark, behind one call: predict(uv, wo, wi) -> linear RGB
[N,3] float32, and predict_net(uv, h2, d2) from the network's own inputs (the concentric-square
coordinates of the half and difference vectors: the kernel's work, without the direction
mapping). A registry keyed by name keeps the CLI, the JSON and the tables in step."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from pipeline import reference as ref
from pipeline.reference import network_inputs, texel_uv

# Order of the rows in every table and plot.
BACKENDS = ("fp32", "fake_quant", "emulator_fp32", "emulator_half", "cuda")
SLOW = ("fp32", "fake_quant")   # torch simulations of the model, timed on fewer samples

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


# ---------------------------------------------------------------------------------------------
# The trained Brevitas model as a backend (fake quantization, or its fp32 network)
# ---------------------------------------------------------------------------------------------

class TrainedModel:
    """A trained model for prediction: .predict(uv, wo, wi, mode) -> linear RGB; .brevitas_model
    (the nn.Module, for ONNX/QCDQ export); .quant_trace(features) (Brevitas's integers)."""

    def __init__(self, model, meta: dict):
        self.brevitas_model = model
        self.meta = meta
        self.lift = meta["lift"]
        self.output_space = meta["output_space"]

    def features(self, uv, hs, ds) -> np.ndarray:
        """[N,24] float32 features [H, U, D], interpolated in the emulator's order."""
        pu, ph, pd = self.brevitas_model.planes_numpy()
        return ref.features({"u": pu, "h": ph, "d": pd}, uv, hs, ds)

    @torch.no_grad()
    def mlp_space(self, features: np.ndarray, mode: str = "fake_quant", chunk: int = 1 << 16) -> np.ndarray:
        """Network output in training space (linear, log1p or sqrt) for [N,24] features."""
        if mode not in ("fake_quant", "fp32"):
            raise ValueError(f"predict mode {mode!r} is not one of fake_quant, fp32")
        m = self.brevitas_model
        m.eval()
        mlp_mode = "brevitas" if mode == "fake_quant" else "fp32"
        f = np.asarray(features, np.float32).reshape(-1, m.sizes[0])
        f = np.where(np.isfinite(f), f, np.float32(0))
        out = [m.mlp(torch.from_numpy(np.ascontiguousarray(f[a:a + chunk])), mlp_mode).numpy()
               for a in range(0, len(f), chunk)]
        return np.concatenate(out, axis=0) if out else np.zeros((0, 3), np.float32)

    def predict(self, uv, wo, wi, mode: str = "fake_quant") -> np.ndarray:
        """Linear RGB float32 [N,3] at texel coords uv [N,2] for view wo and light wi [N,3].
        mode 'fake_quant': Brevitas int8 fake quantization; 'fp32': the same trained weights
        with the quantizers' rounding disabled (their clamps kept: TriplePlaneModel.mlp)."""
        uv = np.asarray(uv, np.float32).reshape(-1, 2)
        wo = np.broadcast_to(np.asarray(wo, np.float32), (len(uv), 3))
        wi = np.broadcast_to(np.asarray(wi, np.float32), (len(uv), 3))
        hs, ds = ref.network_inputs(wo, wi, self.lift)
        y = self.mlp_space(self.features(uv, hs, ds), mode)
        return ref.decode(y, self.output_space)

    @torch.no_grad()
    def quant_trace(self, features) -> dict:
        """Brevitas's integers per layer for [N,24] features: q[l] int8 [N, in_l] (input of
        layer l as Brevitas quantized it; int16 for a wide output-layer input), acc[l] int32 [N, out_l] (its float accumulation
        divided by s_in·s_w[o] and rounded), s_in float32 [L], s_w float32 [out_l] per layer
        (each output row's), and rgb (training space)."""
        from train.model import row_scales

        m = self.brevitas_model
        if m.quant != "int8":
            raise ValueError("quant_trace: model was trained with train.quant=none")
        m.eval()
        f = np.asarray(features, np.float32).reshape(-1, m.sizes[0])
        x = torch.from_numpy(np.where(np.isfinite(f), f, np.float32(0)))
        qs, accs, s_in, s_w = [], [], [], []
        for ident, lin in zip(m.idents, m.linears):
            qt = ident.act_quant(x)
            qw = lin.quant_weight()
            qs.append(qt.int().to(torch.int8 if qt.bit_width <= 8 else torch.int16).numpy())
            y = F.linear(qt.value, qw.value)
            scale = qt.scale.reshape(()) * qw.scale.reshape(-1)    # [1] or [out]: row o's
            accs.append(torch.round(y / scale).to(torch.int32).numpy())
            s_in.append(float(qt.scale.reshape(())))
            s_w.append(row_scales(qw.scale, lin.out_features))
            x = torch.relu(y)
        return {"q": qs, "acc": accs, "s_in": np.array(s_in, np.float32), "s_w": s_w, "rgb": x.numpy()}


def load_trained(train_folder) -> TrainedModel:
    """The model a train stage left in `train_folder` (its model.pt)."""
    from train.model import MODEL_FILE, load_model_file

    model, meta = load_model_file(Path(train_folder) / MODEL_FILE)
    return TrainedModel(model, meta)


def model_backend(train_dir: Path, mode: str, name: str) -> Backend:
    model = load_trained(train_dir)

    def predict(uv, wo, wi):
        return np.asarray(model.predict(uv, wo, wi, mode=mode), dtype=np.float32)

    def predict_net(uv, h2, d2):
        y = model.mlp_space(model.features(uv, h2, d2), mode)
        return np.asarray(ref.decode(y, model.output_space), dtype=np.float32)

    return Backend(name, LABELS[name], predict, predict_net=predict_net)


def _emulator_backend(export_dir: Path, dequant: str, name: str, impl: str) -> Backend:
    from infer_cuda import emulator

    em = emulator.load(export_dir, impl=impl)

    def predict(uv, wo, wi):
        # The emulator takes (uv, wi, wo): light first, as the kernel's argument order.
        return np.asarray(em.evaluate(uv, wo, wi, dequant=dequant), dtype=np.float32)

    def predict_net(uv, h2, d2):
        return np.asarray(em.infer(uv, h2, d2, dequant=dequant), dtype=np.float32)

    return Backend(name, LABELS[name], predict, predict_net=predict_net)


def _cuda_backend(export_dir: Path, dequant: str, packing: str = "fp32") -> Backend:
    """The dp4a kernel through infer_cuda's host program, its inputs packed in `packing`
    (infer.packing; fp32 gives the emulator's inputs exactly, fp16 and unorm16 round them, and
    the quality includes that rounding). Its time is the program's own CUDA-event median of one
    launch (inputs resident on the GPU), not the process round trip."""
    from infer_cuda import kernel

    if not kernel.gpu_available():
        return Backend("cuda", LABELS["cuda"], None, skip="no GPU on this machine")
    from infer_cuda import emulator

    em = emulator.load(export_dir, impl="numpy")  # only for the direction -> square mapping

    def predict_net(uv, h2, d2):
        out, _ = kernel.run_kernel(export_dir, kernel.pack_inputs(uv, h2, d2, packing), dequant=dequant,
                                   repeats=1, warmup=0)
        return np.asarray(out, dtype=np.float32)

    def predict(uv, wo, wi):
        h2, d2 = network_inputs(wo, wi, em.lift)
        return predict_net(uv, h2, d2)

    def timed_net(uv, h2, d2, warmup: int, repeats: int) -> dict:
        _, info = kernel.run_kernel(export_dir, kernel.pack_inputs(uv, h2, d2, packing), dequant=dequant,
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
                  dequant_cuda: str = "fp32", packing: str = "fp32") -> list[Backend]:
    """All backends in table order; the CUDA one carries a skip reason where no GPU is present."""
    return [
        model_backend(train_dir, "fp32", "fp32"),
        model_backend(train_dir, "fake_quant", "fake_quant"),
        _emulator_backend(export_dir, "fp32", "emulator_fp32", impl),
        _emulator_backend(export_dir, "half", "emulator_half", impl),
        _cuda_backend(export_dir, dequant_cuda, packing),
    ]


def heldout_samples(resolution: int, wo: np.ndarray, wi: np.ndarray):
    """Per-sample inputs of the held-out images [K,R,R,3]: sample index k·R² + y·R + x has
    uv = texel_uv(R)[y·R + x] and the pair's wo, wi. Returns float32 (uv, wo, wi) [K·R²,·]."""
    r = int(resolution)
    uv_img = texel_uv(r)
    k = np.asarray(wo).shape[0]
    uv = np.tile(uv_img, (k, 1))
    wo_s = np.repeat(np.asarray(wo, dtype=np.float32), r * r, axis=0)
    wi_s = np.repeat(np.asarray(wi, dtype=np.float32), r * r, axis=0)
    return uv, wo_s, wi_s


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
