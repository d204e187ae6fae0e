"""The hand model fitted to detected hand keypoints over a whole video (keypoint inverse kinematics).

:func:`fit_hand_to_keypoints` optimises, batched over all frames with torch Adam, one shape for
the sequence and per frame the global rotation (about the wrist), the 45 articulation values
(projected onto the model's joint limits after every step) and the translation, so that the
model's 21 OpenPose keypoints project onto the detected ones:

    E = Σ_t,k v_tk ρ(|π(x_tk) − u_tk| / s_t)  +  λ_w Σ_t,(a,b) v_t (cos∠_ab(x_t) − cos∠_ab(w_t))²
        +  λ_s |β|²  +  λ_p Σ_t |θ_t|²  +  λ_r Σ_t |Δ²(r_t, θ_t, t_t)|²

with π the frame's camera, ρ the Cauchy loss log(1 + r²) at a scale s_t of a fraction of the
detected hand's extent, v_tk = 0 for undetected keypoints and frames, and ∠_ab the angles between
consecutive bones of each finger and between neighbouring fingers' proximal bones, compared with
those of the detector's metric 3-D points w_t (MediaPipe's world landmarks) where given. Angles
are invariant to the rotation, translation and scale of those points, whose frame and size the
detector only guesses; they carry what 2-D points cannot: how far a finger bends toward or away
from the camera. The shape prior holds the hand's size at the model's mean, which fixes the
depth that a single view cannot (a hand twice as large twice as far looks the same).

:func:`fill_missing_frames` then gives the frames without a detection a hand: interpolated
(rotation by slerp, articulation and translation linearly) where detections lie on both sides,
held at the nearest detection and marked ``missing`` otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .keypoint_fit import CameraBatch, RotationsAboutMean, cosine_schedule, median_residual_px, robust_keypoint_loss, second_difference

__all__ = ["HandFitConfig", "fit_hand_to_keypoints", "fill_missing_frames", "bone_angle_cosines", "MIN_KEYPOINTS"]

MIN_KEYPOINTS = 8  # a frame with fewer detected keypoints does not constrain the 51 per-frame values

# OpenPose hand layout: 0 wrist, then per finger (thumb, index, middle, ring, pinky) base -> tip
_CHAINS = [[0, 1 + 4 * f, 2 + 4 * f, 3 + 4 * f, 4 + 4 * f] for f in range(5)]
_BONE_PAIRS = [((c[i], c[i + 1]), (c[i + 1], c[i + 2])) for c in _CHAINS for i in range(3)]
_BONE_PAIRS += [((_CHAINS[f][1], _CHAINS[f][2]), (_CHAINS[f + 1][1], _CHAINS[f + 1][2])) for f in range(1, 4)]


@dataclass
class HandFitConfig:
    iterations: int = 300  # Adam steps
    # 0.03 rad per step: the articulation travels up to 1.75 rad from the flat start (0.01 left
    # fingers half-bent on known poses: 22 mm keypoint error where 0.03 reaches 10 mm)
    learning_rate: float = 0.03
    robust_scale: float = 0.03  # fraction of the detected keypoints' extent at which the Cauchy loss bends
    world_weight: float = 2.0  # λ_w on the bone-angle cosines of the detector's 3-D points
    shape_prior: float = 1e-2  # λ_s on the shape coefficients (one unit: one stated change, e.g. +5 % size)
    pose_prior: float = 1e-3  # λ_p per frame on the articulation [rad⁻²]: a relaxed hand where the image says nothing
    smoothness: float = 1.0  # λ_r on second differences (rotations, articulation in rad; translation in units of the hand's size / focal)


def bone_angle_cosines(points: torch.Tensor) -> torch.Tensor:
    """[..., 18] cosines of the angles between consecutive bones of each finger (15) and between
    the proximal bones of neighbouring fingers (index-middle, middle-ring, ring-pinky) of
    OpenPose hand keypoints [..., 21, 3]."""
    def bone(a, b):
        d = points[..., b, :] - points[..., a, :]
        return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-9)

    return torch.stack([(bone(*p) * bone(*q)).sum(-1) for p, q in _BONE_PAIRS], dim=-1)


def fit_hand_to_keypoints(hand, keypoints: np.ndarray, cameras: list, rotation: np.ndarray, translation: np.ndarray, *,
                          world: np.ndarray | None = None, config: HandFitConfig | None = None) -> dict:
    """Fit ``hand`` (MANO layout, with joint limits) to ``keypoints`` [T, 21, 2] (NaN: undetected)
    seen by ``cameras`` [T], starting from ``rotation`` [T, 3] and ``translation`` [T, 3] (the
    PnP placement, any value in frames without a detection). ``world`` [T, 21, 3] (NaN where
    none): the detector's metric 3-D keypoints. Frames with fewer than :data:`MIN_KEYPOINTS`
    detected keypoints carry no data term. Returns numpy {"shape" [S], "rotation" [T, 3],
    "pose" [T, 45], "translation" [T, 3], "residual_px" [T] (median distance of the detected
    keypoints to the fitted ones), "detected" [T] bool (frames with a data term)}."""
    cfg = config or HandFitConfig()
    dt = torch.float64
    kp = torch.as_tensor(np.asarray(keypoints, dtype=np.float64), dtype=dt)
    T = kp.shape[0]
    visible = torch.isfinite(kp).all(-1)
    detected = visible.sum(1) >= MIN_KEYPOINTS
    visible &= detected[:, None]
    target = torch.where(visible[..., None], kp, torch.zeros_like(kp))
    cams = CameraBatch(cameras)
    extent = torch.stack([(kp[t, visible[t]].max(0).values - kp[t, visible[t]].min(0).values).norm() if detected[t] else torch.tensor(1.0, dtype=dt)
                          for t in range(T)])
    scale = (cfg.robust_scale * extent).clamp_min(1e-3)[:, None]
    w = visible.to(dt)
    if world is not None:
        wp = torch.as_tensor(np.asarray(world, dtype=np.float64), dtype=dt)
        world_ok = torch.isfinite(wp).all(-1).all(-1) & detected
        world_cos = bone_angle_cosines(torch.where(world_ok[:, None, None], wp, torch.zeros_like(wp)))
    else:
        world_ok = torch.zeros(T, dtype=torch.bool)

    hand64 = hand.to(dt)
    lo, hi = hand64.pose_lower[3:], hand64.pose_upper[3:]
    shape = torch.zeros(hand.shape_count, dtype=dt, requires_grad=True)
    # rotations about the detected frames' mean rotation, as the head's (keypoint_fit.RotationsAboutMean)
    about_mean = RotationsAboutMean(np.asarray(rotation, dtype=np.float64), use=detected.numpy())
    rot = torch.as_tensor(about_mean.omega, dtype=dt).clone().requires_grad_(True)
    art = torch.zeros(T, 45, dtype=dt).clamp(lo, hi).requires_grad_(True)
    trans = torch.as_tensor(np.asarray(translation, dtype=np.float64), dtype=dt).clone().requires_grad_(True)
    optimiser = torch.optim.Adam([shape, rot, art, trans], lr=cfg.learning_rate)
    schedule = cosine_schedule(optimiser, cfg.iterations)
    f_mean = cams.mean_focal
    size_scale = float(extent[detected].mean()) / f_mean if bool(detected.any()) and f_mean > 0 else 1.0
    rest = torch.zeros(45, dtype=dt).clamp(lo, hi)

    def keypoints_of(shape_, rot_, art_, trans_):
        out = hand64(shape=shape_[None].expand(T, -1), pose=torch.cat([rot_, art_], dim=1), skinning="torch")
        return about_mean.rotate(out.landmarks, out.joints[:, :1]) + trans_[:, None]

    for _ in range(int(cfg.iterations)):
        optimiser.zero_grad(set_to_none=True)
        x = keypoints_of(shape, rot, art, trans)
        data = robust_keypoint_loss(cams.project(x), target, w, scale)
        if bool(world_ok.any()):
            diff = (bone_angle_cosines(x) - world_cos)[world_ok]
            data = data + cfg.world_weight * diff.square().mean()
        prior = cfg.shape_prior * shape.square().sum() + cfg.pose_prior * (art - rest).square().sum() / T
        smooth = cfg.smoothness * (second_difference(rot) + second_difference(art) + second_difference(trans / size_scale)) / T
        (data + prior + smooth).backward()
        optimiser.step()
        schedule.step()
        with torch.no_grad():
            art.copy_(torch.maximum(torch.minimum(art, hi), lo))
    with torch.no_grad():
        residual = median_residual_px(cams.project(keypoints_of(shape, rot, art, trans)), target, visible)
    return {"shape": shape.detach().numpy().copy(), "rotation": about_mean.axis_angle(rot.detach().numpy()), "pose": art.detach().numpy().copy(),
            "translation": trans.detach().numpy().copy(), "residual_px": residual, "detected": detected.numpy().copy()}


def fill_missing_frames(rotation: np.ndarray, pose: np.ndarray, translation: np.ndarray, detected: np.ndarray):
    """Per-frame hand parameters for the frames without a detection.

    Between two detected frames: rotation by spherical linear interpolation, articulation and
    translation linearly; before the first and after the last detection: the nearest detected
    frame's values, marked ``missing`` (the hand may have left the view; nothing says where it
    went). Returns (rotation [T, 3], pose [T, 45], translation [T, 3], status [T] of
    "detected" / "interpolated" / "missing"). With no detection at all every frame is missing
    and the inputs come back unchanged."""
    from scipy.spatial.transform import Rotation, Slerp

    rotation, pose, translation = (np.array(a, dtype=np.float64, copy=True) for a in (rotation, pose, translation))
    detected = np.asarray(detected, dtype=bool)
    T = len(detected)
    have = np.flatnonzero(detected)
    status = np.where(detected, "detected", "missing").astype(object)
    if len(have) == 0:
        return rotation, pose, translation, list(status)
    idx = np.arange(T)
    inside = (idx > have[0]) & (idx < have[-1]) & ~detected
    if inside.any():
        slerp = Slerp(have.astype(float), Rotation.from_rotvec(rotation[have]))
        rotation[inside] = slerp(idx[inside].astype(float)).as_rotvec()
        for arr in (pose, translation):
            for d in range(arr.shape[1]):
                arr[inside, d] = np.interp(idx[inside], have, arr[have, d])
        status[inside] = "interpolated"
    for t in np.flatnonzero(~detected & ~inside):
        nearest = have[np.argmin(np.abs(have - t))]
        rotation[t], pose[t], translation[t] = rotation[nearest], pose[nearest], translation[nearest]
    return rotation, pose, translation, list(status)
