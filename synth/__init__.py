"""synth/: synthetic BTF datasets of procedural or image-based materials, rendered with
Mitsuba 3 on the concentric direction grid plus held-out pairs (docs/conventions.md)."""
