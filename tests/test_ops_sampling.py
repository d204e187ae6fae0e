"""Area-weighted surface sampling: densities against areas, positions on the surface, deformation and gradients."""

import numpy as np
import pytest
import torch
import trimesh

from warpavatar.ops.sampling import interpolate_surface, sample_surface, surface_normals_at, triangle_areas


def _two_triangles(device, dtype=torch.float64):
    # disjoint right triangles with legs 1 and √3: areas 0.5 and 1.5 (ratio 1:3)
    s = 3.0**0.5
    vertices = torch.tensor(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 1], [2 + s, 0, 1], [2, s, 1]], dtype=dtype, device=device
    )
    faces = torch.tensor([[0, 1, 2], [3, 4, 5]], device=device)
    return vertices, faces


def test_density_follows_area_ratio(device):
    vertices, faces = _two_triangles(device)
    n = 40000
    gen = torch.Generator(device=device).manual_seed(1)
    face_ids, bary = sample_surface(vertices, faces, n, generator=gen)
    assert face_ids.shape == (n,) and face_ids.dtype == torch.long and bary.shape == (n, 3)
    p = (face_ids == 1).double().mean().item()
    sigma = (0.75 * 0.25 / n) ** 0.5
    assert abs(p - 0.75) < 5 * sigma
    # uniform inside a triangle: P(w0 > 1/2) is the area of the corner sub-triangle = 1/4,
    # and each mean weight is 1/3
    frac = (bary[:, 0] > 0.5).double().mean().item()
    assert abs(frac - 0.25) < 5 * (0.25 * 0.75 / n) ** 0.5
    assert torch.allclose(bary.mean(0), torch.full((3,), 1 / 3, dtype=bary.dtype, device=device), atol=5 * (1 / 18 / n) ** 0.5)
    assert (bary >= 0).all() and torch.allclose(bary.sum(-1), torch.ones(n, dtype=bary.dtype, device=device))


def test_box_faces_sampled_by_area_and_points_on_surface(device):
    extents = np.array([0.1, 0.2, 0.3])
    box = trimesh.creation.box(extents=extents)
    vertices = torch.tensor(box.vertices, dtype=torch.float64, device=device)
    faces = torch.tensor(box.faces, device=device)
    n = 30000
    face_ids, bary = sample_surface(vertices, faces, n, generator=torch.Generator(device=device).manual_seed(2))
    points = interpolate_surface(vertices, faces, face_ids, bary).cpu().numpy()
    # every point on the box: one coordinate at ±half extent, the others inside
    scaled = np.abs(points) / (extents / 2)
    assert np.allclose(scaled.max(-1), 1.0, atol=1e-12) and (scaled <= 1 + 1e-12).all()
    # fraction per axis-aligned side pair ∝ its area (2 yz, 2 xz, 2 xy sides)
    axis = scaled.argmax(-1)
    side_area = np.array([extents[1] * extents[2], extents[0] * extents[2], extents[0] * extents[1]])
    expected = side_area / side_area.sum()
    observed = np.bincount(axis, minlength=3) / n
    assert np.all(np.abs(observed - expected) < 5 * np.sqrt(expected * (1 - expected) / n))


def test_samples_follow_deformation_and_batching(device):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    vertices = torch.tensor(mesh.vertices, dtype=torch.float64, device=device)
    faces = torch.tensor(mesh.faces, device=device)
    face_ids, bary = sample_surface(vertices, faces, 500)
    rest = interpolate_surface(vertices, faces, face_ids, bary)
    # points on the sphere mesh lie on their triangles' planes, inside the sphere
    normals = surface_normals_at(vertices, faces, face_ids)
    plane_d = (normals * vertices[faces[face_ids, 0]]).sum(-1)
    assert torch.allclose((normals * rest).sum(-1), plane_d, atol=1e-12)
    assert (rest.norm(dim=-1) <= 0.3 + 1e-12).all()
    # affine maps commute with barycentric interpolation: samples ride along
    A = torch.tensor([[1.2, 0.1, 0.0], [0.0, 0.9, 0.3], [0.2, 0.0, 1.1]], dtype=torch.float64, device=device)
    shift = torch.tensor([0.05, -0.1, 0.2], dtype=torch.float64, device=device)
    frames = torch.stack([vertices, vertices @ A.T + shift])
    moved = interpolate_surface(frames, faces, face_ids, bary)
    assert moved.shape == (2, 500, 3)
    assert torch.allclose(moved[0], rest)
    assert torch.allclose(moved[1], rest @ A.T + shift, atol=1e-12)
    # batched input samples by the first frame's areas, so the draw equals the unbatched one
    gen_a = torch.Generator(device=device).manual_seed(5)
    gen_b = torch.Generator(device=device).manual_seed(5)
    ids_a, bary_a = sample_surface(vertices, faces, 100, generator=gen_a)
    ids_b, bary_b = sample_surface(frames, faces, 100, generator=gen_b)
    assert torch.equal(ids_a, ids_b) and torch.equal(bary_a, bary_b)


def test_normals_match_trimesh(device):
    mesh = trimesh.creation.torus(major_radius=0.3, minor_radius=0.1, major_sections=12, minor_sections=8)
    vertices = torch.tensor(mesh.vertices, dtype=torch.float64, device=device)
    faces = torch.tensor(mesh.faces, device=device)
    face_ids = torch.arange(len(mesh.faces), device=device)
    assert np.allclose(surface_normals_at(vertices, faces, face_ids).cpu().numpy(), mesh.face_normals, atol=1e-10)
    assert np.allclose(triangle_areas(vertices, faces).cpu().numpy(), mesh.area_faces, atol=1e-12)


def test_gradients_flow_to_vertices(device):
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=0.3)
    vertices = torch.tensor(mesh.vertices, dtype=torch.float64, device=device)
    vertices = vertices + 0.01 * torch.randn_like(vertices)
    faces = torch.tensor(mesh.faces, device=device)
    face_ids, bary = sample_surface(vertices, faces, 64)
    x = vertices.clone().requires_grad_(True)
    # d Σ points / d v_i = Σ over samples of the weight that sample puts on vertex i
    interpolate_surface(x, faces, face_ids, bary).sum().backward()
    expected = torch.zeros(len(vertices), dtype=torch.float64, device=device)
    expected.index_add_(0, faces[face_ids].reshape(-1), bary.reshape(-1))
    assert torch.allclose(x.grad, expected[:, None].expand(-1, 3))
    frames = torch.stack([vertices, 1.1 * vertices]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v, w: interpolate_surface(v, faces, face_ids, w), (frames, bary.clone().requires_grad_(True)))
    assert torch.autograd.gradcheck(lambda v: surface_normals_at(v, faces, face_ids), (frames,))


def test_rejects_bad_inputs():
    vertices, faces = _two_triangles("cpu")
    with pytest.raises(ValueError, match="vertices"):
        sample_surface(vertices[:, :2], faces, 3)
    with pytest.raises(ValueError, match="faces"):
        sample_surface(vertices, faces.double(), 3)
    with pytest.raises(ValueError, match="count"):
        sample_surface(vertices, faces, -1)
    with pytest.raises(ValueError, match="area"):
        sample_surface(torch.zeros(6, 3), faces, 3)
    with pytest.raises(ValueError, match="bary"):
        interpolate_surface(vertices, faces, torch.zeros(4, dtype=torch.long), torch.zeros(3, 3))
    ids, bary = sample_surface(vertices, faces, 0)
    assert ids.shape == (0,) and bary.shape == (0, 3)
