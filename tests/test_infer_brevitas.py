"""Emulator against Brevitas fake-quant on the same features: int8 activations equal in at least
99.99% of values, outputs within one output step except where an activation flipped (a rounding
tie, since Brevitas divides by the scale in float and the contract multiplies by inv_s)."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("brevitas")

from infer_cuda import emulator as emu            # noqa: E402
from pipeline.formats.export import write_export       # noqa: E402


@pytest.fixture(scope="module", params=["tensor", "row"])
def brevitas_export(tmp_path_factory, request):
    """An export of a Brevitas model with one weight scale per layer, and with one per output
    row (Brevitas's per-channel quantizer)."""
    from train.model import TriplePlaneModel

    torch.manual_seed(0)
    model = TriplePlaneModel(resolution=16, hd_resolution=8, channels=8, hidden=32, quant="int8", seed=3,
                             weight_scale=request.param)
    # Larger plane values than the init, so the activations spread over the int8 range.
    with torch.no_grad():
        for p in (model.plane_u, model.plane_h, model.plane_d):
            p.mul_(8.0)
    # Training-mode forwards let Brevitas collect its activation statistics (its scale init).
    model.train()
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for _ in range(20):
            uv, hs, ds = (torch.rand(4096, 2, generator=gen) for _ in range(3))
            model(uv, hs, ds)
    model.eval()
    s_in, s_w = model.quant_scales()
    u, h, d = model.planes_numpy()
    folder = tmp_path_factory.mktemp("brevitas") / "export"
    write_export(folder, model.int_weights(), s_in, s_w, u, h, d,
                 {"lift": "orthographic", "output_space": "linear", "dataset_hash": "test",
                  "config_hash": "test", "resolution": 16})
    return model, folder


def test_emulator_matches_brevitas_fake_quant(brevitas_export):
    model, folder = brevitas_export
    em = emu.load(folder, impl="numpy")
    rng = np.random.default_rng(7)
    n = 200_000
    uv, h2, d2 = (rng.uniform(0, 1, (n, 2)).astype(np.float32) for _ in range(3))
    f = em.features(uv, h2, d2)
    trace = em.mlp_trace(f, "fp32")

    # Brevitas forward, reading each QuantIdentity's integer output (x_fq / s_in is an integer).
    s_in, _ = model.quant_scales()
    ints = []
    with torch.no_grad():
        x = torch.from_numpy(f)
        for l, (ident, lin) in enumerate(zip(model.idents, model.linears)):
            xq = ident(x)
            ints.append(torch.round(xq / float(s_in[l])).to(torch.int64).numpy())
            x = torch.relu(lin(xq))
        out_brevitas = x.numpy()

    flipped = np.zeros(n, bool)
    for l in range(4):
        q_emu = trace["q"][l].astype(np.int64)
        equal = q_emu == ints[l]
        assert equal.mean() >= 0.9999, f"layer {l}: {equal.mean():.6f} of int8 activations equal"
        if l == 0:   # same features, so a difference can only be a rounding tie: one step
            assert np.abs(q_emu - ints[l]).max() <= 1
        flipped |= ~equal.all(axis=1)
        nz = np.mean(q_emu != 0)
        assert nz > 0.2, f"layer {l}: only {nz:.3f} non-zero activations, test would be weak"
    if model.weight_scale == "row":     # the rows' scales differ, so each output has its own step
        assert len(set(em.model.deq[3].tolist())) == 3 and len(set(em.model.deq[1].tolist())) > 16
    step = np.asarray(em.model.deq[3], np.float64)   # each output channel's step
    diff = np.abs(trace["rgb"].astype(np.float64) - out_brevitas.astype(np.float64))
    far = (diff > step * 1.001).any(axis=1)
    assert not np.any(far & ~flipped), "outputs differ by more than one step without a flip"
    assert far.mean() <= 1e-3
    # The compiled path gives the emulator's bytes on these features too.
    got = emu.load(folder).mlp(f, "fp32")
    assert np.array_equal(got.view(np.uint32), trace["rgb"].view(np.uint32))
