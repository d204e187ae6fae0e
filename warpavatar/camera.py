"""OpenCV pinhole cameras: intrinsics in pixels, world-to-camera extrinsics [R | t].

Conventions (OpenCV): camera x points right, y down, z forward; ``x_cam = R @ x_world + t``.
Pixel ``(col, row)`` covers the square ``[col, col + 1) x [row, row + 1)`` in continuous image
coordinates, so its centre is ``(col + 0.5, row + 0.5)``; :meth:`PinholeCamera.project` returns
continuous coordinates in that same frame, and :meth:`PinholeCamera.rays` shoots through the
pixel centres.

Batches of cameras (one per frame) are plain Python lists of :class:`PinholeCamera`;
:func:`stack_cameras` turns such a list into the batched tensors the renderer launches with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

__all__ = ["PinholeCamera", "stack_cameras"]


def _as_tensor(value, shape: tuple[int, ...], name: str) -> torch.Tensor:
    # tensors keep their dtype and device; lists / numpy become float64 so that a camera built
    # from JSON or look_at loses no precision before the renderer casts it to the mesh's dtype
    if isinstance(value, torch.Tensor):
        tensor = value
    else:
        tensor = torch.as_tensor(np.asarray(value, dtype=np.float64))
    if tuple(tensor.shape) != shape:
        raise ValueError(f"{name}: expected shape {list(shape)}, got {list(tensor.shape)}")
    return tensor


def _vec3_f64(value, name: str) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return _as_tensor(np.asarray(value, dtype=np.float64), (3,), name)


@dataclass
class PinholeCamera:
    """One OpenCV pinhole camera.

    Fields:
        fx, fy: focal lengths [pixels].
        cx, cy: principal point [pixels], in the continuous image frame where pixel ``(col, row)``
            has its centre at ``(col + 0.5, row + 0.5)``.
        width, height: image size [pixels].
        R: world-to-camera rotation, shape [3, 3] (tensor, list or array).
        t: world-to-camera translation [m], shape [3]; ``x_cam = R @ x_world + t``.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    R: torch.Tensor
    t: torch.Tensor

    def __post_init__(self):
        self.fx, self.fy, self.cx, self.cy = (float(v) for v in (self.fx, self.fy, self.cx, self.cy))
        if int(self.width) != self.width or int(self.height) != self.height or self.width <= 0 or self.height <= 0:
            raise ValueError(f"width, height: expected positive integers, got {self.width}, {self.height}")
        self.width, self.height = int(self.width), int(self.height)
        if not all(math.isfinite(v) for v in (self.fx, self.fy, self.cx, self.cy)):
            raise ValueError(f"fx, fy, cx, cy: expected finite numbers, got {self.fx}, {self.fy}, {self.cx}, {self.cy}")
        # a negative focal length is a mirrored image axis (the IMavatar importer's x), zero is no camera
        if self.fx == 0.0 or self.fy == 0.0:
            raise ValueError(f"fx, fy: expected non-zero focal lengths, got {self.fx}, {self.fy}")
        self.R = _as_tensor(self.R, (3, 3), "R")
        self.t = _as_tensor(self.t, (3,), "t")
        if not (bool(torch.isfinite(self.R).all()) and bool(torch.isfinite(self.t).all())):
            raise ValueError("R, t: expected finite numbers (got NaN or Inf)")

    # ---- constructors -------------------------------------------------------------------------

    @classmethod
    def look_at(
        cls,
        eye: Sequence[float] | torch.Tensor,
        target: Sequence[float] | torch.Tensor,
        up: Sequence[float] | torch.Tensor = (0.0, 1.0, 0.0),
        *,
        width: int,
        height: int,
        fx: float,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
    ) -> "PinholeCamera":
        """A camera at ``eye`` [m] looking at ``target`` [m], with world ``up`` towards image top.

        ``fy`` defaults to ``fx``; the principal point defaults to the image centre
        ``(width / 2, height / 2)``. The rotation is built in float64.
        """
        eye_t, target_t, up_t = (_vec3_f64(v, n) for v, n in ((eye, "eye"), (target, "target"), (up, "up")))
        forward = target_t - eye_t
        if forward.norm() == 0:
            raise ValueError("eye, target: expected distinct points")
        z = forward / forward.norm()
        # OpenCV is right-handed with y down: x = y × z where y ≈ −up
        x = torch.linalg.cross(-up_t, z)
        if x.norm() < 1e-12:
            raise ValueError("up: expected a vector not parallel to the viewing direction")
        x = x / x.norm()
        y = torch.linalg.cross(z, x)
        R = torch.stack([x, y, z], dim=0)
        t = -R @ eye_t
        return cls(
            fx=fx,
            fy=fx if fy is None else fy,
            cx=width / 2.0 if cx is None else cx,
            cy=height / 2.0 if cy is None else cy,
            width=width,
            height=height,
            R=R,
            t=t,
        )

    def resized(self, longest_side: int) -> "PinholeCamera":
        """The same camera (pose and field of view) for an image whose longest side is
        ``longest_side`` pixels; itself when that is already its size."""
        f = longest_side / max(self.width, self.height)
        if abs(f - 1.0) < 1e-9:
            return self
        w, h = max(1, round(self.width * f)), max(1, round(self.height * f))
        sx, sy = w / self.width, h / self.height
        return PinholeCamera(fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy, width=w, height=h,
                             R=self.R.clone(), t=self.t.clone())

    # ---- geometry -----------------------------------------------------------------------------

    def intrinsics_matrix(self, *, dtype: torch.dtype | None = None, device=None) -> torch.Tensor:
        """K, shape [3, 3]: ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (pixels)."""
        dtype = self.R.dtype if dtype is None else dtype
        device = self.R.device if device is None else device
        return torch.tensor([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=dtype, device=device)

    def center(self) -> torch.Tensor:
        """Camera centre in world coordinates [m], shape [3]: ``−Rᵀ t``."""
        return -(self.R.transpose(0, 1) @ self.t)

    def world_to_camera(self, points: torch.Tensor) -> torch.Tensor:
        """Points [..., 3] in world [m] to camera coordinates [..., 3] [m]."""
        R = self.R.to(device=points.device, dtype=points.dtype)
        t = self.t.to(device=points.device, dtype=points.dtype)
        return points @ R.transpose(0, 1) + t

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Project world points [..., 3] [m] to pixels.

        Returns ``pixels`` [..., 2] as continuous ``(u, v)`` = (column, row) coordinates (a pixel's
        centre is at ``(col + 0.5, row + 0.5)``) and ``depth`` [...], the camera z [m]. Points at
        z = 0 give non-finite pixels; differentiable in ``points``.
        """
        if points.shape[-1] != 3:
            raise ValueError(f"points: expected shape [..., 3], got {list(points.shape)}")
        cam = self.world_to_camera(points)
        z = cam[..., 2]
        u = self.fx * cam[..., 0] / z + self.cx
        v = self.fy * cam[..., 1] / z + self.cy
        return torch.stack([u, v], dim=-1), z

    def ray_directions_camera(self, *, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
        """Per-pixel directions in camera coordinates with z = 1, shape [H*W, 3], row-major.

        With this scaling the ray parameter of a hit *is* its z-depth.
        """
        device = self.R.device if device is None else device
        cols = (torch.arange(self.width, dtype=dtype, device=device) + 0.5 - self.cx) / self.fx
        rows = (torch.arange(self.height, dtype=dtype, device=device) + 0.5 - self.cy) / self.fy
        grid_y, grid_x = torch.meshgrid(rows, cols, indexing="ij")
        return torch.stack([grid_x, grid_y, torch.ones_like(grid_x)], dim=-1).reshape(-1, 3)

    def rays(self, *, normalize: bool = True, dtype: torch.dtype | None = None, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """World rays through every pixel centre ``(col + 0.5, row + 0.5)``, row-major.

        Returns ``origins`` [H*W, 3] (the camera centre, m) and ``directions`` [H*W, 3] in world
        coordinates: unit length when ``normalize`` (then the ray parameter is a distance in
        metres), else scaled to camera z = 1 (then the ray parameter is the z-depth).
        """
        dtype = self.R.dtype if dtype is None else dtype
        device = self.R.device if device is None else device
        R = self.R.to(device=device, dtype=dtype)
        t = self.t.to(device=device, dtype=dtype)
        directions = self.ray_directions_camera(dtype=dtype, device=device) @ R  # Rᵀ d per row
        if normalize:
            directions = directions / directions.norm(dim=-1, keepdim=True)
        origin = -(R.transpose(0, 1) @ t)
        return origin.expand(directions.shape[0], 3).clone(), directions

    def to(self, device=None, dtype: torch.dtype | None = None) -> "PinholeCamera":
        """A copy with ``R`` and ``t`` moved / cast."""
        return PinholeCamera(
            fx=self.fx,
            fy=self.fy,
            cx=self.cx,
            cy=self.cy,
            width=self.width,
            height=self.height,
            R=self.R.to(device=device, dtype=dtype),
            t=self.t.to(device=device, dtype=dtype),
        )

    # ---- serialisation ------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict: floats, ints, ``R`` as a 3x3 nested list, ``t`` as a list of 3."""
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
            "R": self.R.detach().cpu().double().tolist(),
            "t": self.t.detach().cpu().double().tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PinholeCamera":
        """Inverse of :meth:`to_dict`; raises ValueError naming a missing field."""
        missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height", "R", "t") if k not in data]
        if missing:
            raise ValueError(f"camera: missing field(s) {missing}")
        return cls(
            fx=data["fx"],
            fy=data["fy"],
            cx=data["cx"],
            cy=data["cy"],
            width=data["width"],
            height=data["height"],
            R=data["R"],
            t=data["t"],
        )


def stack_cameras(
    cameras: Sequence[PinholeCamera], *, dtype: torch.dtype = torch.float32, device=None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batch B cameras of one image size into tensors.

    Returns ``intrinsics`` [B, 4] = (fx, fy, cx, cy) [pixels], ``R`` [B, 3, 3] and ``t`` [B, 3]
    [m] (world-to-camera), detached, on ``device`` (default: the first camera's) in ``dtype``.
    Raises ValueError when the list is empty or the image sizes differ.
    """
    cameras = list(cameras)
    if not cameras:
        raise ValueError("cameras: expected at least one camera")
    for i, cam in enumerate(cameras):
        if not isinstance(cam, PinholeCamera):
            raise ValueError(f"cameras[{i}]: expected a PinholeCamera, got {type(cam).__name__}")
        if (cam.width, cam.height) != (cameras[0].width, cameras[0].height):
            raise ValueError(
                f"cameras[{i}]: expected image size {cameras[0].width}x{cameras[0].height} like cameras[0], "
                f"got {cam.width}x{cam.height}"
            )
    device = cameras[0].R.device if device is None else device
    intrinsics = torch.tensor([[c.fx, c.fy, c.cx, c.cy] for c in cameras], dtype=dtype, device=device)
    R = torch.stack([c.R.detach().to(device=device, dtype=dtype) for c in cameras])
    t = torch.stack([c.t.detach().to(device=device, dtype=dtype) for c in cameras])
    return intrinsics, R, t
