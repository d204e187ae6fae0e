"""Surfaces of the learned SDFs as triangle meshes (marching cubes, skimage).

:func:`extract_face_mesh` meshes one frame's deformed SDF (the per-frame export),
:func:`canonical_surface_mesh` the canonical SDF (the rig's mesh); both on the grid of
:func:`face_grid` (the head box + 15 % padding, ``resolution`` cells along its longest side)
inside the sphere where the field is trained, keeping the largest connected component.

Surfaces: the SDF is negative inside; skimage's default ``gradient_direction = "descent"``
then winds the faces outward (positive volume).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["face_grid", "surface_mesh", "extract_face_mesh", "canonical_surface_mesh"]


def face_grid(head_vertices: torch.Tensor, resolution: int, *, padding: float = 0.15):
    """(grid points [nx, ny, nz, 3] m, origin [3], spacing float m) over a padded bounding box
    of ``head_vertices`` [V, 3] with ``resolution`` cells along its longest side."""
    v = head_vertices.detach().double().cpu()
    lo, hi = v.min(0).values, v.max(0).values
    pad = padding * (hi - lo).max()
    lo, hi = lo - pad, hi + pad
    spacing = float((hi - lo).max()) / int(resolution)
    counts = [int(np.ceil(float(hi[i] - lo[i]) / spacing)) + 1 for i in range(3)]
    axes = [lo[i] + spacing * torch.arange(counts[i], dtype=torch.float64) for i in range(3)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)
    return grid.float(), lo.numpy(), spacing


def surface_mesh(sdf_of_points, bounds_vertices: torch.Tensor, center: torch.Tensor, radius: torch.Tensor, resolution: int,
                  *, keep_largest: bool = True):
    """Marching cubes of ``sdf_of_points`` (points [1, N, 3] -> SDF [1, N] m) on the grid of
    :func:`face_grid` over ``bounds_vertices``, intersected with the sphere (``center``, ``radius``).
    Returns (vertices [V, 3] m float32, faces [F, 3] int64, info dict). Raises RuntimeError when
    the SDF has no zero crossing."""
    from skimage.measure import marching_cubes

    grid, origin, spacing = face_grid(bounds_vertices, resolution)
    shape = grid.shape[:3]
    pts = grid.reshape(1, -1, 3).to(bounds_vertices.device)
    with torch.no_grad():
        # intersect with the rendering's bounding sphere: the field is unconstrained outside it
        # (no ray samples there), and stray negative values far off would close onto the grid's
        # walls; only points inside the sphere need the (costly) network evaluation
        sphere = (pts[0] - center).norm(dim=-1) - radius
        sdf = sphere.clone()
        inside = sphere < 0
        if bool(inside.any()):
            sdf[inside] = torch.maximum(sdf_of_points(pts[:, inside])[0], sphere[inside])
        sdf = sdf.reshape(shape).cpu().numpy()
    if not (sdf.min() < 0.0 < sdf.max()):
        raise RuntimeError(f"export: the SDF has no zero crossing on the grid (range {sdf.min():.4f}..{sdf.max():.4f} m)")
    # one layer of "outside" around the grid: a surface reaching the grid's walls is closed there
    sdf = np.pad(sdf, 1, mode="constant", constant_values=spacing)
    origin = origin - spacing
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(spacing,) * 3, gradient_direction="descent")
    verts = verts + origin[None]
    faces = faces.astype(np.int64)
    components = 1
    if keep_largest and len(faces):
        import trimesh

        mesh = trimesh.Trimesh(verts, faces, process=True)
        parts = mesh.split(only_watertight=False)
        components = len(parts)
        if components > 1:
            mesh = max(parts, key=lambda m: len(m.faces))
        verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64)
    info = {"grid_shape": list(shape), "spacing_mm": spacing * 1000.0, "origin": origin.tolist(),
            "components": components, "vertices": int(len(verts)), "faces": int(len(faces))}
    return verts.astype(np.float32), faces, info


def extract_face_mesh(avatar, frame_state, resolution: int, *, keep_largest: bool = True):
    """Marching cubes of the deformed SDF of one frame. Returns (vertices [V, 3] m float32,
    faces [F, 3] int64, info dict). Raises RuntimeError when the SDF has no zero crossing."""
    return surface_mesh(lambda p: avatar.deformed_sdf(p, frame_state), frame_state.head_vertices[0], frame_state.center[0],
                         frame_state.radius[0], resolution, keep_largest=keep_largest)


def canonical_surface_mesh(avatar, template_vertices: torch.Tensor, resolution: int):
    """Marching cubes of the canonical SDF over the canonical template [V, 3] m (its bounding box
    padded as the per-frame meshes', inside the sphere the avatar normalises by)."""
    center = avatar.center.reshape(3).to(template_vertices.device)
    radius = torch.as_tensor(float(avatar.norm_radius), device=template_vertices.device)
    return surface_mesh(lambda p: avatar.canonical_sdf(p), template_vertices, center, radius, resolution)
