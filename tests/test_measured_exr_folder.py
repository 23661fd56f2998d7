"""Folders of EXR images with a listing of directions (pipeline/formats/exr_folder.py): both
listing formats and both forms of directions read back, the shared pair interface with the
UBO2014 reader, and every malformed listing refused naming the file and the entry."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.formats import exr_folder, ubo2014
from pipeline.io import write_exr


def _folder(tmp_path, n=3, size=(4, 6)):
    rng = np.random.default_rng(0)
    imgs = [rng.uniform(0, 2, size + (3,)).astype(np.float32) for _ in range(n)]
    for k, im in enumerate(imgs):
        write_exr(tmp_path / f"img_{k}.exr", im, half=False)
    wo = [[0.1, 0.2, 0.9], [0.0, 0.0, 2.0], [-0.5, 0.3, 0.4]]
    wi = [[0.3, -0.1, 0.8], [0.6, 0.0, 0.6], [0.0, 0.7, 0.2]]
    return imgs, wo[:n], wi[:n]


def _write_csv(path, rows, head="file,wo_x,wo_y,wo_z,wi_x,wi_y,wi_z"):
    path.write_text(head + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")


def test_csv_vectors_and_json_angles(tmp_path):
    imgs, wo, wi = _folder(tmp_path)
    _write_csv(tmp_path / "pairs.csv", [[f"img_{k}.exr", *wo[k], *wi[k]] for k in range(3)])
    b = exr_folder.read(tmp_path)
    assert (b.n_pairs, b.height, b.width) == (3, 4, 6)
    o, i = b.pair_directions()
    want_o = np.array(wo) / np.linalg.norm(wo, axis=1, keepdims=True)
    assert np.allclose(o, want_o) and np.allclose(np.linalg.norm(i, axis=1), 1)
    for k in range(3):
        assert np.array_equal(b.pair_image(k), imgs[k])
    # The same pairs as angles in a JSON listing give the same directions.
    ang = lambda v: [float(np.arccos(v[2])), float(np.arctan2(v[1], v[0]))]
    (tmp_path / "pairs.csv").unlink()
    (tmp_path / "pairs.json").write_text(json.dumps({"pairs": [
        {"file": f"img_{k}.exr", "view": ang(o[k]), "light": ang(i[k])} for k in range(3)]}))
    b2 = exr_folder.read(tmp_path)
    assert np.allclose(b2.pair_directions()[0], o, atol=1e-12) and np.allclose(b2.pair_directions()[1], i, atol=1e-12)


def test_ubo_pairs_interface(tmp_path):
    from ubo_writer import BtfSpec, btf_bytes
    rng = np.random.default_rng(1)
    ang = np.stack([rng.uniform(0, 1.2, 3), rng.uniform(-3, 3, 3)], 1).astype(np.float32)
    spec = BtfSpec(view_angles=ang, light_angles=ang[::-1].copy(), width=2, height=2,
                   u=[rng.normal(size=(9, 1))] * 3, svt=[rng.normal(size=(4, 1))] * 3)
    (tmp_path / "x.btf").write_bytes(btf_bytes(spec))
    b = ubo2014.read(tmp_path / "x.btf")
    wo, wi = b.pair_directions()
    assert b.n_pairs == 9 and np.allclose(wo[5], b.view_directions()[1]) and np.allclose(wi[5], b.light_directions()[2])
    assert np.array_equal(b.pair_image(5), b.image(1, 2))


@pytest.mark.parametrize("case, expect", [
    ("no_listing", "expected one listing"),
    ("no_file_column", "no 'file' column"),
    ("unknown_column", "unknown columns ['colour']"),
    ("short_row", "line 3: 6 fields, the header has 7"),
    ("missing_image", "line 2: ") ,
    ("below_horizon", "line 3: wi: below the horizon"),
    ("zero", "line 2: wo: not a direction"),
    ("not_a_number", "line 4: a direction value is not a number"),
    ("duplicate", "line 4: the same (view, light) pair as"),
    ("both_forms", "not both"),
    ("bad_json", "cannot read"),
    ("json_shape", "pairs[0].wo: expected 3 numbers"),
])
def test_malformed_listings(tmp_path, case, expect):
    imgs, wo, wi = _folder(tmp_path)
    rows = [[f"img_{k}.exr", *wo[k], *wi[k]] for k in range(3)]
    listing = tmp_path / "pairs.csv"
    head = "file,wo_x,wo_y,wo_z,wi_x,wi_y,wi_z"
    if case == "no_file_column":
        head = "name,wo_x,wo_y,wo_z,wi_x,wi_y,wi_z"
    elif case == "unknown_column":
        head += ",colour"
        rows = [r + ["red"] for r in rows]
    elif case == "short_row":
        rows[1] = rows[1][:6]
    elif case == "missing_image":
        rows[0][0] = "absent.exr"
    elif case == "below_horizon":
        rows[1][6] = -0.2
    elif case == "zero":
        rows[0][1:4] = [0, 0, 0]
    elif case == "not_a_number":
        rows[2][2] = "x"
    elif case == "duplicate":
        rows[2] = rows[0][:]
        rows[2][0] = "img_2.exr"
    elif case == "both_forms":
        head += ",view_theta,view_phi,light_theta,light_phi"
        rows = [r + [0.1, 0.2, 0.3, 0.4] for r in rows]
    if case not in ("no_listing", "bad_json", "json_shape"):
        _write_csv(listing, rows, head)
    elif case == "bad_json":
        listing = tmp_path / "pairs.json"
        listing.write_text("{not json")
    elif case == "json_shape":
        listing = tmp_path / "pairs.json"
        listing.write_text(json.dumps({"pairs": [{"file": "img_0.exr", "wo": [0, 1], "wi": [0, 0, 1]}]}))
    with pytest.raises(exr_folder.ListingError) as e:
        exr_folder.read(tmp_path)
    msg = str(e.value)
    assert expect in msg and str(tmp_path) in msg, msg
    if case == "missing_image":
        assert "absent.exr: EXR file not found" in msg


def test_image_checks(tmp_path):
    imgs, wo, wi = _folder(tmp_path)
    write_exr(tmp_path / "img_2.exr", np.zeros((5, 6, 3), np.float32), half=False)
    _write_csv(tmp_path / "pairs.csv", [[f"img_{k}.exr", *wo[k], *wi[k]] for k in range(3)])
    b = exr_folder.read(tmp_path)
    with pytest.raises(exr_folder.ListingError, match="img_2.exr: image of 6×5, the folder's first is 6×4"):
        b.pair_image(2)
    bad = imgs[1].copy()
    bad[0, 0, 0] = np.nan
    write_exr(tmp_path / "img_1.exr", bad, half=False)
    with pytest.raises(exr_folder.ListingError, match="img_1.exr: 1 non-finite values"):
        b.pair_image(1)


def _raw_exr(path, channels: dict, **header):
    """An EXR with exactly these float32 channels and header attributes (OpenEXR directly)."""
    import OpenEXR

    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, **header}
    with OpenEXR.File(hdr, {k: np.ascontiguousarray(v, np.float32) for k, v in channels.items()}) as f:
        f.write(str(path))


# Published RGB -> linear Rec. 709 matrices, independent of the conversion under test:
# ITU-R BT.2087 (BT.2020 to BT.709, both D65), and ACES2065-1 (AP0, ACES white) to linear sRGB
# with Bradford adaptation as colour-science and the ACES documents give it.
BT2020_TO_709 = np.array([[1.6605, -0.5876, -0.0728], [-0.1246, 1.1329, -0.0083],
                          [-0.0182, -0.1006, 1.1187]])
AP0_TO_709 = np.array([[2.52169, -1.13413, -0.38756], [-0.27648, 1.37272, -0.09624],
                       [-0.01538, -0.15298, 1.16835]])
BT2020 = (0.708, 0.292, 0.170, 0.797, 0.131, 0.046, 0.3127, 0.3290)
AP0 = (0.7347, 0.2653, 0.0, 1.0, 0.0001, -0.0770, 0.32168, 0.33767)


@pytest.mark.parametrize("chroma, matrix", [(None, np.eye(3)), (exr_folder.REC709, np.eye(3)),
                                            (BT2020, BT2020_TO_709), (AP0, AP0_TO_709)])
def test_chromaticities_are_converted_to_rec709(tmp_path, chroma, matrix):
    rgb = np.random.default_rng(2).uniform(0.05, 1.0, (4, 6, 3))
    extra = {} if chroma is None else {"chromaticities": tuple(float(c) for c in chroma)}
    _raw_exr(tmp_path / "a.exr", {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2]}, **extra)
    got = exr_folder.read_image(tmp_path / "a.exr")
    assert np.allclose(got, rgb.astype(np.float32) @ matrix.T, atol=2e-4 * 3), \
        np.abs(got - rgb @ matrix.T).max()


@pytest.mark.parametrize("names, expect", [
    (("R", "G", "B", "A"), None),
    (("diffuse.R", "diffuse.G", "diffuse.B"), None),
    (("Y",), "grey"),
    (("R", "G", "B", "Z"), "channel 'Z': not a colour channel"),
    (("Y", "RY", "BY"), "channel 'BY': not a colour channel"),
    (("R", "G"), "R, G and B are needed"),
    (("a.R", "a.G", "a.B", "b.R", "b.G", "b.B"), "several layers (a, b)"),
])
def test_channel_names_are_read_or_refused(tmp_path, names, expect):
    plane = np.random.default_rng(3).uniform(0, 1, (4, 6))
    chans = {n: plane * (1 + k) for k, n in enumerate(names)}
    if "A" in chans:
        chans["A"] = np.ones((4, 6))
    _raw_exr(tmp_path / "a.exr", chans)
    if expect in (None, "grey"):
        got = exr_folder.read_image(tmp_path / "a.exr")
        if expect == "grey":
            assert np.array_equal(got, np.repeat(plane[..., None].astype(np.float32), 3, -1))
        else:
            base = sorted(names)[0].rpartition(".")[0]
            pre = base + "." if base else ""
            want = np.stack([chans[pre + c] for c in "RGB"], -1).astype(np.float32)
            assert np.array_equal(got, want)
        return
    with pytest.raises(exr_folder.ListingError) as e:
        exr_folder.read_image(tmp_path / "a.exr")
    assert expect in str(e.value) and "a.exr" in str(e.value), str(e.value)


def test_alpha_below_one_is_refused(tmp_path):
    plane = np.ones((4, 6))
    alpha = plane.copy()
    alpha[1, 2] = alpha[3, 3] = 0.5
    _raw_exr(tmp_path / "a.exr", {"R": plane, "G": plane, "B": plane, "A": alpha})
    with pytest.raises(exr_folder.ListingError, match=r"a.exr: channel 'A': 2 pixels have an alpha other than 1"):
        exr_folder.read_image(tmp_path / "a.exr")
