"""The video front end: frames in (warpavatar.data.video), MediaPipe landmarks and the 478 -> 68
table (warpavatar.data.detect), and `warpavatar preprocess` (warpavatar.data.preprocess).

References: the synthetic sequences' ground-truth landmarks projected through their cameras
(for the mapping table), poses made from known parameters (for the PnP placement), and a real
photograph (skimage's astronaut) for the whole command.
"""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from warpavatar.data.detect import FACE_OVAL, MEDIAPIPE_TO_IBUG68, MODEL_FILES, LandmarkDetector, find_model_file
from warpavatar.data.video import read_frames
from warpavatar.errors import UserError
from warpavatar.models.landmark_embedding import MEDIAPIPE_LAYOUT

from cli_helpers import cli_in_process as _cli_in_process


def _write_video(path, frames, fps=5):
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def _cli(*args, cwd, process: bool = False):
    cwd.mkdir(parents=True, exist_ok=True)
    if process:
        return subprocess.run([sys.executable, "-m", "warpavatar.cli", *map(str, args)], capture_output=True, text=True,
                              timeout=600, cwd=cwd)
    return _cli_in_process([str(a) for a in args], cwd)


def _one_line_error(proc, needle):
    assert proc.returncode == 2, proc.stderr[-1500:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-1500:]
    assert needle in lines[0], lines[0]


# ---- frames in ---------------------------------------------------------------------------------
def test_read_frames_range_stride_and_cap(tmp_path):
    frames = [np.full((24, 32, 3), 10 * i, np.uint8) for i in range(10)]
    video = _write_video(tmp_path / "v.mp4", frames)
    got = read_frames(video, start=2, stop=9, stride=3)
    assert got.indices == [2, 5, 8] and got.names == ["00002", "00005", "00008"] and got.images[0].shape == (24, 32, 3)
    assert abs(float(got.images[1].mean()) - 50.0) < 5.0  # frame 5, not 4 or 6 (40 or 60), through a lossy codec
    assert read_frames(video, max_frames=4).indices == [0, 1, 2, 3]
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in (3, 1, 2):
        cv2.imwrite(str(folder / f"img_{i}.png"), frames[i])
    assert [int(img.mean()) for img in read_frames(folder).images] == [10, 20, 30]  # name order


def test_read_frames_refuses_bad_input(tmp_path):
    with pytest.raises(UserError, match="no such video file or image folder"):
        read_frames(tmp_path / "missing.mp4")
    (tmp_path / "garbage.mp4").write_bytes(b"\x00not a video" * 50)
    with pytest.raises(UserError, match="garbage.mp4"):
        read_frames(tmp_path / "garbage.mp4")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="no images"):
        read_frames(tmp_path / "empty")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    cv2.imwrite(str(mixed / "a.png"), np.zeros((20, 20, 3), np.uint8))
    cv2.imwrite(str(mixed / "b.png"), np.zeros((24, 20, 3), np.uint8))
    with pytest.raises(UserError, match="same size"):
        read_frames(mixed)
    with pytest.raises(UserError, match="frame range"):
        read_frames(mixed, stride=0)


# ---- landmarks ---------------------------------------------------------------------------------
def test_the_tables_are_well_formed():
    assert len(MEDIAPIPE_TO_IBUG68) == 68 and len(set(MEDIAPIPE_TO_IBUG68)) == 68
    assert all(0 <= i < 478 for i in MEDIAPIPE_TO_IBUG68 + FACE_OVAL) and len(set(FACE_OVAL)) == len(FACE_OVAL)


@pytest.fixture(scope="module")
def synthetic_256(tmp_path_factory):
    from warpavatar.data.sequence import save_sequence
    from warpavatar.data.subject import make_subject
    from warpavatar.data.synth import generate_sequence

    seq = generate_sequence(make_subject(2), "chin_rest", frames=3, resolution=256, seed=4)
    return save_sequence(seq, tmp_path_factory.mktemp("synth") / "seq")


def test_mapped_landmarks_sit_on_the_ground_truth_features(synthetic_256):
    # the table's inner points (brows, nose, eyes, lips) land on the synthetic face's own iBUG-68
    # points: measured 1-11 px per point on a face ~110 px wide; a shifted or permuted table is off
    # by 10-60 px; the contour points (0-16) are compared loosely (their iBUG definition follows
    # the silhouette, a mesh point cannot)
    data = json.loads((synthetic_256 / "sequence.json").read_text())
    errors = []
    with LandmarkDetector(hand=False) as det:
        for fr in data["frames"]:
            img = cv2.cvtColor(cv2.imread(str(synthetic_256 / "images" / f"{fr['name']}.png")), cv2.COLOR_BGR2RGB)
            lm = det.detect(img)
            assert lm.face is not None and lm.face.shape == (478, 2)
            cam = fr["camera"]
            X = np.array(fr["ground_truth"]["landmarks_3d"]["face"]) @ np.array(cam["R"]).T + np.array(cam["t"])
            uv = np.stack([cam["fx"] * X[:, 0] / X[:, 2] + cam["cx"], cam["fy"] * X[:, 1] / X[:, 2] + cam["cy"]], 1)
            errors.append(np.linalg.norm(lm.face68() - uv, axis=1))
    e = np.median(np.array(errors), axis=0)
    assert np.median(e[17:]) < 6.0 and e[17:].max() < 20.0, np.round(e, 1)
    assert np.median(e[:17]) < 35.0
    # a table shifted by one point is far worse: the check can fail
    shifted = np.roll(np.array(MEDIAPIPE_TO_IBUG68), 1)
    assert shifted.tolist() != list(MEDIAPIPE_TO_IBUG68)


def test_model_files_are_verified_and_a_missing_one_is_named(tmp_path):
    assert find_model_file("face_landmarker.task").name == "face_landmarker.task"
    with pytest.raises(UserError, match=f"looked in {tmp_path}"):
        find_model_file("face_landmarker.task", tmp_path)
    (tmp_path / "hand_landmarker.task").write_bytes(b"not the model")
    with pytest.raises(UserError, match="SHA-256 differs"):
        find_model_file("hand_landmarker.task", tmp_path)
    assert set(MODEL_FILES) == {"face_landmarker.task", "hand_landmarker.task", "selfie_segmenter.tflite"}


def test_native_chatter_is_filtered_even_with_stderr_redirected(capfd):
    # MediaPipe's native code writes its INFO lines to descriptor 2, past sys.stderr: with
    # sys.stderr redirected (as the accuracy bench does) they must still be captured and dropped,
    # while a kept line reaches the redirected stream
    import contextlib
    import io
    import os

    from warpavatar.interop import native_stderr_filtered

    buf = io.StringIO()
    with contextlib.redirect_stderr(buf), native_stderr_filtered(lambda line: line.startswith("INFO")):
        os.write(2, b"INFO: [environment.cc:36] Creating LiteRT environment\nE0000 kept\n")
    assert "INFO" not in capfd.readouterr().err
    assert buf.getvalue() == "E0000 kept\n"


# ---- placement of the models from known parameters ----------------------------------------------
def test_pnp_placement_recovers_known_head_and_hand_poses():
    from warpavatar.data.preprocess import JAW, PALM, _pnp, _rest_points, _translation_for
    from warpavatar.models.procedural_hand import build_procedural_hand
    from warpavatar.models.procedural_head import build_procedural_head
    from warpavatar.tracking.tracker import pose_models

    head, hand = build_procedural_head(), build_procedural_hand(side="right")
    head_lmk, head_root, hand_kp, hand_root = _rest_points(head, hand)
    rng = np.random.default_rng(0)
    # a head turned 0.3 rad and flipped to face the camera (OpenCV: y down, z forward), 0.5 m away
    face_rot = np.array([np.pi, 0.0, 0.0]) + rng.normal(0, 0.15, 3)
    hand_rot = rng.normal(0, 0.6, 3)
    params = {"face": {"shape": np.zeros(head.shape_count), "expression": np.zeros((1, head.expression_count)),
                       "pose": np.concatenate([face_rot, np.zeros(12)])[None], "translation": np.array([[0.02, -0.01, 0.5]])},
              "hand": {"shape": np.zeros(hand.shape_count), "rotation": hand_rot[None], "pose": np.zeros((1, 45)),
                       "translation": np.array([[0.06, 0.03, 0.45]])}}
    with torch.no_grad():
        f, h = pose_models(head, hand, params, dtype=torch.float64)
    K = np.array([[300.0, 0, 128], [0, 300.0, 128], [0, 0, 1]])

    def project(X):
        return (X @ K.T)[:, :2] / X[:, 2:]

    inner = np.arange(68) >= JAW.stop
    rv, tv = _pnp(head_lmk[inner], project(f["landmarks"][0].numpy())[inner], K)
    assert np.allclose(cv2.Rodrigues(rv)[0], cv2.Rodrigues(face_rot)[0], atol=1e-5)
    assert np.allclose(_translation_for(rv, tv, head_root), params["face"]["translation"][0], atol=1e-5)
    rv, tv = _pnp(hand_kp[list(PALM)], project(h["landmarks"][0].numpy())[list(PALM)], K)
    assert np.allclose(cv2.Rodrigues(rv)[0], cv2.Rodrigues(hand_rot)[0], atol=1e-4)
    assert np.allclose(_translation_for(rv, tv, hand_root), params["hand"]["translation"][0], atol=1e-4)


def test_crop_box_smoothing_fills_missing_frames():
    from warpavatar.data.preprocess import _smooth

    values = np.array([[0.0], [1.0], [np.nan], [3.0], [4.0]])
    valid = np.isfinite(values[:, 0])
    assert np.allclose(_smooth(values, valid, 1)[:, 0], [0, 1, 2, 3, 4])
    jitter = np.array([[10.0], [30.0], [10.0], [30.0], [10.0], [30.0], [10.0]])
    smoothed = _smooth(jitter, np.ones(7, bool), 5)
    assert np.ptp(smoothed[2:-2]) < np.ptp(jitter) / 4


# ---- the command ----------------------------------------------------------------------------------
def test_preprocess_a_photograph(tmp_path):
    # skimage's astronaut as a one-frame video: a real face, no hand
    import skimage.data

    from warpavatar.data.sequence import load_sequence
    from warpavatar.tracking.outputs import models_for_sequence
    from warpavatar.tracking.tracker import initial_params, pose_models

    video = _write_video(tmp_path / "astronaut.mp4", [skimage.data.astronaut()], fps=1)
    cwd = tmp_path / "cwd"
    proc = _cli("preprocess", video, "--out", tmp_path / "seq", cwd=cwd)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not any(cwd.iterdir())
    seq = load_sequence(tmp_path / "seq")
    assert seq.frame_count == 1 and seq.width == seq.height == 256
    assert seq.meta["intrinsics"].startswith("estimated") and seq.meta["detected"] == {"face_frames": 1, "hand_frames": 0, "frames": 1}
    assert seq.face_masks[0].mean() > 0.2 and not seq.hand_masks[0].any()
    # the fitted head model (its landmarks embedded where MediaPipe puts them, as the sequence
    # records) projects onto MediaPipe's landmarks within 2 % of the face width (measured: inner
    # points 0.86 %, all 68 1.16 %; with the model's own embedding 1.1 % and 1.45 %; PnP alone 4.2 %)
    assert seq.meta["landmarks"]["face"] == MEDIAPIPE_LAYOUT
    head, hand = models_for_sequence(seq)
    with torch.no_grad():
        f, _ = pose_models(head, hand, initial_params(seq), dtype=torch.float64)
    cam = seq.cameras[0]
    X = f["landmarks"][0].numpy() @ cam.R.numpy().T + cam.t.numpy()
    uv = np.stack([cam.fx * X[:, 0] / X[:, 2] + cam.cx, cam.fy * X[:, 1] / X[:, 2] + cam.cy], 1)
    det = seq.landmarks_face[0]
    width = np.ptp(det[:, 0])
    error = np.linalg.norm(uv - det, axis=1)
    assert np.median(error[17:]) < 0.02 * width and np.median(error) < 0.02 * width
    assert abs(seq.meta["face_fit_residual_px"][0] - np.median(error)) < 0.2  # recorded: the same median (torch's lower middle, float32 posing here)
    # no hand anywhere: marked missing; depth: the fitted head's render inside the face mask, an estimate
    assert seq.meta["hand_frames"] == ["missing"] and seq.meta["depth"].startswith("estimate")
    assert seq.depth is None and seq.depth_estimate is not None
    inside = seq.depth_estimate[0][seq.face_masks[0]]
    assert np.all(inside > 0.1) and np.all(inside < 5.0) and np.all(seq.depth_estimate[0][~seq.face_masks[0]] == 0)
    # sensor depth (16-bit PNG in mm, here half the frame's size): cropped like the frame, in metres
    depth_dir = tmp_path / "depth"
    depth_dir.mkdir()
    ramp = (400 + np.arange(256)[None, :] + 2 * np.arange(256)[:, None]).astype(np.uint16)
    cv2.imwrite(str(depth_dir / "00000.png"), ramp)
    proc = _cli("preprocess", video, "--out", tmp_path / "seq_depth", "--depth", depth_dir, cwd=cwd)
    assert proc.returncode == 0, proc.stderr[-2000:]
    with_depth = load_sequence(tmp_path / "seq_depth")
    assert with_depth.meta["depth"].startswith("sensor") and np.array_equal(with_depth.depth, with_depth.depth_estimate)
    box = with_depth.meta["crop_boxes"][0]
    side = box[2] / 256
    v, u = 128, 128  # the crop's centre pixel, in the full 512 px frame and in the half-size map
    fu, fv = box[0] - box[2] / 2 + (u + 0.5) * side, box[1] - box[2] / 2 + (v + 0.5) * side
    assert abs(with_depth.depth[0, v, u] - ramp[int(fv / 2), int(fu / 2)] / 1000.0) <= 0.0035  # within a source pixel's step
    # refusals: the output exists; --focal and --fov together; an 8-bit depth map (nothing written)
    _one_line_error(_cli("preprocess", video, "--out", tmp_path / "seq", cwd=cwd), "already exists")
    _one_line_error(_cli("preprocess", video, "--out", tmp_path / "s2", "--focal", 500, "--fov", 60, cwd=cwd), "at most one")
    cv2.imwrite(str(depth_dir / "00000.png"), (ramp % 256).astype(np.uint8))
    _one_line_error(_cli("preprocess", video, "--out", tmp_path / "s3", "--depth", depth_dir, cwd=cwd), "16-bit PNG")
    assert not (tmp_path / "s3").exists()


def test_the_frames_face_stands_in_where_the_crop_loses_it(tmp_path, monkeypatch):
    # the face landmarker found in the full frame but not in the head's crop (measured on
    # synthetic palm presses): the full frame's points, mapped into the crop, are the frame's
    # landmarks. Here the crop's detection is made to fail (the call without the hand landmarker)
    import skimage.data

    from warpavatar.data.detect import Landmarks
    from warpavatar.data.preprocess import preprocess
    from warpavatar.data.sequence import load_sequence

    original = LandmarkDetector.detect

    def crop_finds_no_face(self, image, *, face=True, hand=True):
        if face and not hand:  # preprocess's call on the crop
            return Landmarks()
        return original(self, image, face=face, hand=hand)

    monkeypatch.setattr(LandmarkDetector, "detect", crop_finds_no_face)
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "00000.png"), cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2BGR))
    seq = load_sequence(preprocess(folder, tmp_path / "seq", resolution=128, progress=False))
    lm = seq.landmarks_face[0]
    assert seq.meta["detected"]["face_frames"] == 1 and np.isfinite(lm).all()
    assert lm.min() > 0 and lm.max() < 128 and np.ptp(lm[:, 0]) > 40  # the face inside the crop, at the crop's scale
    assert seq.meta["face_fit_residual_px"][0] < 0.02 * np.ptp(lm[:, 0])


def test_preprocess_refuses_a_video_without_a_face_and_missing_models(tmp_path):
    rng = np.random.default_rng(0)
    video = _write_video(tmp_path / "noise.mp4", [rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for _ in range(3)])
    cwd = tmp_path / "cwd"
    _one_line_error(_cli("preprocess", video, "--out", tmp_path / "seq", cwd=cwd), "no face found")
    (tmp_path / "models").mkdir()
    _one_line_error(_cli("preprocess", video, "--out", tmp_path / "seq", "--models", tmp_path / "models", cwd=cwd), "face_landmarker.task")
    assert not (tmp_path / "seq").exists() and not any(cwd.iterdir())


def test_head_mask_follows_the_silhouette(synthetic_256):
    # GrabCut from the face oval against the true head silhouette (measured IoU 0.85-1.00 over these
    # frames, the lowest where the hand covers the chin, for the hard and the easy subject alike; the
    # oval polygon alone 0.54-0.61, which would carve the avatar's head down to the face)
    from warpavatar.data.preprocess import _head_mask
    from warpavatar.data.sequence import load_sequence

    seq = load_sequence(synthetic_256)
    with LandmarkDetector(hand=False) as det:
        for t in range(seq.frame_count):
            lm = det.detect(seq.images[t])
            oval = lm.face[list(FACE_OVAL)]
            # compared off the hand: GrabCut cannot tell the hand's skin from the face's, which is
            # why preprocess removes the detected hand's pixels from the face mask
            off_hand = ~seq.hand_masks[t]
            truth = seq.face_masks[t] & off_hand
            mask = _head_mask(seq.images[t], oval) & off_hand
            polygon = np.zeros(truth.shape, np.uint8)
            cv2.fillPoly(polygon, [np.round(oval).astype(np.int32)], 1)
            polygon = polygon.astype(bool) & off_hand
            iou = (mask & truth).sum() / (mask | truth).sum()
            iou_polygon = (polygon & truth).sum() / (polygon | truth).sum()
            assert iou > 0.8 and iou > iou_polygon + 0.2, (t, iou, iou_polygon)


def test_masks_leave_out_what_the_segmenter_calls_background():
    # a hand of spread fingers on skin-coloured background: GrabCut cannot part them, so the hand
    # mask stays near the grown hull; a person map that says "background" between the fingers
    # takes those pixels out (but never the bones themselves); the head mask likewise
    from warpavatar.data.preprocess import HAND_BONES, NOT_PERSON, _hand_mask, _head_mask

    image = np.full((128, 128, 3), (200, 150, 120), np.uint8)
    wrist = np.array([64.0, 110.0])
    points = [wrist]
    for k, angle in enumerate(np.radians([-60, -30, 0, 30, 60])):  # five straight fingers, fanned
        d = np.array([np.sin(angle), -np.cos(angle)])
        base = wrist + 25 * d if k else wrist + 12 * d
        points += [base + 12 * j * d for j in range(4)]
    points = np.array(points)
    person = np.zeros((128, 128), np.float32)
    for a, b in HAND_BONES:  # the segmenter's person: the fingers, 5 px wide
        cv2.line(person, tuple(np.round(points[a]).astype(int)), tuple(np.round(points[b]).astype(int)), 1.0, 5)
    plain, guided = _hand_mask(image, points), _hand_mask(image, points, person)
    gap = (person < NOT_PERSON) & plain  # hull pixels the segmenter calls background
    assert gap.sum() > 300, gap.sum()
    bones = _bones(points, HAND_BONES, 128)
    assert not (guided & gap & ~bones).any() and (guided & bones).sum() == bones.sum()
    assert guided.sum() < 0.6 * plain.sum()
    # the head: pixels outside the inner oval the segmenter calls background leave the mask
    theta = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    oval = np.stack([64 + 30 * np.cos(theta), 64 + 40 * np.sin(theta)], 1)
    face_only = np.zeros((128, 128), np.float32)
    cv2.ellipse(face_only, (64, 64), (27, 36), 0, 0, 360, 1.0, -1)
    assert _head_mask(image, oval, face_only).sum() < _head_mask(image, oval).sum()
    assert not (_head_mask(image, oval, face_only) & (face_only < NOT_PERSON) & ~_inner(oval, 0.85, 128)).any()


def _bones(points, bones, size):
    """The bones drawn as preprocess's certain-hand seeds (1 px wide at this palm size)."""
    from warpavatar.data.preprocess import _bone_seed_width

    out = np.zeros((size, size), np.uint8)
    width = _bone_seed_width(points)
    for a, b in bones:
        cv2.line(out, tuple(int(x) for x in np.round(points[a])), tuple(int(x) for x in np.round(points[b])), 1, width)
    return out.astype(bool)


def _inner(oval, factor, size):
    out = np.zeros((size, size), np.uint8)
    c = oval.mean(0)
    cv2.fillPoly(out, [np.round(c + factor * (oval - c)).astype(np.int32)], 1)
    return out.astype(bool)


# ---- the head fitted to landmarks ----------------------------------------------------------------
def _known_head_landmarks(seed=0, frames=2):
    """Landmarks [T, 68, 2] of the procedural head posed with known random parameters, the
    cameras, the parameters, and the PnP start of each frame."""
    from warpavatar.camera import PinholeCamera
    from warpavatar.data.preprocess import JAW, _pnp, _rest_points, _translation_for
    from warpavatar.models.procedural_hand import build_procedural_hand
    from warpavatar.models.procedural_head import build_procedural_head

    head = build_procedural_head()
    rng = np.random.default_rng(seed)
    shape = 0.7 * rng.standard_normal(head.shape_count)
    expression = 0.5 * rng.standard_normal((frames, head.expression_count))
    pose = np.zeros((frames, 15))
    pose[:, :3] = np.array([np.pi, 0.0, 0.0]) + 0.15 * rng.standard_normal((frames, 3))
    pose[:, 6] = 0.1 * rng.random(frames)  # jaw opening
    translation = np.array([0.0, 0.0, 0.55]) + 0.02 * rng.standard_normal((frames, 3))
    with torch.no_grad():
        out = head(shape=torch.tensor(shape)[None].expand(frames, -1).float(), expression=torch.tensor(expression).float(),
                   pose=torch.tensor(pose).float(), skinning="torch")
    points = out.landmarks.double().numpy() + translation[:, None]
    cams = [PinholeCamera(fx=420.0, fy=420.0, cx=128.0, cy=128.0, width=256, height=256, R=np.eye(3), t=np.zeros(3)) for _ in range(frames)]
    uv = np.stack([points[..., 0] / points[..., 2] * 420.0 + 128.0, points[..., 1] / points[..., 2] * 420.0 + 128.0], -1)
    head_lmk, head_root, _, _ = _rest_points(head, build_procedural_hand())
    K = np.array([[420.0, 0, 128], [0, 420.0, 128], [0, 0, 1]])
    starts = []
    for t in range(frames):
        rv, tv = _pnp(head_lmk[JAW.stop:], uv[t, JAW.stop:], K)
        starts.append(np.concatenate([rv, _translation_for(rv, tv, head_root)]))
    return head, uv, cams, {"shape": shape, "expression": expression, "pose": pose, "translation": translation}, np.stack(starts)


def test_head_fit_recovers_known_landmarks_from_the_pnp_start():
    from warpavatar.data.face_fit import fit_head_to_landmarks

    head, uv, cams, truth, start = _known_head_landmarks(seed=1)
    noisy = uv + np.random.default_rng(2).normal(0, 0.3, uv.shape)
    fit = fit_head_to_landmarks(head, noisy, cams, start[:, :3], start[:, 3:])
    with torch.no_grad():
        out = head(shape=torch.tensor(fit["shape"])[None].expand(2, -1).float(), expression=torch.tensor(fit["expression"]).float(),
                   pose=torch.tensor(fit["pose"]).float(), skinning="torch")
    p = out.landmarks.double().numpy() + fit["translation"][:, None]
    got = np.stack([p[..., 0] / p[..., 2] * 420.0 + 128.0, p[..., 1] / p[..., 2] * 420.0 + 128.0], -1)
    start_error = np.median(np.abs(start[:, :3] - truth["pose"][:, :3]))
    # on the clean landmarks (not the noisy targets): inner points within a pixel, the face's
    # rotation closer to the truth than PnP's start
    assert np.median(np.linalg.norm(got - uv, axis=-1)[:, 17:]) < 1.0
    assert np.median(np.abs(fit["pose"][:, :3] - truth["pose"][:, :3])) <= start_error + 1e-3
    assert np.all(fit["residual_px"] < 1.5)


def test_head_fit_across_the_axis_angle_seam_of_a_head_facing_the_camera():
    # five frames of a head facing the camera (about pi about x, the seam of axis-angle), its PnP
    # starts written once as cv2 gives them and once with the middle frames on the other side of
    # the seam (the same rotations): both fits land on the landmarks and the true rotations, and
    # the returned rotations are continuous (before R_ref, the second differences between the
    # two representations dragged the middle frames off by tens of degrees)
    import cv2

    from warpavatar.data.face_fit import fit_head_to_landmarks
    from warpavatar.data.keypoint_fit import continuous_axis_angle

    head, uv, cams, truth, start = _known_head_landmarks(seed=4, frames=5)
    flipped = start.copy()
    for t in (1, 2, 3):
        r = flipped[t, :3]
        flipped[t, :3] = r - 2 * np.pi * r / np.linalg.norm(r)
    def angle(a, b):
        R = cv2.Rodrigues(a)[0].T @ cv2.Rodrigues(b)[0]
        return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))

    fits = []
    for begin in (start, flipped):
        fit = fit_head_to_landmarks(head, uv, cams, begin[:, :3], begin[:, 3:])
        assert np.all(fit["residual_px"] < 1.5), fit["residual_px"]
        # within 5 deg of the truth (shape and 50 expression coefficients are fitted too: measured 1-3.4 deg)
        assert all(angle(fit["pose"][t, :3], truth["pose"][t, :3]) < 5.0 for t in range(5))
        assert np.abs(np.diff(fit["pose"][:, :3], axis=0)).max() < 0.8  # no 2 pi jumps between frames
        fits.append(fit)
    assert all(angle(fits[0]["pose"][t, :3], fits[1]["pose"][t, :3]) < 0.5 for t in range(5))  # the seam changes nothing
    r = np.array([[np.pi - 0.05, 0, 0], [-(np.pi - 0.03), 0, 0]])  # 0.08 rad apart, written 6.2 apart
    assert np.allclose(continuous_axis_angle(r)[1], [np.pi + 0.03, 0, 0])


def test_head_fit_is_not_pulled_by_landmarks_the_hand_displaces():
    from warpavatar.data.face_fit import fit_head_to_landmarks

    head, uv, cams, _, start = _known_head_landmarks(seed=3, frames=1)
    moved = uv.copy()
    cheek = [31, 32, 48, 49, 59, 60, 67]  # the lower left face, under a pressing hand
    moved[0, cheek] += np.array([25.0, -15.0])
    fit = fit_head_to_landmarks(head, moved, cams, start[:, :3], start[:, 3:])
    with torch.no_grad():
        out = head(shape=torch.tensor(fit["shape"])[None].float(), expression=torch.tensor(fit["expression"]).float(),
                   pose=torch.tensor(fit["pose"]).float(), skinning="torch")
    p = out.landmarks.double().numpy()[0] + fit["translation"][0]
    got = np.stack([p[:, 0] / p[:, 2] * 420.0 + 128.0, p[:, 1] / p[:, 2] * 420.0 + 128.0], -1)
    others = [k for k in range(17, 68) if k not in cheek]
    assert np.median(np.linalg.norm(got[others] - uv[0, others], axis=-1)) < 1.5
    # the displaced points are followed far less than the 29 px they were moved
    assert np.median(np.linalg.norm(got[cheek] - moved[0, cheek], axis=-1)) > 10.0


def test_preprocess_finds_the_hand_of_a_filmed_press_and_scores_it(tmp_path):
    # the front end against ground truth (warpavatar.bench.preprocess_accuracy at a small size):
    # a two-finger press filmed with the "scene" framing, only its RGB frames given to preprocess.
    # The hand comes from the full frame (the head's crop shows only the fingers on the face).
    # Measured: face 3/3, hand 3/3 of visible, face 2-D 1.8 px, hand 2-D 4.5 px, face IoU 0.96
    from warpavatar.bench.preprocess_accuracy import _to_full, format_table, run
    from warpavatar.data.preprocess import _crop

    # the score's crop-to-frame mapping inverts the crop's: a marked pixel lands where it was
    frame = np.zeros((40, 60), np.uint8)
    frame[13, 37] = 255
    box = (30.0, 20.0, 32.0)
    crop = _crop(frame, box, 64, nearest=True)[0]
    v, u = np.argwhere(crop == 255).mean(0) + 0.5  # continuous centre of the marked crop pixels
    assert np.allclose(_to_full(np.array([u, v]), box, 64), [37.5, 13.5], atol=0.3)

    rows = run(["two_finger_press"], [1], frames=3, resolution=256, framing="scene", out=tmp_path, log=lambda line: None)
    (row,) = rows
    assert row["face_found"] == 3 and row["face_found_visible"] == row["face_visible"] == 3 and row["hand_visible"] == 3 and row["hand_found_visible"] >= 2, row
    assert row["face_px"] < 4.0 and row["hand_px"] < 10.0 and row["face_iou"] > 0.85, row
    assert (tmp_path / "two_finger_press_s1.png").is_file()
    assert "two_finger_press s1" in format_table(rows)


def test_ground_truth_carried_into_the_camera_frame_poses_the_same_models():
    # the bench scores a preprocessed sequence (world = its camera's frame, frames = crops) against
    # the synthetic truth moved there: the moved hand parameters pose the hand onto the moved gt
    # vertices, the moved head parameters put its joints where the camera sees them, and the 2-D
    # points land where the crop puts the frame's pixels
    import types

    from warpavatar.bench.preprocess_accuracy import ground_truth_in_camera
    from warpavatar.data.subject import make_subject
    from warpavatar.data.synth import generate_sequence
    from warpavatar.tracking.tracker import pose_models

    syn = generate_sequence(make_subject(2), "palm_cheek", frames=3, resolution=48, seed=2)
    boxes = [[20.0, 22.0, 30.0], [21.0, 22.5, 31.0], [22.0, 23.0, 32.0]]
    prep = types.SimpleNamespace(meta={"crop_boxes": boxes}, width=64)
    moved = ground_truth_in_camera(syn, prep)
    cam = syn.cameras[0]
    Rc, tc = cam.R.numpy(), cam.t.numpy()
    models = (syn.subject.head, syn.subject.hand)
    with torch.no_grad():
        head_world, _ = pose_models(*models, {"face": syn.ground_truth.face, "hand": syn.ground_truth.hand})
        head_cam, hand_cam = pose_models(*models, {"face": moved.face, "hand": moved.hand})
    hand = hand_cam["vertices"].double().numpy()
    assert np.abs(hand - moved.hand_vertices).max() < 2e-5
    assert np.abs(moved.hand_vertices - (syn.ground_truth.hand_vertices @ Rc.T + tc)).max() < 1e-5
    joints_world = head_world["joints"].double().numpy()
    joints_cam = head_cam["joints"].double().numpy()
    assert np.abs(joints_cam - (joints_world @ Rc.T + tc)).max() < 2e-5
    t, (cu, cv, side) = 1, boxes[1]
    expect = (syn.ground_truth.landmarks_face_2d[t] - [cu - side / 2, cv - side / 2]) * (64 / side)
    assert np.allclose(moved.landmarks_face_2d[t], expect)
