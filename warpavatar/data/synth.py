"""The synthetic hand-face interaction benchmark: sequences with exact ground truth.

:func:`generate_sequence` renders a subject (:func:`warpavatar.data.subject.make_subject`) touching its
face with its hand, and emulates what an upstream pipeline (DECA / HaMeR fits, a landmark
detector, a monocular depth network) would hand the tracker. Steps:

1. The hand trajectory in the head (canonical) frame comes from :mod:`warpavatar.prior.scenarios`
   (hover → press → slide/hold), placed on the subject's neutral canonical head.
2. The skin response is simulated by the PBD tissue simulator on that canonical head
   (:func:`warpavatar.prior.dataset.simulate_deformation`): a displacement field [T, V, 3] in the head
   frame, then cleaned (:func:`_despike`: lone vertices trapped between fingers) and made
   triangle-exact (:func:`_conform_to_hand`: skin triangles still cutting the hand pushed out).
3. Expressions: smooth random coefficients over the components that do not move the contact
   area (so the simulated contact stays consistent with the expression-driven skin).
   Head pose: a smooth yaw / pitch path within ±15° (global rotation), small translation sway.
4. Ground truth per frame: face = LBS(template + detail + shape + expression + contact) with the
   frame's pose (the contact field is added before skinning; by linearity of LBS this is the posed
   mesh plus the displacement carried by each vertex's blended skinning rotation); hand = the
   scenario's head-frame hand carried by the head's rigid transform, expressed as MANO-layout
   parameters (global rotation about the wrist, articulation, shape, translation).
5. Ray-cast render (Lambert + ambient on the per-vertex texture): RGB, masks, z-depth, normals;
   exact 2D landmarks and their visibility (label and depth at the landmark's pixel).
6. Emulated estimates: parameters with bias + per-frame jitter (hand 1–5 cm off along the camera
   axis), noisy 2D landmarks with hidden points dropped, and a monocular depth map (true depth under
   an unknown per-frame affine map, plus smooth noise and blur). See ``docs/sequence_format.md``.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..camera import PinholeCamera
from ..errors import UserError
from ..models.procedural_hand import vertex_normals
from .sequence import GroundTruth, Sequence

__all__ = [
    "SEQUENCE_TYPES",
    "SyntheticSequence",
    "generate_sequence",
    "NOISE",
    "depth_estimate_from_depth",
]

# CLI / benchmark names → scenario kinds of warpavatar.prior.scenarios
SEQUENCE_TYPES = {
    "index_cheek": "index_poke",
    "palm_cheek": "palm_cheek",
    "chin_rest": "chin_rest",
    "jaw_slide": "jaw_slide",
    "two_finger_press": "two_finger_press",
}

# noise levels of the emulated estimates (documented in docs/sequence_format.md)
NOISE = {
    "face_shape_std": 0.3,  # per sequence, unit-variance coefficients
    "face_expression_std": 0.1,  # bias per sequence
    "face_expression_jitter": 0.05,  # per frame
    "face_rotation_std_deg": 2.0,  # bias of the global rotation (per axis)
    "face_rotation_jitter_deg": 0.5,
    "face_joint_std": 0.01,  # neck / jaw / eyes [rad]
    "face_translation_std_m": 0.003,  # lateral bias (camera x, y)
    "face_depth_std_m": 0.01,  # bias along the camera axis
    "face_translation_jitter_m": 0.001,
    "hand_shape_std": 0.3,
    "hand_rotation_std_deg": 5.0,
    "hand_rotation_jitter_deg": 1.0,
    "hand_pose_std": 0.08,  # articulation bias [rad]
    "hand_pose_jitter": 0.02,
    "hand_depth_range_m": (0.01, 0.05),  # |error along the camera axis|, always inside this range
    "hand_depth_jitter_m": 0.003,
    "hand_lateral_std_m": 0.003,
    "landmark_face_px": 1.0,  # pixel noise at 256 px (scaled with the resolution)
    "landmark_hand_px": 1.5,
    "depth_scale_range": (0.5, 2.0),
    "depth_shift_range_m": (-0.3, 0.3),
    "depth_scale_jitter": 0.02,
    "depth_shift_jitter_m": 0.01,
    "depth_noise_std_m": 0.002,  # smooth additive noise (before the affine map)
    "depth_noise_cells": 6,  # the noise is a bicubic upsampling of a cells x cells grid
    "depth_blur_px": 1.0,  # Gaussian sigma at 256 px (scaled with the resolution)
    "depth_background_m": 0.5,  # background "wall" behind the farthest foreground point
}


@dataclass
class SyntheticSequence(Sequence):
    """A :class:`~warpavatar.data.sequence.Sequence` with its ground truth, plus what made it
    (``subject``, ``scenario`` parameters; not saved) and ``timings`` [s] per stage."""

    subject: object = None
    scenario: object = None
    timings: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------
# small math


def _axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    aa = np.asarray(aa, dtype=np.float64)
    angle = np.linalg.norm(aa)
    if angle < 1e-12:
        return np.eye(3)
    k = aa / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """Axis-angle [3] of a rotation matrix, via the quaternion (stable near 0 and π)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = np.zeros(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    if q[0] < 0:
        q = -q
    v = q[1:]
    sin_half = np.linalg.norm(v)
    if sin_half < 1e-12:
        return np.zeros(3)
    angle = 2.0 * math.atan2(sin_half, q[0])
    return v / sin_half * angle


def _smooth_path(rng, T: int, dims: int, *, keys: int = 3) -> np.ndarray:
    """[T, dims] smooth random curves in ~[-1, 1]: cosine-interpolated uniform keyframes."""
    kv = rng.uniform(-1.0, 1.0, (keys + 1, dims))
    u = np.linspace(0.0, keys, T) if T > 1 else np.zeros(1)
    i = np.minimum(np.floor(u).astype(int), keys - 1)
    w = 0.5 - 0.5 * np.cos(np.pi * (u - i))
    return kv[i] * (1 - w)[:, None] + kv[i + 1] * w[:, None]


# ------------------------------------------------------------------------------------------
# stages


def _scenario(kind: str, head_model, hand_model, neutral: np.ndarray, frames: int, rng):
    """(params, hand vertices in the head frame [T, Vh, 3], hand rotation R_h [3, 3])."""
    from ..prior import scenarios

    approach = max(1, frames // 3)
    slide = max(0, frames - approach - 2) if kind == "jaw_slide" else 0
    hold = frames - approach - 1 - slide
    surf = scenarios.HeadSurface.from_model(head_model, torch.as_tensor(neutral))
    region = None  # the scenario's own choice for the palm, chin and jaw kinds
    if kind in ("index_poke", "two_finger_press"):  # the benchmark's finger presses are on the cheeks
        region = str(rng.choice(["cheek_left", "cheek_right"]))
    params = scenarios.sample_scenario(
        kind, surf, hand_model, rng, region=region, depth_range=(0.002, 0.007), approach_frames=approach, camera_position=CAMERA_EYE,
        slide_frames=slide, hold_frames=hold,
    )
    if kind == "jaw_slide":
        params.slide_frames, params.hold_frames = slide, hold
    hand_frames, info = scenarios.scenario_hand_frames(params, surf, hand_model, neutral, return_info=True)
    if hand_frames.shape[0] != frames:
        raise RuntimeError(f"scenario produced {hand_frames.shape[0]} frames, expected {frames}")
    return params, hand_frames.astype(np.float64), np.asarray(info["rotation"], dtype=np.float64)


def _simulate(vertices, faces, regions, hand_frames, hand_faces, device):
    """Contact displacement [T, V, 3] m in the head frame (PBD tissue simulator)."""
    from ..prior.dataset import simulate_deformation

    d = simulate_deformation(vertices, faces, regions, hand_frames, hand_faces, device=str(device))
    return np.asarray(d, dtype=np.float64), "prior.simulate_deformation"


# barycentric sample points per triangle for the conforming pass: corners, edge midpoints,
# the centroid and three interior points
_BARY = np.array(
    [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0.5, 0], [0, 0.5, 0.5], [0.5, 0, 0.5], [1 / 3, 1 / 3, 1 / 3],
     [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]]
)


def _despike(displacement, faces, *, threshold=0.004, passes=2):
    """Replace isolated spikes of a displacement field [T, V, 3]: vertices whose displacement
    differs from their neighbours' mean by more than ``threshold`` [m] take that mean. (The
    simulator can trap a lone skin vertex between two fingers and drag it a centimetre.)"""
    from ..sims.head_tissue import mesh_edges

    e = mesh_edges(faces)
    deg = np.bincount(e[:, 0], minlength=displacement.shape[1]).astype(np.float64)
    out = np.array(displacement, dtype=np.float64)
    for t in range(len(out)):
        for _ in range(passes):
            acc = np.zeros_like(out[t])
            np.add.at(acc, e[:, 0], out[t][e[:, 1]])
            mean = acc / np.maximum(deg, 1.0)[:, None]
            spike = np.linalg.norm(out[t] - mean, axis=1) > threshold
            if not spike.any():
                break
            out[t, spike] = mean[spike]
    return out


def _conform_to_hand(vertices, faces, hand_frames, hand_faces, displacement, *, margin=2.0e-4, iterations=12):
    """Push the simulated skin off the hand where its *triangles* (not its vertices) still cross
    the hand: returns the corrected displacement [T, V, 3] m.

    The simulator keeps skin vertices outside the hand, but with ~4 mm skin spacing against a
    ~13 mm finger a deeply pushed vertex and its less-pushed neighbours span triangles that cut
    through the fingertip ("tenting", up to a few mm). Each pass samples 10 points per triangle
    near the hand, and every sample inside the hand (or closer than ``margin``) moves its
    triangle's corners (barycentric-weighted mean) along the hand's outward SDF gradient by its
    depth + ``margin``; a few passes settle. The result is what the ground truth calls the
    contact field (it only widens the simulated dent around the hand)."""
    from ..ops.mesh_sdf import mesh_sdf

    out = np.array(displacement, dtype=np.float64)
    hf = torch.as_tensor(np.asarray(hand_faces), dtype=torch.int64)
    V = len(vertices)
    S = len(_BARY)
    for t in range(len(hand_frames)):
        hv = torch.as_tensor(hand_frames[t], dtype=torch.float32)
        lo, hi = hand_frames[t].min(0) - 0.01, hand_frames[t].max(0) + 0.01
        x = vertices + out[t]
        near_v = ((x > lo) & (x < hi)).all(1)
        tri = faces[near_v[faces].any(1)]
        if len(tri) == 0:
            continue
        corner_ids = np.repeat(tri, S, axis=0)  # [F_near * S, 3]
        w_all = np.tile(_BARY, (len(tri), 1))
        for _ in range(iterations):
            x = vertices + out[t]
            pts = np.einsum("sk,fkc->fsc", _BARY, x[tri]).reshape(-1, 3)
            with torch.no_grad():
                res = mesh_sdf(torch.as_tensor(pts, dtype=torch.float32), hv, hf, max_distance=0.05)
            sdf = res.sdf.double().numpy()
            inside = sdf < margin
            if not inside.any():
                break
            push = (margin - sdf[inside])[:, None] * res.normal.double().numpy()[inside]
            w = w_all[inside]
            acc = np.zeros((V, 3))
            wsum = np.zeros(V)
            for k in range(3):
                np.add.at(acc, corner_ids[inside, k], push * w[:, k : k + 1])
                np.add.at(wsum, corner_ids[inside, k], w[:, k])
            moved = wsum > 0
            out[t, moved] += acc[moved] / wsum[moved, None]
    return out


def _expressions(head, contact_ids: np.ndarray, T: int, rng, *, active: int = 8, amplitude: float = 0.8):
    """[T, E] smooth random coefficients on up to ``active`` components that move none of
    ``contact_ids`` by more than 0.2 mm per unit."""
    E = head.expression_count
    move = head.exprdirs[torch.as_tensor(contact_ids)].norm(dim=1).amax(0).numpy() if len(contact_ids) else np.zeros(E)
    allowed = np.nonzero(move < 2e-4)[0]
    chosen = rng.choice(allowed, size=min(active, len(allowed)), replace=False) if len(allowed) else np.zeros(0, int)
    coeffs = np.zeros((T, E))
    if len(chosen):
        path = _smooth_path(rng, T, len(chosen))
        coeffs[:, chosen] = amplitude * 0.5 * (path + 1.0) * rng.choice([-1.0, 1.0], len(chosen)) * np.where(rng.random(len(chosen)) < 0.5, 1.0, 0.6)
    return coeffs


CAMERA_EYE = (0.0, 0.0, 0.62)  # the camera's position [m] in the world (= the head's rest frame)
_CAMERA_TARGET = (0.0, -0.035, 0.0)
_HEAD_FX = 1.8  # focal length / image side of the "head" framing (a ~31 deg field of view)
# "scene" framing: a phone camera's field of view (60 deg horizontal, preprocess's estimate when no
# intrinsics are given), widened further where the hand would come closer than the margin (a
# fraction of the image side) to the picture's border
_SCENE_FX = 0.5 / math.tan(math.radians(30.0))
_SCENE_MARGIN = 0.06
FRAMINGS = ("head", "scene")


def _camera(resolution: int, *, framing: str = "head", points: np.ndarray | None = None) -> PinholeCamera:
    """The sequence's camera. "head" frames the head (the hand may leave the picture); "scene" is a
    phone's 60 deg view from the same place, widened where needed until every point of ``points``
    [N, 3] (head and hand over the whole sequence, world frame) lies inside the image,
    ``_SCENE_MARGIN`` from its border: a person filming their own touch keeps the hand in view."""
    fx = _HEAD_FX * resolution
    camera = PinholeCamera.look_at(CAMERA_EYE, _CAMERA_TARGET, (0.0, 1.0, 0.0), width=resolution, height=resolution, fx=fx)
    if framing == "scene" and points is not None and len(points):
        fx = _SCENE_FX * resolution
        cam = camera.world_to_camera(torch.as_tensor(np.asarray(points), dtype=torch.float64)).numpy()
        reach = np.abs(cam[:, :2] / np.maximum(cam[:, 2:3], 1e-6)).max()  # largest tangent off the optical axis
        fx = min(fx, (0.5 - _SCENE_MARGIN) * resolution / max(reach, 1e-9))
        camera = PinholeCamera.look_at(CAMERA_EYE, _CAMERA_TARGET, (0.0, 1.0, 0.0), width=resolution, height=resolution, fx=fx)
    return camera


def depth_estimate_from_depth(depth: np.ndarray, masks: np.ndarray, rng, *, resolution: int, noise: dict = NOISE):
    """Emulated monocular depth [T, H, W] and its model (documented in docs/sequence_format.md).

    est_t = s_t · blur(d̃_t + n_t) + b_t, where d̃_t is the true z-depth with the background
    replaced by a wall ``depth_background_m`` behind the farthest foreground point, n_t a smooth
    noise field (bicubic upsampling of a coarse Gaussian grid, std ``depth_noise_std_m``),
    blur a Gaussian of ``depth_blur_px`` (at 256 px), and (s_t, b_t) an unknown per-frame affine
    map: per-sequence s, b drawn uniformly from the ranges, with small per-frame jitter.
    """
    import cv2

    T, H, W = depth.shape
    s0 = rng.uniform(*noise["depth_scale_range"])
    b0 = rng.uniform(*noise["depth_shift_range_m"])
    scales = s0 * (1.0 + noise["depth_scale_jitter"] * rng.standard_normal(T))
    shifts = b0 + noise["depth_shift_jitter_m"] * rng.standard_normal(T)
    sigma = noise["depth_blur_px"] * resolution / 256.0
    fg_all = depth[masks]
    wall = float(fg_all.max() if fg_all.size else 1.0) + noise["depth_background_m"]
    out = np.zeros_like(depth, dtype=np.float32)
    n = noise["depth_noise_cells"]
    for t in range(T):
        d = np.where(masks[t], depth[t], wall).astype(np.float32)
        grid = rng.standard_normal((n, n)).astype(np.float32) * noise["depth_noise_std_m"]
        field_ = cv2.resize(grid, (W, H), interpolation=cv2.INTER_CUBIC)
        d = d + field_
        if sigma > 0:
            d = cv2.GaussianBlur(d, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REPLICATE)
        out[t] = scales[t] * d + shifts[t]
    model = {
        "form": "s_t * gaussian_blur(depth_with_wall + smooth_noise) + b_t",
        "scale": scales.tolist(),
        "shift_m": shifts.tolist(),
        "wall_depth_m": wall,
        "noise_std_m": noise["depth_noise_std_m"],
        "noise_cells": n,
        "blur_sigma_px": sigma,
    }
    return out, model


def _landmark_visibility(pix, z, result_label, result_depth, label: int, *, near: float, behind: float):
    """[T, L] bool: inside the image, the pixel shows mesh ``label``, and the rendered depth
    there is within (z − behind, z + near) of the landmark's own depth."""
    T, H, W = result_label.shape
    col = np.floor(pix[..., 0]).astype(int)
    row = np.floor(pix[..., 1]).astype(int)
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H) & (z > 0)
    c, r = np.clip(col, 0, W - 1), np.clip(row, 0, H - 1)
    tt = np.arange(T)[:, None]
    lab = result_label[tt, r, c]
    dep = result_depth[tt, r, c]
    return inside & (lab == label) & (dep > z - behind) & (dep < z + near)


def _rotation_noise(rng, std_deg: float) -> np.ndarray:
    return _axis_angle_to_matrix(np.radians(std_deg) * rng.standard_normal(3))


def _estimates(rng, gt_face, gt_hand, camera, head, hand, resolution):
    T = gt_face["pose"].shape[0]
    N = NOISE
    z_axis = camera.R.double().numpy()[2]  # camera viewing axis in world coordinates
    x_axis, y_axis = camera.R.double().numpy()[0], camera.R.double().numpy()[1]
    face = {"shape": gt_face["shape"] + N["face_shape_std"] * rng.standard_normal(gt_face["shape"].shape)}
    face["expression"] = gt_face["expression"] + N["face_expression_std"] * rng.standard_normal(gt_face["expression"].shape[1]) + N["face_expression_jitter"] * rng.standard_normal(gt_face["expression"].shape)
    pose = gt_face["pose"] + N["face_joint_std"] * rng.standard_normal(gt_face["pose"].shape)
    bias = _rotation_noise(rng, N["face_rotation_std_deg"])
    for t in range(T):
        Rt = _rotation_noise(rng, N["face_rotation_jitter_deg"]) @ bias @ _axis_angle_to_matrix(gt_face["pose"][t, :3])
        pose[t, :3] = _matrix_to_axis_angle(Rt)
    face["pose"] = pose
    tb = N["face_translation_std_m"] * (rng.standard_normal() * x_axis + rng.standard_normal() * y_axis) + N["face_depth_std_m"] * rng.standard_normal() * z_axis
    face["translation"] = gt_face["translation"] + tb + N["face_translation_jitter_m"] * rng.standard_normal((T, 3))

    hand_est = {"shape": gt_hand["shape"] + N["hand_shape_std"] * rng.standard_normal(gt_hand["shape"].shape)}
    bias = _rotation_noise(rng, N["hand_rotation_std_deg"])
    rot = np.zeros((T, 3))
    for t in range(T):
        rot[t] = _matrix_to_axis_angle(_rotation_noise(rng, N["hand_rotation_jitter_deg"]) @ bias @ _axis_angle_to_matrix(gt_hand["rotation"][t]))
    hand_est["rotation"] = rot
    lo, hi = hand.pose_lower.double().numpy()[3:], hand.pose_upper.double().numpy()[3:]
    art = gt_hand["pose"] + N["hand_pose_std"] * rng.standard_normal(45) + N["hand_pose_jitter"] * rng.standard_normal((T, 45))
    hand_est["pose"] = np.clip(art, lo, hi)
    d_lo, d_hi = N["hand_depth_range_m"]
    sign = rng.choice([-1.0, 1.0])
    margin = 2 * N["hand_depth_jitter_m"]
    base = rng.uniform(d_lo + margin, d_hi - margin)
    depth_err = sign * np.clip(base + N["hand_depth_jitter_m"] * rng.standard_normal(T), d_lo, d_hi)
    lateral = N["hand_lateral_std_m"] * (rng.standard_normal((T, 1)) * x_axis + rng.standard_normal((T, 1)) * y_axis)
    hand_est["translation"] = gt_hand["translation"] + depth_err[:, None] * z_axis + lateral
    return face, hand_est


def _render_rgb(result, cameras, light_dir: np.ndarray) -> np.ndarray:
    """Lambert + soft ambient on the interpolated albedo (channels 0–2) and smooth normals (3–5)."""
    attr = result.attributes.detach().float()
    albedo = attr[..., :3]
    n = torch.nn.functional.normalize(attr[..., 3:6], dim=-1)
    dirs = torch.stack([c.rays(dtype=torch.float32, device=n.device)[1].reshape(c.height, c.width, 3) for c in cameras])
    n = torch.where(((n * dirs).sum(-1, keepdim=True) > 0), -n, n)  # face the camera
    light = torch.as_tensor(light_dir, dtype=torch.float32, device=n.device)
    lambert = (n * light).sum(-1).clamp(min=0.0)
    ambient = 0.35 + 0.1 * (-(n * dirs).sum(-1)).clamp(min=0.0)  # soft, a little view-dependent
    rgb = albedo * (ambient + 0.75 * lambert)[..., None]
    H, W = rgb.shape[1:3]
    ramp = torch.linspace(0.0, 1.0, H, device=n.device)[None, :, None, None]
    background = torch.tensor([0.62, 0.66, 0.72], device=n.device) * (1.0 - 0.25 * ramp)
    rgb = torch.where(result.mask[..., None], rgb, background.expand_as(rgb))
    return (rgb.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).cpu().numpy(), n


# ------------------------------------------------------------------------------------------


def generate_sequence(
    subject,
    kind: str,
    *,
    frames: int = 8,
    resolution: int = 256,
    seed: int = 0,
    device: str = "cpu",
    framing: str = "head",
    progress=None,
) -> SyntheticSequence:
    """Render one synthetic hand-face interaction sequence with ground truth.

    Args:
        subject: a :class:`~warpavatar.data.subject.Subject`.
        kind: ``index_cheek``, ``palm_cheek``, ``chin_rest``, ``jaw_slide`` (or
            ``two_finger_press``), or a scenario kind of :mod:`warpavatar.prior.scenarios`.
        frames: T ≥ 3 frames (frame 0 has the hand hovering just off the skin).
        resolution: image side R [pixels] (R x R images).
        seed: randomness of the scenario, motion, expressions and estimates.
        device: "cpu" or "cuda" (torch and Warp device of rendering and simulation).
        framing: "head" (a ~31 deg field of view on the head; fingers and wrist may leave the
            picture) or "scene" (a phone's 60 deg view, widened where needed until head and hand
            stay in the picture in every frame; what the video front end is scored on).
        progress: optional callable(stage: str) called as stages finish.

    Returns:
        a :class:`SyntheticSequence` (all arrays numpy on the host).
    """
    from ..prior import scenarios
    from ..ops.raycast import BVHCache, render

    kinds = dict(SEQUENCE_TYPES)
    kinds.update({k: k for k in scenarios.SCENARIO_KINDS})
    if kind not in kinds:
        raise UserError(f"kind: unknown sequence type {kind!r}; known: {', '.join(SEQUENCE_TYPES)}")
    if int(frames) < 3:
        raise UserError(f"frames: expected at least 3, got {frames}")
    if int(resolution) < 16:
        raise UserError(f"resolution: expected at least 16 pixels, got {resolution}")
    if device not in ("cpu", "cuda") and not str(device).startswith("cuda:"):
        raise UserError(f"device: expected 'cpu' or 'cuda', got {device!r}")
    if framing not in FRAMINGS:
        raise UserError(f"framing: expected one of {', '.join(FRAMINGS)}, got {framing!r}")
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise UserError("device: cuda requested but no CUDA device is available")
    scenario_kind = kinds[kind]
    T, R = int(frames), int(resolution)
    rng = np.random.default_rng([int(seed), int(subject.seed), 90210])
    timings = {}
    say = progress or (lambda stage: None)
    dev = torch.device(device)

    head, hand = subject.head, subject.hand
    t0 = time.perf_counter()
    # 1. neutral canonical head (shape + detail) and the shaped hand as its own template
    with torch.no_grad():
        neutral = (head.v_template + torch.einsum("vkc,c->vk", head.shapedirs, subject.shape)).double().numpy()
    shaped_hand = copy.deepcopy(hand)
    with torch.no_grad():
        shaped_hand.v_template = hand.v_template + torch.einsum("vkc,c->vk", hand.shapedirs, subject.hand_shape)
    params, hand_head, R_h = _scenario(scenario_kind, head, shaped_hand, neutral, T, rng)
    timings["scenario"] = time.perf_counter() - t0
    say("scenario")

    # 2. contact deformation in the head frame
    t0 = time.perf_counter()
    faces_np = head.faces.numpy()
    regions_np = {k: v.numpy() for k, v in head.regions.items()}
    contact, sim_name = _simulate(neutral, faces_np, regions_np, hand_head, shaped_hand.faces.numpy(), device)
    contact = _conform_to_hand(neutral, faces_np, hand_head, shaped_hand.faces.numpy(), _despike(contact, faces_np))
    timings["simulation"] = time.perf_counter() - t0
    say("simulation")

    # 3. motion: expressions away from the contact, head rotation path, small sway
    t0 = time.perf_counter()
    hand_pts = hand_head.reshape(-1, 3)
    d_near = np.full(len(neutral), np.inf)
    for s in range(0, len(hand_pts), 2048):
        chunk = hand_pts[s : s + 2048]
        box = ((neutral > chunk.min(0) - 0.03) & (neutral < chunk.max(0) + 0.03)).all(1)
        idx = np.nonzero(box)[0]
        if len(idx):
            d_near[idx] = np.minimum(d_near[idx], np.linalg.norm(neutral[idx, None] - chunk[None], axis=2).min(1))
    contact_ids = np.nonzero((d_near < 0.025) | (np.linalg.norm(contact, axis=2).max(0) > 1e-5))[0]
    expression = _expressions(head, contact_ids, T, rng)
    amp = np.radians(rng.uniform(6.0, 15.0, 2))
    path = _smooth_path(rng, T, 2, keys=2)
    head_pose = np.zeros((T, head.pose_size))
    head_pose[:, 0] = amp[0] * path[:, 0]  # pitch (about x)
    head_pose[:, 1] = amp[1] * path[:, 1]  # yaw (about y)
    head_translation = 0.004 * _smooth_path(rng, T, 3, keys=2)

    # 4. ground-truth face (contact added before skinning) and hand (carried by the head)
    f32 = torch.float32
    with torch.no_grad():
        out = head(
            shape=subject.shape[None].expand(T, -1).to(f32),
            expression=torch.as_tensor(expression, dtype=f32),
            pose=torch.as_tensor(head_pose, dtype=f32),
            translation=torch.as_tensor(head_translation, dtype=f32),
            skinning="torch",
        )
        rot_blend = torch.einsum("vj,bjik->bvik", head.lbs_weights, out.transforms[:, :, :3, :3])
        face_v = out.vertices + torch.einsum("bvik,bvk->bvi", rot_blend, torch.as_tensor(contact, dtype=f32))
        face_lmk = head.landmarks(face_v, out.joints)
    head_R = out.transforms[:, 1, :3, :3].double().numpy()  # the head frame: the neck joint's transform
    head_c = out.transforms[:, 1, :3, 3].double().numpy() + head_translation
    with torch.no_grad():
        rest_hand = hand(shape=subject.hand_shape[None], skinning="torch")
    J0 = rest_hand.joints[0, 0].double().numpy()
    hand_rot = np.zeros((T, 3))
    hand_trans = np.zeros((T, 3))
    art = np.asarray(params.pose, dtype=np.float64)[3:]
    with torch.no_grad():
        local = hand(shape=subject.hand_shape[None], pose=torch.as_tensor(np.concatenate([np.zeros(3), art]), dtype=f32)[None], skinning="torch").vertices[0].double().numpy()
    for t in range(T):
        # head-frame hand: R_h (v − J0) + J0 + t_h; world: A x + c  ⇒  R_w = A R_h, t_w = A (J0 + t_h) + c − J0
        t_h = (hand_head[t] - (local - J0) @ R_h.T - J0).mean(0)
        hand_rot[t] = _matrix_to_axis_angle(head_R[t] @ R_h)
        hand_trans[t] = head_R[t] @ (J0 + t_h) + head_c[t] - J0
    hand_pose_full = np.concatenate([hand_rot, np.repeat(art[None], T, 0)], axis=1)
    with torch.no_grad():
        hout = hand(
            shape=subject.hand_shape[None].expand(T, -1),
            pose=torch.as_tensor(hand_pose_full, dtype=f32),
            translation=torch.as_tensor(hand_trans, dtype=f32),
            skinning="torch",
        )
    hand_v = hout.vertices
    expected = np.einsum("tij,tvj->tvi", head_R, hand_head) + head_c[:, None]
    err = float(np.abs(hand_v.double().numpy() - expected).max())
    if err > 1e-4:
        raise RuntimeError(f"hand parameters do not reproduce the scenario's hand ({err * 1000:.3f} mm)")
    timings["geometry"] = time.perf_counter() - t0
    say("geometry")

    # 5. render
    t0 = time.perf_counter()
    camera = _camera(R, framing=framing, points=torch.cat([face_v.reshape(-1, 3), hand_v.reshape(-1, 3)]).double().numpy())
    cameras = [camera] * T
    face_n = vertex_normals(face_v, head.faces)
    hand_n = vertex_normals(hand_v, hand.faces)
    attrs = [torch.cat([subject.face_colors[None].expand(T, -1, -1), face_n], -1), torch.cat([subject.hand_colors[None].expand(T, -1, -1), hand_n], -1)]
    meshes = [(face_v.to(dev), head.faces.to(dev)), (hand_v.to(dev), hand.faces.to(dev))]
    with torch.no_grad():
        result = render(meshes, [c.to(dev) for c in cameras], attributes=[a.to(dev) for a in attrs], cache=BVHCache(max_entries=2 * T + 2))
        light = np.array([-0.35, 0.45, 0.82])
        light = light / np.linalg.norm(light)
        images, n_world = _render_rgb(result, [c.to(dev) for c in cameras], light)
        label = result.label.cpu().numpy()
        depth = result.depth.float().cpu().numpy()
        Rc = camera.R.to(f32).to(dev)
        normals = torch.where(result.mask[..., None], n_world @ Rc.T, torch.zeros_like(n_world)).cpu().numpy().astype(np.float32)
    face_masks, hand_masks = label == 0, label == 1
    timings["render"] = time.perf_counter() - t0
    say("render")

    # 6. landmarks, visibility, estimates
    t0 = time.perf_counter()
    hand_lmk = hout.landmarks
    pf, zf = camera.project(face_lmk.double())
    ph, zh = camera.project(hand_lmk.double())
    pf, zf, ph, zh = (x.numpy() for x in (pf, zf, ph, zh))
    pixel_m = float(zf.mean()) / camera.fx
    vis_face = _landmark_visibility(pf, zf, label, depth, 0, near=0.004 + 3 * pixel_m, behind=0.004 + 3 * pixel_m)
    vis_hand = _landmark_visibility(ph, zh, label, depth, 1, near=0.004 + 3 * pixel_m, behind=0.03)
    sf = NOISE["landmark_face_px"] * R / 256.0
    sh = NOISE["landmark_hand_px"] * R / 256.0
    lm_face = np.where(vis_face[..., None], pf + sf * rng.standard_normal(pf.shape), np.nan)
    lm_hand = np.where(vis_hand[..., None], ph + sh * rng.standard_normal(ph.shape), np.nan)
    gt_face = {"shape": subject.shape.double().numpy(), "expression": expression, "pose": head_pose, "translation": head_translation}
    gt_hand = {"shape": subject.hand_shape.double().numpy(), "rotation": hand_rot, "pose": np.repeat(art[None], T, 0), "translation": hand_trans}
    est_face, est_hand = _estimates(rng, gt_face, gt_hand, camera, head, hand, R)
    depth_est, depth_model = depth_estimate_from_depth(depth, face_masks | hand_masks, rng, resolution=R)
    timings["estimates"] = time.perf_counter() - t0
    say("estimates")

    gt = GroundTruth(
        face=gt_face,
        hand=gt_hand,
        hand_side=hand.side,
        face_vertices=face_v.numpy().astype(np.float32),
        face_faces=head.faces.numpy(),
        hand_vertices=hand_v.numpy().astype(np.float32),
        hand_faces=hand.faces.numpy(),
        contact=contact.astype(np.float32),
        landmarks_face_3d=face_lmk.double().numpy(),
        landmarks_face_2d=pf,
        visibility_face=vis_face,
        landmarks_hand_3d=hand_lmk.double().numpy(),
        landmarks_hand_2d=ph,
        visibility_hand=vis_hand,
        depth_estimate_model=depth_model,
        models={"face": subject.base_head.name, "hand": hand.name, "face_detail": "subject.detail (not in the shape space)"},
    )
    meta = {
        "name": f"{kind}_s{subject.seed}_k{seed}",
        "source": "warpavatar.synth",
        "kind": kind,
        "scenario": params.to_dict(),
        "subject_seed": int(subject.seed),
        "subject_difficulty": getattr(subject, "difficulty", "easy"),
        "seed": int(seed),
        "framing": framing,
        "simulator": sim_name,
        "landmarks": {"face": "ibug68", "hand": "openpose21"},
        "max_contact_displacement_mm": float(np.linalg.norm(contact, axis=2).max() * 1000.0),
        "noise": {k: list(v) if isinstance(v, tuple) else v for k, v in NOISE.items()},
    }
    return SyntheticSequence(
        images=images,
        face_masks=face_masks,
        cameras=[c.to(torch.device("cpu"), torch.float64) for c in cameras],
        frame_names=[f"{t:05d}" for t in range(T)],
        hand_masks=hand_masks,
        depth=depth,
        depth_estimate=depth_est,
        normals=normals,
        landmarks_face=lm_face,
        landmarks_hand=lm_hand,
        estimate={"face": est_face, "hand": est_hand},
        ground_truth=gt,
        meta=meta,
        subject=subject,
        scenario=params,
        timings=timings,
    )
