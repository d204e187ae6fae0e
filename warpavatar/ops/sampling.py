"""Area-weighted surface samples, stored as (triangle, barycentric) pairs that ride with the mesh.

A sample is a triangle index and barycentric weights, not a position: interpolating it on the
vertices of any frame gives the "same" material point of a deforming mesh, and the position is
differentiable w.r.t. those vertices.

Why pure torch and no Warp kernel: every step is a dense, data-parallel tensor op with no
search or irregular traversal (triangle areas, one ``torch.multinomial`` over F weights, a gather
of three corners per sample and a weighted sum). torch already runs these as fused vectorised
kernels on cpu and cuda and differentiates them exactly; a Warp kernel would only add a launch,
interop and a hand-written backward for the same arithmetic.
"""

from __future__ import annotations

import torch

__all__ = ["sample_surface", "interpolate_surface", "surface_normals_at", "triangle_areas"]


def _check_vertices_faces(vertices: torch.Tensor, faces: torch.Tensor) -> None:
    if vertices.ndim not in (2, 3) or vertices.shape[-1] != 3 or not vertices.is_floating_point():
        raise ValueError(f"vertices: expected a float tensor of shape [V, 3] or [B, V, 3], got {list(vertices.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.is_floating_point():
        raise ValueError(f"faces: expected an integer tensor of shape [F, 3], got {list(faces.shape)}")


def _corners(vertices: torch.Tensor, faces: torch.Tensor, face_ids: torch.Tensor) -> torch.Tensor:
    """Corner positions [..., count, 3 corners, 3] of the triangles ``face_ids`` [count]."""
    tri = faces.long().to(vertices.device)[face_ids.long().to(vertices.device)]  # [count, 3]
    return vertices[..., tri, :]


def triangle_areas(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Triangle areas [m²], shape [F] (or [B, F] for vertices [B, V, 3])."""
    _check_vertices_faces(vertices, faces)
    p = vertices[..., faces.long(), :]  # [..., F, 3, 3]
    return 0.5 * torch.linalg.cross(p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :]).norm(dim=-1)


def sample_surface(
    vertices: torch.Tensor, faces: torch.Tensor, count: int, *, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw ``count`` points uniformly (by area) on a triangle mesh.

    Args:
        vertices: positions [m], shape [V, 3] or [B, V, 3] (then the first frame's areas are used).
        faces: triangles, shape [F, 3] integer.
        count: number of samples.
        generator: optional torch generator (on the vertices' device) for reproducible draws.

    Returns:
        ``face_ids`` [count] long and ``bary`` [count, 3] (weights of the triangle's three
        corners, in ``faces`` order, vertices' dtype), on the vertices' device. Not
        differentiable (a draw); positions come from :func:`interpolate_surface`.
    """
    _check_vertices_faces(vertices, faces)
    if int(count) != count or count < 0:
        raise ValueError(f"count: expected a non-negative integer, got {count}")
    count = int(count)
    with torch.no_grad():
        frame = vertices[0] if vertices.ndim == 3 else vertices
        areas = triangle_areas(frame.detach(), faces.to(frame.device))
        total = areas.sum()
        if faces.shape[0] == 0 or not torch.isfinite(total) or total <= 0:
            raise ValueError("vertices, faces: expected a mesh with positive, finite total surface area")
        if count == 0:
            return torch.zeros(0, dtype=torch.long, device=frame.device), torch.zeros(0, 3, dtype=frame.dtype, device=frame.device)
        # multinomial wants float weights; float64 keeps tiny triangles' probabilities exact enough
        face_ids = torch.multinomial(areas.double() / total.double(), count, replacement=True, generator=generator)
        # uniform on a triangle: (1 − √r1, √r1 (1 − r2), √r1 r2) (Osada et al. 2002)
        r = torch.rand(count, 2, dtype=frame.dtype, device=frame.device, generator=generator)
        s = r[:, 0].sqrt()
        bary = torch.stack([1.0 - s, s * (1.0 - r[:, 1]), s * r[:, 1]], dim=-1)
    return face_ids, bary


def interpolate_surface(vertices: torch.Tensor, faces: torch.Tensor, face_ids: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
    """Positions of surface samples on (possibly deformed) vertices; differentiable in both.

    vertices [V, 3] or [B, V, 3] [m]; faces [F, 3]; face_ids [count]; bary [count, 3].
    Returns points [count, 3] or [B, count, 3] [m] (matching the vertices' batching).
    """
    _check_vertices_faces(vertices, faces)
    if face_ids.ndim != 1:
        raise ValueError(f"face_ids: expected shape [count], got {list(face_ids.shape)}")
    if tuple(bary.shape) != (face_ids.shape[0], 3):
        raise ValueError(f"bary: expected shape [{face_ids.shape[0]}, 3], got {list(bary.shape)}")
    corners = _corners(vertices, faces, face_ids)  # [..., count, 3, 3]
    return (bary.to(device=vertices.device, dtype=vertices.dtype).unsqueeze(-1) * corners).sum(-2)


def surface_normals_at(vertices: torch.Tensor, faces: torch.Tensor, face_ids: torch.Tensor) -> torch.Tensor:
    """Unit face normals (right-hand rule on ``faces`` winding) of the sampled triangles.

    vertices [V, 3] or [B, V, 3]; faces [F, 3]; face_ids [count]. Returns [count, 3] or
    [B, count, 3]; differentiable in the vertices.
    """
    _check_vertices_faces(vertices, faces)
    if face_ids.ndim != 1:
        raise ValueError(f"face_ids: expected shape [count], got {list(face_ids.shape)}")
    corners = _corners(vertices, faces, face_ids)
    normal = torch.linalg.cross(corners[..., 1, :] - corners[..., 0, :], corners[..., 2, :] - corners[..., 0, :])
    return torch.nn.functional.normalize(normal, dim=-1)
