"""Material generators: registry, seeding, tileability, value ranges, parameter errors and the
image generator reading EXR and PNG maps."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import GENERATORS, ConfigError, MaterialConfig, load_config

from synth import materials as M

PROCEDURAL = ("leather", "fabric", "tiles", "metal", "flat")


def mat(generator, seed=1, **params):
    return MaterialConfig(name=f"test_{generator}", generator=generator, seed=seed,
                          output_space="linear", params=params)


def test_registry_matches_pipeline():
    assert tuple(M.REGISTRY) == GENERATORS
    for name in PROCEDURAL:
        assert load_config("smoke", name).material.generator == name


@pytest.mark.parametrize("gen", PROCEDURAL)
def test_seeded_ranges_and_height(gen):
    a, b = M.generate(mat(gen, 4), 64), M.generate(mat(gen, 4), 64)
    c = M.generate(mat(gen, 5), 64)
    for key in ("base_color", "roughness", "metallic"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        x = getattr(a, key)
        assert x.dtype == np.float32 and np.all(np.isfinite(x))
        assert x.min() >= 0 and x.max() <= 1
    assert not np.array_equal(a.base_color, c.base_color)
    assert a.roughness.min() >= M.MIN_ROUGHNESS
    if gen == "flat":
        assert a.height is None and a.flat
    else:
        assert not a.flat and np.ptp(a.height) > 1e-3
    if gen == "metal":
        assert np.all(a.metallic == 1) and a.roughness.mean() < 0.2


@pytest.mark.parametrize("gen", ["leather", "fabric", "tiles", "metal"])
def test_maps_tile_seamlessly(gen):
    """Across the wrap-around border the height changes no more than between interior
    neighbours (a seam would be a jump)."""
    h = M.generate(mat(gen, 2), 128).height.astype(np.float64)
    for axis in (0, 1):
        inner = np.abs(np.diff(h, axis=axis))
        wrap = np.abs(np.take(h, 0, axis=axis) - np.take(h, -1, axis=axis))
        assert wrap.max() <= inner.max() + 1e-9
        assert wrap.mean() < 3 * inner.mean() + 1e-9


def test_pattern_independent_of_resolution():
    lo, hi = M.generate(mat("fabric", 3), 32), M.generate(mat("fabric", 3), 128)
    # Texel centres of R = 32 are averages of 4×4 texels of R = 128 in position: compare the
    # R = 128 texels nearest to them (offset 1.5 texels rounds to index 4y+1 or 4y+2).
    sub = hi.height[1::4, 1::4]
    assert np.corrcoef(lo.height.ravel(), sub.ravel())[0, 1] > 0.9


def test_height_scale_and_parameters():
    base = M.generate(mat("tiles"), 32)
    double = M.generate(mat("tiles"), 32, height_scale=2.0)
    np.testing.assert_allclose(double.height, 2 * base.height, rtol=1e-6)
    assert M.generate(mat("tiles"), 32, height_scale=0.0).flat
    deep = M.generate(mat("tiles", depth=0.04), 32)
    assert deep.height.max() > 1.9 * base.height.max()
    with pytest.raises(ConfigError, match=r"materials.test_tiles.params.colour"):
        M.generate(mat("tiles", colour=[1, 0, 0]), 32)
    with pytest.raises(ConfigError, match="bsdf"):
        M.generate(mat("flat", bsdf="phong"), 16)


@pytest.mark.parametrize("gen, params, key", [
    ("leather", {"roughness": 2}, "roughness"),            # was clipped to 1 silently
    ("leather", {"roughness": 0}, "roughness"),            # was the same as 1e-6
    ("leather", {"amplitude": "1e30"}, "amplitude"),       # --set gives a string; a 1e30 height
    ("fabric", {"threads": 2.5}, "threads"),
    ("tiles", {"color": [0.5, 1.5, 0.2]}, "color"),
    ("metal", {"eta": [0.2, -1, 0.3]}, "eta"),
    ("flat", {"specular": "abc"}, None),                    # not a number: the generator's error
])
def test_parameter_ranges(gen, params, key):
    """Every numeric parameter is inside its documented range (docs/formats.md) before anything
    renders; the message names the key and the range."""
    name = f"materials.test_{gen}.params"
    with pytest.raises(ConfigError, match=(rf"{name}\.{key}: .*(out of range|whole number)" if key else name)):
        M.generate(mat(gen, **params), 16)
    # The defaults and the range's own ends are accepted.
    M.generate(mat(gen, roughness=M.MIN_ROUGHNESS), 16)
    M.generate(mat(gen, roughness=1.0), 16)


def _write(path, pixels, fmt):
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], fmt)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    assert out.write_image(pixels)
    out.close()


def test_image_generator_reads_exr_and_png(tmp_path):
    import OpenImageIO as oiio

    r = 16
    rng = np.random.default_rng(0)
    colour = rng.random((r, r, 3)).astype(np.float32)
    height = rng.random((r, r, 1)).astype(np.float32)
    rough8 = rng.integers(0, 256, (r, r, 1), dtype=np.uint8)
    srgb8 = rng.integers(0, 256, (r, r, 3), dtype=np.uint8)
    _write(tmp_path / "colour.exr", colour, oiio.FLOAT)
    _write(tmp_path / "height.exr", height, oiio.FLOAT)
    _write(tmp_path / "rough.png", rough8, oiio.UINT8)
    _write(tmp_path / "srgb.png", srgb8, oiio.UINT8)
    m = M.generate(mat("image", base_color=str(tmp_path / "colour.exr"),
                       roughness=str(tmp_path / "rough.png"), metallic=0.25,
                       height=str(tmp_path / "height.exr"), height_amplitude=0.02), r)
    np.testing.assert_allclose(m.base_color, colour, rtol=0, atol=1e-7)       # EXR: linear
    np.testing.assert_allclose(m.roughness, np.clip(rough8[..., 0] / 255.0, M.MIN_ROUGHNESS, 1),
                               atol=1e-6)
    np.testing.assert_allclose(m.height, height[..., 0] * 0.02, rtol=1e-6)
    assert np.all(m.metallic == 0.25)
    p = M.generate(mat("image", base_color=str(tmp_path / "srgb.png")), r)
    c = srgb8 / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)    # PNG: sRGB decoded
    np.testing.assert_allclose(p.base_color, lin, atol=1e-6)
    assert p.height is None and p.flat
    # Another size is resampled periodically to R.
    q = M.generate(mat("image", base_color=str(tmp_path / "colour.exr")), 2 * r)
    assert q.base_color.shape == (2 * r, 2 * r, 3)
    assert M.input_files(mat("image", base_color=str(tmp_path / "colour.exr"))) == \
        [tmp_path / "colour.exr"]
    with pytest.raises(ConfigError, match="not found"):
        M.generate(mat("image", base_color=str(tmp_path / "nope.png")), r)
