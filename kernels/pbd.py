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
]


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
