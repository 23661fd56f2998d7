"""bench.import_bench at a small size: the source it writes is a valid UBO2014 file, the import
runs as `python -m synth.import_btf`, a SIGKILL halfway through the training pairs is followed by
a resume to the same cache sha256, and the JSON and Markdown say so."""
from __future__ import annotations

import json

from bench import import_bench
from pipeline.formats import ubo2014


def test_source_is_a_ubo2014_file(tmp_path):
    n = import_bench.write_source(tmp_path / "s.btf", rank=3, size=8, n=5)
    b = ubo2014.read(tmp_path / "s.btf")
    assert b.path.stat().st_size == n and (b.n_views, b.n_lights, b.width) == (5, 5, 8)
    assert b.cosine_included and b.version == 4 and min(c.k for c in b.channels) == 3
    img = b.image(2, 3)
    assert img.shape == (8, 8, 3) and (img > 0).all()


def test_kill_and_resume_give_the_same_bytes(tmp_path):
    assert import_bench.main(["--size", "48", "--rank", "4", "--build-dir", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "benchmarks" / "import.json").read_text())
    assert doc["resume_same_bytes"] and doc["killed_then_resumed"]
    assert doc["runs"]["killed"]["killed"] and doc["runs"]["resumed"]["resumed"]
    one = doc["runs"]["uninterrupted"]
    assert one["dataset_bytes"] > 151 ** 2 * 48 * 48 * 3 * 2 and one["peak_anon_bytes"] > 0
    assert "same cache bytes after the resume | True" in (tmp_path / "benchmarks" / "import.md").read_text()
    assert not any(p.name.startswith("import-bench-") for p in tmp_path.iterdir())   # scratch removed
