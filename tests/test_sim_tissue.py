"""XPBD soft-tissue simulator (warpavatar.sims.tissue / solver) on coarse spherical 'heads'.

References are independent of the simulator: trimesh volumes and an analytic shell, face-adjacency
counts of the tet mesh, exact point-in-convex-polytope depth for the finger, single-copy runs for
the batched model, and rigid-motion invariance of elasticity.
"""

import numpy as np
import pytest
import trimesh
import warp as wp

from warpavatar.sims.skin_surface import SkinSurface, face_vertex_rings
from warpavatar.sims.solver import SolverXPBD, simulate_press
from warpavatar.sims.tissue import HandCollider, build_tissue_model

wp.config.quiet = True

R_HEAD = 0.09
THICK = 0.01
R_FINGER = 0.008


@pytest.fixture(scope="module")
def head():
    return trimesh.creation.icosphere(subdivisions=3, radius=R_HEAD)


@pytest.fixture(scope="module")
def small_head():
    return trimesh.creation.icosphere(subdivisions=2, radius=R_HEAD)


@pytest.fixture(scope="module")
def finger():
    return trimesh.creation.icosphere(subdivisions=2, radius=R_FINGER)


@pytest.fixture(scope="module")
def model(head):
    return build_tissue_model(head.vertices, head.faces, thickness=THICK, layers=2)


def finger_at(head_mesh, finger_mesh, vertex, depth):
    """Finger vertices [Vh, 3] touching skin vertex ``vertex`` and pushed ``depth`` m inward
    along its normal (negative depth: hovering above), and the contact point."""
    p = head_mesh.vertices[vertex]
    n = head_mesh.vertex_normals[vertex]
    return finger_mesh.vertices + p + n * (R_FINGER - depth), p


def press_frames(head_mesh, finger_mesh, presses):
    """Hand frames [2, copies, Vh, 3] of one press per copy: hovering 2 mm above skin vertex v,
    then ``depth`` m in, for each (v, depth) of ``presses``."""
    frames = [[finger_at(head_mesh, finger_mesh, v, -0.002)[0], finger_at(head_mesh, finger_mesh, v, depth)[0]] for v, depth in presses]
    return np.asarray(frames).transpose(1, 0, 2, 3)


def convex_depth(points, mesh):
    """How deep [m] each point lies inside a convex mesh (0 outside): min over face planes."""
    n = mesh.face_normals
    d = np.einsum("ij,ij->i", n, mesh.vertices[mesh.faces[:, 0]])
    return np.maximum(0.0, (d[None, :] - points @ n.T).min(1))


# -- geometry ------------------------------------------------------------------------------


def test_layout_and_volumes(head, model):
    m = model
    V = len(head.vertices)
    assert m.tet_count == 3 * 2 * len(head.faces)
    assert m.particle_count == 3 * V
    q = m.particle_q_np
    np.testing.assert_allclose(q[:V], head.vertices, atol=1e-7)  # skin particle i is skin vertex i
    skull = q[2 * V :]
    np.testing.assert_allclose(np.linalg.norm(q[:V] - skull, axis=1), THICK, rtol=1e-5)
    assert np.all(m.particle_inv_mass_np[2 * V :] == 0) and np.all(m.particle_inv_mass_np[: 2 * V] > 0)

    vol = m.tet_volumes(m.state())
    assert np.all(vol > 0)
    np.testing.assert_allclose(vol, m.tet_rest_volume_np, rtol=1e-4)
    inner = trimesh.Trimesh(skull, head.faces, process=False)
    np.testing.assert_allclose(vol.sum(), head.volume - inner.volume, rtol=1e-4)
    analytic = 4.0 / 3.0 * np.pi * (R_HEAD**3 - (R_HEAD - THICK) ** 3)
    np.testing.assert_allclose(vol.sum(), analytic, rtol=0.03)
    np.testing.assert_allclose(m.particle_mass_np.sum(), 1000.0 * vol.sum(), rtol=1e-4)


def test_tets_conform(head, model):
    # a consistent prism split: every triangle is shared by exactly two tets except the skin and
    # skull triangles (one tet each)
    t = model.tet_indices_np
    tris = np.sort(np.concatenate([t[:, [0, 1, 2]], t[:, [0, 1, 3]], t[:, [0, 2, 3]], t[:, [1, 2, 3]]]), axis=1)
    _, counts = np.unique(tris, axis=0, return_counts=True)
    assert counts.max() == 2
    assert (counts == 1).sum() == 2 * len(head.faces)


def test_colors_share_no_free_particle(model):
    t = model.tet_indices_np
    free = model.particle_inv_mass_np > 0
    for start, end in model.tet_color_ranges:
        ids = t[start:end].reshape(-1)
        ids = ids[free[ids]]
        assert len(np.unique(ids)) == len(ids)


def test_per_vertex_thickness_and_shapes(small_head):
    V = len(small_head.vertices)
    thick = np.linspace(0.005, 0.015, V)
    m = build_tissue_model(small_head.vertices, small_head.faces, thickness=thick, layers=3)
    q = m.particle_q_np
    np.testing.assert_allclose(np.linalg.norm(q[:V] - q[3 * V :], axis=1), thick, rtol=1e-5)
    assert np.all(m.tet_volumes(m.state()) > 0)
    with pytest.raises(ValueError, match="thickness"):
        build_tissue_model(small_head.vertices, small_head.faces, thickness=np.ones(V + 1) * 0.01)
    with pytest.raises(ValueError, match="skin_faces"):
        build_tissue_model(small_head.vertices, small_head.faces[:, :2])


# -- dynamics --------------------------------------------------------------------------------


def test_rest_stays_at_rest(model):
    s = model.state()
    solver = SolverXPBD(model, iterations=5, damping=10.0)
    for _ in range(60):
        solver.step(s, s, None, 0.01)
    assert np.abs(s.particle_q.numpy() - model.particle_q_np).max() < 1e-6


@pytest.fixture(scope="module")
def press(head, finger, model):
    """Approach, press 8 mm at skin vertex 0, then withdraw (quasi-static). With friction: on
    this coarse skin (11 mm edges) a frictionless 8 mm finger tip pressing one vertex lets it
    slip sideways around the tip, path-dependently."""
    hover, p = finger_at(head, finger, 0, -0.002)
    pressed, _ = finger_at(head, finger, 0, 0.008)
    state = model.state()
    disp = simulate_press(model, [hover, pressed], finger.faces, substeps=8, iterations=10, dt=0.01, friction=0.5, state=state)
    pressed_q = state.particle_q.numpy().copy()
    volume = model.copy_volumes(state)[0]
    away, _ = finger_at(head, finger, 0, -0.02)
    back = simulate_press(model, [pressed, away], finger.faces, substeps=8, iterations=10, dt=0.01, friction=0.5, state=state)
    return dict(disp=disp[-1], q=pressed_q, volume=volume, back=back[-1], contact=p, pressed=pressed)


def test_press_no_penetration(press, finger, model):
    V = model.skin_vertex_count
    pressed_finger = trimesh.Trimesh(press["pressed"], finger.faces, process=False)
    depth = convex_depth(press["q"][: 2 * V], pressed_finger)  # skin and intermediate particles
    assert depth.max() <= 5e-4


def test_press_displacement_is_local(press, head):
    mag = np.linalg.norm(press["disp"], axis=1)
    dist = np.linalg.norm(head.vertices - press["contact"], axis=1)
    assert mag.max() > 0.007  # the touched vertex follows the finger ~8 mm in
    assert dist[np.argmax(mag)] < 0.01
    assert mag[dist > 0.04].max() < 5e-4
    # neighbours (one edge, ~11 mm, away) go down too: the finger pushes the triangles between
    # them and the touched vertex (hand-sample contact), and the tissue couples them; less than
    # the touched vertex, which sits under the finger tip
    ring = (dist > 0.005) & (dist < 0.015)
    assert ring.sum() == 5
    assert mag[ring].min() > 1e-3 and mag[ring].max() < mag.max()


def _finger_cut_depth(skin_points, skin_faces, finger_vertices, finger_faces):
    """Deepest point of the finger's surface inside the deformed skin [m] (trimesh, dense samples)."""
    f = trimesh.Trimesh(finger_vertices, finger_faces, process=False)
    pts = np.concatenate([f.vertices, trimesh.sample.sample_surface_even(f, 3000, seed=0)[0]])
    skin = trimesh.Trimesh(skin_points, skin_faces, process=False)
    return max(0.0, float(trimesh.proximity.signed_distance(skin, pts).max()))  # trimesh: positive inside


def test_finger_does_not_cut_the_skin(press, head, finger, model):
    V = model.skin_vertex_count
    assert _finger_cut_depth(press["q"][:V], head.faces, press["pressed"], finger.faces) <= 5e-4
    # the check has teeth: with skin vertices alone colliding, the 8 mm finger sinks between the
    # 11 mm skin triangles
    hover, _ = finger_at(head, finger, 0, -0.002)
    state = model.state()
    simulate_press(model, [hover, press["pressed"]], finger.faces, substeps=8, iterations=10, dt=0.01, friction=0.5,
                   state=state, hand_sample_spacing=None)
    assert _finger_cut_depth(state.particle_q.numpy()[:V], head.faces, press["pressed"], finger.faces) > 1e-3


def test_press_preserves_volume(press, model):
    rest = model.copy_volumes(model.state())[0]
    assert abs(press["volume"] / rest - 1.0) < 0.01


def test_press_recovers_after_withdraw(press):
    assert np.linalg.norm(press["back"], axis=1).max() < 2e-4


def test_press_converged_in_iterations(press, head, finger, model):
    hover, _ = finger_at(head, finger, 0, -0.002)
    pressed, _ = finger_at(head, finger, 0, 0.008)
    disp2 = simulate_press(model, [hover, pressed], finger.faces, substeps=8, iterations=20, dt=0.01, friction=0.5)[-1]
    peak = np.linalg.norm(press["disp"], axis=1).max()
    assert np.linalg.norm(disp2 - press["disp"], axis=1).max() < 0.1 * peak


def test_long_run_finite_with_friction(small_head, finger):
    m = build_tissue_model(small_head.vertices, small_head.faces, thickness=THICK, layers=2)
    solver = SolverXPBD(m, iterations=3, damping=5.0, friction=0.5)
    control = m.control()
    base, _ = finger_at(small_head, finger, 3, 0.0)
    hand = HandCollider(base, finger.faces)
    control.set_colliders(0, hand)
    s = m.state()
    tangent = np.cross(small_head.vertex_normals[3], [0.0, 0.0, 1.0])
    tangent /= np.linalg.norm(tangent)
    dt = 0.005
    for i in range(1000):
        # press in and rub sideways, 0–8 mm deep
        phase = 2 * np.pi * i / 200
        offset = -small_head.vertex_normals[3] * 0.004 * (1 - np.cos(phase)) + tangent * 0.005 * np.sin(phase)
        hand.update(base + offset, dt)
        solver.step(s, s, control, dt)
    q = s.particle_q.numpy()
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(s.particle_qd.numpy()))
    assert np.abs(q - m.particle_q_np).max() < 0.02
    assert np.all(m.tet_volumes(s) > 0)


def test_friction_drags_skin(small_head, finger):
    # a finger pressed in and slid sideways 3 mm drags the touched skin along with friction;
    # without friction the finger slides over it (the vertex even slips backwards around the tip)
    m = build_tissue_model(small_head.vertices, small_head.faces, thickness=THICK, layers=2)
    n = small_head.vertex_normals[0]
    tangent = np.cross(n, [0.0, 1.0, 0.0])
    tangent /= np.linalg.norm(tangent)
    pressed, _ = finger_at(small_head, finger, 0, 0.004)
    hover, _ = finger_at(small_head, finger, 0, -0.002)
    frames = [hover, pressed, pressed + tangent * 0.003]
    slide = {}
    for mu in (0.0, 1.0):
        d = simulate_press(m, frames, finger.faces, substeps=6, iterations=8, dt=0.01, friction=mu, settle_steps=20)
        slide[mu] = float((d[2, 0] - d[1, 0]) @ tangent)
    assert slide[1.0] > 0.001
    assert slide[1.0] - slide[0.0] > 0.001


def test_rigid_head_motion_is_followed(small_head):
    # elasticity is invariant under rigid motion: moving the skull rigidly carries the free
    # particles to the rigidly moved rest positions
    m = build_tissue_model(small_head.vertices, small_head.faces, thickness=THICK, layers=2)
    angle = 0.05
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1.0]])
    trans = np.array([0.002, -0.001, 0.003])
    control = m.control()
    control.set_head_transform(0, rot, trans)
    s = m.state()
    solver = SolverXPBD(m, iterations=10, damping=100.0)
    for _ in range(60):
        solver.step(s, s, control, 0.01)
    expected = m.particle_q_np @ rot.T + trans
    assert np.abs(s.particle_q.numpy() - expected).max() < 2e-4


def test_kinematic_targets_override(small_head):
    m = build_tissue_model(small_head.vertices, small_head.faces, thickness=THICK, layers=1)
    control = m.control()
    targets = m.particle_q_np.copy()
    skull = m.particle_inv_mass_np == 0
    targets[skull] += np.array([0.0, 0.0, 0.001], dtype=np.float32)
    control.kinematic_targets = wp.array(targets, dtype=wp.vec3)
    s = m.state()
    SolverXPBD(m, iterations=2).step(s, s, control, 0.01)
    np.testing.assert_allclose(s.particle_q.numpy()[skull], targets[skull], atol=1e-7)


def test_batched_copies_match_single_runs(small_head, finger):
    presses = [(0, 0.008), (10, 0.004), (50, 0.006)]
    frames = press_frames(small_head, finger, presses)
    kw = dict(substeps=5, iterations=5, dt=0.01, settle_steps=10, settle_tolerance=0.0)
    mb = build_tissue_model(small_head.vertices, small_head.faces, thickness=THICK, layers=2, copies=3)
    batched = simulate_press(mb, frames, finger.faces, **kw)
    assert batched.shape == (2, 3, len(small_head.vertices), 3)
    ms = build_tissue_model(small_head.vertices, small_head.faces, thickness=THICK, layers=2)
    for c in range(3):
        single = simulate_press(ms, frames[:, c], finger.faces, **kw)
        assert np.linalg.norm(single[-1], axis=1).max() > 0.003
        # bitwise: the shared BVH's shifted copies only find a near triangle, the closest one is
        # chosen again in unshifted coordinates (see pbd._closest_face_in_ring)
        assert np.array_equal(batched[:, c], single), f"copy {c}: max diff {np.abs(batched[:, c] - single).max():.3g} m"
    # and a rerun is bitwise identical (integer atomics only)
    again = simulate_press(mb, frames, finger.faces, **kw)
    assert np.array_equal(again, batched)


def test_batched_copies_comparison_catches_overlapping_copies(small_head, finger, monkeypatch):
    # the check above must fail when batching is broken: with the copies' skins laid on top of
    # each other in the shared BVH (spacing 0), a copy's hand finds the other copies' skin
    presses = [(0, 0.008), (10, 0.004)]
    frames = press_frames(small_head, finger, presses)
    kw = dict(substeps=5, iterations=5, dt=0.01, settle_steps=10, settle_tolerance=0.0)
    build = SkinSurface.__init__

    def overlapping(self, model, samples, query_distance):
        build(self, model, samples, query_distance)
        self.spacing = 0.0
        self.refresh(model.particle_q)

    monkeypatch.setattr(SkinSurface, "__init__", overlapping)
    mb = build_tissue_model(small_head.vertices, small_head.faces, thickness=THICK, layers=2, copies=2)
    broken = simulate_press(mb, frames, finger.faces, **kw)
    monkeypatch.setattr(SkinSurface, "__init__", build)
    ms = build_tissue_model(small_head.vertices, small_head.faces, thickness=THICK, layers=2)
    single = simulate_press(ms, frames[:, 1], finger.faces, **kw)
    # copy 1's hand now also pushes copy 0's skin (and the reverse): 0.3 mm here, not rounding
    assert np.abs(broken[:, 0] - simulate_press(ms, frames[:, 0], finger.faces, **kw)).max() > 1e-4
    assert not np.array_equal(broken[:, 1], single)


def test_face_vertex_rings_match_brute_force(small_head):
    faces = np.asarray(small_head.faces)
    start, ring = face_vertex_rings(faces)
    for f in range(len(faces)):
        expected = [g for g in range(len(faces)) if set(faces[g]) & set(faces[f])]
        assert ring[start[f] : start[f + 1]].tolist() == expected


def test_color_launches_match_single_launch(small_head, finger):
    # the GPU schedule (one launch per colour) equals the CPU one (all colours in one serial
    # launch) bitwise, because tets of one colour never touch the same free particle
    m = build_tissue_model(small_head.vertices, small_head.faces, thickness=THICK, layers=2)
    results = []
    for color_launches in (False, True):
        solver = SolverXPBD(m, iterations=4, color_launches=color_launches)
        control = m.control()
        pressed, _ = finger_at(small_head, finger, 7, 0.005)
        control.set_colliders(0, HandCollider(pressed, finger.faces))
        s = m.state()
        for _ in range(5):
            solver.step(s, s, control, 0.01)
        results.append(s.particle_q.numpy())
    assert len(SolverXPBD(m, color_launches=True).tet_ranges) == len(m.tet_color_ranges) > 1
    assert np.abs(results[0] - m.particle_q_np).max() > 1e-3
    assert np.array_equal(results[0], results[1])


def test_two_way_press_on_each_device(device, small_head, finger):
    # the hand-sample contact on `device` (the int64 fixed-point atomics and the shared shifted
    # skin BVH are what differ between the CPU and CUDA paths): the finger stays out of the
    # deformed skin, a rerun is bitwise identical, and the result equals the CPU's up to the
    # float rounding of the two devices' arithmetic (fused multiply-adds on CUDA)
    presses = [(0, 0.008), (50, 0.006)]
    frames = press_frames(small_head, finger, presses)
    kw = dict(substeps=5, iterations=5, dt=0.01, settle_steps=10, settle_tolerance=0.0)

    def run(dev):
        m = build_tissue_model(small_head.vertices, small_head.faces, thickness=THICK, layers=2, copies=2, device=dev)
        return simulate_press(m, frames, finger.faces, **kw)

    result = run(device)
    assert np.array_equal(run(device), result)
    V = len(small_head.vertices)
    for c in range(2):
        assert np.linalg.norm(result[-1, c], axis=1).max() > 0.003
        skin = small_head.vertices + result[-1, c]
        assert _finger_cut_depth(skin, small_head.faces, frames[-1, c], finger.faces) <= 5e-4
    np.testing.assert_allclose(result, run("cpu"), atol=1e-5)
    assert result.shape == (2, 2, V, 3)
