"""Kernels of the quasi-static (Newton) tissue solver: tet energy, forces and Hessian products,
penalty contact against hand meshes, and per-copy reductions.

The tissue energy, per tet, is

    Ψ = V [ μ |F − R|²_F + λ/2 (log J)² ],   F = Σ_a x_a b_aᵀ,  J = det F,

with V the rest volume, R the rotation of F's polar decomposition and b_a the gradients of the
linear shape functions (rows of Dm⁻¹ for corners 1..3, b_0 = −Σ). It linearises to linear
elasticity with Lamé μ, λ, like the XPBD constraints' μ |F − R|² + λ/2 (J − 1)²
(:mod:`warpavatar.kernels.pbd`), but its volume term grows without bound as a tet collapses
(J → 0). Why: with (J − 1)² crushing a tet costs at most λ/2 per unit volume, and under a 2 mm
sphere press on a 1 mm-layered slab the minimiser of that energy crushed the top layer to 14 % of
its thickness instead of deforming the bulk (measured). Its gradient is exact:
∂Ψ/∂F = V [2μ (F − R) + λ (log J / J) cof F] (the derivative of |F − R|² through R vanishes),
∂Ψ/∂x_a = (∂Ψ/∂F) b_a. The Hessian the solver uses is

    δ(∂Ψ/∂F) = V [ 2μ (δF − Σ_k κ_k (T_k : δF) T_k) + λ c_J (cof F : δF) cof F ],

the deviatoric part exact and projected to be positive semi-definite: with F = U Σ Vᵀ, the
|F − R|² Hessian is 2 I except in the three twist directions T_k = U t_k Vᵀ / √2 (t_k the unit
skew matrices), whose eigenvalues are 2 − 4/(σ_i + σ_j) (Smith et al., "Analytic Eigensystems for
Isotropic Distortion Energies", 2019), clamped at 0: κ_k = min(1, 2/(σ_i + σ_j)). Without that
correction a Newton step sees the local rotations as stiff as stretches and crawls wherever the
tissue turns (a dent's flanks). The volume term keeps the curvature along ∇J,
c_J = max(0, (1 − log J)/J²); its λ (log J / J) ∂²J part, indefinite and small while J ≈ 1, is
left out, so the Hessian is positive semi-definite and every Newton direction descends.

Sums onto particles gather instead of scattering: each tet writes its four corner vectors and each
particle sums its own corners in a fixed order (CSR built once), so results are bitwise
reproducible on CPU and GPU, and a copy's result does not depend on the other copies. Per-copy
sums (energies, dot products) go through fixed chunks in float64 for the same reason.

Only warp (and the hand-sample helpers of :mod:`warpavatar.kernels.pbd`) is imported here.
"""

import warp as wp

from . import pbd

__all__ = [
    "tet_energy_gradient",
    "tet_hessian_product",
    "tet_hessian_diagonal",
    "gather_corner_vectors",
    "gather_corner_blocks",
    "smooth_penalty",
    "contact_penalty",
    "hand_sample_pairs",
    "hand_sample_points",
    "friction_potential",
    "hand_sample_pair_terms",
    "gather_hand_sample_terms",
    "hand_sample_pair_product",
    "gather_hand_sample_product",
    "add_blocks",
    "REDUCE_CHUNK",
    "free_dot",
    "chunk_sums",
    "sum_chunks",
    "invert_blocks",
    "apply_blocks",
    "add_block_product",
    "axpy_per_copy",
    "xpay_per_copy",
    "cg_coefficients",
    "step_positions",
    "copy_extrema",
    "copy_min_det",
    "negate_free",
    "free_norm",
    "displacement_positions",
    "position_displacements",
]

REDUCE_CHUNK = 256


@wp.func
def twist_coefficient(s: float):
    """κ = 1 − (clamped twist eigenvalue)/2 for singular values summing to ``s``."""
    k = float(1.0)
    if s > 2.0:
        k = 2.0 / s
    elif s < 0.0:
        k = 2.0 / s  # inverted: the twist mode is stiffer than 2 I, κ < 0 adds stiffness
    return k


@wp.func
def cofactor(F: wp.mat33):
    """cof F = ∂ det F / ∂F (columns f2×f3, f3×f1, f1×f2 of F's columns f1, f2, f3)."""
    f1 = wp.vec3(F[0, 0], F[1, 0], F[2, 0])
    f2 = wp.vec3(F[0, 1], F[1, 1], F[2, 1])
    f3 = wp.vec3(F[0, 2], F[1, 2], F[2, 2])
    return wp.matrix_from_cols(wp.cross(f2, f3), wp.cross(f3, f1), wp.cross(f1, f2))


@wp.func
def shape_gradient(Dm_inv: wp.mat33, a: int):
    """b_a: gradient of corner a's linear shape function (row a−1 of Dm⁻¹; b_0 = −b_1 − b_2 − b_3)."""
    if a == 0:
        return -wp.vec3(
            Dm_inv[0, 0] + Dm_inv[1, 0] + Dm_inv[2, 0],
            Dm_inv[0, 1] + Dm_inv[1, 1] + Dm_inv[2, 1],
            Dm_inv[0, 2] + Dm_inv[1, 2] + Dm_inv[2, 2],
        )
    return wp.vec3(Dm_inv[a - 1, 0], Dm_inv[a - 1, 1], Dm_inv[a - 1, 2])


@wp.func
def deformation_gradient(q: wp.array(dtype=wp.vec3), tet_indices: wp.array2d(dtype=wp.int32), t: int, Dm_inv: wp.mat33):
    x0 = q[tet_indices[t, 0]]
    Ds = wp.matrix_from_cols(q[tet_indices[t, 1]] - x0, q[tet_indices[t, 2]] - x0, q[tet_indices[t, 3]] - x0)
    return Ds * Dm_inv


@wp.func
def det_minus_one(H: wp.mat33):
    """det(I + H) − 1 from the invariants of H, without the cancellation of forming I + H."""
    tr = H[0, 0] + H[1, 1] + H[2, 2]
    tr2 = wp.ddot(H, wp.transpose(H))  # tr(H H)
    return tr + 0.5 * (tr * tr - tr2) + wp.determinant(H)


@wp.func
def log_one_plus(x: float):
    """log(1 + x), accurate for small x (a series below 1e-3, where 1 + x would round)."""
    r = float(0.0)
    if wp.abs(x) < 1.0e-3:
        r = x * (1.0 - x * (0.5 - x * (1.0 / 3.0 - 0.25 * x)))
    else:
        r = wp.log(1.0 + x)
    return r


@wp.kernel
def tet_energy_gradient(
    u: wp.array(dtype=wp.vec3),
    tet_indices: wp.array2d(dtype=wp.int32),
    tet_Dm_inv: wp.array(dtype=wp.mat33),
    tet_rest_volume: wp.array(dtype=float),
    tet_compliance_volume: wp.array(dtype=float),
    tet_compliance_deviatoric: wp.array(dtype=float),
    # outputs
    energy: wp.array(dtype=wp.float64),
    corner_gradient: wp.array2d(dtype=wp.vec3),
    tet_volume_direction: wp.array(dtype=wp.mat33),
    tet_det: wp.array(dtype=float),
    tet_twist: wp.array2d(dtype=wp.mat33),
    tet_twist_coefficient: wp.array(dtype=wp.vec3),
):
    """Per tet at displacements ``u`` [m] (from the rest positions the tets' Dm⁻¹ were built on):
    Ψ [J], ∂Ψ/∂x_a of its 4 corners [N], J, and what the Hessian products need:
    √c_J cof F, the twist directions T_k and their κ_k (module docstring)."""
    t = wp.tid()
    Dm_inv = tet_Dm_inv[t]
    # from displacements u = x − X: F = I + ∇u keeps ∇u's precision (positions ~0.1 m in float32
    # would round strains at ~10⁻⁶ and leave a residual force floor far above the tolerances)
    H = deformation_gradient(u, tet_indices, t, Dm_inv)
    F = wp.identity(n=3, dtype=float) + H
    vol = tet_rest_volume[t]
    mu = 0.5 / tet_compliance_deviatoric[t]
    lam = 1.0 / tet_compliance_volume[t]
    U = wp.mat33()
    sigma = wp.vec3()
    V = wp.mat33()
    wp.svd3(F, U, sigma, V)  # F = U diag(σ) Vᵀ
    if wp.determinant(U) * wp.determinant(V) < 0.0:
        # the reflection goes into the smallest singular direction (F = U Σ Vᵀ still holds)
        U = wp.matrix_from_cols(
            wp.vec3(U[0, 0], U[1, 0], U[2, 0]), wp.vec3(U[0, 1], U[1, 1], U[2, 1]), -wp.vec3(U[0, 2], U[1, 2], U[2, 2])
        )
        sigma = wp.vec3(sigma[0], sigma[1], -sigma[2])
    R = U * wp.transpose(V)
    S = F - R
    Vt = wp.transpose(V)
    h = 0.70710678
    tet_twist[t, 0] = h * U * wp.mat33(0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0) * Vt
    tet_twist[t, 1] = h * U * wp.mat33(0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0) * Vt
    tet_twist[t, 2] = h * U * wp.mat33(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0) * Vt
    tet_twist_coefficient[t] = wp.vec3(
        twist_coefficient(sigma[1] + sigma[2]), twist_coefficient(sigma[0] + sigma[2]), twist_coefficient(sigma[0] + sigma[1])
    )
    j1 = det_minus_one(H)
    J = 1.0 + j1
    cof = cofactor(F)
    # J <= 0 (an inverted trial state of the line search) gives a NaN energy, which it refuses
    log_j = log_one_plus(j1)
    if J <= 0.0:
        log_j = wp.log(J)
    energy[t] = wp.float64(vol * (mu * wp.ddot(S, S) + 0.5 * lam * log_j * log_j))
    P = vol * (2.0 * mu * S + lam * (log_j / J) * cof)
    for a in range(4):
        corner_gradient[t, a] = P * shape_gradient(Dm_inv, a)
    tet_volume_direction[t] = cof * wp.sqrt(wp.max(0.0, (1.0 - log_j) / (J * J)))  # √c_J cof F: the volume term's Hessian direction
    tet_det[t] = J


@wp.kernel
def tet_hessian_product(
    v: wp.array(dtype=wp.vec3),
    tet_indices: wp.array2d(dtype=wp.int32),
    tet_Dm_inv: wp.array(dtype=wp.mat33),
    tet_rest_volume: wp.array(dtype=float),
    tet_compliance_volume: wp.array(dtype=float),
    tet_compliance_deviatoric: wp.array(dtype=float),
    tet_volume_direction: wp.array(dtype=wp.mat33),
    tet_twist: wp.array2d(dtype=wp.mat33),
    tet_twist_coefficient: wp.array(dtype=wp.vec3),
    # outputs
    corner_product: wp.array2d(dtype=wp.vec3),
):
    """Per tet: (H v)_a of its 4 corners with the projected Hessian (module docstring)."""
    t = wp.tid()
    Dm_inv = tet_Dm_inv[t]
    dF = deformation_gradient(v, tet_indices, t, Dm_inv)
    cof = tet_volume_direction[t]
    vol = tet_rest_volume[t]
    mu = 0.5 / tet_compliance_deviatoric[t]
    lam = 1.0 / tet_compliance_volume[t]
    kappa = tet_twist_coefficient[t]
    dev = dF
    for k in range(3):
        T = tet_twist[t, k]
        dev = dev - (kappa[k] * wp.ddot(T, dF)) * T
    dP = vol * (2.0 * mu * dev + lam * wp.ddot(cof, dF) * cof)
    for a in range(4):
        corner_product[t, a] = dP * shape_gradient(Dm_inv, a)


@wp.kernel
def tet_hessian_diagonal(
    tet_Dm_inv: wp.array(dtype=wp.mat33),
    tet_rest_volume: wp.array(dtype=float),
    tet_compliance_volume: wp.array(dtype=float),
    tet_compliance_deviatoric: wp.array(dtype=float),
    tet_volume_direction: wp.array(dtype=wp.mat33),
    tet_twist: wp.array2d(dtype=wp.mat33),
    tet_twist_coefficient: wp.array(dtype=wp.vec3),
    # outputs
    corner_block: wp.array2d(dtype=wp.mat33),
):
    """Per tet: the 3×3 diagonal blocks of the projected Hessian,
    H_aa = V [2μ (|b_a|² I − Σ_k κ_k (T_k b_a)(T_k b_a)ᵀ) + λ (cof b_a)(cof b_a)ᵀ]."""
    t = wp.tid()
    Dm_inv = tet_Dm_inv[t]
    cof = tet_volume_direction[t]
    vol = tet_rest_volume[t]
    mu = 0.5 / tet_compliance_deviatoric[t]
    lam = 1.0 / tet_compliance_volume[t]
    kappa = tet_twist_coefficient[t]
    for a in range(4):
        b = shape_gradient(Dm_inv, a)
        g = cof * b
        dev = wp.dot(b, b) * wp.identity(n=3, dtype=float)
        for k in range(3):
            tb = tet_twist[t, k] * b
            dev = dev - kappa[k] * wp.outer(tb, tb)
        corner_block[t, a] = vol * (2.0 * mu * dev + lam * wp.outer(g, g))


@wp.kernel
def gather_corner_vectors(
    corner: wp.array2d(dtype=wp.vec3),
    incident_start: wp.array(dtype=wp.int32),
    incident: wp.array(dtype=wp.int32),
    particle_term: wp.array(dtype=wp.vec3),
    # outputs
    out: wp.array(dtype=wp.vec3),
):
    """out[i] = Σ over the (tet, corner) pairs of particle i (``incident`` holds 4·tet + corner,
    in a fixed order) of ``corner`` + ``particle_term[i]`` (contact, gravity)."""
    i = wp.tid()
    total = particle_term[i]
    for k in range(incident_start[i], incident_start[i + 1]):
        tc = incident[k]
        total = total + corner[tc // 4, tc % 4]
    out[i] = total


@wp.kernel
def gather_corner_blocks(
    corner: wp.array2d(dtype=wp.mat33),
    incident_start: wp.array(dtype=wp.int32),
    incident: wp.array(dtype=wp.int32),
    particle_term: wp.array(dtype=wp.mat33),
    # outputs
    out: wp.array(dtype=wp.mat33),
):
    """The 3×3 block version of :func:`gather_corner_vectors` (the Hessian's diagonal)."""
    i = wp.tid()
    total = particle_term[i]
    for k in range(incident_start[i], incident_start[i + 1]):
        tc = incident[k]
        total = total + corner[tc // 4, tc % 4]
    out[i] = total


@wp.func
def smooth_penalty(d: float, k: float, smoothing: float):
    """(φ, φ', φ'') of the contact penalty at signed gap d [m] with stiffness k [N/m]: 0 above
    d = ε/2, the cubic k (ε/2 − d)³/(6ε) down to d = −ε/2, then k/2 d² + k ε²/24 (continuous
    with its first two derivatives; ε = ``smoothing``)."""
    sh = 0.5 * smoothing - d  # > 0 where the contact acts
    if sh <= 0.0:
        return wp.vec3()
    if sh < smoothing:
        return wp.vec3(k * sh * sh * sh / (6.0 * smoothing), -0.5 * k * sh * sh / smoothing, k * sh / smoothing)
    return wp.vec3(0.5 * k * d * d + k * smoothing * smoothing / 24.0, k * d, k)


@wp.func
def _from_face(mesh: wp.uint64, face: int, bu: float, bv: float, x: wp.vec3):
    """x minus the point (bu, bv) of the mesh's face, summed from x − each corner: for a fixed x
    the result is smooth in (bu, bv) to float32 precision of those small differences, where
    x − mesh_eval_position would carry the rounding of coordinates ~10 cm large (~4e-9 m, ~1e-4 N
    at the penalty's stiffness: the residual floor a palm press met)."""
    m = wp.mesh_get(mesh)
    a = x - m.points[m.indices[3 * face]]
    b = x - m.points[m.indices[3 * face + 1]]
    c = x - m.points[m.indices[3 * face + 2]]
    return bu * a + bv * b + (1.0 - bu - bv) * c


@wp.kernel
def contact_penalty(
    rest: wp.array(dtype=wp.vec3),
    disp: wp.array(dtype=wp.vec3),
    particle_inv_mass: wp.array(dtype=float),
    particle_mass: wp.array(dtype=float),
    particle_collide: wp.array(dtype=wp.int32),
    particle_copy: wp.array(dtype=wp.int32),
    collider_ids: wp.array2d(dtype=wp.uint64),
    stiffness: wp.array(dtype=float),
    margin: float,
    smoothing: float,
    query_distance: float,
    use_winding_number: int,
    gravity: wp.vec3,
    # outputs
    energy: wp.array(dtype=wp.float64),
    gradient: wp.array(dtype=wp.vec3),
    hessian: wp.array(dtype=wp.mat33),
    gap: wp.array(dtype=float),
):
    """Per free particle at x = ``rest`` + ``disp``: the penalty energy φ(d) of every collider it is
    near (d = signed distance − margin, the offset to the closest point formed from the rest
    position and the displacement apart, :func:`_from_face`; k = ``stiffness[i]`` [N/m], ε = ``smoothing`` [m]), its gradient φ'(d) n
    and Gauss-Newton Hessian φ''(d) n nᵀ (n: outward normal at the closest point), plus gravity's
    potential −m g·x; ``gap[i]`` = the most negative d (0 when clear).

    φ is k/2 d² below d = −ε/2 and a cubic k (ε/2 − d)³/(6ε) from there to d = ε/2, where it
    ends: twice continuously differentiable, so a particle reaching the collider meets a stiffness
    that grows from zero instead of one that switches on, which keeps Newton's active set from
    chattering; a particle pushed with force f still rests at d = −f/k."""
    i = wp.tid()
    x = rest[i] + disp[i]
    e = float(0.0)
    g = wp.vec3()
    h = wp.mat33()
    worst = float(0.0)
    if particle_inv_mass[i] > 0.0:
        e = -particle_mass[i] * wp.dot(gravity, x)
        g = -particle_mass[i] * gravity
        if particle_collide[i] != 0:
            c = particle_copy[i]
            for k in range(collider_ids.shape[1]):
                mesh = collider_ids[c, k]
                if mesh == wp.uint64(0):
                    continue
                res = wp.mesh_query_point_sign_normal(mesh, x, query_distance)
                if use_winding_number != 0:
                    res = wp.mesh_query_point_sign_winding_number(mesh, x, query_distance)
                if not res.result:
                    continue
                delta = _from_face(mesh, res.face, res.u, res.v, rest[i]) + disp[i]
                dist = wp.length(delta)
                s = wp.where(res.sign < 0.0, -1.0, 1.0)
                n = wp.mesh_eval_face_normal(mesh, res.face)
                if dist > 1.0e-9:
                    n = delta * (s / dist)
                d = dist * s - margin
                if d < 0.5 * smoothing:
                    phi = smooth_penalty(d, stiffness[i], smoothing)
                    e = e + phi[0]
                    g = g + phi[1] * n
                    h = h + phi[2] * wp.outer(n, n)
                    worst = wp.min(worst, d)
    energy[i] = wp.float64(e)
    gradient[i] = g
    hessian[i] = h
    gap[i] = worst


# -- hand-surface samples against the skin's triangles ------------------------------------------
# Points sampled on the hand push the skin triangles they are under (the complement of the
# particle contact above: without it a finger narrower than the skin's triangles slips between
# vertices). Each Newton iteration pairs every sample near its copy's skin with the closest skin
# triangle (:func:`hand_sample_pairs`); within the iteration the pair's triangle, barycentric
# weights b and normal n stay fixed, so the gap d = n · (p − Σ b_m x_m) − margin is linear in the
# positions and the pair's energy φ(d) has the exact Hessian φ'' (b ⊗ n)(b ⊗ n)ᵀ. At the pairing
# pose b and n are those of the closest point, where ∂d/∂x_m = −b_m n is also the true derivative
# of the distance, so the residual measured after re-pairing is the residual of the real contact.
# Friction adds a lagged Coulomb potential on the same pairs (:func:`hand_sample_pair_terms`).


@wp.kernel
def hand_sample_pairs(
    skin_mesh: wp.uint64,
    q: wp.array(dtype=wp.vec3),
    skin_indices: wp.array(dtype=wp.int32),
    skin_particle: wp.array(dtype=wp.int32),
    collider_ids: wp.array2d(dtype=wp.uint64),
    sample_face: wp.array(dtype=wp.int32),
    sample_uv: wp.array(dtype=wp.vec2),
    box_lo: wp.vec3,
    box_hi: wp.vec3,
    band: float,
    grid: int,
    spacing: float,
    face_ring_start: wp.array(dtype=wp.int32),
    face_ring: wp.array(dtype=wp.int32),
    previous_face: wp.array(dtype=wp.int32),
    hysteresis: float,
    # outputs
    pair_particles: wp.array(dtype=wp.vec3i),
    pair_weights: wp.array(dtype=wp.vec3),
    pair_normal: wp.array(dtype=wp.vec3),
    pair_point: wp.array(dtype=wp.vec3),
    pair_found: wp.array(dtype=wp.int32),
    pair_face: wp.array(dtype=wp.int32),
):
    """Thread (copy c, collider k, sample s), as in :func:`~warpavatar.kernels.pbd.push_skin_from_hand_samples`:
    the sample point p, the closest triangle of copy c's skin within ``band`` (chosen again in
    the copy's own coordinates), its particles, the closest point's barycentric weights and the
    outward normal n (along p − closest point, flipped when p is inside). ``pair_found`` = 1 when
    p lies below the triangle's plane or above it within ``band``, not past an edge;
    ``pair_face`` the triangle chosen (kept from ``previous_face`` when no skin is in reach)."""
    tid = wp.tid()
    pair_found[tid] = 0
    pair_face[tid] = previous_face[tid]
    skc = pbd.hand_sample_thread(tid, sample_face.shape[0], collider_ids.shape[1])
    s = skc[0]
    c = skc[2]
    mesh = collider_ids[c, skc[1]]
    if mesh == wp.uint64(0):
        return
    uv = sample_uv[s]
    p0 = wp.mesh_eval_position(mesh, sample_face[s], uv[0], uv[1])
    if not pbd.inside_box(p0, box_lo, box_hi):
        return
    res = wp.mesh_query_point_no_sign(skin_mesh, p0 + pbd.copy_offset(c, grid, spacing), band)
    if not res.result:
        return
    f = pbd._closest_face_in_ring(p0, res.face, q, skin_indices, skin_particle, face_ring_start, face_ring)
    # hysteresis: a sample keeps its previous triangle while its projection stays within that
    # triangle grown by ``hysteresis`` (in barycentric terms). Why: a sample near a skin edge
    # otherwise flips between the two triangles from one Newton iteration to the next, and the
    # iteration cycles between the two pairings instead of converging (measured on finger pokes
    # of the procedural head's 4 mm skin)
    old = previous_face[tid]
    if old >= 0 and old != f:
        y0 = q[skin_particle[skin_indices[3 * old]]]
        e1 = q[skin_particle[skin_indices[3 * old + 1]]] - y0
        e2 = q[skin_particle[skin_indices[3 * old + 2]]] - y0
        r = p0 - y0
        a11 = wp.dot(e1, e1)
        a12 = wp.dot(e1, e2)
        a22 = wp.dot(e2, e2)
        det = a11 * a22 - a12 * a12
        if det > 0.0:
            s1 = (a22 * wp.dot(r, e1) - a12 * wp.dot(r, e2)) / det
            s2 = (a11 * wp.dot(r, e2) - a12 * wp.dot(r, e1)) / det
            if s1 >= -hysteresis and s2 >= -hysteresis and 1.0 - s1 - s2 >= -hysteresis:
                f = old
    pair_face[tid] = f
    b, cp, n_face = pbd.skin_triangle_closest(p0, f, q, skin_indices, skin_particle)
    delta = p0 - cp
    dist = wp.length(delta)
    height = wp.dot(delta, n_face)
    if dist > band or pbd.leans_past_edge(delta, height, n_face):
        return
    n = n_face
    if dist > 1.0e-9:
        n = delta / dist
        if height < 0.0:
            n = -n
    pair_particles[tid] = wp.vec3i(skin_particle[skin_indices[3 * f]], skin_particle[skin_indices[3 * f + 1]], skin_particle[skin_indices[3 * f + 2]])
    pair_weights[tid] = b
    pair_normal[tid] = n
    pair_point[tid] = p0
    pair_found[tid] = 1


@wp.kernel
def hand_sample_points(
    collider_ids: wp.array2d(dtype=wp.uint64),
    sample_face: wp.array(dtype=wp.int32),
    sample_uv: wp.array(dtype=wp.vec2),
    # outputs
    points: wp.array(dtype=wp.vec3),
):
    """The point of every (copy, collider, sample) thread on its collider as it is now."""
    tid = wp.tid()
    skc = pbd.hand_sample_thread(tid, sample_face.shape[0], collider_ids.shape[1])
    mesh = collider_ids[skc[2], skc[1]]
    if mesh == wp.uint64(0):
        return
    uv = sample_uv[skc[0]]
    points[tid] = wp.mesh_eval_position(mesh, sample_face[skc[0]], uv[0], uv[1])


@wp.func
def friction_potential(y: float, eps: float):
    """(f0, f1 = f0', f1 / y) of the smoothed Coulomb potential at tangential slip y >= 0 [m]:
    f0 = y²/ε − y³/(3ε²) + ε/3 below ε (sticking: a spring that yields), y above (sliding; Li et
    al., "Incremental Potential Contact", 2020); f1 / y stays finite (2/ε) as y → 0."""
    if y >= eps:
        return wp.vec3(y, 1.0, 1.0 / y)
    return wp.vec3(y * y / eps - y * y * y / (3.0 * eps * eps) + eps / 3.0, 2.0 * y / eps - y * y / (eps * eps), 2.0 / eps - y / (eps * eps))


@wp.kernel
def hand_sample_pair_terms(
    rest: wp.array(dtype=wp.vec3),
    disp: wp.array(dtype=wp.vec3),
    disp_start: wp.array(dtype=wp.vec3),
    pair_particles: wp.array(dtype=wp.vec3i),
    pair_weights: wp.array(dtype=wp.vec3),
    pair_normal: wp.array(dtype=wp.vec3),
    pair_point: wp.array(dtype=wp.vec3),
    pair_hand_move: wp.array(dtype=wp.vec3),
    pair_normal_force: wp.array(dtype=float),
    stiffness: wp.array(dtype=float),
    margin: float,
    smoothing: float,
    friction: float,
    friction_slip: float,
    # outputs
    pair_energy: wp.array(dtype=wp.float64),
    pair_force: wp.array(dtype=wp.vec3),
    pair_stiffness: wp.array(dtype=wp.mat33),
    pair_penalty: wp.array(dtype=wp.vec3),
    pair_gap: wp.array(dtype=float),
):
    """Per pair, at the skin point x_b = Σ b_m x_m under the sample: the normal penalty φ(d)
    (stiffness: the b-weighted particle stiffnesses) plus lagged friction μ λ f0(|u_t|), with
    λ = ``pair_normal_force`` (the normal force at pairing) and u_t = P_t (Σ b_m (disp_m −
    disp_start_m) − ``pair_hand_move``) the slip of the skin point against the hand since the
    solve began (P_t = I − n nᵀ; disp: displacements from ``rest``, disp_start: those when the
    solve began, hand_move: the sample's move since). The
    gap and the slip are formed from displacements, the rest positions' part apart, so they are
    smooth in u to float32 precision of millimetres instead of that of the coordinates. Writes the energy,
    the gradient G = ∂E/∂x_b, the Hessian K = φ'' n nᵀ + μ λ (f1/y) P_t (the friction part without
    its negative rank-one term, so K stays positive semi-definite), (φ, φ', φ'') and d."""
    p = wp.tid()
    ids = pair_particles[p]
    b = pair_weights[p]
    n = pair_normal[p]
    du = b[0] * disp[ids[0]] + b[1] * disp[ids[1]] + b[2] * disp[ids[2]]
    # skin point − sample, the rest part from corner 0 (an affine combination of small vectors:
    # Σ b X − p would carry the rounding of Σ b ≈ 1 times the coordinates, ~4e-9 m at 5 cm)
    x0 = rest[ids[0]]
    rel = ((x0 - pair_point[p]) + b[1] * (rest[ids[1]] - x0) + b[2] * (rest[ids[2]] - x0)) + du
    d = -wp.dot(n, rel) - margin
    k = b[0] * stiffness[ids[0]] + b[1] * stiffness[ids[1]] + b[2] * stiffness[ids[2]]
    phi = smooth_penalty(d, k, smoothing)
    e = phi[0]
    g = -phi[1] * n
    K = phi[2] * wp.outer(n, n)
    mu_lambda = friction * pair_normal_force[p]
    if mu_lambda > 0.0:
        slip = (du - (b[0] * disp_start[ids[0]] + b[1] * disp_start[ids[1]] + b[2] * disp_start[ids[2]])) - pair_hand_move[p]
        u = slip - wp.dot(slip, n) * n
        y = wp.length(u)
        f = friction_potential(y, friction_slip)
        e = e + mu_lambda * f[0]
        g = g + (mu_lambda * f[2]) * u
        K = K + (mu_lambda * f[2]) * (wp.identity(n=3, dtype=float) - wp.outer(n, n))
    pair_energy[p] = wp.float64(e)
    pair_force[p] = g
    pair_stiffness[p] = K
    pair_penalty[p] = phi
    pair_gap[p] = d


@wp.kernel
def gather_hand_sample_terms(
    entry_start: wp.array(dtype=wp.int32),
    entry: wp.array(dtype=wp.int32),
    pair_weights: wp.array(dtype=wp.vec3),
    pair_energy: wp.array(dtype=wp.float64),
    pair_force: wp.array(dtype=wp.vec3),
    pair_stiffness: wp.array(dtype=wp.mat33),
    # outputs
    energy: wp.array(dtype=wp.float64),
    gradient: wp.array(dtype=wp.vec3),
    diagonal: wp.array(dtype=wp.mat33),
):
    """Particle i's share of the pairs it is a corner of (``entry`` holds 3·pair + corner, in a
    fixed order): gradient += b_m G, its Hessian block b_m² K into ``diagonal`` (overwritten),
    and each pair's energy added once, at its corner 0."""
    i = wp.tid()
    g = wp.vec3()
    h = wp.mat33()
    e = wp.float64(0.0)
    for k in range(entry_start[i], entry_start[i + 1]):
        pc = entry[k]
        p = pc // 3
        bm = pair_weights[p][pc % 3]
        g = g + bm * pair_force[p]
        h = h + (bm * bm) * pair_stiffness[p]
        if pc % 3 == 0:
            e = e + pair_energy[p]
    energy[i] = energy[i] + e
    gradient[i] = gradient[i] + g
    diagonal[i] = h


@wp.kernel
def hand_sample_pair_product(
    v: wp.array(dtype=wp.vec3),
    pair_particles: wp.array(dtype=wp.vec3i),
    pair_weights: wp.array(dtype=wp.vec3),
    pair_stiffness: wp.array(dtype=wp.mat33),
    # outputs
    pair_product: wp.array(dtype=wp.vec3),
):
    """t_p = K_p Σ_m b_m v_m: the pair's Hessian applied to v is b_m t_p on corner m."""
    p = wp.tid()
    ids = pair_particles[p]
    b = pair_weights[p]
    pair_product[p] = pair_stiffness[p] * (b[0] * v[ids[0]] + b[1] * v[ids[1]] + b[2] * v[ids[2]])


@wp.kernel
def gather_hand_sample_product(
    entry_start: wp.array(dtype=wp.int32),
    entry: wp.array(dtype=wp.int32),
    pair_weights: wp.array(dtype=wp.vec3),
    pair_product: wp.array(dtype=wp.vec3),
    particle_inv_mass: wp.array(dtype=float),
    # outputs
    out: wp.array(dtype=wp.vec3),
):
    """out_i += Σ over particle i's pair corners of b_m t_p (free particles only)."""
    i = wp.tid()
    if particle_inv_mass[i] == 0.0:
        return
    total = wp.vec3()
    for k in range(entry_start[i], entry_start[i + 1]):
        pc = entry[k]
        total = total + pair_weights[pc // 3][pc % 3] * pair_product[pc // 3]
    out[i] = out[i] + total


@wp.kernel
def add_blocks(a: wp.array(dtype=wp.mat33), out: wp.array(dtype=wp.mat33)):
    i = wp.tid()
    out[i] = out[i] + a[i]


# -- per-copy linear algebra -------------------------------------------------------------------
# Particles of copy c are the contiguous range [c·P0, (c+1)·P0); tets are reached through an
# order array that lists each copy's tets contiguously. Sums run over fixed chunks of
# REDUCE_CHUNK items (one thread each) and then over the chunks, in float64.


@wp.kernel
def free_dot(
    a: wp.array(dtype=wp.vec3),
    b: wp.array(dtype=wp.vec3),
    particle_inv_mass: wp.array(dtype=float),
    # outputs
    out: wp.array(dtype=wp.float64),
):
    """out[i] = a_i · b_i on free particles, 0 on kinematic ones."""
    i = wp.tid()
    r = wp.float64(0.0)
    if particle_inv_mass[i] > 0.0:
        r = wp.float64(wp.dot(a[i], b[i]))
    out[i] = r


@wp.kernel
def chunk_sums(
    values: wp.array(dtype=wp.float64),
    order: wp.array(dtype=wp.int32),
    use_order: int,
    segment_length: int,
    # outputs
    partial: wp.array2d(dtype=wp.float64),
):
    """partial[c, k] = Σ of item ``c·segment_length + k·REDUCE_CHUNK + j`` (j < REDUCE_CHUNK) of
    copy c's segment, read through ``order`` when ``use_order`` is 1."""
    c, k = wp.tid()
    start = k * REDUCE_CHUNK
    end = wp.min(start + REDUCE_CHUNK, segment_length)
    total = wp.float64(0.0)
    for j in range(start, end):
        idx = c * segment_length + j
        if use_order != 0:
            idx = order[idx]
        total = total + values[idx]
    partial[c, k] = total


@wp.kernel
def sum_chunks(partial: wp.array2d(dtype=wp.float64), out: wp.array(dtype=wp.float64)):
    c = wp.tid()
    total = wp.float64(0.0)
    for k in range(partial.shape[1]):
        total = total + partial[c, k]
    out[c] = total


@wp.kernel
def invert_blocks(
    block: wp.array(dtype=wp.mat33),
    particle_inv_mass: wp.array(dtype=float),
    # outputs
    inverse: wp.array(dtype=wp.mat33),
):
    """Inverse of each free particle's 3×3 diagonal block (the block-Jacobi preconditioner)."""
    i = wp.tid()
    m = wp.mat33()
    if particle_inv_mass[i] > 0.0:
        m = wp.inverse(block[i])
    inverse[i] = m


@wp.kernel
def apply_blocks(
    block: wp.array(dtype=wp.mat33),
    v: wp.array(dtype=wp.vec3),
    # outputs
    out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    out[i] = block[i] * v[i]


@wp.kernel
def add_block_product(
    block: wp.array(dtype=wp.mat33),
    v: wp.array(dtype=wp.vec3),
    particle_inv_mass: wp.array(dtype=float),
    # outputs
    out: wp.array(dtype=wp.vec3),
):
    """out_i += block_i v_i on free particles; kinematic rows are zeroed (the solve is over the
    free particles only)."""
    i = wp.tid()
    r = wp.vec3()
    if particle_inv_mass[i] > 0.0:
        r = out[i] + block[i] * v[i]
    out[i] = r


@wp.kernel
def axpy_per_copy(
    y: wp.array(dtype=wp.vec3),
    alpha: wp.array(dtype=wp.float64),
    scale: float,
    particle_copy: wp.array(dtype=wp.int32),
    particle_inv_mass: wp.array(dtype=float),
    # outputs
    x: wp.array(dtype=wp.vec3),
):
    """x_i += scale · alpha[copy of i] · y_i on free particles."""
    i = wp.tid()
    if particle_inv_mass[i] > 0.0:
        x[i] = x[i] + (scale * float(alpha[particle_copy[i]])) * y[i]


@wp.kernel
def xpay_per_copy(
    z: wp.array(dtype=wp.vec3),
    beta: wp.array(dtype=wp.float64),
    particle_copy: wp.array(dtype=wp.int32),
    # outputs
    p: wp.array(dtype=wp.vec3),
):
    """p_i = z_i + beta[copy] · p_i (the conjugate-gradient direction update)."""
    i = wp.tid()
    p[i] = z[i] + float(beta[particle_copy[i]]) * p[i]


@wp.kernel
def cg_coefficients(
    numerator: wp.array(dtype=wp.float64),
    denominator: wp.array(dtype=wp.float64),
    active: wp.array(dtype=wp.int32),
    # outputs
    ratio: wp.array(dtype=wp.float64),
):
    """ratio[c] = numerator / denominator where copy c is still iterating (0 otherwise, so a
    finished copy's vectors stop changing)."""
    c = wp.tid()
    r = wp.float64(0.0)
    if active[c] != 0 and denominator[c] > wp.float64(0.0):
        r = numerator[c] / denominator[c]
    ratio[c] = r


@wp.kernel
def step_positions(
    x0: wp.array(dtype=wp.vec3),
    direction: wp.array(dtype=wp.vec3),
    step: wp.array(dtype=wp.float64),
    particle_copy: wp.array(dtype=wp.int32),
    particle_inv_mass: wp.array(dtype=float),
    # outputs
    x: wp.array(dtype=wp.vec3),
):
    """x = x0 + step[copy] · direction on free particles (kinematic ones keep x0)."""
    i = wp.tid()
    r = x0[i]
    if particle_inv_mass[i] > 0.0:
        r = r + float(step[particle_copy[i]]) * direction[i]
    x[i] = r


@wp.kernel
def copy_extrema(
    residual: wp.array(dtype=wp.vec3),
    particle_inv_mass: wp.array(dtype=float),
    particle_copy: wp.array(dtype=wp.int32),
    gap: wp.array(dtype=float),
    # outputs
    residual_max: wp.array(dtype=float),
    gap_min: wp.array(dtype=float),
):
    """Per copy: the largest residual force |f_i| on a free particle and the deepest contact gap
    (atomic max/min are order independent, so this stays deterministic)."""
    i = wp.tid()
    c = particle_copy[i]
    if particle_inv_mass[i] > 0.0:
        wp.atomic_max(residual_max, c, wp.length(residual[i]))
    wp.atomic_min(gap_min, c, gap[i])


@wp.kernel
def copy_min_det(tet_det: wp.array(dtype=float), tet_copy: wp.array(dtype=wp.int32), out: wp.array(dtype=float)):
    t = wp.tid()
    wp.atomic_min(out, tet_copy[t], tet_det[t])


@wp.kernel
def negate_free(
    g: wp.array(dtype=wp.vec3),
    particle_inv_mass: wp.array(dtype=float),
    # outputs
    out: wp.array(dtype=wp.vec3),
):
    """out = −g on free particles, 0 on kinematic ones (the residual force of the solve)."""
    i = wp.tid()
    r = wp.vec3()
    if particle_inv_mass[i] > 0.0:
        r = -g[i]
    out[i] = r


@wp.kernel
def free_norm(
    v: wp.array(dtype=wp.vec3),
    particle_inv_mass: wp.array(dtype=float),
    # outputs
    out: wp.array(dtype=wp.float64),
):
    i = wp.tid()
    r = wp.float64(0.0)
    if particle_inv_mass[i] > 0.0:
        r = wp.float64(wp.length(v[i]))
    out[i] = r


@wp.kernel
def displacement_positions(
    rest: wp.array(dtype=wp.vec3),
    u: wp.array(dtype=wp.vec3),
    # outputs
    q: wp.array(dtype=wp.vec3),
):
    """q = X + u."""
    i = wp.tid()
    q[i] = rest[i] + u[i]


@wp.kernel
def position_displacements(
    rest: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.vec3),
    # outputs
    u: wp.array(dtype=wp.vec3),
):
    """u = q − X."""
    i = wp.tid()
    u[i] = q[i] - rest[i]
