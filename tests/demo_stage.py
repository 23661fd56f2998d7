"""A tiny stage that exercises the runner end to end (used by tests and as an example).

It reads the `bench` section, copies an optional input file and writes a summary; with
BTF_DEMO_SLEEP set it sleeps half-way so a test can kill it mid-run; with BTF_DEMO_SWALLOW the
first part of that sleep sits in a bare `except:`, as a library's import can (Brevitas' does),
so a Ctrl-C there is swallowed once.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from pipeline.io import write_json_atomic
from pipeline.stage import Stage, StageContext, stage_main


class DemoStage(Stage):
    """Demo stage: writes summary.json from the bench section and an optional input file."""

    name = "demo"
    sections = ("bench",)

    def inputs(self, ctx: StageContext) -> list[Path]:
        extra = os.environ.get("BTF_DEMO_INPUT")
        return [Path(extra)] if extra else []

    def run(self, ctx: StageContext) -> None:
        # The run counter and the started marker live beside the stage folder (a forced run
        # works from nothing in a staging folder), so tests can count runs of either kind.
        counter = ctx.root / "demo_runs.txt"
        n = int(counter.read_text()) + 1 if counter.exists() else 1
        counter.write_text(str(n))
        (ctx.out / "run_number.txt").write_text(str(n))
        delay = float(os.environ.get("BTF_DEMO_SLEEP", "0"))
        if delay:
            (ctx.root / "demo_started").write_text(str(n))
            if os.environ.get("BTF_DEMO_SWALLOW"):
                try:
                    time.sleep(delay / 2)
                except:  # noqa: E722 -- the point: what a bare except in a library does
                    pass
            time.sleep(delay)
        data = [Path(p).read_text() for p in self.inputs(ctx)]
        write_json_atomic(ctx.out / "summary.json", {"repeats": ctx.cfg.bench.repeats, "inputs": data})


STAGE = DemoStage()

if __name__ == "__main__":
    sys.exit(stage_main(STAGE))
