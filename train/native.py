"""The native training kernels (train/train_cpu.cpp: plane fetch, int8 MLP step with its loss),
built on first use into build/train/ (`python -m train.native` builds them ahead, as setup does)."""
from __future__ import annotations

import sys
from pathlib import Path

from pipeline.native import OUT_ROOT, NativeTarget, build_cli

HERE = Path(__file__).resolve().parent
TARGET = NativeTarget("training kernels", OUT_ROOT / "train" / "libqtp_train.so",
                      (HERE / "train_cpu.cpp",), (HERE / "train_cpu.cpp",))


def main(argv=None) -> int:
    return build_cli("python -m train.native", __doc__, {"cpu": (TARGET,)}, argv)


if __name__ == "__main__":
    sys.exit(main())
