"""The hand of ``preprocess``: keypoint inverse kinematics (warpavatar.data.hand_fit), frames
without a detection, and depth (warpavatar.data.frame_depth: sensor maps, the occlusion order,
the models' depth estimate).

References: keypoints of the procedural hand posed with known random parameters, analytic
interpolations, and renders of the same meshes by the ray-casting op.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from warpavatar.camera import PinholeCamera
from warpavatar.errors import UserError

F = 300.0  # focal length of the test camera [px], 256 px frames


def _camera():
    return PinholeCamera(fx=F, fy=F, cx=128.0, cy=128.0, width=256, height=256, R=np.eye(3), t=np.zeros(3))


def _project(X):
    return np.stack([X[..., 0] / X[..., 2] * F + 128.0, X[..., 1] / X[..., 2] * F + 128.0], -1)


def _known_hand(seed=0, frames=3):
    """A right hand with a random shape and a random articulation (within the limits) that
    opens and closes over ``frames``; returns (model, keypoints [T, 21, 3], params, PnP start [T, 6])."""
    from warpavatar.data.preprocess import PALM, _pnp, _rest_points, _translation_for
    from warpavatar.models.procedural_hand import build_procedural_hand, sample_hand_pose
    from warpavatar.models.procedural_head import build_procedural_head

    hand = build_procedural_hand(side="right")
    rng = np.random.default_rng(seed)
    full = sample_hand_pose(hand, 1, torch.Generator().manual_seed(seed)).double().numpy()[0, 3:]
    art = np.stack([full * (0.6 + 0.4 * np.cos(t / 2.0)) for t in range(frames)])
    rot = np.array([0.3, 2.6, 0.2]) + rng.normal(0, 0.2, 3) + 0.05 * np.arange(frames)[:, None]
    trans = np.array([0.05, 0.02, 0.42]) + 0.003 * np.arange(frames)[:, None]
    shape = np.clip(rng.normal(0, 0.5, hand.shape_count), -1, 1)
    with torch.no_grad():
        out = hand.double()(shape=torch.tensor(shape)[None].expand(frames, -1), pose=torch.tensor(np.concatenate([rot, art], 1)),
                            skinning="torch")
    X = out.landmarks.numpy() + trans[:, None]
    _, _, rest_kp, root = _rest_points(build_procedural_head(), hand)
    K = np.array([[F, 0, 128], [0, F, 128], [0, 0, 1.0]])
    start = []
    for t in range(frames):
        rv, tv = _pnp(rest_kp[list(PALM)], _project(X[t])[list(PALM)], K)
        start.append(np.concatenate([rv, _translation_for(rv, tv, root)]))
    return hand, X, {"shape": shape, "rotation": rot, "pose": art, "translation": trans}, np.stack(start)


def _keypoints_of(hand, fit):
    T = len(fit["translation"])
    with torch.no_grad():
        out = hand.double()(shape=torch.tensor(fit["shape"])[None].expand(T, -1),
                            pose=torch.tensor(np.concatenate([fit["rotation"], fit["pose"]], 1)), skinning="torch")
    return out.landmarks.numpy() + fit["translation"][:, None]


def _relative_error_mm(A, B):
    """Mean keypoint distance after moving both wrists to the origin [mm]: the articulation and
    the hand's orientation, without the depth that one view leaves to the size prior."""
    return 1000.0 * np.linalg.norm((A - A[:, :1]) - (B - B[:, :1]), axis=-1).mean()


# ---- keypoint inverse kinematics ------------------------------------------------------------------
def test_hand_fit_recovers_a_known_articulation_from_the_flat_pnp_start():
    from warpavatar.data.hand_fit import fit_hand_to_keypoints

    hand, X, _, start = _known_hand(seed=0)
    uv = _project(X) + np.random.default_rng(1).normal(0, 0.3, X.shape[:2] + (2,))
    T = len(X)
    fit = fit_hand_to_keypoints(hand, uv, [_camera()] * T, start[:, :3], start[:, 3:])
    flat = {"shape": np.zeros(hand.shape_count), "rotation": start[:, :3], "pose": np.zeros((T, 45)), "translation": start[:, 3:]}
    before, after = _relative_error_mm(_keypoints_of(hand, flat), X), _relative_error_mm(_keypoints_of(hand, fit), X)
    # measured: 33 mm at the flat start, 3.6 mm fitted (the unknown shape is most of what is left)
    assert after < 6.0 and after < 0.25 * before, (before, after)
    assert np.all(fit["residual_px"] < 1.0) and fit["detected"].all()
    lo, hi = hand.pose_lower[3:].double().numpy(), hand.pose_upper[3:].double().numpy()
    assert np.all(fit["pose"] >= lo - 1e-12) and np.all(fit["pose"] <= hi + 1e-12)


def test_bone_angles_ignore_the_frame_and_size_of_the_3d_points():
    from warpavatar.data.hand_fit import bone_angle_cosines

    X = torch.tensor(_known_hand(seed=2, frames=1)[1][0])
    Q, _ = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)))
    moved = 1.7 * X @ Q.T + torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64)
    assert torch.allclose(bone_angle_cosines(X), bone_angle_cosines(moved), atol=1e-12)
    # a straight finger: consecutive bones parallel, cosine 1
    straight = X.clone()
    straight[5:9] = X[5] + torch.arange(4, dtype=torch.float64)[:, None] * torch.tensor([0.02, 0.0, 0.0], dtype=torch.float64)
    straight[0] = X[5] - torch.tensor([0.05, 0.0, 0.0], dtype=torch.float64)
    assert torch.allclose(bone_angle_cosines(straight)[3:6], torch.ones(3, dtype=torch.float64), atol=1e-12)


def test_the_detectors_3d_points_are_followed_and_undetected_frames_carry_no_data():
    from warpavatar.data.hand_fit import MIN_KEYPOINTS, bone_angle_cosines, fit_hand_to_keypoints

    hand, X, _, start = _known_hand(seed=5)
    uv = _project(X)
    uv[1, : 21 - MIN_KEYPOINTS + 1] = np.nan  # frame 1: too few keypoints left to count as a detection
    world = 1.3 * (X - X[:, :1]) @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # the detector's own frame and size
    want = bone_angle_cosines(torch.tensor(X))
    errors = {}
    for name, w in (("2d", None), ("3d", world)):
        fit = fit_hand_to_keypoints(hand, uv, [_camera()] * 3, start[:, :3], start[:, 3:], world=w)
        assert fit["detected"].tolist() == [True, False, True] and np.isnan(fit["residual_px"][1])
        errors[name] = float((bone_angle_cosines(torch.tensor(_keypoints_of(hand, fit))) - want)[[0, 2]].abs().max())
    # the bend toward the camera that 2-D points leave open (measured on three seeds: the largest
    # cosine error 0.08 -> 0.04, 0.19 -> 0.11, 0.16 -> 0.06; here, with frame 1 gone, 0.064 -> 0.045)
    assert errors["3d"] < 0.1 and errors["3d"] < 0.85 * errors["2d"], errors


def test_missing_frames_are_interpolated_between_detections_and_held_outside():
    from scipy.spatial.transform import Rotation

    from warpavatar.data.hand_fit import fill_missing_frames

    T = 6
    detected = np.array([False, True, False, False, True, False])
    axis = np.array([0.0, 0.6, 0.8])
    rotation = np.zeros((T, 3))
    rotation[1], rotation[4] = 0.2 * axis, 1.1 * axis
    pose = np.zeros((T, 45))
    pose[1], pose[4] = 0.1, 0.4
    translation = np.zeros((T, 3))
    translation[1], translation[4] = [0.0, 0.0, 0.4], [0.03, 0.0, 0.5]
    r, p, tr, status = fill_missing_frames(rotation, pose, translation, detected)
    assert status == ["missing", "detected", "interpolated", "interpolated", "detected", "missing"]
    # about one axis, slerp is a linear ramp of the angle
    for t, angle in ((2, 0.5), (3, 0.8)):
        assert np.allclose(Rotation.from_rotvec(r[t]).as_rotvec(), angle * axis, atol=1e-9)
    assert np.allclose(p[2], 0.2) and np.allclose(tr[3], [0.02, 0.0, 0.4666666666666667])
    assert np.array_equal(r[0], r[1]) and np.array_equal(tr[5], tr[4])  # held, not extrapolated
    # nothing detected: every frame missing, values unchanged
    r0, _, _, status0 = fill_missing_frames(rotation, pose, translation, np.zeros(T, bool))
    assert status0 == ["missing"] * T and np.array_equal(r0, rotation)


# ---- depth ---------------------------------------------------------------------------------------
def _face_and_hand(hand_z):
    """The procedural head facing the camera, its face centred on the optical axis about 0.45 m
    away, and the right hand held flat before its cheek, palm to the camera, fingers up, the
    wrist joint at depth ``hand_z``: models and params of one frame."""
    from scipy.spatial.transform import Rotation

    from warpavatar.models.procedural_hand import build_procedural_hand
    from warpavatar.models.procedural_head import build_procedural_head

    head, hand = build_procedural_head(), build_procedural_hand(side="right")
    face = {"shape": np.zeros(head.shape_count), "expression": np.zeros((1, head.expression_count)),
            "pose": np.concatenate([[np.pi, 0.0, 0.0], np.zeros(12)])[None], "translation": np.array([[0.0, 0.305, 0.5]])}
    # the hand's fingers (+x) along the image's up (-y), its palm (-y) toward the camera (-z)
    to_camera = np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
    hand_p = {"shape": np.zeros(hand.shape_count), "rotation": Rotation.from_matrix(to_camera).as_rotvec()[None],
              "pose": np.zeros((1, 45)), "translation": np.array([[-0.03, 0.08, hand_z]])}
    return head, hand, face, hand_p


def _hand_mask(hand, params, camera):
    from warpavatar.data.frame_depth import posed_vertices
    from warpavatar.ops.raycast import render

    return render([(posed_vertices(hand, params, expression=False).float(), hand.faces)], [camera]).mask.numpy()


def test_a_hand_behind_the_face_where_it_is_seen_in_front_is_moved_before_it():
    from warpavatar.data.frame_depth import FRONT_QUANTILE, _render_depth, order_hand_in_front, posed_vertices

    cam = _camera()
    head, hand, face, far = _face_and_hand(0.62)
    mask = _hand_mask(hand, far, cam)
    assert mask.sum() > 500
    moved, shift = order_hand_in_front(head, hand, face, far, [cam], mask, [0])
    assert shift[0] > 0.02
    after = dict(far, translation=moved)
    fd = _render_depth(posed_vertices(head, face, expression=True), head.faces, [cam])[0]
    hd = _render_depth(posed_vertices(hand, after, expression=False), hand.faces, [cam])[0]
    over = mask[0] & (fd > 0) & (hd > 0)
    assert np.quantile(hd[over] - fd[over], FRONT_QUANTILE) < 2e-3  # in front, up to the step's linearisation
    # its image stays put: the move is along the viewing ray
    ray = posed_vertices(hand, far, expression=False)[0].mean(0).numpy()
    step = moved[0] - far["translation"][0]
    assert np.linalg.norm(np.cross(ray / np.linalg.norm(ray), step)) < 1e-9
    # a hand already in front is left where it is; frames not listed are not touched
    near = dict(far, translation=np.array([[-0.03, 0.08, 0.30]]))
    same, none = order_hand_in_front(head, hand, face, near, [cam], _hand_mask(hand, near, cam), [0])
    assert np.array_equal(same, near["translation"]) and none[0] == 0.0
    untouched, zero = order_hand_in_front(head, hand, face, far, [cam], mask, [])
    assert np.array_equal(untouched, far["translation"]) and zero[0] == 0.0


def test_the_model_depth_estimate_is_the_models_render_inside_the_masks():
    from warpavatar.data.frame_depth import _render_depth, model_depth_estimate, posed_vertices

    cam = _camera()
    head, hand, face, hand_p = _face_and_hand(0.35)
    fd = _render_depth(posed_vertices(head, face, expression=True), head.faces, [cam])[0]
    hd = _render_depth(posed_vertices(hand, hand_p, expression=False), hand.faces, [cam])[0]
    hand_mask = cv2.dilate((hd > 0).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)  # a mask wider than the model
    face_mask = (fd > 0) & ~hand_mask
    face_mask[:, :8] = True  # a strip the face model misses
    est = model_depth_estimate(head, hand, face, hand_p, [cam], face_mask[None], hand_mask[None], [0])[0]
    assert est.dtype == np.float32
    assert np.allclose(est[(hd > 0)], hd[hd > 0], atol=1e-6)
    assert np.allclose(est[face_mask & (fd > 0)], fd[face_mask & (fd > 0)], atol=1e-6)
    assert np.all(est[hand_mask | face_mask] > 0) and np.all(est[~(hand_mask | face_mask)] == 0)
    # without a hand in the frame, the hand mask's pixels carry no depth
    no_hand = model_depth_estimate(head, hand, face, hand_p, [cam], face_mask[None], hand_mask[None], [])[0]
    assert np.all(no_hand[hand_mask & ~face_mask] == 0)


def test_sensor_depth_is_read_by_name_or_order_and_bad_maps_are_refused(tmp_path):
    from warpavatar.data.frame_depth import read_depth_png, sensor_depth_files

    def read_sensor_depth(folder, names, indices, size_wh):
        return [read_depth_png(f, size_wh) for f in sensor_depth_files(folder, names, indices)]

    ramp = (np.arange(48 * 64, dtype=np.uint16).reshape(48, 64) % 4000 + 300)
    named = tmp_path / "named"
    named.mkdir()
    for name in ("00000", "00002"):
        cv2.imwrite(str(named / f"{name}.png"), ramp)
    maps = read_sensor_depth(named, ["00000", "00002"], [0, 2], (128, 96))  # half-size maps, resized
    assert maps[0].shape == (96, 128) and maps[0].dtype == np.float32
    assert np.allclose(maps[0][::2, ::2], ramp / 1000.0)  # nearest neighbour: values kept, in metres
    ordered = tmp_path / "ordered"
    ordered.mkdir()
    for i in range(3):
        cv2.imwrite(str(ordered / f"depth_{i:03d}.png"), ramp + i)
    assert np.allclose(read_sensor_depth(ordered, ["00001"], [1], (64, 48))[0], (ramp + 1) / 1000.0)
    with pytest.raises(UserError, match="expected one per input frame"):
        read_sensor_depth(ordered, ["00005"], [5], (64, 48))
    with pytest.raises(UserError, match="aspect ratios differ"):
        read_sensor_depth(ordered, ["00001"], [1], (64, 64))
    eight = tmp_path / "eight"
    eight.mkdir()
    cv2.imwrite(str(eight / "00000.png"), (ramp % 255).astype(np.uint8))
    with pytest.raises(UserError, match="16-bit PNG"):
        read_sensor_depth(eight, ["00000"], [0], (64, 48))
    with pytest.raises(UserError, match="not a folder"):
        read_sensor_depth(tmp_path / "nowhere", ["00000"], [0], (64, 48))
