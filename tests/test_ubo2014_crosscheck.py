"""The UBO2014 reader (pipeline/formats/ubo2014.py) against an independent implementation:
btf-extractor 1.7.0 (Z. Velinov's C++ loader btf.hh behind a Cython wrapper), run in its own
environment .venv-btfx (made by set-up, requirements-btfx.txt; it needs numpy < 2). Both read
the same small .btf files, of header versions 1-4, colour models 0 and 11, ranks 1-6 and half,
float and double scalars.

What the two must agree on, and where they differ by design (docs/measured.md):

- **Orientation.** btf-extractor returns image row y as the file's row H − 1 − y (its loader
  swaps the rows at load, "Flip origin") in BGR order; this project keeps the file's rows
  (texel (x, y) is row y of S·Vᵀ, as btflib reads it) in RGB. The comparison flips and reverses.
- **Colour model 11.** btf-extractor decodes U = c1·Y + ε and clamps RGB to [0, 1]; btflib (the
  dataset's own library), and this reader, U = c1·(Y + ε), unclamped. The test clamps this
  reader's RGB and allows the ε difference, bounded from the stored channels
  (2.04·ε·(|c1 − 1| + |c2 − 1|)), and no more: a 10⁻³ error in the log-YUV step fails it.
- Fields btf-extractor reads but does not apply (RGB scale, colour mean and transform, cosine
  flag) are checked against closed forms in tests/test_measured_ubo2014.py instead.
"""
from __future__ import annotations

import os
import subprocess

import numpy as np
import pytest

from pipeline.config import REPO_ROOT
from pipeline.formats import ubo2014
from ubo_writer import BtfSpec, btf_bytes

BTFX = REPO_ROOT / ".venv-btfx" / "bin" / "python"
EPS = 1e-5
REL = {2: 1e-6, 4: 1e-6, 8: 1e-6}     # float32 arithmetic inside btf-extractor


def _spec(version, model, rank, scalar, seed, n=3, w=5, h=4):
    """A file whose images differ in every row and column (so a flip or a transpose shows) and
    whose log-YUV channels give RGB mostly inside [0, 1] (where btf-extractor does not clamp)."""
    rng = np.random.default_rng(seed)
    ang = lambda s: np.stack([np.random.default_rng(s).uniform(0.1, 1.2, n),
                              np.random.default_rng(s + 1).uniform(0.1, 6.2, n)], 1).astype(np.float32)
    if model == 0:
        u = [rng.uniform(0.0, 1.0, (n * n, rank)) for _ in range(3)]
        svt = [rng.uniform(0.0, 1.0 / rank, (w * h, rank)) for _ in range(3)]
    else:   # c0 = log Y in [−3, −0.5], c1 and c2 = U/Y, V/Y in about [−0.3, 0.3]
        u = [rng.uniform(0.5, 1.0, (n * n, rank)) for _ in range(3)]
        svt = [rng.uniform(-3.0, -0.5, (w * h, rank)) / rank] + \
              [rng.uniform(-0.3, 0.3, (w * h, rank)) / rank for _ in range(2)]
    return BtfSpec(view_angles=ang(seed), light_angles=ang(seed + 7), width=w, height=h, u=u,
                   svt=svt, scalar=scalar, colour_model=model, version=version,
                   xml=f"<btf seed='{seed}'/>")


CASES = [(v, m, r, s) for v in (1, 2, 3, 4) for m in (0, 11) for r, s in ((1, 4), (3, 2), (6, 8))]


@pytest.fixture(scope="module")
def extracted(tmp_path_factory):
    """Every case written once and decoded by btf-extractor in one run of .venv-btfx."""
    if not BTFX.is_file():
        pytest.fail(f"{BTFX} is missing: `make setup` makes .venv-btfx (requirements-btfx.txt)")
    folder = tmp_path_factory.mktemp("crosscheck")
    paths = []
    for i, case in enumerate(CASES):
        p = folder / f"case{i}.btf"
        p.write_bytes(btf_bytes(_spec(*case, seed=i)))
        paths.append(p)
    out = folder / "btfx.npz"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    r = subprocess.run([str(BTFX), str(REPO_ROOT / "tests" / "btfx_read.py"), str(out),
                        *map(str, paths)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    z = np.load(out)
    return {case: (paths[i], z[f"images_{i}"], z[f"angles_{i}"]) for i, case in enumerate(CASES)}


def _ours_as_btfx(b: ubo2014.UboBtf, light: int, view: int) -> np.ndarray:
    return b.image(view, light)[::-1, :, ::-1]


def _bound_11(b, view, light) -> np.ndarray:
    """|btf-extractor − btflib| for model 11, per texel and channel, from the stored channels."""
    c = b.channel_values(view, light)[::-1]
    return 2.04 * EPS * (np.abs(c[..., 1] - 1) + np.abs(c[..., 2] - 1))[..., None] + 1e-6


@pytest.mark.parametrize("case", CASES, ids=[f"v{v}-model{m}-rank{r}-f{s * 8}" for v, m, r, s in CASES])
def test_images_agree_with_btf_extractor(extracted, case):
    path, theirs, angles = extracted[case]
    b = ubo2014.read(path)
    assert theirs.shape == (b.n_lights, b.n_views, b.height, b.width, 3)
    # Its angles (degrees, rounded to 0.1, φ in [0, 360)) are the file's.
    for light in range(b.n_lights):
        for view in range(b.n_views):
            want = np.degrees(np.concatenate([b.light_angles[light], b.view_angles[view]]))
            want[[1, 3]] %= 360
            assert np.allclose(angles[light, view], want, atol=0.051), (angles[light, view], want)
    version, model, rank, scalar = case
    for light in range(b.n_lights):
        for view in range(b.n_views):
            got, ref = _ours_as_btfx(b, light, view), theirs[light, view]
            if model == 0:
                tol = REL[scalar] * max(1.0, np.abs(ref).max())
                assert np.max(np.abs(got - ref)) <= tol, (light, view, np.max(np.abs(got - ref)))
            else:
                err = np.abs(np.clip(got, 0.0, 1.0) - ref)
                assert np.all(err <= _bound_11(b, view, light)), (light, view, err.max())


def test_the_comparison_sees_a_flip_and_a_planted_log_yuv_error(extracted, monkeypatch):
    """The same comparison fails without the flip, and with a 10⁻³ error in one coefficient of
    the project's YUV -> RGB matrix."""
    path, theirs, _ = extracted[(4, 11, 3, 2)]
    b = ubo2014.read(path)
    ref = theirs[1, 2]
    assert np.all(np.abs(np.clip(_ours_as_btfx(b, 1, 2), 0, 1) - ref) <= _bound_11(b, 2, 1))
    unflipped = np.clip(b.image(2, 1)[:, :, ::-1], 0, 1)
    assert np.any(np.abs(unflipped - ref) > _bound_11(b, 2, 1))
    wrong = ubo2014.YUV_TO_RGB.copy()
    wrong[0, 2] *= 1.001
    monkeypatch.setattr(ubo2014, "YUV_TO_RGB", wrong)
    err = np.abs(np.clip(_ours_as_btfx(b, 1, 2), 0, 1) - ref)
    assert np.any(err > _bound_11(b, 2, 1)), err.max()
