"""Model pieces of train/: the fused fake-quant op against Brevitas (values bit for bit,
gradients to float rounding), the fast percentile against Brevitas's, plane sampling (grid_sample
and the native gather) against the emulator, the native MLP step against autograd through
Brevitas's modules, narrow range, the learning-rate schedule."""
from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest
import torch

from brevitas.core.stats import AbsPercentile
from brevitas.nn import QuantIdentity

from train.fastpath import fetch_forward_reference
from train.model import (FUSED, NATIVE, FastAbsPercentile, Int8NarrowActPerTensorFloat,
                         TriplePlaneModel, act_scale, fake_quant, quant_mlp,
                         quant_mlp_l1, sample_plane, sample_planes)
from train.trainer import lr_at, qat_start_epoch, schedule_lr
from pipeline.reference import HIDDEN_WIDTHS, fetch_bilinear


@pytest.fixture(params=[False, True], ids=["torch-ops", "native"])
def native(request):
    """Runs a test with the fast path's torch ops and with the native library (skipped when
    it cannot be built). The torch ops run the eager fake-quant functions (FUSED.eager): their
    compiled kernels equal them bit for bit (FUSED._compile checks it on first use, and
    test_fused_fake_quant_matches_brevitas against Brevitas), and a compile per shape here cost
    a fresh checkout about 50 s."""
    if request.param and NATIVE.load() is None:
        pytest.skip("native training library unavailable")
    lib = NATIVE.lib
    if request.param:
        yield True
        return
    NATIVE.lib = None
    try:
        with FUSED.eager():
            yield False
    finally:
        NATIVE.lib = lib


@pytest.fixture
def eager_fake_quant():
    """The test on the eager fake-quant functions, nothing compiled (FUSED.eager; see native)."""
    with FUSED.eager():
        yield


def _trained_ident(n_steps: int, seed: int = 0) -> QuantIdentity:
    """A narrow int8 QuantIdentity after n training-mode forwards (statistics phase below 300)."""
    ident = QuantIdentity(act_quant=Int8NarrowActPerTensorFloat, return_quant_tensor=False)
    ident.train()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _ in range(n_steps):
            ident(torch.randn(512, 32, generator=g) * 2)
    return ident


def test_narrow_range_activation_quantizer():
    ident = _trained_ident(5)
    ident.eval()
    x = torch.linspace(-1e3, 1e3, 4001).reshape(-1, 1)
    qt = ident.act_quant(x)
    q = qt.int()
    assert int(q.min()) == -127 and int(q.max()) == 127
    assert ident.act_quant.is_narrow_range


def test_wide_output_input_quantizer():
    """The output layer's 12-bit input quantizer: narrow range [-2047, 2047], the other layers
    int8; the model's fp32 mode clamps the output layer's input to ±2047 steps."""
    m = TriplePlaneModel(16, 8, quant="int8", seed=1, output_input_bits=12)
    assert m.qmaxes == (127, 127, 127, 2047)
    m.eval()
    x = torch.linspace(-1e6, 1e6, 40001).reshape(-1, 1)
    for ident, qmax in zip(m.idents, m.qmaxes):
        q = ident.act_quant(x).int()
        assert int(q.min()) == -qmax and int(q.max()) == qmax
    with pytest.raises(ValueError, match="output_input_bits"):
        TriplePlaneModel(16, 8, quant="int8", output_input_bits=13)


@pytest.mark.parametrize("steps", [3, 301])   # statistics phase, then learned parameter
@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("relu", [False, True])
def test_fused_fake_quant_matches_brevitas(steps, compiled, relu):
    FUSED.ensure(compiled, now=True)
    if compiled and not FUSED.compiled:
        pytest.skip("torch.compile unavailable here")
    with (contextlib.nullcontext() if compiled else FUSED.eager()):
        a, b, c = (_trained_ident(steps, seed=1) for _ in range(3))
        g = torch.Generator().manual_seed(2)
        x = torch.randn(2048, 32, generator=g) * 3
        # Values at the clamp boundary and at rounding ties, where the STE and the clamp's
        # gradients switch; the scale is the learned one (after 300 steps) or c's statistics.
        s0 = float(act_scale(c, torch.cat([x, torch.zeros(1, 32)])).detach())
        edge = torch.tensor([127.5, -127.5, 127.0, -127.0, 126.5, 0.5, -0.5, 200.0]) * s0
        x = torch.cat([x, edge.repeat(4).reshape(1, 32)]).requires_grad_()
        up = torch.randn(x.shape, generator=g)
        ya = a(torch.relu(x) if relu else x)
        (ya * up).sum().backward()
        ga = x.grad.clone()
        gsa = [p.grad.clone() for p in a.parameters() if p.grad is not None]
        x.grad = None
        yb = fake_quant(x, act_scale(b, torch.relu(x) if relu else x), relu=relu)
        (yb * up).sum().backward()
        gb = x.grad.clone()
        gsb = [p.grad.clone() for p in b.parameters() if p.grad is not None]
        assert torch.equal(ya, yb)                                   # values: bit for bit
        torch.testing.assert_close(gb, ga, rtol=1e-5, atol=1e-5)     # x gradient (Brevitas: g·s/s, + the scale path)
        assert len(gsa) == len(gsb) == 1
        torch.testing.assert_close(gsb[0], gsa[0], rtol=2e-4, atol=1e-4)   # scale gradient (sum order)


def test_fast_percentile_equals_brevitas():
    fast = FastAbsPercentile(99.999)
    ref = AbsPercentile(high_percentile_q=99.999, stats_reduce_dim=None)
    g = torch.Generator().manual_seed(3)
    for trial in range(6):
        x = torch.randn(16384, 32, generator=g) * (trial + 0.1)
        if trial % 2:
            x = torch.relu(x)          # hidden inputs: half zeros
        x.requires_grad_()
        vf, vr = fast(x), ref(x)
        assert torch.equal(vf, vr)
        gf, = torch.autograd.grad(vf, x)
        gr, = torch.autograd.grad(vr, x)
        assert torch.equal(gf, gr)
    x = torch.randn(1000, 3)           # numel not a multiple of the chunk: falls back, same value
    assert torch.equal(fast(x), ref(x))


@pytest.mark.parametrize("wrap", [True, False])
def test_grid_sample_matches_emulator_order_reference(wrap):
    g = torch.Generator().manual_seed(4)
    plane = torch.randn(8, 12, 12, generator=g)
    coords = torch.rand(5000, 2, generator=g)
    edges = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.999999, 0.5], [0.02, 0.98],
                          [0.5 / 12, 0.5 / 12], [11.5 / 12, 0.25]])
    coords = torch.cat([coords, edges])
    got = sample_plane(plane, coords, wrap=wrap).numpy()
    ref = fetch_bilinear(plane.numpy(), coords.numpy(), wrap)
    # grid_sample unnormalizes its coordinate in another order: ~1e-6 of a texel apart
    np.testing.assert_allclose(got, ref, rtol=0, atol=3e-5)
    # texel centres give the texel values exactly (up to rounding)
    n = 12
    c = (torch.arange(n, dtype=torch.float32) + 0.5) / n
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    pts = torch.stack([xx.reshape(-1), yy.reshape(-1)], 1)
    np.testing.assert_allclose(sample_plane(plane, pts, wrap).numpy(),
                               plane.reshape(8, -1).t().numpy(), atol=3e-5)


def test_wrap_and_clamp_semantics():
    plane = np.zeros((8, 4, 4), np.float32)
    plane[:, :, 0] = 1.0           # column 0 (x smallest)
    s = np.array([[0.0, 0.5], [1.0, 0.5]], np.float32)
    wrapped = fetch_bilinear(plane, s, True)
    clamped = fetch_bilinear(plane, s, False)
    # x = 0: halfway between column 3 (wrap) and column 0 -> 0.5; clamp gives column 0 -> 1
    np.testing.assert_allclose(wrapped[:, 0], [0.5, 0.5])
    np.testing.assert_allclose(clamped[:, 0], [1.0, 0.0])


def _grads_close(got, ref, name, flips: bool = False):
    """Float sums in another order (and a rare rounding tie moving one quantized value):
    within 1e-3 of the largest gradient entry, and equal in direction. A quantizer scale's
    gradient is one sum of ~10⁵ terms of both signs, so it gets 1e-2.
    flips: the native step accumulates each layer in its own order, so an accumulator can
    differ from torch's in the last bit and, about once per 10⁵ values, round to the next
    int8 value; that sample's gradient then differs (a few % of one plane texel's gradient in
    these small tests): within 5e-2 of the largest entry, cosine above 0.9999. The native
    arithmetic itself is checked exactly in test_native_mlp_step_matches_torch_node."""
    err = float((got - ref).abs().max())
    top = float(ref.abs().max())
    tol = 5e-2 if flips else (1e-2 if ref.numel() == 1 else 1e-3)
    assert err <= tol * top + 1e-9, f"{name}: max diff {err:.3g} vs max |grad| {top:.3g}"
    cos = float((got * ref).sum() / (got.norm() * ref.norm() + 1e-30))
    assert cos > (0.9999 if flips else 0.99999) or top == 0, f"{name}: cosine {cos}"


# The output layer's input: int8 or 12-bit; the weights' scale: one per layer, or one per row
# (pairs that cover each value of both, the defaults' pair among them).
BITS_AND_WEIGHT_SCALES = [(8, "row"), (12, "tensor")]


@pytest.mark.parametrize("bits,weight_scale", BITS_AND_WEIGHT_SCALES)
def test_fused_and_brevitas_loops_give_same_step(native, bits, weight_scale):
    """Statistics phase: the fused loop (torch ops, or the native step plus the scales'
    gradient through the percentile) against Brevitas's modules on the same features; loss
    equal to float rounding, gradients too, the statistics buffers equal."""
    torch.manual_seed(0)
    kw = dict(quant="int8", seed=5, output_input_bits=bits, weight_scale=weight_scale)
    a = TriplePlaneModel(16, 8, **kw)
    b = TriplePlaneModel(16, 8, **kw)   # same initial weights
    b.use_fast_stats(True)
    FUSED.ensure(True)
    g = torch.Generator().manual_seed(6)
    for step in range(3):
        uv, hs, ds = (torch.rand(4096, 2, generator=g) for _ in range(3))
        y = torch.rand(4096, 3, generator=g)
        la = a.l1_loss(uv, hs, ds, y, mode="brevitas", sampler="gather")
        lb = b.l1_loss(uv, hs, ds, y, mode="fused")
        assert not b.scales_learned()
        assert abs(float(la.detach()) - float(lb.detach())) <= 1e-6 * float(la.detach())
        a.zero_grad()
        b.zero_grad()
        la.backward()
        lb.backward()
        for (na, pa), (nb, pb) in zip(a.named_parameters(), b.named_parameters()):
            assert na == nb
            if pa.grad is None:
                assert pb.grad is None or float(pb.grad.abs().max()) == 0
                continue
            _grads_close(pb.grad, pa.grad, na, flips=native)
        for ia, ib in zip(a.idents, b.idents):
            sa = ia.act_quant.fused_activation_quant_proxy.tensor_quant.scaling_impl
            sb = ib.act_quant.fused_activation_quant_proxy.tensor_quant.scaling_impl
            assert sa.counter == sb.counter == step + 1
            # native: the statistic comes from the native forward, whose accumulators
            # may differ from torch's in the last bit
            torch.testing.assert_close(sb.buffer, sa.buffer, rtol=1e-6 if native else 0, atol=0)


def test_fp32_mode_bypasses_quantizers():
    m = TriplePlaneModel(16, 8, quant="int8", seed=1)
    n = TriplePlaneModel(16, 8, quant="none", seed=1)
    n.load_state_dict({k: v for k, v in m.state_dict().items() if "act_quant" not in k})
    uv, hs, ds = (torch.rand(100, 2) for _ in range(3))
    with torch.no_grad():
        assert torch.equal(m(uv, hs, ds, mode="fp32"), n(uv, hs, ds, mode="fp32"))
        assert torch.equal(m(uv, hs, ds, mode="fp32", sampler="grid"), n(uv, hs, ds))


def test_fp32_mode_keeps_the_learned_clamps():
    """Once the scales are learned (eval), mode fp32 rounds nothing but clamps each layer's
    input to ±127 of its scale, as the quantizer does: the same as that chain by hand, and not
    the unclamped network where a feature lies beyond the clamp."""
    m = TriplePlaneModel(16, 8, quant="int8", seed=1)
    m.eval()
    s_in, _ = m.quant_scales()
    f = torch.rand(200, 24) * 2 - 1
    f[:20] *= 400 * float(s_in[0])                  # beyond layer 1's clamp
    with torch.no_grad():
        x = f
        for s, lin in zip(s_in, m.linears):
            x = torch.relu(torch.clamp(x, -127 * float(s), 127 * float(s)) @ lin.weight.T)
        got = m.mlp(f, mode="fp32")
        plain = f
        for lin in m.linears:
            plain = torch.relu(plain @ lin.weight.T)
    torch.testing.assert_close(got, x, rtol=1e-6, atol=1e-7)
    assert not torch.allclose(got[:20], plain[:20])


def test_lr_schedule_restarts():
    f = lambda t: lr_at(t, 5e-4, 5e-5, 20, 2)   # noqa: E731
    assert f(0) == pytest.approx(5e-4)
    assert f(10) == pytest.approx((5e-4 + 5e-5) / 2)
    assert f(19.9999) == pytest.approx(5e-5, rel=1e-3)
    for restart in (20, 60, 140, 300):
        assert f(restart) == pytest.approx(5e-4)
        assert f(restart - 1e-4) == pytest.approx(5e-5, rel=1e-3)
    assert f(40) == pytest.approx((5e-4 + 5e-5) / 2)     # middle of the 40-epoch period
    assert math.isclose(f(100), (5e-4 + 5e-5) / 2)


def test_lr_schedule_of_the_quantization_aware_fine_tune():
    """train.qat_lr: from the first quantization-aware epoch one cosine of its own, qat_lr down
    to lr_min at the last epoch; before it, and with qat_lr 0 or no float pretraining, the
    restarts' schedule."""
    import dataclasses

    from pipeline.config import load_config
    tc = dataclasses.replace(load_config("default").train, epochs=60, lr_max=8e-3, lr_min=8e-4,
                             restart_first=20, restart_mult=2, qat_start=0.75, qat_lr=2e-3)
    start = qat_start_epoch(tc)
    assert start == 45
    for t in (0.0, 10.0, 20.0, 44.99):
        assert schedule_lr(tc, t, start) == lr_at(t, 8e-3, 8e-4, 20, 2)
    assert schedule_lr(tc, 45, start) == pytest.approx(2e-3)
    assert schedule_lr(tc, 52.5, start) == pytest.approx((2e-3 + 8e-4) / 2)
    assert schedule_lr(tc, 59.9999, start) == pytest.approx(8e-4, rel=1e-6)
    for other in (dataclasses.replace(tc, qat_lr=0.0), dataclasses.replace(tc, qat_start=0.0)):
        for t in (0.0, 45.0, 52.5):
            assert schedule_lr(other, t, qat_start_epoch(other)) == lr_at(t, 8e-3, 8e-4, 20, 2)


_BREVITAS_PAST_STATISTICS: dict = {}


def _past_statistics(seed: int = 5, n: int = 16, bits: int = 8, weight_scale: str = "tensor"):
    """Two identical int8 models (a: Brevitas modules, b: fused loop; the output layer's input
    of `bits` bits; weight scales per layer or per row) after Brevitas's 300 statistics steps.
    Brevitas's model does not depend on the fused loop's torch-ops or native path, so its 300
    steps run once per session and each call gets a deep copy."""
    import copy

    key = (seed, n, bits, weight_scale)
    cached = _BREVITAS_PAST_STATISTICS.get(key)
    a = copy.deepcopy(cached) if cached is not None else \
        TriplePlaneModel(n, 8, quant="int8", seed=seed, output_input_bits=bits, weight_scale=weight_scale)
    b = TriplePlaneModel(n, 8, quant="int8", seed=seed, output_input_bits=bits, weight_scale=weight_scale)
    b.use_fast_stats(True)
    FUSED.ensure(True)
    g = torch.Generator().manual_seed(8)
    with torch.no_grad():
        for _ in range(300):
            uv, hs, ds = (torch.rand(256, 2, generator=g) for _ in range(3))
            if cached is None:
                a(uv, hs, ds, mode="brevitas", sampler="gather")
            b(uv, hs, ds, mode="fused")
    if cached is None:
        _BREVITAS_PAST_STATISTICS[key] = copy.deepcopy(a)
    for m in (a, b):
        for ident in m.idents:
            assert ident.act_quant.fused_activation_quant_proxy.tensor_quant.scaling_impl.counter == 300
    return a, b, g


@pytest.mark.parametrize("bits,weight_scale", BITS_AND_WEIGHT_SCALES)
def test_fused_loop_after_statistics_phase_matches_brevitas(native, bits, weight_scale):
    """Past the statistics steps the fused loop is one autograd node (torch ops) or one native
    call (MLP, loss and gradients): forward values bit-identical to Brevitas's modules (torch
    node), loss and gradients to float rounding (both); with an int8 or a 12-bit output-layer
    input, one weight scale per layer or per output row."""
    a, b, g = _past_statistics(bits=bits, weight_scale=weight_scale)
    if weight_scale == "row":
        assert b.linears[1].quant_weight().scale.numel() == b.sizes[2]
    uv, hs, ds = (torch.rand(4096, 2, generator=g) for _ in range(3))
    y = torch.rand(4096, 3, generator=g)
    for step in range(2):
        pa = a(uv, hs, ds, mode="brevitas", sampler="gather")
        pb = b(uv, hs, ds, mode="fused")
        assert b.scales_learned()
        assert torch.equal(pa, pb)
        a.zero_grad()
        b.zero_grad()
        la = (pa - y).abs().mean()
        lb = b.l1_loss(uv, hs, ds, y, mode="fused")
        assert abs(float(la.detach()) - float(lb.detach())) <= 1e-6 * float(la.detach())
        la.backward()
        lb.backward()
        for (na, qa), (_, qb) in zip(a.named_parameters(), b.named_parameters()):
            if qa.grad is not None:
                _grads_close(qb.grad, qa.grad, na, flips=native)


def _dyadic(g, shape, lo, hi, scale):
    return torch.randint(lo, hi + 1, shape, generator=g).float() * scale


@pytest.mark.parametrize("out_qmax", [127, 2047])   # the output layer's input: int8 or 12-bit
@pytest.mark.parametrize("hidden", HIDDEN_WIDTHS)
def test_native_mlp_step_matches_torch_node(hidden, out_qmax, eager_fake_quant):
    """The native step against the torch node, on inputs where every forward value is exact
    in float32 whatever the summation order (features, weights and scales are small dyadic
    numbers): the quantized values, ReLU and clamp masks are then the same, so loss and
    gradients agree to the rounding of the backward's sums. Features reach past the clamp;
    batches that are not a multiple of the native block and a single sample are included;
    two calls give the same bytes. The torch node runs the eager fake-quant functions, which
    the compiled ones equal bit for bit (FUSED._compile checks it, and
    test_fused_fake_quant_matches_brevitas): a compile per shape here cost a fresh checkout
    about a minute."""
    if NATIVE.load() is None:
        pytest.skip("native training library unavailable")
    g = torch.Generator().manual_seed(11)
    for b in (4096, 1037, 1):
        f = _dyadic(g, (b, 24), -200, 200, 2.0 ** -6).requires_grad_()    # z = f/s0 up to ±200
        y = _dyadic(g, (b, 3), 0, 64, 2.0 ** -6)
        h = hidden
        w = [_dyadic(g, shape, -8, 8, 2.0 ** -5) for shape in ((h, 24), (h, h), (h, h))]
        w.append(_dyadic(g, (3, h), -2, 8, 2.0 ** -5))
        # The last scale puts the output layer's input past its clamp (127 or 2047 steps).
        s = [torch.tensor(v) for v in (2.0 ** -6, 2.0 ** -5, 2.0 ** -4, 2.0 ** (-9 if out_qmax == 127 else -13))]
        qm = (127, 127, 127, out_qmax)
        leaves = [f, *[x.requires_grad_() for x in w], *[x.requires_grad_() for x in s]]

        def grads(fn):
            for t in leaves:
                t.grad = None
            loss = fn()
            loss.backward()
            return float(loss), [t.grad.clone() for t in leaves]

        lt, gt = grads(lambda: (quant_mlp(f, s, w, qm) - y).abs().mean())
        ln, gn = grads(lambda: quant_mlp_l1(f, y, s, w, 0, out_qmax))
        ln2, gn2 = grads(lambda: quant_mlp_l1(f, y, s, w, 0, out_qmax))
        if b > 1:   # the clamp of the output layer's input is reached, and not everywhere
            with torch.no_grad():
                x = f
                for l in range(3):
                    x = torch.relu(fake_quant(x, s[l], relu=False) @ w[l].t())
                z = x / s[3]
            assert 0 < float((z > out_qmax + 0.5).float().mean()) < 0.5
        assert ln == ln2 and all(torch.equal(x, z) for x, z in zip(gn, gn2))   # deterministic
        assert abs(lt - ln) <= 1e-6 * abs(lt)
        for k, (x, z) in enumerate(zip(gt, gn)):
            assert x.shape == z.shape
            top = float(x.abs().max())
            # A scale's gradient is one sum of up to 10⁵ terms of both signs: 1e-4 of it.
            rel = 1e-4 if x.numel() == 1 else 1e-5
            assert float((x - z).abs().max()) <= rel * top + 1e-12, f"leaf {k} (batch {b})"


@pytest.mark.parametrize("hidden", HIDDEN_WIDTHS)
def test_native_layer_forward_and_statistic(hidden):
    """The statistics-phase layer forward: a = fq(x)·Wᵀ as the torch ops compute it (to the
    last bits of the sums), and the m-th largest relu(a) with an index that points at it,
    equal to topk over the same a."""
    if NATIVE.load() is None:
        pytest.skip("native training library unavailable")
    from train.fastpath import native_layer_forward
    g = torch.Generator().manual_seed(13)
    for n_in, relu, b in ((24, False, 4096), (hidden, True, 1037), (hidden, True, 1)):
        x = torch.randn(b, n_in, generator=g) * 0.4
        w = torch.randn(hidden, n_in, generator=g) * 0.3
        s = 0.9 / 127
        a, value, index = native_layer_forward(x, s, w, relu, 6 if b > 1 else 1)
        ref = torch.mm(fake_quant(x, torch.tensor(s), relu), w.t())
        torch.testing.assert_close(a, ref, rtol=1e-5, atol=1e-6)
        m = 6 if b > 1 else 1
        top = torch.topk(torch.relu(a).reshape(-1), m)[0][-1]
        assert value == float(top) and float(torch.relu(a).reshape(-1)[index]) == value


def test_native_mlp_step_propagates_non_finite():
    """A NaN feature must reach the loss (the trainer then skips the step), as it does through
    torch's ReLU and clamp; an infinite one clamps to ±127 like Brevitas."""
    if NATIVE.load() is None:
        pytest.skip("native training library unavailable")
    w = [torch.full((o, i), 0.05) for o, i in ((32, 24), (32, 32), (32, 32), (3, 32))]
    s = [torch.tensor(0.01)] * 4
    f = torch.rand(64, 24)
    y = torch.zeros(64, 3)
    assert torch.isfinite(quant_mlp_l1(f, y, s, w))
    f[7, 3] = float("nan")
    assert torch.isnan(quant_mlp_l1(f, y, s, w))
    f[7, 3] = float("inf")
    ref = (quant_mlp(f, s, w) - y).abs().mean()
    got = quant_mlp_l1(f, y, s, w)
    assert torch.isfinite(got) and abs(float(got) - float(ref)) <= 1e-6 * float(ref)


def test_gather_sampler_is_the_emulator_fetch(native):
    """The training sampler (native or torch ops) gives the emulator's features bit for bit
    for finite coordinates inside and outside [0,1]; its backward is the adjoint of the fetch
    (checked against torch's autograd of the same blend, and close to grid_sample's)."""
    g = torch.Generator().manual_seed(12)
    planes = [torch.randn(8, n, n, generator=g).requires_grad_() for n in (6, 10, 7)]
    coords = [torch.rand(3000, 2, generator=g) * 1.6 - 0.3 for _ in range(3)]
    edges = torch.tensor([[0.0, 0.0], [1.0, 1.0], [-1e-9, 0.5], [0.999999, 0.5], [5.25, -3.5]])
    coords = [torch.cat([c, edges]) for c in coords]
    f = sample_planes(*planes, *coords)
    ref = np.concatenate([fetch_bilinear(p.detach().numpy(), c.numpy(), w)
                          for p, c, w in zip(planes, coords, (False, True, False))], axis=1)
    assert np.array_equal(f.detach().numpy(), ref)
    up = torch.randn(f.shape, generator=g)
    (f * up).sum().backward()
    got = [p.grad.clone() for p in planes]
    for k, (p, c, w) in enumerate(zip(planes, coords, (False, True, False))):
        q = p.detach().clone().requires_grad_()
        (fetch_forward_reference(q, c, w) * up[:, 8 * k:8 * k + 8]).sum().backward()
        torch.testing.assert_close(got[k], q.grad, rtol=1e-5, atol=1e-5)
        r = p.detach().clone().requires_grad_()
        (sample_plane(r, c, w) * up[:, 8 * k:8 * k + 8]).sum().backward()
        torch.testing.assert_close(got[k], r.grad, rtol=1e-3, atol=1e-3)


def test_native_sampler_non_finite_coordinate_gives_zero():
    if NATIVE.load() is None:
        pytest.skip("native training library unavailable")
    planes = [torch.ones(8, 4, 4, requires_grad=True) for _ in range(3)]
    c = torch.tensor([[0.5, 0.5], [float("nan"), 0.5], [0.25, float("inf")]])
    f = sample_planes(*planes, c, c, c)
    assert torch.equal(f[0], torch.ones(24)) and torch.equal(f[1:], torch.zeros(2, 24))
    f.sum().backward()
    # only the valid sample spreads gradient: weights summing to 1, for each of 8 channels
    assert all(float(p.grad.sum()) == pytest.approx(8.0) for p in planes)


@pytest.mark.parametrize("loss_space", [1, 2, 3, 5, 7])
def test_native_display_loss_matches_torch(loss_space):
    """train.loss=display: the native step's map of the prediction (train_cpu.cpp loss_map)
    against autograd through fastpath.loss_map on the torch node, for a linear (1), a log1p
    (2) and a sqrt (3) model; values span the sRGB toe, the curve and the log tail above 1.
    display_l2 (5, 7): the squared error after the same map."""
    if NATIVE.load() is None:
        pytest.skip("native training library unavailable")
    from train.fastpath import loss_map
    g = torch.Generator().manual_seed(21)
    b = 2048
    f = (torch.rand(b, 24, generator=g) * 2).requires_grad_()
    w = [torch.randn(s, generator=g) * 0.3 for s in ((32, 24), (32, 32), (32, 32))]
    w.append(torch.rand(3, 32, generator=g) * 0.2)
    s = [torch.tensor(v) for v in (0.02, 0.05, 0.05, 0.05)]
    y = loss_map(torch.rand(b, 3, generator=g) * 3, loss_space)
    leaves = [f, *[x.requires_grad_() for x in w]]

    def grads(fn):
        for t in leaves:
            t.grad = None
        loss = fn()
        loss.backward()
        return float(loss.detach()), [t.grad.clone() for t in leaves]

    from train.fastpath import loss_of
    with FUSED.eager():   # the torch node's reference: its eager functions (see native)
        lt, gt = grads(lambda: loss_of(loss_map(quant_mlp(f, s, w), loss_space) - y, loss_space))
    ln, gn = grads(lambda: quant_mlp_l1(f, y, s, w, loss_space))
    assert abs(lt - ln) <= 1e-5 * abs(lt)
    for x, z in zip(gt, gn):
        assert float((x - z).abs().max()) <= 1e-3 * float(x.abs().max()) + 1e-9


def test_display_map_is_the_srgb_curve_with_a_log_tail():
    from pipeline.metrics import srgb_encode
    from train.fastpath import display_map
    x = torch.linspace(0, 1, 1001, dtype=torch.float64)
    np.testing.assert_allclose(display_map(x).numpy(), srgb_encode(x.numpy()), atol=1e-12)
    hi = torch.tensor([1.0, 2.0, 100.0], dtype=torch.float64)
    np.testing.assert_allclose(display_map(hi).numpy(), 1 + 1.055 / 2.4 * np.log(hi.numpy()))
