"""Shared core of the neural-BTF pipeline: configuration, direction conventions, stage runner,
atomic I/O and console output."""
