"""The procedural MANO-layout hand: mesh validity, layout, skinning, limits, self-intersection."""

import copy
import time

import numpy as np
import pytest
import torch
import trimesh

from warpavatar.models.procedural_hand import MANO_JOINT_NAMES, buried_vertex_fraction, build_procedural_hand, extended_pose, fist_pose, sample_hand_pose, vertex_normals

MANO_PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
FIRST_JOINT = {"thumb": 13, "index": 1, "middle": 4, "ring": 10, "pinky": 7}
TIP_ORDER = ["thumb", "index", "middle", "ring", "pinky"]


@pytest.fixture(scope="module")
def right():
    return build_procedural_hand(side="right")


@pytest.fixture(scope="module")
def left():
    return build_procedural_hand(side="left")


def _pose(model, **components):
    """A zero pose with some components set: name 'j<joint>_<x|y|z>' -> radians."""
    p = torch.zeros(1, 48)
    for key, value in components.items():
        j, axis = key[1:].split("_")
        p[0, 3 * int(j) + "xyz".index(axis)] = value
    return p


def test_build_is_fast_and_deterministic(right):
    t0 = time.perf_counter()
    again = build_procedural_hand(side="right")
    assert time.perf_counter() - t0 < 2.0
    assert torch.equal(again.v_template, right.v_template)
    assert torch.equal(again.faces, right.faces)
    other = build_procedural_hand(side="right", seed=3)  # an individual: same topology, new shape
    assert torch.equal(other.faces, right.faces)
    assert (other.v_template - right.v_template).abs().max() > 1e-3


def test_layout(right):
    V = right.vertex_count
    assert 700 <= V <= 1500
    assert right.kind == "hand" and right.joint_count == 16 and right.pose_size == 48
    assert right.parents.tolist() == MANO_PARENTS
    assert right.joint_names == MANO_JOINT_NAMES
    assert right.shape_count >= 10
    assert tuple(right.exprdirs.shape) == (V, 3, 0)
    assert tuple(right.posedirs.shape) == (15 * 9, V * 3)
    assert right.fingertip_vertices.dtype == torch.long and right.fingertip_vertices.shape == (5,)
    for name in ("palm", "thumb", "index", "middle", "ring", "pinky", "fingertips", "back"):
        ids = right.region(name)
        assert ids.numel() > 10 and int(ids.max()) < V


@pytest.mark.parametrize("side", ["right", "left"])
def test_mesh_is_closed_manifold_with_positive_volume(side, right, left):
    model = right if side == "right" else left
    v, f = model.v_template.numpy(), model.faces.numpy()
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0
    # independent: every undirected edge in exactly two faces, once in each direction
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)
    undirected, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert (counts == 2).all()
    # genus 0 and no vertex with a fan split in two (vertex-manifold): V - E + F = 2
    assert len(v) - len(undirected) + len(f) == 2
    # no degenerate triangles
    assert mesh.area_faces.min() > 1e-8


def test_size_and_frame(right, left):
    v = right.v_template
    J = right.j_regressor @ v
    assert J[0].norm() < 0.005  # wrist joint at the origin
    middle_tip = v[right.fingertip_vertices[2]]
    assert 0.18 <= float((middle_tip - J[0]).norm()) <= 0.19
    palm = v[right.region("palm")]
    width = float(palm[:, 2].max() - palm[:, 2].min())
    assert 0.08 <= width <= 0.09
    for name in ("index", "middle", "ring", "pinky"):  # fingers point along +x
        tip = v[right.fingertip_vertices[TIP_ORDER.index(name)]]
        assert tip[0] - J[FIRST_JOINT[name]][0] > 0.06
    # palm faces -y: the dorsal region's normals point +y, the palm's centre is below the back
    n = vertex_normals(v[None], right.faces)[0]
    assert n[right.region("back"), 1].min() > 0.3
    assert v[right.region("back"), 1].mean() > v[right.region("palm"), 1].mean()
    # handedness: looking along the fingers (+x) with the back of the hand up (+y), the right
    # hand's thumb is on the left, i.e. opposite to forward x up = +z
    for model, sign in ((right, -1.0), (left, 1.0)):
        tv = model.v_template
        thumb = tv[model.fingertip_vertices[0]]
        right_dir = torch.linalg.cross(torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]))
        assert sign * float(thumb @ right_dir) > 0.05


def test_fingertips_are_most_distal_and_regions(right):
    v = right.v_template
    J = right.j_regressor @ v
    for k, name in enumerate(TIP_ORDER):
        ids = right.region(name)
        tip = int(right.fingertip_vertices[k])
        assert tip in set(ids.tolist())
        dist = (v[ids] - J[FIRST_JOINT[name]]).norm(dim=1)
        assert int(ids[dist.argmax()]) == tip
        # the tip region holds this finger's vertices within 1 cm of the tip
        near = ids[(v[ids] - v[tip]).norm(dim=1) < 0.0099]
        assert set(near.tolist()) <= set(right.region("fingertips").tolist())
    far = (v[right.region("fingertips")][:, None] - v[right.fingertip_vertices][None]).norm(dim=2).min(1).values
    assert far.max() < 0.0101


def test_landmarks_are_openpose_order(right):
    pose = sample_hand_pose(right, 3, torch.Generator().manual_seed(1))
    pose[:, :3] = torch.tensor([0.3, -0.2, 0.5])
    out = right(pose=pose, skinning="torch")
    lm = out.landmarks
    assert tuple(lm.shape) == (3, 21, 3)
    assert torch.allclose(lm[:, 0], out.joints[:, 0])
    mano = {"thumb": (13, 14, 15), "index": (1, 2, 3), "middle": (4, 5, 6), "ring": (10, 11, 12), "pinky": (7, 8, 9)}
    for k, name in enumerate(TIP_ORDER):
        base = 1 + 4 * k
        for i, j in enumerate(mano[name]):
            assert torch.allclose(lm[:, base + i], out.joints[:, j])
        assert torch.allclose(lm[:, base + 3], out.vertices[:, right.fingertip_vertices[k]])


def test_skinning_weights_and_regressor(right):
    W = right.lbs_weights
    assert torch.allclose(W.sum(1), torch.ones(right.vertex_count), atol=1e-5)
    assert W.min() >= 0
    # each vertex is mostly on one bone; blends exist near the joints
    assert W.max(1).values.min() > 0.45  # at most an even split, at the knuckle rings
    assert (W.max(1).values > 0.9).float().mean() > 0.4
    assert ((W > 0.2).sum(1) >= 2).any()
    # a finger, knuckle ring included, follows only its own chain and the wrist
    for name, chain in (("pinky", (7, 8, 9)), ("index", (1, 2, 3)), ("middle", (4, 5, 6)), ("thumb", (13, 14, 15))):
        ids = right.region(name)
        others = [j for j in range(16) if j not in (0, *chain)]
        assert W[ids][:, others].max() < 1e-6
    # the regressor is affine per joint and its joints sit inside the hand
    assert torch.allclose(right.j_regressor.sum(1), torch.ones(16), atol=1e-5)
    J = (right.j_regressor @ right.v_template).numpy()
    mesh = trimesh.Trimesh(right.v_template.numpy(), right.faces.numpy(), process=False)
    assert mesh.contains(J).all()
    # joints follow the shape: "index length +6%" lengthens the index bones by ~6%, not the pinky's
    k = right.shape_components.index("index length +6%")
    beta = torch.zeros(1, right.shape_count)
    beta[0, k] = 1.0
    J1 = right(shape=beta, skinning="torch").joints[0]
    J0 = right(batch_size=1, skinning="torch").joints[0]
    ratio = (J1[3] - J1[1]).norm() / (J0[3] - J0[1]).norm()
    assert 1.04 < float(ratio) < 1.08
    assert (J1[7:10] - J0[7:10]).abs().max() < 1e-4


def test_flexing_index_moves_tip_palmward_only(right):
    rest = right(batch_size=1, skinning="torch").vertices[0]
    for flex in (-0.5, -1.2):
        posed = right(pose=_pose(right, j1_z=flex, j2_z=flex), skinning="torch").vertices[0]
        tip = int(right.fingertip_vertices[1])
        assert posed[tip, 1] < rest[tip, 1] - 0.02  # toward the palm side (-y)
        pinky = right.region("pinky")
        assert (posed[pinky] - rest[pinky]).abs().max() < 1e-6
        thumb = right.region("thumb")
        assert (posed[thumb] - rest[thumb]).abs().max() < 1e-6


def test_joint_limits_and_sampling(right):
    lo, hi = right.pose_lower, right.pose_upper
    assert lo.shape == (48,) and hi.shape == (48,)
    assert (lo <= hi).all()
    assert torch.allclose(lo[:3], torch.full((3,), -torch.pi)) and torch.allclose(hi[:3], torch.full((3,), torch.pi))
    lo3, hi3 = lo.reshape(16, 3), hi.reshape(16, 3)
    deg = 180 / torch.pi
    for j in range(1, 13):  # fingers: flexion 60..115 deg about -z, small abduction and twist
        assert 60 <= -lo3[j, 2] * deg <= 115
        assert hi3[j, 2] * deg <= 20
        assert (hi3[j, 1] - lo3[j, 1]) * deg <= 40 and hi3[j, 1].abs().max() * deg <= 21
        assert (hi3[j, 0] - lo3[j, 0]) * deg <= 12
    g = torch.Generator().manual_seed(5)
    pose = sample_hand_pose(right, 200, g)
    assert pose.shape == (200, 48)
    assert (pose[:, :3] == 0).all()
    assert (pose[:, 3:] >= lo[3:]).all() and (pose[:, 3:] <= hi[3:]).all()
    assert torch.equal(pose, sample_hand_pose(right, 200, torch.Generator().manual_seed(5)))
    assert torch.equal(right.clamp_pose(pose), pose)


def test_left_is_mirror_of_right(right, left):
    flip = torch.tensor([1.0, 1.0, -1.0])
    assert torch.allclose(left.v_template, right.v_template * flip)
    # a mirrored pose (axis-angle w -> (-wx, -wy, wz)) gives the mirrored posed hand
    pose_r = sample_hand_pose(right, 2, torch.Generator().manual_seed(2))
    pose_l = (pose_r.reshape(2, 16, 3) * torch.tensor([-1.0, -1.0, 1.0])).reshape(2, 48)
    assert (pose_l >= left.pose_lower - 1e-6).all() and (pose_l <= left.pose_upper + 1e-6).all()
    vr = right(pose=pose_r, skinning="torch").vertices
    vl = left(pose=pose_l, skinning="torch").vertices
    assert torch.allclose(vl, vr * flip, atol=1e-6)


def _winding_numbers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Generalized winding number by brute force: the signed solid angles of all triangles / 4 pi
    (Van Oosterom-Strackee formula)."""
    a = vertices[faces[:, 0]][None] - points[:, None]
    b = vertices[faces[:, 1]][None] - points[:, None]
    c = vertices[faces[:, 2]][None] - points[:, None]
    la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
    num = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la
    den += np.einsum("pfi,pfi->pf", c, a) * lb
    return 2.0 * np.arctan2(num, den).sum(1) / (4 * np.pi)


def test_buried_check_matches_brute_force_winding_number(right):
    # a pose beyond the limits (PIP joints bent 180 deg) buries whole fingers
    pose = _pose(right, **{f"j{j}_z": (-torch.pi if j in (2, 5, 8, 11) else -1.5) for j in range(1, 13)})
    v = right(pose=pose, skinning="torch").vertices
    probes = (v + 1e-3 * vertex_normals(v, right.faces))[0].double().numpy()
    wn = _winding_numbers(probes, v[0].double().numpy(), right.faces.numpy())
    expected = float((wn > 0.5).mean())
    assert expected > 0.02
    assert abs(float(buried_vertex_fraction(v, right.faces)[0]) - expected) < 0.003


def test_no_gross_self_intersection_within_limits(right, device):
    """Random poses within the limits, the tightest fist and full extension keep every vertex
    outside the rest of the hand, up to a small fraction.

    Threshold: 2 % of the vertices (about 20, a patch of roughly 1 cm^2) per pose. Contact
    between parts (thumb on the index finger, a fingertip on the palm) legitimately buries a
    few vertices; a finger passing through another part buries far more (the 180 deg pose
    below buries ~7 %, a finger through the palm ~40 %). Over 256 random poses the model's
    worst case was 1.9 % (a thumb pressed into a flexed index) and 98 % of poses stayed at or
    below 0.3 %, so the mean bound is 0.5 %.
    """
    model = copy.deepcopy(right).to(device)  # the fixture is shared: move a copy
    poses = torch.cat([sample_hand_pose(right, 16, torch.Generator().manual_seed(0)), fist_pose(right), extended_pose(right)])
    v = model(pose=poses.to(device), skinning="torch").vertices
    frac = buried_vertex_fraction(v, model.faces)
    assert frac.shape == (18,)
    assert frac.max() < 0.02, frac
    assert frac.mean() < 0.005, frac
    # the check fires on poses beyond the limits: fingers folded 180 deg at the PIP joints,
    # and all joints at 180 deg (fingers through the palm)
    bad1 = _pose(right, **{f"j{j}_z": (-torch.pi if j in (2, 5, 8, 11) else -1.5) for j in range(1, 13)})
    bad2 = _pose(right, **{f"j{j}_z": -torch.pi for j in range(1, 13)})
    vb = model(pose=torch.cat([bad1, bad2]).to(device), skinning="torch").vertices
    frac_bad = buried_vertex_fraction(vb, model.faces)
    assert (frac_bad > 0.05).all(), frac_bad
