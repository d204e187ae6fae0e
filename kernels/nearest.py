"""Nearest-neighbour kernels for geometry metrics: point-to-point (hash grid + brute-force
fallback) and point-to-surface (BVH closest point).

Used by :mod:`warpavatar.ops.metrics`. Imports warp only.
"""

import warp as wp


@wp.kernel
def hash_grid_nearest(
    grid: wp.uint64,
    queries: wp.array(dtype=wp.vec3),
    points: wp.array(dtype=wp.vec3),
    start_radius: float,
    rounds: int,
    # outputs
    nearest: wp.array(dtype=wp.int32),
    distance: wp.array(dtype=float),
):
    """Exact nearest point of ``points`` (indexed by the hash grid) to each query, searching boxes
    of half-width start_radius·2^k, k < rounds. A round only accepts a candidate within its radius:
    the box holds every point within that radius, so the accepted one is the true nearest.
    Queries with no point within the last radius get nearest = -1 (see brute_force_nearest)."""
    tid = wp.tid()
    q = queries[tid]
    radius = start_radius
    best = int(-1)
    best_d2 = float(0.0)
    for _round in range(rounds):
        if best < 0:
            limit2 = radius * radius
            found_d2 = limit2
            query = wp.hash_grid_query(grid, q, radius)
            index = int(0)
            while wp.hash_grid_query_next(query, index):
                d2 = wp.length_sq(points[index] - q)
                if d2 <= limit2:
                    # ties: the lower index wins, so the result does not depend on the cell order
                    if best < 0 or d2 < found_d2 or (d2 == found_d2 and index < best):
                        found_d2 = d2
                        best = index
            best_d2 = found_d2
            radius = radius * 2.0
    nearest[tid] = best
    if best >= 0:
        distance[tid] = wp.sqrt(best_d2)


@wp.kernel
def brute_force_nearest(
    queries: wp.array(dtype=wp.vec3),
    points: wp.array(dtype=wp.vec3),
    # outputs
    nearest: wp.array(dtype=wp.int32),
    distance: wp.array(dtype=float),
):
    """Fallback for the queries hash_grid_nearest left at -1: a scan over all points."""
    tid = wp.tid()
    if nearest[tid] >= 0:
        return
    q = queries[tid]
    best = int(0)
    best_d2 = wp.length_sq(points[0] - q)
    for i in range(1, points.shape[0]):
        d2 = wp.length_sq(points[i] - q)
        if d2 < best_d2:
            best_d2 = d2
            best = i
    nearest[tid] = best
    distance[tid] = wp.sqrt(best_d2)


@wp.kernel
def closest_point_on_mesh(
    mesh: wp.uint64,
    queries: wp.array(dtype=wp.vec3),
    max_distance: float,
    # outputs
    face: wp.array(dtype=wp.int32),
    closest: wp.array(dtype=wp.vec3),
    distance: wp.array(dtype=float),
):
    """Unsigned distance from each query to the mesh surface, with the closest face and point.
    face = -1 when no face lies within max_distance."""
    tid = wp.tid()
    q = queries[tid]
    hit = wp.mesh_query_point_no_sign(mesh, q, max_distance)
    if hit.result:
        p = wp.mesh_eval_position(mesh, hit.face, hit.u, hit.v)
        face[tid] = hit.face
        closest[tid] = p
        distance[tid] = wp.length(p - q)
    else:
        face[tid] = -1
        closest[tid] = q
        distance[tid] = max_distance
