"""Tests of the procedural FLAME-layout head (warpavatar.models.procedural_head).

References are independent of the builder: trimesh for mesh validity and surface distance, a
brute-force solid-angle winding number, a graph Laplacian for smoothness, anatomy ranges.
"""

import time

import numpy as np
import pytest
import torch
import trimesh

from warpavatar.models import procedural_head as ph
from warpavatar.models.base import ParametricModel
from warpavatar.models.procedural_head import IBUG68_MIRROR, build_procedural_head

REQUIRED_REGIONS = [
    "cheek_left", "cheek_right", "cheeks", "chin", "nose", "forehead", "jaw", "lips",
    "eye_left", "eye_right", "face", "scalp", "neck", "ear_left", "ear_right",
]


@pytest.fixture(scope="module")
def head():
    return build_procedural_head()


@pytest.fixture(scope="module")
def rest(head):
    out = head(batch_size=1, skinning="torch")
    return out.vertices[0].double().numpy(), head.faces.numpy(), out


def _face_normals(v, f):
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def _winding_number(v, f, q):
    """Generalised winding number of point q (Van Oosterom–Strackee solid angles / 4π)."""
    a, b, c = v[f[:, 0]] - q, v[f[:, 1]] - q, v[f[:, 2]] - q
    la, lb, lc = (np.linalg.norm(t, axis=1) for t in (a, b, c))
    num = (a * np.cross(b, c)).sum(1)
    den = la * lb * lc + (a * b).sum(1) * lc + (a * c).sum(1) * lb + (b * c).sum(1) * la
    return 2.0 * np.arctan2(num, den).sum() / (4.0 * np.pi)


def _laplacian_ratio(field, faces, V):
    """‖L·D‖ / ‖D‖ with the uniform graph Laplacian (D_i − mean of its neighbours)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    e = np.concatenate([e, e[:, ::-1]])
    deg = np.bincount(e[:, 0], minlength=V).astype(float)
    nb = np.zeros_like(field)
    np.add.at(nb, e[:, 0], field[e[:, 1]])
    lap = field - nb / deg[:, None]
    return np.linalg.norm(lap) / np.linalg.norm(field)


# --------------------------------------------------------------------------------------------


def test_layout(head):
    assert isinstance(head, ParametricModel)
    assert head.kind == "head" and head.name == "procedural_head"
    assert 4000 <= head.vertex_count <= 10000
    assert head.joint_names == ["global", "neck", "jaw", "left_eye", "right_eye"]
    assert head.parents.tolist() == [-1, 0, 1, 1, 1]
    assert head.pose_size == 15
    assert head.shape_count >= 20 and head.expression_count >= 50
    assert len(head.expression_regions) == head.expression_count
    assert len(head.expression_names) == head.expression_count == len(set(head.expression_names))
    assert len(head.shape_names) == head.shape_count
    assert head.contact_regions == ["cheeks", "chin", "nose"]
    V = head.vertex_count
    assert tuple(head.posedirs.shape) == (36, 3 * V)
    assert tuple(head.landmark_faces.shape) == (68,) and tuple(head.landmark_bary.shape) == (68, 3)


def test_build_is_fast_deterministic_and_fresh():
    ph._build_arrays.cache_clear()
    t0 = time.perf_counter()
    a = build_procedural_head()
    cold = time.perf_counter() - t0
    b = build_procedural_head()
    assert cold < 2.0, f"cold build took {cold:.2f} s"
    for name, buf in a.named_buffers():
        assert torch.equal(buf, dict(b.named_buffers())[name]), name
    # fresh modules: editing one leaves the other (and the cache) alone
    a.v_template.add_(1.0)
    a.regions["nose"][:] = 0
    assert not torch.equal(a.v_template, b.v_template)
    assert torch.equal(build_procedural_head().v_template, b.v_template)
    assert build_procedural_head().regions["nose"].max() > 0
    # another seed is another (deterministic) identity
    c1, c2 = build_procedural_head(seed=3), build_procedural_head(seed=3)
    assert torch.equal(c1.v_template, c2.v_template)
    assert (c1.v_template - b.v_template).abs().max() > 1e-3


def test_mesh_is_watertight_manifold(rest):
    v, f, _ = rest
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.volume > 0
    assert mesh.area_faces.min() > 1e-9  # no degenerate triangles (smallest ≈ 1e-6 m² expected)
    # every undirected edge in exactly two faces, and no duplicated faces
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)
    assert len(np.unique(np.sort(f, axis=1), axis=0)) == len(f)
    # Euler characteristic of a sphere
    assert len(v) - len(counts) + len(f) == 2
    # a closed outward-oriented surface: winding number 1 at the centre, 0 far outside
    assert abs(_winding_number(v, f, np.zeros(3)) - 1.0) < 1e-6
    assert abs(_winding_number(v, f, np.array([0.0, 0.0, 0.3]))) < 1e-6


def test_head_size_and_frame(head, rest):
    v, _, out = rest
    no_ears = np.ones(len(v), bool)
    no_ears[head.region("ear_left").numpy()] = False
    no_ears[head.region("ear_right").numpy()] = False
    width = np.ptp(v[no_ears, 0])
    assert 0.145 <= width <= 0.165, width
    lmk = out.landmarks[0].double().numpy()
    chin_to_crown = v[:, 1].max() - lmk[8, 1]
    assert 0.21 <= chin_to_crown <= 0.245, chin_to_crown
    # the face looks along +z: nose tip in front, the back of the head behind the origin
    assert lmk[30, 2] > 0.09 and v[:, 2].min() < -0.08
    # +x is the subject's left: the left eye joint and the left ear are at x > 0
    assert out.joints[0, 3, 0] > 0.02 and out.joints[0, 4, 0] < -0.02
    # origin near the head centre (centre of the part above the chin)
    head_part = v[v[:, 1] > lmk[8, 1]]
    centre = 0.5 * (head_part.min(0) + head_part.max(0))
    assert np.linalg.norm(centre) < 0.02, centre
    # neck stump: below the chin, narrower than the head
    assert v[:, 1].min() < lmk[8, 1] - 0.03
    neck = v[v[:, 1] < lmk[8, 1] - 0.02]
    assert np.ptp(neck[:, 0]) < 0.8 * width


def test_expressions_are_localised(head):
    E = head.exprdirs.double().numpy()
    for k, (name, region) in enumerate(zip(head.expression_names, head.expression_regions)):
        energy = (E[:, :, k] ** 2).sum(1)
        ids = head.region(region).numpy()
        frac = energy[ids].sum() / energy.sum()
        # 0.7: regions are hard vertex sets, the fields smooth windows; a component whose
        # window is centred elsewhere scores far lower (see the negative check below)
        assert frac >= 0.7, f"{name}: only {frac:.2f} of its energy in {region}"
        peak = np.sqrt(energy.max())
        assert 1e-3 <= peak <= 1.5e-2, f"{name}: peak {peak * 1e3:.1f} mm per unit"
    # the check discriminates: a cheek puff is not a forehead motion
    k = head.expression_names.index("cheek_puff_left")
    energy = (E[:, :, k] ** 2).sum(1)
    assert energy[head.region("forehead").numpy()].sum() / energy.sum() < 0.1
    assert energy[head.region("cheek_right").numpy()].sum() / energy.sum() < 0.1


def test_named_expressions_move_the_right_way(head):
    n = head.expression_count

    def lmk(name, value=1.0):
        e = torch.zeros(1, n, dtype=torch.float64)
        if name:
            e[0, head.expression_names.index(name)] = value
        return head(expression=e, skinning="torch").landmarks[0].numpy()

    base = lmk(None)
    d = lmk("jaw_open") - base
    assert d[8, 1] < -0.003  # chin down
    smile = lmk("smile") - base
    assert smile[48, 1] > 0.002 and smile[54, 1] > 0.002  # both mouth corners up
    left = lmk("smile_left") - base
    assert left[54, 1] > 0.002 and abs(left[48, 1]) < 1e-4  # only the subject's left corner
    assert (lmk("brow_raise_right") - base)[19, 1] > 0.003
    assert (lmk("eye_close_left") - base)[43, 1] < -0.002


def test_blendshapes_are_smooth(head):
    f = head.faces.numpy()
    V = head.vertex_count
    rng = np.random.default_rng(0)
    noise = rng.normal(size=(V, 3))
    noise_ratio = _laplacian_ratio(noise, f, V)
    assert noise_ratio > 0.8  # the measure flags rough fields ...
    window = np.exp(-((head.v_template.double().numpy() - [0.05, -0.04, 0.06]) ** 2).sum(1) / 0.02**2)
    assert _laplacian_ratio(noise * window[:, None], f, V) > 0.8  # ... also when localised
    S = head.shapedirs.double().numpy()
    E = head.exprdirs.double().numpy()
    P = head.posedirs.double().numpy().reshape(36, V, 3)
    fields = [S[:, :, k] for k in range(S.shape[2])] + [E[:, :, k] for k in range(E.shape[2])]
    fields += [p for p in P if np.abs(p).max() > 0]
    for i, field in enumerate(fields):
        assert np.abs(field).max() > 1e-4, f"field {i} is (nearly) zero"
        ratio = _laplacian_ratio(field, f, V)
        # 0.4: the ratio scales like (spacing / feature radius)²; every field here is smooth
        # over ≥ 4 vertex spacings (the tightest, ~1.7 cm bumps on the nose, score ≈ 0.35)
        assert ratio < 0.4, f"field {i}: Laplacian ratio {ratio:.3f}"
    # a unit of a shape coefficient changes geometry by millimetres, not centimetres
    peaks = np.linalg.norm(S, axis=1).max(0)
    assert np.all(peaks > 5e-4) and np.all(peaks < 1.2e-2)


def test_jaw_open_pose(head, rest):
    v0, f, out0 = rest
    pose = torch.zeros(1, 15, dtype=torch.float64)
    pose[0, 6] = 0.3  # jaw about +x opens the mouth
    out = head(pose=pose, skinning="torch")
    v = out.vertices[0].numpy()
    lm0, lm = out0.landmarks[0].double().numpy(), out.landmarks[0].numpy()
    assert lm[8, 1] < lm0[8, 1] - 0.01  # chin drops by > 1 cm
    assert lm[57, 1] < lm0[57, 1] - 0.005  # lower lip follows
    assert np.abs(lm[27:31] - lm0[27:31]).max() < 1e-3  # nose stays
    assert np.abs(lm[17:27] - lm0[17:27]).max() < 1e-3  # brows stay
    n0, n1 = _face_normals(v0, f), _face_normals(v, f)
    assert ((n0 * n1).sum(1) <= 0).sum() == 0, "triangles flipped"
    assert trimesh.Trimesh(v, f, process=False).volume > 0
    assert abs(_winding_number(v, f, np.array([0.0, 0.0, 0.0])) - 1.0) < 1e-6
    # pose correctives are active: with and without posedirs differ by mm
    saved = head.posedirs.clone()
    try:
        head.posedirs.zero_()
        v_plain = head(pose=pose, skinning="torch").vertices[0].numpy()
    finally:
        head.posedirs.copy_(saved)
    diff = np.linalg.norm(v - v_plain, axis=1).max()
    assert 5e-4 < diff < 1e-2


def test_landmarks(head, rest):
    v, f, out = rest
    lm = out.landmarks[0].double().numpy()
    assert lm.shape == (68, 3)
    assert torch.allclose(head.landmark_bary.sum(1), torch.ones(68))
    assert (head.landmark_bary >= -1e-6).all()
    mesh = trimesh.Trimesh(v, f, process=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, lm)
    assert dist.max() < 1e-6
    # ordering sanity (iBUG 68, image left = subject's right = −x)
    assert np.argmax(lm[:, 2]) == 30  # nose tip is the frontmost
    assert lm[0, 0] < -0.05 and lm[16, 0] > 0.05 and abs(lm[8, 0]) < 1e-6
    assert np.argmin(lm[:17, 1]) == 8  # chin lowest point of the contour
    assert lm[17:27, 1].min() > lm[36:48, 1].max()  # brows above eyes
    assert lm[36:48, 1].min() > lm[30, 1] > lm[33, 1] > lm[48:68, 1].max()  # eyes, nose, mouth
    assert lm[36, 0] < lm[39, 0] < 0 < lm[42, 0] < lm[45, 0]
    assert lm[48, 0] < lm[51, 0] < lm[54, 0]
    assert lm[51, 1] > lm[62, 1] > lm[66, 1] > lm[57, 1]  # upper lip, mouth line, lower lip
    # mirror symmetry of the mean head
    mirror = np.array(IBUG68_MIRROR)
    assert sorted(mirror.tolist()) == list(range(68)) and np.all(mirror[mirror] == np.arange(68))
    assert np.abs(lm[mirror] * [-1, 1, 1] - lm).max() < 1e-4


def test_regions(head, rest):
    v, _, _ = rest
    V = head.vertex_count
    for name in REQUIRED_REGIONS:
        ids = head.region(name).numpy()
        assert ids.size > 20, name
        assert ids.min() >= 0 and ids.max() < V
    for side, sign in (("left", 1), ("right", -1)):
        for part in ("cheek", "ear", "eye"):
            x = v[head.region(f"{part}_{side}").numpy(), 0]
            assert np.all(sign * x > 0), f"{part}_{side} on the wrong side"
    cheeks = set(head.region("cheeks").tolist())
    assert cheeks == set(head.region("cheek_left").tolist()) | set(head.region("cheek_right").tolist())
    assert v[head.region("forehead").numpy(), 1].min() > v[head.region("nose").numpy(), 1].max() - 0.01
    assert v[head.region("chin").numpy(), 1].max() < v[head.region("lips").numpy(), 1].min() + 0.01
    assert v[head.region("neck").numpy(), 1].max() < v[head.region("lips").numpy(), 1].min()
    assert v[head.region("face").numpy(), 2].min() > 0.0
    for name in head.contact_regions + list(set(head.expression_regions)):
        head.region(name)  # every referenced region exists
    with pytest.raises(KeyError):
        head.region("tail")


def test_skinning_weights_and_joints(head, rest):
    v, _, out = rest
    W = head.lbs_weights.double()
    assert torch.allclose(W.sum(1), torch.ones(head.vertex_count, dtype=torch.float64), atol=1e-6)
    assert (W >= 0).all()
    W = W.numpy()
    chin, forehead, neck = (head.region(n).numpy() for n in ("chin", "forehead", "neck"))
    assert W[chin, 2].mean() > 0.9 and W[forehead, 2].max() < 1e-6
    bottom = v[:, 1] < v[:, 1].min() + 1e-3
    assert W[bottom, 0].min() > 0.99  # the stump's bottom follows the root
    assert W[forehead, 1].min() > 0.99
    assert W[:, 3].max() > 0.5 and W[:, 4].max() > 0.5  # eyeballs follow the eye joints
    assert W[v[:, 0] < 0, 3].max() < 1e-6  # the left eye joint moves nothing on the right
    R = head.j_regressor.double()
    assert torch.allclose(R.sum(1), torch.ones(5, dtype=torch.float64), atol=1e-6) and (R >= 0).all()
    J = out.joints[0].double().numpy()
    lm = out.landmarks[0].double().numpy()
    eye_l = lm[42:48].mean(0)
    assert np.linalg.norm(J[3, :2] - eye_l[:2]) < 0.006 and 0.005 < eye_l[2] - J[3, 2] < 0.025
    ears_y = v[head.region("ear_left").numpy(), 1].mean()
    assert abs(J[2, 0]) < 1e-6 and abs(J[2, 1] - ears_y) < 0.04 and J[2, 1] > lm[8, 1]
    assert J[1, 1] < J[2, 1] and J[1, 1] > v[:, 1].min()  # neck joint between jaw hinge and stump
    assert np.allclose(J, (R.numpy() @ v), atol=1e-6)


def test_forward_batch_on_device(head, device):
    model = build_procedural_head().to(device)
    B = 3
    g = torch.Generator().manual_seed(1)
    pose = (0.1 * torch.randn(B, 15, generator=g)).to(device)
    out = model(
        shape=torch.randn(B, model.shape_count, generator=g).to(device),
        expression=torch.randn(B, model.expression_count, generator=g).to(device),
        pose=pose,
        skinning="torch",
    )
    assert out.vertices.shape == (B, model.vertex_count, 3) and out.vertices.device.type == torch.device(device).type
    assert out.landmarks.shape == (B, 68, 3) and out.joints.shape == (B, 5, 3)
    assert torch.isfinite(out.vertices).all()
    # N(0, 1) coefficients give plausible changes: mm to cm, not decimetres
    base = model(batch_size=B, skinning="torch", pose=pose).vertices
    shift = (out.vertices - base).norm(dim=-1)
    assert 1e-3 < shift.max() < 0.05
