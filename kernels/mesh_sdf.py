"""Signed distance from query points to triangle meshes (one BVH per frame), and its adjoint.

Both kernels run one thread per (frame, point) pair, ``b, n = wp.tid()`` over a ``[B, N]`` launch.
Each frame ``b`` queries the mesh ``mesh_ids[min(b, M - 1)]`` where ``M = mesh_ids.shape[0]``
is 1 (one mesh shared by every frame of points) or B (one mesh per frame), so many frames of a
deforming mesh are answered by a single launch.

Arrays:

- mesh_ids      [M] uint64, ids of ``wp.Mesh`` objects (``support_winding_number=True`` for
  ``SIGN_WINDING``)
- points        [B, N] vec3, query positions [m]
- sdf           [B, N] float, signed distance [m], negative inside
- closest       [B, N] vec3, closest surface point [m]
- normal        [B, N] vec3, unit gradient of the sdf w.r.t. the query point
- face_id       [B, N] int32, closest face (-1 when no face lies within ``max_distance``)
- bary          [B, N] vec3, barycentrics of ``closest`` w.r.t. the face's vertices 0, 1, 2
- faces         [F, 3] int32 (adjoint only), the vertex indices of each face
- grad_vertices [M, V] vec3 (adjoint only), accumulated with atomic adds

The backward pass is written by hand (envelope theorem) rather than produced by Warp's autodiff,
which cannot differentiate through the BVH search: at the minimiser the closest point's
barycentrics are stationary, so d sdf / d x = normal and d sdf / d v_i = -b_i * normal.
"""

import warp as wp

__all__ = [
    "SIGN_WINDING",
    "SIGN_NORMAL",
    "mesh_sdf_forward_kernel",
    "mesh_sdf_backward_kernel",
]

# Only hand-written adjoints are launched: skipping Warp's generated backward halves compile time.
wp.set_module_options({"enable_backward": False})

SIGN_WINDING = wp.constant(0)  # generalised winding number > threshold means inside
SIGN_NORMAL = wp.constant(1)  # angle-weighted pseudo-normal at the closest feature


@wp.kernel
def mesh_sdf_forward_kernel(
    mesh_ids: wp.array(dtype=wp.uint64),
    points: wp.array2d(dtype=wp.vec3),
    max_distance: float,
    sign_mode: int,
    winding_accuracy: float,
    winding_threshold: float,
    surface_epsilon: float,
    # outputs
    sdf: wp.array2d(dtype=float),
    closest: wp.array2d(dtype=wp.vec3),
    normal: wp.array2d(dtype=wp.vec3),
    face_id: wp.array2d(dtype=wp.int32),
    bary: wp.array2d(dtype=wp.vec3),
):
    b, n = wp.tid()
    mesh = mesh_ids[wp.min(b, mesh_ids.shape[0] - 1)]
    x = points[b, n]

    found = bool(False)
    sign = float(1.0)
    face = int(-1)
    u = float(0.0)
    v = float(0.0)
    if sign_mode == SIGN_WINDING:
        query = wp.mesh_query_point_sign_winding_number(mesh, x, max_distance, winding_accuracy, winding_threshold)
        found = query.result
        sign = query.sign
        face = query.face
        u = query.u
        v = query.v
    else:
        query = wp.mesh_query_point_sign_normal(mesh, x, max_distance)
        found = query.result
        sign = query.sign
        face = query.face
        u = query.u
        v = query.v

    if not found:
        # nothing within max_distance: report a far "outside" point with zero gradient
        sdf[b, n] = max_distance
        closest[b, n] = x
        normal[b, n] = wp.vec3(0.0, 0.0, 0.0)
        face_id[b, n] = -1
        bary[b, n] = wp.vec3(0.0, 0.0, 0.0)
        return

    c = wp.mesh_eval_position(mesh, face, u, v)
    offset = x - c
    distance = wp.length(offset)
    s = wp.where(sign < 0.0, -1.0, 1.0)
    if distance > surface_epsilon:
        grad = offset * (s / distance)
    else:
        # on the surface the offset's direction is rounding noise; the face normal is the
        # gradient of the signed distance there (outward for outward-wound faces)
        grad = wp.mesh_eval_face_normal(mesh, face)

    sdf[b, n] = s * distance
    closest[b, n] = c
    normal[b, n] = grad
    face_id[b, n] = face
    bary[b, n] = wp.vec3(u, v, 1.0 - u - v)


@wp.kernel
def mesh_sdf_backward_kernel(
    grad_sdf: wp.array2d(dtype=float),
    normal: wp.array2d(dtype=wp.vec3),
    face_id: wp.array2d(dtype=wp.int32),
    bary: wp.array2d(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
    compute_vertex_grad: int,
    # outputs
    grad_points: wp.array2d(dtype=wp.vec3),
    grad_vertices: wp.array2d(dtype=wp.vec3),
):
    b, n = wp.tid()
    g = grad_sdf[b, n]
    direction = normal[b, n]  # zero where no face was found, so those gradients vanish
    grad_points[b, n] = g * direction

    face = face_id[b, n]
    if compute_vertex_grad == 0 or face < 0:
        return
    # frames that share one mesh (M == 1) sum their contributions into row 0
    row = wp.min(b, grad_vertices.shape[0] - 1)
    w = bary[b, n]
    for k in range(3):
        wp.atomic_add(grad_vertices, row, faces[face, k], (-g * w[k]) * direction)
