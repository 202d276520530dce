"""Benchmarks of the simulation core: ``python -m benchmarks`` (see benchmarks/run.py)."""
