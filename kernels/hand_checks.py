"""Plausibility checks for posed hand meshes: which query points lie inside the (closed) mesh.

Used to detect self-intersection: a surface vertex pushed 1 mm outward along its normal must lie
outside the hand; if the generalized winding number there is ~1, that vertex is buried in another
part of the hand (a finger inside the palm, two fingers through each other).
"""

import warp as wp

__all__ = ["points_inside_mesh"]


@wp.kernel
def points_inside_mesh(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    accuracy: float,
    threshold: float,
    # outputs
    inside: wp.array(dtype=wp.int32),
):
    """inside[i] = 1 where the winding number of ``mesh`` at points[i] exceeds ``threshold``.

    points [N] (m, the mesh's frame); accuracy: the fast-winding-number dipole accuracy (2 is
    Warp's default); threshold: winding number above which a point counts as inside (0.5).
    """
    tid = wp.tid()
    # max_dist only bounds the closest-point search; the sign uses the whole mesh
    q = wp.mesh_query_point_sign_winding_number(mesh, points[tid], 1.0e6, accuracy, threshold)
    flag = int(0)
    if q.result:
        if q.sign < 0.0:
            flag = 1
    inside[tid] = flag
