"""Training and export end to end: the smoke profile through the CLIs (loss falls, the export
loads, its header and model.json hold the scales Brevitas used, int8 x scale gives Brevitas's
weights), byte-identical exports from the same seed, resume, non-finite steps, bad folders."""
from __future__ import annotations

import csv
import dataclasses
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.config import load_config
from pipeline.directions import grid_pairs, heldout_pairs
from pipeline.reference import network_inputs
from pipeline.formats.dataset import Dataset
from pipeline.formats.export import load
from train.export import export_model
from pipeline.formats.export import EXPORT_FILES, ExportError, hex_f32
from bench.backends import load_trained
from train.model import load_model_file, save_trained
from train.trainer import TrainingError, qat_start_epoch, train

from conftest import run_stage_cli




def _btf(wo, wi, r):
    """A smooth analytic BTF: a tileable albedo texture times cos θi plus a lobe around the
    mirror direction, float16 [P, R, R, 3]."""
    c = (np.arange(r) + 0.5) / r
    x, y = np.meshgrid(c, c, indexing="xy")
    albedo = np.stack([0.4 + 0.3 * np.sin(2 * np.pi * x), 0.3 + 0.2 * np.cos(2 * np.pi * y),
                       0.2 + 0.1 * np.sin(2 * np.pi * (x + y))], -1)
    refl = np.stack([-wi[:, 0], -wi[:, 1], wi[:, 2]], -1)
    lobe = np.maximum(np.sum(refl * wo, -1), 0) ** 8
    v = albedo[None] * wi[:, 2, None, None, None] + 0.5 * lobe[:, None, None, None]
    return v.astype(np.float16)


def fake_dataset(n=2, r=8, k=4, seed=7) -> Dataset:
    """A synth Dataset held in memory, with an analytic BTF."""
    g = grid_pairs(n, dtype=np.float32)
    h = heldout_pairs(k, seed, n=n, dtype=np.float32)
    v = heldout_pairs(k, seed + 1, n=n, dtype=np.float32)
    return Dataset(folder=Path("fake"), manifest={}, hash="fake-dataset", resolution=r, n_dirs=n,
                   lift="orthographic", grid_kind="concentric",
                   grid_images=_btf(g.wo, g.wi, r), grid_wo=g.wo, grid_wi=g.wi,
                   grid_so=g.so.astype(np.float64), grid_si=g.si.astype(np.float64), heldout_images=_btf(h.wo, h.wi, r), heldout_wo=h.wo,
                   heldout_wi=h.wi, validation_images=_btf(v.wo, v.wi, r), validation_wo=v.wo,
                   validation_wi=v.wi)


def small_config(**kw):
    tc = load_config("smoke").train
    base = dict(epochs=3, samples_per_epoch=4096 * 4, batch_size=4096, restart_first=3,
                eval_every=1, eval_pairs=2, hd_resolution=8)
    base.update(kw)
    return dataclasses.replace(tc, **base)


def _meta(ds):
    return {"lift": ds.lift, "output_space": "linear", "dataset_hash": ds.hash,
            "config_hash": "test", "resolution": ds.resolution}


def _export_bytes(folder: Path) -> dict:
    return {f: (folder / f).read_bytes() for f in EXPORT_FILES}


# ------------------------------------------------------------------ the smoke profile, real CLIs
@pytest.fixture(scope="module")
def smoke(smoke_build, tmp_path_factory):
    """A copy of the session's smoke run (conftest's smoke_build: synth, train and train.export
    of the smoke profile through the CLIs), which these tests may run stages on."""
    build = tmp_path_factory.mktemp("train_smoke") / "build"
    shutil.copytree(smoke_build, build, symlinks=True)
    return build / "smoke" / "leather", build


def test_smoke_training_loss_falls_and_export_loads(smoke):
    root, build = smoke
    with open(root / "train" / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert set(rows[0]) == {"epoch", "samples", "wall_s", "loss", "lr", "val_psnr", "bad_steps"}
    assert float(rows[-1]["loss"]) < float(rows[0]["loss"])
    assert all(float(r["val_psnr"]) > 5 for r in rows)
    assert int(rows[-1]["samples"]) == 2 * 65536
    ex = load(root / "export")
    h = load_config(material="leather", profile="smoke").train.hidden   # materials.leather's width
    assert ex.layer_sizes == (24, h, h, h, 3) and h in (16, 32, 64)
    assert ex.plane_u.shape == (8, 16, 16) and ex.plane_h.shape == (8, 8, 8)
    assert ex.output_space == "linear" and ex.lift == "orthographic"
    # up to date: a second run is skipped
    r = run_stage_cli("train", build)
    assert "up to date" in r.stderr


def test_export_scales_header_and_round_trip(smoke):
    root, _ = smoke
    model, meta = load_model_file(root / "train" / "model.pt")
    ex = load(root / "export")
    # scales Brevitas used: activation quantizers' scale in eval mode and quant_weight().scale
    trained = load_trained(root / "train")
    g = torch.Generator().manual_seed(0)
    feats = (torch.randn(1000, 24, generator=g) * 0.2).numpy()
    trace = trained.quant_trace(feats)
    np.testing.assert_array_equal(ex.s_in, trace["s_in"])
    assert ex.format_version == 4 and len(ex.s_w) == len(trace["s_w"]) == 4
    for l in range(4):   # one weight scale per output row (the layer's, repeated, for 'tensor')
        np.testing.assert_array_equal(ex.s_w[l], trace["s_w"][l])
        assert ex.s_w[l].shape == (ex.layer_sizes[l + 1],)
    if model.weight_scale == "tensor":
        assert all(np.all(r == r[0]) for r in ex.s_w)
    # model.json: floats and hex words agree with the loaded scales
    for l, e in enumerate(ex.model_json["layers"]):
        for key, arr in (("s_in", ex.s_in), ("inv_s_in", ex.inv_s_in)):
            assert hex_f32(e[key + "_hex"]) == arr[l]
            assert np.float32(e[key]) == arr[l]
        for key, arr in (("s_w", ex.s_w[l]), ("deq", ex.deq[l])):
            assert [hex_f32(h) for h in e[key + "_hex"]] == list(arr)
            assert np.array_equal(np.array(e[key], np.float32), arr)
        np.testing.assert_array_equal(ex.deq[l], (ex.s_in[l] * ex.s_w[l]).astype(np.float32))
    np.testing.assert_array_equal(ex.inv_s_in, (np.float32(1) / ex.s_in).astype(np.float32))
    # quant_params.h: each #define's bit pattern is the value in model.json
    header = (root / "export" / "quant_params.h").read_text()
    for l in range(4):
        for name, arr in (("S_IN", ex.s_in), ("INV_S_IN", ex.inv_s_in)):
            m = re.search(rf"#define QTP_{name}_{l}_BITS (0x[0-9a-f]{{8}})u", header)
            assert m, f"QTP_{name}_{l}_BITS missing"
            assert hex_f32(m.group(1)) == arr[l]
        for name, arr in (("S_W", ex.s_w[l]), ("DEQ", ex.deq[l])):
            for j, v in enumerate(arr):
                m = re.search(rf"#define QTP_{name}_{l}_{j}_BITS (0x[0-9a-f]{{8}})u", header)
                assert m, f"QTP_{name}_{l}_{j}_BITS missing"
                assert hex_f32(m.group(1)) == v
    # round trip: int8 weights x each row's scale reproduce Brevitas's quantized weights exactly
    with torch.no_grad():
        for l, lin in enumerate(model.linears):
            qw = lin.quant_weight()
            w = torch.from_numpy(ex.weights[l].astype(np.float32)) * torch.from_numpy(ex.s_w[l]).reshape(-1, 1)
            assert torch.equal(w, qw.value), f"layer {l}"
            assert np.array_equal(ex.weights[l], qw.int().numpy().astype(np.int8))
    # planes as trained
    np.testing.assert_array_equal(ex.plane_u, model.plane_u.detach().numpy())
    np.testing.assert_array_equal(ex.plane_d, model.plane_d.detach().numpy())


def test_predict_api_and_emulator_agree(smoke):
    root, _ = smoke
    emulator = pytest.importorskip("infer_cuda.emulator")
    trained = load_trained(root / "train")
    em = emulator.load(root / "export", impl="numpy")
    g = np.random.default_rng(1)
    n = 4000
    uv = g.random((n, 2)).astype(np.float32)
    h = heldout_pairs(n, 3, dtype=np.float32)
    fq = trained.predict(uv, h.wo, h.wi, mode="fake_quant")
    fp = trained.predict(uv, h.wo, h.wi, mode="fp32")
    assert fq.shape == fp.shape == (n, 3) and fq.dtype == np.float32
    assert np.all(fq >= 0) and np.all(np.isfinite(fq))
    ref = em.evaluate(uv, h.wo, h.wi)
    # Brevitas divides by the scale, the emulator multiplies by inv_s: rare one-step flips only.
    close = np.abs(fq - ref) <= 1e-6 + 1e-5 * np.abs(ref)
    assert close.mean() > 0.99
    assert np.abs(fq - fp).mean() < 0.05       # quantization error is small, not zero
    assert np.abs(fq - fp).max() > 0
    hs, ds = network_inputs(h.wo, h.wi, trained.lift)
    feats = trained.features(uv, hs, ds)
    np.testing.assert_array_equal(feats, em.features(uv, hs, ds))
    t = trained.quant_trace(feats)
    e = em.mlp_trace(feats)
    for l in range(4):
        assert (t["q"][l] == e["q"][l]).mean() > 0.999


def test_tampered_export_refused(smoke, tmp_path):
    root, _ = smoke
    for case in ("truncate", "checksum", "version"):
        d = tmp_path / case
        shutil.copytree(root / "export", d)
        if case == "truncate":
            (d / "weights.i8").write_bytes((d / "weights.i8").read_bytes()[:-4])
            with pytest.raises(ExportError, match="weights.i8"):
                load(d)
        elif case == "checksum":
            b = bytearray((d / "plane_u.f32").read_bytes())
            b[17] ^= 0x40
            (d / "plane_u.f32").write_bytes(bytes(b))
            with pytest.raises(ExportError, match="plane_u.f32.*sha256"):
                load(d)
        else:
            original = (d / "model.json").read_text()
            assert '"format_version": 4' in original
            (d / "model.json").write_text(original.replace('"format_version": 4', '"format_version": 7'))
            with pytest.raises(ExportError, match="model.json.*format_version"):
                load(d)
            # A format-4 folder relabelled as format 1 lists files that format 1 does not have.
            (d / "model.json").write_text(original.replace('"format_version": 4', '"format_version": 1'))
            with pytest.raises(ExportError, match="model.json.*files lists"):
                load(d)


# ------------------------------------------------------------------ in-process, fake dataset
def test_native_phase_deterministic_and_resumes_byte_identical(tmp_path):
    """Past Brevitas's 300 statistics steps the fused loop runs the native MLP step: a second
    run, stopped after 3 epochs and resumed, gives the first run's bytes (which a
    non-deterministic step or a bad resume would both break)."""
    from train.model import NATIVE
    if NATIVE.load() is None:
        pytest.skip("native training library unavailable")
    ds = fake_dataset()
    tc = small_config(epochs=4, restart_first=4, batch_size=256, samples_per_epoch=256 * 100,
                      channels=8, hidden=32)
    res = train(ds, tc, "linear")
    assert res.native and res.model.scales_learned()
    _assert_resumed_run_same_bytes(ds, tc, res, tmp_path, stop_after=3)


def _assert_resumed_run_same_bytes(ds, tc, res, tmp_path, stop_after: int) -> None:
    """A run of `tc` stopped after `stop_after` epochs and resumed from its checkpoint exports
    the bytes of `res`, the same run uninterrupted (saved under tmp_path/a for later checks)."""
    export_model(res.model, _meta(ds), tmp_path / "a")
    key = {"config": "k", "dataset": ds.hash}
    train(ds, tc, "linear", out=tmp_path / "run", resume_key=key, stop_after_epochs=stop_after)
    resumed = train(ds, tc, "linear", out=tmp_path / "run", resume_key=key)
    assert resumed.resumed_from == stop_after
    export_model(resumed.model, _meta(ds), tmp_path / "resumed")
    assert _export_bytes(tmp_path / "resumed") == _export_bytes(tmp_path / "a")


def test_same_seed_byte_identical_exports_and_resume(tmp_path):
    ds = fake_dataset()
    tc = small_config()
    outs = []
    for name in ("a", "b"):
        res = train(ds, tc, "linear")
        export_model(res.model, _meta(ds), tmp_path / name)
        outs.append(_export_bytes(tmp_path / name))
    assert outs[0] == outs[1]
    # a run interrupted after epoch 1 and resumed from its checkpoint gives the same export
    key = {"config": "k", "dataset": ds.hash}
    train(ds, tc, "linear", out=tmp_path / "run", resume_key=key, stop_after_epochs=1)
    assert (tmp_path / "run" / "checkpoint.pt").is_file()
    res = train(ds, tc, "linear", out=tmp_path / "run", resume_key=key)
    assert res.resumed_from == 1 and len(res.log) == 3
    export_model(res.model, _meta(ds), tmp_path / "resumed")
    # Resume restores weights, optimizer and quantizer state exactly, and the fused loop's
    # fast percentile after Brevitas rebuilt its quantizers on load: the same bytes.
    nowall = lambda row: {k: v for k, v in row.items() if k != "wall_s"}  # noqa: E731
    assert nowall(res.log[0]) == nowall(train(ds, tc, "linear", stop_after_epochs=1).log[0])
    assert _export_bytes(tmp_path / "resumed") == outs[0]
    # another seed gives other weights
    res = train(ds, small_config(seed=1), "linear")
    export_model(res.model, _meta(ds), tmp_path / "seed1")
    assert _export_bytes(tmp_path / "seed1")["weights.i8"] != outs[0]["weights.i8"]
    # save/load of model.pt keeps the exported values
    save_trained(tmp_path / "model.pt", res.model, _meta(ds))
    m2, _ = load_model_file(tmp_path / "model.pt")
    export_model(m2, _meta(ds), tmp_path / "reloaded")
    assert _export_bytes(tmp_path / "reloaded") == _export_bytes(tmp_path / "seed1")


def test_nonfinite_steps_skipped_then_stop(tmp_path):
    ds = fake_dataset()
    bad = ds.grid_images.copy()
    bad[3, 2, 5, 1] = np.inf                  # one texel of 1024: some batches hit it
    res = train(dataclasses.replace(ds, grid_images=bad), small_config(batch_size=256,
                samples_per_epoch=256 * 16, epochs=2), "linear")
    assert 0 < res.bad_steps < 32
    assert res.log[-1]["bad_steps"] == res.bad_steps
    assert all(np.isfinite(p.detach().numpy()).all() for p in res.model.parameters())
    allbad = np.full_like(ds.grid_images, np.inf)
    with pytest.raises(TrainingError, match="5 consecutive training steps"):
        train(dataclasses.replace(ds, grid_images=allbad), small_config(max_bad_steps=5), "linear")


def test_log1p_output_space_and_fp32_quant_none():
    ds = fake_dataset()
    res = train(ds, small_config(quant="none", epochs=2, restart_first=2), "log1p")
    assert res.log[-1]["loss"] < res.log[0]["loss"]
    assert res.model.quant == "none"
    with pytest.raises(ExportError, match="quant=none"):
        export_model(res.model, _meta(ds), Path("/nonexistent/never"))


@pytest.mark.parametrize("hidden,space", [(16, "linear"), (64, "sqrt")])
def test_hidden_width_end_to_end(tmp_path, hidden, space):
    """train.hidden other than 32 (and the sqrt output space) goes through the native training
    step, the export, both emulators (same bytes) and agrees with Brevitas's fake quantization;
    config refuses a width no kernel is instantiated for."""
    from infer_cuda import emulator
    from pipeline.config import ConfigError
    from pipeline.reference import layer_sizes

    ds = fake_dataset()
    tc = small_config(epochs=2, restart_first=2, batch_size=256, samples_per_epoch=256 * 40,
                      hidden=hidden)
    res = train(ds, tc, space)
    assert res.native
    meta = {**_meta(ds), "output_space": space}
    export_model(res.model, meta, tmp_path / "e")
    em_c, em_n = emulator.load(tmp_path / "e"), emulator.load(tmp_path / "e", impl="numpy")
    assert em_c.model.layer_sizes == layer_sizes(hidden)
    g = np.random.default_rng(2)
    uv = g.random((5000, 2), dtype=np.float32)
    h = heldout_pairs(5000, 4, dtype=np.float32)
    a, b = em_c.evaluate(uv, h.wo, h.wi), em_n.evaluate(uv, h.wo, h.wi)
    assert np.array_equal(a.view(np.uint32), b.view(np.uint32))
    save_trained(tmp_path / "t" / "model.pt", res.model, meta)
    fq = load_trained(tmp_path / "t").predict(uv, h.wo, h.wi)
    assert (np.abs(fq - a) <= 1e-6 + 1e-5 * np.abs(a)).mean() > 0.99
    with pytest.raises(ConfigError, match="train.hidden.*16, 32, 64"):
        load_config("smoke", None, ["train.hidden=48"])


def test_interpolated_targets_native_torch_and_grid_points(tmp_path):
    """train.interp: the native blend equals the torch fallback byte for byte; a continuous
    pair on grid points gives the cached value; batches come out of the prefetching thread
    in the same order and bytes as from a plain loop."""
    from pipeline.gridlookup import pair_weights
    from train import fastpath
    from train.data import TrainSamples, encode_target
    from train.trainer import prefetched

    ds = fake_dataset(n=3, r=8)
    s = TrainSamples(ds, "linear", 1, 0.5)
    a = s.batch(torch.Generator().manual_seed(3), 1000)
    lib = fastpath.NATIVE.load()
    fastpath.NATIVE.lib = None
    try:
        b = s.batch(torch.Generator().manual_seed(3), 1000)
    finally:
        fastpath.NATIVE.lib = lib
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    c = (np.arange(3) + 0.5) / 3
    idx, w = pair_weights(np.array([[c[1], c[2]]]), np.array([[c[0], c[0]]]), 3, "linear")
    got = s._blend(idx, w, torch.zeros(4, dtype=torch.int64), torch.arange(4))
    pair = (1 * 3 + 2) * 9 + 0
    lin = torch.from_numpy(np.asarray(ds.grid_images[pair].reshape(-1, 3)[:4], np.float32))
    # (the weights of the other 15 corners are float rounding, not exactly 0)
    torch.testing.assert_close(got, encode_target(lin, "linear", 1), rtol=1e-6, atol=1e-7)
    # Exact samples go through the same table: the display map of the cached value.
    ex = TrainSamples(ds, "log1p", 2, 0.0)
    uv, hs, dd, y = ex.batch(torch.Generator().manual_seed(1), 64)
    assert torch.isfinite(y).all() and (y >= 0).all()
    g1, g2 = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
    plain = [s.batch(g1, 500) for _ in range(5)]
    threaded = list(prefetched(lambda: s.batch(g2, 500), 5))
    assert all(torch.equal(x, y) for p, q in zip(plain, threaded) for x, y in zip(p, q))

    def boom():
        raise ValueError("bad batch")
    with pytest.raises(ValueError, match="bad batch"):
        list(prefetched(boom, 3))


@pytest.mark.parametrize("output_space, loss_space", [("linear", 1), ("sqrt", 3), ("log1p", 0)])
def test_interp_cosine_targets(output_space, loss_space, monkeypatch):
    """train.interp_cosine: exact samples are untouched; a continuous target on grid points is
    the blend itself (ratio 1); a light held at the outer ring's edge (all of its grid lights on
    the ring, so one cosine) gives the blend's linear value times cos θi / cos θ_ring; a light
    on the horizon gives 0."""
    from pipeline.directions import square_to_hemisphere
    from train.data import TrainSamples, decode_target

    ds = fake_dataset(n=3, r=8)
    c = (np.arange(3) + 0.5) / 3
    lights = np.array([[c[1], c[2]], [0.03, c[1]], [0.0, 0.0], [c[0], 0.05]])
    views = np.array([[c[2], c[0]], [c[1], c[1]], [0.4, 0.6], [0.7, 0.2]])
    sq = np.concatenate([views, lights], 1)
    off = TrainSamples(ds, output_space, loss_space, 1.0)
    on = TrainSamples(ds, output_space, loss_space, 1.0, interp_cosine=True)
    for s in (off, on):
        monkeypatch.setattr(s, "_continuous", lambda gen, count: np.resize(sq, (count, 4)))
    *_, ya = off.batch(torch.Generator().manual_seed(2), 32)
    *_, yb = on.batch(torch.Generator().manual_seed(2), 32)     # 4 directions × 8 texels
    which = np.arange(32) // 8
    la, lb = decode_target(ya, output_space, loss_space), decode_target(yb, output_space,
                                                                        loss_space)
    wi = square_to_hemisphere(lights, "orthographic")
    cos_ring = square_to_hemisphere(np.array([[c[0], c[1]]]), "orthographic")[0, 2]
    torch.testing.assert_close(lb[which == 0], la[which == 0], rtol=2e-6, atol=1e-7)
    for k in (1, 3):                       # beyond the ring: held edge lights, one cosine
        want = la[which == k] * float(wi[k, 2] / cos_ring)
        torch.testing.assert_close(lb[which == k], want, rtol=2e-5, atol=1e-7)
        assert float(wi[k, 2]) < float(cos_ring)
    assert float(lb[which == 2].abs().max()) < 1e-6 < float(la[which == 2].min())
    # Exact samples: a batch without continuous ones is byte for byte the same.
    a0, b0 = TrainSamples(ds, output_space, loss_space, 0.0), TrainSamples(
        ds, output_space, loss_space, 0.0, interp_cosine=True)
    xa, xb = a0.batch(torch.Generator().manual_seed(4), 64), b0.batch(
        torch.Generator().manual_seed(4), 64)
    assert all(torch.equal(x, y) for x, y in zip(xa, xb))


def test_mirror_pairs_in_batches():
    """train.mirror_share: that share of a batch sits at the mirror split's pairs, with their
    cached values as targets; no continuous pair lies within the split's angle of the mirror;
    without the share the batches are the grid-only ones, byte for byte."""
    from pipeline.directions import mirror_pairs
    from pipeline.reference import network_inputs
    from train.data import TrainSamples, encode_target

    ds = fake_dataset(n=3, r=8)
    mp = mirror_pairs(6, 3, 8.0, dtype=np.float32)
    dm = dataclasses.replace(ds, mirror_images=_btf(mp.wo, mp.wi, 8), mirror_wo=mp.wo,
                             mirror_wi=mp.wi, mirror_deg=8.0)
    s = TrainSamples(dm, "linear", 0, 0.5, mirror_share=0.25)
    uv, hs, dd, y = s.batch(torch.Generator().manual_seed(5), 4000)
    mh, md = network_inputs(mp.wo, mp.wi, "orthographic")
    g, k = 4000 - 2000 - 1000, 1000
    at = np.asarray(hs[g:g + k])
    which = np.argmin(np.abs(at[:, None, :] - mh[None]).sum(-1), axis=1)
    np.testing.assert_array_equal(at, mh[which])
    np.testing.assert_array_equal(np.asarray(dd[g:g + k]), md[which])
    texel = np.rint(np.asarray(uv[g:g + k]) * 8 - 0.5).astype(int)
    lin = np.asarray(dm.mirror_images, np.float32)[which, texel[:, 1], texel[:, 0]]
    torch.testing.assert_close(y[g:g + k], encode_target(torch.from_numpy(lin), "linear", 0))
    # The continuous pairs (the last 2000 samples): none blended from an exact mirror pair of
    # the grid (on the 3×3 grid: the 9 pairs of a view and its point reflection).
    from pipeline.gridlookup import pair_weights
    sq = s._continuous(torch.Generator().manual_seed(1), 5000)
    idx, w = pair_weights(sq[:, :2], sq[:, 2:], 3, "linear")
    io, ii = np.divmod(idx, 9)
    mirror_of = 8 - np.arange(9)                     # (i, j) -> (2 - i, 2 - j)
    assert not ((ii == mirror_of[io]) & (w > 1e-9)).any()
    assert s.alias.sum() == 9
    plain = TrainSamples(ds, "linear", 0, 0.5).batch(torch.Generator().manual_seed(5), 4000)
    off = TrainSamples(dm, "linear", 0, 0.5, mirror_share=0.0).batch(
        torch.Generator().manual_seed(5), 4000)
    assert all(torch.equal(a, b) for a, b in zip(plain, off))


def test_edge_pairs_and_continuous_pairs_within_the_ring():
    """Edge pairs: drawn as the test pairs are and kept when the view or light lies beyond the
    grid's outer ring, seeded. In batches a share edge_share sits at their exact images, and with
    interp_within_ring every continuous pair lies within the ring (the grid's extreme square
    coordinates); without the share and the flag the batches are the plain ones, byte for byte."""
    from pipeline.directions import edge_pairs, heldout_pairs, ring_bounds, square_to_hemisphere
    from pipeline.reference import network_inputs
    from train.data import TrainSamples, encode_target

    p = edge_pairs(4000, 3, n=10)
    lo, hi = ring_bounds(10)
    assert (lo, hi) == pytest.approx((0.05, 0.95), abs=1e-12)
    s4 = np.concatenate([p.so, p.si], 1)
    assert ((s4 < lo) | (s4 > hi)).any(1).all()
    np.testing.assert_allclose(square_to_hemisphere(p.so), p.wo, atol=1e-12)
    assert np.array_equal(edge_pairs(4000, 3, n=10).so, p.so)
    # The same share of the test distribution's beyond pairs at each coordinate (no corner bias).
    t = heldout_pairs(200000, 1)
    t4 = np.concatenate([t.so, t.si], 1)
    beyond = t4[((t4 < lo) | (t4 > hi)).any(1)]
    np.testing.assert_allclose(np.mean(s4 < lo, 0), np.mean(beyond < lo, 0), atol=0.03)

    ds = fake_dataset(n=3, r=8)
    ep = edge_pairs(6, 5, n=3, dtype=np.float32)
    de = dataclasses.replace(ds, edge_images=_btf(ep.wo, ep.wi, 8), edge_wo=ep.wo, edge_wi=ep.wi)
    s = TrainSamples(de, "linear", 0, 0.5, edge_share=0.25, interp_within_ring=True)
    uv, hs, dd, y = s.batch(torch.Generator().manual_seed(5), 4000)
    eh, ed = network_inputs(ep.wo, ep.wi, "orthographic")
    g, k = 4000 - 2000 - 1000, 1000
    at = np.asarray(hs[g:g + k])
    which = np.argmin(np.abs(at[:, None, :] - eh[None]).sum(-1), axis=1)
    np.testing.assert_array_equal(at, eh[which])
    np.testing.assert_array_equal(np.asarray(dd[g:g + k]), ed[which])
    texel = np.rint(np.asarray(uv[g:g + k]) * 8 - 0.5).astype(int)
    lin = np.asarray(de.edge_images, np.float32)[which, texel[:, 1], texel[:, 0]]
    torch.testing.assert_close(y[g:g + k], encode_target(torch.from_numpy(lin), "linear", 0))
    sq = s._continuous(torch.Generator().manual_seed(1), 5000)
    lo3, hi3 = ring_bounds(3)
    assert sq.min() >= lo3 - 1e-12 and sq.max() <= hi3 + 1e-12 and sq.max() > hi3 - 0.01
    plain = TrainSamples(ds, "linear", 0, 0.5).batch(torch.Generator().manual_seed(5), 4000)
    off = TrainSamples(de, "linear", 0, 0.5, edge_share=0.0).batch(torch.Generator().manual_seed(5), 4000)
    assert all(torch.equal(a, b) for a, b in zip(plain, off))
    with pytest.raises(ValueError, match="above 1"):
        TrainSamples(de, "linear", 0, 0.9, edge_share=0.2)


def test_mirror_pair_directions():
    """Every mirror pair's half-vector within max_deg of the normal, the light the view's
    reflection about it and above MIRROR_MIN_Z; the square points match the directions."""
    from pipeline.directions import MIRROR_MIN_Z, mirror_pairs, square_to_hemisphere
    p = mirror_pairs(3000, 9, 8.0)
    h = p.wo + p.wi
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    th = np.degrees(np.arccos(np.clip(h[:, 2], -1, 1)))
    assert th.max() <= 8.0 + 1e-9 and th.min() < 0.1
    assert np.histogram(th, bins=4, range=(0, 8))[0].min() > 600       # uniform in the angle
    assert p.wi[:, 2].min() >= MIRROR_MIN_Z
    np.testing.assert_allclose(np.sum(p.wo * h, 1), np.sum(p.wi * h, 1), atol=1e-12)
    np.testing.assert_allclose(square_to_hemisphere(p.si), p.wi, atol=1e-12)
    np.testing.assert_allclose(square_to_hemisphere(p.so), p.wo, atol=1e-12)
    assert np.array_equal(mirror_pairs(3000, 9, 8.0).wi, p.wi)


def _flip_byte(path, at: float = 0.6):
    raw = bytearray(path.read_bytes())
    raw[int(len(raw) * at)] ^= 0x40      # inside the tensor data, past the header
    path.write_bytes(bytes(raw))


def test_damaged_checkpoint_is_never_resumed(tmp_path):
    """A byte flipped in checkpoint.pt (the fault a review planted: it was resumed silently and
    a weight became 15.75): the checksum finds it, training resumes from the checkpoint before
    it and ends with the uninterrupted run's bytes; both damaged: epoch 0. A damaged model.pt
    is refused by its loader with one message naming the file."""
    ds = fake_dataset()
    tc = small_config()
    full = train(ds, tc, "linear")
    export_model(full.model, _meta(ds), tmp_path / "full")
    key = {"config": "k", "dataset": ds.hash}
    run = tmp_path / "run"
    train(ds, tc, "linear", out=run, resume_key=key, stop_after_epochs=2)
    assert (run / "checkpoint.pt").is_file() and (run / "checkpoint.prev.pt").is_file()
    assert (run / "checkpoint.pt").read_bytes().startswith(b"QTP-CHECKED-TORCH 1\n")
    _flip_byte(run / "checkpoint.pt")
    res = train(ds, tc, "linear", out=run, resume_key=key)
    assert res.resumed_from == 1
    export_model(res.model, _meta(ds), tmp_path / "resumed")
    assert _export_bytes(tmp_path / "resumed") == _export_bytes(tmp_path / "full")
    train(ds, tc, "linear", out=tmp_path / "run2", resume_key=key, stop_after_epochs=2)
    for name in ("checkpoint.pt", "checkpoint.prev.pt"):
        _flip_byte(tmp_path / "run2" / name)
    assert train(ds, tc, "linear", out=tmp_path / "run2", resume_key=key).resumed_from == 0
    save_trained(tmp_path / "model.pt", full.model, _meta(ds))
    _flip_byte(tmp_path / "model.pt")
    with pytest.raises(ValueError, match="model.pt: checksum mismatch"):
        load_model_file(tmp_path / "model.pt")


def test_qat_start_trains_the_float_network_first(tmp_path):
    """train.qat_start: the first epochs of an int8 model are the fp32 network's own training (the
    same weights and planes, bit for bit, as train.quant=none of the same seed), its activation
    quantizers untouched; quantization-aware training then starts with Brevitas's statistics
    phase, ends with learned scales and exports, and a run resumed inside the float phase gives
    the same bytes."""
    from train.model import NATIVE
    if NATIVE.load() is None:
        pytest.skip("native training library unavailable")
    ds = fake_dataset()
    kw = dict(epochs=4, restart_first=4, batch_size=256, samples_per_epoch=256 * 200, hidden=32)
    tc = small_config(qat_start=0.5, **kw)
    half = train(ds, tc, "linear", stop_after_epochs=2)
    flt = train(ds, small_config(quant="none", **kw), "linear", stop_after_epochs=2)
    for name, p in flt.model.named_parameters():
        assert torch.equal(p, dict(half.model.named_parameters())[name]), name
    assert [r["val_psnr"] for r in half.log] == [r["val_psnr"] for r in flt.log]
    assert all(int(c) == 0 for c in _stat_counters(half.model))
    res = train(ds, tc, "linear")
    assert res.model.scales_learned() and all(int(c) >= 300 for c in _stat_counters(res.model))
    assert res.log[3]["loss"] < res.log[2]["loss"]   # the quantization-aware epochs learn
    _assert_resumed_run_same_bytes(ds, tc, res, tmp_path, stop_after=1)   # inside the float phase
    assert [qat_start_epoch(small_config(qat_start=f, **kw)) for f in (0, 0.3, 0.5, 0.9)] == [0, 1, 2, 3]
    assert qat_start_epoch(small_config(qat_start=0.5, quant="none", **kw)) == 0
    # another start gives another network
    res = train(ds, small_config(qat_start=0.25, **kw), "linear")
    export_model(res.model, _meta(ds), tmp_path / "b")
    assert _export_bytes(tmp_path / "b")["weights.i8"] != _export_bytes(tmp_path / "a")["weights.i8"]


def test_weight_average(tmp_path):
    """train.ema: the average follows its closed form (decay min(d, (1+n)/(10+n)) after the
    start), starts again at a warm restart, is what the run's model and its validation figure
    hold at the end (not the last step's weights), and a run resumed inside a period, the
    average in its checkpoint, gives the uninterrupted run's bytes."""
    from train.model import NATIVE
    from train.data import EvalSet
    from train.model import load_torch_checked
    from train.trainer import WeightAverage, eval_psnr, period_start
    # closed form, float64, against the float32 average
    p = torch.nn.Parameter(torch.zeros(3))
    wa = WeightAverage([p], 0.9)
    ref, vals = None, [1.0, 4.0, -2.0, 8.0, 0.5, 3.0, 7.0, -1.0, 2.0, 5.0, 6.0, -3.0, 9.0, 1.5]
    for n, v in enumerate(vals):
        with torch.no_grad():
            p.fill_(v)
        wa.update()
        ref = v if n == 0 else (lambda d: d * ref + (1 - d) * v)(min(0.9, (1 + n) / (10 + n)))
        assert abs(float(wa.avg[0][0]) - ref) <= 1e-5 * max(1.0, abs(ref))
    wa.swap()
    assert abs(float(p.detach()[0]) - ref) <= 1e-5 * max(1.0, abs(ref))
    assert float(wa.avg[0][0]) == vals[-1]
    assert [period_start(e, 2, 2) for e in range(8)] == [0, 0, 2, 2, 2, 2, 6, 6]
    if NATIVE.load() is None:
        pytest.skip("native training library unavailable")
    ds = fake_dataset()
    # Brevitas's statistics phase ends with epoch 3 (300 steps): the average starts in epoch
    # 4, and again at the restart, epoch 5.
    kw = dict(epochs=6, restart_first=4, restart_mult=1, batch_size=256, samples_per_epoch=256 * 100,
              hidden=32, qat_start=0.0, select_epochs=0)
    tc = small_config(ema=0.99, **kw)
    res = train(ds, tc, "linear")
    held = EvalSet(ds, "validation", tc.eval_pairs)
    assert round(eval_psnr(res.model, held, "linear"), 4) == res.log[-1]["val_psnr"]
    _assert_resumed_run_same_bytes(ds, tc, res, tmp_path, stop_after=5)   # inside the second period
    # the checkpoint holds the last step's weights; the run's model, their average
    raw = load_torch_checked(tmp_path / "run" / "checkpoint.pt")["model"]
    for name, a in res.model.named_parameters():
        assert not torch.equal(a, raw[name]), name


def test_select_epochs_keeps_the_best_of_the_last(tmp_path):
    """train.select_epochs: the run ships the weights of the best of its last K epochs on the
    validation pairs (the later on a tie): bit for bit those of the same run stopped after that
    epoch; a run resumed inside the window gives the same bytes; epochs whose weights an export
    would not ship (the float phase, Brevitas's statistics phase) are never candidates."""
    from train.model import NATIVE
    from train.data import EvalSet
    from train.model import load_torch_checked
    from train.trainer import eval_psnr
    if NATIVE.load() is None:
        pytest.skip("native training library unavailable")
    ds = fake_dataset()
    # the statistics phase's 300 steps end with epoch 3: of the window (epochs 3-6), epochs 4-6
    # are candidates
    kw = dict(epochs=6, restart_first=6, batch_size=256, samples_per_epoch=256 * 100, hidden=32,
              qat_start=0.0, eval_pairs=4, select_epochs=0)
    tc = small_config(**dict(kw, select_epochs=4))
    res = train(ds, tc, "linear")
    window = {r["epoch"]: r["val_psnr"] for r in res.log[3:]}
    top = max(window[e] for e in (4, 5, 6))
    best = max(e for e in (4, 5, 6) if window[e] == top)
    assert res.selected_epoch == best and round(res.selected_psnr, 4) == window[best]
    at = train(ds, small_config(**kw), "linear", stop_after_epochs=best)
    for (name, a), b in zip(res.model.named_parameters(), at.model.parameters()):
        assert torch.equal(a, b), name
    held = EvalSet(ds, "validation", tc.eval_pairs)
    assert round(eval_psnr(res.model, held, "linear"), 4) == window[best]
    _assert_resumed_run_same_bytes(ds, tc, res, tmp_path, stop_after=5)
    # float epochs 3-4 and quantization-aware epochs 5-6 in their statistics phase: none counts,
    # and the run keeps its last weights
    late = small_config(**dict(kw, qat_start=0.67, select_epochs=4))
    res = train(ds, late, "linear", out=tmp_path / "late", resume_key={"k": 1})
    assert res.selected_epoch is None
    raw = load_torch_checked(tmp_path / "late" / "checkpoint.pt")["model"]
    for name, a in res.model.named_parameters():
        if "scaling_impl" not in name:   # in the statistics phase, state_dict holds the statistics
            assert torch.equal(a, raw[name]), name


def test_scale_lr_is_the_learned_activation_scales_rate():
    """train.scale_lr: the optimizer group of the activation quantizers' learned scales (and
    only theirs) takes that multiple of the schedule's rate, as the loop applies it: at 0 a
    step leaves them where Brevitas's statistics phase put them, at 1 it moves them; weights
    and planes step either way."""
    from train.trainer import setup_training

    ds = fake_dataset()
    for lr_scale in (0.0, 1.0):
        model, opt = setup_training(ds, small_config(scale_lr=lr_scale), "fp32")
        names = {id(p): n for n, p in model.named_parameters()}
        for g in opt.param_groups:
            kinds = {"scale" if "scaling_impl" in names[id(p)] else "plane" if
                     names[id(p)].startswith("plane_") else "weight" for p in g["params"]}
            assert len(kinds) == 1, kinds
            want = {"scale": lr_scale, "plane": small_config().plane_lr, "weight": 1.0}[kinds.pop()]
            assert g["lr_scale"] == want
            for p in g["params"]:
                g["lr"] = 1e-2 * g["lr_scale"]            # the loop's assignment
                p.grad = torch.ones_like(p)
        before = {n: p.detach().clone() for n, p in model.named_parameters()}
        opt.step()
        for n, p in model.named_parameters():
            moved = not torch.equal(before[n], p.detach())
            assert moved == (lr_scale > 0 or "scaling_impl" not in n), (n, lr_scale)


def _stat_counters(model):
    from train.model import act_tensor_quant
    return [act_tensor_quant(i).scaling_impl.counter for i in model.idents]
