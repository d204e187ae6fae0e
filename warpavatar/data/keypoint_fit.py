"""What the head fit and the hand fit of ``preprocess`` share: batched per-frame projection
through the sequence's cameras, the robust data term, temporal smoothness and the step schedule.

Both fits are small batched least-squares problems solved with torch Adam in float64 over all
frames at once; keeping these pieces in one place keeps their conventions (pixels, Cauchy scale,
schedule) the same.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["CameraBatch", "RotationsAboutMean", "continuous_axis_angle", "robust_keypoint_loss", "second_difference", "cosine_schedule",
           "median_residual_px"]


class CameraBatch:
    """The per-frame pinhole cameras of a sequence as float64 tensors: K [T, 3, 3], R [T, 3, 3], t [T, 3]."""

    def __init__(self, cameras: list):
        dt = torch.float64
        self.K = torch.stack([torch.tensor([[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]], dtype=dt) for c in cameras])
        self.R = torch.stack([torch.as_tensor(c.R).to(dt) for c in cameras])
        self.t = torch.stack([torch.as_tensor(c.t).to(dt) for c in cameras])

    @property
    def mean_focal(self) -> float:
        return float(self.K[:, 0, 0].mean())

    def to_camera(self, points: torch.Tensor) -> torch.Tensor:
        """[T, L, 3] world points in each frame's camera frame."""
        return points @ self.R.transpose(1, 2) + self.t[:, None]

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """[T, L, 2] pixels of world points [T, L, 3] (depth clamped at 0.1 mm in front of the camera)."""
        cam = self.to_camera(points)
        uv = cam[..., :2] / cam[..., 2:].clamp_min(1e-4)
        f = torch.stack([self.K[:, 0, 0], self.K[:, 1, 1]], 1)[:, None]
        c = torch.stack([self.K[:, 0, 2], self.K[:, 1, 2]], 1)[:, None]
        return uv * f + c


def robust_keypoint_loss(uv: torch.Tensor, target: torch.Tensor, weight: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Weighted mean over points of the Cauchy loss log(1 + (|uv − target| / scale)²).

    ``weight`` [T, L] (0 for undetected points), ``scale`` [T, 1] pixels: the residual at which
    a point's pull stops growing, so that a point the detector misplaces (a landmark under the
    hand) is followed less the farther it lies from the model."""
    r = (uv - target).norm(dim=-1) / scale
    return (weight * torch.log1p(r.square())).sum() / weight.sum().clamp_min(1.0)


def second_difference(x: torch.Tensor) -> torch.Tensor:
    """Σ |x[t+1] − 2 x[t] + x[t−1]|² over the frame axis (0 for fewer than three frames)."""
    return (x[2:] - 2 * x[1:-1] + x[:-2]).square().sum() if x.shape[0] >= 3 else x.new_zeros(())


def cosine_schedule(optimiser: torch.optim.Optimizer, steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """A cosine decay of the learning rate to 1 % over ``steps``, so that the last steps settle
    instead of jittering at Adam's step size."""
    n = max(1, int(steps))
    return torch.optim.lr_scheduler.LambdaLR(optimiser, lambda i: 0.01 + 0.99 * 0.5 * (1 + np.cos(np.pi * min(i, n) / n)))


def median_residual_px(uv: torch.Tensor, target: torch.Tensor, visible: torch.Tensor) -> np.ndarray:
    """[T] median pixel distance of the visible points to the model's (NaN in frames with none)."""
    dist = (uv - target).norm(dim=-1)
    return np.array([float(dist[t, visible[t]].median()) if visible[t].any() else float("nan") for t in range(uv.shape[0])])


def _exp_rotation(r: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(r, dtype=np.float64).reshape(3, 1))[0]


def _log_rotation(R: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].ravel()


class RotationsAboutMean:
    """Per-frame rotations written as R_t = R_ref exp(ω_t) about their chordal mean R_ref.

    Why: a fit with second differences over axis-angle rotations breaks at the seam |θ| = π, where
    two representations of nearly the same rotation lie 2π apart and the smoothness term pulls the
    frames between them through the identity; a head facing the camera sits right there. Relative
    to the mean, ω stays far from π for any motion of less than a half turn about it.

    ``rotations`` [T, 3] axis-angle (the starts); ``use`` [T] bool: the frames that set the mean
    (default all). ``omega`` [T, 3]: the starts about the mean. :meth:`rotate` applies R_ref
    about a root to points posed with exp(ω); :meth:`axis_angle` gives R_t back as axis-angle,
    continuous over the frames (:func:`continuous_axis_angle`).
    """

    def __init__(self, rotations: np.ndarray, use: np.ndarray | None = None):
        rotations = np.asarray(rotations, dtype=np.float64)
        chosen = rotations if use is None or not np.any(use) else rotations[np.asarray(use, bool)]
        U, _, Vt = np.linalg.svd(sum(_exp_rotation(r) for r in chosen))
        self.R_ref = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
        self.omega = np.stack([_log_rotation(self.R_ref.T @ _exp_rotation(r)) for r in rotations])

    def rotate(self, points: torch.Tensor, root: torch.Tensor) -> torch.Tensor:
        """R_ref (points − root) + root, for points [T, N, 3] and roots [T, 1, 3]."""
        R = torch.as_tensor(self.R_ref, dtype=points.dtype, device=points.device)
        return (points - root) @ R.T + root

    def axis_angle(self, omega: np.ndarray) -> np.ndarray:
        return continuous_axis_angle(np.stack([_log_rotation(self.R_ref @ _exp_rotation(w)) for w in np.asarray(omega)]))


def continuous_axis_angle(rotations: np.ndarray) -> np.ndarray:
    """Axis-angle rotations [T, 3] with each frame's representation chosen nearest the previous
    frame's: r and r − 2π r/|r| are the same rotation, and near |θ| = π the log map jumps between
    them; a sequence that smooths or interpolates its rotations needs the continuous one."""
    out = np.array(rotations, dtype=np.float64, copy=True)
    for t in range(1, len(out)):
        theta = np.linalg.norm(out[t])
        if theta > 1e-9:
            other = out[t] - 2.0 * np.pi * out[t] / theta
            if np.linalg.norm(other - out[t - 1]) < np.linalg.norm(out[t] - out[t - 1]):
                out[t] = other
    return out
