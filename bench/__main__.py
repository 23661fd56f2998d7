"""`python -m bench --material M --profile P`: the bench stage (see bench/stage.py)."""
import sys

from bench.stage import STAGE
from pipeline.stage import stage_main

sys.exit(stage_main(STAGE))
