"""The fast training path of train/ (train.loop: fused), every piece checked against the
straightforward one in tests/test_train_model.py:
  - fake_quant: Brevitas's activation fake quantization as one fused op (torch.compile'd);
  - FastAbsPercentile: the statistics phase's percentile, same value, found with topk;
  - sample_planes: the three bilinear plane fetches in the emulator's order of operations,
    with a gather forward and an index_add_ backward (in place of F.grid_sample on padded
    planes, whose CPU backward was the largest single cost of a step);
  - quant_mlp: the whole int8 MLP (fake-quant, matmul, ReLU for four layers) as one autograd
    node with a hand-written backward, for the learned-scale phase after Brevitas's statistics
    steps. Autograd's graph for it had ~60 nodes per step, each a pass over a 2 MB activation
    or a dispatch of a tiny op;
  - quant_mlp_l1: the same MLP with its L1 loss as one native call (train_cpu.cpp) that
    computes the loss and every gradient block by block in cache, the fast path of a step;
    during the statistics steps native_layer_forward supplies each layer's statistic and
    propagate_row adds the percentile's gradient (train/model.py _statistics_phase_l1).
Scales always come from the Brevitas quantizers; this module only does the arithmetic."""
from __future__ import annotations

import contextlib
import math

import torch
from torch import nn

from pipeline.reference import HIDDEN_WIDTHS, QMAX, layer_sizes



# --------------------------------------------------------------------------------------------
# Fused fake quantization (the fast training path). Numerically the op Brevitas's IntQuant
# performs: q = clamp(round_half_even(x / s), -Q, Q); y = q·s; gradients as Brevitas's graph
# gives them (round is straight-through, the clamp passes gradient where |round| <= Q):
#   dL/dx = g·[|r| <= Q]     dL/ds = Σ g·(q − [|r| <= Q]·x/s)
# Q = 127 (int8), or qmax_of(train.output_input_bits) for the output layer's input.
# The scale s itself comes from the Brevitas quantizer (statistics phase or learned parameter),
# so its own gradient path (percentile or parameter) is Brevitas's.
# --------------------------------------------------------------------------------------------

def _fq_forward_math(x: torch.Tensor, s: torch.Tensor, relu: bool, qmax: int = QMAX):
    """y = Brevitas fake-quant of x (of relu(x) when relu): clamp(round(x/s), -qmax, qmax)·s."""
    if relu:
        x = torch.relu(x)
    return torch.round(x / s).clamp(-qmax, qmax) * s


def _fq_backward_math(g: torch.Tensor, x: torch.Tensor, s: torch.Tensor, relu: bool,
                      qmax: int = QMAX):
    """Recomputes z = x/s from the saved input (cheaper in memory traffic than saving masks):
    inside = [|round(z)| <= qmax] exactly when |z| < qmax + 0.5 (the tie rounds to the even
    qmax + 1, qmax being odd); dL/dx = g·inside (·[x > 0] when relu), dL/ds = Σ g·(q − inside·z)."""
    if relu:
        pos = x > 0
        x = torch.relu(x)
    z = x / s
    q = torch.round(z).clamp(-qmax, qmax)
    inside = z.abs() < qmax + 0.5
    gx = torch.where(inside & pos if relu else inside, g, 0.0)
    gs = (g * torch.where(inside, q - z, q)).sum()
    return gx, gs


def _raise_recompile_limits() -> None:
    """One specialized kernel per shape (and relu flag); tests and benchmarks that train several
    configurations in one process need more than dynamo's default 8."""
    import torch._dynamo

    cfg = torch._dynamo.config
    cfg.recompile_limit = max(getattr(cfg, "recompile_limit", 8), 256)
    if hasattr(cfg, "accumulated_recompile_limit"):
        cfg.accumulated_recompile_limit = max(cfg.accumulated_recompile_limit, 4096)


class _FusedKernels:
    """torch.compile'd (inductor, C++ on the CPU) versions of the two functions above: one
    pass over the activations each instead of ~8 (eager PyTorch runs each elementwise op as its
    own pass, and a binary op with a 0-dim scale tensor is a slow path on this build). Falls back
    to the eager functions when compilation is unavailable."""

    def __init__(self):
        self.forward, self.backward = _fq_forward_math, _fq_backward_math
        self.compiled = False
        self.tried = False
        self.wanted = False
        self.log = None

    def ensure(self, enable: bool, log=None, now: bool = False) -> None:
        """Ask for the compiled functions: they are compiled at their first call, so a process
        that never calls them (training with the native library, which runs the whole MLP
        step itself) does not pay the compile (3 s here with inductor's cache warm, 11 s
        cold). now: compile at once (a test that inspects `compiled`)."""
        if not enable:
            return
        self.wanted = True
        if log is not None:
            self.log = log
        if now:
            self._compile()

    def _compile(self) -> None:
        if self.tried:
            return
        self.tried = True
        try:
            _raise_recompile_limits()
            fwd = torch.compile(_fq_forward_math, dynamic=False, fullgraph=True)
            bwd = torch.compile(_fq_backward_math, dynamic=False, fullgraph=True)
            x = torch.linspace(-300.0, 300.0, 4096).reshape(128, 32)
            s = torch.tensor(1.3)
            for relu in (False, True):
                if not torch.equal(fwd(x, s, relu), _fq_forward_math(x, s, relu)):
                    raise RuntimeError("compiled fake-quant differs from eager")
                bwd(x, x, s, relu)
            self.forward, self.backward, self.compiled = fwd, bwd, True
        except Exception as e:  # no compiler, unsupported platform: eager is correct, slower
            if self.log is not None:
                self.log.warning(f"torch.compile of the fused fake-quant failed ({type(e).__name__}: "
                                 f"{str(e).splitlines()[0] if str(e) else ''}); using eager ops")

    @contextlib.contextmanager
    def eager(self):
        """The eager functions for the duration (tests of what the fake-quant functions feed,
        not of their compiled kernels: those equal the eager ones bit for bit, _compile checks
        it), nothing compiled meanwhile; the state before is restored after."""
        saved = (self.forward, self.backward, self.compiled, self.tried)
        self.forward, self.backward, self.compiled, self.tried = _fq_forward_math, _fq_backward_math, False, True
        try:
            yield self
        finally:
            self.forward, self.backward, self.compiled, self.tried = saved

    def call(self, which: str, *args):
        """Run the compiled kernel; if it fails at run time (e.g. a new shape it cannot
        compile), switch to the eager functions for the rest of the process. The first call
        after ensure compiles them."""
        if self.wanted and not self.tried:
            self._compile()
        fn = getattr(self, which)
        if not self.compiled:
            return fn(*args)
        try:
            return fn(*args)
        except Exception as e:
            from pipeline.console import get_logger
            get_logger("train").warning(f"compiled fake-quant failed at run time ({type(e).__name__}); "
                                        f"using eager ops from now on")
            self.forward, self.backward, self.compiled = _fq_forward_math, _fq_backward_math, False
            return getattr(self, which)(*args)


FUSED = _FusedKernels()


class _FakeQuant(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, s, relu, qmax):
        ctx.save_for_backward(x, s)
        ctx.relu, ctx.qmax = relu, qmax
        return FUSED.call("forward", x, s, relu, qmax)

    @staticmethod
    def backward(ctx, g):
        x, s = ctx.saved_tensors
        gx, gs = FUSED.call("backward", g.contiguous(), x, s, ctx.relu, ctx.qmax)
        return gx, gs.reshape(s.shape), None, None


def fake_quant(x: torch.Tensor, s: torch.Tensor, relu: bool = False, qmax: int = QMAX) -> torch.Tensor:
    """Brevitas's fake quantization of x (or of relu(x), fused) with the scale s, clamped to
    ±qmax steps."""
    return _FakeQuant.apply(x, s, relu, int(qmax))


class FastAbsPercentile(nn.Module):
    """Drop-in for Brevitas's AbsPercentile over the whole tensor, same value: the k-th smallest
    |x| with k = floor(0.01·q·numel + 0.5) is the (numel−k+1)-th largest, which topk finds in one
    pass (for q = 99.999 and 16384×32 values: the 6th largest) where kthvalue selects over all.

    With .capture set (the native statistics-phase step), forward returns the value as a new
    leaf tensor and keeps (leaf, flat index of the chosen element) in .captured: the caller
    then applies d(scale)/d(leaf) to that one element itself, which is what autograd does
    through the percentile (its gradient reaches the chosen element only). With .provided =
    (value, flat index) as well, that selection (made natively) is used instead of x's."""

    CHUNK = 64

    def __init__(self, q: float):
        super().__init__()
        self.q = float(q)
        self.capture = False
        self.captured = None
        self.provided = None

    def rank_from_top(self, numel: int) -> int:
        """m: the selected value is the m-th largest of numel."""
        return numel - int(math.floor(0.01 * self.q * numel + 0.5)) + 1

    def _select(self, a: torch.Tensor, k: int):
        """(value, flat index) of the k-th smallest of a (1-D), the value attached to a."""
        n = a.numel()
        m = n - k + 1
        if m > 64 or n % self.CHUNK or n // self.CHUNK < m:
            v, i = torch.kthvalue(a, k)
            return v, i
        # The m largest chunk maxima are m distinct elements, so the m-th largest of them is a
        # lower bound t of the m-th largest |x|: every one of the top m is >= t. Selecting
        # a >= t leaves a few hundred candidates for topk.
        with torch.no_grad():
            chunk_max = a.detach().view(-1, self.CHUNK).amax(dim=1)
            t = torch.topk(chunk_max, m, sorted=True)[0][-1]
            idx = torch.nonzero(a.detach() >= t).view(-1)
        cand = a.index_select(0, idx)
        vals, pos = torch.topk(cand, m, sorted=True)
        return vals[-1], idx[pos[-1]]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k = int(math.floor(0.01 * self.q * x.numel() + 0.5))
        if self.capture:
            if self.provided is not None:
                v, i = self.provided
                self.provided = None
            else:
                with torch.no_grad():
                    v, i = self._select(x.detach().abs().reshape(-1), k)
            leaf = torch.as_tensor(v, dtype=x.dtype).detach().clone().requires_grad_()
            self.captured = (leaf, int(i))
            return leaf
        return self._select(x.abs().reshape(-1), k)[0]


# --------------------------------------------------------------------------------------------
# Plane sampling (docs/model.md) as the emulator does it (pipeline.reference.fetch_bilinear, the
# order of qtp_device.cuh): the training features equal the kernel's bit for bit. Unlike the
# emulator, a non-finite plane value propagates (a diverging plane must show up as a non-finite
# loss, not be zeroed away). The native fetch zeroes a sample with a non-finite coordinate, as
# the kernel does; the torch reference expects finite coordinates (the dataset's are).
# --------------------------------------------------------------------------------------------

def _bilinear_taps(coords: torch.Tensor, n: int, wrap: bool):
    """coords [B,2] float32 (x = column, y = row) on an n×n plane -> (idx [4,B] int64 row-major
    texel indices of (y0,x0), (y0,x1), (y1,x0), (y1,x1); ux, tx, uy, ty [B,1] float32)."""
    s = coords - torch.floor(coords) if wrap else coords.clamp(0.0, 1.0)
    p = s * float(n) - 0.5
    pf = torch.floor(p)
    t = p - pf
    u = 1.0 - t
    i0 = pf.to(torch.int64)
    i1 = i0 + 1
    if wrap:
        i0 = torch.where(i0 < 0, i0 + n, i0)
        i1 = torch.where(i1 >= n, i1 - n, i1)
    else:
        i0 = i0.clamp_min(0)
        i1 = i1.clamp_max(n - 1)
    x0, y0, x1, y1 = i0[:, 0], i0[:, 1], i1[:, 0], i1[:, 1]
    r0, r1 = y0 * n, y1 * n
    idx = torch.stack([r0 + x0, r0 + x1, r1 + x0, r1 + x1])
    return idx, u[:, :1], t[:, :1], u[:, 1:], t[:, 1:]


def fetch_forward_reference(plane: torch.Tensor, coords: torch.Tensor, wrap: bool) -> torch.Tensor:
    """The fetch in torch ops, same order (used when the native library is unavailable, and
    by the tests): plane [C,N,N], coords [B,2] -> [B,C]."""
    c, n = plane.shape[0], plane.shape[-1]
    idx, ux, tx, uy, ty = _bilinear_taps(coords, n, wrap)
    rows = plane.permute(1, 2, 0).contiguous().view(n * n, c)
    g00, g01, g10, g11 = (rows.index_select(0, idx[k]) for k in range(4))
    top = g00 * ux + g01 * tx
    bot = g10 * ux + g11 * tx
    return top * uy + bot * ty


def fetch_backward_reference(grad: torch.Tensor, coords: torch.Tensor, n: int, wrap: bool) -> torch.Tensor:
    """d(features)/d(plane) applied to grad [B,C] -> [C,N,N], in torch ops."""
    c = grad.shape[1]
    idx, ux, tx, uy, ty = _bilinear_taps(coords, n, wrap)
    gt, gb = grad * uy, grad * ty
    rows = torch.zeros(n * n, c, dtype=grad.dtype)
    rows.index_add_(0, idx.reshape(-1), torch.cat([gt * ux, gt * tx, gb * ux, gb * tx]))
    return rows.view(n, n, c).permute(2, 0, 1).contiguous()


class _NativeTrain:
    """train/train_cpu.cpp through ctypes (built on first use, like the compiled emulator).
    The fetch: a sample's four texels of all channels are two cache lines of a channels-last
    plane, where torch makes ~15 passes over the batch per plane. The MLP step: see below."""

    def __init__(self):
        self.lib = None
        self.tried = False
        self.threads = 1      # threads of the native MLP step (train.threads)

    def load(self, log=None):
        if self.tried:
            return self.lib
        self.tried = True
        try:
            import ctypes

            from .native import TARGET
            lib = ctypes.CDLL(str(TARGET.build()))
            P, I32, I64 = ctypes.c_void_p, ctypes.c_int32, ctypes.c_int64
            lib.qtp_train_fetch_forward.argtypes = [P, I32, I32, I32, P, I64, P, I64]
            lib.qtp_train_fetch_forward.restype = None
            lib.qtp_train_fetch_backward.argtypes = [P, I64, I32, I32, I32, P, I64, P]
            lib.qtp_train_fetch_backward.restype = None
            lib.qtp_train_blend_targets.argtypes = [P, I64, P, P, P, I32, P, P, I64, P]
            lib.qtp_train_blend_targets.restype = None
            lib.qtp_train_mlp_l1_step.argtypes = [P, P, I64, P, P, P, P, P, P, I32, I32, I32,
                                                  ctypes.c_float]
            lib.qtp_train_mlp_l1_step.restype = I32
            lib.qtp_train_layer_forward.argtypes = [P, I64, I32, I32, ctypes.c_float, P, P, I32, P, P,
                                                    I32]
            lib.qtp_train_layer_forward.restype = I32
            self.lib = lib
        except Exception as e:   # no compiler: the torch ops are correct, slower
            if log is not None:
                log.warning(f"native training kernels unavailable ({type(e).__name__}: {e}); "
                            f"using torch ops")
        return self.lib


NATIVE = _NativeTrain()
WRAPS = (False, True, False)   # feature order [H, U, D]: U wraps, H and D clamp


def _f32c(t: torch.Tensor) -> torch.Tensor:
    if t.dtype != torch.float32:
        raise TypeError(f"native training kernels: expected float32, got {t.dtype}")
    return t.contiguous()


class _SamplePlanes(torch.autograd.Function):
    """[B, 3C] = [H(C), U(C), D(C)]: one node for the three fetches."""

    @staticmethod
    def forward(ctx, plane_h, plane_u, plane_d, hs, uv, ds):
        planes, coords = (plane_h, plane_u, plane_d), tuple(_f32c(t) for t in (hs, uv, ds))
        ctx.save_for_backward(*coords)
        ctx.shapes = [tuple(p.shape) for p in planes]
        lib = NATIVE.lib
        b, c = coords[0].shape[0], plane_u.shape[0]
        if lib is None:
            return torch.cat([fetch_forward_reference(p.detach(), s, w)
                              for p, s, w in zip(planes, coords, WRAPS)], dim=1)
        out = torch.empty(b, 3 * c, dtype=torch.float32)
        for k, (p, s, wrap) in enumerate(zip(planes, coords, WRAPS)):
            n = p.shape[-1]
            rows = _f32c(p.detach()).permute(1, 2, 0).contiguous()      # [N, N, C]
            lib.qtp_train_fetch_forward(rows.data_ptr(), n, c, int(wrap), s.data_ptr(), b,
                                        out.data_ptr() + 4 * k * c, 3 * c)
        return out

    @staticmethod
    def backward(ctx, grad):
        coords = ctx.saved_tensors
        grad = _f32c(grad)
        lib = NATIVE.lib
        out = []
        for k, (shape, s, wrap) in enumerate(zip(ctx.shapes, coords, WRAPS)):
            if not ctx.needs_input_grad[k]:
                out.append(None)
                continue
            c, n = shape[0], shape[-1]
            if lib is None:
                out.append(fetch_backward_reference(grad[:, k * c:(k + 1) * c], s, n, wrap))
                continue
            rows = torch.zeros(n, n, c, dtype=torch.float32)
            lib.qtp_train_fetch_backward(grad.data_ptr() + 4 * k * c, grad.shape[1], n, c,
                                         int(wrap), s.data_ptr(), s.shape[0], rows.data_ptr())
            out.append(rows.permute(2, 0, 1).contiguous())
        return (*out, None, None, None)


def sample_planes(plane_h, plane_u, plane_d, hs, uv, ds) -> torch.Tensor:
    """Features [B, 3C] = [H, U, D] sampled at hs, uv (wrapped), ds (clamped)."""
    return _SamplePlanes.apply(plane_h, plane_u, plane_d, hs, uv, ds)


# --------------------------------------------------------------------------------------------
# The int8 MLP as one autograd node (learned-scale phase). Per layer l, with x_0 = features and
# x_l = the accumulator of layer l-1 (ReLU not applied yet):
#   xq_l = fq(x_l, s_l) (fq of relu(x_l) for l > 0), x_{l+1} = xq_l · W_lᵀ, out = relu(x_4).
# Backward, from g = dL/dout·[x_4 > 0] down: dL/dW_l = gᵀ·xq_l, dL/dxq_l = g·W_l, then the fused
# fake-quant backward gives dL/dx_l (ReLU mask included) and dL/ds_l. These are the gradients
# autograd computes through Brevitas's modules (tests/test_train_model.py compares them).
# W_l are the quantized weights (Brevitas's weight quantizer output) and s_l Brevitas's scales,
# so their own gradient paths stay Brevitas's.
# --------------------------------------------------------------------------------------------

class _QuantMLP(torch.autograd.Function):
    @staticmethod
    def forward(ctx, f, qmaxes, *scales_and_weights):
        n = len(scales_and_weights) // 2
        scales, weights = scales_and_weights[:n], scales_and_weights[n:]
        xs, xqs = [], []
        x = f
        for l in range(n):
            xq = FUSED.call("forward", x, scales[l], l > 0, qmaxes[l])
            xs.append(x)
            xqs.append(xq)
            x = torch.mm(xq, weights[l].t())
        ctx.n, ctx.qmaxes = n, qmaxes
        ctx.save_for_backward(x, *xs, *xqs, *scales, *weights)
        return torch.relu(x)

    @staticmethod
    def backward(ctx, grad):
        n = ctx.n
        saved = ctx.saved_tensors
        acc_last, xs, xqs = saved[0], saved[1:1 + n], saved[1 + n:1 + 2 * n]
        scales, weights = saved[1 + 2 * n:1 + 3 * n], saved[1 + 3 * n:]
        g = torch.where(acc_last > 0, grad, 0.0)
        gs, gw = [None] * n, [None] * n
        for l in reversed(range(n)):
            gw[l] = torch.mm(g.t(), xqs[l])
            gxq = torch.mm(g, weights[l])
            g, gsl = FUSED.call("backward", gxq, xs[l], scales[l], l > 0, ctx.qmaxes[l])
            gs[l] = gsl.reshape(scales[l].shape)
        return (g, None, *gs, *gw)


def layer_qmaxes(n_layers: int, out_qmax: int = QMAX) -> tuple:
    """Each layer input's clamp: 127 for all but the output layer's (out_qmax)."""
    return (QMAX,) * (n_layers - 1) + (int(out_qmax),)


def quant_mlp(f: torch.Tensor, scales, weights, qmaxes=None) -> torch.Tensor:
    """relu(fq(...relu(fq(f, s_0)·W_0ᵀ)...)·W_{n-1}ᵀ) with scales s_l (0-dim), quantized
    weights W_l [out, in] and clamps qmaxes[l] (None: all 127); one autograd node."""
    qmaxes = tuple(int(q) for q in qmaxes) if qmaxes is not None else layer_qmaxes(len(scales))
    return _QuantMLP.apply(f, qmaxes, *scales, *weights)


# --------------------------------------------------------------------------------------------
# MLP + L1 loss in one native call (train_cpu.cpp qtp_train_mlp_l1_step): the forward, the loss
# and every gradient of a batch, block by block in cache. The node returns the loss; its
# backward hands out the gradients computed with it (times the incoming gradient).
# --------------------------------------------------------------------------------------------

# The native MLP step is instantiated for these networks (train_cpu.cpp).
NATIVE_SIZES = frozenset(layer_sizes(h) for h in HIDDEN_WIDTHS)


# --------------------------------------------------------------------------------------------
# The loss's map (train.loss): L = mean |map(prediction) - map(target)|. 'l1' maps nothing (L1 in
# the model's output space, linear or log1p); 'display' maps a linear value x to the sRGB
# transfer of x for x <= 1 and continues it by 1 + (1.055/2.4)·ln(x) above (equal value and
# slope at 1): the display PSNR's own curve where it can see, and a gentle pull on highlights it
# clips. A log1p model's output is decoded (expm1) first, a sqrt model's squared. The native
# step computes the same map (train_cpu.cpp loss_map); the index below is its loss_space argument.
# --------------------------------------------------------------------------------------------
# 'display_l2' is the same map with the squared error (bit SQUARED of the index): the mean
# squared error after the display map, the display PSNR's own measure where it sees.
SQUARED = 4
LOSS_SPACES = {("l1", "linear"): 0, ("l1", "log1p"): 0, ("l1", "sqrt"): 0,
               ("display", "linear"): 1, ("display", "log1p"): 2, ("display", "sqrt"): 3,
               ("display_l2", "linear"): 1 | SQUARED, ("display_l2", "log1p"): 2 | SQUARED,
               ("display_l2", "sqrt"): 3 | SQUARED}
_SLOPE1 = 1.055 / 2.4


def display_map(x: torch.Tensor) -> torch.Tensor:
    """The display map of linear values x >= 0 (the torch twin of train_cpu.cpp's loss_map)."""
    x = x.clamp_min(0.0)
    lo = 12.92 * x
    mid = 1.055 * x.clamp(0.0031308, 1.0) ** (1.0 / 2.4) - 0.055
    hi = 1.0 + _SLOPE1 * torch.log(x.clamp_min(1.0))
    return torch.where(x <= 0.0031308, lo, torch.where(x <= 1.0, mid, hi))


def loss_map(y: torch.Tensor, loss_space: int) -> torch.Tensor:
    """Network outputs (or encoded targets) y -> the space the loss is taken in."""
    loss_space = int(loss_space) & 3
    if loss_space == 0:
        return y
    if loss_space == 2:
        return display_map(torch.expm1(y))
    return display_map(y * y if loss_space == 3 else y)


def loss_of(d: torch.Tensor, loss_space: int) -> torch.Tensor:
    """The loss of differences d in the loss's space: mean |d|, or mean d² (SQUARED)."""
    return (d * d).mean() if int(loss_space) & SQUARED else d.abs().mean()


def native_mlp_l1_raw(f: torch.Tensor, target: torch.Tensor, scales, weights, loss_space: int = 0,
                      out_qmax: int = QMAX):
    """One native call, nothing attached to autograd: (mean loss, dL/df [B,24], [dL/dW_l],
    [dL/ds_l] as floats) with the scales taken as given numbers; out_qmax: the output layer's
    input clamp."""
    f, target = _f32c(f.detach()), _f32c(target.detach())
    b = f.shape[0]
    w = torch.cat([_f32c(x.detach()).reshape(-1) for x in weights])
    s = torch.tensor([float(x.detach()) for x in scales], dtype=torch.float32)
    loss = torch.zeros((), dtype=torch.float64)
    gf = torch.empty_like(f)
    gw = torch.empty_like(w)
    gs = torch.empty(len(scales), dtype=torch.float64)
    rc = NATIVE.lib.qtp_train_mlp_l1_step(f.data_ptr(), target.data_ptr(), b, w.data_ptr(),
                                          s.data_ptr(), loss.data_ptr(), gf.data_ptr(),
                                          gw.data_ptr(), gs.data_ptr(), weights[0].shape[0],
                                          int(loss_space), NATIVE.threads, float(out_qmax))
    if rc != 0:
        raise ValueError(f"native MLP step: hidden width {weights[0].shape[0]}, loss space "
                         f"{loss_space} or output-input clamp {out_qmax} is not compiled")
    out_w, off = [], 0
    for x in weights:
        out_w.append(gw[off:off + x.numel()].view(x.shape))
        off += x.numel()
    return float(loss) / (3 * b), gf, out_w, [float(g) for g in gs]


class Precomputed(torch.autograd.Function):
    """A loss whose gradients for `inputs` are already known (one per input, None for none):
    backward hands them out, times the incoming gradient."""

    @staticmethod
    def forward(ctx, loss: float, grads, *inputs):
        ctx.grads = grads
        return torch.tensor(loss, dtype=torch.float32)

    @staticmethod
    def backward(ctx, go):
        grads, ctx.grads = ctx.grads, None
        if float(go) != 1.0:
            grads = [None if g is None else g * go for g in grads]
        return (None, None, *grads)


def quant_mlp_l1(f: torch.Tensor, target: torch.Tensor, scales, weights,
                 loss_space: int = 0, out_qmax: int = QMAX) -> torch.Tensor:
    """mean |quant_mlp(f, scales, weights, layer_qmaxes(n, out_qmax)) - target| as one native
    call (see native_mlp_available), with gradients for f, the scales and the weights."""
    loss, gf, gw, gs = native_mlp_l1_raw(f, target, scales, weights, loss_space, out_qmax)
    g_s = [torch.tensor(g, dtype=x.dtype).reshape(x.shape) for g, x in zip(gs, scales)]
    return Precomputed.apply(loss, (gf, *g_s, *gw), f, *scales, *weights)


def native_layer_forward(x: torch.Tensor, s: float, w: torch.Tensor, relu_in: bool, m: int):
    """a = fq(x, s)·wᵀ (fq of relu(x) when relu_in) natively, with the m-th largest value of
    relu(a) and its flat index (the next layer's statistic): (a, value, index)."""
    x, w = _f32c(x.detach()), _f32c(w.detach())
    b, n_in = x.shape
    a = torch.empty(b, w.shape[0], dtype=torch.float32)
    top_v = torch.empty(m, dtype=torch.float32)
    top_i = torch.empty(m, dtype=torch.int64)
    rc = NATIVE.lib.qtp_train_layer_forward(x.data_ptr(), b, n_in, int(relu_in), float(s),
                                            w.data_ptr(), a.data_ptr(), m, top_v.data_ptr(),
                                            top_i.data_ptr(), w.shape[0])
    if rc != 0:
        raise ValueError(f"native layer forward: hidden width {w.shape[0]} is not compiled")
    return a, float(top_v[m - 1]), int(top_i[m - 1])


def propagate_row(e: torch.Tensor, layer: int, row: int, xs, weights, scales, gw, gs, gf):
    """Add to gw (per layer), gs (floats) and gf the gradient that e = dL/dx_layer[row] (the
    input of `layer` before its fake quantization) sends down through the layers below, for
    that one sample: the same chain as the native backward, with the fused op's formulas."""
    for m in range(layer - 1, -1, -1):
        x, relu = xs[m][row], m > 0
        gw[m] += torch.outer(e, _fq_forward_math(x, scales[m], relu))
        e, d_s = _fq_backward_math(e @ weights[m], x, scales[m], relu)
        gs[m] += float(d_s)
    gf[row] += e


def native_mlp_available(sizes) -> bool:
    return NATIVE.lib is not None and tuple(sizes) in NATIVE_SIZES


