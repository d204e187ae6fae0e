"""What the head fit and the hand fit of ``preprocess`` share: batched per-frame projection
through the sequence's cameras, the robust data term, temporal smoothness and the step schedule.

Both fits are small batched least-squares problems solved with torch Adam in float64 over all
frames at once; keeping these pieces in one place keeps their conventions (pixels, Cauchy scale,
schedule) the same.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["CameraBatch", "robust_keypoint_loss", "second_difference", "cosine_schedule", "median_residual_px"]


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
