"""Rendering a fitted avatar: one frame's colour, mask, depth and normals by ray marching
(:func:`render_frame`), and a normal map as an image (:func:`normal_image`)."""

from __future__ import annotations

import numpy as np
import torch

from .frames import FrameData

__all__ = ["render_frame", "normal_image"]


def render_frame(avatar, data: FrameData, index: int, *, device, camera=None, chunk: int = 4096) -> dict:
    """Render every pixel of frame ``index`` (optionally through another camera of the same pose).

    Returns numpy {"rgb" [H, W, 3] in [0, 1], "normal" [H, W, 3] world unit normals (0 off the
    face), "label" [H, W] (0 background, 1 face, 2 hand), "depth" [H, W] ray length m (0 off)}.
    """
    from .model import RayBatch, sample_rays

    frame = data.batch([index], device, images=False, cameras=None if camera is None else [camera])
    cam = frame.cameras[0]
    H, W = cam.height, cam.width
    rays = sample_rays(frame)
    state = avatar.prepare(frame)
    rgb, nrm, lab, dep = [], [], [], []
    for s in range(0, H * W, chunk):
        sub = RayBatch(pixels=rays.pixels[:, s : s + chunk], origins=rays.origins[:, s : s + chunk],
                       directions=rays.directions[:, s : s + chunk])
        out = avatar.render_rays(state, sub)
        face = out["label"] == 1
        rgb.append(out["rgb"].detach())
        nrm.append(torch.where(face[..., None], out["normals"].detach(), torch.zeros_like(out["normals"])))
        lab.append(out["label"].detach())
        dep.append(torch.where(face, out["face_t"].detach(), torch.zeros_like(out["face_t"])))
    cat = lambda xs: torch.cat(xs, dim=1)[0].cpu().numpy()  # noqa: E731
    return {"rgb": cat(rgb).reshape(H, W, 3).clip(0, 1), "normal": cat(nrm).reshape(H, W, 3),
            "label": cat(lab).reshape(H, W), "depth": cat(dep).reshape(H, W)}


def normal_image(normal: np.ndarray, camera) -> np.ndarray:
    """World unit normals [H, W, 3] → a picture in the camera frame ((n + 1) / 2, white off-surface)."""
    R = camera.R.detach().cpu().numpy().astype(np.float64) if hasattr(camera.R, "detach") else np.asarray(camera.R)
    n_cam = normal @ R.T
    # OpenCV camera (y down, z forward) → the usual normal-map colours (x right, y up, z toward the viewer)
    n_vis = n_cam * np.array([1.0, -1.0, -1.0])
    img = 0.5 * (n_vis + 1.0)
    off = np.linalg.norm(normal, axis=-1) < 0.5
    img[off] = 1.0
    return img.clip(0, 1)
