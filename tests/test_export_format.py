"""Export folder format (train/export_format.py): round trip, stored bit patterns, the layout
formulas of its format block, generated header, determinism, and refusal of bad folders."""
from __future__ import annotations

import json
import re
import struct

import numpy as np
import pytest

from pipeline.formats import export as ef

META = {"lift": "orthographic", "output_space": "linear", "dataset_hash": "d" * 64,
        "config_hash": "c" * 64, "resolution": 8}


def _arrays(seed=0, res=8, hd=4):
    rng = np.random.default_rng(seed)
    sizes = [24, 32, 32, 32, 3]
    w = [rng.integers(-127, 128, (sizes[l + 1], sizes[l])).astype(np.int8) for l in range(4)]
    s_in = rng.uniform(0.001, 0.1, 4).astype(np.float32)
    s_w = [rng.uniform(0.001, 0.1, sizes[l + 1]).astype(np.float32) for l in range(4)]   # per output row
    planes = [rng.normal(size=(8, n, n)).astype(np.float32) for n in (res, hd, hd)]
    return w, s_in, s_w, planes


@pytest.fixture
def export(tmp_path):
    w, s_in, s_w, planes = _arrays()
    ef.write_export(tmp_path / "exp", w, s_in, s_w, *planes, META)
    return tmp_path / "exp", (w, s_in, s_w, planes)


def test_round_trip_and_scales(export):
    folder, (w, s_in, s_w, planes) = export
    m = ef.load(folder)
    assert m.layer_sizes == (24, 32, 32, 32, 3)
    for a, b in zip(w, m.weights):
        assert a.dtype == b.dtype == np.int8 and np.array_equal(a, b)
    for a, b in zip(planes, (m.plane_u, m.plane_h, m.plane_d)):
        assert np.array_equal(a.view(np.uint32), b.view(np.uint32))
    assert m.format_version == 4 and np.array_equal(m.s_in, s_in)
    assert all(np.array_equal(a, b) for a, b in zip(m.s_w, s_w))
    # inv_s_in and deq are fp32 operations done once at export (docs/contract.md): deq per row.
    assert np.array_equal(m.inv_s_in, np.float32(1) / s_in)
    for l in range(4):
        assert m.deq[l].dtype == np.float32 and np.array_equal(m.deq[l], s_in[l] * s_w[l])
    model = json.loads((folder / "model.json").read_text())
    for l, e in enumerate(model["layers"]):
        for key, arr in (("s_in", s_in), ("inv_s_in", m.inv_s_in)):
            assert int(e[key + "_hex"], 16) == int(arr[l:l + 1].view(np.uint32)[0])
            assert np.float32(e[key]) == arr[l]
        for key, arr in (("s_w", s_w[l]), ("deq", m.deq[l])):      # one per output row
            assert [int(h, 16) for h in e[key + "_hex"]] == arr.view(np.uint32).tolist()
            assert np.array_equal(np.array(e[key], np.float32), arr)
    assert model["planes"]["u"]["addressing"] == "wrap" and model["planes"]["h"]["addressing"] == "clamp"
    assert model["input_order"] == ["h", "u", "d"] and model["output_space"] == "linear"
    assert model["dataset_hash"] == META["dataset_hash"] and model["config_hash"] == META["config_hash"]


def test_binary_layout_formulas(export):
    """The index formulas written in the format block, checked against raw bytes."""
    folder, (w, _, _, planes) = export
    raw = (folder / "weights.i8").read_bytes()
    assert len(raw) == 2912 == 24 * 32 + 32 * 32 + 32 * 32 + 32 * 3
    offs = [0, 768, 1792, 2816]
    rng = np.random.default_rng(1)
    for l, off in enumerate(offs):
        out_n, in_n = w[l].shape
        for _ in range(20):
            o, i = rng.integers(out_n), rng.integers(in_n)
            assert struct.unpack("b", raw[off + o * in_n + i:off + o * in_n + i + 1])[0] == w[l][o, i]
        # dp4a word (off + o*IN)/4 + g holds inputs 4g..4g+3, little-endian.
        o, g = out_n - 1, in_n // 4 - 1
        word = struct.unpack("<i", raw[off + o * in_n + 4 * g: off + o * in_n + 4 * g + 4])[0]
        b = [(word >> (8 * k)) & 0xff for k in range(4)]
        assert [x - 256 if x > 127 else x for x in b] == list(w[l][o, 4 * g:4 * g + 4])
    for name, plane in zip("uhd", planes):
        data = np.frombuffer((folder / f"plane_{name}.f32").read_bytes(), "<f4")
        c_n, rows, cols = plane.shape
        for c, y, x in [(0, 0, 0), (5, rows - 1, 1), (7, 1, cols - 1), (3, rows // 2, cols // 3)]:
            assert data[((c // 4) * rows + y) * cols * 4 + x * 4 + c % 4] == plane[c, y, x]


def test_header_matches_json(export):
    folder, _ = export
    m = ef.load(folder)
    text = (folder / "quant_params.h").read_text()
    assert "#ifndef QTP_QUANT_PARAMS_H" in text and text.rstrip().endswith("#endif /* QTP_QUANT_PARAMS_H */")
    defs = dict(re.findall(r"#define (QTP_\w+) (0x[0-9a-f]+|\d+)u?", text))
    for l in range(4):
        assert int(defs[f"QTP_INV_S_IN_{l}_BITS"], 16) == int(m.inv_s_in[l:l + 1].view(np.uint32)[0])
        assert f"QTP_DEQ_{l}_BITS" not in defs      # format 4: one per output row only
        for j in range(m.layer_sizes[l + 1]):
            assert int(defs[f"QTP_DEQ_{l}_{j}_BITS"], 16) == int(m.deq[l][j:j + 1].view(np.uint32)[0])
            assert int(defs[f"QTP_S_W_{l}_{j}_BITS"], 16) == int(m.s_w[l][j:j + 1].view(np.uint32)[0])
    assert int(defs["QTP_WEIGHT_BYTES"]) == 2912 and int(defs["QTP_PLANE_U_ROWS"]) == 8
    assert "inline constexpr float deq_3[3] = {" in text


def test_one_weight_scale_per_layer_in_older_formats(tmp_path):
    """Format 3 holds one weight scale per layer: the loader gives it to every row (the same
    arithmetic as format 4 with equal rows), and the writer refuses rows that differ."""
    w, s_in, s_w, planes = _arrays()
    per_layer = np.array([r[0] for r in s_w], np.float32)
    ef.write_export(tmp_path / "v3", w, s_in, per_layer, *planes, META, format_version=3)
    ef.write_export(tmp_path / "v4", w, s_in, per_layer, *planes, META, format_version=4)
    m3, m4 = ef.load(tmp_path / "v3"), ef.load(tmp_path / "v4")
    e3 = json.loads((tmp_path / "v3" / "model.json").read_text())["layers"]
    assert all(isinstance(e["deq"], float) for e in e3)
    text3 = (tmp_path / "v3" / "quant_params.h").read_text()
    assert "#define QTP_DEQ_1_BITS" in text3 and "QTP_DEQ_1_0_BITS" not in text3
    # The order every format 1-3 header on disk has (the loader compares headers byte for byte).
    order = re.findall(r"#define (QTP_(?:S_IN|S_W|INV_S_IN|DEQ)_1_BITS)", text3)
    assert order == ["QTP_S_IN_1_BITS", "QTP_S_W_1_BITS", "QTP_INV_S_IN_1_BITS", "QTP_DEQ_1_BITS"]
    for l in range(4):
        assert m3.deq[l].shape == (m3.layer_sizes[l + 1],)
        assert np.array_equal(m3.deq[l], m4.deq[l]) and np.all(m3.deq[l] == s_in[l] * per_layer[l])
    with pytest.raises(ef.ExportError, match="per output row"):
        ef.write_export(tmp_path / "bad", w, s_in, s_w, *planes, META, format_version=3)
    short = [r[:-1] if l == 2 else r for l, r in enumerate(s_w)]
    with pytest.raises(ef.ExportError, match="layer 2 s_w has 31 values for 32 output rows"):
        ef.write_export(tmp_path / "bad2", w, s_in, short, *planes, META)


def test_deterministic_bytes(tmp_path):
    w, s_in, s_w, planes = _arrays(3)
    for d in ("a", "b"):
        ef.write_export(tmp_path / d, w, s_in, s_w, *planes, META)
    for f in ("model.json", "weights.i8", "plane_u.f32", "plane_h.f32", "plane_d.f32", "quant_params.h"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def _tamper_byte(path, offset=0):
    b = bytearray(path.read_bytes())
    b[offset] ^= 0x01
    path.write_bytes(bytes(b))


@pytest.mark.parametrize("case,fname,pattern", [
    ("missing", "plane_h.f32", "missing"),
    ("checksum", "weights.i8", "sha256"),
    ("truncated", "plane_u.f32", "size"),
    ("version", "model.json", "format_version"),
    ("header", "quant_params.h", "does not match"),
    ("hex", "model.json", "disagrees"),
    ("no_model", "model.json", "missing"),
])
def test_refuses_bad_folder(export, case, fname, pattern):
    folder, _ = export
    p = folder / fname
    if case in ("missing", "no_model"):
        p.unlink()
    elif case == "checksum":
        _tamper_byte(p, 100)
    elif case == "truncated":
        p.write_bytes(p.read_bytes()[:-4])
    elif case == "version":
        m = json.loads(p.read_text())
        m["format_version"] = 99
        p.write_text(json.dumps(m))
    elif case == "header":
        # A consistent-looking edit: new text and a matching checksum in model.json.
        text = p.read_text().replace("QTP_OUTPUT_LOG1P 0", "QTP_OUTPUT_LOG1P 1")
        p.write_text(text)
        m = json.loads((folder / "model.json").read_text())
        m["files"][fname] = {"sha256": ef.sha256_bytes(text.encode()), "size": len(text.encode())}
        (folder / "model.json").write_text(json.dumps(m))
    elif case == "hex":
        m = json.loads(p.read_text())
        m["layers"][1]["deq"][5] = m["layers"][1]["deq"][5] * 2
        p.write_text(json.dumps(m))
    with pytest.raises(ef.ExportError, match=pattern) as e:
        ef.load(folder)
    assert fname in str(e.value)


def test_writer_rejects_bad_arrays(tmp_path):
    w, s_in, s_w, planes = _arrays()
    bad = [x.copy() for x in w]
    bad[2][0, 0] = -128
    with pytest.raises(ef.ExportError, match="-128"):
        ef.write_export(tmp_path / "x", bad, s_in, s_w, *planes, META)
    with pytest.raises(ef.ExportError, match="s_in"):
        ef.write_export(tmp_path / "x", w, np.float32([0.1, 0, 0.1, 0.1]), s_w, *planes, META)
    with pytest.raises(ef.ExportError, match="meta lacks"):
        ef.write_export(tmp_path / "x", w, s_in, s_w, *planes, {"lift": "orthographic"})
    p = [x.copy() for x in planes]
    p[0][0, 0, 0] = np.nan
    with pytest.raises(ef.ExportError, match="plane_u"):
        ef.write_export(tmp_path / "x", w, s_in, s_w, *p, META)
    assert not (tmp_path / "x" / "model.json").exists()


def test_height_field_round_trip_and_its_checks(tmp_path):
    """The optional height field: stored as written, its coarse level the per-cell maximum
    computed independently here, and a height or coarse file that disagrees is refused."""
    w, s_in, s_w, planes = _arrays()
    rng = np.random.default_rng(4)
    height = rng.uniform(0.0, 0.02, (40, 40)).astype(np.float32)   # 2×2 coarse cells of 32
    ef.write_export(tmp_path / "h", w, s_in, s_w, *planes, META, height=height)
    m = ef.load(tmp_path / "h")
    assert np.array_equal(m.height, height) and m.height_coarse.shape == (2, 2)
    for i in range(2):
        for j in range(2):
            block = height[max(32 * i - 1, 0):32 * i + 33, max(32 * j - 1, 0):32 * j + 33]
            assert m.height_coarse[i, j] == block.max()
    hm = m.model_json["height"]
    assert hm["rows"] == 40 and hm["coarse_cell"] == 32 and hm["h_max"] == float(height.max())
    # Without a height the export has none, and its files are those of before.
    ef.write_export(tmp_path / "flat", w, s_in, s_w, *planes, META)
    assert ef.load(tmp_path / "flat").height is None
    assert not (tmp_path / "flat" / "height.f32").exists()
    # A coarse level that is not the maximum, rewritten with a consistent checksum: refused.
    folder = tmp_path / "h"
    bad = np.zeros((2, 2), "<f4").tobytes()
    (folder / "height_coarse.f32").write_bytes(bad)
    doc = json.loads((folder / "model.json").read_text())
    import hashlib
    doc["files"]["height_coarse.f32"]["sha256"] = hashlib.sha256(bad).hexdigest()
    (folder / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ef.ExportError, match="height_coarse.f32: is not the coarse level"):
        ef.load(folder)
    with pytest.raises(ef.ExportError, match="height must be float"):
        ef.write_export(tmp_path / "x", w, s_in, s_w, *planes, META, height=np.zeros((4, 5)))


def test_height_synthesis_tables_round_trip_and_their_checks(tmp_path):
    """Format 2 with a height field stores the height's own Gaussianized field and LUT: its
    ranks are the height's (checked here by sorting), the LUT spans the height's range, the
    synthesized height uses U's offsets, and a table that disagrees with height.f32 is refused.
    An export without the tables (written before them) loads with the same tables computed."""
    import hashlib

    from pipeline import synthesis as syn

    w, s_in, s_w, planes = _arrays()
    rng = np.random.default_rng(5)
    height = rng.gamma(2.0, 0.004, (40, 40)).astype(np.float32)
    ef.write_export(tmp_path / "h", w, s_in, s_w, *planes, META, height=height)
    m = ef.load(tmp_path / "h")
    g, lut = m.height_synth
    assert g.shape == height.shape and lut.shape == (m.synthesis.lut.shape[1],)
    assert np.array_equal(np.argsort(g, axis=None, kind="stable"),
                          np.argsort(height, axis=None, kind="stable"))
    assert np.all(np.diff(lut) >= 0) and height.min() <= lut[0] and lut[-1] <= height.max()
    hs = m.height_synthesis()
    assert np.array_equal(hs.offsets, m.synthesis.offsets) and hs.tile_scale == m.synthesis.tile_scale
    z = hs(rng.uniform(-3, 3, (5000, 2)).astype(np.float32))
    assert z.min() >= height.min() and z.max() <= height.max()
    # Without the tables (an older export), the loader computes the same ones.
    folder = tmp_path / "h"
    doc = json.loads((folder / "model.json").read_text())
    old = json.loads(json.dumps(doc))
    for k in ("synth_file", "synth_lut_file", "synth_lut_size"):
        del old["height"][k]
    for name in ef.HEIGHT_SYNTH_FILES.values():
        del old["files"][name]
    (folder / "model.json").write_text(json.dumps(old))
    m_old = ef.load(folder)
    assert all(np.array_equal(a, b) for a, b in zip(m_old.height_synth, m.height_synth))
    # A table that is not height.f32's, with a consistent checksum: refused, naming the file.
    bad = np.ascontiguousarray(g[::-1], "<f4").tobytes()
    (folder / "height_synth.f32").write_bytes(bad)
    doc["files"]["height_synth.f32"]["sha256"] = hashlib.sha256(bad).hexdigest()
    (folder / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ef.ExportError, match="height_synth.f32: is not the synthesis table"):
        ef.load(folder)
    # Format 1 has no synthesis, so no height tables.
    per_layer = [r[0] for r in s_w]      # format 1: one weight scale per layer
    ef.write_export(tmp_path / "v1", w, s_in, per_layer, *planes, META, format_version=1, height=height)
    m1 = ef.load(tmp_path / "v1")
    assert m1.height_synth is None and not (tmp_path / "v1" / "height_synth.f32").exists()
    with pytest.raises(ef.ExportError, match="no synthesis"):
        m1.height_synthesis()
    assert isinstance(syn.synthesize_height(height, m.synthesis), syn.HeightSynthesis)
