"""neural_btf.load and Material: the public face of an export folder (docs/api.md)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import UserError


class MaterialError(UserError, ValueError):
    """A bad export folder or a call the material cannot answer; the message says which."""


class Material:
    """An exported neural BTF. Directions are unit vectors in the surface's local frame (z the
    normal, x along u, y along v: docs/conventions.md); wo points towards the viewer, wi towards
    the light. uv is in exemplar periods: the material tiles with period 1 (or is synthesized).
    Every array argument broadcasts: a uv grid [H, W, 2] with one wo [3] and one wi [3] gives an
    image [H, W, 3]."""

    def __init__(self, model, impl: str = "compiled", threads: int | None = None):
        from infer_cuda import emulator as emu

        self._model = model
        self._impl, self._threads = impl, threads
        self._tiled = emu.Emulator(model, impl, threads=threads)
        self._synth = None

    # -- evaluation ------------------------------------------------------------------------
    def eval(self, uv, wo, wi, dequant: str = "fp32") -> np.ndarray:
        """The BTF value times cos θi (radiance under unit irradiance from wi), float32 [..., 3],
        with U tiled. 0 where wo or wi is below the surface. dequant: "fp32" or "half"."""
        return self._tiled.evaluate(uv, wo, wi, dequant)

    def eval_synthesized(self, uv, wo, wi, dequant: str = "fp32") -> np.ndarray:
        """As eval, with U synthesized by the export's own tables (docs/synthesis.md): on a
        surface many periods wide it does not repeat."""
        return self._synthesized().evaluate(uv, wo, wi, dequant)

    def height(self, uv, synthesized: bool = False) -> np.ndarray:
        """The relief at uv (float32 [...], tile units): the height field tiled (bilinear,
        wrapping, as U is fetched), or synthesized with U's lattices and offsets, so that it is
        the relief eval_synthesized's shading shows."""
        if self._model.height is None:
            raise MaterialError(f"{self._model.folder}: this material has no height field (flat)")
        uv = np.asarray(uv, np.float32)
        flat = np.ascontiguousarray(uv.reshape(-1, 2))
        if synthesized:
            z = self._height_synthesis()(flat)
        else:
            from pipeline.reference import fetch_bilinear
            z = fetch_bilinear(self._model.height[None], flat, True)[:, 0]
        return z.reshape(uv.shape[:-1])

    # -- metadata --------------------------------------------------------------------------
    @property
    def info(self) -> dict:
        """What the export says about itself: the material, the network, the planes, the
        conventions, the synthesis settings and the height field."""
        m = self._model
        mj = m.model_json
        out = {"folder": str(m.folder), "format_version": m.format_version,
               "material": m.meta.get("material"), "layer_sizes": list(m.layer_sizes),
               "hidden_width": int(m.layer_sizes[1]), "lift": m.lift, "output_space": m.output_space,
               "cosine_convention": mj.get("cosine_convention"),
               "planes": {p: list(getattr(m, f"plane_{p}").shape) for p in ("u", "h", "d")},
               "weights_bytes": len(m.weights_bytes), "synthesis": mj.get("synthesis"),
               "height": None}
        if m.height is not None:
            out["height"] = {"texels": list(m.height.shape), "h_min": float(m.height.min()),
                             "h_max": float(m.height.max())}
        return out

    @property
    def has_height(self) -> bool:
        return self._model.height is not None

    @property
    def can_synthesize(self) -> bool:
        return self._model.synthesis is not None

    @property
    def export(self):
        """The validated export (pipeline.formats.export.ExportedModel), for the arrays."""
        return self._model

    def __repr__(self) -> str:
        i = self.info
        return (f"Material({i['folder']!r}: {i['material']}, hidden width {i['hidden_width']}, "
                f"U {i['planes']['u'][1]}², format {i['format_version']})")

    # -- internals -------------------------------------------------------------------------
    def _synthesized(self):
        if self._model.synthesis is None:
            raise MaterialError(f"{self._model.folder}: export format {self._model.format_version} "
                                f"holds no synthesis tables; export it again (make export)")
        if self._synth is None:
            from infer_cuda import emulator as emu
            self._synth = emu.Emulator(self._model, self._impl, threads=self._threads, synthesis=True)
        return self._synth

    def _height_synthesis(self):
        try:
            return self._model.height_synthesis()
        except UserError as e:
            raise MaterialError(str(e)) from None


def load(export, impl: str = "compiled", threads: int | None = None) -> Material:
    """The exported material in `export` (a folder written by make export). impl: "compiled"
    (the default) or "numpy" (the reference, slow); threads: the compiled path's (None: all)."""
    from pipeline.formats import export as ef

    folder = Path(export)
    if not (folder / ef.MODEL_JSON).is_file():
        raise MaterialError(f"{folder}: not an export folder (no {ef.MODEL_JSON}); make export writes one")
    try:
        model = ef.load(folder)
    except ef.ExportError as e:
        raise MaterialError(str(e)) from None
    return Material(model, impl, threads)
