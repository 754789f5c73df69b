"""Benchmarks and the paper's example: scripts that measure and write results (run with `python -m`)."""
