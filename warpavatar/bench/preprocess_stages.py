"""Benchmark: ``warpavatar preprocess`` stage by stage on the CPU, in frames per second.

The frames are skimage's astronaut photograph (512 px, a real face, no hand) shifted by a few
pixels per frame, as a short video; the hand stages, which need a hand the detector finds, run on
keypoints of the procedural hand posed with known parameters (the same for every frame count).

Rows (``items`` = frames, so ``items/s`` is frames per second):

* ``detect:full-frame face+hand`` / ``detect:hand second look`` (the face's square and the
  mirrored frame, taken where the frame shows no hand: here every frame) / ``detect:crop face`` /
  ``detect:selfie segmenter``: MediaPipe's landmarkers and segmenter;
* ``masks:head (GrabCut)`` (guided by the segmenter): reference, the face-oval polygon it starts from;
* ``fit:head`` (all frames at once): reference, per-frame PnP, the placement it refines;
* ``fit:hand`` (keypoint IK, all frames at once): reference, per-frame palm PnP;
* ``depth:models' estimate``: the occlusion order and the rendered depth;
* ``preprocess`` end to end (video file in, sequence folder out).
"""

from __future__ import annotations

import contextlib
import io
import pathlib
import sys
import tempfile

import numpy as np

from .common import BenchRow, time_call

__all__ = ["cases"]


def _frames(count: int) -> list[np.ndarray]:
    import skimage.data

    base = skimage.data.astronaut()
    return [np.roll(base, (2 * (i % 5), 3 * (i % 4)), axis=(0, 1)) for i in range(count)]


def cases(device: str, quick: bool) -> list[BenchRow]:
    import cv2
    import torch

    from ..camera import PinholeCamera
    from ..data.detect import FACE_OVAL, LandmarkDetector
    from ..data.face_fit import fit_head_to_landmarks
    from ..data.frame_depth import model_depth_estimate, order_hand_in_front
    from ..data.hand_fit import fit_hand_to_keypoints
    from ..data.preprocess import JAW, PALM, _crop, _crop_boxes, _hand_second_look, _head_mask, _pnp, _rest_points, _translation_for, preprocess
    from ..models.procedural_hand import build_procedural_hand, sample_hand_pose
    from ..models.landmark_embedding import MEDIAPIPE_LAYOUT, for_face_landmarks
    from ..models.procedural_head import build_procedural_head

    if device != "cpu":
        print("bench preprocess: the front end runs on the CPU only; timing it there", file=sys.stderr, flush=True)
    T = 4 if quick else 16
    frames = _frames(T)
    rows = []
    with LandmarkDetector(segmenter=True) as det:
        full = [det.detect(f).face for f in frames]
        t = time_call(lambda: [det.detect(f) for f in frames], "cpu", repeats=1, warmup=0)
        rows.append(BenchRow("detect:full-frame face+hand", f"T={T} 512 px", T, t, "-", None))
        # the photograph has no hand: every frame takes the second look (face square, mirror)
        t = time_call(lambda: [_hand_second_look(det, f, face) for f, face in zip(frames, full)], "cpu", repeats=1, warmup=0)
        rows.append(BenchRow("detect:hand second look", f"T={T} 512 px", T, t, "-", None))
        boxes = _crop_boxes(full, frames[0].shape[:2], 1.6, 5)
        cropped = [_crop(f, b, 256) for f, b in zip(frames, boxes)]
        crops = [c[0] for c in cropped]
        lms = [det.detect(c, hand=False) for c in crops]
        t = time_call(lambda: [det.detect(c, hand=False) for c in crops], "cpu", repeats=1, warmup=0)
        rows.append(BenchRow("detect:crop face", f"T={T} 256 px", T, t, "-", None))
        persons = [det.person(c) for c in crops]
        t = time_call(lambda: [det.person(c) for c in crops], "cpu", repeats=1, warmup=0)
        rows.append(BenchRow("detect:selfie segmenter", f"T={T} 256 px", T, t, "-", None))
    ovals = [lm.face[list(FACE_OVAL)] for lm in lms]

    def polygons():
        for oval in ovals:
            m = np.zeros((256, 256), np.uint8)
            cv2.fillPoly(m, [np.round(oval).astype(np.int32)], 1)

    t = time_call(lambda: [_head_mask(c, o, m) for c, o, m in zip(crops, ovals, persons)], "cpu", repeats=1, warmup=0)
    rows.append(BenchRow("masks:head (GrabCut)", f"T={T} 256 px", T, t, "face-oval polygon (cv2.fillPoly)", time_call(polygons, "cpu")))

    head, hand = for_face_landmarks(build_procedural_head(), MEDIAPIPE_LAYOUT), build_procedural_hand(side="right")
    head_lmk, head_root, hand_kp, hand_root = _rest_points(head, hand)
    # the crops' cameras as preprocess makes them under its 60 deg estimate
    f_full = 512 / (2 * np.tan(np.radians(30)))
    cams = [PinholeCamera(fx=f_full * sc, fy=f_full * sc, cx=(256 - u0) * sc, cy=(256 - v0) * sc, width=256, height=256,
                          R=np.eye(3), t=np.zeros(3)) for _, sc, u0, v0 in cropped]
    Ks = [np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1.0]]) for c in cams]
    lm68 = np.stack([lm.face68() for lm in lms])

    def head_pnp():
        return [_pnp(head_lmk[JAW.stop:], lm68[i, JAW.stop:], Ks[i]) for i in range(T)]

    starts = [(rv, _translation_for(rv, tv, head_root)) for rv, tv in head_pnp()]
    rot, trans = np.stack([s[0] for s in starts]), np.stack([s[1] for s in starts])
    t = time_call(lambda: fit_head_to_landmarks(head, lm68, cams, rot, trans), "cpu", repeats=1, warmup=1)
    rows.append(BenchRow("fit:head (300 Adam steps)", f"T={T}", T, t, "per-frame PnP (cv2.solvePnP)", time_call(head_pnp, "cpu")))
    face = fit_head_to_landmarks(head, lm68, cams, rot, trans)

    # a hand held before the cheek, its keypoints projected: what a detection would give
    pose = sample_hand_pose(hand, 1, torch.Generator().manual_seed(0)).double()
    pose[0, :3] = torch.tensor([0.3, 2.6, 0.2], dtype=torch.float64)
    with torch.no_grad():
        X = hand.double()(shape=torch.zeros(1, hand.shape_count, dtype=torch.float64), pose=pose, skinning="torch").landmarks[0].numpy()
    root = face["translation"].mean(0) + head_root
    X = X + root + np.array([0.05, 0.0, -0.1])
    uv = np.stack([(X @ K.T)[:, :2] / X[:, 2:] for K in Ks])

    def hand_pnp():
        return [_pnp(hand_kp[list(PALM)], uv[i][list(PALM)], Ks[i]) for i in range(T)]

    hs = [(rv, _translation_for(rv, tv, hand_root)) for rv, tv in hand_pnp()]
    hrot, htrans = np.stack([s[0] for s in hs]), np.stack([s[1] for s in hs])
    t = time_call(lambda: fit_hand_to_keypoints(hand, uv, cams, hrot, htrans), "cpu", repeats=1, warmup=1)
    rows.append(BenchRow("fit:hand (keypoint IK)", f"T={T}", T, t, "per-frame palm PnP (cv2.solvePnP)", time_call(hand_pnp, "cpu")))
    fit = fit_hand_to_keypoints(hand, uv, cams, hrot, htrans)
    face_params = {k: face[k] for k in ("shape", "expression", "pose", "translation")}
    hand_params = {k: fit[k] for k in ("shape", "rotation", "pose", "translation")}
    face_masks = np.stack([_head_mask(c, o, m) for c, o, m in zip(crops, ovals, persons)])
    hand_masks = np.zeros_like(face_masks)
    ids = list(range(T))

    def depth():
        order_hand_in_front(head, hand, face_params, hand_params, cams, hand_masks, ids)
        return model_depth_estimate(head, hand, face_params, hand_params, cams, face_masks, hand_masks, ids)

    t = time_call(depth, "cpu", repeats=1, warmup=1)
    rows.append(BenchRow("depth:models' estimate", f"T={T} 256 px", T, t, "-", None))

    with tempfile.TemporaryDirectory() as tmp:
        video = pathlib.Path(tmp) / "clip.mp4"
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10, (512, 512))
        for fr in frames:
            writer.write(cv2.cvtColor(fr, cv2.COLOR_RGB2BGR))
        writer.release()
        out = pathlib.Path(tmp) / "seq"

        def whole():
            with contextlib.redirect_stdout(io.StringIO()):
                preprocess(video, out, overwrite=True, progress=False)

        rows.append(BenchRow("preprocess (end to end)", f"T={T} 512 -> 256 px", T, time_call(whole, "cpu", repeats=1, warmup=0), "-", None))
    return rows
