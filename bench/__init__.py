"""Benchmarks that print figures (not tests). Run each from the repository root as `python -m bench.NAME`."""
