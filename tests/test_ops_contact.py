import math

import numpy as np
import pytest
import torch
import trimesh

from warpavatar.ops.contact import contact_violation_loss, fingertip_contact_loss, interpenetration, region_nearest_vertices


def _reference_contact(hand, face, region, k, radius=None, weights=None):
    """Brute force: cdist + topk over the region, then the weighted mean of per-point means."""
    nb = face[:, region]  # [B, R, 3]
    sq = torch.cdist(hand, nb).square()  # [B, P, R]
    top = sq.topk(k, dim=-1, largest=False).values  # [B, P, k]
    keep = torch.ones_like(top) if radius is None else (top <= radius**2).to(top.dtype)
    per_point = (top * keep).sum(-1) / keep.sum(-1).clamp_min(1)
    w = torch.ones_like(per_point) if weights is None else weights.to(top.dtype)
    w = w * (keep.sum(-1) > 0)
    return (w * per_point).sum() / w.sum()


def _random_case(device, B=2, P=5, V=400, R=150, dtype=torch.float32):
    hand = (torch.rand(B, P, 3, dtype=dtype) * 0.1).to(device)
    face = (torch.rand(B, V, 3, dtype=dtype) * 0.1).to(device)
    region = torch.randperm(V)[:R].to(device)
    return hand, face, region


def test_region_knn_matches_topk(device):
    hand, face, region = _random_case(device)
    ids = region_nearest_vertices(hand, face, region, k=6)
    ref = region[torch.cdist(hand, face[:, region]).topk(6, dim=-1, largest=False).indices]
    assert ids.shape == (2, 5, 6) and ids.dtype == torch.long
    assert torch.equal(ids, ref)


def test_contact_loss_matches_reference(device):
    hand, face, region = _random_case(device)
    weights = torch.tensor([[1.0, 0.0, 2.0, 1.0, 0.5], [0.0, 1.0, 1.0, 3.0, 1.0]], device=device)
    for radius in (None, 0.03):
        got = fingertip_contact_loss(hand, face, region=region, k=4, radius=radius, weights=weights)
        ref = _reference_contact(hand, face, region, 4, radius, weights)
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-9)


def test_contact_loss_gradient_matches_finite_differences(device):
    hand, face, region = _random_case(device, B=1, P=3, V=60, R=30, dtype=torch.float64)
    hand.requires_grad_(True)
    face.requires_grad_(True)
    # random positions: the neighbour sets do not change within gradcheck's eps
    assert torch.autograd.gradcheck(
        lambda h, f: fingertip_contact_loss(h, f, region=region, k=3, radius=0.05), (hand, face), eps=1e-7, atol=1e-6
    )
    loss = fingertip_contact_loss(hand, face, region=region, k=3)
    loss.backward()
    # only region vertices can receive gradient
    outside = torch.ones(60, dtype=torch.bool, device=device)
    outside[region] = False
    assert torch.all(face.grad[0, outside] == 0)
    assert face.grad.abs().sum() > 0 and hand.grad.abs().sum() > 0


def test_weights_and_radius_switch_points_off(device):
    region = torch.arange(4, device=device)
    face = torch.tensor([[[0.0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]]], device=device)
    # point 0 close to the face, point 1 far away
    hand = torch.tensor([[[0.0, 0, 0.002], [0.5, 0, 0]]], device=device, requires_grad=True)
    near_only = fingertip_contact_loss(hand[:, :1], face, region=region, k=1)
    assert math.isclose(near_only.item(), 0.002**2, rel_tol=1e-5)
    # radius drops the far point entirely
    with_radius = fingertip_contact_loss(hand, face, region=region, k=1, radius=0.05)
    torch.testing.assert_close(with_radius, near_only)
    # a zero weight does the same
    w = torch.tensor([[1.0, 0.0]], device=device)
    torch.testing.assert_close(fingertip_contact_loss(hand, face, region=region, k=1, weights=w), near_only)
    # all points off: zero loss, zero (not missing) gradient
    off = fingertip_contact_loss(hand, face, region=region, k=1, weights=torch.zeros(1, 2, device=device))
    off.backward()
    assert off.item() == 0.0 and torch.all(hand.grad == 0)


def test_contact_loss_shape_errors():
    hand, face, region = _random_case("cpu")
    with pytest.raises(ValueError, match="hand_points"):
        fingertip_contact_loss(hand[0], face, region=region)
    with pytest.raises(ValueError, match="face_vertices"):
        fingertip_contact_loss(hand, face[:1], region=region)
    with pytest.raises(ValueError, match="k"):
        fingertip_contact_loss(hand, face, region=region[:3], k=4)
    with pytest.raises(ValueError, match="weights"):
        fingertip_contact_loss(hand, face, region=region, weights=torch.ones(2, 4))
    with pytest.raises(ValueError, match="region"):
        fingertip_contact_loss(hand, face, region=torch.tensor([0, 1, 2, 10_000]))


def test_contact_violation_loss():
    f = torch.tensor([0.5, -0.2, 0.0, -0.4], requires_grad=True)
    loss = contact_violation_loss(f)
    assert math.isclose(loss.item(), (0.2 + 0.4) / 4, rel_tol=1e-6)
    loss.backward()
    torch.testing.assert_close(f.grad, torch.tensor([0.0, -0.25, 0.0, -0.25]))


def test_contact_violation_loss_margin():
    # with a clearance m the loss is mean(max(0, m - f)): points closer than m to the surface
    # (0.5 here is not) count too, each pulled outward with slope -1/n
    f = torch.tensor([0.5, -0.2, 0.0, 0.05], requires_grad=True)
    loss = contact_violation_loss(f, margin=0.1)
    assert math.isclose(loss.item(), (0.3 + 0.1 + 0.05) / 4, rel_tol=1e-6)
    loss.backward()
    torch.testing.assert_close(f.grad, torch.tensor([0.0, -0.25, -0.25, -0.25]))
    with pytest.raises(ValueError, match="margin"):
        contact_violation_loss(f, margin=-0.1)


# ---------------------------------------------------------------------------------------------
# interpenetration: icospheres against the analytic sphere-sphere lens


def _sphere(radius, center, subdivisions=3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    m.apply_translation(center)
    return m


def _inscribed(mesh, center):
    # the polyhedron lies inside its circumsphere and contains the ball of this radius
    return float(np.abs(((mesh.triangles[:, 0] - center) * mesh.face_normals).sum(1)).min())


def _lens_volume(r1, r2, d):
    if d >= r1 + r2:
        return 0.0
    return math.pi * (r1 + r2 - d) ** 2 * (d * d + 2 * d * r2 - 3 * r2 * r2 + 2 * d * r1 + 6 * r1 * r2 - 3 * r1 * r1) / (12 * d)


def _t(m, device):
    return torch.tensor(m.vertices, dtype=torch.float32, device=device), torch.tensor(m.faces, device=device)


def test_interpenetration_of_overlapping_spheres(device):
    ra, rb, d = 0.10, 0.08, 0.12
    ca, cb = np.zeros(3), np.array([d, 0.0, 0.0])
    a, b = _sphere(ra, ca), _sphere(rb, cb)
    res = interpenetration(*_t(a, device), *_t(b, device), volume_samples=32768)
    ia, ib = _inscribed(a, ca), _inscribed(b, cb)

    # A's vertices inside B: surely inside within B's inscribed ball, surely outside beyond rb
    s = np.linalg.norm(a.vertices - cb, axis=1)
    assert (s < ib).sum() <= res.a_in_b_count <= (s < rb).sum()
    assert res.a_in_b_count > 50
    t = np.linalg.norm(b.vertices - ca, axis=1)
    assert (t < ia).sum() <= res.b_in_a_count <= (t < ra).sum()
    assert res.a_inside_b.shape == (len(a.vertices),) and int(res.a_inside_b.sum()) == res.a_in_b_count

    # depth of an inside vertex lies in [ib - s, rb - s]
    inside = res.a_inside_b.cpu().numpy()
    hi = (rb - s[inside]) * 1000
    lo = (ib - s[inside]) * 1000
    assert lo.max() - 1e-3 <= res.max_depth_mm <= hi.max() + 1e-3
    assert lo.mean() - 1e-3 <= res.mean_depth_mm <= hi.mean() + 1e-3

    # volume between the lenses of the inscribed and circumscribed spheres, and near the analytic
    v_out = _lens_volume(ra, rb, d)
    v_in = _lens_volume(ia, ib, d)
    assert 0.98 * v_in <= res.volume_m3 <= 1.02 * v_out
    assert abs(res.volume_m3 - v_out) / v_out < 0.05
    assert math.isclose(res.volume_cm3, res.volume_m3 * 1e6)


def test_interpenetration_of_disjoint_meshes_is_zero(device):
    a, b = _sphere(0.05, [0, 0, 0], 2), _sphere(0.05, [0.2, 0.0, 0.0], 2)
    res = interpenetration(*_t(a, device), *_t(b, device))
    assert res.a_in_b_count == 0 and res.b_in_a_count == 0
    assert res.max_depth_mm == 0.0 and res.mean_depth_mm == 0.0
    assert res.volume_m3 == 0.0 and res.volume_samples == 0
    # boxes overlap but the spheres do not (diagonal neighbours)
    c = _sphere(0.05, [0.08, 0.08, 0.08], 2)
    res = interpenetration(*_t(a, device), *_t(c, device), volume_samples=4096)
    assert res.a_in_b_count == 0 and res.volume_samples > 0 and res.volume_m3 == 0.0


def test_interpenetration_contained_mesh(device):
    # a small sphere fully inside a large one: every vertex inside, volume = the small sphere's
    big, small = _sphere(0.1, [0, 0, 0], 3), _sphere(0.03, [0.02, 0, 0], 3)
    res = interpenetration(*_t(small, device), *_t(big, device), volume_samples=32768)
    assert res.a_in_b_count == len(small.vertices) and res.b_in_a_count == 0
    s = np.linalg.norm(small.vertices, axis=1)
    assert (_inscribed(big, np.zeros(3)) - s.min()) * 1000 - 1e-3 <= res.max_depth_mm <= (0.1 - s.min()) * 1000 + 1e-3
    assert abs(res.volume_m3 - small.volume) / small.volume < 0.03
