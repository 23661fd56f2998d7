"""The output layer's wide input (train.output_input_bits, model.json in_bits, docs/contract.md):
the export format that carries it, the numpy reference against a second, plain integer
implementation, every compiled ISA against the reference byte for byte, and onnxruntime's
graphs."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bench.synthetic import random_export
from infer_cuda import emulator as emu
from pipeline import reference
from pipeline.formats import export as ef


def same_bytes(a, b) -> int:
    return int(np.count_nonzero(np.asarray(a).view(np.uint32) != np.asarray(b).view(np.uint32)))


def plain_mlp(model, f: np.ndarray, bits: int) -> np.ndarray:
    """The contract's network written out once more, in int64 and float32 scalars' numpy
    equivalents, without pipeline.reference's helpers: quantize with clamp (±127; the output
    layer's input ±(2^(bits-1) - 1)), integer products, relu, dequantize; linear output."""
    f = np.where(np.isfinite(f), f, np.float32(0)).astype(np.float32)
    n_layers = len(model.weights)
    q = np.rint(np.clip(f * model.inv_s_in[0], -127, 127)).astype(np.int64)
    for l, w in enumerate(model.weights):
        acc = q @ w.astype(np.int64).T
        a = np.maximum(acc, 0)
        y = a.astype(np.float32) * model.deq[l]
        if l == n_layers - 1:
            return y
        qmax = (1 << (bits - 1)) - 1 if l + 1 == n_layers - 1 else 127
        q = np.rint(np.clip(y * model.inv_s_in[l + 1], -qmax, qmax)).astype(np.int64)


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    d = tmp_path_factory.mktemp("wide")
    out = {}
    for hidden in reference.HIDDEN_WIDTHS:
        for bits in (9, 12):
            for space in ("linear", "log1p", "sqrt"):
                out[hidden, bits, space] = emu.load(random_export(
                    d / f"{hidden}_{bits}_{space}", seed=hidden + bits, output_space=space,
                    sizes=reference.layer_sizes(hidden), output_input_bits=bits))
    return out


def _features(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    f = rng.normal(0.0, 0.7, (n, 24)).astype(np.float32)
    f[:4, 3] = [np.nan, np.inf, -np.inf, 1e30]
    return f


def test_format_carries_the_bits(tmp_path):
    """Format 3 writes in_bits per layer and QTP_IN_BITS_<l> in the header; the loader gives them
    back; a wide input in format 2, a hidden layer not at 8 bits, 13 bits, a missing or edited
    in_bits are refused with the file named."""
    path = random_export(tmp_path / "m", output_input_bits=12)
    m = ef.load(path)
    assert m.format_version == 4 and m.in_bits == (8, 8, 8, 12)
    assert "#define QTP_IN_BITS_3 12" in (path / ef.HEADER_FILE).read_text()
    assert [e["in_bits"] for e in json.loads((path / ef.MODEL_JSON).read_text())["layers"]] == [8, 8, 8, 12]
    assert ef.load(random_export(tmp_path / "v2", format_version=2)).in_bits == (8, 8, 8, 8)
    with pytest.raises(ef.ExportError, match="needs format 3"):
        random_export(tmp_path / "bad2", format_version=2, output_input_bits=12)
    with pytest.raises(ef.ExportError, match="one of 8, 9, 10, 11, 12"):
        random_export(tmp_path / "bad13", output_input_bits=13)
    model_json = json.loads((path / ef.MODEL_JSON).read_text())
    for edit, what in ((lambda e: e[1].__setitem__("in_bits", 12), "every layer but the output"),
                       (lambda e: e[3].pop("in_bits"), "in_bits"),
                       (lambda e: e[3].__setitem__("in_bits", 10), "quant_params.h")):
        bad = json.loads(json.dumps(model_json))
        edit(bad["layers"])
        (path / ef.MODEL_JSON).write_text(json.dumps(bad))
        with pytest.raises(ef.ExportError, match=what) as err:
            ef.load(path)
        assert str(path) in str(err.value)


@pytest.mark.parametrize("bits", [9, 12])
def test_reference_equals_a_plain_integer_network(exports, bits):
    """pipeline.reference on a wide model against plain_mlp (int64 products, no packing): the
    same bytes; and the wide input matters (the same model read as int8 differs)."""
    em = exports[32, bits, "linear"]
    f = _features(5000, bits)
    want = plain_mlp(em.model, f, bits)
    assert same_bytes(em.mlp(f), want) == 0
    trace = em.mlp_trace(f)
    assert trace["qmax"][-1] == (1 << (bits - 1)) - 1 and trace["q"][-1].dtype == np.int16
    assert int(trace["q"][-1].max()) > 127
    assert same_bytes(plain_mlp(em.model, f, 8), want) > 0


@pytest.mark.parametrize("hidden", reference.HIDDEN_WIDTHS)
def test_compiled_isas_give_the_reference_bytes(exports, hidden):
    """Every ISA of the compiled path on wide models: features (batch sizes 1, 15, 16, 17 and
    one not a multiple of any block), network inputs with non-finite coordinates, directions,
    synthesized U, both dequant variants, every output space."""
    f = _features(1037, hidden)
    rng = np.random.default_rng(hidden)
    n = 3001
    uv = rng.uniform(-3, 3, (n, 2)).astype(np.float32)
    h2 = rng.uniform(-0.1, 1.1, (n, 2)).astype(np.float32)
    d2 = rng.uniform(0, 1, (n, 2)).astype(np.float32)
    uv[0], h2[1] = [np.nan, 0.5], [np.inf, 0.2]
    wo = rng.normal(size=(n, 3)).astype(np.float32)
    wi = rng.normal(size=(n, 3)).astype(np.float32)
    wo[0], wi[1] = [0, 0, 0], [np.nan, 0, 1]
    isas = ["scalar"] + [i for i in emu.supported_isas() if i != "scalar"]
    for bits in (9, 12):
        for space in ("linear", "log1p", "sqrt"):
            ref_em = exports[hidden, bits, space]
            model = ref_em.model
            numpy_em = emu.Emulator(model, "numpy")
            numpy_syn = emu.Emulator(model, "numpy", synthesis=True)
            for dequant in emu.DEQUANTS:
                want_f = numpy_em.mlp(f, dequant)
                want_i = numpy_em.infer(uv, h2, d2, dequant)
                want_d = numpy_em.evaluate(uv, wo, wi, dequant)
                want_s = numpy_syn.infer(uv, h2, d2, dequant)
                for isa in isas:
                    c = emu.Emulator(model, "compiled", isa=isa)
                    for k in (1, 15, 16, 17, 1037):
                        assert same_bytes(c.mlp(f[:k], dequant), want_f[:k]) == 0, (bits, space, dequant, isa, k)
                    assert same_bytes(c.infer(uv, h2, d2, dequant), want_i) == 0, (bits, space, isa)
                    assert same_bytes(c.evaluate(uv, wo, wi, dequant), want_d) == 0, (bits, space, isa)
                    cs = emu.Emulator(model, "compiled", isa=isa, synthesis=True)
                    assert same_bytes(cs.infer(uv, h2, d2, dequant), want_s) == 0, (bits, space, isa)


def test_compiled_clamps_at_the_wide_bound(tmp_path):
    """Scales that put most of the output layer's input past its clamp, and a model whose
    requantized values leave int32 (the checked path): still the reference's bytes."""
    path = random_export(tmp_path / "sat", saturate=0.5, output_input_bits=12)
    em = emu.load(path)
    f = _features(4096, 3)
    want = emu.Emulator(em.model, "numpy").mlp(f)
    assert np.mean(emu.Emulator(em.model, "numpy").mlp_trace(f)["q"][-1] == 2047) > 0.1
    for isa in emu.supported_isas():
        assert same_bytes(emu.Emulator(em.model, "compiled", isa=isa).mlp(f), want) == 0, isa
    m = em.model
    m.inv_s_in[3] = np.float32(1e30)      # in memory only: t far past 2^31
    want = emu.Emulator(m, "numpy").mlp(f)
    for isa in emu.supported_isas():
        assert same_bytes(emu.Emulator(m, "compiled", isa=isa).mlp(f), want) == 0, isa


def test_onnx_graphs_on_a_wide_model(exports):
    """onnxruntime's integer graph (the wide layer as a float product of integers) gives the
    emulator's bytes but for rare ties (QuantizeLinear divides by the scale); the Q/DQ graph is
    close."""
    pytest.importorskip("onnxruntime")
    from bench import onnx_peer

    em = exports[32, 12, "linear"]
    f = _features(20_000, 5)
    f = np.where(np.isfinite(f), f, 0).astype(np.float32)
    want = em.mlp(f)
    got = onnx_peer.session(em.model, threads=1, graph="integer").run(["rgb"], {"features": f})[0]
    assert np.mean(np.all(got.view(np.uint32) == want.view(np.uint32), axis=1)) > 0.99
    qd = onnx_peer.session(em.model, threads=1, graph="qcdq").run(["rgb"], {"features": f})[0]
    assert np.median(np.abs(qd - want)) <= 1e-3 * float(np.abs(want).max())
