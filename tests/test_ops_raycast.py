"""Ray-cast renderer and pinhole camera against analytic shapes, trimesh and finite differences."""

import json

import numpy as np
import pytest
import torch
import trimesh

from warpavatar.camera import PinholeCamera, stack_cameras
from warpavatar.ops.raycast import BVHCache, render


def _sphere(radius=0.5, subdivisions=3, device="cpu", dtype=torch.float64):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return (
        mesh,
        torch.tensor(mesh.vertices, dtype=dtype, device=device),
        torch.tensor(mesh.faces, dtype=torch.long, device=device),
    )


def _camera(eye=(0.11, -0.07, 2.0), target=(0.0, 0.0, 0.0), width=32, height=24, fx=40.0, device="cpu"):
    # slightly off-axis so that no ray runs exactly along a mesh edge of the symmetric test shapes
    return PinholeCamera.look_at(eye, target, width=width, height=height, fx=fx, fy=fx * 1.05, cx=width / 2 + 0.3, cy=height / 2 - 0.2).to(device)


def _pixel_grid(cam):
    rows, cols = np.meshgrid(np.arange(cam.height), np.arange(cam.width), indexing="ij")
    return rows, cols


# ---- camera ---------------------------------------------------------------------------------


def test_look_at_frame_and_projection():
    cam = PinholeCamera.look_at((0.3, 0.2, 1.5), (0.0, 0.1, 0.0), width=40, height=30, fx=50.0)
    R = cam.R
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=R.dtype), atol=1e-12)
    assert torch.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    pix, depth = cam.project(torch.tensor([0.0, 0.1, 0.0], dtype=torch.float64))
    assert torch.allclose(pix, torch.tensor([20.0, 15.0], dtype=torch.float64), atol=1e-9)
    assert depth.item() == pytest.approx(float(np.linalg.norm([0.3, 0.1, 1.5])), rel=1e-12)
    # world up (+y) appears towards the top of the image (smaller row), world +x to the right
    up_pix, _ = cam.project(torch.tensor([0.0, 0.3, 0.0], dtype=torch.float64))
    right_pix, _ = cam.project(torch.tensor([0.2, 0.1, 0.0], dtype=torch.float64))
    assert up_pix[1] < 15.0 and right_pix[0] > 20.0
    assert torch.allclose(cam.center(), torch.tensor([0.3, 0.2, 1.5], dtype=torch.float64), atol=1e-12)


def test_camera_dict_round_trip_and_intrinsics():
    cam = _camera()
    data = json.loads(json.dumps(cam.to_dict()))
    back = PinholeCamera.from_dict(data)
    assert (back.width, back.height, back.fx, back.fy, back.cx, back.cy) == (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    assert torch.allclose(back.R, cam.R) and torch.allclose(back.t, cam.t)
    K = cam.intrinsics_matrix()
    x = torch.tensor([[0.1, -0.2, 0.05]], dtype=torch.float64)
    homog = (K @ cam.world_to_camera(x).T).T
    pix, _ = cam.project(x)
    assert torch.allclose(homog[:, :2] / homog[:, 2:], pix, atol=1e-10)
    with pytest.raises(ValueError, match="missing"):
        PinholeCamera.from_dict({"fx": 1.0})
    with pytest.raises(ValueError, match="R"):
        PinholeCamera(fx=1, fy=1, cx=0, cy=0, width=4, height=4, R=torch.eye(2), t=torch.zeros(3))


def test_resized_camera_keeps_the_view():
    """A point lands at the same fraction of the image at any size (the continuous pixel frame:
    image corners at 0 and width), and the pose is unchanged."""
    cam = PinholeCamera.look_at((0.3, 0.2, 1.5), (0.0, 0.1, 0.0), width=40, height=30, fx=50.0)
    big = cam.resized(256)
    assert (big.width, big.height) == (256, 192) and torch.equal(big.R, cam.R) and torch.equal(big.t, cam.t)
    x = torch.tensor([[0.05, 0.12, 0.02], [-0.1, 0.0, 0.1]], dtype=torch.float64)
    (p, d), (q, e) = cam.project(x), big.project(x)
    assert torch.allclose(q / torch.tensor([256.0, 192.0], dtype=q.dtype), p / torch.tensor([40.0, 30.0], dtype=p.dtype), atol=1e-12)
    assert torch.allclose(d, e) and cam.resized(40) is cam


def test_rays_pass_through_pixel_centres():
    cam = _camera()
    origins, directions = cam.rays()
    assert origins.shape == (cam.height * cam.width, 3)
    assert torch.allclose(directions.norm(dim=-1), torch.ones(len(directions), dtype=directions.dtype))
    pix, depth = cam.project(origins + 1.7 * directions)
    rows, cols = _pixel_grid(cam)
    expected = torch.tensor(np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], -1), dtype=pix.dtype)
    assert torch.allclose(pix, expected, atol=1e-9)
    assert (depth > 0).all()
    _, dirs_z1 = cam.rays(normalize=False)
    assert torch.allclose(cam.world_to_camera(origins + dirs_z1)[:, 2], torch.ones(len(dirs_z1), dtype=dirs_z1.dtype))


def test_stack_cameras_checks_sizes():
    a, b = _camera(), _camera(eye=(0, 0, 3))
    intr, R, t = stack_cameras([a, b])
    assert intr.shape == (2, 4) and R.shape == (2, 3, 3) and t.shape == (2, 3)
    with pytest.raises(ValueError, match="image size"):
        stack_cameras([a, _camera(width=10)])


# ---- renderer -------------------------------------------------------------------------------


def _ray_sphere_depth(cam, radius):
    """Analytic z-depth of the ray through each pixel centre against a sphere at the origin."""
    origins, dirs = cam.rays(normalize=False)  # camera z of dirs is 1, so t is the z-depth
    o, d = origins.numpy(), dirs.numpy()
    a = (d * d).sum(-1)
    b = 2 * (o * d).sum(-1)
    c = (o * o).sum(-1) - radius**2
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    hit = disc > 0
    return hit.reshape(cam.height, cam.width), t.reshape(cam.height, cam.width), o, d


def test_sphere_depth_and_normals_match_analytic(device):
    radius = 0.5
    mesh, v, f = _sphere(radius, device=device)
    cam = _camera(device=device)
    out = render([(v.unsqueeze(0), f)], [cam])
    assert out.depth.shape == (1, cam.height, cam.width) and out.mask.dtype == torch.bool
    hit, t, o, d = _ray_sphere_depth(cam.to("cpu"), radius)
    mask = out.mask[0].cpu().numpy()
    # the inscribed polygon lies inside the sphere: every mesh hit is a sphere hit
    assert not (mask & ~hit).any()
    assert mask.sum() > 100
    # polygonal error: how far the faces sag inside the sphere
    sag = radius - np.abs(np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center)).min()
    # away from the silhouette (incidence cosine > 0.5) the depth error is at most sag / cos
    x = o + t[..., None].reshape(-1, 1) * d
    n_exact = x / radius
    cos_inc = -(n_exact * d).sum(-1) / np.linalg.norm(d, axis=-1)
    inner = hit.ravel() & (cos_inc > 0.5)
    assert mask.ravel()[inner].all()
    depth = out.depth[0].cpu().numpy().ravel()
    err = depth[inner] - t.ravel()[inner]
    assert (err >= -1e-6).all() and (err <= sag / 0.5 + 1e-6).all()
    assert (depth[~mask.ravel()] == 0).all()
    # face normals vs the sphere normal: within the angular size of a face
    max_angle = max(
        np.arccos(np.clip((mesh.face_normals * mesh.vertices[mesh.faces[:, k]] / radius).sum(-1), -1, 1)).max() for k in range(3)
    )
    normal = out.normal[0].cpu().numpy().reshape(-1, 3)[inner]
    assert np.allclose(np.linalg.norm(normal, axis=-1), 1.0)
    assert ((normal * n_exact[inner]).sum(-1) >= np.cos(max_angle) - 1e-6).all()
    assert (out.label[0].cpu().numpy() == np.where(mask, 0, -1)).all()
    # reversed winding: the same pixels, and the normals still face the camera
    flipped = render([(v.unsqueeze(0), f[:, [0, 2, 1]])], [cam])
    assert torch.equal(flipped.mask, out.mask)
    assert torch.allclose(flipped.normal, out.normal, atol=1e-9)
    assert torch.allclose(flipped.depth, out.depth, atol=1e-9)


def _nonconvex_mesh():
    # a torus tilted towards the camera: the hole and the self-occlusion make it non-convex
    torus = trimesh.creation.torus(major_radius=0.4, minor_radius=0.15, major_sections=24, minor_sections=12)
    rot = trimesh.transformations.rotation_matrix(0.9, [1, 0.2, 0])
    torus.apply_transform(rot)
    return torus


def test_matches_trimesh_ray_intersector(device):
    torus = _nonconvex_mesh()
    v = torch.tensor(torus.vertices, dtype=torch.float64, device=device)
    f = torch.tensor(torus.faces, dtype=torch.long, device=device)
    cam = _camera(eye=(0.13, 0.31, 1.6), width=32, height=24, fx=30.0, device=device)
    out = render([(v[None], f)], cam)
    origins, dirs = cam.to("cpu").rays()
    intersector = trimesh.ray.ray_triangle.RayMeshIntersector(torus)
    tri, ray, loc = intersector.intersects_id(origins.numpy(), dirs.numpy(), multiple_hits=False, return_locations=True)
    ref_face = np.full(len(origins), -1)
    ref_face[ray] = tri
    ref_depth = np.zeros(len(origins))
    ref_depth[ray] = cam.to("cpu").world_to_camera(torch.tensor(loc))[:, 2].numpy()
    ref_bary = np.ones((len(origins), 3))
    ref_bary[ray] = trimesh.triangles.points_to_barycentric(torus.triangles[tri], loc)

    face = out.face_id[0].cpu().numpy().ravel()
    bary = out.bary[0].cpu().numpy().reshape(-1, 3)
    # ambiguous pixels: the ray passes (nearly) through a triangle edge in either answer
    grazing = (ref_bary.min(-1) < 1e-3) | ((face >= 0) & (bary.min(-1) < 1e-3))
    assert grazing.sum() <= 0.02 * len(face)
    assert ((face >= 0) == (ref_face >= 0))[~grazing].all()
    assert (face == ref_face)[~grazing].all()
    both = (face >= 0) & (ref_face >= 0) & ~grazing
    assert both.sum() > 100
    assert np.allclose(out.depth[0].cpu().numpy().ravel()[both], ref_depth[both], atol=1e-6)
    assert np.allclose(bary[both], ref_bary[both], atol=1e-5)
    # the torus hides parts of itself: some rays pass through it twice
    _, ray_all = intersector.intersects_id(origins.numpy(), dirs.numpy(), multiple_hits=True)[:2]
    assert np.bincount(ray_all).max() >= 3


def _box_hit(o, d, lo, hi):
    """Slab test: entry t of rays o + t d into the box [lo, hi] (nan where missed)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    t_near = np.minimum(t1, t2).max(-1)
    t_far = np.maximum(t1, t2).min(-1)
    return np.where((t_far >= t_near) & (t_far > 0), t_near, np.nan)


def test_two_meshes_labels_and_occlusion(device):
    radius = 0.5
    _, sv, sf = _sphere(radius, device=device)
    box = trimesh.creation.box(extents=(0.3, 0.3, 0.3))
    box.apply_translation((0.05, 0.0, 0.65))
    bv = torch.tensor(box.vertices, dtype=torch.float64, device=device)
    bf = torch.tensor(box.faces, dtype=torch.long, device=device)
    front = _camera(eye=(0.11, -0.07, 2.0), device=device)
    back = _camera(eye=(-0.05, 0.09, -2.0), device=device)
    B = 2
    meshes = [(bv.expand(B, -1, -1), bf), (sv.expand(B, -1, -1), sf)]
    out = render(meshes, [front, back])
    swapped = render(meshes[::-1], [front, back])
    # mesh order must not matter beyond the label numbering
    assert torch.equal(swapped.label, torch.where(out.label >= 0, 1 - out.label, out.label))
    assert torch.allclose(swapped.depth, out.depth)

    origins, dirs = front.to("cpu").rays(normalize=False)
    o, d = origins.numpy(), dirs.numpy()
    t_box = _box_hit(o, d, box.bounds[0], box.bounds[1])
    sphere_hit, t_sphere, _, _ = _ray_sphere_depth(front.to("cpu"), radius)
    label = out.label[0].cpu().numpy().ravel()
    depth = out.depth[0].cpu().numpy().ravel()
    box_px = np.isfinite(t_box)
    # stay one pixel away from the box outline (edge rays are ambiguous)
    box_img = box_px.reshape(front.height, front.width)
    interior = box_img.copy()
    for shift in [(0, 1), (0, -1), (1, 0), (-1, 0)]:
        interior &= np.roll(box_img, shift, axis=(0, 1))
    interior = interior.ravel()
    assert interior.sum() > 10
    assert (label[interior] == 0).all()
    assert np.allclose(depth[interior], t_box[interior], atol=1e-6)
    # in front: the box occludes the sphere where they overlap; the sphere shows elsewhere
    sphere_only = sphere_hit.ravel() & ~box_px
    assert (label[~sphere_hit.ravel() & ~box_px] == -1).all()
    assert (label[sphere_only] != 0).all()
    assert (label == 1).sum() > 50
    # from behind, the sphere hides the whole box
    assert (out.label[1] == 0).sum() == 0 and (out.label[1] == 1).sum() > 50


def test_attributes_interpolate_hit_points_and_project_to_pixel_centres(device):
    _, v, f = _sphere(0.5, subdivisions=2, device=device)
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    box.apply_translation((0.2, 0.1, 0.6))
    bv = torch.tensor(box.vertices, dtype=torch.float64, device=device)
    bf = torch.tensor(box.faces, dtype=torch.long, device=device)
    cams = [_camera(device=device), _camera(eye=(0.5, 0.3, 1.7), device=device)]
    # frame 1 moves the sphere: attributes given per frame must follow
    sv = torch.stack([v, v + torch.tensor([0.03, -0.02, 0.0], dtype=v.dtype, device=device)])
    out = render([(sv, f), (bv, bf)], cams, attributes=[sv, bv])
    assert out.attributes.shape == (2, cams[0].height, cams[0].width, 3)
    for b, cam in enumerate(cams):
        mask = out.mask[b]
        origins, dirs = cam.rays(normalize=False)  # z-depth is the ray parameter
        expected = origins + out.depth[b].reshape(-1, 1) * dirs
        assert torch.allclose(out.attributes[b][mask], expected.reshape(cam.height, cam.width, 3)[mask], atol=1e-9)
        assert torch.allclose(out.points[b][mask], expected.reshape(cam.height, cam.width, 3)[mask], atol=1e-9)
        assert (out.attributes[b][~mask] == 0).all()
        # (6) projecting the hit points gives back the pixel centres and the depth
        pix, z = cam.project(out.points[b][mask])
        rows, cols = torch.nonzero(mask, as_tuple=True)
        assert torch.allclose(pix, torch.stack([cols + 0.5, rows + 0.5], -1).to(pix.dtype), atol=1e-9)
        assert torch.allclose(z, out.depth[b][mask], atol=1e-12)
    # a mesh without attributes contributes zeros; the others still interpolate
    partial = render([(sv, f), (bv, bf)], cams, attributes=[None, bv[:, :1].expand(-1, 2) * 0 + 1.0])
    assert partial.attributes.shape[-1] == 2
    assert torch.equal(partial.attributes[..., 0] != 0, partial.label == 1)
    assert torch.allclose(partial.attributes[partial.label == 1], torch.ones(1, dtype=torch.float64, device=partial.attributes.device))
    with pytest.raises(ValueError, match="attributes"):
        render([(sv, f)], cams, attributes=[torch.zeros(7, 3)])


def test_depth_and_attribute_gradients_match_finite_differences(device):
    _, v, f = _sphere(0.5, subdivisions=1, device=device)
    v = v + 0.02 * torch.randn(v.shape, dtype=v.dtype, device=device)  # break symmetry
    cam = _camera(width=16, height=12, fx=20.0, device=device)
    colours = torch.rand(v.shape[0], 2, dtype=torch.float64, device=device)
    ref = render([(v[None], f)], [cam])
    # pixels well inside their triangle keep that triangle under the finite-difference steps
    inside = ref.mask[0] & (ref.bary[0].min(-1).values > 0.05)
    assert inside.sum() > 20

    def fn(vertices, attr):
        out = render([(vertices[None], f)], [cam], attributes=[attr])
        assert torch.equal(out.face_id[0][inside], ref.face_id[0][inside])
        return torch.cat([out.depth[0][inside], out.attributes[0][inside].reshape(-1), out.normal[0][inside].reshape(-1)])

    assert torch.autograd.gradcheck(
        fn, (v.clone().requires_grad_(True), colours.clone().requires_grad_(True)), eps=1e-6, atol=1e-6, rtol=1e-4
    )


def test_float32_depth_gradient_against_central_differences(device):
    # the common training setting: float32 vertices, gradient of a weighted depth sum
    _, v, f = _sphere(0.5, subdivisions=1, device=device, dtype=torch.float32)
    cam = _camera(width=16, height=12, fx=20.0, device=device)
    ref = render([(v[None], f)], [cam])
    inside = ref.mask[0] & (ref.bary[0].min(-1).values > 0.1)
    weights = torch.rand(inside.shape, device=device)
    x = v.clone().requires_grad_(True)
    loss = (render([(x[None], f)], [cam]).depth[0][inside] * weights[inside]).sum()
    (grad,) = torch.autograd.grad(loss, x)
    # finite differences along a random direction of all vertices (float32: a large step)
    direction = torch.randn_like(v)
    h = 1e-3

    def value(vertices):
        out = render([(vertices[None], f)], [cam])
        assert torch.equal(out.face_id[0][inside], ref.face_id[0][inside])
        return (out.depth[0][inside].double() * weights[inside].double()).sum()

    fd = (value(v + h * direction) - value(v - h * direction)) / (2 * h)
    assert (grad * direction).sum().item() == pytest.approx(fd.item(), rel=2e-2, abs=1e-3)
    # vertices of triangles no interior pixel sees get no gradient
    seen = torch.zeros(v.shape[0], dtype=torch.bool, device=device)
    seen[f[ref.face_id[0][inside]].reshape(-1)] = True
    assert (grad[~seen] == 0).all() and (grad[seen].abs().sum(-1) > 0).all()


def test_bvh_cache_refits_moved_vertices(device):
    _, v, f = _sphere(0.5, subdivisions=2, device=device)
    cache = BVHCache()
    cam = _camera(device=device)
    first = render([(v[None], f)], [cam], cache=cache)
    assert len(cache) == 1
    shift = torch.tensor([0.0, 0.0, 0.2], dtype=v.dtype, device=device)  # towards the camera (its z axis ≈ −world z)
    moved = render([(v[None] + shift, f)], [cam], cache=cache)
    assert len(cache) == 1  # refitted, not rebuilt
    # a rebuilt BVH from a fresh cache gives the same answer as the refitted one
    fresh = render([(v[None] + shift, f)], [cam], cache=BVHCache())
    assert torch.equal(moved.face_id, fresh.face_id)
    assert torch.allclose(moved.depth, fresh.depth)
    assert moved.mask.sum() > first.mask.sum()
    both = first.mask & moved.mask
    assert (moved.depth[both] < first.depth[both]).all()
    # a cache smaller than frames x meshes evicts during the call and must still be right
    tiny = BVHCache(max_entries=1)
    frames = torch.stack([v, v + shift])
    meshes = [(frames, f), (frames * 0.5, f)]
    small = render(meshes, [cam, cam], cache=tiny)
    assert len(tiny) == 1
    big = render(meshes, [cam, cam], cache=BVHCache())
    assert torch.equal(small.label, big.label) and torch.equal(small.face_id, big.face_id)


def test_render_rejects_bad_inputs():
    _, v, f = _sphere(0.5, subdivisions=1)
    cam = _camera()
    with pytest.raises(ValueError, match="vertices"):
        render([(v[:, :2], f)], [cam])
    with pytest.raises(ValueError, match="faces"):
        render([(v, f[:, :2])], [cam])
    with pytest.raises(ValueError, match="cameras"):
        render([(v.expand(3, -1, -1), f)], [cam, cam])
    with pytest.raises(ValueError, match="list"):
        render((v, f), [cam])
    with pytest.raises(ValueError, match="max_depth"):
        render([(v, f)], [cam], max_depth=0.0)
    # max_depth cuts hits beyond it
    assert not render([(v, f)], [cam], max_depth=1.0).mask.any()
