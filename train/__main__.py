"""CLI of the train stage: `python -m train --material M --profile P [--set k=v] [--force]`."""
import sys

from pipeline.stage import stage_main

from .stage import STAGE

if __name__ == "__main__":
    sys.exit(stage_main(STAGE))
