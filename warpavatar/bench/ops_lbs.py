"""Benchmark: Warp forward / inverse linear blend skinning against the plain-torch references.

Each row times the op (forward alone, or forward + backward w.r.t. points, weights and
transforms) and, in the same run on the same device, the torch code it replaces:
:func:`warpavatar.models.lbs.skin_points_reference` for the forward map and a
``torch.linalg.inv`` of the blended 3x3 matrices for the inverse.
"""

from __future__ import annotations

import torch

from ..models.lbs import axis_angle_to_matrix, inverse_skin_points_reference, skin_points_reference
from .common import BenchRow, time_call

__all__ = ["cases", "inverse_skin_points_reference"]


def _inputs(B: int, N: int, J: int, device: str):
    gen = torch.Generator().manual_seed(0)
    points = 0.2 * torch.randn(B, N, 3, generator=gen)
    weights = torch.rand(B, N, J, generator=gen) + 0.05
    weights = weights / weights.sum(-1, keepdim=True)
    transforms = torch.zeros(B, J, 4, 4)
    transforms[:, :, :3, :3] = axis_angle_to_matrix(0.5 * torch.randn(B, J, 3, generator=gen))
    transforms[:, :, :3, 3] = 0.05 * torch.randn(B, J, 3, generator=gen)
    transforms[:, :, 3, 3] = 1.0
    return [t.to(device).requires_grad_() for t in (points, weights, transforms)]


def _forward(fn, inputs):
    def run():
        with torch.no_grad():
            fn(*inputs)

    return run


def _forward_backward(fn, inputs, upstream):
    def run():
        out = fn(*inputs)
        torch.autograd.grad(out, inputs, upstream)

    return run


def cases(device: str, quick: bool) -> list[BenchRow]:
    """Rows for skin_points / inverse_skin_points at B=8, N=100k, J=5 (quick: B=2, N=2k)."""
    from ..ops.lbs import inverse_skin_points, skin_points

    B, N, J = (2, 2_000, 5) if quick else (8, 100_000, 5)
    repeats = 3 if quick else 10
    inputs = _inputs(B, N, J, device)
    upstream = torch.randn(B, N, 3, device=device)
    size = f"B={B} N={N // 1000}k J={J}"
    rows = []
    for name, op, reference, reference_name in (
        ("skin_points", skin_points, skin_points_reference, "skin_points_reference (torch einsum)"),
        ("inverse_skin_points", inverse_skin_points, inverse_skin_points_reference, "torch.linalg.inv of the blend"),
    ):
        for label, make in (("fwd", lambda f: _forward(f, inputs)), ("fwd+bwd", lambda f: _forward_backward(f, inputs, upstream))):
            rows.append(
                BenchRow(
                    op=f"{name} {label}",
                    size=size,
                    items=B * N,
                    time_s=time_call(make(op), device, repeats=repeats),
                    reference=reference_name,
                    reference_time_s=time_call(make(reference), device, repeats=repeats),
                )
            )
    return rows
