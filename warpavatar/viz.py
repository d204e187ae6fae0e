"""Pictures for people: shaded renders of meshes, side-by-side panels.

Shading is a headlight Lambert term plus ambient on the ray-cast normals; it is only meant to
make shapes readable, not to be photometric.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

__all__ = ["plot_loss_curve", "shade", "render_meshes", "hstack_images", "heat_colors", "signed_heat_colors", "heat_picture"]

SKIN = (0.87, 0.68, 0.58)
HAND_SKIN = (0.80, 0.60, 0.50)
BACKGROUND = (1.0, 1.0, 1.0)


def shade(result, camera_dirs: torch.Tensor, colors: Sequence[Sequence[float]], *, background=BACKGROUND) -> np.ndarray:
    """RGB [B, H, W, 3] in [0, 1] from a :class:`~warpavatar.ops.raycast.RenderResult`.

    ``camera_dirs`` [B, H, W, 3] are the unit ray directions (world); ``colors`` one RGB per mesh label.
    """
    normal = result.normal.detach().float()
    lambert = (-(normal * camera_dirs.float()).sum(-1)).clamp(0.0, 1.0)
    intensity = 0.25 + 0.75 * lambert
    palette = torch.tensor(list(colors), dtype=torch.float32, device=normal.device)
    label = result.label.clamp(min=0)
    rgb = palette[label] * intensity[..., None]
    if result.attributes is not None and result.attributes.shape[-1] == 3:
        has_colour = result.attributes.detach().abs().sum(-1) > 0
        rgb = torch.where(has_colour[..., None], result.attributes.detach().float() * intensity[..., None], rgb)
    bg = torch.tensor(background, dtype=torch.float32, device=normal.device)
    rgb = torch.where(result.mask[..., None], rgb, bg)
    return rgb.cpu().numpy()


def render_meshes(meshes, cameras, *, colors=(SKIN, HAND_SKIN), attributes=None) -> np.ndarray:
    """Ray-cast and shade; ``meshes`` as for :func:`warpavatar.ops.raycast.render`. Returns [B, H, W, 3]."""
    from .ops.raycast import render

    cameras = list(cameras)
    with torch.no_grad():
        result = render(meshes, cameras, attributes=attributes)
        dirs = torch.stack(
            [c.rays(device=result.depth.device)[1].reshape(c.height, c.width, 3) for c in cameras]
        ).to(result.normal.dtype)
    return shade(result, dirs, colors)


def heat_colors(values: np.ndarray, vmax: float) -> np.ndarray:
    """Per-vertex values [V] → RGB [V, 3] in [0, 1] (matplotlib inferno over 0..vmax)."""
    import matplotlib

    x = np.clip(np.asarray(values, dtype=np.float64) / max(vmax, 1e-9), 0.0, 1.0)
    return matplotlib.colormaps["inferno"](x)[:, :3].astype(np.float32)


def signed_heat_colors(values: np.ndarray, vmax: float) -> np.ndarray:
    """Per-vertex signed values [V] → RGB [V, 3] in [0, 1]: matplotlib RdBu reversed over
    −vmax..vmax (blue negative, white zero, red positive; clipped beyond)."""
    import matplotlib

    x = np.clip(0.5 + 0.5 * np.asarray(values, dtype=np.float64) / max(vmax, 1e-9), 0.0, 1.0)
    return matplotlib.colormaps["RdBu_r"](x)[:, :3].astype(np.float32)


def heat_picture(face_v, face_f, colors, hand_v, hand_f, camera) -> np.ndarray:
    """A mesh with per-vertex colours [V, 3] (and, unless ``hand_v`` is None, the hand in grey)
    ray-cast through ``camera``: RGB [H, W, 3] in [0, 1]."""
    from .ops.raycast import render

    meshes = [(torch.as_tensor(face_v, dtype=torch.float32), torch.as_tensor(face_f, dtype=torch.long))]
    # shade() takes an all-zero attribute for "no colour": keep black vertices black, not palette grey
    attrs = [torch.as_tensor(np.maximum(colors, 1e-3), dtype=torch.float32)]
    palette = [(0.8, 0.8, 0.8)]
    if hand_v is not None:
        meshes.append((torch.as_tensor(hand_v, dtype=torch.float32), torch.as_tensor(hand_f, dtype=torch.long)))
        attrs.append(None)
        palette.append((0.55, 0.55, 0.55))
    with torch.no_grad():
        r = render(meshes, [camera], attributes=attrs)
        dirs = camera.rays()[1].reshape(1, camera.height, camera.width, 3).float()
    return shade(r, dirs, palette)[0]


def hstack_images(images: Sequence[np.ndarray]) -> np.ndarray:
    """Concatenate [H, W, 3] images left to right."""
    return np.concatenate(list(images), axis=1)


def orbit_cameras(vertices: torch.Tensor, *, yaws_deg=(0.0, 35.0), width: int = 384, height: int = 384, fov_deg: float = 30.0, margin: float = 1.25):
    """Cameras on a horizontal circle around a mesh's bounding box, framing all of it.

    ``vertices`` [V, 3] world [m] with y up and the face looking along +z; yaw 0 is straight
    in front, positive yaw moves the camera toward +x (the subject's left).
    """
    from .camera import PinholeCamera

    v = vertices.detach().double().cpu()
    lo, hi = v.min(0).values, v.max(0).values
    centre = 0.5 * (lo + hi)
    radius = 0.5 * float((hi - lo).norm()) * margin
    focal = 0.5 * width / np.tan(np.radians(fov_deg) / 2.0)
    distance = radius / np.sin(np.radians(fov_deg) / 2.0)
    cameras = []
    for yaw in yaws_deg:
        a = np.radians(yaw)
        eye = centre + distance * torch.tensor([np.sin(a), 0.0, np.cos(a)], dtype=torch.float64)
        cameras.append(PinholeCamera.look_at(eye, centre, (0.0, 1.0, 0.0), width=width, height=height, fx=focal))
    return cameras


def plot_loss_curve(path, series: dict, *, iterations=None, title: str | None = None, smooth: bool = False) -> None:
    """A PNG of loss terms against the iteration, log scale (non-positive values left out).

    ``series``: name -> values [n] (``"total"`` drawn thicker); ``iterations``: the x values [n]
    (default 0 … n−1); ``smooth``: a running mean over about a fiftieth of the curve (noisy
    per-step losses of a fit)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .fileio import atomic_path

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    drawn = 0
    for name, values in series.items():
        y = np.asarray(values, dtype=np.float64)
        if not (np.isfinite(y) & (y > 0)).any():
            continue
        x = np.arange(len(y)) if iterations is None else np.asarray(iterations)
        w = max(1, len(y) // 50) if smooth else 1
        if w > 1:
            y = np.convolve(np.nan_to_num(y), np.ones(w) / w, mode="same")
        ax.plot(x, np.where(y > 0, y, np.nan), label=name, lw=2.0 if name == "total" else 1.0)
        drawn += 1
    if drawn:
        ax.set_yscale("log")
        ax.legend(fontsize=7, ncol=2)
    ax.set_xlabel("iteration")
    ax.set_ylabel("weighted loss")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)

