"""XPBD kernels for volumetric soft tissue: prediction, stable Neo-Hookean tets, mesh contact.

Flat arrays throughout (Newton style): particles are indexed 0..particle_count-1 over all model
copies, tets 0..tet_count-1. Positions in metres, velocities in m/s, time in seconds.

Tet constraint: linear-consistent corotational elasticity in two XPBD constraints per tet,
    deviatoric  C_D = |F − R|_F  (R: rotation of F's polar decomposition),  compliance α_D = 1/(2μ)
    hydrostatic C_H = det(F) − 1,                                          compliance α_H = 1/λ
both per unit rest volume (the kernel divides by V·dt²), solved together as one 2×2 system per
tet so near-incompressible tissue converges. Energy μ|F − R|² + λ/2 (J − 1)² linearises to
linear elasticity with Lamé μ, λ. Both constraints vanish at rest, which matters: the stable
Neo-Hookean pair (Macklin & Müller 2021: C_D = |F|, C_H = J − 1 − μ/λ) carries large cancelling
multipliers at rest, and XPBD's missing geometric stiffness then amplifies float32 roundoff into
millimetre drift of an untouched model (measured: 12 mm after one sweep on a 1 cm layer).

Only warp and numpy are imported here.
"""

import warp as wp

__all__ = [
    "predict_positions",
    "set_kinematic_positions",
    "solve_tets_neo_hookean",
    "collide_particles_mesh",
    "update_velocities",
    "tet_volumes",
    "FIXED_POINT_SCALE",
    "copy_offset",
    "gather_skin_surface",
    "push_skin_from_hand_samples",
    "flag_hand_samples_near_skin",
    "apply_skin_push",
]

# Fixed-point scale of the skin-push accumulators (units per metre; the sums are in m², scaled
# by its square): integer atomic sums are exact and order independent, so the scatter from many
# hand samples onto shared skin vertices stays bitwise deterministic on the GPU. A 2 cm push
# adds 4.6e14 units: int64 holds ~10⁴ of them per vertex.
FIXED_POINT_SCALE = wp.constant(float(2**30))


@wp.kernel
def predict_positions(
    particle_q: wp.array(dtype=wp.vec3),
    particle_qd: wp.array(dtype=wp.vec3),
    particle_inv_mass: wp.array(dtype=float),
    gravity: wp.vec3,
    dt: float,
    # outputs
    q_start: wp.array(dtype=wp.vec3),
    q_pred: wp.array(dtype=wp.vec3),
):
    """Explicit prediction x* = x + dt (v + dt g) of free particles; kinematic ones are set later."""
    tid = wp.tid()
    x = particle_q[tid]
    q_start[tid] = x
    if particle_inv_mass[tid] > 0.0:
        q_pred[tid] = x + dt * (particle_qd[tid] + dt * gravity)
    else:
        q_pred[tid] = x


@wp.kernel
def set_kinematic_positions(
    rest_q: wp.array(dtype=wp.vec3),
    particle_inv_mass: wp.array(dtype=float),
    particle_copy: wp.array(dtype=wp.int32),
    head_transforms: wp.array(dtype=wp.transform),
    targets: wp.array(dtype=wp.vec3),
    use_targets: int,
    # outputs
    q: wp.array(dtype=wp.vec3),
):
    """Kinematic particles (inverse mass 0) go to the rigid head transform of their rest position,
    or to an explicit per-particle target (jaw motion) when ``use_targets`` is 1."""
    tid = wp.tid()
    if particle_inv_mass[tid] == 0.0:
        if use_targets != 0:
            q[tid] = targets[tid]
        else:
            q[tid] = wp.transform_point(head_transforms[particle_copy[tid]], rest_q[tid])


@wp.kernel
def solve_tets_neo_hookean(
    tet_indices: wp.array2d(dtype=wp.int32),
    tet_Dm_inv: wp.array(dtype=wp.mat33),
    tet_rest_volume: wp.array(dtype=float),
    tet_compliance_volume: wp.array(dtype=float),
    tet_compliance_deviatoric: wp.array(dtype=float),
    particle_inv_mass: wp.array(dtype=float),
    dt: float,
    tet_offset: int,
    # outputs (updated in place: Gauss-Seidel within one colour, whose tets share no free particle)
    q: wp.array(dtype=wp.vec3),
    tet_lambda: wp.array(dtype=wp.vec2),
):
    t = wp.tid() + tet_offset
    i0 = tet_indices[t, 0]
    i1 = tet_indices[t, 1]
    i2 = tet_indices[t, 2]
    i3 = tet_indices[t, 3]
    x0 = q[i0]
    x1 = q[i1]
    x2 = q[i2]
    x3 = q[i3]
    w0 = particle_inv_mass[i0]
    w1 = particle_inv_mass[i1]
    w2 = particle_inv_mass[i2]
    w3 = particle_inv_mass[i3]
    if w0 + w1 + w2 + w3 == 0.0:
        return

    Dm_inv = tet_Dm_inv[t]
    Ds = wp.matrix_from_cols(x1 - x0, x2 - x0, x3 - x0)
    F = Ds * Dm_inv

    vol = tet_rest_volume[t]
    inv_vdt2 = 1.0 / (vol * dt * dt)
    alpha_d = tet_compliance_deviatoric[t] * inv_vdt2
    alpha_h = tet_compliance_volume[t] * inv_vdt2

    # deviatoric: C_D = |F − R|_F with R the rotation of F's polar decomposition (reflection
    # removed so inverted tets are pushed back); dC/dF = (F − R) / C_D
    U = wp.mat33()
    sigma = wp.vec3()
    Vt = wp.mat33()
    wp.svd3(F, U, sigma, Vt)
    if wp.determinant(U) * wp.determinant(Vt) < 0.0:
        U = wp.matrix_from_cols(
            wp.vec3(U[0, 0], U[1, 0], U[2, 0]), wp.vec3(U[0, 1], U[1, 1], U[2, 1]), -wp.vec3(U[0, 2], U[1, 2], U[2, 2])
        )
    R = U * wp.transpose(Vt)
    S = F - R
    c_d = wp.sqrt(wp.ddot(S, S))
    dFd = wp.mat33()
    if c_d > 1.0e-9:
        dFd = S * (1.0 / c_d)
    # hydrostatic: C_H = det F − 1, dC/dF = cofactor(F) (columns f2×f3, f3×f1, f1×f2)
    f1 = wp.vec3(F[0, 0], F[1, 0], F[2, 0])
    f2 = wp.vec3(F[0, 1], F[1, 1], F[2, 1])
    f3 = wp.vec3(F[0, 2], F[1, 2], F[2, 2])
    c_h = wp.dot(f1, wp.cross(f2, f3)) - 1.0
    dFh = wp.matrix_from_cols(wp.cross(f2, f3), wp.cross(f3, f1), wp.cross(f1, f2))

    # chain rule through F = Ds Dm⁻¹: dC/dx_{1..3} are the columns of dC/dF · Dm⁻ᵀ, dC/dx0 = −sum
    Gd = dFd * wp.transpose(Dm_inv)
    Gh = dFh * wp.transpose(Dm_inv)
    gd1 = wp.vec3(Gd[0, 0], Gd[1, 0], Gd[2, 0])
    gd2 = wp.vec3(Gd[0, 1], Gd[1, 1], Gd[2, 1])
    gd3 = wp.vec3(Gd[0, 2], Gd[1, 2], Gd[2, 2])
    gd0 = -(gd1 + gd2 + gd3)
    gh1 = wp.vec3(Gh[0, 0], Gh[1, 0], Gh[2, 0])
    gh2 = wp.vec3(Gh[0, 1], Gh[1, 1], Gh[2, 1])
    gh3 = wp.vec3(Gh[0, 2], Gh[1, 2], Gh[2, 2])
    gh0 = -(gh1 + gh2 + gh3)

    # 2×2 system (J W Jᵀ + α̃) Δλ = −C − α̃ λ
    a_dd = w0 * wp.dot(gd0, gd0) + w1 * wp.dot(gd1, gd1) + w2 * wp.dot(gd2, gd2) + w3 * wp.dot(gd3, gd3) + alpha_d
    a_hh = w0 * wp.dot(gh0, gh0) + w1 * wp.dot(gh1, gh1) + w2 * wp.dot(gh2, gh2) + w3 * wp.dot(gh3, gh3) + alpha_h
    a_dh = w0 * wp.dot(gd0, gh0) + w1 * wp.dot(gd1, gh1) + w2 * wp.dot(gd2, gh2) + w3 * wp.dot(gd3, gh3)
    lam = tet_lambda[t]
    r_d = -c_d - alpha_d * lam[0]
    r_h = -c_h - alpha_h * lam[1]
    det = a_dd * a_hh - a_dh * a_dh
    dl_d = float(0.0)
    dl_h = float(0.0)
    if c_d > 1.0e-9 and det > 1.0e-6 * a_dd * a_hh:
        dl_d = (a_hh * r_d - a_dh * r_h) / det
        dl_h = (a_dd * r_h - a_dh * r_d) / det
    else:
        # at rest shape (C_D = 0, no deviatoric direction) or (nearly) parallel gradients:
        # solve the volume term alone
        dl_h = r_h / a_hh
    tet_lambda[t] = wp.vec2(lam[0] + dl_d, lam[1] + dl_h)

    q[i0] = x0 + w0 * (dl_d * gd0 + dl_h * gh0)
    q[i1] = x1 + w1 * (dl_d * gd1 + dl_h * gh1)
    q[i2] = x2 + w2 * (dl_d * gd2 + dl_h * gh2)
    q[i3] = x3 + w3 * (dl_d * gd3 + dl_h * gh3)


@wp.kernel
def collide_particles_mesh(
    q_start: wp.array(dtype=wp.vec3),
    particle_inv_mass: wp.array(dtype=float),
    particle_collide: wp.array(dtype=wp.int32),
    particle_copy: wp.array(dtype=wp.int32),
    collider_ids: wp.array2d(dtype=wp.uint64),
    margin: float,
    query_distance: float,
    friction: float,
    dt: float,
    use_winding_number: int,
    # outputs
    q: wp.array(dtype=wp.vec3),
):
    """Push particles out of the colliders of their copy to ``margin`` outside the surface, then
    remove tangential motion relative to the collider surface (Coulomb: at most ``friction`` × the
    normal push). ``collider_ids[copy, k]`` is a ``wp.Mesh`` id (0: no collider); meshes carry
    per-vertex velocities so the surface motion over the step is ``mesh_eval_velocity · dt``."""
    tid = wp.tid()
    if particle_inv_mass[tid] == 0.0 or particle_collide[tid] == 0:
        return
    c = particle_copy[tid]
    x = q[tid]
    for k in range(collider_ids.shape[1]):
        mesh = collider_ids[c, k]
        if mesh == wp.uint64(0):
            continue
        res = wp.mesh_query_point_sign_normal(mesh, x, query_distance)
        if use_winding_number != 0:
            # robust for open meshes (a hand cut at the wrist); slower
            res = wp.mesh_query_point_sign_winding_number(mesh, x, query_distance)
        if not res.result:
            continue
        p = wp.mesh_eval_position(mesh, res.face, res.u, res.v)
        delta = x - p
        dist = wp.length(delta)
        # outward normal: from the closest point towards x (flipped inside); the face normal when x
        # sits on the surface and the direction is undefined
        s = wp.where(res.sign < 0.0, -1.0, 1.0)
        n = wp.mesh_eval_face_normal(mesh, res.face)
        if dist > 1.0e-9:
            n = delta * (s / dist)
        signed = dist * s
        depth = margin - signed
        if depth <= 0.0:
            continue
        x = x + depth * n
        if friction > 0.0:
            v_surface = wp.mesh_eval_velocity(mesh, res.face, res.u, res.v)
            rel = (x - q_start[tid]) - v_surface * dt
            rel_t = rel - wp.dot(rel, n) * n
            lt = wp.length(rel_t)
            if lt > 0.0:
                x = x - rel_t * wp.min(1.0, friction * depth / lt)
    q[tid] = x


@wp.kernel
def update_velocities(
    q_new: wp.array(dtype=wp.vec3),
    q_start: wp.array(dtype=wp.vec3),
    dt: float,
    damping_factor: float,
    # outputs
    particle_qd: wp.array(dtype=wp.vec3),
):
    """v = (x_new − x_start) / dt, scaled by ``damping_factor`` ∈ [0, 1]."""
    tid = wp.tid()
    particle_qd[tid] = (q_new[tid] - q_start[tid]) * (damping_factor / dt)


@wp.func
def copy_offset(copy: int, grid: int, spacing: float):
    """Where copy ``copy`` sits in the shared skin-surface BVH: the copies are laid out on a
    ``grid``³ lattice ``spacing`` metres apart, so one BVH holds every copy's skin and a query
    from copy c (shifted by the same offset) can only find copy c's triangles."""
    return wp.vec3(float(copy % grid), float((copy // grid) % grid), float(copy // (grid * grid))) * spacing


@wp.func
def hand_sample_thread(tid: int, samples: int, colliders: int):
    """(sample s, collider k, copy c) of the flat hand-sample thread id (c·K + k)·S + s."""
    return wp.vec3i(tid % samples, (tid // samples) % colliders, tid // (samples * colliders))


@wp.func
def inside_box(p: wp.vec3, lo: wp.vec3, hi: wp.vec3):
    return p[0] >= lo[0] and p[1] >= lo[1] and p[2] >= lo[2] and p[0] <= hi[0] and p[1] <= hi[1] and p[2] <= hi[2]


@wp.kernel
def gather_skin_surface(
    q: wp.array(dtype=wp.vec3),
    skin_particle: wp.array(dtype=wp.int32),
    skin_copy: wp.array(dtype=wp.int32),
    grid: int,
    spacing: float,
    # outputs
    points: wp.array(dtype=wp.vec3),
):
    """Skin vertex positions of all copies, each copy shifted by :func:`copy_offset`, as the
    points of the shared skin ``wp.Mesh`` (refit afterwards)."""
    i = wp.tid()
    points[i] = q[skin_particle[i]] + copy_offset(skin_copy[i], grid, spacing)


@wp.func
def _closest_point_barycentric(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Barycentric weights (for a, b, c) of the point of triangle abc closest to p (the
    region tests of Ericson, Real-Time Collision Detection §5.1.5)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return wp.vec3(1.0, 0.0, 0.0)
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return wp.vec3(0.0, 1.0, 0.0)
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3)
        return wp.vec3(1.0 - t, t, 0.0)
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return wp.vec3(0.0, 0.0, 1.0)
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6)
        return wp.vec3(1.0 - t, 0.0, t)
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return wp.vec3(0.0, 1.0 - t, t)
    den = 1.0 / (va + vb + vc)
    v = vb * den
    w = vc * den
    return wp.vec3(1.0 - v - w, v, w)


@wp.func
def skin_triangle_closest(p: wp.vec3, f: int, q: wp.array(dtype=wp.vec3), skin_indices: wp.array(dtype=wp.int32),
                          skin_particle: wp.array(dtype=wp.int32)):
    """(barycentric weights, point, unit normal) of skin triangle f (of the shared skin surface)
    closest to p, at the particle positions q."""
    x0 = q[skin_particle[skin_indices[3 * f]]]
    x1 = q[skin_particle[skin_indices[3 * f + 1]]]
    x2 = q[skin_particle[skin_indices[3 * f + 2]]]
    b = _closest_point_barycentric(p, x0, x1, x2)
    return b, b[0] * x0 + b[1] * x1 + b[2] * x2, wp.normalize(wp.cross(x1 - x0, x2 - x0))


@wp.func
def leans_past_edge(delta: wp.vec3, height: float, n_face: wp.vec3):
    """True where the offset ``delta`` of a point from its closest point on a triangle (``height``
    along the triangle's normal) leans more than 45° off that normal: the point sits past an edge
    (the patch's cut boundary, a fold), where the plane says nothing about inside or out."""
    return wp.length(delta - height * n_face) > wp.abs(height)


@wp.func
def _closest_face_in_ring(
    p: wp.vec3,
    face: int,
    q: wp.array(dtype=wp.vec3),
    skin_indices: wp.array(dtype=wp.int32),
    skin_particle: wp.array(dtype=wp.int32),
    face_ring_start: wp.array(dtype=wp.int32),
    face_ring: wp.array(dtype=wp.int32),
):
    """The face closest to ``p`` among those sharing a vertex with ``face`` (itself included),
    the lower index on equal distance. ``face`` indexes the shared skin mesh of all copies;
    the ring (CSR over one copy's F faces: ``face_ring[face_ring_start[f]:face_ring_start[f+1]]``)
    is the same for every copy, offset by the copy's first face."""
    faces_per_copy = face_ring_start.shape[0] - 1
    base = (face // faces_per_copy) * faces_per_copy
    local = face - base
    best = face
    best_d = float(1.0e30)
    for r in range(face_ring_start[local], face_ring_start[local + 1]):
        g = base + face_ring[r]
        x0 = q[skin_particle[skin_indices[3 * g]]]
        x1 = q[skin_particle[skin_indices[3 * g + 1]]]
        x2 = q[skin_particle[skin_indices[3 * g + 2]]]
        b = _closest_point_barycentric(p, x0, x1, x2)
        d = wp.length_sq(p - (b[0] * x0 + b[1] * x1 + b[2] * x2))
        if d < best_d or (d == best_d and g < best):
            best = g
            best_d = d
    return best


@wp.kernel
def push_skin_from_hand_samples(
    skin_mesh: wp.uint64,
    q: wp.array(dtype=wp.vec3),
    skin_indices: wp.array(dtype=wp.int32),
    skin_particle: wp.array(dtype=wp.int32),
    particle_inv_mass: wp.array(dtype=float),
    collider_ids: wp.array2d(dtype=wp.uint64),
    sample_face: wp.array(dtype=wp.int32),
    sample_uv: wp.array(dtype=wp.vec2),
    active: wp.array(dtype=wp.int32),
    box_lo: wp.vec3,
    box_hi: wp.vec3,
    q_start: wp.array(dtype=wp.vec3),
    margin: float,
    query_distance: float,
    friction: float,
    dt: float,
    grid: int,
    spacing: float,
    face_ring_start: wp.array(dtype=wp.int32),
    face_ring: wp.array(dtype=wp.int32),
    # outputs
    accumulator: wp.array2d(dtype=wp.int64),
):
    """Hand-surface samples push the skin TRIANGLES they are under (the complement of
    :func:`collide_particles_mesh`, which keeps skin VERTICES out of the hand): without it a
    finger narrower than the skin's triangles slips between the vertices and the skin tents.

    Thread = (copy c, collider k, sample s), sample point p = the collider's surface point
    (face, u, v), shifted to copy c's place in the shared skin BVH to find the closest skin
    triangle. If p is below that triangle's plane (inside the skin), the point-triangle
    constraint C = signed distance − margin >= 0, with the hand point kinematic, moves vertex j of the closest triangle by w_j b_j C n / Σ w_i b_i²
    (b: barycentric weights of the closest point, n: outward), and takes out the triangle point's
    tangential slip against the hand surface up to ``friction`` × |C| (Coulomb). The moves go into
    ``accumulator[skin vertex] = (Σ ω Δx, Σ ω)`` with ω = b |Δx|, in fixed point (m², see
    FIXED_POINT_SCALE); :func:`apply_skin_push` moves the vertex by their ω-weighted mean.
    Why weight by |Δx|: samples on the flank of a finger want less than the one under its tip;
    a plain b-weighted mean then leaves the tip inside where it balances the tissue's restoring
    force (measured on the 4 mm procedural skin, 8 mm index press: 0.7 mm left inside; with ω,
    0.24 mm; taking the largest push instead overshoots the press depth by 2 mm).
    ``box_lo``/``box_hi``: the copy's skin box grown by the query distance and room for
    deformation (unshifted)."""
    skc = hand_sample_thread(active[wp.tid()], sample_face.shape[0], collider_ids.shape[1])
    s = skc[0]
    c = skc[2]
    mesh = collider_ids[c, skc[1]]
    if mesh == wp.uint64(0):
        return
    uv = sample_uv[s]
    p0 = wp.mesh_eval_position(mesh, sample_face[s], uv[0], uv[1])
    # outside the skin's box (grown by the query distance): no skin within reach, and keeping the
    # query inside the box is what stops it finding a neighbouring copy's skin
    if not inside_box(p0, box_lo, box_hi):
        return
    p = p0 + copy_offset(c, grid, spacing)
    res = wp.mesh_query_point_no_sign(skin_mesh, p, query_distance)
    if not res.result:
        return
    # the BVH (shifted copies) only finds a near triangle; the closest one is chosen again among
    # the faces that share a vertex with it, with the copy's own unshifted positions and the
    # lower face index on a tie, so that the shift's float rounding (which flips near-ties in
    # the BVH) cannot make a copy differ from a single-copy run
    f = _closest_face_in_ring(p0, res.face, q, skin_indices, skin_particle, face_ring_start, face_ring)
    j0 = skin_indices[3 * f]
    j1 = skin_indices[3 * f + 1]
    j2 = skin_indices[3 * f + 2]
    b, cp, n_face = skin_triangle_closest(p0, f, q, skin_indices, skin_particle)
    delta = p0 - cp
    dist = wp.length(delta)
    # inside = below the closest triangle's plane, and not beside it
    height = wp.dot(delta, n_face)
    if height >= 0.0 or leans_past_edge(delta, height, n_face):
        return
    sgn = -1.0
    n = n_face
    if dist > 1.0e-9:
        n = delta * (sgn / dist)
    C = dist * sgn - margin
    if C >= 0.0:
        return
    w0 = particle_inv_mass[skin_particle[j0]]
    w1 = particle_inv_mass[skin_particle[j1]]
    w2 = particle_inv_mass[skin_particle[j2]]
    den = w0 * b[0] * b[0] + w1 * b[1] * b[1] + w2 * b[2] * b[2]
    if den <= 0.0:
        return
    # friction (as in collide_particles_mesh): the triangle's point under the sample should move
    # with the hand surface; its tangential slip over the step is removed up to friction × |C|
    slip = wp.vec3()
    if friction > 0.0:
        j0p = skin_particle[j0]
        j1p = skin_particle[j1]
        j2p = skin_particle[j2]
        start = b[0] * q_start[j0p] + b[1] * q_start[j1p] + b[2] * q_start[j2p]
        rel = (cp + C * n - start) - wp.mesh_eval_velocity(mesh, sample_face[s], uv[0], uv[1]) * dt
        rel_t = rel - wp.dot(rel, n) * n
        lt = wp.length(rel_t)
        if lt > 0.0:
            slip = rel_t * wp.min(1.0, friction * (-C) / lt)
    for m in range(3):
        j = j0
        w = w0
        if m == 1:
            j = j1
            w = w1
        if m == 2:
            j = j2
            w = w2
        bm = b[m]
        if w > 0.0 and bm > 0.0:
            dx = (w * bm / den) * (C * n - slip)  # Δx_j of this constraint (normal push, minus slip)
            weight = bm * wp.length(dx)  # [m]: deeper pushes count more
            scale = FIXED_POINT_SCALE * FIXED_POINT_SCALE  # weight·Δx is in m²
            wp.atomic_add(accumulator, j, 0, wp.int64(wp.round(weight * dx[0] * scale)))
            wp.atomic_add(accumulator, j, 1, wp.int64(wp.round(weight * dx[1] * scale)))
            wp.atomic_add(accumulator, j, 2, wp.int64(wp.round(weight * dx[2] * scale)))
            wp.atomic_add(accumulator, j, 3, wp.int64(wp.round(weight * scale)))


@wp.kernel
def flag_hand_samples_near_skin(
    skin_mesh: wp.uint64,
    collider_ids: wp.array2d(dtype=wp.uint64),
    sample_face: wp.array(dtype=wp.int32),
    sample_uv: wp.array(dtype=wp.vec2),
    box_lo: wp.vec3,
    box_hi: wp.vec3,
    radius: float,
    grid: int,
    spacing: float,
    # outputs
    flags: wp.array(dtype=wp.int32),
):
    """flags[(c·K + k)·S + s] = 1 where sample s of collider k of copy c is within ``radius`` of
    the copy's skin (set only, never cleared: several hand poses can be flagged in turn)."""
    tid = wp.tid()
    skc = hand_sample_thread(tid, sample_face.shape[0], collider_ids.shape[1])
    s = skc[0]
    c = skc[2]
    mesh = collider_ids[c, skc[1]]
    if mesh == wp.uint64(0):
        return
    uv = sample_uv[s]
    p0 = wp.mesh_eval_position(mesh, sample_face[s], uv[0], uv[1])
    if not inside_box(p0, box_lo, box_hi):
        return
    res = wp.mesh_query_point_no_sign(skin_mesh, p0 + copy_offset(c, grid, spacing), radius)
    if res.result:
        flags[tid] = 1


@wp.kernel
def apply_skin_push(
    skin_particle: wp.array(dtype=wp.int32),
    # outputs
    accumulator: wp.array2d(dtype=wp.int64),
    q: wp.array(dtype=wp.vec3),
):
    """Move each skin particle by the ω-weighted mean of its pushes
    (:func:`push_skin_from_hand_samples`) and clear the accumulator."""
    i = wp.tid()
    weight = accumulator[i, 3]
    total = wp.vec3(float(accumulator[i, 0]), float(accumulator[i, 1]), float(accumulator[i, 2]))
    for m in range(4):
        accumulator[i, m] = wp.int64(0)
    if weight > wp.int64(0):
        q[skin_particle[i]] = q[skin_particle[i]] + total * (1.0 / float(weight))


@wp.kernel
def tet_volumes(
    q: wp.array(dtype=wp.vec3),
    tet_indices: wp.array2d(dtype=wp.int32),
    # outputs
    volume: wp.array(dtype=float),
):
    """Signed volume [m³] of each tet at positions ``q``."""
    t = wp.tid()
    x0 = q[tet_indices[t, 0]]
    volume[t] = wp.dot(q[tet_indices[t, 1]] - x0, wp.cross(q[tet_indices[t, 2]] - x0, q[tet_indices[t, 3]] - x0)) / 6.0
