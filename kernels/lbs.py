"""Linear blend skinning kernels: forward x' = (Σ_j w_j T_j) x and its inverse.

Both kernels run one thread per (batch, point) pair, flattened to ``tid = b * point_count + n``.
Points, weights and offsets may be shared by the whole batch ("broadcast"): their row index is
then ``n`` instead of ``tid``, so the adjoint's atomic adds sum their gradients over the batch.

The kernels are generic over the scalar type (``float32`` or ``float64``); the overloads below
are the instantiations the ops launch. Arrays:

- points      [P] vec3 (P = N when broadcast, B·N when batched)
- weights     [Pw, J] scalar (Pw = N or B·N)
- transforms  [B, J] mat44 (affine: only the top three rows are read)
- offsets     [Po] vec3 (inverse only; Po = N or B·N, unused when ``offsets_mode == 0``)
- out         [B·N] vec3
"""

from typing import Any

import warp as wp

__all__ = ["skin_points_kernel", "inverse_skin_points_kernel"]


@wp.func
def blend_transforms(
    weights: wp.array2d(dtype=Any),
    transforms: wp.array2d(dtype=Any),
    weight_row: int,
    batch: int,
):
    """Σ_j w_j T_j for one point: a 4x4 matrix of the transforms' scalar type."""
    joint_count = transforms.shape[1]
    blended = weights[weight_row, 0] * transforms[batch, 0]
    # a pure sum of products: the loop-carried `blended` only ever receives additions, so the
    # adjoint of each term depends on the (unchanged) inputs alone and the dynamic loop is
    # differentiable (checked by the float64 gradcheck in tests/test_ops_lbs.py)
    for j in range(1, joint_count):
        blended = blended + weights[weight_row, j] * transforms[batch, j]
    return blended


@wp.kernel
def skin_points_kernel(
    points: wp.array(dtype=Any),
    weights: wp.array2d(dtype=Any),
    transforms: wp.array2d(dtype=Any),
    point_count: int,
    points_batched: int,
    weights_batched: int,
    # outputs
    out: wp.array(dtype=Any),
):
    tid = wp.tid()
    batch = tid // point_count
    n = tid - batch * point_count
    point_row = n + points_batched * batch * point_count
    weight_row = n + weights_batched * batch * point_count
    blended = blend_transforms(weights, transforms, weight_row, batch)
    # transform_point reads the top three rows only: x' = A x + t
    out[tid] = wp.transform_point(blended, points[point_row])


@wp.kernel
def inverse_skin_points_kernel(
    points: wp.array(dtype=Any),
    weights: wp.array2d(dtype=Any),
    transforms: wp.array2d(dtype=Any),
    offsets: wp.array(dtype=Any),
    point_count: int,
    points_batched: int,
    weights_batched: int,
    offsets_mode: int,
    # outputs
    out: wp.array(dtype=Any),
):
    tid = wp.tid()
    batch = tid // point_count
    n = tid - batch * point_count
    point_row = n + points_batched * batch * point_count
    weight_row = n + weights_batched * batch * point_count
    blended = blend_transforms(weights, transforms, weight_row, batch)
    # invert the affine map through its 3x3 part: x_c = A⁻¹ (x_d − t); the blended last row
    # is (0, 0, 0, Σ w), so a full 4x4 inverse would be wrong whenever Σ w ≠ 1
    linear = wp.matrix(
        blended[0, 0], blended[0, 1], blended[0, 2],
        blended[1, 0], blended[1, 1], blended[1, 2],
        blended[2, 0], blended[2, 1], blended[2, 2],
        shape=(3, 3),
    )  # fmt: skip
    translation = wp.vector(blended[0, 3], blended[1, 3], blended[2, 3])
    canonical = wp.inverse(linear) @ (points[point_row] - translation)
    if offsets_mode == 1:
        canonical = canonical - offsets[n]
    elif offsets_mode == 2:
        canonical = canonical - offsets[tid]
    out[tid] = canonical


def _overload_all():
    for scalar, vec3, mat44 in ((wp.float32, wp.vec3f, wp.mat44f), (wp.float64, wp.vec3d, wp.mat44d)):
        wp.overload(
            skin_points_kernel,
            {"points": wp.array(dtype=vec3), "weights": wp.array2d(dtype=scalar),
             "transforms": wp.array2d(dtype=mat44), "out": wp.array(dtype=vec3)},
        )  # fmt: skip
        wp.overload(
            inverse_skin_points_kernel,
            {"points": wp.array(dtype=vec3), "weights": wp.array2d(dtype=scalar),
             "transforms": wp.array2d(dtype=mat44), "offsets": wp.array(dtype=vec3),
             "out": wp.array(dtype=vec3)},
        )  # fmt: skip


_overload_all()
