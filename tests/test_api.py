"""The public API (neural_btf, docs/api.md): the quick start runs as written from another folder
with .venv's Python and no PYTHONPATH (the project is installed into .venv by make setup), and
the Material gives the emulator's bytes, tiled and synthesized, and the tracer's relief."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import python_block


def test_quick_start_runs_as_written(smoke_build, tmp_path):
    export = smoke_build / "smoke" / "leather" / "export"
    (tmp_path / "quickstart.py").write_text(python_block("api.md"))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "quickstart.py", str(export)], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Material(" in r.stdout and "relief" in r.stdout
    from PIL import Image
    for name in ("tiled", "synthesized"):
        img = np.asarray(Image.open(tmp_path / f"{name}.png"))
        assert img.shape == (512, 512, 3) and img.max() > 0


def test_material_is_the_emulator(smoke_build):
    import neural_btf
    from infer_cuda import emulator as emu
    from pipeline import reference as ref

    export = smoke_build / "smoke" / "leather" / "export"
    m = neural_btf.load(export)
    rng = np.random.default_rng(0)
    uv = rng.uniform(-3, 3, (5000, 2)).astype(np.float32)
    wo = rng.normal(size=(5000, 3)).astype(np.float32)
    wi = rng.normal(size=(5000, 3)).astype(np.float32)
    for synth, fn in ((False, m.eval), (True, m.eval_synthesized)):
        want = emu.load(export, synthesis=synth).evaluate(uv, wo, wi)
        assert fn(uv, wo, wi).tobytes() == want.tobytes()
    # Broadcasting: a grid with one pair of directions.
    grid = uv[:20].reshape(4, 5, 2)
    assert m.eval(grid, wo[0], wi[0]).shape == (4, 5, 3)
    # The relief: tiled as U is fetched, synthesized as the tracer evaluates it.
    e = m.export
    assert m.has_height and m.info["height"]["h_max"] == float(e.height.max())
    assert m.height(uv).tobytes() == ref.fetch_bilinear(e.height[None], uv, True)[:, 0].tobytes()
    assert m.height(uv, synthesized=True).tobytes() == e.height_synthesis()(uv).tobytes()


def test_load_refuses_what_is_not_an_export(tmp_path):
    import neural_btf

    with pytest.raises(neural_btf.MaterialError, match="not an export folder"):
        neural_btf.load(tmp_path)
    (tmp_path / "model.json").write_text("{")
    with pytest.raises(neural_btf.MaterialError, match="model.json"):
        neural_btf.load(tmp_path)
