"""Depth for a preprocessed sequence: sensor depth maps, or an estimate from the fitted models.

With sensor depth (``preprocess --depth DIR``: 16-bit PNGs in millimetres, one per input frame,
as phone LiDAR / TrueDepth captures export them) the maps are cropped like the frames (nearest
neighbour, so no depth is mixed across an occlusion edge; 0 stays "no measurement") and written
as the sequence's metric ``depth`` and as its ``depth_estimate``, which tracking reads.

Without it, the depth a single view leaves open is taken from two facts:

1. metric sizes: the head and hand models have a person's size, so their fitted placement
   already puts each at a depth (a hand twice as large twice as far looks the same; the models'
   mean sizes decide);
2. occlusion order: where the hand is seen over the face (a hand-mask pixel where the face model
   also projects), the hand is in front. :func:`order_hand_in_front` moves a hand that the two
   fits put behind the face toward the camera along its viewing ray until it is in front at
   90 % of those pixels.

:func:`model_depth_estimate` then renders the two models (z-depth, metres) into the face and
hand masks, every mask pixel the model misses taking its nearest rendered pixel of the same
part. It is written as ``depth_estimate`` (tracking treats it as affine-ambiguous and calibrates
it), never as ``depth``: it is a guess made of the models, not a measurement.
"""

from __future__ import annotations

import pathlib

import numpy as np
import torch

from ..errors import UserError

__all__ = ["sensor_depth_files", "read_depth_png", "posed_vertices", "order_hand_in_front", "model_depth_estimate", "FRONT_QUANTILE"]

FRONT_QUANTILE = 0.9  # the fraction of hand-over-face pixels at which the hand must be in front


def sensor_depth_files(folder, names: list, indices: list) -> list[pathlib.Path]:
    """The depth PNG of each selected frame: the one whose stem is the frame's name if every
    frame has one, else the folder's sorted PNGs indexed by the frames' input indices."""
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise UserError(f"--depth: {folder} is not a folder of 16-bit PNG depth maps")
    files = sorted(f for f in folder.iterdir() if f.suffix.lower() == ".png")
    by_stem = {f.stem: f for f in files}
    if all(n in by_stem for n in names):
        return [by_stem[n] for n in names]
    if files and max(indices) < len(files):
        return [files[i] for i in indices]
    raise UserError(f"--depth: {folder} holds {len(files)} PNG files; expected one per input frame "
                    f"(named like the frames, e.g. {names[0]}.png, or at least {max(indices) + 1} in order)")


def read_depth_png(path, size_wh) -> np.ndarray:
    """One sensor depth map as [H, W] float32 metres (0: no measurement) at the frames' size
    ``size_wh`` (resized nearest-neighbour; the aspect ratio must match within 2 %)."""
    import cv2

    W, H = size_wh
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
        what = "unreadable" if raw is None else f"{raw.dtype} with {1 if raw.ndim == 2 else raw.shape[2]} channel(s)"
        raise UserError(f"{path}: expected a single-channel 16-bit PNG of depth in millimetres, got {what}")
    h, w = raw.shape
    if abs(w / h - W / H) > 0.02 * (W / H):
        raise UserError(f"{path}: depth map is {w}x{h}, the frames {W}x{H}: the aspect ratios differ")
    if (w, h) != (W, H):
        raw = cv2.resize(raw, (W, H), interpolation=cv2.INTER_NEAREST)
    return raw.astype(np.float32) / 1000.0


def posed_vertices(model, params: dict, *, expression: bool) -> torch.Tensor:
    """[T, V, 3] world vertices of a head (``expression``: True; params shape, expression, pose,
    translation) or hand (params shape, rotation, pose, translation) in the sequence format's
    convention: LBS, then + translation."""
    dt = torch.float64
    m = model.to(dt)
    T = len(params["translation"])
    shape = torch.as_tensor(np.asarray(params["shape"]), dtype=dt)[None].expand(T, -1)
    with torch.no_grad():
        if expression:
            out = m(shape=shape, expression=torch.as_tensor(np.asarray(params["expression"]), dtype=dt),
                    pose=torch.as_tensor(np.asarray(params["pose"]), dtype=dt), skinning="torch")
        else:
            pose = np.concatenate([np.asarray(params["rotation"]), np.asarray(params["pose"])], axis=1)
            out = m(shape=shape, pose=torch.as_tensor(pose, dtype=dt), skinning="torch")
    return out.vertices + torch.as_tensor(np.asarray(params["translation"]), dtype=dt)[:, None]


def _render_depth(vertices: torch.Tensor, faces: torch.Tensor, cameras: list) -> np.ndarray:
    from ..ops.raycast import render

    return render([(vertices.float(), faces)], cameras).depth.numpy()


def order_hand_in_front(head, hand, face_params: dict, hand_params: dict, cameras: list, hand_masks: np.ndarray,
                        frames, *, passes: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The hand translations [T, 3] with every frame of ``frames`` (ids) whose hand lies behind
    the face where the image shows it in front moved toward the camera along the viewing ray of
    its centre (so that its image stays where the keypoints put it), and the distance each frame
    moved [T] (m; 0 where none was needed). The move is linear in depth while the hand's image
    grows as it comes closer, so it is repeated up to ``passes`` times."""
    translation = np.array(hand_params["translation"], dtype=np.float64, copy=True)
    shift = np.zeros(len(translation))
    frames = [int(t) for t in frames]
    if not frames:
        return translation, shift
    face_depth = _render_depth(posed_vertices(head, face_params, expression=True)[frames], head.faces, [cameras[t] for t in frames])
    local = posed_vertices(hand, hand_params, expression=False)[frames] - torch.as_tensor(translation[frames])[:, None]
    for i, t in enumerate(frames):
        c = cameras[t]
        R, tc = np.asarray(c.R, dtype=np.float64), np.asarray(c.t, dtype=np.float64)
        start = translation[t].copy()
        for _ in range(int(passes)):
            vertices = local[i] + torch.as_tensor(translation[t])
            hand_depth = _render_depth(vertices[None], hand.faces, [c])[0]
            over = hand_masks[t] & (face_depth[i] > 0) & (hand_depth > 0)
            if over.sum() < 4:
                break
            behind = float(np.quantile(hand_depth[over] - face_depth[i][over], FRONT_QUANTILE))
            if behind <= 0.0:
                break
            ray = R @ vertices.mean(0).numpy() + tc  # camera frame; Δz = −behind brings the quantile to the face
            translation[t] += R.T @ (-behind * ray / ray[2])
        shift[t] = float(np.linalg.norm(translation[t] - start))
    return translation, shift


def _fill_from_nearest(values: np.ndarray, known: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """``values`` with every ``wanted`` pixel that is not ``known`` set to its nearest known pixel's value."""
    from scipy.ndimage import distance_transform_edt

    if not known.any():
        return np.where(wanted, 0.0, values)
    _, (rows, cols) = distance_transform_edt(~known, return_indices=True)
    return np.where(wanted & ~known, values[rows, cols], values)


def model_depth_estimate(head, hand, face_params: dict, hand_params: dict, cameras: list, face_masks: np.ndarray,
                         hand_masks: np.ndarray, hand_frames) -> np.ndarray:
    """[T, H, W] float32 z-depth [m] of the fitted models inside the face and hand masks (0
    elsewhere); the hand's only in ``hand_frames``."""
    face_depth = _render_depth(posed_vertices(head, face_params, expression=True), head.faces, cameras)
    hand_depth = _render_depth(posed_vertices(hand, hand_params, expression=False), hand.faces, cameras)
    out = np.zeros(face_depth.shape, np.float32)
    with_hand = np.zeros(len(cameras), bool)
    with_hand[[int(t) for t in hand_frames]] = True
    for t in range(len(cameras)):
        face = _fill_from_nearest(face_depth[t], face_depth[t] > 0, face_masks[t])
        depth = np.where(face_masks[t], face, 0.0)
        if with_hand[t]:
            hand_t = _fill_from_nearest(hand_depth[t], hand_depth[t] > 0, hand_masks[t])
            depth = np.where(hand_masks[t], hand_t, depth)
        out[t] = depth
    return out
