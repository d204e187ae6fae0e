"""Simulators and scene builders (Warp host code, no torch)."""
