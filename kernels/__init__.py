"""Warp kernels, one topic per module (a Warp module is one compile unit). Imports warp and numpy only."""
