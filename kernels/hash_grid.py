"""Multi-resolution hash-grid encoding kernels (Müller et al. 2022, "Instant neural graphics
primitives"): per level l, the point's cell on a grid of ``resolutions[l]`` cells per side, its 8
corners looked up in level l's table of ``table_size`` feature rows, blended trilinearly.

Notation (one point p ∈ [0, 1]³ after the op's box mapping, one level l of resolution R):
    q = R·clamp(p, 0, 1), i = min(⌊q⌋, R − 1) per axis, d = q − i ∈ [0, 1]³;
    corner c ∈ {0, 1}³ has weight w_c = Π_a (c_a ? d_a : 1 − d_a) and row
    h(i + c) = dense index (i_x + (R + 1)(i_y + (R + 1) i_z)) when the level's (R + 1)³ corners
    fit its table (``dense[l] = 1``), else the spatial hash (i_x ⊕ i_y·2654435761 ⊕ i_z·805459861)
    mod table_size (32-bit wrapping products; table_size a power of two);
    enc[l·F + f] = Σ_c w_c θ[l·T + h(i + c), f].

Every quantity the op and its first and second derivatives need is a sum over (point, level,
corner) of a corner *scalar* times a table row, so three kernels cover them, one thread per
(point, level):

* :data:`hash_grid_gather_kernel`: out[n, l·F + f] = Σ_c s_c θ[row_c, f] with s_c = w_c
  (``mode`` 0: the encoding) or s_c = R Σ_a v_a ∂w_c/∂d_a [p_a inside] (``mode`` 1: the derivative
  of the encoding along direction v [N, 3]);
* :data:`hash_grid_scatter_kernel`: grad_table[row_c, f] += s_c g[n, l·F + f] (atomic), the same
  two kinds of s_c: the table's gradient, and its second-order term;
* :data:`hash_grid_grad_points_kernel`: grad_p[n, a] += R [p_a inside] Σ_c ∂w_c/∂d_a (θ[row_c] · g[n, l])
  (atomic over levels): the points' gradient.

Outside [0, 1] a coordinate is clamped and its derivative is zero. The kernels are generic over
the scalar type (float32, float64); arrays are 2-D scalar arrays (points [N, 3], table
[L·T, F], out / g [N, L·F]).
"""

from typing import Any

import warp as wp

__all__ = ["hash_grid_gather_kernel", "hash_grid_scatter_kernel", "hash_grid_grad_points_kernel", "PRIMES"]

PRIMES = (1, 2654435761, 805459861)  # the spatial hash's per-axis factors (x, y, z)
_PRIME_Y = wp.constant(wp.uint32(PRIMES[1]))
_PRIME_Z = wp.constant(wp.uint32(PRIMES[2]))


@wp.func
def _row(res: int, dense: int, table_size: int, ix: int, iy: int, iz: int) -> int:
    """The table row (within its level) of grid corner (ix, iy, iz)."""
    if dense != 0:
        r1 = res + 1
        return ix + (iy + iz * r1) * r1
    h = wp.uint32(ix) ^ (wp.uint32(iy) * _PRIME_Y) ^ (wp.uint32(iz) * _PRIME_Z)
    return int(h & wp.uint32(table_size - 1))


@wp.func
def _cell(p: Any, res: int) -> int:
    """i = min(⌊R·clamp(p, 0, 1)⌋, R − 1)."""
    q = wp.clamp(p, type(p)(0.0), type(p)(1.0)) * type(p)(res)
    return wp.min(int(wp.floor(q)), res - 1)


@wp.func
def _frac(p: Any, res: int, i: int) -> Any:
    """d = R·clamp(p, 0, 1) − i."""
    return wp.clamp(p, type(p)(0.0), type(p)(1.0)) * type(p)(res) - type(p)(i)


@wp.func
def _inside(p: Any) -> Any:
    """1 where the coordinate is inside [0, 1] (its derivative passes), else 0."""
    if p >= type(p)(0.0) and p <= type(p)(1.0):
        return type(p)(1.0)
    return type(p)(0.0)


@wp.func
def _lerp_weight(d: Any, bit: int) -> Any:
    if bit != 0:
        return d
    return type(d)(1.0) - d


@wp.func
def _lerp_slope(d: Any, bit: int) -> Any:
    if bit != 0:
        return type(d)(1.0)
    return type(d)(-1.0)


@wp.func
def _corner_scalar(mode: int, dx: Any, dy: Any, dz: Any, bx: int, by: int, bz: int, vx: Any, vy: Any, vz: Any, scale: Any) -> Any:
    """w_c (mode 0) or R Σ_a v_a ∂w_c/∂d_a (mode 1; v already masked by the inside flags)."""
    wx, wy, wz = _lerp_weight(dx, bx), _lerp_weight(dy, by), _lerp_weight(dz, bz)
    if mode == 0:
        return wx * wy * wz
    sx, sy, sz = _lerp_slope(dx, bx), _lerp_slope(dy, by), _lerp_slope(dz, bz)
    return scale * (vx * sx * wy * wz + vy * wx * sy * wz + vz * wx * wy * sz)


@wp.func
def _cell_state(points: wp.array2d(dtype=Any), direction: wp.array2d(dtype=Any), n: int, res: int, mode: int):
    """Point n's cell (i), its position in the cell (d) and, in mode 1, the direction v masked by
    the inside flags (zero in mode 0), at resolution R."""
    px, py, pz = points[n, 0], points[n, 1], points[n, 2]
    ix, iy, iz = _cell(px, res), _cell(py, res), _cell(pz, res)
    dx, dy, dz = _frac(px, res, ix), _frac(py, res, iy), _frac(pz, res, iz)
    zero = type(px)(0.0)
    vx, vy, vz = zero, zero, zero
    if mode == 1:
        vx, vy, vz = direction[n, 0] * _inside(px), direction[n, 1] * _inside(py), direction[n, 2] * _inside(pz)
    return ix, iy, iz, dx, dy, dz, vx, vy, vz


@wp.kernel
def hash_grid_gather_kernel(
    points: wp.array2d(dtype=Any),
    table: wp.array2d(dtype=Any),
    direction: wp.array2d(dtype=Any),
    resolutions: wp.array(dtype=int),
    dense: wp.array(dtype=int),
    table_size: int,
    mode: int,
    # outputs (zeroed by the caller; each thread owns its level's F columns)
    out: wp.array2d(dtype=Any),
):
    n, lvl = wp.tid()
    res = resolutions[lvl]
    F = table.shape[1]
    ix, iy, iz, dx, dy, dz, vx, vy, vz = _cell_state(points, direction, n, res, mode)
    scale = type(dx)(res)
    base = lvl * table_size
    for c in range(8):
        bx, by, bz = c & 1, (c >> 1) & 1, (c >> 2) & 1
        s = _corner_scalar(mode, dx, dy, dz, bx, by, bz, vx, vy, vz, scale)
        row = base + _row(res, dense[lvl], table_size, ix + bx, iy + by, iz + bz)
        for f in range(F):
            out[n, lvl * F + f] = out[n, lvl * F + f] + s * table[row, f]


@wp.kernel
def hash_grid_scatter_kernel(
    points: wp.array2d(dtype=Any),
    grad_out: wp.array2d(dtype=Any),
    direction: wp.array2d(dtype=Any),
    resolutions: wp.array(dtype=int),
    dense: wp.array(dtype=int),
    table_size: int,
    mode: int,
    # outputs (zeroed by the caller; atomic adds)
    grad_table: wp.array2d(dtype=Any),
):
    n, lvl = wp.tid()
    res = resolutions[lvl]
    F = grad_table.shape[1]
    ix, iy, iz, dx, dy, dz, vx, vy, vz = _cell_state(points, direction, n, res, mode)
    scale = type(dx)(res)
    base = lvl * table_size
    for c in range(8):
        bx, by, bz = c & 1, (c >> 1) & 1, (c >> 2) & 1
        s = _corner_scalar(mode, dx, dy, dz, bx, by, bz, vx, vy, vz, scale)
        row = base + _row(res, dense[lvl], table_size, ix + bx, iy + by, iz + bz)
        for f in range(F):
            wp.atomic_add(grad_table, row, f, s * grad_out[n, lvl * F + f])


@wp.kernel
def hash_grid_grad_points_kernel(
    points: wp.array2d(dtype=Any),
    table: wp.array2d(dtype=Any),
    grad_out: wp.array2d(dtype=Any),
    resolutions: wp.array(dtype=int),
    dense: wp.array(dtype=int),
    table_size: int,
    # outputs (zeroed by the caller; atomic adds over the levels)
    grad_points: wp.array2d(dtype=Any),
):
    n, lvl = wp.tid()
    res = resolutions[lvl]
    F = table.shape[1]
    px, py, pz = points[n, 0], points[n, 1], points[n, 2]
    ix, iy, iz, dx, dy, dz, _vx, _vy, _vz = _cell_state(points, points, n, res, 0)
    zero = type(px)(0.0)
    gx, gy, gz = zero, zero, zero
    base = lvl * table_size
    for c in range(8):
        bx, by, bz = c & 1, (c >> 1) & 1, (c >> 2) & 1
        row = base + _row(res, dense[lvl], table_size, ix + bx, iy + by, iz + bz)
        dot = zero
        for f in range(F):
            dot = dot + table[row, f] * grad_out[n, lvl * F + f]
        wx, wy, wz = _lerp_weight(dx, bx), _lerp_weight(dy, by), _lerp_weight(dz, bz)
        gx = gx + _lerp_slope(dx, bx) * wy * wz * dot
        gy = gy + wx * _lerp_slope(dy, by) * wz * dot
        gz = gz + wx * wy * _lerp_slope(dz, bz) * dot
    scale = type(px)(res)
    wp.atomic_add(grad_points, n, 0, scale * _inside(px) * gx)
    wp.atomic_add(grad_points, n, 1, scale * _inside(py) * gy)
    wp.atomic_add(grad_points, n, 2, scale * _inside(pz) * gz)


def _overload_all():
    for scalar in (wp.float32, wp.float64):
        a2 = wp.array2d(dtype=scalar)
        ints = wp.array(dtype=int)
        wp.overload(hash_grid_gather_kernel, [a2, a2, a2, ints, ints, int, int, a2])
        wp.overload(hash_grid_scatter_kernel, [a2, a2, a2, ints, ints, int, int, a2])
        wp.overload(hash_grid_grad_points_kernel, [a2, a2, a2, ints, ints, int, a2])


_overload_all()
