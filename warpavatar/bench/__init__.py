"""Benchmarks: ``python -m warpavatar.bench ops --device cpu|cuda``."""
