"""make sweep on the smoke profile: three points (the default run, a narrower network with a
half-resolution U, the fp32 network) trained and measured side by side, the plots and JSON, and a
rerun that starts no stage."""
import json
import math
import os
import shutil
import subprocess
import time

from conftest import REPO


def test_make_sweep_on_smoke(smoke_build, tmp_path):
    build = tmp_path / "build"
    shutil.copytree(smoke_build, build, symlinks=True)
    env = dict(os.environ, BTF_BUILD=str(build))
    r = subprocess.run(["make", "-s", "sweep", "PROFILE=smoke", "MATERIAL=leather"], cwd=REPO,
                       capture_output=True, text=True, timeout=900, env=env)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    out = build / "smoke" / "leather" / "sweep"
    doc = json.loads((out / "sweep.json").read_text())
    points = {p["point"]: p for p in doc["points"]}
    assert set(points) == {"base", "small", "fp32"}
    for name, p in points.items():
        assert math.isfinite(p["psnr_db"]) and p["ms_per_million"] > 0 and p["model_bytes"] > 0, name
        assert p["ms_min"] <= p["ms_per_million"] <= p["ms_max"], name
    assert points["small"]["hidden"] == 16 and points["fp32"]["kind"].startswith("fp32")
    assert points["small"]["model_bytes"] < points["base"]["model_bytes"]
    # Each point is its own named run; the fp32 point has no export.
    assert (build / "runs" / "sweep-small" / "smoke" / "leather" / "bench" / "results.json").is_file()
    assert not (build / "runs" / "sweep-fp32" / "smoke" / "leather" / "export").exists()
    assert {b["point"] for b in doc["baselines"]} == {"nearest", "interpolated"}
    assert doc["pareto_front"] and set(doc["pareto_front"]) <= set(points)
    for png in ("time_psnr.png", "bytes_psnr.png", "training_psnr.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG", png
    assert "## Points" in (out / "sweep.md").read_text()
    # The README's sweep table is made from this JSON: a row per point and baseline, each point
    # against the base point, and the date and commit it was measured at.
    from bench.readme_tables import sweep_block
    block = sweep_block(doc, path=out / "sweep.json")
    assert doc["created_utc"][:10] in block and str(doc["commit"]["commit"])[:7] in block
    rows = {line.split(" | ")[0].lstrip("| "): line for line in block.splitlines() if line.startswith("| ")}
    assert {"base", "small", "fp32", "nearest", "interpolated"} <= set(rows)
    small = points["small"]
    assert f"{small['psnr_db'] - points['base']['psnr_db']:+.2f}" in rows["small"]
    assert f"{small['ms_per_million'] / points['base']['ms_per_million']:.2f}×" in rows["small"]
    # A rerun finds every point done: no stage process starts.
    logs = {p: (out / "logs" / f"{p}.log").read_text() for p in points}
    t0 = time.perf_counter()
    again = subprocess.run(["make", "-s", "sweep", "PROFILE=smoke", "MATERIAL=leather"], cwd=REPO,
                           capture_output=True, text=True, timeout=900, env=env)
    assert again.returncode == 0, again.stderr[-2000:]
    for p, before in logs.items():
        added = (out / "logs" / f"{p}.log").read_text()[len(before):]
        assert "$ " not in added and "up to date, skipped" in added, (p, added)
    assert time.perf_counter() - t0 < 120
