"""Choose and load a Mitsuba 3 variant. The vectorized llvm variant needs LLVM 19 (Debian's
libllvm19); drjit would otherwise pick an older libLLVM it finds first, so DRJIT_LIBLLVM_PATH is
pointed at it before drjit is imported. Without it we fall back to scalar_rgb, saying so once."""
from __future__ import annotations

import glob
import os

from pipeline.console import get_logger

LLVM19_GLOBS = ("/usr/lib/x86_64-linux-gnu/libLLVM.so.19*", "/usr/lib/x86_64-linux-gnu/libLLVM-19.so",
                "/usr/lib/aarch64-linux-gnu/libLLVM.so.19*", "/usr/lib/aarch64-linux-gnu/libLLVM-19.so",
                "/usr/lib/llvm-19/lib/libLLVM.so.19*", "/usr/lib/llvm-19/lib/libLLVM-19.so")
_chosen: str | None = None


def find_llvm19() -> str | None:
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env and os.path.isfile(env):
        return env
    for pattern in LLVM19_GLOBS:
        hits = sorted(glob.glob(pattern))
        if hits:
            return hits[0]
    return None


def select_variant(preferred: str = "auto") -> str:
    """Set Mitsuba's variant ('auto' | 'llvm_ad_rgb' | 'scalar_rgb') and return the one in use.
    Call before anything imports mitsuba or drjit in this process."""
    global _chosen
    import importlib

    if _chosen is not None and preferred in ("auto", _chosen):
        return _chosen
    log = get_logger("mitsuba")
    want_llvm = preferred in ("auto", "llvm_ad_rgb")
    variant = "scalar_rgb"
    if want_llvm:
        lib = find_llvm19()
        if lib:
            os.environ["DRJIT_LIBLLVM_PATH"] = lib
            variant = "llvm_ad_rgb"
        elif preferred == "llvm_ad_rgb":
            raise RuntimeError("synth.variant: llvm_ad_rgb needs LLVM 19 (Debian package libllvm19; "
                               "`make setup` installs it as root) and none was found")
    mi = importlib.import_module("mitsuba")
    if variant == "llvm_ad_rgb":
        try:
            mi.set_variant("llvm_ad_rgb")
        except Exception as e:  # drjit refuses the library or cannot initialize its JIT
            if preferred == "llvm_ad_rgb":
                raise
            log.warning(f"llvm_ad_rgb unavailable ({e}); rendering with scalar_rgb (slower)")
            variant = "scalar_rgb"
    elif preferred == "auto":
        log.warning("LLVM 19 not found (Debian package libllvm19): Mitsuba falls back to "
                    "scalar_rgb, which is much slower")
    if variant == "scalar_rgb":
        mi.set_variant("scalar_rgb")
    _chosen = variant
    return variant
