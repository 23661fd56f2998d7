"""Planted faults for the stress suite (`python -m bench.stress --plant ...`): corrupt a copy of
an export on disk (checksums kept consistent, so only the values are wrong) and the same model
in memory, to show that the suite catches the fault."""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np

from pipeline.formats import export as ef
from pipeline.io import sha256_file, write_bytes_atomic, write_json_atomic
from pipeline.stage import StageError

PLANTS = ("nan_feature", "zero_scale")


def plant_fault(export_dir: Path, dest: Path, fault: str) -> Path:
    """Copy export_dir to dest and corrupt it: nan_feature puts NaN into one texel of plane_u
    (channel 0 of the texel nearest uv (0.5, 0.5)); zero_scale sets layer 0's input scale s_in
    to 0 (so inv_s_in = inf, deq = 0). model.json's checksums are updated, so the loader's
    checksum test does not hide the fault."""
    if fault not in PLANTS:
        raise StageError(f"--plant {fault!r}: choose one of {', '.join(PLANTS)}")
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(export_dir, dest)
    model = json.loads((dest / ef.MODEL_JSON).read_text(encoding="utf-8"))
    if fault == "nan_feature":
        pm = model["planes"]["u"]
        rows, cols = int(pm["rows"]), int(pm["cols"])
        path = dest / ef.PLANE_FILES["u"]
        data = np.fromfile(path, dtype="<f4").copy()
        y, x = rows // 2, cols // 2
        data[ef.plane_file_index(0, y, x, rows, cols)] = np.nan
        write_bytes_atomic(path, data.tobytes())
        model["files"][path.name] = {"sha256": sha256_file(path), "size": path.stat().st_size}
    else:
        layer = model["layers"][0]
        zero, inf = np.float32(0.0), np.float32(np.inf)
        layer.update({"s_in": 0.0, "s_in_hex": ef.f32_hex(zero)})
        if isinstance(layer["deq"], list):      # format 4: one per output row, all zero
            layer.update({"deq": [0.0] * len(layer["deq"]), "deq_hex": [ef.f32_hex(zero)] * len(layer["deq"])})
        else:
            layer.update({"deq": 0.0, "deq_hex": ef.f32_hex(zero)})
        layer["inv_s_in"], layer["inv_s_in_hex"] = "inf", ef.f32_hex(inf)
    write_json_atomic(dest / ef.MODEL_JSON, model)
    return dest


def plant_in_memory(model, fault: str):
    """The same corruption as plant_fault on a validated ExportedModel (the loader refuses a zero
    scale, so the numerical cases see the fault through this copy)."""
    if fault == "nan_feature":
        u = model.plane_u.copy()
        u[0, u.shape[1] // 2, u.shape[2] // 2] = np.nan
        return dataclasses.replace(model, plane_u=u)
    s_in, inv = model.s_in.copy(), model.inv_s_in.copy()
    s_in[0], inv[0] = 0.0, np.inf
    deq = (np.zeros_like(model.deq[0]),) + tuple(model.deq[1:])
    return dataclasses.replace(model, s_in=s_in, inv_s_in=inv, deq=deq)
