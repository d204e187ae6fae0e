"""Benchmark: the Warp hash-grid encoding against its pure-torch reference.

Rows time the encoding of N points (16 levels of 2 features, 2^19 rows per level, resolutions
16 to 2048: the instant-NGP sizes) forward alone, forward + backward for the table and the
points, and the eikonal pattern (∂enc/∂p with ``create_graph``, then a loss of it back to the
table), each beside :func:`warpavatar.ops.hash_grid.hash_grid_reference` in the same run on the
same device.
"""

from __future__ import annotations

import torch

from .common import BenchRow, time_call

__all__ = ["cases"]


def cases(device: str, quick: bool) -> list[BenchRow]:
    from ..ops.hash_grid import hash_grid_encode, hash_grid_reference, level_resolutions

    N = 4_096 if quick else 262_144
    L, F, T = (8, 2, 2**14) if quick else (16, 2, 2**19)
    res = level_resolutions(L, 16, 2048)
    repeats = 3 if quick else 10
    gen = torch.Generator().manual_seed(0)
    points = torch.rand(N, 3, generator=gen).to(device).requires_grad_(True)
    table = (1e-2 * torch.randn(L * T, F, generator=gen)).to(device).requires_grad_(True)
    upstream = torch.randn(N, L * F, device=device)
    size = f"N={N // 1024}k L={L} F={F} T=2^{T.bit_length() - 1}"

    def forward(fn):
        def run():
            with torch.no_grad():
                fn(points, table, res, T)
        return run

    def forward_backward(fn):
        def run():
            torch.autograd.grad((fn(points, table, res, T) * upstream).sum(), (points, table))
        return run

    def eikonal(fn):
        def run():
            (g,) = torch.autograd.grad((fn(points, table, res, T) * upstream).sum(), points, create_graph=True)
            torch.autograd.grad(((g.norm(dim=-1) - 1.0) ** 2).sum(), table)
        return run

    rows = []
    for label, make in (("fwd", forward), ("fwd+bwd", forward_backward), ("eikonal (2nd order)", eikonal)):
        rows.append(BenchRow(op=f"hash_grid {label}", size=size, items=N, time_s=time_call(make(hash_grid_encode), device, repeats=repeats),
                             reference="hash_grid_reference (torch gathers)",
                             reference_time_s=time_call(make(hash_grid_reference), device, repeats=repeats)))
    return rows
