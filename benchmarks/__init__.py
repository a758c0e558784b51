"""Thin entry points: python -m benchmarks.<name>."""
