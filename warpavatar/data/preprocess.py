"""``warpavatar preprocess``: a phone video (or a folder of images) into a sequence folder.

Per frame, in order:

1. the frames are read (:func:`warpavatar.data.video.read_frames`: range, stride, cap);
2. MediaPipe's face landmarker finds the face in the full frame; a square crop around it
   (``crop_scale`` × the landmarks' extent), smoothed over time by a centred moving median and
   mean so that the crop follows the head without jitter, is resized to ``resolution``; frames
   without a face take the crop interpolated from their neighbours;
3. in the crop, the face (478 points, mapped to iBUG-68) is detected again at the working
   resolution (the full frame's detection, mapped into the crop, where this one fails); the
   hand (21 OpenPose points) is taken from the full frame, which shows all of it, mapped into
   the crop (its points may fall outside); where the full frame shows none, it is
   looked for again in a square around the face (``HAND_ROI_SCALE`` × its extent) and then in
   the mirrored frame;
4. masks: the face mask is the head's silhouette by GrabCut seeded from the face-oval polygon,
   the hand by GrabCut inside the grown convex hull of its 21 points, seeded from its bones;
   where MediaPipe's selfie segmenter sees no person, both are background; hand pixels are
   removed from the face mask;
5. cameras: OpenCV pinhole with ``focal`` [px of the full frame], or ``fov`` [deg, horizontal],
   else an estimate (a horizontal field of view of 60°, a phone camera's typical one), recorded
   in ``meta.intrinsics``; each frame's crop shifts and scales the principal point and focal;
   the world frame is the camera's (R = I, t = 0);
6. initial estimates: the head model placed by PnP of its iBUG-68 landmarks (without the jaw
   contour, whose iBUG points follow the silhouette; the landmarks embedded where MediaPipe puts
   them, :mod:`warpavatar.models.landmark_embedding`) on the detected ones, then fitted to all
   frames' landmarks at once (:func:`warpavatar.data.face_fit.fit_head_to_landmarks`: shared
   shape, per-frame expression, rotation, jaw and translation, robust to landmarks the hand
   hides, temporally smooth); the hand placed by PnP of its palm keypoints (wrist, the five
   finger bases; a detection over the face that this puts behind the head is dropped as false,
   ``meta.hand_rejected_frames``), then fitted by keypoint inverse kinematics to all frames' keypoints
   (:func:`warpavatar.data.hand_fit.fit_hand_to_keypoints`: shared shape, articulation within the
   joint limits, agreeing with the detector's 3-D bone angles); frames without a hand detection
   are interpolated between detected neighbours or held and marked missing
   (``meta.hand_frames``). These are what ``warpavatar track`` refines;
7. depth (:mod:`warpavatar.data.frame_depth`): a hand the fits put behind the face where the image
   shows it in front is moved toward the camera; the sequence's ``depth_estimate`` is the sensor
   depth of ``--depth DIR`` (also written as metric ``depth``) or else the fitted models' rendered
   depth, recorded in ``meta.depth``.

"""

from __future__ import annotations

import math
import pathlib
import sys
import time

import numpy as np

from ..errors import UserError

__all__ = ["preprocess", "ESTIMATED_FOV_DEG"]

ESTIMATED_FOV_DEG = 60.0  # horizontal field of view assumed when neither focal nor fov is given
JAW = slice(0, 17)  # iBUG-68 contour points, left out of the head's PnP
PALM = (0, 1, 5, 9, 13, 17)  # OpenPose wrist, thumb CMC, index / middle / ring / pinky bases
# A hand seen over the face cannot lie behind the head: a detection whose palm PnP puts the wrist
# more than this behind the head's root joint (about the head's depth, 0.2 m, less the root's
# ~0.08 m behind the face) is a false one (measured: the detector finding a "hand" in a cheek)
HAND_BEHIND_HEAD_M = 0.12
# a hand touching the face lies within about one face width of it: the square looked in again
# for a hand the full frame missed spans this many face extents
HAND_ROI_SCALE = 3.5
# the selfie segmenter's person probability below which a pixel is background for the masks'
# GrabCut (its probabilities are near 0 or 1 except along edges)
NOT_PERSON = 0.1


def _smooth(values: np.ndarray, valid: np.ndarray, window: int) -> np.ndarray:
    """[T, D] values filled where ``valid`` is False by linear interpolation (nearest at the
    ends), then a centred running median and mean over ``window`` frames."""
    T = len(values)
    idx = np.arange(T)
    out = np.empty_like(values, dtype=np.float64)
    for d in range(values.shape[1]):
        out[:, d] = np.interp(idx, idx[valid], values[valid, d])
    if window <= 1 or T < 3:
        return out
    half = window // 2
    med = np.stack([np.median(out[max(0, t - half): t + half + 1], axis=0) for t in range(T)])
    return np.stack([med[max(0, t - half): t + half + 1].mean(axis=0) for t in range(T)])


def _crop_boxes(faces: list, size_hw, crop_scale: float, window: int) -> np.ndarray:
    """[T, 3] (centre u, centre v, side) in full-frame pixels."""
    T = len(faces)
    boxes = np.zeros((T, 3))
    valid = np.array([f is not None for f in faces])
    for t, f in enumerate(faces):
        if f is not None:
            lo, hi = f.min(0), f.max(0)
            boxes[t] = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, max(hi - lo) * crop_scale]
    boxes = _smooth(boxes, valid, window)
    boxes[:, 2] = np.maximum(boxes[:, 2], 16.0)
    return boxes


def _crop(image: np.ndarray, box, resolution: int, *, nearest: bool = False) -> tuple[np.ndarray, float, float, float]:
    """The square ``box`` of ``image`` resized to ``resolution`` (outside the frame: 0), and
    (scale, u0, v0): crop position = (full position − (u0, v0)) · scale, in the continuous image
    frame of the cameras (pixel (col, row) covers [col, col + 1) × [row, row + 1)). ``nearest``:
    nearest-neighbour sampling (for depth maps, whose values must not mix across edges)."""
    import cv2

    cu, cv, side = box
    u0, v0 = cu - side / 2, cv - side / 2
    s = resolution / side
    # one affine warp does the crop, the padding and the resize; OpenCV's warp works on pixel
    # indices (centres at integers), hence the half-pixel terms: index' = s (index + 0.5 − u0) − 0.5
    A = np.array([[s, 0.0, (0.5 - u0) * s - 0.5], [0.0, s, (0.5 - v0) * s - 0.5]])
    flags = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    out = cv2.warpAffine(image, A, (resolution, resolution), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out, s, u0, v0


def _hand_second_look(detector, image: np.ndarray, face: np.ndarray | None):
    """The hand of a full frame in which the landmarker found none, or None: looked for again in a
    square around the face (``HAND_ROI_SCALE`` × the face's extent, where a hand touching the
    face must be), where it fills more of the palm detector's input, then in the mirrored frame.
    Returns :class:`~warpavatar.data.detect.Landmarks` in full-frame pixels (hand fields only).

    Measured on synthetic frames of the five kinds (seeds 1-6, 256 px, scene framing; 176 frames
    with a visible hand): the frame alone finds 158, with the face's square 164, with the mirror
    as well 165 (docs/experiments/2026-12-22-preprocess-landmark-embedding-hand-second-look.md)."""
    if face is not None:
        lo, hi = face.min(0), face.max(0)
        side = HAND_ROI_SCALE * float(max(hi - lo))
        # at least the palm detector's scale (a small ROI is enlarged), at most what it resolves
        size = int(np.clip(round(side), 256, 1024))
        roi, s, u0, v0 = _crop(image, ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, side), size)
        found = detector.detect(roi, face=False)
        if found.hand is not None:
            found.hand = found.hand / s + np.array([u0, v0])
            return found
    found = detector.detect_hand_mirrored(image)
    return found if found.hand is not None else None


def _head_mask(image: np.ndarray, oval: np.ndarray, person: np.ndarray | None = None) -> np.ndarray:
    """The head's silhouette (face, hair, ears, neck: what the avatar's mask loss compares its
    own silhouette with) by GrabCut, seeded from the face-oval polygon: inside 0.85 × the oval
    (about its centroid) certainly head, out to 1.25 × probably head, out to 1.8 × probably
    background, beyond that background; with ``person`` (the segmenter's probability [H, W]),
    pixels it gives below ``NOT_PERSON`` are background outside the inner oval. Measured on
    synthetic 256 px frames against the true silhouette: IoU 0.91-0.98, where the oval polygon
    alone scores 0.54-0.61."""
    import cv2

    centre = oval.mean(axis=0)
    seeds = np.full(image.shape[:2], cv2.GC_BGD, np.uint8)
    for factor, label in ((1.8, cv2.GC_PR_BGD), (1.25, cv2.GC_PR_FGD), (0.85, cv2.GC_FGD)):
        cv2.fillPoly(seeds, [np.round(centre + factor * (oval - centre)).astype(np.int32)], label)
    if person is not None:
        seeds[(person < NOT_PERSON) & (seeds != cv2.GC_FGD)] = cv2.GC_BGD
    background, foreground = np.zeros((1, 65)), np.zeros((1, 65))
    try:
        cv2.grabCut(np.ascontiguousarray(image[..., ::-1]), seeds, None, background, foreground, 5, cv2.GC_INIT_WITH_MASK)
    except cv2.error:  # a degenerate colour model (e.g. a flat image): the seeds' head region stands
        pass
    return (seeds == cv2.GC_FGD) | (seeds == cv2.GC_PR_FGD)


def _masks(lm, image: np.ndarray, person: np.ndarray | None = None):
    """(head mask, hand mask) [H, W] bool of one crop: the head silhouette by :func:`_head_mask`
    and the hand by :func:`_hand_mask`, both told where the segmenter sees no person (``person``,
    or None). The caller removes the hand's pixels from the head's once the hand detection is
    accepted."""
    from .detect import FACE_OVAL

    empty = np.zeros(image.shape[:2], bool)
    face = empty if lm.face is None else _head_mask(image, lm.face[list(FACE_OVAL)], person)
    return face, empty.copy() if lm.hand is None else _hand_mask(image, lm.hand, person)


# OpenPose-21 bones: each finger from the wrist, base to tip
HAND_BONES = tuple((0 if k % 4 == 0 else k, k + 1) for k in range(20))


def _bone_seed_width(points: np.ndarray) -> int:
    """Line width [px] of the bones drawn as certain hand: a twentieth of the palm's width."""
    return max(1, int(round(0.05 * float(np.linalg.norm(points[5] - points[17])))))


def _hand_mask(image: np.ndarray, points: np.ndarray, person: np.ndarray | None = None) -> np.ndarray:
    """The hand's pixels by GrabCut inside the keypoints' convex hull grown by a fifth of the
    palm's width (outside it: background): the bones drawn thin are certainly hand, drawn at a
    quarter of the palm's width (with the palm polygon) probably hand, the rest of the hull
    probably background. The hull alone (what this replaced) takes the background between spread
    fingers for hand; where the colour model cannot separate the hand from skin behind it the
    answer stays within the grown hull; with ``person``, pixels the segmenter gives below
    ``NOT_PERSON`` are background except on the thin bones. ``points`` [21, 2] crop pixels (may
    lie outside)."""
    import cv2

    H, W = image.shape[:2]
    palm = float(np.linalg.norm(points[5] - points[17]))  # index base to pinky base
    grow = max(1, int(round(0.2 * palm)))
    hull = np.zeros((H, W), np.uint8)
    cv2.fillPoly(hull, [cv2.convexHull(np.round(points).astype(np.float32)).astype(np.int32)], 1)
    hull = cv2.dilate(hull, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1)))
    seeds = np.where(hull > 0, cv2.GC_PR_BGD, cv2.GC_BGD).astype(np.uint8)
    pts = np.round(points).astype(np.int32)
    cv2.fillPoly(seeds, [pts[[0, 1, 5, 9, 13, 17]]], cv2.GC_PR_FGD)
    for width, label in ((max(2, int(round(0.25 * palm))), cv2.GC_PR_FGD), (_bone_seed_width(points), cv2.GC_FGD)):
        for a, b in HAND_BONES:
            cv2.line(seeds, tuple(int(x) for x in pts[a]), tuple(int(x) for x in pts[b]), int(label), width)
    seeds[hull == 0] = cv2.GC_BGD
    if person is not None:
        seeds[(person < NOT_PERSON) & (seeds != cv2.GC_FGD)] = cv2.GC_BGD
    if (seeds == cv2.GC_BGD).any() and ((seeds == cv2.GC_FGD) | (seeds == cv2.GC_PR_FGD)).any():
        background, foreground = np.zeros((1, 65)), np.zeros((1, 65))
        try:
            cv2.grabCut(np.ascontiguousarray(image[..., ::-1]), seeds, None, background, foreground, 5, cv2.GC_INIT_WITH_MASK)
        except cv2.error:  # a degenerate colour model: the seeds stand
            pass
    return ((seeds == cv2.GC_FGD) | (seeds == cv2.GC_PR_FGD)) & (hull > 0)


def _pnp(model_points: np.ndarray, image_points: np.ndarray, K: np.ndarray):
    """(rotation vector, translation) of the model frame in the camera frame, or None."""
    import cv2

    ok_rows = np.all(np.isfinite(image_points), axis=1)
    if ok_rows.sum() < 6:
        return None
    obj, img = model_points[ok_rows].astype(np.float64), image_points[ok_rows].astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_EPNP)
    if not ok:
        return None
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, rvec, tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or tvec[2, 0] <= 0:
        return None
    return rvec[:, 0], tvec[:, 0]


def _rest_points(head, hand):
    """The head's 68 landmarks and the hand's 21 keypoints at rest (zero parameters) [m], and
    their root joints [3]."""
    import torch

    with torch.no_grad():
        f = head(shape=torch.zeros(1, head.shape_count), expression=torch.zeros(1, head.expression_count), pose=torch.zeros(1, 15),
                 skinning="torch")
        h = hand(shape=torch.zeros(1, hand.shape_count), pose=torch.zeros(1, 48), skinning="torch")
    return (f.landmarks[0].double().numpy(), f.joints[0, 0].double().numpy(), h.landmarks[0].double().numpy(),
            h.joints[0, 0].double().numpy())


def _translation_for(rvec, tvec, root):
    """The params translation t that puts a model posed with global rotation ``rvec`` about its
    root joint where PnP put it: R (x − J0) + J0 + t = R x + tvec, so t = tvec − J0 + R J0."""
    import cv2

    R = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    return np.asarray(tvec) - root + R @ root


def _fill_nearest(values: list, default: np.ndarray) -> np.ndarray:
    """[T, D]: each None replaced by the nearest frame's value (``default`` when none has one)."""
    have = [t for t, v in enumerate(values) if v is not None]
    if not have:
        return np.tile(default, (len(values), 1))
    return np.stack([values[min(have, key=lambda h: abs(h - t))] for t in range(len(values))])


def preprocess(input_path, out, *, resolution: int = 256, start: int = 0, stop: int | None = None, stride: int = 1,
               max_frames: int | None = None, focal: float | None = None, fov: float | None = None, models_dir=None,
               crop_scale: float = 1.6, smooth_window: int = 5, depth_dir=None, segmentation: bool = True,
               flame=None, flame_landmarks=None, flame_masks=None, mano=None,
               overwrite: bool = False, progress: bool = True) -> pathlib.Path:
    """Turn ``input_path`` (video file or image folder) into the sequence folder ``out``.

    ``resolution``: side of the square frames [px]; ``focal`` [px] / ``fov`` [deg]: the camera's
    horizontal focal length or field of view, when known; ``crop_scale``: the crop's side over the
    face landmarks' extent; ``depth_dir``: sensor depth maps (:func:`~warpavatar.data.frame_depth.sensor_depth_files`);
    ``segmentation``: guide the masks by MediaPipe's selfie segmenter; ``flame`` (with
    ``flame_landmarks`` and ``flame_masks``) / ``mano``: the user's FLAME / MANO files to fit
    instead of the procedural models, recorded in ``meta["parametric_models"]``
    (:func:`~warpavatar.models.loading.model_record`).
    Returns ``out``."""
    from ..camera import PinholeCamera
    from ..models.landmark_embedding import MEDIAPIPE_LAYOUT
    from ..models.loading import MODELS_META_KEY, load_models, model_record
    from ..progress import ProgressBar
    from .detect import LandmarkDetector
    from .face_fit import fit_head_to_landmarks
    from .frame_depth import model_depth_estimate, order_hand_in_front, read_depth_png, sensor_depth_files
    from .hand_fit import fill_missing_frames, fit_hand_to_keypoints
    from .sequence import Sequence, save_sequence
    from .video import read_frames

    if not 32 <= int(resolution) <= 2048:
        raise UserError(f"--resolution: expected 32..2048 pixels, got {resolution}")
    if focal is not None and fov is not None:
        raise UserError("--focal and --fov: give at most one")
    if focal is not None and not (math.isfinite(focal) and focal > 0):
        raise UserError(f"--focal: expected a positive number of pixels, got {focal}")
    if fov is not None and not (math.isfinite(fov) and 1.0 <= fov <= 170.0):
        raise UserError(f"--fov: expected 1..170 degrees, got {fov}")
    out = pathlib.Path(out)
    if out.exists() and not overwrite:
        raise UserError(f"--out: {out} already exists (pass --overwrite to replace it)")
    # the model files are read (and a bad one refused) before the minutes of detection
    models = model_record(flame=flame, flame_landmarks=flame_landmarks, flame_masks=flame_masks, mano=mano)
    t0 = time.perf_counter()
    frames = read_frames(input_path, start=start, stop=stop, stride=stride, max_frames=max_frames)
    T = len(frames.images)
    H, W = frames.images[0].shape[:2]
    if focal is not None:
        f_full, intrinsics = float(focal), "given (--focal)"
    elif fov is not None:
        f_full, intrinsics = W / (2.0 * math.tan(math.radians(fov) / 2.0)), "given (--fov)"
    else:
        f_full, intrinsics = W / (2.0 * math.tan(math.radians(ESTIMATED_FOV_DEG) / 2.0)), f"estimated ({ESTIMATED_FOV_DEG:g} deg horizontal)"
    cx_full, cy_full = W / 2.0, H / 2.0  # principal point at the image centre
    # the depth files are found (and refused) before the minutes of detection; each is read when its frame is cropped
    sensor = None if depth_dir is None else sensor_depth_files(depth_dir, frames.names, frames.indices)
    if sensor is not None:
        read_depth_png(sensor[0], (W, H))

    bar = ProgressBar(2 * T, label="preprocess", enabled=progress)
    with LandmarkDetector(models_dir=models_dir, segmenter=segmentation) as detector:
        full = []  # the full frames' detections: the face for the crop, the hand for itself
        for t, img in enumerate(frames.images):
            lm = detector.detect(img)
            if lm.hand is None:
                again = _hand_second_look(detector, img, lm.face)
                if again is not None:
                    lm.hand, lm.hand_world, lm.handedness = again.hand, again.hand_world, again.handedness
            full.append(lm)
            bar.update(t + 1, text="finding the face and the hand")
        full_faces = [lm.face for lm in full]
        if all(f is None for f in full_faces):
            raise UserError(f"{input_path}: no face found in any of the {T} frames")
        boxes = _crop_boxes(full_faces, (H, W), crop_scale, smooth_window)
        images, face_masks, hand_masks, lm_face, lm_hand, hand_world, cameras, sides = [], [], [], [], [], [], [], []
        depth = []
        found = {"face": 0, "hand": 0}
        for t, img in enumerate(frames.images):
            crop, s, u0, v0 = _crop(img, boxes[t], resolution)
            # the hand comes from the full frame, which shows all of it; the head's crop often cuts
            # it to the fingers on the face (measured on synthetic pokes: found in the frame,
            # missed in the crop)
            lm = detector.detect(crop, hand=False)
            if lm.face is None and full[t].face is not None:
                # the full frame's face where the crop's detection failed (measured on synthetic
                # palm presses: found in the frame, missed in the crop in 3 of 12 frames)
                lm.face = (full[t].face - np.array([u0, v0])) * s
                lm.face_z = None if full[t].face_z is None else full[t].face_z * s
            if full[t].hand is not None:
                lm.hand = (full[t].hand - np.array([u0, v0])) * s
                lm.hand_world, lm.handedness = full[t].hand_world, full[t].handedness
            fm, hm = _masks(lm, crop, detector.person(crop) if segmentation else None)
            images.append(crop)
            face_masks.append(fm)
            hand_masks.append(hm)
            lm_face.append(lm.face68())
            lm_hand.append(lm.hand if lm.hand is not None else np.full((21, 2), np.nan))
            hand_world.append(lm.hand_world if lm.hand_world is not None else np.full((21, 3), np.nan))
            if sensor is not None:
                depth.append(_crop(read_depth_png(sensor[t], (W, H)), boxes[t], resolution, nearest=True)[0])
            sides.append(lm.handedness)
            found["face"] += lm.face is not None
            found["hand"] += lm.hand is not None
            cameras.append(PinholeCamera(fx=f_full * s, fy=f_full * s, cx=(cx_full - u0) * s, cy=(cy_full - v0) * s,
                                         width=resolution, height=resolution, R=np.eye(3), t=np.zeros(3)))
            bar.update(T + t + 1, text=f"landmarks (face {found['face']}, hand {found['hand']})")
    bar.close()

    side = max(("right", "left"), key=lambda x: sides.count(x)) if any(sides) else "right"
    # the procedural head's landmarks where MediaPipe puts them (warpavatar.models.landmark_embedding),
    # not where the iBUG definition does: the per-feature offsets between the two turn into head
    # pitch; a FLAME head keeps the user's (iBUG) embedding, docs/preprocess.md says what that costs
    head, hand = load_models(models, hand_side=side, face_layout=MEDIAPIPE_LAYOUT)
    head_lmk, head_root, hand_kp, hand_root = _rest_points(head, hand)
    inner = np.arange(68) >= JAW.stop
    face_poses, hand_poses = [], []
    for t in range(T):
        c = cameras[t]
        K = np.array([[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]])
        fp = _pnp(head_lmk[inner], lm_face[t][inner], K)
        face_poses.append(None if fp is None else np.concatenate([fp[0], _translation_for(fp[0], fp[1], head_root)]))
        hp = _pnp(hand_kp[list(PALM)], lm_hand[t][list(PALM)], K) if np.isfinite(lm_hand[t]).all() else None
        hand_poses.append(None if hp is None else np.concatenate([hp[0], _translation_for(hp[0], hp[1], hand_root)]))
    if all(p is None for p in face_poses):
        raise UserError(f"{input_path}: the head model could not be placed in any frame (too few face landmarks)")
    face_fill = _fill_nearest(face_poses, np.zeros(6))
    rejected = []
    for t in range(T):
        if hand_poses[t] is None:
            continue
        keypoints = np.round(lm_hand[t]).astype(int).clip(0, resolution - 1)
        over_face = face_masks[t][keypoints[:, 1], keypoints[:, 0]].any()
        hand_z, face_z = hand_poses[t][5] + hand_root[2], face_fill[t, 5] + head_root[2]  # roots' camera depth (R = I, t = 0)
        if over_face and hand_z > face_z + HAND_BEHIND_HEAD_M:
            hand_poses[t], lm_hand[t], hand_world[t] = None, np.full((21, 2), np.nan), np.full((21, 3), np.nan)
            hand_masks[t] = np.zeros_like(hand_masks[t])
            rejected.append(t)
    face_masks = [f & ~h for f, h in zip(face_masks, hand_masks)]
    # the head model over the whole video: shared shape, per-frame expression, rotation, jaw, translation
    face = fit_head_to_landmarks(head, np.stack(lm_face), cameras, face_fill[:, :3], face_fill[:, 3:])
    face_params = {"shape": face["shape"], "expression": face["expression"], "pose": face["pose"], "translation": face["translation"]}
    if any(p is not None for p in hand_poses):
        # keypoint inverse kinematics from the palm's PnP placement: shared shape, articulation within the limits
        hand_fill = _fill_nearest(hand_poses, np.zeros(6))
        fit = fit_hand_to_keypoints(hand, np.stack(lm_hand), cameras, hand_fill[:, :3], hand_fill[:, 3:], world=np.stack(hand_world))
        rotation, articulation, translation, hand_status = fill_missing_frames(fit["rotation"], fit["pose"], fit["translation"],
                                                                                fit["detected"])
        hand_params = {"shape": fit["shape"], "rotation": rotation, "pose": articulation, "translation": translation}
        hand_residual = fit["residual_px"]
    else:
        # without any hand detection the hand waits beside the head, out of contact (recorded in meta)
        beside = face_fill[:, 3:] + np.array([0.25, 0.0, 0.0])
        hand_params = {"shape": np.zeros(hand.shape_count), "rotation": np.zeros((T, 3)), "pose": np.zeros((T, 45)), "translation": beside}
        hand_status, hand_residual = ["missing"] * T, np.full(T, np.nan)
    seen = [t for t in range(T) if hand_status[t] == "detected"]
    masks_face, masks_hand = np.stack(face_masks), np.stack(hand_masks)
    hand_params["translation"], hand_shift = order_hand_in_front(head, hand, face_params, hand_params, cameras, masks_hand, seen)
    if sensor is not None:
        depth_map = np.stack(depth).astype(np.float32)
        depth_estimate, depth_source = depth_map, f"sensor ({depth_dir}, 16-bit PNG in mm)"
    else:
        with_hand = [t for t in range(T) if hand_status[t] != "missing"]
        depth_map = None
        depth_estimate = model_depth_estimate(head, hand, face_params, hand_params, cameras, masks_face, masks_hand, with_hand)
        depth_source = "estimate: the fitted models' metric sizes and the occlusion order (not a measurement)"
    estimate = {"face": face_params, "hand": hand_params}
    meta = {
        "name": pathlib.Path(str(input_path)).stem, "source": "warpavatar.preprocess", "input": str(input_path),
        "input_frames": frames.indices, "input_size": [W, H], "fps": frames.fps, "intrinsics": intrinsics,
        "focal_full_frame_px": f_full, "crop_boxes": boxes.round(3).tolist(), "hand_side": side,
        "landmarks": {"face": MEDIAPIPE_LAYOUT, "hand": "openpose21 (MediaPipe hand landmarker)"},
        "detected": {"face_frames": found["face"], "hand_frames": found["hand"], "frames": T},
        "estimated": {"face_frames": sum(p is not None for p in face_poses), "hand_frames": sum(p is not None for p in hand_poses)},
        "hand_rejected_frames": rejected,
        "face_fit_residual_px": [round(float(r), 3) for r in face["residual_px"]],
        "hand_frames": hand_status,
        "hand_fit_residual_px": [None if not np.isfinite(r) else round(float(r), 3) for r in hand_residual],
        "hand_moved_in_front_m": [round(float(x), 5) for x in hand_shift],
        "depth": depth_source,
        "segmentation": "MediaPipe selfie segmenter + GrabCut" if segmentation else "GrabCut from the landmarks (--no-segmentation)",
        "models": detector.model_files,
        MODELS_META_KEY: models,
    }
    seq = Sequence(images=np.stack(images), face_masks=masks_face, hand_masks=masks_hand, cameras=cameras,
                   frame_names=list(frames.names), landmarks_face=np.stack(lm_face), landmarks_hand=np.stack(lm_hand),
                   depth=depth_map, depth_estimate=depth_estimate, estimate=estimate, meta=meta)
    save_sequence(seq, out, overwrite=overwrite)
    if progress:
        print(f"preprocess: {T} frames in {time.perf_counter() - t0:.1f} s; face in {found['face']}, hand in {found['hand']}; "
              f"intrinsics {intrinsics}", file=sys.stderr)
    return out
