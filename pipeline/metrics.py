"""Image quality metrics of docs/benchmarks.md: PSNR and SSIM on display-transformed images (clip to
[0,1], sRGB transfer, data_range 1) and FLIP (HDR) on linear values, per image and mean."""
from __future__ import annotations

import math

import numpy as np
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

# Below this peak value FLIP's own exposure search breaks down in float32 and its C++ side ends
# the whole process ("Start exposure must be smaller than stop exposure!"), measured at 1e-8.
# HDR-FLIP derives its exposure range from the reference, so it is invariant to a common scale
# of both images: we divide both by the reference's peak, which keeps tiny images safe.
_FLIP_MIN_PEAK = 1e-30


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB transfer of values already in [0,1] (float64 out)."""
    x = np.asarray(linear, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308),
                                                                  1.0 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """Inverse of srgb_encode (used by tests to build images with a known display error)."""
    y = np.asarray(encoded, dtype=np.float64)
    return np.where(y <= 0.04045, y / 12.92, np.power((np.maximum(y, 0.04045) + 0.055) / 1.055,
                                                      2.4))


def display(linear: np.ndarray) -> np.ndarray:
    """Display transform of docs/benchmarks.md: clip to [0,1], then the sRGB transfer. NaN stays NaN, so a
    broken prediction shows up as a non-finite metric instead of being clipped away."""
    x = np.asarray(linear, dtype=np.float64)
    return srgb_encode(np.clip(x, 0.0, 1.0))


def psnr(ref_display: np.ndarray, test_display: np.ndarray) -> float:
    """PSNR in dB of two display images with data range 1; identical images give inf."""
    ref = np.asarray(ref_display, dtype=np.float64)
    test = np.asarray(test_display, dtype=np.float64)
    _same_shape(ref, test)
    if not (np.isfinite(ref).all() and np.isfinite(test).all()):
        return math.nan
    if np.array_equal(ref, test):
        return math.inf  # skimage would divide by zero with a warning
    return float(peak_signal_noise_ratio(ref, test, data_range=1.0))


def ssim(ref_display: np.ndarray, test_display: np.ndarray) -> float:
    """SSIM (scikit-image, Gaussian-free 7x7 window, channels averaged) of two [H,W,3] display
    images with data range 1; identical images give 1."""
    ref = np.asarray(ref_display, dtype=np.float64)
    test = np.asarray(test_display, dtype=np.float64)
    _same_shape(ref, test)
    if not (np.isfinite(ref).all() and np.isfinite(test).all()):
        return math.nan
    win = min(7, ref.shape[0], ref.shape[1])
    win -= 1 - win % 2  # skimage wants an odd window that fits the image
    return float(structural_similarity(ref, test, data_range=1.0, channel_axis=-1, win_size=win))


_FLIP = None


def _flip():
    """flip_evaluator, with its bundled OpenMP runtime set to one thread: on this 2-core machine
    a 128² image took 210-320 ms with two threads (spin-waiting against the other work) and
    54-80 ms with one, with identical results. Only flip's own libgomp copy is touched, not
    torch's."""
    global _FLIP
    if _FLIP is None:
        import ctypes
        import glob
        import os

        import flip_evaluator

        libs = os.path.join(os.path.dirname(flip_evaluator.__file__), os.pardir,
                            "flip_evaluator.libs")
        for path in sorted(glob.glob(os.path.join(libs, "libgomp*.so*"))):
            try:
                ctypes.CDLL(path).omp_set_num_threads(1)
            except (OSError, AttributeError):
                pass
        _FLIP = flip_evaluator
    return _FLIP


def flip_hdr(ref_linear: np.ndarray, test_linear: np.ndarray) -> float:
    """Mean HDR-FLIP error of two linear [H,W,3] images (flip-evaluator). Negative test values are
    clipped to 0 (FLIP requires non-negative input); a black or non-finite reference gives NaN."""
    flip_evaluator = _flip()
    ref = np.asarray(ref_linear, dtype=np.float64)
    test = np.asarray(test_linear, dtype=np.float64)
    _same_shape(ref, test)
    if not (np.isfinite(ref).all() and np.isfinite(test).all()):
        return math.nan
    ref = np.maximum(ref, 0.0)
    test = np.maximum(test, 0.0)
    peak = float(ref.max())
    if peak <= _FLIP_MIN_PEAK:
        return math.nan
    ref32 = np.ascontiguousarray(ref / peak, dtype=np.float32)
    test32 = np.ascontiguousarray(test / peak, dtype=np.float32)
    _, mean_error, _ = flip_evaluator.evaluate(ref32, test32, "HDR", applyMagma=False)
    return float(mean_error)


def flip_map(ref_linear: np.ndarray, test_linear: np.ndarray) -> np.ndarray:
    """Per-pixel HDR-FLIP error map [H,W] in [0,1] (for the report's heat maps); zeros for a
    black reference."""
    flip_evaluator = _flip()
    ref = np.maximum(np.nan_to_num(np.asarray(ref_linear, dtype=np.float64)), 0.0)
    test = np.maximum(np.nan_to_num(np.asarray(test_linear, dtype=np.float64)), 0.0)
    peak = float(ref.max())
    if peak <= _FLIP_MIN_PEAK:
        return np.zeros(ref.shape[:2], dtype=np.float32)
    err, _, _ = flip_evaluator.evaluate(np.ascontiguousarray(ref / peak, dtype=np.float32),
                                        np.ascontiguousarray(test / peak, dtype=np.float32),
                                        "HDR", applyMagma=False, computeMeanError=False)
    return np.asarray(err, dtype=np.float32).reshape(ref.shape[:2])


def image_metrics(ref_linear: np.ndarray, test_linear: np.ndarray, flip: bool = True) -> dict:
    """PSNR, SSIM (display) and FLIP (linear; NaN when flip=False) of one image pair."""
    ref_d, test_d = display(ref_linear), display(test_linear)
    return {"psnr": psnr(ref_d, test_d), "ssim": ssim(ref_d, test_d),
            "flip": flip_hdr(ref_linear, test_linear) if flip else math.nan}


# Speckles (docs/benchmarks.md): isolated texels that the prediction paints and the reference
# does not have. A texel stands out of its neighbourhood by m when, in some channel of the
# display value, it is above the largest of its 8 neighbours by m or below the smallest by m (the
# texture wraps); a line or an edge does not stand out (its texels have neighbours like them).
# A speckle stands out by more than SPECKLE_DELTA in the prediction and by at most SPECKLE_CALM
# in the reference.
SPECKLE_DELTA = 0.08
SPECKLE_CALM = 0.03


def stand_out(img_display: np.ndarray) -> np.ndarray:
    """[H,W]: by how much each texel of an [H,W,3] image stands out of its 8 neighbours (above
    their maximum or below their minimum, the largest over channels; 0 if it is within them)."""
    from scipy.ndimage import maximum_filter, minimum_filter

    ring = np.ones((3, 3, 1), bool)
    ring[1, 1, 0] = False
    x = np.asarray(img_display, np.float32)
    hi = maximum_filter(x, footprint=ring, mode="wrap")
    lo = minimum_filter(x, footprint=ring, mode="wrap")
    return np.maximum(np.maximum(x - hi, lo - x), 0).max(axis=-1)


def speckle_mask(ref_linear: np.ndarray, test_linear: np.ndarray) -> np.ndarray:
    """[H,W] bool: the speckle texels of test against ref (linear RGB [H,W,3])."""
    return ((stand_out(display(np.asarray(test_linear, np.float32))) > SPECKLE_DELTA)
            & (stand_out(display(np.asarray(ref_linear, np.float32))) <= SPECKLE_CALM))


def batch_metrics(ref: np.ndarray, pred: np.ndarray, flip: bool = True) -> dict:
    """Per-image and mean metrics of [K,H,W,3] references and predictions. The mean is over
    images of the per-image values (an inf PSNR makes the mean inf; a NaN FLIP of a black
    reference is left out of the FLIP mean and counted). flip=False leaves FLIP out (about
    0.2 s per 128² image, the largest cost of a bench run): its values are then NaN."""
    ref = np.asarray(ref)
    pred = np.asarray(pred)
    _same_shape(ref, pred)
    if ref.ndim != 4 or ref.shape[-1] != 3:
        raise ValueError(f"batch_metrics: images must be [K,H,W,3], got {ref.shape}")
    per = [image_metrics(ref[k], pred[k], flip) for k in range(ref.shape[0])]
    out = {m: [p[m] for p in per] for m in ("psnr", "ssim", "flip")}
    out["mean_psnr"] = _mean(out["psnr"])
    out["mean_ssim"] = _mean(out["ssim"])
    flips = [f for f in out["flip"] if not math.isnan(f)]
    out["mean_flip"] = float(np.mean(flips)) if flips else math.nan
    out["flip_skipped"] = len(out["flip"]) - len(flips) if flip else 0
    out["flip_computed"] = bool(flip)
    out["nonfinite_pred"] = int(np.size(pred) - np.count_nonzero(np.isfinite(pred)))
    out["speckles"] = [int(speckle_mask(ref[k], pred[k]).sum()) for k in range(ref.shape[0])]
    out["speckle_texels"] = int(sum(out["speckles"]))
    out["speckle_pairs"] = int(sum(1 for c in out["speckles"] if c))
    return out


def _mean(values) -> float:
    return float(np.mean(np.asarray(values, dtype=np.float64))) if len(values) else math.nan


def _same_shape(a: np.ndarray, b: np.ndarray) -> None:
    if a.shape != b.shape:
        raise ValueError(f"reference shape {a.shape} and prediction shape {b.shape} differ")
