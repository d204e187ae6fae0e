"""Synthetic benchmark (warpavatar.data.subject / synth / commands.synth) against independent references.

References: a brute-force numpy Möller–Trumbore ray cast of the saved ground-truth meshes through
the saved camera (not the Warp renderer), trimesh closest points for landmarks on the meshes, an
independent LBS evaluation (displacements added to the template before skinning) for the
ground-truth face, least-squares affine fits for the monocular depth.
"""

import json

import numpy as np
import pytest
import torch
import trimesh

from warpavatar.cli import main
from warpavatar.ops.contact import interpenetration
from warpavatar.data.sequence import load_sequence
from warpavatar.data.subject import make_subject
from warpavatar.data.synth import NOISE, generate_sequence

SUBJECT = 1
RES = 64


@pytest.fixture(scope="module")
def subject():
    return make_subject(SUBJECT)


@pytest.fixture(scope="module")
def cli_sequence(tmp_path_factory):
    """index_cheek written by the CLI, read back by the loader."""
    out = tmp_path_factory.mktemp("synth") / "seq"
    rc = main(["synth", "--out", str(out), "--subject", str(SUBJECT), "--sequence", "index_cheek", "--frames", "3", "--resolution", str(RES), "--seed", "0"])
    assert rc == 0
    assert (out / "contact_sheet.png").is_file()
    return load_sequence(out)


@pytest.fixture(scope="module")
def chin_sequence(subject):
    return generate_sequence(subject, "chin_rest", frames=3, resolution=48, seed=3)


def _cast(origin, direction, vertices, faces):
    """First hit (t, which) of one ray on triangle soup, numpy float64 (t = inf on a miss)."""
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    e1, e2 = v1 - v0, v2 - v0
    p = np.cross(direction, e2)
    det = (e1 * p).sum(1)
    ok = np.abs(det) > 1e-15
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - v0
    u = (s * p).sum(1) * inv
    q = np.cross(s, e1)
    v = (q @ direction) * inv
    t = (q * e2).sum(1) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
    return t[hit].min() if hit.any() else np.inf


def _interior(mask):
    """Pixels whose 3x3 neighbourhood has the same mask value (away from silhouettes)."""
    m = np.pad(mask, 1, mode="edge")
    same = np.ones_like(mask)
    H, W = mask.shape
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= m[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W] == mask
    return same


def test_depth_equals_depth_of_gt_meshes(cli_sequence):
    seq, gt = cli_sequence, cli_sequence.ground_truth
    rng = np.random.default_rng(0)
    for t in range(seq.frame_count):
        cam = seq.cameras[t]
        R, tr = cam.R.double().numpy(), cam.t.double().numpy()
        origin = -R.T @ tr
        checked = {0: 0, 1: 0, -1: 0}
        for label, mask in ((0, seq.face_masks[t]), (1, seq.hand_masks[t]), (-1, ~(seq.face_masks[t] | seq.hand_masks[t]))):
            rows, cols = np.nonzero(mask & _interior(mask))
            for k in rng.choice(len(rows), size=min(12, len(rows)), replace=False):
                r, c = rows[k], cols[k]
                d_cam = np.array([(c + 0.5 - cam.cx) / cam.fx, (r + 0.5 - cam.cy) / cam.fy, 1.0])
                d = R.T @ d_cam  # camera z of d is 1: the ray parameter is the z-depth
                tf = _cast(origin, d, gt.face_vertices[t].astype(np.float64), gt.face_faces)
                th = _cast(origin, d, gt.hand_vertices[t].astype(np.float64), gt.hand_faces)
                best = min(tf, th)
                which = -1 if not np.isfinite(best) else (0 if tf <= th else 1)
                assert which == label, (t, r, c)
                if which >= 0:
                    assert abs(seq.depth[t, r, c] - best) < 2e-5
                else:
                    assert seq.depth[t, r, c] == 0.0
                checked[label] += 1
        assert checked[0] > 0 and checked[1] > 0 and checked[-1] > 0


def test_masks_agree_with_depth_and_normals(cli_sequence):
    seq = cli_sequence
    assert not (seq.face_masks & seq.hand_masks).any()
    fg = seq.face_masks | seq.hand_masks
    np.testing.assert_array_equal(fg, seq.depth > 0)
    n = np.linalg.norm(seq.normals, axis=-1)
    assert np.allclose(n[fg], 1.0, atol=1e-4) and np.all(n[~fg] == 0)
    cam = seq.cameras[0]
    cols, rows = np.meshgrid(np.arange(RES) + 0.5, np.arange(RES) + 0.5)
    rays = np.stack([(cols - cam.cx) / cam.fx, (rows - cam.cy) / cam.fy, np.ones_like(cols)], -1)
    facing = (seq.normals * rays[None]).sum(-1)
    assert np.all(facing[fg] <= 1e-6)  # camera-frame normals face the camera along each pixel's ray
    assert seq.hand_masks.sum() > 20 and seq.face_masks.sum() > 200
    assert seq.images.shape == (3, RES, RES, 3)


def test_landmarks_project_and_lie_on_meshes(cli_sequence):
    seq, gt = cli_sequence, cli_sequence.ground_truth
    for t in range(seq.frame_count):
        cam = seq.cameras[t]
        pix, _ = cam.project(torch.as_tensor(gt.landmarks_face_3d[t]))
        np.testing.assert_allclose(gt.landmarks_face_2d[t], pix.numpy(), atol=1e-6)
        pix, _ = cam.project(torch.as_tensor(gt.landmarks_hand_3d[t]))
        np.testing.assert_allclose(gt.landmarks_hand_2d[t], pix.numpy(), atol=1e-6)
        face = trimesh.Trimesh(gt.face_vertices[t], gt.face_faces, process=False)
        _, dist, _ = trimesh.proximity.closest_point(face, gt.landmarks_face_3d[t])
        assert dist.max() < 1e-5
        hand = trimesh.Trimesh(gt.hand_vertices[t], gt.hand_faces, process=False)
        tips = gt.landmarks_hand_3d[t][[4, 8, 12, 16, 20]]  # OpenPose fingertips are hand vertices
        _, dist, _ = trimesh.proximity.closest_point(hand, tips)
        assert dist.max() < 1e-5
        # visible face landmarks sit on face pixels; landmarks on hand pixels are never visible
        uv = np.floor(gt.landmarks_face_2d[t]).astype(int)
        inside = (uv >= 0).all(1) & (uv[:, 0] < RES) & (uv[:, 1] < RES)
        uv = np.clip(uv, 0, RES - 1)
        on_face = seq.face_masks[t][uv[:, 1], uv[:, 0]] & inside
        on_hand = seq.hand_masks[t][uv[:, 1], uv[:, 0]] & inside
        assert not (gt.visibility_face[t] & ~on_face).any()
        assert not (gt.visibility_face[t] & on_hand).any()
        assert gt.visibility_face[t].sum() > 30


def test_detected_landmarks_noise_and_dropping(cli_sequence):
    seq, gt = cli_sequence, cli_sequence.ground_truth
    for est, truth, vis, px in ((seq.landmarks_face, gt.landmarks_face_2d, gt.visibility_face, NOISE["landmark_face_px"]),
                                (seq.landmarks_hand, gt.landmarks_hand_2d, gt.visibility_hand, NOISE["landmark_hand_px"])):
        np.testing.assert_array_equal(np.isnan(est).any(-1), ~vis)
        err = est[vis] - truth[vis]
        sigma = px * RES / 256.0
        assert 0.5 * sigma < err.std() < 1.5 * sigma


@pytest.mark.parametrize("which", ["cli_sequence", "chin_sequence"])
def test_hand_penetrates_face_at_most_1mm(which, request):
    seq = request.getfixturevalue(which)
    gt = seq.ground_truth
    touched = 0
    for t in range(seq.frame_count):
        hv, fv = torch.as_tensor(gt.hand_vertices[t]), torch.as_tensor(gt.face_vertices[t])
        pen = interpenetration(hv, torch.as_tensor(gt.hand_faces), fv, torch.as_tensor(gt.face_faces), volume_samples=0)
        assert pen.max_depth_mm <= 1.0, (which, t, pen.max_depth_mm)
        face = trimesh.Trimesh(gt.face_vertices[t], gt.face_faces, process=False)
        _, dist, _ = trimesh.proximity.closest_point(face, gt.hand_vertices[t])
        if dist.min() < 1.5e-3 and np.linalg.norm(gt.contact[t], axis=1).max() > 1e-3:
            touched += 1
    assert touched >= 1  # the hand really presses the skin (and the skin gives way)
    assert np.linalg.norm(gt.contact[0], axis=1).max() < 1e-6  # frame 0 hovers


def test_ground_truth_face_is_lbs_of_template_plus_detail_plus_contact(cli_sequence, subject):
    from warpavatar.models.lbs import axis_angle_to_matrix, pose_features, rigid_joint_transforms, skin_points_reference

    gt = cli_sequence.ground_truth
    head = subject.base_head
    d = torch.float64
    T = cli_sequence.frame_count
    v = head.v_template.to(d) + subject.detail.to(d) + torch.einsum("vkc,c->vk", head.shapedirs.to(d), torch.as_tensor(gt.face["shape"]))
    v = v[None] + torch.einsum("vkc,bc->bvk", head.exprdirs.to(d), torch.as_tensor(gt.face["expression"]))
    joints = torch.einsum("jv,bvk->bjk", head.j_regressor.to(d), v)  # the contact does not move the joints
    rot = axis_angle_to_matrix(torch.as_tensor(gt.face["pose"]).reshape(T, 5, 3))
    v = v + (pose_features(rot) @ head.posedirs.to(d)).reshape(T, -1, 3) + torch.as_tensor(gt.contact, dtype=d)
    _, transforms = rigid_joint_transforms(rot, joints, head.parents)
    ref = skin_points_reference(v, head.lbs_weights.to(d), transforms) + torch.as_tensor(gt.face["translation"])[:, None]
    np.testing.assert_allclose(gt.face_vertices, ref.numpy(), atol=2e-5)
    # the subject's detail is real: it is not in the shape space's span at these coefficients
    assert subject.detail.norm(dim=1).max() > 2e-3
    hand = subject.hand
    with torch.no_grad():
        out = hand(shape=torch.as_tensor(gt.hand["shape"], dtype=torch.float32)[None].expand(T, -1),
                   pose=torch.as_tensor(np.concatenate([gt.hand["rotation"], gt.hand["pose"]], 1), dtype=torch.float32),
                   translation=torch.as_tensor(gt.hand["translation"], dtype=torch.float32), skinning="torch")
    np.testing.assert_allclose(gt.hand_vertices, out.vertices.numpy(), atol=2e-5)


def test_head_rotation_and_expressions_vary(cli_sequence):
    gt = cli_sequence.ground_truth
    angles = np.degrees(np.abs(gt.face["pose"][:, :3]))
    assert angles.max() <= 15.0 + 1e-6 and angles.max() > 1.0
    assert np.abs(np.diff(gt.face["expression"], axis=0)).max() > 1e-3


def test_estimate_noise_levels(cli_sequence):
    seq, gt = cli_sequence, cli_sequence.ground_truth
    z_axis = seq.cameras[0].R.double().numpy()[2]
    err = (seq.estimate["hand"]["translation"] - gt.hand["translation"]) @ z_axis
    assert np.all(np.abs(err) >= 0.01 - 1e-9) and np.all(np.abs(err) <= 0.05 + 1e-9)
    assert np.all(np.sign(err) == np.sign(err[0]))
    assert np.abs(seq.estimate["hand"]["pose"] - gt.hand["pose"]).max() > 1e-3
    assert 1e-4 < np.abs(seq.estimate["face"]["pose"] - gt.face["pose"]).mean() < 0.1
    # monocular depth: an affine map of the true depth up to smooth noise and blur
    model = gt.depth_estimate_model
    for t in range(seq.frame_count):
        fg = seq.face_masks[t] | seq.hand_masks[t]
        inner = fg & _interior(fg) & np.roll(_interior(fg), 1, 0) & np.roll(_interior(fg), -1, 1)
        d, e = seq.depth[t][inner].astype(np.float64), seq.depth_estimate[t][inner].astype(np.float64)
        A = np.stack([d, np.ones_like(d)], 1)
        (s, b), *_ = np.linalg.lstsq(A, e, rcond=None)
        resid = e - A @ np.array([s, b])
        rms_m = np.sqrt(np.mean(resid**2)) / abs(s)
        assert abs(s / model["scale"][t] - 1.0) < 0.1
        assert 2e-4 < rms_m < 8e-3, rms_m
    assert not np.allclose(seq.depth_estimate, seq.depth)


def test_subject_is_deterministic_and_textured():
    a, b, c = make_subject(5), make_subject(5), make_subject(6)
    assert torch.equal(a.head.v_template, b.head.v_template) and torch.equal(a.face_colors, b.face_colors)
    assert not torch.equal(a.head.v_template, c.head.v_template)
    lips = a.face_colors[a.base_head.region("lips")].mean(0)
    forehead = a.face_colors[a.base_head.region("cheeks")].mean(0)
    assert lips[0] / lips[1] > forehead[0] / forehead[1]  # redder lips
    scalp = a.detail[a.base_head.region("scalp")].norm(dim=1)
    assert scalp.max() > 2e-3  # the hair cap is raised
    assert a.hand_colors.shape == (a.hand.vertex_count, 3)


def test_cli_user_errors(tmp_path, capsys):
    rc = main(["synth", "--out", str(tmp_path / "x"), "--sequence", "bogus"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "bogus" in err[0]
    (tmp_path / "exists").mkdir()
    rc = main(["synth", "--out", str(tmp_path / "exists"), "--frames", "3"])
    assert rc == 2 and "already exists" in capsys.readouterr().err
    rc = main(["synth", "--out", str(tmp_path / "y"), "--frames", "1"])
    assert rc == 2 and "--frames" in capsys.readouterr().err


def test_sequence_json_separates_estimate_and_ground_truth(tmp_path, cli_sequence):
    from warpavatar.data.sequence import save_sequence

    save_sequence(cli_sequence, tmp_path / "s", contact_sheet=False)
    data = json.loads((tmp_path / "s" / "sequence.json").read_text())
    frame = data["frames"][1]
    assert set(frame) >= {"name", "camera", "landmarks", "estimate", "ground_truth"}
    assert set(frame["estimate"]) == {"face", "hand"} and "visibility" in frame["ground_truth"]
    assert data["ground_truth"]["hand"]["side"] in ("left", "right")


def test_hard_subjects_carry_relief_beyond_the_shape_space():
    """--difficulty hard (the default): with the subject's own shape coefficients (ground-truth
    parameters) the posed template stays >= 1.5 mm from the face (easy subjects: < 1 mm);
    everything else of the seed (shape, wrinkles, skin tone, hand) is the easy subject's."""
    from warpavatar.avatar.evaluate import face_region_mask
    from warpavatar.data.subject import make_subject
    from warpavatar.ops.metrics import mesh_metrics

    for seed in (0, 1, 2):
        cds = {}
        for difficulty in ("easy", "hard"):
            s = make_subject(seed, difficulty=difficulty)
            with torch.no_grad():
                gt = s.head(shape=s.shape[None], skinning="torch").vertices[0]
                template = s.base_head(shape=s.shape[None], skinning="torch").vertices[0]
            m = mesh_metrics(template.float(), s.base_head.faces.long(), gt.float(), s.head.faces.long(), samples=20000,
                             region_gt=face_region_mask(s.base_head, s.base_head.vertex_count), generator=torch.Generator().manual_seed(0))
            cds[difficulty] = m["chamfer_mm"]
        easy, hard = make_subject(seed, difficulty="easy"), make_subject(seed)
        assert cds["hard"] >= 1.5 and cds["easy"] < 1.0, (seed, cds)
        assert torch.equal(easy.shape, hard.shape) and torch.equal(easy.hand_colors, hard.hand_colors)
        assert hard.difficulty == "hard" and easy.difficulty == "easy"  # hard is the default (synth, the demo)
    from warpavatar.pipeline import DEMO

    assert DEMO["difficulty"] == "hard" and DEMO["subject"] in (0, 1, 2)
    with pytest.raises(ValueError, match="difficulty"):
        make_subject(0, difficulty="medium")


def test_scene_framing_keeps_head_and_hand_in_the_picture(subject):
    # "scene": a 60 deg phone view, widened until every head and hand vertex of every frame lies
    # 6 % of the side inside the border; "head" (default) keeps the old 31 deg camera, whose
    # poke leaves the hand's wrist out of the picture
    from warpavatar.errors import UserError

    res = 64
    seqs = {f: generate_sequence(subject, "index_cheek", frames=3, resolution=res, seed=1, framing=f) for f in ("head", "scene")}
    assert seqs["head"].cameras[0].fx == pytest.approx(1.8 * res)
    assert seqs["scene"].cameras[0].fx <= 0.5 * res / np.tan(np.radians(30.0)) + 1e-9
    inside = {}
    for f, seq in seqs.items():
        gt, cam = seq.ground_truth, seq.cameras[0]
        pts = torch.as_tensor(np.concatenate([gt.face_vertices.reshape(-1, 3), gt.hand_vertices.reshape(-1, 3)]), dtype=torch.float64)
        uv, z = cam.project(pts)
        uv = uv.numpy()
        inside[f] = ((uv > 0.06 * res - 1e-6) & (uv < 0.94 * res + 1e-6)).all(1) & (z.numpy() > 0)
        assert seq.meta["framing"] == f
    assert inside["scene"].all() and not inside["head"].all()
    # the same event and ground truth, only the camera differs
    assert np.array_equal(seqs["head"].ground_truth.hand_vertices, seqs["scene"].ground_truth.hand_vertices)
    with pytest.raises(UserError, match="framing"):
        generate_sequence(subject, "index_cheek", frames=3, resolution=res, seed=1, framing="wide")


def test_a_filmed_chin_rest_presses_the_chin():
    # turned toward the camera, a chin rest's thumb reaches the nose or its palm the cheek before
    # the chin in 6 of 8 draws (subject seeds 1-8, measured); synth's events are redrawn until the
    # chin is what the hand presses first (these two seeds both failed before)
    import copy

    from warpavatar.data.synth import CAMERA_EYE
    from warpavatar.prior import scenarios

    for seed in (1, 2):
        subj = make_subject(seed)
        with torch.no_grad():
            neutral = subj.head.v_template + torch.einsum("vkc,c->vk", subj.head.shapedirs, subj.shape)
        surf = scenarios.HeadSurface.from_model(subj.head, neutral.double())
        hand = copy.deepcopy(subj.hand)
        params = scenarios.sample_scenario("chin_rest", surf, hand, np.random.default_rng([seed, 5]), depth_range=(0.002, 0.007),
                                           camera_position=CAMERA_EYE)
        assert scenarios.pressed_vertex(params, surf, hand) in set(surf.regions["chin"].tolist())
