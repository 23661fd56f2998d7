"""train/: quantization-aware training of the triple-plane model (Brevitas) and its export."""
