"""Ray casting of pinhole-camera images against several BVH meshes per frame.

One thread per (frame, pixel): the ray through the pixel centre is generated from the frame's
camera, cast against every mesh of that frame with ``wp.mesh_query_ray``, and the closest hit
is kept. Only the discrete visibility (which mesh, which triangle) and the ray parameter come
out; the differentiable quantities are recomputed from the hit triangle by the caller.
"""

import warp as wp

__all__ = ["raycast_first_hit"]


@wp.kernel
def raycast_first_hit(
    mesh_ids: wp.array2d(dtype=wp.uint64),
    intrinsics: wp.array(dtype=wp.vec4),
    rotations: wp.array(dtype=wp.mat33),
    translations: wp.array(dtype=wp.vec3),
    width: int,
    height: int,
    max_depth: float,
    # outputs
    out_depth: wp.array(dtype=float),
    out_face: wp.array(dtype=wp.int32),
    out_label: wp.array(dtype=wp.int32),
):
    """Closest hit per pixel over the meshes ``mesh_ids[frame, :]``.

    mesh_ids [B, M]; intrinsics [B] (fx, fy, cx, cy) in pixels; rotations [B] and
    translations [B] world-to-camera. Thread ``tid = frame * H * W + row * W + col``.
    out_depth [B*H*W]: camera z of the hit [m] (0 where nothing is hit within ``max_depth``);
    out_face / out_label [B*H*W]: triangle index within the hit mesh and mesh index (−1 if none).
    """
    tid = wp.tid()
    pixel_count = width * height
    frame = tid // pixel_count
    pixel = tid - frame * pixel_count
    row = pixel // width
    col = pixel - row * width

    k = intrinsics[frame]
    rot_t = wp.transpose(rotations[frame])
    origin = -(rot_t @ translations[frame])
    # direction scaled to camera z = 1, so the ray parameter t of a hit is its z-depth
    dir_cam = wp.vec3((float(col) + 0.5 - k[2]) / k[0], (float(row) + 0.5 - k[3]) / k[1], 1.0)
    direction = rot_t @ dir_cam

    best_t = max_depth
    best_face = int(-1)
    best_label = int(-1)
    for m in range(mesh_ids.shape[1]):
        # max_t = best_t: later meshes only report hits in front of the current closest one
        hit = wp.mesh_query_ray(mesh_ids[frame, m], origin, direction, best_t)
        if hit.result:
            if hit.t < best_t:
                best_t = hit.t
                best_face = hit.face
                best_label = m

    if best_label >= 0:
        out_depth[tid] = best_t
    else:
        out_depth[tid] = 0.0
    out_face[tid] = best_face
    out_label[tid] = best_label
