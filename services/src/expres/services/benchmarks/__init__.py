"""Benchmarks: commands that print speed and memory figures side by side (`expres bench NAME`)."""
