"""The UBO2014 .btf reader (pipeline/formats/ubo2014.py) on files built by an independent writer
(tests/ubo_writer.py): every variant of the format read back to the precision of its scalar
type, an analytic BTF whose values and direction conventions are checked against the closed
form, and every malformed case refused with the byte offset and the field."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from pipeline.formats import ubo2014
from ubo_writer import BtfSpec, btf_bytes, header_bytes

EPS = {2: 1e-3, 4: 1e-6, 8: 1e-12}     # relative precision of each scalar type


def _angles(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(0, 1.3, n), rng.uniform(-np.pi, np.pi, n)], 1).astype(np.float32)


def _random_spec(seed: int = 0, n: int = 4, w: int = 5, h: int = 3, k: int = 2, **kw) -> BtfSpec:
    rng = np.random.default_rng(seed)
    ang = _angles(n, seed)
    return BtfSpec(view_angles=ang, light_angles=_angles(n, seed + 1), width=w, height=h,
                   u=[rng.normal(size=(n * n, k)) for _ in range(3)],
                   svt=[rng.normal(size=(w * h, k)) for _ in range(3)], **kw)


def _write(tmp_path, spec: BtfSpec, name="m.btf"):
    p = tmp_path / name
    p.write_bytes(btf_bytes(spec))
    return p


@pytest.mark.parametrize("scalar", [2, 4, 8])
@pytest.mark.parametrize("rotations", [False, True])
@pytest.mark.parametrize("version", [1, 2, 3, 4])
def test_round_trip(tmp_path, scalar, rotations, version):
    rot = np.tile(np.eye(3, dtype=np.float32), (6, 1, 1)) * 0.5 if rotations else None
    spec = _random_spec(seed=version, scalar=scalar, rotations=rot, version=version)
    b = ubo2014.read(_write(tmp_path, spec))
    assert (b.n_views, b.n_lights, b.width, b.height) == (4, 4, 5, 3)
    assert b.version == version and b.rotations_present == rotations
    assert np.array_equal(b.view_angles, spec.view_angles) and np.array_equal(b.light_angles, spec.light_angles)
    if rotations:
        assert np.array_equal(b.rotations, rot)
    if version > 3:
        assert b.channel_names == ["R", "G", "B"] and b.xml == "<btf/>"
    assert b.fields == ("measurement", "material", "device")
    dt = {2: np.float16, 4: np.float32, 8: np.float64}[scalar]
    for view in range(4):
        for light in range(4):
            got = b.channel_values(view, light)
            for c in range(3):
                # The writer's stored (rounded) matrices, multiplied in float64.
                u = spec.u[c].astype(dt).astype(np.float64)[view * 4 + light]
                want = (spec.svt[c].astype(dt).astype(np.float64) @ u).reshape(3, 5)
                scale = np.abs(spec.svt[c]).sum(1).max() * np.abs(u).max()
                assert np.max(np.abs(got[..., c] - want)) <= EPS[scalar] * scale


# Forward colour transforms from their standard definitions, not from the reader: analog YUV
# (BT.470 / BT.601 luma weights, U and V scaled to ±0.436 and ±0.615) and YCoCg.
RGB_TO_YUV = np.array([[0.299, 0.587, 0.114], [-0.14713, -0.28886, 0.436],
                       [0.615, -0.51499, -0.10001]])
RGB_TO_YCOCG = np.array([[0.25, 0.5, 0.25], [0.5, 0.0, -0.5], [-0.25, 0.5, -0.25]])
EPS_DRR = 1e-5


def _encode(model: int, rgb: np.ndarray, mean=None, transform=None) -> np.ndarray:
    """Stored channels that colour model `model` turns back into rgb [..., 3]."""
    yuv = rgb @ RGB_TO_YUV.T
    if model == 0:
        return rgb
    if model == 1:
        return yuv
    if model == 3:                    # decoded as c·T + mean
        return (rgb - mean) @ np.linalg.inv(transform)
    if model == 4:
        return rgb @ RGB_TO_YCOCG.T
    if model == 12:
        return np.log(rgb + EPS_DRR)
    c = yuv.copy()
    c[..., 0] = np.log(yuv[..., 0] + EPS_DRR)
    if model == 10:
        c[..., 1:] = np.sign(yuv[..., 1:]) * np.log(np.abs(yuv[..., 1:]) / EPS_DRR)
    elif model == 11:
        c[..., 1:] = yuv[..., 1:] / (yuv[..., :1] + EPS_DRR)
    return c


def _exact_spec(channels: np.ndarray, **kw) -> BtfSpec:
    """A double-precision file whose stored channels are exactly channels [V·L, W·H, 3]: U the
    channels themselves, S·Vᵀ the identity (k = W·H)."""
    n = int(round(np.sqrt(channels.shape[0])))
    return BtfSpec(view_angles=_angles(n, 20), light_angles=_angles(n, 21), width=3, height=2,
                   u=[channels[:, :, c] for c in range(3)],
                   svt=[np.eye(channels.shape[1])] * 3, scalar=8, **kw)


@pytest.mark.parametrize("model", sorted(ubo2014.COLOUR_MODELS))
def test_colour_models_give_back_the_rgb_they_encode(tmp_path, model):
    """Every colour model of btflib's undecorrelate.m that the reader decodes: RGB encoded by
    the model's standard forward transform comes back. YUV's published inverse (1.13983, …) is
    rounded to 5 digits, so its models agree to 2·10⁻⁵, not to double rounding; a 1 % error in
    any coefficient is 10× that."""
    rng = np.random.default_rng(model)
    rgb = rng.uniform(0.02, 1.5, (4, 6, 3))          # above 1: no model clamps (btflib does not)
    rgb[0, 0] = [0.9, 0.02, 0.5]                      # U and V of both signs
    mean = transform = None
    if model == 3:
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        transform, mean = q * [1.0, 0.5, 0.25], np.array([0.2, 0.3, 0.1])
    spec = _exact_spec(_encode(model, rgb, mean, transform), colour_model=model,
                       **({"mean": tuple(mean), "transform": transform} if model == 3 else {}))
    b = ubo2014.read(_write(tmp_path, spec))
    tol = 3e-5 if model in (1, 9, 10, 11) else 1e-6
    got = np.stack([b.image(v, l) for v in range(2) for l in range(2)]).reshape(4, 6, 3)
    assert np.max(np.abs(got - rgb)) < tol, (model, np.max(np.abs(got - rgb)))
    assert b.image(1, 1).dtype == np.float32 and b.colour_name == ubo2014.COLOUR_MODELS[model]


def test_a_transform_that_swaps_red_and_blue_is_undone(tmp_path):
    """Colour model 3 with a transform that swaps R and B: the stored (B, G, R) imports as (R, G, B)."""
    rgb = np.random.default_rng(5).uniform(0, 1, (4, 6, 3))
    swap = np.eye(3)[[2, 1, 0]]
    spec = _exact_spec(rgb[..., ::-1].copy(), colour_model=3, transform=swap)
    b = ubo2014.read(_write(tmp_path, spec))
    assert np.allclose(b.image(0, 1), rgb[1].reshape(2, 3, 3), atol=1e-7)
    assert b.unused_colour_fields() == []


def test_colour_fields_that_the_model_does_not_use_are_named(tmp_path):
    spec = _exact_spec(np.ones((4, 6, 3)), colour_model=11, mean=(0.5, 0.0, 0.0))
    b = ubo2014.read(_write(tmp_path, spec))
    assert b.unused_colour_fields() == ["colour mean (0.5, 0, 0)"]


@pytest.mark.parametrize("model, why", [(2, "CIE Lab"), (5, "spectral"), (6, "spectral, linear"),
                                        (7, "unknown"), (-1, "unknown")])
def test_colour_models_that_cannot_be_decoded_are_refused(tmp_path, model, why):
    spec = _exact_spec(np.ones((4, 6, 3)), colour_model=model)
    with pytest.raises(ubo2014.BtfFormatError) as e:
        ubo2014.read(_write(tmp_path, spec))
    msg = str(e.value)
    assert "colour model" in msg and f"{model} " in msg and why in msg and "\n" not in msg, msg


@pytest.mark.parametrize("names", [("R", "G", "B", "IR"), ("Y",), ("450", "550")])
def test_a_channel_count_other_than_three_is_refused(tmp_path, names):
    spec = _random_spec(seed=1, channel_names=names)
    with pytest.raises(ubo2014.BtfFormatError) as e:
        ubo2014.read(_write(tmp_path, spec))
    assert f"channel count: {len(names)} channels ({', '.join(names)})" in str(e.value), str(e.value)


@pytest.mark.parametrize("scalar", [2, 8])
def test_the_transposed_factorization_reads_as_the_other(tmp_path, scalar):
    """btflib reads a DFMF file whose U holds the texels and S·Vᵀ the pairs; its images are those
    of the same product stored the usual way."""
    spec = _random_spec(seed=7, n=3, w=4, h=5, k=3, scalar=scalar)
    a = ubo2014.read(_write(tmp_path, spec, "a.btf"))
    spec.transposed = True
    b = ubo2014.read(_write(tmp_path, spec, "b.btf"))
    assert b.transposed and not a.transposed
    for v, l in [(0, 0), (2, 1), (1, 2)]:
        assert np.array_equal(a.image(v, l), b.image(v, l))
    assert np.array_equal(a.pair_images([0, 4, 8]), b.pair_images([0, 4, 8]))


def test_header_fields_are_kept(tmp_path):
    spec = _random_spec(seed=2, version=2, cosine_flag=0, rgb_scale=(1.5, 1.0, 0.5))
    b = ubo2014.read(_write(tmp_path, spec))
    assert b.cosine_flag == 0 and not b.cosine_included
    assert b.rgb_scale.tolist() == [1.5, 1.0, 0.5]
    v1 = ubo2014.read(_write(tmp_path, _random_spec(seed=2, version=1), "v1.btf"))
    assert v1.cosine_flag is None and not v1.cosine_included       # btflib: absent means 0


def test_analytic_btf_and_direction_conventions(tmp_path):
    """A rank-2 BTF, albedo(x)·cos θi/π + gloss(x)·D(h), with D a lobe around the normal of the
    half vector, stored in float: the reader's directions and values give the closed form.
    Views are wo, lights wi: cos θi depends on the light only, so swapping them would show."""
    n, w, h = 6, 8, 4
    views, lights = _angles(n, 10), _angles(n, 11)
    to_dir = lambda a: np.stack([np.cos(a[:, 1]) * np.sin(a[:, 0]), np.sin(a[:, 1]) * np.sin(a[:, 0]),
                                 np.cos(a[:, 0])], 1).astype(np.float64)
    wo, wi = to_dir(views.astype(np.float64)), to_dir(lights.astype(np.float64))
    rng = np.random.default_rng(4)
    albedo = rng.uniform(0.1, 0.9, (w * h, 3))
    gloss = rng.uniform(0.0, 0.3, (w * h,))
    vv, ll = np.divmod(np.arange(n * n), n)
    half = wo[vv] + wi[ll]
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    lobe = half[:, 2] ** 20
    cos_i = wi[ll, 2] / np.pi
    spec = BtfSpec(view_angles=views, light_angles=lights, width=w, height=h,
                   u=[np.stack([cos_i, lobe], 1)] * 3,
                   svt=[np.stack([albedo[:, c], gloss], 1) for c in range(3)], scalar=8)
    b = ubo2014.read(_write(tmp_path, spec))
    assert np.allclose(b.view_directions(), wo, atol=1e-6) and np.allclose(b.light_directions(), wi, atol=1e-6)
    for view, light in [(0, 1), (3, 2), (5, 5)]:
        o, i = b.view_directions()[view], b.light_directions()[light]
        hv = (o + i) / np.linalg.norm(o + i)
        want = albedo * i[2] / np.pi + gloss[:, None] * hv[2] ** 20
        assert np.allclose(b.image(view, light).reshape(-1, 3), want, rtol=1e-5, atol=1e-7)


def _field_offsets(spec: BtfSpec) -> dict:
    """Byte offsets of a few fields of the writer's file (for the error messages)."""
    sig = 9 + (1 if spec.rotations is not None else 0)
    hdr = len(header_bytes(spec))
    n = len(spec.view_angles)
    dirs = 4 + n * (8 + 4 + 8 * n)
    geom = 8 + (4 + 36 * len(spec.rotations) if spec.rotations is not None else 0)
    colour = sig + hdr + dirs + geom
    return {"header": sig, "directions": sig + hdr, "colour_model": colour + 4, "channel": colour + 56}


@pytest.mark.parametrize("case, expect", [
    ("signature", "byte 0: signature"),
    ("header_size", "byte 9: header size: says 999 bytes"),
    ("truncated", "truncated"),
    ("truncated_header", "byte 9: header size: truncated"),
    ("extra", "end of file: 3 extra bytes"),
    ("colour_model", "colour model: 7 is unknown"),
    ("scalar", "channel 0 scalar size: 3 is not 2"),
    ("rows", "channel 0 rows"),
    ("columns", "channel 0 columns"),
    ("light_count", "view 2 light count: 3, view 0 has 4"),
    ("views_lights", "as many of each"),
    ("version", "header version: 9"),
])
def test_malformed_files_name_offset_and_field(tmp_path, case, expect):
    spec = _random_spec(seed=7)
    data = bytearray(btf_bytes(spec))
    at = _field_offsets(spec)
    if case == "signature":
        data[1:5] = b"XXXX"
    elif case == "header_size":
        data[at["header"]:at["header"] + 4] = struct.pack("<I", 999)
    elif case == "truncated":
        data = data[:len(data) - 10]
    elif case == "truncated_header":
        data = data[:11]
    elif case == "extra":
        data += b"\0\0\0"
    elif case == "colour_model":
        data[at["colour_model"]:at["colour_model"] + 4] = struct.pack("<I", 7)
    elif case == "scalar":
        data[at["channel"]] = 3
    elif case == "rows":
        data[at["channel"] + 5:at["channel"] + 9] = struct.pack("<I", 17)
    elif case == "columns":
        data[at["channel"] + 9:at["channel"] + 13] = struct.pack("<I", 14)
    elif case == "light_count":
        spec.light_counts = [4, 4, 3, 4]
        data = bytearray(btf_bytes(spec))
    elif case == "views_lights":
        spec = _random_spec(seed=7)
        spec.light_angles = _angles(3, 1)
        spec.u = [np.zeros((12, 2))] * 3
        data = bytearray(btf_bytes(spec))
    elif case == "version":
        data[at["header"] + 4:at["header"] + 8] = struct.pack("<I", 9)
    p = tmp_path / "bad.btf"
    p.write_bytes(bytes(data))
    with pytest.raises(ubo2014.BtfFormatError) as e:
        ubo2014.read(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: ") and expect in msg, msg
    if case in ("colour_model", "scalar"):
        assert f"byte {at['colour_model' if case == 'colour_model' else 'channel']}:" in msg, msg


def test_missing_file_is_a_clean_error(tmp_path):
    with pytest.raises(ubo2014.BtfFormatError, match="cannot open"):
        ubo2014.read(tmp_path / "absent.btf")
