"""Multi-resolution hash-grid encoding (Warp kernels, ``warpavatar.kernels.hash_grid``) as a torch
op with first and second derivatives, and a pure-torch reference of the same function.

:class:`HashGridEncoding` maps points of the box [−bound, bound]³ to L·F features: per level a
grid of R_l = ⌊R_min · b^l⌋ cells per side (b chosen so that the last level has R_max), its
corners' feature rows looked up densely where the level fits its table and by spatial hash
otherwise, blended trilinearly (the kernels' docstring has the formulas).

Derivatives. The encoding is linear in the table, so :func:`hash_grid_encode` gives exact
gradients for the table and the points, and a differentiable backward (an SDF network's
eikonal term and normals differentiate ∂enc/∂p again): the second derivatives through the table
and through the upstream gradient are exact; the points' own second derivative (the trilinear
weights' mixed ∂²w/∂p_a∂p_b, which moves no table entry) is left out, as in tiny-cuda-nn's grid.
:func:`hash_grid_reference` builds the same function from torch ops, so autograd differentiates
it in full: the tests compare the two, forward, first and second order.
"""

from __future__ import annotations

import functools
import math

import torch
from torch import nn

from ..interop import init_warp, to_warp, torch_stream, warp_device

__all__ = ["HashGridEncoding", "hash_grid_encode", "hash_grid_reference", "level_resolutions"]


def level_resolutions(levels: int, base_resolution: int, max_resolution: int) -> list[int]:
    """R_l = ⌊R_min · b^l⌋ with b = (R_max / R_min)^(1 / (L − 1)), l < L."""
    if levels < 1 or base_resolution < 1 or max_resolution < base_resolution:
        raise ValueError(f"levels, base_resolution, max_resolution: expected L >= 1 and 1 <= R_min <= R_max, "
                         f"got {levels}, {base_resolution}, {max_resolution}")
    if levels == 1:
        return [int(base_resolution)]
    b = math.exp((math.log(max_resolution) - math.log(base_resolution)) / (levels - 1))
    return [int(math.floor(base_resolution * b**lvl + 1e-9)) for lvl in range(levels)]


def _dense_flags(resolutions, table_size: int) -> list[int]:
    return [int((r + 1) ** 3 <= table_size) for r in resolutions]


def _check(points: torch.Tensor, table: torch.Tensor, resolutions, table_size: int) -> None:
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape [N, 3], got {list(points.shape)}")
    L = len(resolutions)
    if table.ndim != 2 or table.shape[0] != L * table_size:
        raise ValueError(f"table: expected shape [{L} * {table_size}, F], got {list(table.shape)}")
    if table_size < 1 or table_size & (table_size - 1):
        raise ValueError(f"table_size: expected a power of two, got {table_size}")
    if points.dtype != table.dtype or points.device != table.device:
        raise ValueError(f"points, table: expected one dtype and device, got {points.dtype}/{points.device} and {table.dtype}/{table.device}")
    if points.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"points: expected float32 or float64, got {points.dtype}")


class _Grid:
    """The level constants as Warp arrays on one device (tiny; kept by :func:`_grid`)."""

    def __init__(self, resolutions, table_size: int, device):
        wp = init_warp()
        self.L = len(resolutions)
        self.table_size = int(table_size)
        dev = warp_device(device)
        self.res = wp.array(list(resolutions), dtype=int, device=dev)
        self.dense = wp.array(_dense_flags(resolutions, table_size), dtype=int, device=dev)
        self.device = dev


@functools.lru_cache(maxsize=32)
def _grid_on(resolutions: tuple, table_size: int, device: str) -> _Grid:
    return _Grid(resolutions, table_size, device)


def _grid(resolutions: tuple, table_size: int, device: torch.device) -> _Grid:
    """The level constants of one encoding on ``device``, built once: every forward and backward
    of a training step asks for them again."""
    return _grid_on(tuple(resolutions), int(table_size), str(device))


def _gather(grid: _Grid, points, table, direction, mode: int) -> torch.Tensor:
    wp = init_warp()
    from warpavatar.kernels.hash_grid import hash_grid_gather_kernel

    N, F = points.shape[0], table.shape[1]
    out = torch.zeros(N, grid.L * F, dtype=points.dtype, device=points.device)
    if N == 0:
        return out
    with torch_stream(points.device):
        wp.launch(hash_grid_gather_kernel, dim=(N, grid.L),
                  inputs=[to_warp(points), to_warp(table), to_warp(direction if direction is not None else points), grid.res, grid.dense,
                          grid.table_size, mode],
                  outputs=[to_warp(out)], device=grid.device)
    return out


def _scatter(grid: _Grid, points, grad_out, direction, mode: int, rows: int, features: int) -> torch.Tensor:
    wp = init_warp()
    from warpavatar.kernels.hash_grid import hash_grid_scatter_kernel

    grad_table = torch.zeros(rows, features, dtype=points.dtype, device=points.device)
    if points.shape[0] == 0:
        return grad_table
    with torch_stream(points.device):
        wp.launch(hash_grid_scatter_kernel, dim=(points.shape[0], grid.L),
                  inputs=[to_warp(points), to_warp(grad_out), to_warp(direction if direction is not None else points), grid.res,
                          grid.dense, grid.table_size, mode],
                  outputs=[to_warp(grad_table)], device=grid.device)
    return grad_table


def _grad_points(grid: _Grid, points, table, grad_out) -> torch.Tensor:
    wp = init_warp()
    from warpavatar.kernels.hash_grid import hash_grid_grad_points_kernel

    grad_points = torch.zeros_like(points)
    if points.shape[0] == 0:
        return grad_points
    with torch_stream(points.device):
        wp.launch(hash_grid_grad_points_kernel, dim=(points.shape[0], grid.L),
                  inputs=[to_warp(points), to_warp(table), to_warp(grad_out), grid.res, grid.dense, grid.table_size],
                  outputs=[to_warp(grad_points)], device=grid.device)
    return grad_points


class _Encode(torch.autograd.Function):
    """enc(p, θ); its backward is :class:`_EncodeBackward`, itself differentiable."""

    @staticmethod
    def forward(ctx, points, table, resolutions: tuple, table_size: int):
        grid = _grid(resolutions, table_size, points.device)
        ctx.save_for_backward(points, table)
        ctx.meta = (resolutions, table_size)
        return _gather(grid, points, table, None, 0)

    @staticmethod
    def backward(ctx, grad_out):
        points, table = ctx.saved_tensors
        resolutions, table_size = ctx.meta
        grad_points, grad_table = _EncodeBackward.apply(points, table, grad_out.contiguous(), resolutions, table_size)
        return grad_points, grad_table, None, None


class _EncodeBackward(torch.autograd.Function):
    """(∂enc/∂p)ᵀ g and (∂enc/∂θ)ᵀ g, and their derivatives (module docstring: which ones)."""

    @staticmethod
    def forward(ctx, points, table, grad_out, resolutions: tuple, table_size: int):
        grid = _grid(resolutions, table_size, points.device)
        ctx.save_for_backward(points, table, grad_out)
        ctx.meta = (resolutions, table_size)
        grad_points = _grad_points(grid, points, table, grad_out)
        grad_table = _scatter(grid, points, grad_out, None, 0, table.shape[0], table.shape[1])
        return grad_points, grad_table

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gg_points, gg_table):
        points, table, grad_out = ctx.saved_tensors
        resolutions, table_size = ctx.meta
        grid = _grid(resolutions, table_size, points.device)
        need_p, need_t, need_g = ctx.needs_input_grad[:3]
        d_points = d_table = d_grad = None
        if gg_points is not None:
            v = gg_points.contiguous()
            # ⟨v, (∂enc/∂p)ᵀ g⟩ = Σ s_c θ_c·g with s_c = R v·∇w_c: linear in θ and in g
            if need_t:
                d_table = _scatter(grid, points, grad_out, v, 1, table.shape[0], table.shape[1])
            if need_g:
                d_grad = _gather(grid, points, table, v, 1)
        if gg_table is not None:
            u = gg_table.contiguous()
            # ⟨u, (∂enc/∂θ)ᵀ g⟩ = Σ w_c u_c·g = enc(p; u)·g
            if need_g:
                extra = _gather(grid, points, u, None, 0)
                d_grad = extra if d_grad is None else d_grad + extra
            if need_p:
                d_points = _grad_points(grid, points, u, grad_out)
        return d_points, d_table, d_grad, None, None


def hash_grid_encode(points: torch.Tensor, table: torch.Tensor, resolutions, table_size: int) -> torch.Tensor:
    """The encoding [N, L·F] of ``points`` [N, 3] in the unit cube (Warp kernels), from ``table``
    [L·table_size, F] (float32 or float64, one device) and the levels' ``resolutions``."""
    resolutions = tuple(int(r) for r in resolutions)
    _check(points, table, resolutions, int(table_size))
    return _Encode.apply(points.contiguous(), table.contiguous(), resolutions, int(table_size))


def hash_grid_reference(points: torch.Tensor, table: torch.Tensor, resolutions, table_size: int) -> torch.Tensor:
    """:func:`hash_grid_encode` from torch ops (gathers, int64 hashing masked to 32 bits): the
    reference the tests compare the kernels with; fully differentiable by autograd."""
    from warpavatar.kernels.hash_grid import PRIMES

    resolutions = tuple(int(r) for r in resolutions)
    _check(points, table, resolutions, int(table_size))
    T = int(table_size)
    inside = ((points >= 0) & (points <= 1)).to(points.dtype)
    p = points.clamp(0.0, 1.0)
    p = inside * points + (1 - inside) * p.detach()  # clamped coordinates carry no derivative
    outs = []
    for lvl, (R, dense) in enumerate(zip(resolutions, _dense_flags(resolutions, T))):
        q = p * R
        i = torch.clamp(torch.floor(q.detach()), max=R - 1).to(torch.int64)
        d = q - i.to(q.dtype)
        acc = 0.0
        for c in range(8):
            bits = torch.tensor([(c >> a) & 1 for a in range(3)], device=points.device)
            corner = i + bits
            if dense:
                row = corner[:, 0] + (R + 1) * (corner[:, 1] + (R + 1) * corner[:, 2])
            else:
                h = (corner[:, 0] * PRIMES[0]) ^ (corner[:, 1] * PRIMES[1]) ^ (corner[:, 2] * PRIMES[2])
                row = (h & 0xFFFFFFFF) & (T - 1)
            w = torch.where(bits.bool(), d, 1 - d).prod(-1)
            acc = acc + w[:, None] * table[lvl * T + row]
        outs.append(acc)
    return torch.cat(outs, dim=1)


class HashGridEncoding(nn.Module):
    """Points [..., 3] of the box [−bound, bound]³ to features [..., L·F] (module docstring).

    Args:
        levels (L), features (F per level), log2_table_size (rows per level = 2^k),
        base_resolution / max_resolution: cells per side of the coarsest / finest level,
        bound: half the box's side, in the caller's units,
        init_scale: the table starts uniform in ±init_scale (small: the network above first sees
            almost only its other inputs).
    """

    def __init__(self, *, levels: int = 16, features: int = 2, log2_table_size: int = 19, base_resolution: int = 16,
                 max_resolution: int = 2048, bound: float = 1.0, init_scale: float = 1e-4):
        super().__init__()
        if not 1 <= log2_table_size <= 26:
            raise ValueError(f"log2_table_size: expected 1..26, got {log2_table_size}")
        if not bound > 0:
            raise ValueError(f"bound: expected a positive half side, got {bound}")
        self.resolutions = tuple(level_resolutions(levels, base_resolution, max_resolution))
        self.table_size = 2 ** int(log2_table_size)
        self.features = int(features)
        self.bound = float(bound)
        self.table = nn.Parameter(torch.empty(levels * self.table_size, self.features).uniform_(-init_scale, init_scale))

    @property
    def out_dim(self) -> int:
        return len(self.resolutions) * self.features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != 3:
            raise ValueError(f"x: expected shape [..., 3], got {list(x.shape)}")
        lead = x.shape[:-1]
        unit = ((x.reshape(-1, 3) + self.bound) / (2.0 * self.bound)).to(self.table.dtype)
        enc = hash_grid_encode(unit, self.table, self.resolutions, self.table_size)
        return enc.reshape(*lead, self.out_dim).to(x.dtype)
