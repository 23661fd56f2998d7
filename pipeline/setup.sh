#!/usr/bin/env bash
# Set-up on a fresh machine: Debian packages where we are root, the .venv with pinned Python
# packages, and the project's native code. Idempotent; `make` reruns it when requirements change.
set -euo pipefail
cd "$(dirname "$0")/.."
say() { printf '[setup] %s\n' "$*"; }

# apt_package PKG WHY FALLBACK: install a Debian package with apt where we are root.
apt_package() {
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    say "installing Debian's $1 ($2)"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$1") \
      || say "$1 could not be installed: $3"
  else
    say "$1 absent and not root: $3"
  fi
}

# 1. LLVM 19 for Mitsuba's vectorized llvm variant (docs/setup.md); optional.
if ! ls /usr/lib/*-linux-gnu/libLLVM.so.19* /usr/lib/*-linux-gnu/libLLVM-19.so >/dev/null 2>&1; then
  apt_package libllvm19 "for Mitsuba's llvm variant" "Mitsuba will use scalar_rgb (slower)"
fi

# 1b. Chromium, in which the tests check the HTML reports (tests/test_bench_report.py).
if ! command -v chromium >/dev/null && ! command -v chromium-browser >/dev/null; then
  apt_package chromium "headless check of the HTML reports" "the report check in the tests will fail"
fi

# 2. The virtual environment (torch's wheels are for CPython 3.11).
PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for c in python3.11 python3; do command -v "$c" >/dev/null && { PY=$c; break; }; done
fi
[ -n "$PY" ] || { echo "[setup] no python3 found" >&2; exit 1; }
if [ ! -x .venv/bin/python ]; then
  say "creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
PIP=(.venv/bin/python -m pip --disable-pip-version-check -q)
"${PIP[@]}" install --upgrade pip

# 3. torch: the local CPU build where the machine keeps one (PyPI's default is a multi-GB CUDA build).
TORCH_PIN=$(grep -E '^torch==' requirements.txt | head -1)
TORCH_VER=${TORCH_PIN#torch==}
if ! .venv/bin/python -c "import torch,sys; sys.exit(torch.__version__.split('+')[0] != '$TORCH_VER')" 2>/dev/null; then
  wheel=$(ls /opt/wheels/torch-"$TORCH_VER"+cpu-*.whl 2>/dev/null | head -1 || true)
  if [ -n "$wheel" ]; then say "installing $wheel"; "${PIP[@]}" install "$wheel"
  else say "installing $TORCH_PIN from PyPI"; "${PIP[@]}" install "$TORCH_PIN"; fi
fi

# 4. Everything else, pinned.
say "installing requirements.txt"
"${PIP[@]}" install -r requirements.txt

# 4a. The project itself, editable (no dependencies: they are pinned above), so that a script
#     run with .venv/bin/python imports neural_btf and the stages from any folder (docs/api.md).
say "installing the project into .venv (editable)"
# (setuptools warns that an editable install is one; PYTHONWARNINGS keeps that out of the log.)
PYTHONWARNINGS=ignore "${PIP[@]}" install --no-deps --no-build-isolation -e .

# 4b. Ray, for the ray executor (optional: the local executor runs without it).
say "installing requirements-ray.txt"
"${PIP[@]}" install -r requirements-ray.txt || say "ray could not be installed: pipeline.executor ray will be unavailable"

# 4c. The Blender worker's own environment .venv-blender (bpy pins numpy<2; docs/blender.md).
#     Optional: without it synth.renderer mitsuba works, and blender makes it on first use.
say "creating or checking .venv-blender (requirements-blender.txt)"
.venv/bin/python -m synth.blender_env || say ".venv-blender could not be made: synth.renderer blender will try again on first use"

# 4d. btf-extractor in .venv-btfx (requirements-btfx.txt): an independent reader of UBO2014
#     files that the suite's cross-check runs (tests/test_ubo2014_crosscheck.py).
if ! cmp -s requirements-btfx.txt .venv-btfx/.ready 2>/dev/null; then
  say "creating .venv-btfx (requirements-btfx.txt)"
  rm -rf .venv-btfx
  if "$PY" -m venv .venv-btfx \
     && .venv-btfx/bin/python -m pip --disable-pip-version-check -q install \
          $(sed -n '/^--no-build-isolation/q;/^[A-Za-z]/p' requirements-btfx.txt) \
     && .venv-btfx/bin/python -m pip --disable-pip-version-check -q install --no-build-isolation \
          $(sed -n '/^--no-build-isolation/,$p' requirements-btfx.txt | grep -E '^[A-Za-z]') \
     && .venv-btfx/bin/python -c "import btf_extractor"; then
    cp requirements-btfx.txt .venv-btfx/.ready
  else
    say ".venv-btfx could not be made: the UBO2014 cross-check in the tests will fail"
  fi
fi

# 5. Native code: the emulator's compiled CPU path and the training kernels.
say "building the compiled emulator and the training kernels"
.venv/bin/python -m infer_cuda.build cpu
.venv/bin/python -m train.native
date -u +%FT%TZ > .venv/.ready
say "done"
