"""The infer stage: held-out predictions equal per-pixel emulator evaluations (texel centres and
direction mapping done independently here), and on the shared smoke run the files on disk."""
from __future__ import annotations

import numpy as np

from infer_cuda import emulator as emu
from infer_cuda.stage import META_FILE, PRED_FILE, predict_heldout
from pipeline.reference import texel_uv
from bench.synthetic import random_export
from pipeline.directions import heldout_pairs


def test_texel_uv_convention():
    uv = texel_uv(4)
    assert uv.shape == (16, 2) and uv.dtype == np.float32
    assert uv[0 * 4 + 3].tolist() == [3.5 / 4, 0.5 / 4]   # pixel (y=0, x=3): u from x, v from y
    r = 800   # float32 arithmetic, correctly rounded: the quotient rounded once
    assert np.array_equal(texel_uv(r)[:r, 0], ((np.arange(r) + 0.5) / r).astype(np.float32))


def test_predictions_equal_pointwise_evaluation(tmp_path):
    folder = random_export(tmp_path / "exp", seed=4, resolution=8, hd_resolution=8)
    em = emu.load(folder)
    pairs = heldout_pairs(3, seed=1, dtype=np.float32)
    r = 8
    for dq in emu.DEQUANTS:
        pred, info = predict_heldout(em, pairs.wo, pairs.wi, r, "emulator", dq)
        assert pred.shape == (3, r, r, 3) and info["backend"] == "emulator" and info["dequant"] == dq
        ref_em = emu.load(folder, impl="numpy")
        for k in range(3):
            for y, x in [(0, 0), (2, 5), (7, 7), (6, 1)]:
                uv = np.float32([[(x + 0.5) / r, (y + 0.5) / r]])
                want = ref_em.evaluate(uv, pairs.wo[k:k + 1], pairs.wi[k:k + 1], dq)[0]
                assert np.array_equal(pred[k, y, x].view(np.uint32), want.view(np.uint32))


def test_smoke_stage_outputs(smoke_root):
    from pipeline.formats.dataset import load as load_dataset
    from pipeline.io import read_json

    pred = np.load(smoke_root / "infer" / PRED_FILE)
    meta = read_json(smoke_root / "infer" / META_FILE)
    ds = load_dataset(smoke_root / "synth")
    assert pred.shape == ds.heldout_images.shape and pred.dtype == np.float32
    assert meta["backend"] in ("emulator", "cuda") and meta["dequant"] in emu.DEQUANTS
    assert np.all(np.isfinite(pred)) and np.all(pred >= 0)
    # Real trained export and real held-out directions: the numpy reference gives the stored
    # (compiled) bytes, and the two implementations agree for the other dequant variant too.
    em_n, em_c = emu.load(smoke_root / "export", impl="numpy"), emu.load(smoke_root / "export")
    if meta["backend"] == "emulator":
        again, _ = predict_heldout(em_n, ds.heldout_wo, ds.heldout_wi, ds.resolution, "emulator", meta["dequant"])
        assert np.array_equal(again.view(np.uint32), pred.view(np.uint32))
    for dq in emu.DEQUANTS:
        a, _ = predict_heldout(em_n, ds.heldout_wo, ds.heldout_wi, ds.resolution, "emulator", dq)
        b, _ = predict_heldout(em_c, ds.heldout_wo, ds.heldout_wi, ds.resolution, "emulator", dq)
        assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), dq
