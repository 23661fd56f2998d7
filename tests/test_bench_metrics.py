"""Metrics, timing and table helpers of bench/ on arrays built in code."""
import math

import numpy as np
import pytest

from pipeline import metrics
from pipeline.reference import network_inputs
from bench.plots import pareto_front
from bench.results import jsonable, number
from bench.timing import time_per_million, timing_inputs


def _display_image(rng, shape=(32, 32, 3)):
    # Display values away from 0 and 1 so that ±sigma never clips.
    return rng.uniform(0.2, 0.8, shape)


def test_identical_images_psnr_inf_ssim_one():
    rng = np.random.default_rng(1)
    lin = metrics.srgb_decode(_display_image(rng))
    m = metrics.image_metrics(lin, lin.copy())
    assert m["psnr"] == math.inf
    assert m["ssim"] == 1.0
    assert m["flip"] == 0.0


@pytest.mark.parametrize("sigma", [0.1, 0.01, 0.003])
def test_known_noise_gives_expected_psnr(sigma):
    # ±sigma with random signs: the MSE is exactly sigma², so PSNR = 20·log10(1/sigma).
    rng = np.random.default_rng(2)
    disp = _display_image(rng)
    noisy = disp + sigma * rng.choice([-1.0, 1.0], size=disp.shape)
    expected = -20.0 * math.log10(sigma)
    assert metrics.psnr(disp, noisy) == pytest.approx(expected, abs=0.01)
    # Through the full display transform: linear values whose sRGB encoding is disp / noisy.
    m = metrics.image_metrics(metrics.srgb_decode(disp), metrics.srgb_decode(noisy))
    assert m["psnr"] == pytest.approx(expected, abs=0.01)


def test_display_transform_clips_and_encodes():
    x = np.array([-1.0, 0.0, 0.0031308, 0.18, 1.0, 7.0])
    d = metrics.display(x)
    assert d[0] == 0.0 and d[1] == 0.0 and d[-2] == pytest.approx(1.0) and d[-1] == pytest.approx(1.0)
    assert d[2] == pytest.approx(12.92 * 0.0031308)
    assert d[3] == pytest.approx(1.055 * 0.18 ** (1 / 2.4) - 0.055)
    y = np.linspace(0, 1, 101)
    assert np.allclose(metrics.srgb_encode(metrics.srgb_decode(y)), y, atol=1e-12)


def test_psnr_is_worse_for_more_noise_and_ssim_below_one():
    rng = np.random.default_rng(3)
    disp = _display_image(rng)
    a = disp + rng.normal(0, 0.01, disp.shape)
    b = disp + rng.normal(0, 0.05, disp.shape)
    assert metrics.psnr(disp, a) > metrics.psnr(disp, b) + 10
    assert 0 < metrics.ssim(disp, b) < metrics.ssim(disp, a) < 1


def test_flip_scale_invariant_and_safe_on_black_and_tiny():
    rng = np.random.default_rng(4)
    ref = rng.uniform(0.01, 1.0, (16, 16, 3))
    test = ref * rng.uniform(0.8, 1.2, ref.shape)
    f1 = metrics.flip_hdr(ref, test)
    assert 0.01 < f1 < 0.5
    # flip-evaluator itself exits the process on a reference peak of 1e-8; ours rescales.
    assert metrics.flip_hdr(ref * 1e-9, test * 1e-9) == pytest.approx(f1, rel=1e-4)
    assert math.isnan(metrics.flip_hdr(np.zeros_like(ref), test))
    assert math.isnan(metrics.flip_hdr(ref, np.full_like(ref, np.nan)))
    assert metrics.flip_map(ref, test).shape == (16, 16)


def test_batch_metrics_means_and_counts():
    rng = np.random.default_rng(5)
    ref = metrics.srgb_decode(rng.uniform(0.2, 0.8, (3, 16, 16, 3)))
    pred = ref.copy()
    pred[1] = metrics.srgb_decode(metrics.srgb_encode(ref[1]) + 0.01)
    pred[2, 0, 0, 0] = np.nan
    ref[0] = 0.0
    pred[0] = 0.0
    m = metrics.batch_metrics(ref, pred)
    assert m["psnr"][0] == math.inf and m["psnr"][1] == pytest.approx(40.0, abs=0.01)
    assert math.isnan(m["psnr"][2]) and math.isnan(m["mean_psnr"])
    assert m["flip_skipped"] == 2 and m["mean_flip"] == pytest.approx(m["flip"][1])
    assert m["nonfinite_pred"] == 1
    with pytest.raises(ValueError, match="shape"):
        metrics.batch_metrics(ref, pred[:2])


def test_ten_planted_speckles_are_found_exactly():
    """A smooth textured reference (a wrapped gradient) and a prediction equal to it but for
    10 isolated texels brightened by 0.3 in display value: exactly 10 speckles, on the right
    texels. A spike the reference has too, a texel changed by less than the threshold and a
    bright line are not counted."""
    from pipeline.metrics import batch_metrics, display, speckle_mask, srgb_decode

    rng = np.random.default_rng(5)
    h = w = 32
    y, x = np.mgrid[0:h, 0:w]
    base = 0.4 + 0.2 * np.sin(2 * np.pi * x / w)[..., None] * np.array([1.0, 0.8, 0.6])
    ref = srgb_decode(np.broadcast_to(base, (h, w, 3)).copy()).astype(np.float32)
    pred = ref.copy()
    cells = rng.choice(h * w // 16, size=10, replace=False)      # one texel per 4×4 cell
    planted = [(4 * (c // (w // 4)) + 1, 4 * (c % (w // 4)) + 2) for c in cells]
    for r, c in planted:
        pred[r, c] = srgb_decode(np.clip(display(pred[r, c]) + 0.3, 0, 1))
    mask = speckle_mask(ref, pred)
    assert mask.sum() == 10 and all(mask[r, c] for r, c in planted)
    both = ref.copy()
    both[5, 5] = srgb_decode(np.clip(display(both[5, 5]) + 0.3, 0, 1))   # the reference's own
    faint = both.copy()
    faint[20, 20] = srgb_decode(np.clip(display(faint[20, 20]) + 0.05, 0, 1))
    assert speckle_mask(both, both).sum() == 0 and speckle_mask(both, faint).sum() == 0
    line = ref.copy()                                   # a bright line is not isolated texels
    line[10, :] = srgb_decode(np.clip(display(line[10, :]) + 0.3, 0, 1))
    assert speckle_mask(ref, line).sum() == 0
    m = batch_metrics(np.stack([ref, ref]), np.stack([pred, ref]), flip=False)
    assert m["speckles"] == [10, 0] and m["speckle_texels"] == 10 and m["speckle_pairs"] == 1


def test_time_per_million_median_after_warmup():
    calls = []
    clock = iter([0.0, 2.0, 10.0, 11.0, 20.0, 26.0])  # repeats of 2, 1 and 6 s

    import bench.timing as timing
    real = timing.time.perf_counter
    timing.time.perf_counter = lambda: next(clock)
    try:
        t = time_per_million(lambda: calls.append(1), n_samples=500_000, warmup=2, repeats=3)
    finally:
        timing.time.perf_counter = real
    assert len(calls) == 5
    assert t["repeat_s"] == [2.0, 1.0, 6.0] and t["median_s"] == 2.0
    assert t["s_per_million"] == pytest.approx(4.0)


def test_timing_inputs_cycle():
    uv = np.arange(10, dtype=np.float32).reshape(5, 2)
    a, b, c = timing_inputs(uv, uv, uv, 12)
    assert a.shape == (12, 2) and np.array_equal(a[5:10], uv) and np.array_equal(a[10:], uv[:2])


def test_jsonable_roundtrip_and_pareto_front():
    j = jsonable({"a": [math.inf, -math.inf, math.nan, np.float32(1.5)], "b": np.int64(3)})
    assert j == {"a": ["inf", "-inf", "nan", 1.5], "b": 3}
    assert number("inf") == math.inf and math.isnan(number(None))
    # (time, error): point 2 is dominated by point 1, point 3 has no finite error.
    assert pareto_front([1.0, 2.0, 3.0, 0.5], [0.5, 0.2, 0.3, math.nan]) == [0, 1]


def test_cuda_backend_reads_kernel_outputs_and_event_timing(monkeypatch, tmp_path):
    # No GPU here: the host program is replaced by the emulator on the same packed inputs,
    # which is what the kernel must return byte for byte (docs/contract.md).
    from bench import backends
    from infer_cuda import emulator, kernel
    from bench.synthetic import random_export

    export = random_export(tmp_path / "export", seed=1, resolution=16, hd_resolution=8)
    em = emulator.load(export, impl="numpy")
    calls = []

    def fake_run_kernel(folder, packed, dequant="fp32", repeats=5, warmup=1, frames=""):
        calls.append((repeats, warmup, frames))
        uv, h2, d2 = kernel.unpack_inputs(packed)
        return em.infer(uv, h2, d2, dequant), {"input_kernel_ms_median": 0.25, "device": "fake"}

    monkeypatch.setattr(kernel, "gpu_available", lambda: True)
    monkeypatch.setattr(kernel, "run_kernel", fake_run_kernel)
    be = backends._cuda_backend(export, "half")
    rng = np.random.default_rng(0)
    uv = rng.random((100, 2), dtype=np.float32)
    wo = np.tile(np.array([[0.3, 0.1, 0.95]], np.float32), (100, 1))
    wi = np.tile(np.array([[-0.2, 0.4, 0.89]], np.float32), (100, 1))
    h2, d2 = network_inputs(wo, wi, em.lift)
    expected = em.infer(*kernel.unpack_inputs(kernel.pack_inputs(uv, h2, d2)), dequant="half")
    assert np.array_equal(be.predict(uv, wo, wi), expected)
    t = be.timed_net(uv, h2, d2, 2, 7)
    assert calls[-1][:2] == (7, 2) and "1920x1080" in calls[-1][2]
    assert t["s_per_million"] == pytest.approx(0.25e-3 * 1e6 / 100)
    monkeypatch.setattr(kernel, "gpu_available", lambda: False)
    assert backends._cuda_backend(export, "fp32").skip == "no GPU on this machine"
