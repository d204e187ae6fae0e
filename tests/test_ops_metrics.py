import math

import numpy as np
import pytest
import torch
import trimesh

from warpavatar.ops.metrics import closest_points_on_mesh, mesh_metrics, nearest_points


def _t(m, device):
    return torch.tensor(m.vertices, dtype=torch.float32, device=device), torch.tensor(m.faces, device=device)


def _sphere(radius, center=(0.0, 0.0, 0.0), subdivisions=4):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    m.apply_translation(center)
    return m


def _gen(device, seed=0):
    return torch.Generator(device=device).manual_seed(seed)


def test_nearest_points_match_brute_force(device):
    q = torch.rand(1500, 3, device=device)
    p = torch.rand(2000, 3, device=device)
    idx, dist = nearest_points(q, p)
    d = torch.cdist(q.double(), p.double())
    ref = d.argmin(1)
    torch.testing.assert_close(dist.double(), d.min(1).values, atol=1e-6, rtol=0)
    # identical indices except at (unlikely) float32 near-ties
    assert (idx == ref).float().mean() > 0.999


def test_nearest_points_far_queries_use_the_fallback(device):
    # a tight cluster and queries far outside every grid round: the brute-force path answers
    p = torch.randn(500, 3, device=device) * 0.001
    q = torch.randn(200, 3, device=device) + torch.tensor([5.0, 0.0, 0.0], device=device)
    idx, dist = nearest_points(q, p)
    d = torch.cdist(q.double(), p.double())
    # from 5 m away the cluster's candidates differ by ~1e-6 m, float32's resolution there, so
    # compare the chosen point's true distance with the true minimum rather than the indices
    chosen = d.gather(1, idx[:, None]).squeeze(1)
    torch.testing.assert_close(chosen, d.min(1).values, atol=2e-6, rtol=0)
    torch.testing.assert_close(dist.double(), d.min(1).values, atol=1e-5, rtol=0)


def test_closest_points_match_trimesh(device):
    mesh = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    pts = np.random.default_rng(0).uniform(-0.3, 0.3, size=(300, 3))
    dist, face, closest = closest_points_on_mesh(torch.tensor(pts, dtype=torch.float32, device=device), *_t(mesh, device))
    ref_closest, ref_dist, _ = trimesh.proximity.closest_point(mesh, pts)
    np.testing.assert_allclose(dist.cpu().numpy(), ref_dist, atol=1e-6)
    np.testing.assert_allclose(closest.cpu().numpy(), ref_closest, atol=1e-5)
    assert face.min() >= 0 and face.max() < len(mesh.faces)
    # a BVH built once for many queries (rigid_icp's) answers the same; another surface's is refused
    from warpavatar.interop import WarpMesh

    verts, faces = _t(mesh, device)
    bvh = WarpMesh(verts, faces, support_winding_number=False)
    again = closest_points_on_mesh(torch.tensor(pts, dtype=torch.float32, device=device), verts, faces, mesh=bvh)
    assert torch.equal(again[0], dist) and torch.equal(again[1], face) and torch.equal(again[2], closest)
    with pytest.raises(ValueError, match="mesh: expected the BVH"):
        closest_points_on_mesh(torch.tensor(pts, dtype=torch.float32, device=device), verts[:-1], faces, mesh=bvh)


@pytest.mark.parametrize("mode", ["surface", "points"])
def test_identical_meshes(device, mode):
    m = _sphere(0.1)
    out = mesh_metrics(*_t(m, device), *_t(m, device), samples=20_000, distance=mode, generator=_gen(device))
    # surface: exact up to float32; points: the sample-spacing bias, ≈ 0.5·√(area / samples)
    spacing_mm = 1000 * math.sqrt(m.area / 20_000)
    tol = 1e-3 if mode == "surface" else 0.8 * spacing_mm
    assert out["chamfer_mm"] < tol
    assert out["fscore@5"] == 100.0 and out["fscore@10"] == 100.0
    assert out["normal_consistency"] > 99.9
    assert out["samples_pred"] == out["samples_gt"] == 20_000


def test_concentric_spheres(device):
    pred, gt = _sphere(0.1), _sphere(0.103)
    out = mesh_metrics(*_t(pred, device), *_t(gt, device), samples=20_000, thresholds_mm=(2.0, 5.0), generator=_gen(device))
    # similar polyhedra 3 mm apart: every distance is 3 mm × (face-plane distance / radius)
    assert out["chamfer_mm"] == pytest.approx(3.0, abs=0.05)
    assert out["chamfer_pred_to_gt_mm"] == pytest.approx(3.0, abs=0.05)
    assert out["chamfer_gt_to_pred_mm"] == pytest.approx(3.0, abs=0.05)
    assert out["fscore@5"] == 100.0 and out["fscore@2"] == 0.0
    assert out["precision@5"] == 100.0 and out["recall@2"] == 0.0


def _shifted_fraction(r, s, tau):
    """Area fraction of a sphere (radius r) within tau of the same sphere shifted by s.

    A point at polar cosine t (uniform in [-1, 1] by area) lies at distance
    |√(r² + 2rst + s²) − r| from the shifted sphere."""
    t_lo = ((r - tau) ** 2 - r * r - s * s) / (2 * r * s)
    t_hi = ((r + tau) ** 2 - r * r - s * s) / (2 * r * s)
    return (min(1.0, t_hi) - max(-1.0, t_lo)) / 2.0


def test_shifted_sphere_against_analytic_fractions(device):
    r, s = 0.1, 0.008
    pred, gt = _sphere(r, (s, 0.0, 0.0), 5), _sphere(r, (0.0, 0.0, 0.0), 5)
    out = mesh_metrics(*_t(pred, device), *_t(gt, device), samples=20_000, generator=_gen(device))
    for t in (5.0, 10.0):
        expected = 100.0 * _shifted_fraction(r, s, t / 1000)
        assert out[f"precision@{t:g}"] == pytest.approx(expected, abs=2.0)
        assert out[f"recall@{t:g}"] == pytest.approx(expected, abs=2.0)
    assert out["fscore@5"] < out["fscore@10"]
    # mean distance E|√(r² + 2rst + s²) − r| over t uniform, by quadrature
    tt = np.linspace(-1, 1, 200_001)
    mean_mm = 1000 * np.abs(np.sqrt(r * r + 2 * r * s * tt + s * s) - r).mean()
    assert out["chamfer_mm"] == pytest.approx(mean_mm, rel=0.03)


def test_normal_consistency_drops_for_a_perturbed_mesh(device):
    gt = _sphere(0.1, subdivisions=3)
    noisy = gt.copy()
    noisy.vertices = noisy.vertices + np.random.default_rng(0).normal(scale=0.004, size=noisy.vertices.shape)
    same = mesh_metrics(*_t(gt, device), *_t(gt, device), samples=5000, generator=_gen(device))
    bad = mesh_metrics(*_t(noisy, device), *_t(gt, device), samples=5000, generator=_gen(device))
    assert same["normal_consistency"] > 99.9
    assert bad["normal_consistency"] < 97.0
    assert bad["chamfer_mm"] > 1.0


def test_region_restricts_the_evaluation(device):
    gt = _sphere(0.1, subdivisions=4)
    # pred equals gt on the +x cap and is pushed 20 mm inwards elsewhere
    pred = gt.copy()
    v = pred.vertices.copy()
    off_cap = v[:, 0] < 0.03
    v[off_cap] *= 0.8
    pred.vertices = v
    region = torch.tensor(gt.vertices[:, 0] > 0.06, device=device)
    full = mesh_metrics(*_t(pred, device), *_t(gt, device), samples=20_000, generator=_gen(device))
    cap = mesh_metrics(*_t(pred, device), *_t(gt, device), samples=20_000, region_gt=region, generator=_gen(device))
    assert full["chamfer_mm"] > 5.0
    assert cap["chamfer_mm"] < 0.05 and cap["fscore@5"] == 100.0
    # gt samples kept ≈ area share of the region's faces
    faces_in = region.cpu().numpy()[gt.faces].any(1)
    share = gt.area_faces[faces_in].sum() / gt.area
    assert cap["samples_gt"] == pytest.approx(20_000 * share, rel=0.1)
    # ids give the same as the mask
    ids = torch.nonzero(region)[:, 0]
    cap_ids = mesh_metrics(*_t(pred, device), *_t(gt, device), samples=20_000, region_gt=ids, generator=_gen(device))
    assert cap_ids == cap


def test_metrics_errors():
    m = _sphere(0.1, subdivisions=1)
    v, f = _t(m, "cpu")
    with pytest.raises(ValueError, match="pred_vertices"):
        mesh_metrics(v[:, :2], f, v, f)
    with pytest.raises(ValueError, match="gt_faces"):
        mesh_metrics(v, f, v, f[:, :2])
    with pytest.raises(ValueError, match="distance"):
        mesh_metrics(v, f, v, f, distance="nope")
    with pytest.raises(ValueError, match="region_gt"):
        mesh_metrics(v, f, v, f, region_gt=torch.ones(3, dtype=torch.bool))


def test_rigid_icp_undoes_a_known_motion_and_ignores_what_the_mask_leaves_out():
    from scipy.spatial.transform import Rotation

    from warpavatar.models.procedural_head import build_procedural_head
    from warpavatar.ops.metrics import rigid_icp

    head = build_procedural_head()
    v, f = head.v_template.double(), head.faces.long()
    R0 = Rotation.from_rotvec(np.radians([2.0, -3.0, 1.5])).as_matrix()
    t0 = np.array([0.008, -0.012, 0.015])
    moved = torch.as_tensor(v.numpy() @ R0.T + t0)
    R, t, info = rigid_icp(moved, v, f)
    # the inverse motion: R R0 = I, R t0 + t = 0
    assert np.abs(R @ R0 - np.eye(3)).max() < 1e-4 and np.abs(R @ t0 + t).max() < 1e-5, info
    assert info["rms_mm"] < 0.05 < info["rms_before_mm"]
    # a bump on the back of the head, outside the mask, leaves the alignment alone
    bumped = moved.clone()
    back = v[:, 2] < float(v[:, 2].quantile(0.2))
    bumped[back] += torch.tensor([0.0, 0.0, -0.02], dtype=torch.float64)
    front_faces = ~back[f].any(1)
    Rm, tm, _ = rigid_icp(bumped, v, f, face_mask=front_faces)
    assert np.abs(Rm @ R0 - np.eye(3)).max() < 1e-3 and np.abs(Rm @ t0 + tm).max() < 1e-4
