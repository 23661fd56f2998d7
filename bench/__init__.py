"""bench/: accuracy against run time on the held-out pairs, per-material reports and the
numerical stability suite (docs/benchmarks.md)."""
