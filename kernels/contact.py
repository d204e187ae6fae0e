"""Hand-face contact kernels: K nearest region vertices, inside tests and overlap volume.

Used by :mod:`warpavatar.ops.contact`. Imports warp only.
"""

import warp as wp


@wp.kernel
def region_knn(
    points: wp.array2d(dtype=wp.vec3),
    vertices: wp.array2d(dtype=wp.vec3),
    region: wp.array(dtype=wp.int32),
    k: int,
    # outputs
    neighbours: wp.array3d(dtype=wp.int32),
    squared_distance: wp.array3d(dtype=float),
):
    """The k vertices of ``region`` nearest to points[b, p], nearest first, as positions in
    ``region`` (not vertex ids). Brute force: k passes over the R region vertices, each pass
    taking the smallest (distance, position) pair strictly after the previous pass's pair in
    lexicographic order, so no per-thread sort buffer is needed (P·K·R is small here)."""
    b, p = wp.tid()
    q = points[b, p]
    prev_d2 = float(-1.0)
    prev_r = int(-1)
    for j in range(k):
        best_d2 = float(0.0)
        best_r = int(-1)
        for r in range(region.shape[0]):
            d2 = wp.length_sq(vertices[b, region[r]] - q)
            after_prev = d2 > prev_d2 or (d2 == prev_d2 and r > prev_r)
            if after_prev:
                if best_r < 0 or d2 < best_d2 or (d2 == best_d2 and r < best_r):
                    best_d2 = d2
                    best_r = r
        neighbours[b, p, j] = best_r
        squared_distance[b, p, j] = best_d2
        prev_d2 = best_d2
        prev_r = best_r


@wp.kernel
def inside_and_depth(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    accuracy: float,
    threshold: float,
    # outputs
    inside: wp.array(dtype=wp.int32),
    depth: wp.array(dtype=float),
):
    """inside[i] = 1 where the generalised winding number of the mesh at points[i] exceeds
    ``threshold``; depth[i] = distance from points[i] to the mesh surface (for every point)."""
    tid = wp.tid()
    q = points[tid]
    hit = wp.mesh_query_point_sign_winding_number(mesh, q, 1.0e6, accuracy, threshold)
    if hit.result:
        c = wp.mesh_eval_position(mesh, hit.face, hit.u, hit.v)
        depth[tid] = wp.length(c - q)
        if hit.sign < 0.0:
            inside[tid] = 1
        else:
            inside[tid] = 0
    else:
        depth[tid] = 0.0
        inside[tid] = 0


@wp.func
def _inside(mesh: wp.uint64, q: wp.vec3, accuracy: float, threshold: float):
    # the sign is classified by the winding number over the whole mesh; the (unbounded) closest
    # point query comes along with it and is not used here
    hit = wp.mesh_query_point_sign_winding_number(mesh, q, 1.0e6, accuracy, threshold)
    return hit.result and hit.sign < 0.0


@wp.kernel
def overlap_volume_samples(
    mesh_a: wp.uint64,
    mesh_b: wp.uint64,
    lower: wp.vec3,
    cell: wp.vec3,
    nx: int,
    ny: int,
    seed: int,
    accuracy: float,
    threshold: float,
    # outputs
    count: wp.array(dtype=wp.int32),
):
    """Stratified (jittered-grid) volume estimate: one uniform sample in each of the nx·ny·nz
    cells of size ``cell`` starting at ``lower``; count[0] += 1 for each sample inside both
    meshes. The volume is count · (cell volume)."""
    tid = wp.tid()
    i = tid % nx
    j = (tid // nx) % ny
    kk = tid // (nx * ny)
    state = wp.rand_init(seed, tid)
    q = wp.vec3(
        lower[0] + (float(i) + wp.randf(state)) * cell[0],
        lower[1] + (float(j) + wp.randf(state)) * cell[1],
        lower[2] + (float(kk) + wp.randf(state)) * cell[2],
    )
    if _inside(mesh_a, q, accuracy, threshold):
        if _inside(mesh_b, q, accuracy, threshold):
            wp.atomic_add(count, 0, 1)
