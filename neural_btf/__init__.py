"""Use an exported neural BTF from Python (docs/api.md).

    import neural_btf
    material = neural_btf.load("build/default/leather/export")
    rgb = material.eval(uv, wo, wi)                 # the BTF value times cos θi, unit irradiance
    rgb = material.eval_synthesized(uv, wo, wi)     # U synthesized: no repetition on large surfaces
    z = material.height(uv)                         # the relief (tile units), tiled or synthesized

`load` checks every file of the export (sizes, checksums, scales) and refuses a bad one with a
message that names it. The evaluation is the project's compiled integer emulator, byte for byte
the contract the CUDA kernels follow (docs/contract.md).
"""
from __future__ import annotations

from neural_btf.material import Material, MaterialError, load

__all__ = ["Material", "MaterialError", "load"]
