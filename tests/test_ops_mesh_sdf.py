"""mesh_sdf / mesh_occupancy / MeshSequence against analytic shapes, brute-force references and
finite differences.

References are independent of Warp: analytic sphere and box SDFs, an all-pairs closest point
(trimesh.triangles.closest_point over every face) with a brute-force generalised winding number
(solid angles, numpy), and trimesh.proximity.signed_distance where its rtree dependency exists.
"""

import numpy as np
import pytest
import torch
import trimesh

from warpavatar.ops.mesh_sdf import MeshSequence, is_closed_surface, mesh_occupancy, mesh_sdf


# ---------------------------------------------------------------- references and helpers


def _tensors(mesh, device, dtype=torch.float32):
    vertices = torch.tensor(np.asarray(mesh.vertices), dtype=dtype, device=device)
    faces = torch.tensor(np.asarray(mesh.faces), dtype=torch.int64, device=device)
    return vertices, faces


def _brute_closest(vertices, faces, points):
    """Closest point on any face and its distance, all point-face pairs (float64 numpy)."""
    tris = vertices[faces]  # [F, 3, 3]
    n, f = len(points), len(tris)
    pairs = trimesh.triangles.closest_point(np.repeat(tris[None], n, 0).reshape(-1, 3, 3), np.repeat(points, f, 0))
    pairs = pairs.reshape(n, f, 3)
    dist = np.linalg.norm(pairs - points[:, None], axis=2)
    best = dist.argmin(1)
    return pairs[np.arange(n), best], dist[np.arange(n), best]


def _brute_winding(vertices, faces, points):
    """Generalised winding number Σ Ω_f / 4π (Van Oosterom–Strackee solid angles)."""
    a = vertices[faces[:, 0]][None] - points[:, None]
    b = vertices[faces[:, 1]][None] - points[:, None]
    c = vertices[faces[:, 2]][None] - points[:, None]
    la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
    det = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
    den = (
        la * lb * lc
        + np.einsum("nfi,nfi->nf", a, b) * lc
        + np.einsum("nfi,nfi->nf", a, c) * lb
        + np.einsum("nfi,nfi->nf", b, c) * la
    )
    return (2.0 * np.arctan2(det, den)).sum(1) / (4.0 * np.pi)


def _box_sdf(points, half):
    """Exact signed distance of an axis-aligned box centred at the origin, negative inside."""
    q = np.abs(points) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(1), 0.0)
    return outside + inside


def _torus(major_sections=24, minor_sections=12):
    return trimesh.creation.torus(0.1, 0.04, major_sections=major_sections, minor_sections=minor_sections)


def _random_points(rng, count, low, high):
    return rng.uniform(low, high, size=(count, 3))


# ---------------------------------------------------------------- (1) analytic sphere


def test_sphere_matches_analytic_within_polygon_error(device):
    radius = 0.1
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    vertices, faces = _tensors(mesh, device)
    # the faces lie inside the sphere; the deepest one (over its centroid) bounds the error
    sagitta = radius - np.linalg.norm(mesh.triangles_center, axis=1).min()
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(300, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = rng.uniform(0.01, 0.25, size=300)
    points = directions * radii[:, None]
    res = mesh_sdf(torch.tensor(points, dtype=torch.float32, device=device), vertices, faces)

    sdf = res.sdf.cpu().double().numpy()
    analytic = radii - radius
    # the polygonal sphere is contained in the true one: sdf >= |x| - r, by at most the sagitta
    assert np.all(sdf >= analytic - 1e-6)
    assert np.all(sdf <= analytic + sagitta + 1e-6)
    clear = np.abs(analytic) > sagitta
    assert clear.sum() > 250
    assert np.array_equal(np.sign(sdf[clear]), np.sign(analytic[clear]))
    normal = res.normal.cpu().double().numpy()
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-5)
    # the gradient points away from the centre both inside and outside
    assert np.all(np.einsum("ni,ni->n", normal, directions) > 0.9)
    assert res.sdf.shape == (300,) and res.face_id.dtype == torch.int64


# ---------------------------------------------------------------- (2) box, exact


@pytest.mark.parametrize("sign", ["winding", "normal"])
def test_box_exact_sdf_inside_and_outside(device, sign):
    half = np.array([0.1, 0.05, 0.03])
    mesh = trimesh.creation.box(extents=2 * half)
    vertices, faces = _tensors(mesh, device)
    rng = np.random.default_rng(2)
    points = _random_points(rng, 400, -2.0 * half, 2.0 * half)
    res = mesh_sdf(torch.tensor(points, dtype=torch.float32, device=device), vertices, faces, sign=sign)
    expected = _box_sdf(points, half)
    sdf = res.sdf.cpu().double().numpy()
    np.testing.assert_allclose(sdf, expected, atol=2e-6)
    assert (expected < 0).sum() > 20 and (expected > 0).sum() > 200
    assert np.array_equal(np.sign(sdf[np.abs(expected) > 1e-5]), np.sign(expected[np.abs(expected) > 1e-5]))
    # outside, the closest point of a box is the point clamped into it
    out = expected > 1e-5
    np.testing.assert_allclose(res.closest.cpu().numpy()[out], np.clip(points, -half, half)[out], atol=2e-6)


# ---------------------------------------------------------------- (3) non-convex mesh, brute force


def test_torus_matches_brute_force_closest_point_and_winding_sign(device):
    mesh = _torus()
    verts_np = np.asarray(mesh.vertices)
    vertices, faces = _tensors(mesh, device)
    rng = np.random.default_rng(3)
    points = _random_points(rng, 250, [-0.16, -0.16, -0.06], [0.16, 0.16, 0.06])
    res = mesh_sdf(torch.tensor(points, dtype=torch.float32, device=device), vertices, faces)

    closest_ref, dist_ref = _brute_closest(verts_np, np.asarray(mesh.faces), points)
    inside_ref = _brute_winding(verts_np, np.asarray(mesh.faces), points) > 0.5
    sdf = res.sdf.cpu().double().numpy()
    assert 30 < inside_ref.sum() < 220
    np.testing.assert_allclose(np.abs(sdf), dist_ref, atol=1e-5)
    assert np.array_equal(sdf < 0, inside_ref)
    np.testing.assert_allclose(res.closest.cpu().numpy(), closest_ref, atol=1e-5)
    # closest = Σ bary_i v_i of the reported face
    face_ids = res.face_id.cpu().numpy()
    rebuilt = np.einsum("ni,nij->nj", res.bary.cpu().double().numpy(), verts_np[np.asarray(mesh.faces)[face_ids]])
    np.testing.assert_allclose(rebuilt, closest_ref, atol=1e-5)


def test_torus_matches_trimesh_signed_distance(device):
    pytest.importorskip("rtree")  # trimesh's proximity queries need it
    mesh = _torus()
    vertices, faces = _tensors(mesh, device)
    rng = np.random.default_rng(4)
    points = _random_points(rng, 200, [-0.16, -0.16, -0.06], [0.16, 0.16, 0.06])
    res = mesh_sdf(torch.tensor(points, dtype=torch.float32, device=device), vertices, faces)
    trimesh_sdf = trimesh.proximity.signed_distance(mesh, points)  # positive INSIDE
    closest_ref, _, _ = trimesh.proximity.closest_point(mesh, points)
    sdf = res.sdf.cpu().double().numpy()
    np.testing.assert_allclose(sdf, -trimesh_sdf, atol=1e-5)
    np.testing.assert_allclose(res.closest.cpu().numpy(), closest_ref, atol=1e-5)


# ---------------------------------------------------------------- (4) mesh with a hole


def test_winding_sign_survives_a_small_hole(device):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    keep = np.ones(len(mesh.faces), dtype=bool)
    keep[[0, 1]] = False  # two neighbouring faces of the first icosahedron patch
    holed = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
    assert not holed.is_watertight
    vertices, faces = _tensors(holed, device)
    rng = np.random.default_rng(5)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = np.concatenate([rng.uniform(0.0, 0.06, 100), rng.uniform(0.14, 0.3, 100)])
    # include points straight through the hole, where a ray or normal test is most fragile
    hole_dir = mesh.triangles_center[[0, 1]].mean(0)
    hole_dir /= np.linalg.norm(hole_dir)
    through = hole_dir[None] * np.array([0.03, 0.06, 0.14, 0.2])[:, None]
    points = np.concatenate([directions * radii[:, None], through])
    expected_inside = np.linalg.norm(points, axis=1) < 0.1
    res = mesh_sdf(torch.tensor(points, dtype=torch.float32, device=device), vertices, faces, sign="winding")
    assert np.array_equal(res.sdf.cpu().numpy() < 0, expected_inside)


# ---------------------------------------------------------------- (5) gradients vs finite differences


def _smooth_points(points, vertices, faces, device, step=5e-4):
    """Keep points at least 5 mm off the surface whose sdf gradient turns by less than 0.1 a
    little way off along every axis. Smooth turning there is at most step / |sdf| = 0.1, while
    crossing the medial axis (where sdf has a kink, e.g. the bisector of two faces inside)
    flips it by the angle between the faces (0.3+ on these coarse meshes)."""
    p = torch.tensor(points, dtype=torch.float32, device=device)
    base_result = mesh_sdf(p, vertices, faces)
    base = base_result.normal
    keep = base_result.sdf.abs() > 5e-3
    for axis in range(3):
        for s in (-1.0, 1.0):
            shifted = p.clone()
            shifted[:, axis] += s * step
            keep &= (mesh_sdf(shifted, vertices, faces).normal - base).norm(dim=1) < 0.1
    return points[keep.cpu().numpy()]


def _perturbed_sphere(seed):
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    rng = np.random.default_rng(seed)
    verts = mesh.vertices * rng.uniform(0.9, 1.1, size=(len(mesh.vertices), 1))
    return trimesh.Trimesh(verts, mesh.faces, process=False)


def test_sdf_gradient_wrt_points_matches_finite_differences(device):
    mesh = _perturbed_sphere(6)
    vertices, faces = _tensors(mesh, device)
    rng = np.random.default_rng(7)
    candidates = _random_points(rng, 120, -0.16, 0.16)
    points = _smooth_points(candidates, vertices, faces, device)
    assert len(points) > 60
    p = torch.tensor(points, dtype=torch.float32, device=device, requires_grad=True)
    weights = torch.tensor(rng.uniform(0.5, 1.5, len(points)), dtype=torch.float32, device=device)
    (mesh_sdf(p, vertices, faces).sdf * weights).sum().backward()

    eps = 1e-4  # with sdf ~0.1 m in float32 (ulp ~7e-9) the central difference is good to ~1e-4
    fd = torch.zeros_like(p)
    for axis in range(3):
        plus, minus = p.detach().clone(), p.detach().clone()
        plus[:, axis] += eps
        minus[:, axis] -= eps
        fd[:, axis] = (mesh_sdf(plus, vertices, faces).sdf - mesh_sdf(minus, vertices, faces).sdf) / (2 * eps)
    torch.testing.assert_close(p.grad, fd * weights[:, None], atol=2e-3, rtol=0)


def test_sdf_gradient_wrt_vertices_matches_finite_differences(device):
    mesh = _perturbed_sphere(8)
    vertices, faces = _tensors(mesh, device, dtype=torch.float64)
    rng = np.random.default_rng(9)
    points = _smooth_points(_random_points(rng, 80, -0.16, 0.16), vertices, faces, device)
    assert len(points) > 30
    p = torch.tensor(points, dtype=torch.float32, device=device)
    weights = torch.tensor(rng.uniform(0.5, 1.5, len(points)), dtype=torch.float64, device=device)

    def loss(v):
        return (mesh_sdf(p, v, faces).sdf.double() * weights).sum()

    v = vertices.clone().requires_grad_(True)
    loss(v).backward()
    assert v.grad.dtype == torch.float64
    # every vertex coordinate that some closest face touches, plus a few untouched ones
    touched = np.unique(np.asarray(mesh.faces)[mesh_sdf(p, vertices, faces).face_id.cpu().numpy()])
    check = list(touched[:14]) + [i for i in range(len(mesh.vertices)) if i not in set(touched)][:3]
    eps = 1e-4
    for index in check:
        for axis in range(3):
            plus, minus = vertices.clone(), vertices.clone()
            plus[index, axis] += eps
            minus[index, axis] -= eps
            fd = (loss(plus) - loss(minus)).item() / (2 * eps)
            assert abs(v.grad[index, axis].item() - fd) < 5e-3, (index, axis, v.grad[index, axis].item(), fd)
    assert v.grad[torch.tensor(touched, device=device)].abs().sum() > 0.1


# ---------------------------------------------------------------- (6) frames and refit


def _frames(mesh, device):
    base = torch.tensor(np.asarray(mesh.vertices), dtype=torch.float32, device=device)
    scales = torch.tensor([1.0, 0.7, 1.3], device=device)[:, None, None]
    shifts = torch.tensor([[0.0, 0.0, 0.0], [0.05, -0.02, 0.01], [-0.03, 0.04, -0.05]], device=device)[:, None]
    return base[None] * scales + shifts


def test_batched_frames_equal_per_frame_calls(device):
    mesh = _torus(16, 8)
    faces = torch.tensor(mesh.faces, device=device)
    vertices = _frames(mesh, device).requires_grad_(True)
    points = ((torch.rand(3, 60, 3, device=device) - 0.5) * 0.35).requires_grad_(True)
    res = mesh_sdf(points, vertices, faces)
    assert res.sdf.shape == (3, 60) and res.closest.shape == (3, 60, 3) and res.face_id.shape == (3, 60)
    res.sdf.sum().backward()
    for b in range(3):
        pb = points[b].detach().clone().requires_grad_(True)
        vb = vertices[b].detach().clone().requires_grad_(True)
        single = mesh_sdf(pb, vb, faces)
        single.sdf.sum().backward()
        torch.testing.assert_close(res.sdf[b], single.sdf, atol=1e-7, rtol=0)
        torch.testing.assert_close(res.closest[b], single.closest, atol=1e-7, rtol=0)
        torch.testing.assert_close(res.normal[b], single.normal, atol=1e-6, rtol=0)
        assert torch.equal(res.face_id[b], single.face_id)
        torch.testing.assert_close(points.grad[b], pb.grad, atol=1e-6, rtol=0)
        torch.testing.assert_close(vertices.grad[b], vb.grad, atol=1e-6, rtol=0)


def test_shared_mesh_broadcasts_over_frames_and_sums_vertex_gradients(device):
    mesh = _torus(16, 8)
    vertices, faces = _tensors(mesh, device)
    vertices.requires_grad_(True)
    points = (torch.rand(2, 40, 3, device=device) - 0.5) * 0.35
    res = mesh_sdf(points, vertices, faces)
    res.sdf.sum().backward()
    total = torch.zeros_like(vertices)
    for b in range(2):
        v = vertices.detach().clone().requires_grad_(True)
        single = mesh_sdf(points[b], v, faces)
        torch.testing.assert_close(res.sdf[b], single.sdf, atol=1e-7, rtol=0)
        single.sdf.sum().backward()
        total += v.grad
    torch.testing.assert_close(vertices.grad, total, atol=1e-6, rtol=0)


def test_refit_matches_fresh_build_and_keeps_mesh_ids(device):
    mesh = _torus(16, 8)
    faces = torch.tensor(mesh.faces, device=device)
    frames = _frames(mesh, device)
    seq = MeshSequence(frames, faces)
    ids_before = seq.ids.numpy().tolist()
    meshes_before = list(seq.meshes)

    # deform non-rigidly (a twist plus noise) so a stale BVH would give wrong answers
    moved = frames.clone()
    angle = 3.0 * moved[..., 2:3]
    moved[..., 0:1], moved[..., 1:2] = (
        frames[..., 0:1] * torch.cos(angle) - frames[..., 1:2] * torch.sin(angle),
        frames[..., 0:1] * torch.sin(angle) + frames[..., 1:2] * torch.cos(angle),
    )
    moved = moved * 1.2 + 0.002 * torch.randn_like(moved)
    seq.update(moved)
    assert seq.ids.numpy().tolist() == ids_before
    assert all(a is b for a, b in zip(seq.meshes, meshes_before))  # refitted, not rebuilt

    points = (torch.rand(3, 80, 3, device=device) - 0.5) * 0.4
    refit = mesh_sdf(points, moved, faces, meshes=seq)
    fresh = mesh_sdf(points, moved, faces)
    torch.testing.assert_close(refit.sdf, fresh.sdf, atol=1e-7, rtol=0)
    torch.testing.assert_close(refit.closest, fresh.closest, atol=1e-7, rtol=0)

    # a stale sequence handed to mesh_sdf is refitted to the given vertices
    stale = MeshSequence(frames, faces)
    torch.testing.assert_close(mesh_sdf(points, moved, faces, meshes=stale).sdf, fresh.sdf, atol=1e-7, rtol=0)
    assert stale.holds(moved)

    # a different vertex count rebuilds
    other = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    seq.update(torch.tensor(other.vertices, dtype=torch.float32, device=device), torch.tensor(other.faces, device=device))
    assert seq.vertex_count == len(other.vertices) and seq.frame_count == 1
    assert seq.meshes[0] is not meshes_before[0]


# ---------------------------------------------------------------- (7) occupancy


def test_occupancy_range_surface_value_and_gradient(device):
    mesh = _perturbed_sphere(10)
    vertices, faces = _tensors(mesh, device)
    rng = np.random.default_rng(11)
    # points on the surface: random barycentric combinations on random faces
    tri = mesh.triangles[rng.integers(0, len(mesh.faces), 50)]
    w = rng.dirichlet(np.ones(3), size=50)
    surface = np.einsum("ni,nij->nj", w, tri)
    surface_t = torch.tensor(surface, dtype=torch.float32, device=device)
    occ = mesh_occupancy(surface_t, vertices, faces, tau=1e-3)
    torch.testing.assert_close(occ, torch.full_like(occ, 0.5), atol=1e-3, rtol=0)
    # on the surface the offset to the closest point is noise: the normal is the face's
    on_surface = mesh_sdf(surface_t, vertices, faces)
    face_normals = np.asarray(mesh.face_normals)[on_surface.face_id.cpu().numpy()]
    np.testing.assert_allclose(on_surface.normal.cpu().numpy(), face_normals, atol=1e-5)

    near = _smooth_points(_random_points(rng, 100, -0.13, 0.13), vertices, faces, device)
    p = torch.tensor(near, dtype=torch.float32, device=device, requires_grad=True)
    tau = 0.02
    occ = mesh_occupancy(p, vertices, faces, tau=tau)
    assert torch.all((occ > 0) & (occ < 1))
    sdf = mesh_sdf(p.detach(), vertices, faces).sdf
    assert torch.equal(occ.detach() > 0.5, sdf < 0)
    occ.sum().backward()
    eps = 1e-4
    fd = torch.zeros_like(p)
    for axis in range(3):
        plus, minus = p.detach().clone(), p.detach().clone()
        plus[:, axis] += eps
        minus[:, axis] -= eps
        fd[:, axis] = (mesh_occupancy(plus, vertices, faces, tau=tau) - mesh_occupancy(minus, vertices, faces, tau=tau)) / (2 * eps)
    torch.testing.assert_close(p.grad, fd, atol=2e-2, rtol=0)  # |grad| up to 1/(4 tau) = 12.5
    assert p.grad.norm(dim=1).max() > 1.0


# ---------------------------------------------------------------- argument checks


def test_bad_shapes_name_the_argument(device):
    mesh = trimesh.creation.icosphere(subdivisions=0)
    vertices, faces = _tensors(mesh, device)
    points = torch.zeros(4, 3, device=device)
    with pytest.raises(ValueError, match="points"):
        mesh_sdf(torch.zeros(4, 2, device=device), vertices, faces)
    with pytest.raises(ValueError, match="vertices"):
        mesh_sdf(points, vertices[:, :2], faces)
    with pytest.raises(ValueError, match="faces"):
        mesh_sdf(points, vertices, faces[:, :2])
    with pytest.raises(ValueError, match="vertices"):
        mesh_sdf(torch.zeros(2, 4, 3, device=device), vertices[None].expand(3, -1, -1), faces)
    with pytest.raises(ValueError, match="points"):
        mesh_sdf(points, vertices[None].expand(2, -1, -1), faces)
    with pytest.raises(ValueError, match="sign"):
        mesh_sdf(points, vertices, faces, sign="parity")
    with pytest.raises(ValueError, match="faces"):
        mesh_sdf(points, vertices, faces + 100)
    with pytest.raises(ValueError, match="tau"):
        mesh_occupancy(points, vertices, faces, tau=0.0)


def test_points_beyond_max_distance_are_far_outside_with_zero_gradient(device):
    half = np.array([0.1, 0.05, 0.03])
    vertices, faces = _tensors(trimesh.creation.box(extents=2 * half), device)
    vertices.requires_grad_(True)
    points = torch.tensor([[0.3, 0.0, 0.0], [0.12, 0.0, 0.0], [0.0, 0.0, 0.0]], device=device, requires_grad=True)
    res = mesh_sdf(points, vertices, faces, max_distance=0.025)
    # only the middle point (2 cm off the +x face) has a face within 2.5 cm; the centre (3 cm
    # deep) is reported as +max_distance, the documented truncation
    torch.testing.assert_close(res.sdf, torch.tensor([0.025, 0.02, 0.025], device=device), atol=1e-6, rtol=0)
    assert res.face_id.tolist()[0] == -1 and res.face_id.tolist()[2] == -1 and res.face_id.tolist()[1] >= 0
    res.sdf.sum().backward()
    torch.testing.assert_close(points.grad, torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0]], device=device))
    # the middle point's closest point is (0.1, 0, 0) on the +x face: the face's vertices move it
    assert vertices.grad[:, 0].sum().item() == pytest.approx(-1.0, abs=1e-5)


def test_closed_surface_check_agrees_with_trimesh():
    from warpavatar.models.procedural_head import build_procedural_head

    head = build_procedural_head()
    faces = head.faces.long()
    flipped = faces.clone()
    flipped[7] = flipped[7].flip(0)
    sphere = trimesh.creation.icosphere(subdivisions=1)
    for f, verts in ((faces, head.v_template), (faces[1:], head.v_template), (flipped, head.v_template),
                     (torch.as_tensor(sphere.faces), torch.as_tensor(sphere.vertices))):
        mesh = trimesh.Trimesh(verts.numpy(), f.numpy(), process=False)
        assert is_closed_surface(f) == (mesh.is_watertight and mesh.is_winding_consistent)
        assert is_closed_surface(f.numpy()) == is_closed_surface(f)  # arrays too
    assert is_closed_surface(faces)
