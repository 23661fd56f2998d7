"""Physics checks of the synth renderer: closed forms, reciprocity, flat fast path against ray
tracing, self-shadowing in the tiles' grooves and periodic edges."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline import directions
from pipeline.config import load_config
from synth.mitsuba_env import select_variant

select_variant("auto")

from synth.materials import generate  # noqa: E402  (after the variant is chosen)
from synth.render import MitsubaRenderer, corner_heights, needs_shadow_rays  # noqa: E402


def material(name, *sets, r=16):
    cfg = load_config("smoke", name, [f"synth.resolution={r}", *sets])
    return cfg, generate(cfg.material, r, cfg.synth.height_scale)


def rel_err(a, b, floor=1e-12):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.abs(a - b) / np.maximum(np.abs(b), floor)


def some_pairs(k=12, seed=3):
    p = directions.heldout_pairs(k, seed)
    return p.wo, p.wi


def test_lambertian_flat_closed_form_both_paths():
    _, maps = material("flat", "material.params.bsdf=diffuse")
    assert maps.flat
    wo, wi = some_pairs()
    expect = maps.base_color[None].astype(np.float64) * (wi[:, 2] / np.pi)[:, None, None, None]
    for trace in (False, True):
        got = MitsubaRenderer(maps, 2, tan_max=20, trace=trace).render_pairs(wo, wi)
        assert got.dtype == np.float32 and got.shape == expect.shape
        assert rel_err(got, expect).max() < 1e-5, trace
    # Grid view under all grid lights: the same closed form.
    d = directions.grid_directions(3)
    got = MitsubaRenderer(maps, 1).render_view(d[4], d)
    expect = maps.base_color[None] * (d[:, 2] / np.pi)[:, None, None, None]
    assert rel_err(got, expect).max() < 1e-5


@pytest.mark.parametrize("name", ["flat", "metal"])
def test_reciprocity_on_flat_principled(name):
    # metal rendered flat (height_scale 0): a metallic, glossy lobe; flat: paint and gold inlays.
    _, maps = material(name, "synth.height_scale=0")
    assert maps.flat
    wo, wi = some_pairs(16, seed=5)
    # Half of the pairs mirror wo about the normal, so the specular peaks are compared too.
    wi[::2] = wo[::2] * np.array([-1.0, -1.0, 1.0])
    rd = MitsubaRenderer(maps, 1)
    f_ab = rd.render_pairs(wo, wi).astype(np.float64) / wi[:, 2, None, None, None]
    f_ba = rd.render_pairs(wi, wo).astype(np.float64) / wo[:, 2, None, None, None]
    assert np.all(np.isfinite(f_ab)) and f_ab.max() > 1.0  # highlights present
    assert rel_err(f_ab, f_ba, floor=1e-6).max() < 2e-4


def test_flat_fast_path_matches_ray_tracing():
    _, maps = material("flat", r=32)
    d = directions.grid_directions(4)
    wo, wi = some_pairs(8)
    for s in (1, 2, 3):  # odd s puts a sample at each texel centre, even s on cell diagonals
        fast = MitsubaRenderer(maps, s, trace=False)
        traced = MitsubaRenderer(maps, s, trace=True)
        assert fast.path == "flat" and traced.path == "traced"
        for io in (0, 5, 15):
            a, b = fast.render_view(d[io], d), traced.render_view(d[io], d)
            assert rel_err(a, b, floor=1e-30).max() < 1e-5, (s, io)
        assert rel_err(fast.render_pairs(wo, wi), traced.render_pairs(wo, wi), 1e-30).max() < 1e-5


def test_tiles_grooves_self_shadow_at_grazing_light():
    r = 64  # two tiles of 32 texels: grout grooves about 2.5 texels wide, 0.02 deep
    _, tiles = material("tiles", "material.params.tiles=2", r=r)
    _, flat_tiles = material("tiles", "material.params.tiles=2", "synth.height_scale=0", r=r)
    assert not tiles.flat and flat_tiles.flat
    # Groove floor: texels whose mesh cell (its four corner heights) lies low.
    hc = corner_heights(tiles.height)
    cell_top = np.maximum.reduce([hc, np.roll(hc, -1, 1), np.roll(hc, -1, 0),
                                  np.roll(hc, (-1, -1), (0, 1))])
    groove = cell_top < 0.3 * hc.max()
    # Grooves running along y (whole columns of groove) face a light coming along +x.
    across = groove & groove.all(axis=0)[None, :]
    assert across.sum() >= 2 * r
    top_view = directions.square_to_hemisphere(np.array([[0.5, 0.5]]))      # wo = +z
    grazing = directions.square_to_hemisphere(np.array([[0.9924, 0.5]]))    # θi ≈ 80°, along +x
    assert abs(np.degrees(np.arccos(grazing[0, 2])) - 80) < 0.5
    with_h = MitsubaRenderer(tiles, 2, tan_max=8).render_pairs(top_view, grazing)[0].mean(-1)
    without = MitsubaRenderer(flat_tiles, 2).render_pairs(top_view, grazing)[0].mean(-1)
    # Shadowed grooves: far darker than the same texels without height, mostly fully black,
    # which a flat surface under a light above its horizon never is.
    assert with_h[across].mean() < 0.25 * without[across].mean()
    assert (with_h[across] == 0).mean() > 0.5 and (without > 0).all()
    # Tile tops facing the light stay lit.
    assert with_h[~groove].mean() > 0.5 * without[~groove].mean()


@pytest.mark.parametrize("name", ["tiles", "leather"])
def test_periodic_edges_continue(name):
    """Rolling every map by half a tile must roll the image by the same amount: texels at the
    left/right (and top/bottom) edges then sit in the middle, so they must see the same
    neighbouring geometry there as at the edge."""
    r = 32
    _, maps = material(name, r=r)
    rolled = generate(load_config("smoke", name).material, r)
    for key in ("base_color", "roughness", "metallic", "height"):
        setattr(rolled, key, np.roll(getattr(maps, key), (r // 2, r // 2), axis=(0, 1)))
    # Grazing views and lights (θ ≈ 74-80°) shift hits and shadows by several texels across the
    # tile border, in x for the first pair and in y for the second.
    wo = directions.square_to_hemisphere(np.array([[0.985, 0.5], [0.5, 0.02]]))
    wi = directions.square_to_hemisphere(np.array([[0.02, 0.6], [0.6, 0.985]]))
    tan = float(np.max(np.hypot(np.r_[wo, wi][:, 0], np.r_[wo, wi][:, 1]) / np.r_[wo, wi][:, 2]))
    a = MitsubaRenderer(maps, 2, tan_max=tan).render_pairs(wo, wi)
    b = MitsubaRenderer(rolled, 2, tan_max=tan).render_pairs(wo, wi)
    a_rolled = np.roll(a, (r // 2, r // 2), axis=(1, 2))
    err = np.abs(a_rolled - b) / (np.abs(b) + 1e-3)
    # Floating point may flip a rare sample at a shadow boundary, nothing more.
    assert np.median(err) < 1e-5 and (err > 1e-3).mean() < 2e-3
    # And the wrap-around column pair differs no more than interior neighbouring columns do.
    wrap = np.abs(a[:, :, 0] - a[:, :, -1]).mean()
    inner = np.abs(np.diff(a, axis=2)).mean()
    assert wrap < 3 * inner


def test_no_negative_or_nonfinite_values_any_material():
    wo, wi = some_pairs(6, seed=11)
    for name in ("leather", "fabric", "tiles", "metal", "flat"):
        _, maps = material(name)
        img = MitsubaRenderer(maps, 1, tan_max=30).render_pairs(wo, wi)
        assert np.all(np.isfinite(img)) and img.min() >= 0, name
        assert img.max() > 0, name


@pytest.mark.parametrize("name", ["leather", "metal", "tiles"])
def test_shadow_ray_skip_is_exact(name):
    """Lights steeper than every slope of the height field skip their shadow rays; tracing them
    anyway must change nothing (up to a rare sample flipped by floating point at a boundary)."""
    _, maps = material(name, r=64)
    grazing = directions.square_to_hemisphere(np.array([[0.995, 0.5], [0.5, 0.005],
                                                        [0.01, 0.99], [0.8, 0.3]]))
    d = np.concatenate([directions.grid_directions(6), grazing])
    rd = MitsubaRenderer(maps, 2, tan_max=20)
    skipped = ~needs_shadow_rays(rd.hull, d)
    assert skipped.any() and (name == "metal" or not skipped.all())
    fast = rd.render_view(d[8], d)
    rd.hull = np.array([[1e9, 1e9], [-1e9, -1e9], [1e9, -1e9], [-1e9, 1e9]])  # trace every light
    assert needs_shadow_rays(rd.hull, d).all()
    full = rd.render_view(d[8], d)
    if name != "metal":                         # too shallow for more than specks of shadow
        assert (full[~skipped] == 0).any()      # the traced lights do cast shadows
    differ = np.abs(fast - full) > 1e-6 * np.abs(full)
    assert differ.mean() < 1e-3


def test_parallax_corrected_raised_plane_is_unshifted():
    """A plane raised to z = c: without correction texel u shows the maps at u + c·tan θo along
    the view's azimuth (a whole number of texels here), corrected it shows the maps at u itself.
    Both against the flat path's direct evaluation of the same maps."""
    r = 16
    _, maps = material("flat", r=r)
    flat = MitsubaRenderer(maps, 1, trace=False)
    maps.height = np.full((r, r), 2.0 / r, np.float32)     # two texels up
    wo = np.array([[1.0, 0.0, 1.0], [0.0, -1.0, 1.0]]) / np.sqrt(2)   # tan θo = 1
    wi = np.array([[0.2, 0.3, 0.93], [-0.4, 0.1, 0.9]])
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    expect = flat.render_pairs(wo, wi)
    corrected = MitsubaRenderer(maps, 1, tan_max=2, parallax="corrected")
    plain = MitsubaRenderer(maps, 1, tan_max=2, parallax="none")
    assert corrected.path == plain.path == "traced"
    assert rel_err(corrected.render_pairs(wo, wi), expect, 1e-30).max() < 1e-5
    got = plain.render_pairs(wo, wi)
    # Image rows are v, columns u: view 0 looks along +x (shift +2 columns), view 1 along −y.
    assert rel_err(got[0], np.roll(expect[0], -2, axis=1), 1e-30).max() < 1e-5
    assert rel_err(got[1], np.roll(expect[1], 2, axis=0), 1e-30).max() < 1e-5
    assert rel_err(got[0], expect[0], 1e-30).max() > 0.01
    # One view under many lights takes the other code path: the same values.
    view = corrected.render_view(wo[0], wi)
    assert rel_err(view[0], expect[0], 1e-30).max() < 1e-5


def test_parallax_corrected_equals_plain_at_the_normal_view():
    _, maps = material("tiles", r=32)
    d = directions.grid_directions(3)
    up = np.array([0.0, 0.0, 1.0])
    a = MitsubaRenderer(maps, 2, parallax="none").render_view(up, d)
    b = MitsubaRenderer(maps, 2, parallax="corrected").render_view(up, d)
    assert np.array_equal(a, b)


def test_parallax_auto_is_corrected_where_the_renderer_can():
    from synth.renderers import effective_parallax

    assert effective_parallax("mitsuba", "auto") == "corrected"
    assert effective_parallax("blender", "auto") == "none"
    assert effective_parallax("mitsuba", "none") == "none"
    assert effective_parallax("blender", "corrected") == "corrected"   # refused by the renderer


def test_blender_refuses_the_corrected_convention_before_starting():
    from pipeline.config import ConfigError
    from synth.render_blender import BlenderRenderer

    _, maps = material("tiles", r=8)
    with pytest.raises(ConfigError, match="synth.parallax: 'corrected' needs synth.renderer mitsuba"):
        BlenderRenderer(maps, 1, parallax="corrected", identity={"python": "/nonexistent"})
