"""The quasi-static tissue solver (warpavatar.sims.static, kernels/fem.py) against independent
references: finite differences of its own energy, the numpy/scipy FEM of sims/fem_reference.py,
the thin-layer indentation law, the sag of a layer under gravity, and elasticity's scalings."""

import numpy as np
import pytest
import warp as wp

from warpavatar.sims.fem_reference import solve_reference
from warpavatar.sims.indentation import (
    bonded_layer_force,
    build_slab,
    graded_coordinates,
    graded_layers,
    gravity_sag,
    hertz_force,
    measure_dent,
    press_sphere_static,
    sphere_collider,
    sphere_mesh,
)
from warpavatar.sims.static import SolverStatic
from warpavatar.sims.tissue import hand_surface_samples

wp.config.quiet = True

R = 0.008
H = 0.01


def coarse_slab(**material):
    return build_slab(thickness=H, layers=5, spacing=0.002, fine_half_width=0.012, growth=1.25, **material)


@pytest.fixture(scope="module")
def tiny():
    return build_slab(half_width=0.004, thickness=0.002, layers=1, spacing=0.002)


def _displaced(model, amplitude, seed=0):
    rng = np.random.default_rng(seed)
    free = model.particle_inv_mass_np > 0
    return (rng.normal(size=(model.particle_count, 3)) * amplitude * free[:, None]), free


def _energy_and_gradient(solver, u, control=None):
    arr = wp.array(u.astype(np.float32), dtype=wp.vec3)
    e = float(solver._evaluate(arr, solver.model.control() if control is None else control).numpy()[0])
    return e, solver._grad.numpy().astype(np.float64).copy()


def _directional_fd(solver, u, v, eps, control=None):
    """(central difference of the energy along v, the gradient's v component) at u."""
    _, g = _energy_and_gradient(solver, u, control)
    ep, em = _energy_and_gradient(solver, u + eps * v, control)[0], _energy_and_gradient(solver, u - eps * v, control)[0]
    return (ep - em) / (2 * eps), float(np.sum(g * v))


def test_graded_coordinates_are_symmetric_and_fine_in_the_middle():
    xs = graded_coordinates(0.03, 0.001, 0.012, 1.25)
    assert np.allclose(xs, -xs[::-1]) and xs[0] == -0.03 and xs[-1] == 0.03
    d = np.diff(xs)
    assert np.all(d > 0) and np.allclose(d[np.abs(xs[:-1] + d / 2) < 0.012], 0.001)


def test_graded_layers_put_the_layer_surfaces_where_asked():
    fractions = graded_layers(0.04, 0.001, 0.003, 1.4)
    assert fractions[0] == 0.0 and fractions[-1] == 1.0 and np.all(np.diff(fractions) > 0)
    assert np.allclose(fractions[:4] * 0.04, [0.0, 0.001, 0.002, 0.003])
    model = build_slab(half_width=0.004, thickness=0.04, layers=fractions, spacing=0.002)
    assert model.layers == len(fractions) - 1
    depth_of_layer = -model.particle_q_np[:: model.skin_vertex_count, 2][: model.layers + 1]
    assert np.allclose(depth_of_layer, fractions * 0.04, atol=1e-7)
    with pytest.raises(ValueError, match="layers: expected a layer count or the layer surfaces"):
        build_slab(half_width=0.004, thickness=0.01, layers=[0.0, 0.6, 0.4, 1.0], spacing=0.002)


def test_thick_block_follows_hertz_and_converges_with_the_mesh():
    """Half-space limit: a 4 cm block under a 1 mm press (contact radius 2.8 mm, a/h = 0.07).
    The reference is Hertz with the finite-thickness factor of the layer law, at the skin's own
    axial displacement; the width at half depth is Hertz's contact radius √(R δ)."""
    errors = []
    for spacing, fine, fine_depth in ((0.002, 0.006, 0.004), (0.001, 0.005, 0.003)):
        block = build_slab(half_width=0.04, thickness=0.04, layers=graded_layers(0.04, spacing, fine_depth, 1.4), spacing=spacing,
                           fine_half_width=fine, growth=1.4)
        press = press_sphere_static(block, R, [0.001], force_tolerance=1e-5)
        dent = press.dents[0]
        axial = dent.profile[0]
        assert press.residual_max[0] < 1e-5 and press.inverted[0] == 0
        assert dent.half_width == pytest.approx(np.sqrt(R * axial), rel=0.05)
        errors.append(dent.force / float(bonded_layer_force(axial, R, 0.04, 2.0e4, 0.45)) - 1.0)
    # the finite-thickness factor itself is small here: the law is within 10 % of Hertz
    assert float(bonded_layer_force(0.001, R, 0.04, 2.0e4, 0.45) / hertz_force(0.001, R, 2.0e4, 0.45)) < 1.1
    assert abs(errors[1]) < 0.10 and abs(errors[1]) < abs(errors[0]), errors


@pytest.mark.parametrize("poisson", [0.1, 0.45])
def test_gradient_matches_finite_differences_of_the_energy(tiny, poisson):
    model = build_slab(half_width=0.004, thickness=0.002, layers=1, spacing=0.002, poisson_ratio=poisson)
    solver = SolverStatic(model)
    u, free = _displaced(model, 2e-4)
    v, _ = _displaced(model, 1.0, seed=1)
    fd, analytic = _directional_fd(solver, u, v, 1e-6)
    assert fd == pytest.approx(analytic, rel=2e-3)


def test_hessian_is_exact_at_rest_symmetric_and_positive(tiny):
    solver = SolverStatic(tiny)
    free = tiny.particle_inv_mass_np > 0
    v, _ = _displaced(tiny, 1.0, seed=2)
    w, _ = _displaced(tiny, 1.0, seed=3)

    def product(u, x):
        _energy_and_gradient(solver, u)
        solver._p.assign(x.astype(np.float32))
        solver._hessian_product(solver._p, solver._hp)
        return solver._hp.numpy().astype(np.float64).copy()

    rest = np.zeros((tiny.particle_count, 3))
    hv = product(rest, v)
    eps = 1e-7
    fd = (_energy_and_gradient(solver, eps * v)[1] - _energy_and_gradient(solver, -eps * v)[1]) / (2 * eps)
    assert np.abs((fd - hv)[free]).max() < 2e-3 * np.abs(hv[free]).max()
    deformed, _ = _displaced(tiny, 3e-4, seed=4)
    hv, hw = product(deformed, v), product(deformed, w)
    assert np.sum(v * hw) == pytest.approx(np.sum(w * hv), rel=1e-4)
    assert np.sum(v * hv) > 0 and np.sum(w * hw) > 0


def test_press_matches_the_independent_fem():
    model = build_slab(half_width=0.012, thickness=H, layers=3, spacing=0.002)
    res = press_sphere_static(model, R, [0.0015], force_tolerance=1e-6, max_iterations=100)
    free = model.particle_inv_mass_np > 0
    x = model.particle_q_np.astype(np.float64)
    for z in (0.0005, 0.001, 0.0015):
        ref = solve_reference(model.particle_q_np, model.tet_indices_np, 2.0e4, 0.45, free, sphere_centre=[0, 0, R - z], sphere_radius=R, start=x)
        x = ref.positions
    assert ref.residual_max < 1e-6
    vol = np.linalg.det(np.stack([x[model.tet_indices_np[:, j]] - x[model.tet_indices_np[:, 0]] for j in (1, 2, 3)], 2)).sum() / 6.0
    want = measure_dent(model, x[: model.skin_vertex_count], vol, -ref.contact_force[2])
    got = res.dents[0]
    assert got.force == pytest.approx(want.force, rel=0.03)
    assert np.abs(got.profile[:3] - want.profile[:3]).max() < 0.03e-3
    assert got.half_width == pytest.approx(want.half_width, rel=0.05)
    assert got.volume_change == pytest.approx(want.volume_change, rel=0.1)


@pytest.fixture(scope="module")
def pressed():
    """The coarse slab pressed 3 mm, for E = 20 and 200 kPa and ν = 0.30, 0.45, 0.49."""
    out = {}
    for e, nu in ((2.0e4, 0.45), (2.0e5, 0.45), (2.0e4, 0.30), (2.0e4, 0.49)):
        model = coarse_slab(youngs_modulus=e, poisson_ratio=nu)
        out[e, nu] = press_sphere_static(model, R, [0.003], force_tolerance=1e-5 * e / 2.0e4)
    return out


def test_press_converges_without_inverting_and_follows_the_thin_layer_law(pressed):
    r = pressed[2.0e4, 0.45]
    assert r.inverted[0] == 0
    assert r.residual_max[0] <= 1e-5
    law = float(bonded_layer_force(0.003, R, H, 2.0e4, 0.45))
    # measured +7.4 % on this coarse slab (−2 % on the 1 mm slab of the benchmark)
    assert r.dents[0].force == pytest.approx(law, rel=0.10)
    assert r.dents[0].profile[0] == pytest.approx(0.003, rel=0.01)


def test_force_scales_with_youngs_modulus_and_the_dent_does_not(pressed):
    soft, stiff = pressed[2.0e4, 0.45].dents[0], pressed[2.0e5, 0.45].dents[0]
    assert stiff.force / soft.force == pytest.approx(10.0, rel=5e-3)
    assert np.abs(stiff.profile - soft.profile).max() < 2e-6


def test_poisson_ratio_enters_as_elasticity_says(pressed):
    dents = [pressed[2.0e4, nu].dents[0] for nu in (0.30, 0.45, 0.49)]
    volume = [abs(d.volume_change) for d in dents]
    assert volume[0] > volume[1] > volume[2]  # → incompressible as ν → 0.5
    assert dents[0].force < dents[1].force < dents[2].force
    law = [float(bonded_layer_force(0.003, R, H, 2.0e4, nu)) for nu in (0.30, 0.45)]
    assert dents[0].force == pytest.approx(law[0], rel=0.10)


def test_sag_under_gravity_matches_the_confined_layer():
    model = build_slab(half_width=0.1, thickness=H, layers=4, spacing=0.004, fine_half_width=0.02, growth=1.3)
    state = model.state()
    report = SolverStatic(model, force_tolerance=1e-6, gravity=(0.0, 0.0, -9.81)).solve(state)
    assert report.converged[0]
    top = model.skin_positions(state)[0]
    centre = int(np.argmin(np.linalg.norm(model.particle_q_np[: model.skin_vertex_count, :2], axis=1)))
    assert -top[centre, 2] == pytest.approx(gravity_sag(H, 2.0e4, 0.45), rel=0.01)
    # the skull carries the weight
    weight = model.particle_mass_np[model.particle_inv_mass_np > 0].sum() * 9.81
    assert report.support_force[0, 2] == pytest.approx(weight, rel=1e-3)


def test_report_says_when_the_tolerance_was_not_reached():
    model = coarse_slab()
    state, control = model.state(), model.control()
    sv, sf = sphere_mesh(R)
    control.set_colliders(0, sphere_collider(R, [0, 0, R - 0.001]))
    report = SolverStatic(model, max_iterations=1, contact_margin=0.0).solve(state, control)
    assert not report.converged[0] and report.residual_max[0] > 1e-5 and report.newton_iterations[0] == 1


def test_batched_copies_match_single_runs():
    depths = [0.001, 0.002]
    batched = coarse_slab(copies=2)
    state, control = batched.state(), batched.control()
    sv, sf = sphere_mesh(R, 3)
    spheres = [sphere_collider(R, [0, 0, R - d], subdivisions=3) for d in depths]
    for c, s in enumerate(spheres):
        control.set_colliders(c, s)
    SolverStatic(batched, contact_margin=0.0).solve(state, control)
    skin = batched.skin_positions(state)
    for c, d in enumerate(depths):
        single = coarse_slab()
        s_state, s_control = single.state(), single.control()
        s_control.set_colliders(0, sphere_collider(R, [0, 0, R - d], subdivisions=3))
        SolverStatic(single, contact_margin=0.0).solve(s_state, s_control)
        assert np.array_equal(single.skin_positions(s_state)[0], skin[c])


def test_simulate_press_static_reports_equilibrium(pressed):
    """simulate_press(solver="static") with the sphere as the hand reaches the same press as
    the indentation driver, converged and outside the sphere."""
    from warpavatar.sims.solver import simulate_press

    model = coarse_slab()
    sv, sf = sphere_mesh(R)
    frames = np.stack([sv + [0, 0, R], sv + [0, 0, R - 0.003]])
    reports = []
    disp = simulate_press(model, frames, sf, substeps=6, solver="static", contact_margin=0.0, hand_sample_spacing=None, reports=reports)
    assert len(reports) == 2 and reports[-1].converged[0]
    rest = model.particle_q_np[: model.skin_vertex_count]
    top = rest + disp[-1]
    assert np.linalg.norm(top - [0, 0, R - 0.003], axis=1).min() > R * (1 - 1e-3) - 1e-5
    want = pressed[2.0e4, 0.45].dents[0]
    got = measure_dent(model, top, model.copy_volumes(model.state())[0], 0.0)
    assert np.abs(got.profile - want.profile).max() < 2e-6


def _narrow_press(samples: bool, depth=5e-4, radius=6e-4, friction=0.0):
    """A sphere much narrower than the 2 mm skin triangles pressed into the middle of a grid
    square of the coarse slab, with or without hand samples."""
    model = build_slab(half_width=0.008, thickness=0.004, layers=2, spacing=0.002)
    sv, sf = sphere_mesh(radius, 3)
    centre = np.array([0.001, 0.001, radius - depth])
    state, control = model.state(), model.control()
    control.set_colliders(0, sphere_collider(radius, centre, subdivisions=3))
    hs = hand_surface_samples(sv + centre, sf, spacing=2e-4) if samples else None
    solver = SolverStatic(model, contact_margin=0.0, hand_samples=hs, friction=friction)
    return model, state, control, solver, solver.solve(state, control)


def _surface_height(points, faces, xy):
    """z of the skin surface above ``xy``: the triangle whose projection holds it, interpolated."""
    for f in faces:
        a, b, c = points[f].astype(np.float64)
        m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
        s, t = np.linalg.solve(m, np.asarray(xy) - a[:2])
        if s >= -1e-9 and t >= -1e-9 and s + t <= 1 + 1e-9:
            return a[2] + s * (b[2] - a[2]) + t * (c[2] - a[2])
    raise AssertionError("no skin triangle above the point")


def test_hand_samples_stop_a_finger_narrower_than_the_skin_triangles():
    """Without hand samples a narrow sphere slips between the skin vertices and leaves the skin
    almost flat; with them the skin triangle under it is pushed down to the press depth (up to the
    triangle's chord below the sphere), converged, without samples left inside the skin."""
    model, state, _, _, report = _narrow_press(False)
    assert report.converged[0] and -model.skin_positions(state)[0][:, 2].min() < 1e-4
    model, state, _, solver, report = _narrow_press(True)
    assert report.converged[0] and report.penetration[0] < 5e-5
    assert -_surface_height(model.skin_positions(state)[0], model.skin_faces, [0.001, 0.001]) == pytest.approx(5e-4, abs=1e-4)
    assert -report.contact_force[0, 2] > 0 and solver._pairs > 0


def test_hand_sample_gradient_and_hessian_match_finite_differences():
    """With the pairs fixed (as within a Newton iteration) the sample term's gradient is the
    derivative of its energy and its Hessian product the derivative of the gradient."""
    model, state, control, solver, _ = _narrow_press(True, depth=4e-4)
    u = (model.skin_positions(state).reshape(-1, 3) - model.particle_q_np[: model.skin_vertex_count]).astype(np.float64)
    full = np.zeros((model.particle_count, 3))
    full[: model.skin_vertex_count] = u
    q = wp.array((model.particle_q_np + full).astype(np.float32), dtype=wp.vec3)
    solver._pair_hand_samples(q, control)

    free = model.particle_inv_mass_np > 0
    v = np.random.default_rng(5).normal(size=full.shape) * free[:, None]
    eps = 2e-7
    fd, analytic = _directional_fd(solver, full, v, eps, control)
    assert fd == pytest.approx(analytic, rel=5e-3)

    def sample_part(with_pairs):
        # the elastic Hessian is projected (not exact away from rest): compare the sample term alone,
        # as the difference of the runs with and without the pairs
        if with_pairs:
            solver._pair_hand_samples(q, control)
        else:
            solver._set_pairs(None)
        _energy_and_gradient(solver, full, control)
        solver._p.assign(v.astype(np.float32))
        solver._hessian_product(solver._p, solver._hp)
        hv = solver._hp.numpy().astype(np.float64).copy()
        fd = (_energy_and_gradient(solver, full + eps * v, control)[1] - _energy_and_gradient(solver, full - eps * v, control)[1]) / (2 * eps)
        return hv, fd

    hv1, fd1 = sample_part(True)
    hv0, fd0 = sample_part(False)
    hv, fd_h = hv1 - hv0, fd1 - fd0
    assert np.abs(hv[free]).max() > 0
    assert np.abs((fd_h - hv)[free]).max() < 2e-2 * np.abs(hv[free]).max()


def test_batched_copies_match_single_runs_with_hand_samples():
    """The hand-sample pairs of each copy are found in the shared skin BVH but summed per
    particle in a fixed order: a batched copy equals its single-copy run bitwise."""
    radius, depths = 6e-4, [3e-4, 5e-4]
    sv, sf = sphere_mesh(radius, 3)
    samples = hand_surface_samples(sv, sf, spacing=2e-4)

    def run(copies, which):
        model = build_slab(half_width=0.008, thickness=0.004, layers=2, spacing=0.002, copies=copies)
        state, control = model.state(), model.control()
        for c, d in enumerate(which):
            control.set_colliders(c, sphere_collider(radius, [0.001, 0.001, radius - d], subdivisions=3))
        SolverStatic(model, contact_margin=0.0, hand_samples=samples).solve(state, control)
        return model.skin_positions(state)

    batched = run(2, depths)
    for c, d in enumerate(depths):
        assert np.array_equal(run(1, [d])[0], batched[c])


def test_a_copy_moved_with_its_hand_presses_the_same_dent():
    """``copy_offsets`` moves a replica, rest and skull alike (the prior's events each sit at the
    origin that way); pressed by the same hand moved the same, with hand samples (their skin BVH
    spans every copy's box), it ends at the same displacement, in equilibrium. At head scale too:
    the contact gaps are formed from displacements (kernels/fem.py), so a copy 13 cm from the
    origin reaches 1e-6 N (measured: with gaps from float32 world positions it stopped at 2.1e-5 N
    after 200 Newton iterations, the copy at the origin converging in 18)."""
    radius, depth = 6e-4, 5e-4
    offsets = np.array([[0.0, 0.0, 0.0], [0.1, -0.06, 0.08]])
    sv, sf = sphere_mesh(radius, 3)
    samples = hand_surface_samples(sv, sf, spacing=2e-4)
    model = build_slab(half_width=0.008, thickness=0.004, layers=2, spacing=0.002, copies=2, copy_offsets=offsets)
    P0 = model.particles_per_copy
    assert np.allclose(model.particle_q_np[P0:] - model.particle_q_np[:P0], offsets[1], atol=1e-8)
    state, control = model.state(), model.control()
    for c in range(2):
        control.set_colliders(c, sphere_collider(radius, np.array([0.001, 0.001, radius - depth]) + offsets[c], subdivisions=3))
    report = SolverStatic(model, contact_margin=0.0, hand_samples=samples, force_tolerance=1e-6, max_iterations=200).solve(state, control)
    assert report.converged.all(), report.residual_max
    rest = model.particle_q_np.reshape(2, P0, 3)[:, : model.skin_vertex_count]
    moved = model.skin_positions(state) - rest
    assert moved[0].min() < -0.8 * depth  # the dent is there
    # each copy stops within the force tolerance on its own path: the same dent to 2e-4 of the depth
    assert np.abs(moved[1] - moved[0]).max() < 2e-4 * depth
    with pytest.raises(ValueError, match="copy_offsets"):
        build_slab(half_width=0.004, thickness=0.002, layers=1, spacing=0.002, copies=2, copy_offsets=np.zeros((3, 3)))


def test_hand_sample_friction_drags_the_skin_and_its_gradient_is_exact():
    """A finger pressed, then moved sideways by 0.3 mm: with friction the skin under it follows
    (sticking, up to the slip the tissue's shear lets through), without friction far less; the
    friction term's gradient matches finite differences of its energy."""
    moved = {}
    for mu in (0.0, 1.0):
        model, state, control, solver, report = _narrow_press(True, depth=4e-4, friction=mu)
        radius = 6e-4
        centre = np.array([0.001, 0.001, radius - 4e-4])
        before = model.skin_positions(state)[0].copy()
        for k in range(1, 4):
            shifted = sphere_collider(radius, centre + [1e-4 * k, 0.0, 0.0], subdivisions=3)
            control.set_colliders(0, shifted)
            report = solver.solve(state, control)
            assert report.converged[0], report.residual_max
        after = model.skin_positions(state)[0]
        under = np.linalg.norm(model.particle_q_np[: model.skin_vertex_count, :2] - [0.001, 0.001], axis=1) < 0.0015
        moved[mu] = float((after - before)[under, 0].mean())
    # frictionless: only the dent's flank is pushed along (45 µm measured); sticking: most of the move
    assert abs(moved[0.0]) < 1e-4 and 2e-4 < moved[1.0] < 3e-4, moved
    # the gradient of the friction energy (pairs, targets and lagged normal forces fixed)
    full = np.zeros((model.particle_count, 3))
    full[: model.skin_vertex_count] = model.skin_positions(state)[0] - model.particle_q_np[: model.skin_vertex_count]

    assert solver._pairs > 0 and solver._pair_arrays["normal_force"].numpy().max() > 0
    free = model.particle_inv_mass_np > 0
    v = np.random.default_rng(6).normal(size=full.shape) * free[:, None]
    fd, analytic = _directional_fd(solver, full, v, 2e-7, control)
    assert fd == pytest.approx(analytic, rel=5e-3)


def test_contact_sign_of_a_posed_hand_agrees_with_trimesh_to_the_query_distance():
    """The presses classify points against the hand by winding number (simulate_press's
    default): over points up to the 2 cm query distance around a palm posed by a prior event, the
    static solver's penalty acts exactly on those trimesh calls inside, among them the skin point
    that Warp's angle-weighted-normal sign called 17 mm inside (its static press stalled)."""
    import pathlib

    import trimesh

    from warpavatar.kernels import fem
    from warpavatar.sims.tissue import HandCollider

    data = np.load(pathlib.Path(__file__).parent / "data" / "palm_press_hand.npz")
    hand = HandCollider(data["vertices"], data["faces"], winding_number=True)
    mesh = trimesh.Trimesh(data["vertices"].astype(np.float64), data["faces"], process=False)
    rng = np.random.default_rng(0)
    lo, hi = mesh.bounds[0] - 0.02, mesh.bounds[1] + 0.02
    points = np.concatenate([data["misread_point"][None], rng.uniform(lo, hi, size=(4000, 3))]).astype(np.float32)
    distance = np.abs(trimesh.proximity.signed_distance(mesh, points))
    points = points[(distance > 1e-4) & (distance < 0.019)]  # clear of the surface, inside the query distance
    inside = mesh.contains(points)
    n = len(points)
    ones = wp.array(np.ones(n, np.float32), dtype=float)
    outputs = [wp.zeros(n, dtype=wp.float64), wp.zeros(n, dtype=wp.vec3), wp.zeros(n, dtype=wp.mat33), wp.zeros(n, dtype=float)]
    wp.launch(fem.contact_penalty, n,
              [wp.array(points, dtype=wp.vec3), wp.zeros(n, dtype=wp.vec3), ones, ones, wp.array(np.ones(n, np.int32), dtype=wp.int32),
               wp.zeros(n, dtype=wp.int32), wp.array(np.array([[hand.id]], dtype=np.uint64), dtype=wp.uint64, ndim=2),
               ones, 0.0, 1.0e-6, 0.02, 1, wp.vec3(0.0, 0.0, 0.0)], outputs)
    pushed = outputs[3].numpy() < 0
    assert inside.sum() > 50 and (~inside).sum() > 500 and not inside[0]
    assert not pushed[0]
    np.testing.assert_array_equal(pushed, inside)
