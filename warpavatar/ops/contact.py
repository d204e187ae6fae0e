"""Hand-face contact terms and interpenetration measures.

* :func:`fingertip_contact_loss` — tracking's contact term: hand contact points (fingertips)
  pulled onto their nearest contact-prone face vertices. Warp finds the K nearest region
  vertices (integer indices, no gradient); the squared distances are recomputed in torch from
  the gathered vertices, so the gradient reaches both hand points and face vertices through
  torch's own autograd (no custom backward needed: the neighbour choice is piecewise constant).
* :func:`contact_violation_loss` — avatar training's contact loss, mean(max(0, margin − f)).
* :func:`interpenetration` — evaluation: vertices of one mesh inside the other, their depths,
  and the overlap volume, by winding-number inside tests in Warp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..interop import WarpMesh, init_warp, to_warp, torch_stream, warp_device

__all__ = [
    "fingertip_contact_loss",
    "region_nearest_vertices",
    "contact_violation_loss",
    "interpenetration",
    "Interpenetration",
]


# ---------------------------------------------------------------------------------------------
# fingertip contact


def region_nearest_vertices(points: torch.Tensor, vertices: torch.Tensor, region: torch.Tensor, *, k: int = 4) -> torch.Tensor:
    """Vertex ids of the ``k`` vertices among ``region`` nearest to each point, nearest first.

    points [B, P, 3] (m); vertices [B, V, 3] (m); region [R] long vertex ids. Returns [B, P, k]
    long vertex ids (ties: lower position in ``region`` first). Not differentiable (indices).
    """
    _check_knn_inputs(points, vertices, region, k)
    return _region_knn(points, vertices, region, k)


def fingertip_contact_loss(
    hand_points: torch.Tensor,
    face_vertices: torch.Tensor,
    *,
    region: torch.Tensor,
    k: int = 4,
    radius: float | None = None,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Contact term: mean squared distance [m²] from hand contact points to their nearest face vertices.

    Args:
        hand_points: hand contact points (e.g. MANO fingertip vertices) [m], shape [B, P, 3].
        face_vertices: posed face mesh vertices [m], shape [B, V, 3].
        region: contact-prone face vertex ids (cheeks, chin, nose), long, shape [R], R ≥ k.
        k: neighbours per hand point.
        radius: if given [m], only neighbours within this distance count; a hand point with none
            is treated as not touching and drops out (weight 0).
        weights: per-point weights ≥ 0, shape [B, P] (0 switches a point off, e.g. where the
            evidence says it does not touch), or None for all ones.

    Returns:
        scalar ``Σ_bp w_bp · mean_k |h_bp − f_bpk|² / Σ_bp w_bp`` (the mean over the neighbours
        that count), 0 (still attached to the graph) when no point counts. Differentiable with
        respect to ``hand_points`` and ``face_vertices``; the neighbour search is not.
    """
    _check_knn_inputs(hand_points, face_vertices, region, k)
    B, P, _ = hand_points.shape
    if weights is not None and tuple(weights.shape) != (B, P):
        raise ValueError(f"weights: expected shape [{B}, {P}] (one per hand point), got {list(weights.shape)}")
    if radius is not None and not radius > 0:
        raise ValueError(f"radius: expected a positive distance in metres or None, got {radius}")

    ids = _region_knn(hand_points, face_vertices, region, k)  # [B, P, k]
    batch = torch.arange(B, device=face_vertices.device)[:, None, None]
    neighbours = face_vertices[batch, ids]  # [B, P, k, 3]
    squared = (hand_points[:, :, None, :] - neighbours).square().sum(-1)  # [B, P, k]

    if radius is not None:
        keep = (squared.detach() <= radius * radius).to(squared.dtype)
    else:
        keep = torch.ones_like(squared)
    kept = keep.sum(-1)  # [B, P]
    per_point = (squared * keep).sum(-1) / kept.clamp_min(1.0)
    w = torch.ones_like(per_point) if weights is None else weights.to(per_point.dtype)
    w = w * (kept > 0).to(w.dtype)
    total = w.sum()
    # no host sync: with no point counting the numerator is 0 and the denominator is made 1
    return (w * per_point).sum() / torch.where(total > 0, total, torch.ones_like(total))


def _check_knn_inputs(points, vertices, region, k):
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"hand_points: expected shape [B, P, 3], got {list(points.shape)}")
    if vertices.ndim != 3 or vertices.shape[-1] != 3 or vertices.shape[0] != points.shape[0]:
        raise ValueError(f"face_vertices: expected shape [{points.shape[0]}, V, 3], got {list(vertices.shape)}")
    if region.ndim != 1 or region.dtype not in (torch.int64, torch.int32):
        raise ValueError(f"region: expected integer vertex ids of shape [R], got {region.dtype} {list(region.shape)}")
    if not 1 <= k <= region.shape[0]:
        raise ValueError(f"k: expected 1 <= k <= R = {region.shape[0]} (region size), got {k}")
    if region.numel() and (int(region.min()) < 0 or int(region.max()) >= vertices.shape[1]):
        raise ValueError(f"region: vertex ids must lie in [0, {vertices.shape[1]})")


def _region_knn(points, vertices, region, k):
    wp = init_warp()
    from warpavatar.kernels import contact as kernels

    device = points.device
    B, P, _ = points.shape
    pts = points.detach().to(torch.float32).contiguous()
    verts = vertices.detach().to(device=device, dtype=torch.float32).contiguous()
    reg = region.to(device=device, dtype=torch.int32).contiguous()
    slots = torch.empty((B, P, k), dtype=torch.int32, device=device)
    squared = torch.empty((B, P, k), dtype=torch.float32, device=device)
    with torch_stream(device):
        wp.launch(
            kernels.region_knn,
            dim=(B, P),
            inputs=[to_warp(pts, wp.vec3), to_warp(verts, wp.vec3), to_warp(reg), k],
            outputs=[wp.from_torch(slots), wp.from_torch(squared)],
            device=warp_device(device),
        )
    return region.to(device)[slots.long()]


# ---------------------------------------------------------------------------------------------
# contact violation


def contact_violation_loss(field_values: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """Avatar contact loss: ``mean(max(0, margin − f))`` over field values f at hand-surface samples.

    field_values: any shape, the face field (an SDF/occupancy-style network output whose
    negative values mean the face occupies the point; the caller shifts occupancy so that the
    surface is at 0) at points sampled on the hand surface. margin: the clearance (same units as
    f, >= 0) the face must keep from the hand; 0 is the paper's loss. Returns a scalar.

    Pure torch on purpose: one elementwise clamp and a mean on a network output that is already
    a torch tensor; a Warp kernel would only add a copy and a custom backward.
    """
    if field_values.numel() == 0:
        raise ValueError("field_values: expected at least one value, got an empty tensor")
    if not margin >= 0.0:
        raise ValueError(f"margin: expected >= 0, got {margin}")
    return torch.relu(margin - field_values).mean()


# ---------------------------------------------------------------------------------------------
# interpenetration


@dataclass
class Interpenetration:
    """How far two meshes A and B interpenetrate.

    Counts are vertices inside by the generalised winding number (> 0.5). Depth of a vertex is
    its distance to the other mesh's surface [mm]; max/mean are over the penetrating vertices
    (0 when none). The overlap volume is a stratified Monte Carlo estimate of the volume inside
    both meshes, sampled in the intersection of their bounding boxes.
    """

    a_in_b_count: int  # vertices of A inside B
    b_in_a_count: int  # vertices of B inside A
    max_depth_mm: float  # deepest vertex of A inside B [mm]
    mean_depth_mm: float  # mean depth of the vertices of A inside B [mm]
    max_depth_b_in_a_mm: float  # deepest vertex of B inside A [mm]
    mean_depth_b_in_a_mm: float  # mean depth of the vertices of B inside A [mm]
    volume_m3: float  # overlap volume [m³]
    volume_samples: int  # samples the volume estimate used (0: bounding boxes disjoint)
    a_inside_b: torch.Tensor  # [V_a] bool, which vertices of A are inside B
    b_inside_a: torch.Tensor  # [V_b] bool, which vertices of B are inside A

    @property
    def volume_cm3(self) -> float:
        """Overlap volume [cm³] (1 m³ = 10⁶ cm³)."""
        return self.volume_m3 * 1.0e6

    @property
    def volume_mm3(self) -> float:
        """Overlap volume [mm³] (1 m³ = 10⁹ mm³)."""
        return self.volume_m3 * 1.0e9


def interpenetration(
    vertices_a: torch.Tensor,
    faces_a: torch.Tensor,
    vertices_b: torch.Tensor,
    faces_b: torch.Tensor,
    *,
    volume_samples: int = 32768,
    seed: int = 0,
    winding_accuracy: float = 2.0,
) -> Interpenetration:
    """Measure the interpenetration of mesh A (e.g. the hand) and mesh B (e.g. the face).

    Args:
        vertices_a: [V_a, 3] positions [m]; faces_a: [F_a, 3] integer vertex ids.
        vertices_b: [V_b, 3] positions [m]; faces_b: [F_b, 3] integer vertex ids.
        volume_samples: samples for the overlap volume (rounded up to a full nx·ny·nz jittered
            grid over the bounding-box overlap, one sample per cell); 0 skips the volume.
        seed: seed of the jitter.
        winding_accuracy: Warp's fast-winding-number accuracy parameter (larger: more exact).

    Not differentiable (an evaluation measure); the SDF op provides a differentiable penalty.
    Meshes need not be watertight: the winding number degrades gracefully on small holes.
    """
    for name, v, f in (("vertices_a", vertices_a, faces_a), ("vertices_b", vertices_b, faces_b)):
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"{name}: expected shape [V, 3], got {list(v.shape)}")
        fname = "faces" + name[-2:]
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
            raise ValueError(f"{fname}: expected shape [F, 3] with F > 0, got {list(f.shape)}")
    if volume_samples < 0:
        raise ValueError(f"volume_samples: expected >= 0, got {volume_samples}")

    wp = init_warp()
    from warpavatar.kernels import contact as kernels

    device = vertices_a.device
    wdev = warp_device(device)
    vb = vertices_b.to(device)
    mesh_a = WarpMesh(vertices_a, faces_a)
    mesh_b = WarpMesh(vb, faces_b)

    def inside_of(mesh, points):
        pts = points.detach().to(torch.float32).contiguous()
        inside = torch.empty(pts.shape[0], dtype=torch.int32, device=device)
        depth = torch.empty(pts.shape[0], dtype=torch.float32, device=device)
        with torch_stream(device):
            wp.launch(
                kernels.inside_and_depth,
                dim=pts.shape[0],
                inputs=[mesh.id, to_warp(pts, wp.vec3), winding_accuracy, 0.5],
                outputs=[wp.from_torch(inside), wp.from_torch(depth)],
                device=wdev,
            )
        inside = inside.bool()
        d = depth[inside]
        if d.numel() == 0:
            return inside, 0.0, 0.0
        return inside, float(d.max()) * 1000.0, float(d.mean()) * 1000.0

    a_in_b, max_ab, mean_ab = inside_of(mesh_b, vertices_a)
    b_in_a, max_ba, mean_ba = inside_of(mesh_a, vb)

    lower = torch.maximum(vertices_a.detach().amin(0), vb.detach().amin(0)).double().cpu()
    upper = torch.minimum(vertices_a.detach().amax(0), vb.detach().amax(0)).double().cpu()
    extent = upper - lower
    volume = 0.0
    used = 0
    if volume_samples > 0 and bool((extent > 0).all()):
        # cells as close to cubes as the box allows: n_i ∝ extent_i with Π n_i ≈ volume_samples
        side = (float(extent.prod()) / volume_samples) ** (1.0 / 3.0)
        n = [max(1, math.ceil(float(e) / side)) for e in extent]
        cell = extent / torch.tensor(n, dtype=torch.float64)
        used = n[0] * n[1] * n[2]
        count = torch.zeros(1, dtype=torch.int32, device=device)
        with torch_stream(device):
            wp.launch(
                kernels.overlap_volume_samples,
                dim=used,
                inputs=[
                    mesh_a.id,
                    mesh_b.id,
                    wp.vec3(*[float(x) for x in lower]),
                    wp.vec3(*[float(x) for x in cell]),
                    n[0],
                    n[1],
                    seed,
                    winding_accuracy,
                    0.5,
                ],
                outputs=[wp.from_torch(count)],
                device=wdev,
            )
        volume = int(count.item()) * float(cell.prod())

    return Interpenetration(
        a_in_b_count=int(a_in_b.sum()),
        b_in_a_count=int(b_in_a.sum()),
        max_depth_mm=max_ab,
        mean_depth_mm=mean_ab,
        max_depth_b_in_a_mm=max_ba,
        mean_depth_b_in_a_mm=mean_ba,
        volume_m3=volume,
        volume_samples=used,
        a_inside_b=a_in_b,
        b_inside_a=b_in_a,
    )
