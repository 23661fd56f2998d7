"""The quantized triple-plane model of docs/model.md: U/H/D feature planes sampled bilinearly, then a
24→32→32→32→3 bias-free ReLU MLP with Brevitas int8 QAT (or the same network in plain fp32)."""
from __future__ import annotations

import hashlib
import io
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from brevitas.nn import QuantIdentity, QuantLinear
from brevitas.quant import Int8ActPerTensorFloat, Int8WeightPerChannelFloat, Int8WeightPerTensorFloat
from pipeline.config import QUANTS
from pipeline.io import atomic_write
from pipeline.reference import INPUT_BITS, OUTPUT_INPUT_BITS, WEIGHT_SCALES, layer_sizes, qmax_of

from .fastpath import (FUSED, NATIVE, QMAX, FastAbsPercentile, Precomputed,  # noqa: F401
                       fake_quant, layer_qmaxes, loss_map, loss_of, native_layer_forward, native_mlp_available,
                       native_mlp_l1_raw, propagate_row, quant_mlp, quant_mlp_l1, sample_planes)


class Int8NarrowActPerTensorFloat(Int8ActPerTensorFloat):
    """Per-tensor symmetric signed int8 activation quantizer with narrow range [-127, 127].
    Brevitas's Int8ActPerTensorFloat is full range [-128, 127]; the kernel clamps to ±127.
    Scale: learned fp parameter initialised from the 99.999th percentile of |x| over the
    first 300 training steps (Brevitas's collect_stats_steps)."""
    narrow_range = True


def narrow_act_quant(bits: int):
    """The activation quantizer of a `bits`-bit layer input: Int8NarrowActPerTensorFloat, or the
    same with a wider integer (the output layer's input, train.output_input_bits): narrow range
    [-(2^(bits-1)-1), 2^(bits-1)-1], the scale initialised from the same percentile over that
    many steps."""
    if bits == INPUT_BITS:
        return Int8NarrowActPerTensorFloat
    return type(f"Int{bits}NarrowActPerTensorFloat", (Int8NarrowActPerTensorFloat,), {"bit_width": int(bits)})


class Int8NarrowWeightPerTensorFloat(Int8WeightPerTensorFloat):
    """Per-tensor symmetric signed int8 weights, narrow range, scale = max|w| / 127 (stated
    explicitly although it is Brevitas's default)."""
    narrow_range = True


class Int8NarrowWeightPerChannelFloat(Int8WeightPerChannelFloat):
    """Per-output-row symmetric signed int8 weights, narrow range: row j's scale is
    max_i |w_ji| / 127 (train.weight_scale=row)."""
    narrow_range = True


WEIGHT_QUANTS = {"tensor": Int8NarrowWeightPerTensorFloat, "row": Int8NarrowWeightPerChannelFloat}


# --------------------------------------------------------------------------------------------
# Bilinear plane sampling (docs/model.md): texel centres at (i+0.5)/N, U wraps, H and D clamp.
# Prediction uses pipeline.reference.fetch_bilinear (the kernel's order of operations). Training
# uses F.grid_sample on a plane padded by one texel (wrapped for U, edge for H/D): the same
# bilinear blend (to float rounding) with a fused forward/backward kernel.
# --------------------------------------------------------------------------------------------

def _pad_plane(plane: torch.Tensor, wrap: bool) -> torch.Tensor:
    """[C,N,N] -> [1,C,N+2,N+2] with a one-texel border (wrapped or replicated)."""
    p = plane.unsqueeze(0)
    if wrap:
        return F.pad(p, (1, 1, 1, 1), mode="circular")
    return F.pad(p, (1, 1, 1, 1), mode="replicate")


def sample_plane(plane: torch.Tensor, coords: torch.Tensor, wrap: bool) -> torch.Tensor:
    """plane [C,N,N] (row = second coordinate), coords [B,2] in [0,1] (x = first) -> [B,C]."""
    n = plane.shape[-1]
    padded = _pad_plane(plane, wrap)
    # Texel i of the plane is index i+1 of the padded one; with align_corners=True index k sits
    # at normalized -1 + 2k/(N+1). x·N − 0.5 + 1 is the padded index of coordinate x.
    # U wraps: bring the coordinate into [0,1) first so the one-texel border suffices.
    c = coords - torch.floor(coords) if wrap else coords
    g = (c * n + 0.5) * (2.0 / (n + 1)) - 1.0
    out = F.grid_sample(padded, g.view(1, 1, -1, 2), mode="bilinear", padding_mode="border",
                        align_corners=True)
    return out.view(plane.shape[0], -1).t()


def row_scales(scale: torch.Tensor, n_out: int) -> np.ndarray:
    """float32 [n_out]: each output row's weight scale, from a Brevitas weight scale of one
    element (the layer's, weight_scale 'tensor', repeated) or n_out (weight_scale 'row')."""
    return np.broadcast_to(scale.detach().reshape(-1).numpy().astype(np.float32), (n_out,)).copy()


def act_tensor_quant(ident: QuantIdentity):
    return ident.act_quant.fused_activation_quant_proxy.tensor_quant


def act_scale(ident: QuantIdentity, x: torch.Tensor) -> torch.Tensor:
    """The scale Brevitas's activation quantizer uses for x (same call its forward makes, so the
    statistics phase, the 300-step counter and the learned parameter all advance as in Brevitas)."""
    tq = act_tensor_quant(ident)
    bit_width = tq.msb_clamp_bit_width_impl()
    threshold = tq.int_scaling_impl(bit_width)
    return tq.scaling_impl(x, threshold)


# --------------------------------------------------------------------------------------------
# The network
# --------------------------------------------------------------------------------------------

class TriplePlaneModel(nn.Module):
    """Feature planes U [C,R,R], H and D [C,N,N] + MLP 3C→hidden→hidden→hidden→3.
    quant='int8': QuantIdentity (narrow int8; the output layer's of output_input_bits bits)
    before each QuantLinear (narrow int8 weights, no bias; one scale per layer or, weight_scale
    'row', per output row); quant='none': the same layers as
    plain nn.Linear in fp32."""

    def __init__(self, resolution: int, hd_resolution: int = 50, channels: int = 8,
                 hidden: int = 32, quant: str = "int8", seed: int = 0, plane_init: float = 0.01,
                 output_input_bits: int = INPUT_BITS, weight_scale: str = "tensor"):
        super().__init__()
        if quant not in QUANTS:
            raise ValueError(f"train.quant: {quant!r} is not one of {', '.join(QUANTS)}")
        if output_input_bits not in OUTPUT_INPUT_BITS:
            raise ValueError(f"train.output_input_bits: {output_input_bits!r} is not one of "
                             f"{', '.join(map(str, OUTPUT_INPUT_BITS))}")
        if weight_scale not in WEIGHT_SCALES:
            raise ValueError(f"train.weight_scale: {weight_scale!r} is not one of {', '.join(WEIGHT_SCALES)}")
        self.quant = quant
        self.weight_scale = weight_scale
        # True while an int8 model trains its float network first (train.qat_start): its 'fp32'
        # mode then clamps nothing, since no activation scale exists yet.
        self.float_phase = False
        self.output_input_bits = int(output_input_bits)
        self.channels = channels
        gen = torch.Generator().manual_seed(int(seed))
        # Small random features break the symmetry between channels; the MLP learns the scale.
        # (train.plane_init: their standard deviation; the saved model keeps the trained values.)
        init = float(plane_init)
        self.plane_u = nn.Parameter(torch.randn(channels, resolution, resolution, generator=gen) * init)
        self.plane_h = nn.Parameter(torch.randn(channels, hd_resolution, hd_resolution, generator=gen) * init)
        self.plane_d = nn.Parameter(torch.randn(channels, hd_resolution, hd_resolution, generator=gen) * init)
        sizes = list(layer_sizes(hidden, channels))
        self.sizes = sizes
        # Each layer input's clamp in steps: 127, the output layer's qmax_of(output_input_bits).
        self.qmaxes = layer_qmaxes(len(sizes) - 1, qmax_of(output_input_bits))
        linears, idents = [], []
        for l, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            if quant == "int8":
                bits = output_input_bits if l == len(sizes) - 2 else INPUT_BITS
                idents.append(QuantIdentity(act_quant=narrow_act_quant(bits),
                                            return_quant_tensor=False))
                lin = QuantLinear(fan_in, fan_out, bias=False,
                                  weight_quant=WEIGHT_QUANTS[weight_scale],
                                  return_quant_tensor=False)
            else:
                idents.append(nn.Identity())
                lin = nn.Linear(fan_in, fan_out, bias=False)
            # Kaiming-uniform for ReLU, drawn from our generator so the seed decides the init.
            bound = math.sqrt(6.0 / fan_in)
            with torch.no_grad():
                w = torch.rand(fan_out, fan_in, generator=gen) * 2 * bound - bound
                if l == len(sizes) - 2:
                    # Output layer: its inputs are ReLU outputs (>= 0) and it has a ReLU too, so
                    # a channel whose weights are mostly negative can start dead (zero gradient
                    # everywhere) and never learn. Flipping the sign of a row that sums
                    # negative keeps the init's magnitudes and avoids that.
                    w = w * torch.where(w.sum(dim=1, keepdim=True) < 0, -1.0, 1.0)
                lin.weight.copy_(w)
            linears.append(lin)
        self.idents = nn.ModuleList(idents)
        self.linears = nn.ModuleList(linears)

    # features ---------------------------------------------------------------------------
    def features(self, uv: torch.Tensor, hs: torch.Tensor, ds: torch.Tensor,
                 sampler: str = "grid") -> torch.Tensor:
        """[B,24] = [H(8), U(8), D(8)] sampled at hs, uv, ds. sampler 'grid': F.grid_sample on
        padded planes (the straightforward way); 'gather': fastpath.sample_planes (the emulator's
        order of operations, gather forward, index_add_ backward)."""
        if sampler == "gather":
            return sample_planes(self.plane_h, self.plane_u, self.plane_d, hs, uv, ds)
        if sampler != "grid":
            raise ValueError(f"sampler {sampler!r} is not one of grid, gather")
        fh = sample_plane(self.plane_h, hs, wrap=False)
        fu = sample_plane(self.plane_u, uv, wrap=True)
        fd = sample_plane(self.plane_d, ds, wrap=False)
        return torch.cat([fh, fu, fd], dim=1)

    def scales_learned(self) -> bool:
        """True when no activation quantizer is in Brevitas's statistics phase any more (eval
        mode, or past collect_stats_steps training steps): the scales no longer read x."""
        for ident in self.idents:
            sc = act_tensor_quant(ident).scaling_impl
            if sc.training and sc.counter < sc.collect_stats_steps:
                return False
        return True

    # MLP ----------------------------------------------------------------------------------
    def mlp(self, f: torch.Tensor, mode: str = "brevitas") -> torch.Tensor:
        """mode: 'brevitas' (Brevitas modules as they are), 'fused' (Brevitas scales, fused
        fake-quant op; one autograd node for the whole MLP once the scales are learned),
        'fp32' (same weights, nothing rounded: once the activation scales are learned each
        layer's input keeps its quantizer's clamp to ±qmax steps, which a QAT network may rely
        on, a unit saturating on purpose; before that, and for quant='none', no clamp)."""
        x = f
        if self.quant == "none" or mode == "fp32":
            clamp = self.quant == "int8" and not self.float_phase and self.scales_learned()
            scales = [act_scale(ident, f) for ident in self.idents] if clamp else None
            for l, lin in enumerate(self.linears):
                if clamp:
                    lim = float(self.qmaxes[l]) * scales[l].reshape(())
                    x = torch.clamp(x, -lim, lim)
                x = torch.relu(F.linear(x, lin.weight))
            return x
        if mode == "brevitas":
            for ident, lin in zip(self.idents, self.linears):
                x = torch.relu(lin(ident(x)))
            return x
        if mode != "fused":
            raise ValueError(f"mlp mode {mode!r} is not one of brevitas, fused, fp32")
        # Brevitas's weight quantizer itself (scale = max|w|/127, round, clamp), called without
        # the proxy and QuantTensor wrapping; 32×32 tensors, cheap.
        weights = [lin.weight_quant.tensor_quant(lin.weight)[0] for lin in self.linears]
        if self.scales_learned():
            # The scales do not depend on x here (Brevitas's learned parameter), so act_scale
            # may be called before the layers run.
            scales = [act_scale(ident, f) for ident in self.idents]
            return quant_mlp(f, scales, weights, self.qmaxes)
        pre = False   # x holds the previous layer's accumulator, ReLU not yet applied
        for ident, w, qmax in zip(self.idents, weights, self.qmaxes):
            sc = act_tensor_quant(ident).scaling_impl
            if pre and (not sc.training or sc.counter >= sc.collect_stats_steps):
                # Learned scale: the quantizer never reads x, so the ReLU fuses into it.
                x = fake_quant(x, act_scale(ident, x), relu=True, qmax=qmax)
            else:
                if pre:
                    x = torch.relu(x)   # statistics phase: Brevitas's percentile reads x
                x = fake_quant(x, act_scale(ident, x), qmax=qmax)
            x = F.linear(x, w)
            pre = True
        return torch.relu(x)

    def l1_loss(self, uv, hs, ds, target, mode: str = "brevitas",
                sampler: str | None = None, loss_space: int = 0) -> torch.Tensor:
        """mean |map(forward(uv, hs, ds, mode, sampler)) - target|, the training loss, with
        `target` already mapped (fastpath.loss_map; loss_space 0 maps nothing). In the fused
        mode with the native library, the MLP, the loss and their gradients are one native
        call (fastpath.quant_mlp_l1; in Brevitas's statistics phase with the scale's gradient
        through the percentile added, see _statistics_phase_l1); otherwise autograd through
        forward()."""
        if sampler is None:
            sampler = "grid" if mode == "brevitas" else "gather"
        if mode == "fused" and self.quant == "int8" and native_mlp_available(self.sizes):
            learned = self.scales_learned()
            if learned or (self._fast_stats_on() and self._native_statistics_ok(target.shape[0])):
                f = self.features(uv, hs, ds, sampler)
                weights = [lin.weight_quant.tensor_quant(lin.weight)[0] for lin in self.linears]
                if not learned:
                    return self._statistics_phase_l1(f, target, weights, loss_space)
                scales = [act_scale(ident, f) for ident in self.idents]
                return quant_mlp_l1(f, target, scales, weights, loss_space, self.qmaxes[-1])
        return loss_of(loss_map(self.forward(uv, hs, ds, mode, sampler), loss_space) - target,
                       loss_space)

    def _fast_stats_on(self) -> bool:
        return all(isinstance(act_tensor_quant(i).scaling_impl.stats.stats_impl, FastAbsPercentile)
                   for i in self.idents)

    def _statistics_phase_l1(self, f: torch.Tensor, target: torch.Tensor, weights,
                             loss_space: int = 0) -> torch.Tensor:
        """The native step during Brevitas's statistics phase. Each layer's scale is Brevitas's:
        its quantizer is called once per step, as in Brevitas, so the statistics buffer and
        counter advance the same, on the statistic of that layer's input, which a native
        forward of the layers below selects (FastAbsPercentile's own selection for the first
        layer). The native step then takes the scales as numbers; what that leaves out is the
        scale's own gradient path: through the percentile it reaches one element of the
        layer's input and from there the layers below, for that one sample. Those are added
        here, top layer first (a lower layer's scale gradient includes what the upper ones sent
        it). The scale parameter's gradient is Brevitas's zero (its stats + 0·value)."""
        wd = [w.detach() for w in weights]
        n_layers = len(self.idents)
        xs, scales, caps = [], [], []
        x, provided = f.detach(), None
        for l, ident in enumerate(self.idents):
            fast = act_tensor_quant(ident).scaling_impl.stats.stats_impl
            fast.capture, fast.provided = True, provided
            try:
                with torch.enable_grad():
                    s = act_scale(ident, x)    # the statistic is provided from l = 1 on
            finally:
                fast.capture, fast.provided = False, None
            leaf, flat = fast.captured
            fast.captured = None
            sd = s.detach().reshape(())
            xs.append(x)
            scales.append(sd)
            caps.append((s, leaf, flat))
            if l + 1 < n_layers:
                m = fast.rank_from_top(x.shape[0] * wd[l].shape[0])
                x, value, index = native_layer_forward(x, float(sd), wd[l], l > 0, m)
                provided = (value, index)
        loss, gf, gw, gs = native_mlp_l1_raw(f, target, scales, wd, loss_space, self.qmaxes[-1])
        for l in reversed(range(n_layers)):
            s, leaf, flat = caps[l]
            d_stat, = torch.autograd.grad(s, leaf, torch.full_like(s, gs[l]))
            row, col = divmod(flat, xs[l].shape[1])
            v = float(xs[l][row, col])
            # d|x|/dx at the chosen element: sign(x) for the first layer's input, and
            # d relu(x)/dx = [x > 0] for the hidden ones (abs and relu have derivative 0 at 0).
            slope = (1.0 if v > 0 else 0.0) if l > 0 else float(np.sign(v))
            if slope == 0.0 or float(d_stat) == 0.0:
                continue
            e = torch.zeros(xs[l].shape[1])
            e[col] = d_stat.reshape(()) * slope
            propagate_row(e, l, row, xs, wd, scales, gw, gs, gf)
        values = [act_tensor_quant(i).scaling_impl.value for i in self.idents]
        zeros = [torch.zeros_like(v) for v in values]
        return Precomputed.apply(loss, (gf, *gw, *zeros), f, *weights, *values)

    def _native_statistics_ok(self, batch: int) -> bool:
        """The native statistic keeps the top m values (m <= 64: batches up to ~190k)."""
        fast = act_tensor_quant(self.idents[1]).scaling_impl.stats.stats_impl
        return fast.rank_from_top(batch * self.sizes[1]) <= 64

    def use_fast_stats(self, enable: bool = True) -> None:
        """Swap the percentile of each activation quantizer's statistics phase for
        FastAbsPercentile (same value) or back to Brevitas's AbsPercentile."""
        if self.quant != "int8":
            return
        for ident in self.idents:
            stats = act_tensor_quant(ident).scaling_impl.stats
            cur = stats.stats_impl
            if enable and not isinstance(cur, FastAbsPercentile):
                if cur.stats_reduce_dim is not None:
                    raise ValueError("use_fast_stats: expected a per-tensor percentile")
                fast = FastAbsPercentile(cur.q)
                object.__setattr__(fast, "brevitas_impl", cur)  # kept outside the module tree
                stats.stats_impl = fast
            elif not enable and isinstance(cur, FastAbsPercentile):
                stats.stats_impl = cur.brevitas_impl

    def forward(self, uv, hs, ds, mode: str = "brevitas", sampler: str | None = None):
        """sampler: default 'grid' for mode 'brevitas' (the straightforward loop end to end),
        'gather' for 'fused' and 'fp32'."""
        if sampler is None:
            sampler = "grid" if mode == "brevitas" else "gather"
        return self.mlp(self.features(uv, hs, ds, sampler), mode)

    # export helpers ------------------------------------------------------------------------
    @torch.no_grad()
    def quant_scales(self):
        """(s_in float32 [L], s_w: per layer float32 [out], each output row's weight scale, the
        layer's one scale repeated for weight_scale 'tensor'), read from the Brevitas quantizers
        in eval mode."""
        if self.quant != "int8":
            raise ValueError("quant_scales: model was trained with train.quant=none")
        was = self.training
        self.eval()
        s_in, s_w = [], []
        for ident, lin in zip(self.idents, self.linears):
            probe = torch.zeros(1, lin.in_features)
            s_in.append(float(act_scale(ident, probe).reshape(())))
            s_w.append(row_scales(lin.quant_weight().scale, lin.out_features))
        self.train(was)
        return np.array(s_in, np.float32), s_w

    @torch.no_grad()
    def int_weights(self):
        """int8 [out,in] per layer from Brevitas's quant_weight()."""
        out = []
        for lin in self.linears:
            qw = lin.quant_weight()
            out.append(qw.int().to(torch.int8).numpy().copy())
        return out

    def planes_numpy(self):
        return (self.plane_u.detach().numpy().astype(np.float32).copy(),
                self.plane_h.detach().numpy().astype(np.float32).copy(),
                self.plane_d.detach().numpy().astype(np.float32).copy())


# --------------------------------------------------------------------------------------------
# Trained model on disk (train/model.pt) and the prediction API used by bench
# --------------------------------------------------------------------------------------------

from .files import MODEL_FILE  # noqa: E402  (re-exported: the name of the model file)
MODEL_FORMAT = "qtp-train-model"
MODEL_VERSION = 1


def quantizer_state(model: TriplePlaneModel) -> list:
    """Brevitas's activation-scale state that its state_dict does not carry faithfully: the
    statistics counter, the running buffer and the raw parameter (during the statistics phase
    state_dict stores the buffer as the value, which would be multiplied in again at step 300)."""
    out = []
    if model.quant != "int8":
        return out
    for ident in model.idents:
        sc = act_tensor_quant(ident).scaling_impl
        out.append({"counter": int(sc.counter), "buffer": sc.buffer.detach().clone(),
                    "value": sc.value.detach().clone()})
    return out


def restore_quantizer_state(model: TriplePlaneModel, state: list) -> None:
    if model.quant != "int8":
        return
    with torch.no_grad():
        for ident, st in zip(model.idents, state):
            sc = act_tensor_quant(ident).scaling_impl
            sc.counter = int(st["counter"])
            sc.buffer.copy_(st["buffer"])
            sc.value.copy_(st["value"])


# Checkpoints and model.pt start with this line and the sha256 (hex) of the torch.save bytes
# after it: a byte flipped anywhere in the file is found before the file is used.
CHECKED_MAGIC = b"QTP-CHECKED-TORCH 1\n"


class DamagedFile(ValueError):
    """A checked torch file whose bytes no longer match their checksum."""


def save_torch_atomic(path: Path, payload: dict) -> None:
    """torch.save into a temporary file behind a checksum header, then rename (checkpoints
    and model.pt)."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    data = buf.getvalue()
    with atomic_write(path, "wb") as f:
        f.write(CHECKED_MAGIC + hashlib.sha256(data).hexdigest().encode() + b"\n" + data)


def load_torch_checked(path) -> object:
    """What save_torch_atomic wrote, once its checksum matches (DamagedFile otherwise). A file
    from before the header (plain torch.save) is read as it is."""
    raw = Path(path).read_bytes()
    data = raw
    if raw.startswith(CHECKED_MAGIC):
        head = len(CHECKED_MAGIC)
        digest, sep, data = raw[head:head + 64], raw[head + 64:head + 65], raw[head + 65:]
        if sep != b"\n" or hashlib.sha256(data).hexdigest().encode() != digest:
            raise DamagedFile(f"{path}: checksum mismatch, the file was damaged after it was written")
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)


def save_trained(path, model: TriplePlaneModel, meta: dict) -> None:
    """model.pt: architecture, Brevitas state and meta (lift, output_space, hashes)."""
    payload = {"format": MODEL_FORMAT, "version": MODEL_VERSION,
               "arch": {"resolution": int(model.plane_u.shape[-1]),
                        "hd_resolution": int(model.plane_h.shape[-1]),
                        "channels": model.channels, "hidden": model.sizes[1], "quant": model.quant,
                        "output_input_bits": model.output_input_bits,
                        "weight_scale": model.weight_scale},
               "state_dict": model.state_dict(), "quantizers": quantizer_state(model),
               "meta": dict(meta)}
    save_torch_atomic(path, payload)


def load_model_file(path) -> tuple[TriplePlaneModel, dict]:
    """(model in eval mode, meta) from a model.pt; names the file on any problem."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: trained model missing (run `python -m train`)")
    try:
        payload = load_torch_checked(path)
    except DamagedFile as e:
        raise ValueError(f"{e}; train again (make train FORCE=1)") from None
    except Exception as e:
        raise ValueError(f"{path}: unreadable model file ({type(e).__name__}: {e})") from None
    if not isinstance(payload, dict) or payload.get("format") != MODEL_FORMAT or \
            payload.get("version") != MODEL_VERSION:
        raise ValueError(f"{path}: not a {MODEL_FORMAT} version {MODEL_VERSION} file")
    a = payload["arch"]
    model = TriplePlaneModel(a["resolution"], a["hd_resolution"], a["channels"], a["hidden"],
                             a["quant"], seed=0,
                             output_input_bits=a.get("output_input_bits", INPUT_BITS),
                             weight_scale=a.get("weight_scale", "tensor"))
    model.load_state_dict(payload["state_dict"])
    restore_quantizer_state(model, payload["quantizers"])
    model.eval()
    return model, dict(payload["meta"])


