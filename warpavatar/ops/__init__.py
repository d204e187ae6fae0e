"""Differentiable geometry ops: Warp kernels behind torch autograd functions (cpu and cuda)."""
