"""Geometry metrics against a ground-truth mesh: Chamfer distance, F-score, normal consistency.

Both meshes are sampled area-uniformly; every sample is matched to the other mesh either

* ``distance="surface"`` (default): by its exact closest point on the other mesh's surface
  (Warp BVH, ``wp.mesh_query_point_no_sign``), so the only sampling noise is which points are
  tested, not where the target is; or
* ``distance="points"``: by its nearest *sample* of the other mesh (Warp hash grid, exact nearest
  neighbour), the classic point-cloud Chamfer of the reconstruction literature. It is biased
  upwards by the sample spacing (≈ 0.3–0.5 × spacing on average).

Definitions (distances d unsquared, in millimetres):

* ``chamfer_pred_to_gt_mm`` = mean over pred samples of d(pred sample, gt) ("accuracy");
  ``chamfer_gt_to_pred_mm`` = mean over gt samples of d(gt sample, pred) ("completeness");
  ``chamfer_mm`` = their average, ½ (accuracy + completeness).
* ``precision@t`` = % of pred samples with d < t mm; ``recall@t`` = % of gt samples with d < t mm;
  ``fscore@t`` = 2PR / (P + R) in percent (0 when P + R = 0). Keys use ``f"{t:g}"``: ``fscore@5``.
* ``normal_consistency`` = ½ (NC_pred→gt + NC_gt→pred) in percent, NC = mean |cos| between a
  sample's face normal and the normal of the face it is matched to (orientation-free).

Percent units follow the paper's tables (NC 75.06, F5 10.22, ...).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..interop import WarpMesh, init_warp, to_warp, torch_stream, warp_device

__all__ = ["mesh_metrics", "nearest_points", "closest_points_on_mesh", "rigid_icp"]


def nearest_points(queries: torch.Tensor, points: torch.Tensor, *, cell_size: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact nearest neighbour of each query among ``points`` (Warp hash grid).

    queries [N, 3], points [M, 3] (m), M ≥ 1. Returns (index [N] long, distance [N] float32 [m]);
    ties go to the lower index. The grid search grows its radius from ``cell_size`` (default:
    bounding-box diagonal · 2 / √M, about the spacing of points on a surface) by doubling four
    times; queries still without a neighbour fall back to a brute-force scan, so the result is
    exact for any input. Not differentiable.
    """
    _check_points(queries, "queries")
    _check_points(points, "points")
    if points.shape[0] == 0:
        raise ValueError("points: expected at least one point, got shape [0, 3]")
    wp = init_warp()
    from warpavatar.kernels import nearest as kernels

    device = queries.device
    wdev = warp_device(device)
    q = queries.detach().to(torch.float32).contiguous()
    p = points.detach().to(device=device, dtype=torch.float32).contiguous()
    N = q.shape[0]
    index = torch.empty(N, dtype=torch.int32, device=device)
    distance = torch.empty(N, dtype=torch.float32, device=device)
    if N == 0:
        return index.long(), distance

    lo, hi = p.amin(0), p.amax(0)
    diagonal = float((hi - lo).norm())
    if cell_size is None:
        cell_size = 2.0 * diagonal / math.sqrt(p.shape[0]) if diagonal > 0 else 1.0
    if not cell_size > 0:
        raise ValueError(f"cell_size: expected a positive length in metres, got {cell_size}")
    # the grid hashes cells, so its dimensions only bound the memory, not the covered extent
    dims = [int(min(128, max(1, math.ceil(float(e) / cell_size)))) for e in (hi - lo)]

    qw, pw = to_warp(q, wp.vec3), to_warp(p, wp.vec3)
    iw, dw = wp.from_torch(index), wp.from_torch(distance)
    with torch_stream(device):
        grid = wp.HashGrid(dims[0], dims[1], dims[2], device=wdev)
        grid.build(points=pw, radius=cell_size)
        wp.launch(kernels.hash_grid_nearest, dim=N, inputs=[grid.id, qw, pw, cell_size, 5], outputs=[iw, dw], device=wdev)
        wp.launch(kernels.brute_force_nearest, dim=N, inputs=[qw, pw], outputs=[iw, dw], device=wdev)
    result = index.long()  # forces completion before `grid` goes out of scope on cpu
    if device.type == "cuda":
        torch.cuda.current_stream(device).synchronize()
    return result, distance


def closest_points_on_mesh(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor, *,
                           mesh: WarpMesh | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Unsigned distance from each point to a triangle mesh's surface (Warp BVH).

    points [N, 3] (m); vertices [V, 3] (m); faces [F, 3] integer. Returns (distance [N] [m],
    face [N] long id of the closest triangle, closest [N, 3] closest surface point). Not
    differentiable. ``mesh``: the BVH of (vertices, faces) on the points' device, built by the
    caller for many queries of one surface (None: built here).
    """
    _check_points(points, "points")
    _check_points(vertices, "vertices")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
        raise ValueError(f"faces: expected shape [F, 3] with F > 0, got {list(faces.shape)}")
    wp = init_warp()
    from warpavatar.kernels import nearest as kernels

    device = points.device
    q = points.detach().to(torch.float32).contiguous()
    N = q.shape[0]
    face = torch.empty(N, dtype=torch.int32, device=device)
    closest = torch.empty((N, 3), dtype=torch.float32, device=device)
    distance = torch.empty(N, dtype=torch.float32, device=device)
    if mesh is None:
        mesh = WarpMesh(vertices.to(device), faces, support_winding_number=False)
    elif mesh.device != device or mesh.vertex_count != vertices.shape[0]:
        raise ValueError(f"mesh: expected the BVH of the {vertices.shape[0]} vertices on {device}, got {mesh.vertex_count} on {mesh.device}")
    if N:
        with torch_stream(device):
            wp.launch(
                kernels.closest_point_on_mesh,
                dim=N,
                inputs=[mesh.id, to_warp(q, wp.vec3), 1.0e6],
                outputs=[wp.from_torch(face), wp.from_torch(closest, wp.vec3), wp.from_torch(distance)],
                device=warp_device(device),
            )
    face = face.long()
    if device.type == "cuda":
        torch.cuda.current_stream(device).synchronize()
    return distance, face, closest


def rigid_icp(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor, *, face_mask: torch.Tensor | None = None,
              iterations: int = 60, tolerance: float = 1e-7, reject: float = 3.0, device=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """The rigid motion (R [3, 3], t [3], float64) that best moves ``points`` [N, 3] onto the
    surface (``vertices``, ``faces``): point-to-plane ICP (Chen & Medioni), the closest surface
    point of each point and its triangle's normal as its partner, the linearised least-squares
    motion each iteration (applied as an exact rotation), until the motion changes less than
    ``tolerance`` [m at 1 m] or after ``iterations``. Point-to-plane converges in a handful of
    iterations where point-to-point creeps along sliding surfaces.

    ``face_mask`` [F] bool: only pairs whose closest triangle is one of these count (the face
    region, so that the neck stump or the back of the head cannot pull the alignment); pairs
    farther than ``reject`` × their median distance are dropped each iteration (a dent, or a
    surface the other mesh lacks). Returns (R, t, info {"iterations", "rms_mm" before and
    after over the kept pairs, "pairs"}); the aligned points are ``points @ R.T + t``.
    ``device``: where the closest-point queries run (None: the vertices' device); the surface's
    BVH is built there once."""
    _check_points(points, "points")
    device = vertices.device if device is None else torch.device(device)
    surface = WarpMesh(vertices.detach().to(device=device, dtype=torch.float32), faces.to(device), support_winding_number=False)
    src = points.detach().double().cpu()
    fv = vertices.detach().double().cpu().numpy()[faces.cpu().numpy()]
    normals = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    R, t = np.eye(3), np.zeros(3)
    first_rms, last_rms, pairs, it = None, None, 0, 0
    for it in range(1, int(iterations) + 1):
        moved = src.numpy() @ R.T + t
        dist, face, closest = closest_points_on_mesh(torch.as_tensor(moved, dtype=torch.float32, device=device), vertices, faces,
                                                     mesh=surface)
        d, face, closest = dist.double().cpu().numpy(), face.cpu().numpy(), closest.double().cpu().numpy()
        keep = np.ones(len(d), bool) if face_mask is None else face_mask.cpu().numpy()[face]
        if keep.sum() < 3:
            break
        keep &= d <= reject * max(float(np.median(d[keep])), 1e-6)
        if keep.sum() < 3:
            break
        rms = float(np.sqrt((d[keep] ** 2).mean()))
        first_rms = rms if first_rms is None else first_rms
        last_rms, pairs = rms, int(keep.sum())
        a, b, n = moved[keep], closest[keep], normals[face[keep]]
        # minimise Σ ((a + ω × a + δ − b) · n)² over the small rotation ω and shift δ (about the
        # pairs' centroid, which keeps the 6 x 6 system well conditioned)
        c = a.mean(0)
        A = np.concatenate([np.cross(a - c, n), n], axis=1)
        rhs = -((a - b) * n).sum(1)
        x = np.linalg.lstsq(A, rhs, rcond=None)[0]
        omega, delta = x[:3], x[3:]
        angle = float(np.linalg.norm(omega))
        k = omega / angle if angle > 0 else np.zeros(3)
        K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        dR = np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)
        dt = c + delta - dR @ c
        R, t = dR @ R, dR @ t + dt
        if np.abs(dR - np.eye(3)).max() + np.abs(dt).max() < tolerance:
            break
    info = {"iterations": it, "rms_before_mm": None if first_rms is None else first_rms * 1000.0,
            "rms_mm": None if last_rms is None else last_rms * 1000.0, "pairs": pairs}
    return R, t, info


def mesh_metrics(
    pred_vertices: torch.Tensor,
    pred_faces: torch.Tensor,
    gt_vertices: torch.Tensor,
    gt_faces: torch.Tensor,
    *,
    samples: int = 100_000,
    thresholds_mm: tuple[float, ...] = (5.0, 10.0),
    region_gt: torch.Tensor | None = None,
    distance: str = "surface",
    generator: torch.Generator | None = None,
) -> dict[str, float]:
    """Chamfer distance [mm], precision / recall / F-score [%] and normal consistency [%].

    Args:
        pred_vertices, gt_vertices: [V, 3] positions [m] (e.g. marching-cubes output and the
            ground-truth scan); pred_faces, gt_faces: [F, 3] integer vertex ids.
        samples: area-uniform samples drawn on each mesh.
        thresholds_mm: F-score thresholds [mm].
        region_gt: optional gt vertex mask (bool [V_gt]) or ids (long [R]) restricting the
            evaluation to a region (e.g. the cheek under the hand). A gt face belongs to the
            region when any of its vertices does. gt samples are drawn on the whole gt mesh and
            only those on region faces are kept; pred samples are kept when their match on gt
            (closest gt face, or the face of the nearest gt sample) is a region face. Each
            direction is then measured against the *whole* other mesh.
        distance: "surface" (point-to-surface) or "points" (point-to-nearest-sample); see the
            module docstring.
        generator: torch.Generator on the vertices' device, for reproducible samples.

    Returns:
        dict with chamfer_mm, chamfer_pred_to_gt_mm, chamfer_gt_to_pred_mm, for each t
        precision@t, recall@t, fscore@t, then normal_consistency, normal_consistency_pred_to_gt,
        normal_consistency_gt_to_pred, and the sample counts used, samples_pred and samples_gt.
    """
    for name, v, f in (("pred", pred_vertices, pred_faces), ("gt", gt_vertices, gt_faces)):
        _check_points(v, f"{name}_vertices")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
            raise ValueError(f"{name}_faces: expected shape [F, 3] with F > 0, got {list(f.shape)}")
    if samples < 1:
        raise ValueError(f"samples: expected >= 1, got {samples}")
    if distance not in ("surface", "points"):
        raise ValueError(f"distance: expected 'surface' or 'points', got {distance!r}")
    device = pred_vertices.device
    pv = pred_vertices.detach().to(torch.float32)
    gv = gt_vertices.detach().to(device=device, dtype=torch.float32)
    pf = pred_faces.to(device).long()
    gf = gt_faces.to(device).long()

    region_faces = None
    if region_gt is not None:
        if region_gt.dtype == torch.bool:
            if tuple(region_gt.shape) != (gv.shape[0],):
                raise ValueError(f"region_gt: expected a bool mask of shape [{gv.shape[0]}] or long ids [R], got {list(region_gt.shape)}")
            vmask = region_gt.to(device)
        else:
            if region_gt.ndim != 1:
                raise ValueError(f"region_gt: expected a bool mask of shape [{gv.shape[0]}] or long ids [R], got {list(region_gt.shape)}")
            vmask = torch.zeros(gv.shape[0], dtype=torch.bool, device=device)
            vmask[region_gt.to(device).long()] = True
        region_faces = vmask[gf].any(1)  # [F_gt]

    p_pts, p_face = _sample_surface(pv, pf, samples, generator)
    g_pts, g_face = _sample_surface(gv, gf, samples, generator)
    p_normals = _face_normals(pv, pf)
    g_normals = _face_normals(gv, gf)

    if distance == "surface":
        d_pg, match_pg, _ = closest_points_on_mesh(p_pts, gv, gf)  # pred sample → gt face
        d_gp, match_gp, _ = closest_points_on_mesh(g_pts, pv, pf)  # gt sample → pred face
    else:
        idx_pg, d_pg = nearest_points(p_pts, g_pts)
        idx_gp, d_gp = nearest_points(g_pts, p_pts)
        match_pg, match_gp = g_face[idx_pg], p_face[idx_gp]

    cos_pg = (p_normals[p_face] * g_normals[match_pg]).sum(-1).abs()
    cos_gp = (g_normals[g_face] * p_normals[match_gp]).sum(-1).abs()

    if region_faces is not None:
        keep_p = region_faces[match_pg]
        keep_g = region_faces[g_face]
        d_pg, cos_pg = d_pg[keep_p], cos_pg[keep_p]
        d_gp, cos_gp = d_gp[keep_g], cos_gp[keep_g]

    d_pg = d_pg.double() * 1000.0
    d_gp = d_gp.double() * 1000.0
    out: dict[str, float] = {}
    acc = _mean(d_pg)
    comp = _mean(d_gp)
    out["chamfer_mm"] = 0.5 * (acc + comp)
    out["chamfer_pred_to_gt_mm"] = acc
    out["chamfer_gt_to_pred_mm"] = comp
    for t in thresholds_mm:
        precision = 100.0 * _mean((d_pg < t).double())
        recall = 100.0 * _mean((d_gp < t).double())
        key = f"{t:g}"
        out[f"precision@{key}"] = precision
        out[f"recall@{key}"] = recall
        out[f"fscore@{key}"] = 0.0 if precision + recall == 0 else 2.0 * precision * recall / (precision + recall)
    nc_pg = 100.0 * _mean(cos_pg.double())
    nc_gp = 100.0 * _mean(cos_gp.double())
    out["normal_consistency"] = 0.5 * (nc_pg + nc_gp)
    out["normal_consistency_pred_to_gt"] = nc_pg
    out["normal_consistency_gt_to_pred"] = nc_gp
    out["samples_pred"] = int(d_pg.numel())
    out["samples_gt"] = int(d_gp.numel())
    return out


def _mean(x: torch.Tensor) -> float:
    # an empty set (a region no pred sample maps to) gives NaN, not a misleading 0
    return float(x.mean()) if x.numel() else float("nan")


def _check_points(x: torch.Tensor, name: str) -> None:
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name}: expected shape [N, 3], got {list(x.shape)}")


def _face_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Unit face normals [F, 3]; degenerate faces get a zero normal (|cos| = 0 against it)."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    n = torch.cross(b - a, c - a, dim=-1)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)


def _sample_surface(vertices: torch.Tensor, faces: torch.Tensor, count: int, generator: torch.Generator | None):
    """Area-uniform surface samples: (points [count, 3], face ids [count] long)."""
    from .sampling import interpolate_surface, sample_surface

    face, bary = sample_surface(vertices, faces, count, generator=generator)
    return interpolate_surface(vertices, faces, face, bary), face
