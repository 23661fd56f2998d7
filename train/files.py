"""Names of the files the train stage writes, and the seed of the "grid" evaluation pairs: a
light module, so that a stage that only checks whether it is up to date (reading these names)
does not import torch and Brevitas."""

MODEL_FILE = "model.pt"        # the trained model with its metadata (train/model.py)
LOG_FILE = "log.csv"           # one row per epoch (train/trainer.py)
CHECKPOINT = "checkpoint.pt"   # resume state (train/trainer.py)
CHECKPOINT_PREV = "checkpoint.prev.pt"   # the one before it, resumed when the newest is damaged
GRID_SAMPLE_SEED = 20251       # which training pairs the "grid" evaluation set holds
