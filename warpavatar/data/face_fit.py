"""The head model fitted to detected 2-D face landmarks over a whole video.

:func:`fit_head_to_landmarks` optimises, batched over all frames with torch Adam, one shape for
the sequence and per frame the expression, the global rotation, the jaw rotation and the
translation, so that the model's iBUG-68 landmarks project onto the detected ones:

    E = Σ_t,k w_k v_tk ρ(|π(x_tk) − u_tk| / s)  +  λ_s |β|²  +  λ_e Σ_t |ψ_t|²  +  λ_j Σ_t |θ_jaw,t|²
        + λ_r Σ_t |Δ²(θ_t, t_t, ψ_t)|²

with π the frame's camera, s a robust scale of 2 % of the detected face width, ρ the Cauchy
loss log(1 + r²) (so that a landmark the hand hides, and that the detector still places, is
followed less the farther it lies from the model: residual-based down-weighting), v_tk = 0 for
undetected landmarks (visibility), w_k = 0.3 on the jaw contour (the iBUG contour follows the
silhouette, which a mesh point cannot; docs/preprocess.md) and 1 elsewhere, and Δ² second
differences over frames (temporal smoothness; none for fewer than three frames).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .keypoint_fit import CameraBatch, RotationsAboutMean, cosine_schedule, median_residual_px, robust_keypoint_loss, second_difference

__all__ = ["HeadFitConfig", "fit_head_to_landmarks"]


@dataclass
class HeadFitConfig:
    iterations: int = 300  # Adam steps
    learning_rate: float = 0.01
    robust_scale: float = 0.02  # fraction of the face width at which the Cauchy loss bends
    contour_weight: float = 0.3  # weight of the 17 jaw-contour landmarks against the inner ones
    shape_prior: float = 1e-3  # λ_s on the shape coefficients (unit-variance blend shapes)
    expression_prior: float = 1e-3  # λ_e per frame
    jaw_prior: float = 1e-2  # λ_j per frame [rad⁻²]
    smoothness: float = 1.0  # λ_r on second differences (rotations in rad, translation in units of the face width / focal)


def fit_head_to_landmarks(head, landmarks: np.ndarray, cameras: list, rotation: np.ndarray, translation: np.ndarray, *,
                          config: HeadFitConfig | None = None) -> dict:
    """Fit ``head`` (FLAME layout: 5 joints, jaw = joint 2) to ``landmarks`` [T, 68, 2] (NaN:
    undetected) seen by ``cameras`` [T], starting from global ``rotation`` [T, 3] (axis-angle)
    and ``translation`` [T, 3] (the PnP placement). Returns numpy {"shape" [S], "expression"
    [T, E], "pose" [T, 15], "translation" [T, 3], "residual_px" [T] (median distance of the
    detected landmarks to the fitted ones)}."""
    cfg = config or HeadFitConfig()
    dt = torch.float64
    lm = torch.as_tensor(np.asarray(landmarks, dtype=np.float64), dtype=dt)
    T = lm.shape[0]
    visible = torch.isfinite(lm).all(-1)
    target = torch.where(visible[..., None], lm, torch.zeros_like(lm))
    cams = CameraBatch(cameras)
    widths = torch.stack([(lm[t, visible[t], 0].max() - lm[t, visible[t], 0].min()) if visible[t].any() else torch.tensor(1.0, dtype=dt)
                          for t in range(T)])
    scale = (cfg.robust_scale * widths).clamp_min(1e-3)[:, None]
    weight = torch.ones(68, dtype=dt)
    weight[:17] = cfg.contour_weight
    w = weight[None] * visible.to(dt)

    shape = torch.zeros(head.shape_count, dtype=dt, requires_grad=True)
    expression = torch.zeros(T, head.expression_count, dtype=dt, requires_grad=True)
    # the rotations are optimised about the video's mean rotation (keypoint_fit.RotationsAboutMean):
    # a head facing the camera sits at the seam of axis-angle, |θ| = π (measured before: 25 px
    # residuals and 50-74° errors on a synthetic poke whose PnP starts were within 6°)
    about_mean = RotationsAboutMean(np.asarray(rotation, dtype=np.float64))
    rot = torch.as_tensor(about_mean.omega, dtype=dt).clone().requires_grad_(True)
    jaw = torch.zeros(T, 3, dtype=dt, requires_grad=True)
    trans = torch.as_tensor(np.asarray(translation, dtype=np.float64), dtype=dt).clone().requires_grad_(True)
    optimiser = torch.optim.Adam([shape, expression, rot, jaw, trans], lr=cfg.learning_rate)
    schedule = cosine_schedule(optimiser, cfg.iterations)
    # translation differences in units of the face's size (m per pixel of width at the face's depth)
    f_mean = cams.mean_focal
    trans_scale = float(widths.mean()) / f_mean if f_mean > 0 else 1.0
    head64 = head.to(dt)

    def pose_of(rot_, jaw_):
        zeros = torch.zeros(T, 3, dtype=dt)
        return torch.cat([rot_, zeros, jaw_, zeros, zeros], dim=1)

    def landmarks_of(shape_, expression_, rot_, jaw_, trans_):
        # the sequence format's convention: LBS (the global rotation about the root joint), then + t;
        # R_ref is applied about the root after the model's own global rotation exp(ω)
        out = head64(shape=shape_[None].expand(T, -1), expression=expression_, pose=pose_of(rot_, jaw_), skinning="torch")
        return about_mean.rotate(out.landmarks, out.joints[:, :1]) + trans_[:, None]

    for _ in range(int(cfg.iterations)):
        optimiser.zero_grad(set_to_none=True)
        data = robust_keypoint_loss(cams.project(landmarks_of(shape, expression, rot, jaw, trans)), target, w, scale)
        prior = cfg.shape_prior * shape.square().sum() + cfg.expression_prior * expression.square().sum() / T \
            + cfg.jaw_prior * jaw.square().sum() / T
        smooth = cfg.smoothness * (second_difference(rot) + second_difference(jaw) + second_difference(trans / trans_scale)
                                   + 0.1 * second_difference(expression)) / T
        (data + prior + smooth).backward()
        optimiser.step()
        schedule.step()
    with torch.no_grad():
        residual = median_residual_px(cams.project(landmarks_of(shape, expression, rot, jaw, trans)), target, visible)
        pose = pose_of(rot, jaw).numpy().copy()
    pose[:, :3] = about_mean.axis_angle(rot.detach().numpy())
    return {"shape": shape.detach().numpy().copy(), "expression": expression.detach().numpy().copy(), "pose": pose,
            "translation": trans.detach().numpy().copy(), "residual_px": residual}

