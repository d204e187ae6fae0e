"""Ray-cast rendering of triangle meshes through OpenCV pinhole cameras (Warp BVH queries).

:func:`render` shoots one ray through every pixel centre of every frame and keeps the closest
hit over several meshes (face, hand, ...): z-depth, mask, camera-facing normal, mesh label,
triangle id, barycentrics, world hit point and interpolated per-vertex attributes.

How the work is split, and why:

1. Visibility (Warp, one launch over B*H*W rays): ``wp.mesh_query_ray`` on one BVH per
   (frame, mesh) finds the closest triangle. Which triangle is hit is piecewise constant in the
   vertices, so this step has no useful derivative and runs without a tape.
2. Geometry (torch, only on the hit pixels): with the hit triangle fixed, the ray-triangle
   intersection is recomputed in closed form (Möller–Trumbore). Depth, barycentrics, hit point,
   normal and attributes are smooth functions of the triangle's three vertices there, so torch
   autograd gives their exact derivative w.r.t. the vertices for that triangle. This is the
   "adjoint" of the renderer: elementwise and cheap (a few gathers and cross products per hit
   pixel), so an extra Warp adjoint kernel would buy nothing. Silhouette (visibility) changes
   are not differentiated. Camera parameters are treated as constants.

BVHs are kept in a :class:`BVHCache` (a module-wide one by default) and refitted in place
when the same faces tensor comes back with new vertices, instead of being rebuilt.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from ..camera import PinholeCamera, stack_cameras
from ..interop import WarpMesh, init_warp, to_warp, torch_stream, warp_device

__all__ = ["render", "RenderResult", "BVHCache"]


@dataclass
class RenderResult:
    """Per-pixel render of B frames of size H x W.

    depth [B, H, W]: camera z of the closest hit [m] (z-depth, not ray length); 0 on background.
    mask [B, H, W] bool: True where a ray hit a mesh.
    normal [B, H, W, 3]: unit geometric (face) normal of the hit triangle in world coordinates,
        flipped to face the camera; 0 on background. For smooth shading pass vertex normals
        as an attribute.
    label [B, H, W] long: index of the hit mesh in ``meshes``; −1 on background.
    face_id [B, H, W] long: index of the hit triangle in that mesh's faces; −1 on background.
    bary [B, H, W, 3]: barycentric weights of the hit point w.r.t. ``faces[face_id]``'s three
        vertices, in order; 0 on background.
    points [B, H, W, 3]: world hit point [m]; 0 on background.
    attributes [B, H, W, C] or None: interpolated per-vertex attributes; 0 on background and on
        pixels of meshes given no attribute.
    depth, bary, points, normal and attributes are differentiable w.r.t. the vertices.
    """

    depth: torch.Tensor
    mask: torch.Tensor
    normal: torch.Tensor
    label: torch.Tensor
    face_id: torch.Tensor
    bary: torch.Tensor
    points: torch.Tensor
    attributes: torch.Tensor | None


class BVHCache:
    """One :class:`~warpavatar.interop.WarpMesh` per (mesh slot, frame), refitted when reused.

    An entry is reused when the same faces tensor object (unchanged in place) comes back in the
    same slot and frame with the same vertex count, device: its vertices are copied in and the
    BVH refitted. Anything else builds a new BVH. At most ``max_entries`` BVHs are kept (least
    recently used dropped first): keep it at least frames x meshes, or every call rebuilds. The
    cache holds references to the faces tensors it keys on.
    """

    def __init__(self, max_entries: int = 256):
        self.max_entries = int(max_entries)
        self._entries: OrderedDict[tuple, tuple[torch.Tensor, int, WarpMesh]] = OrderedDict()

    def clear(self) -> None:
        self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)

    def mesh(self, slot: int, frame: int, vertices: torch.Tensor, faces: torch.Tensor) -> WarpMesh:
        """The BVH of ``vertices`` [V, 3], ``faces`` [F, 3] for (slot, frame), refitted or built."""
        key = (slot, frame, str(vertices.device), int(vertices.shape[0]))
        entry = self._entries.get(key)
        if entry is not None and entry[0] is faces and entry[1] == faces._version:
            self._entries.move_to_end(key)
            entry[2].update(vertices)
            return entry[2]
        warp_mesh = WarpMesh(vertices, faces, support_winding_number=False)
        self._entries[key] = (faces, faces._version, warp_mesh)
        self._entries.move_to_end(key)
        while len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)
        return warp_mesh


_DEFAULT_CACHE = BVHCache()


def _check_meshes(meshes) -> list[tuple[torch.Tensor, torch.Tensor]]:
    if isinstance(meshes, tuple) and len(meshes) == 2 and isinstance(meshes[0], torch.Tensor):
        raise ValueError("meshes: expected a list of (vertices, faces) pairs, got a single pair; wrap it in a list")
    meshes = list(meshes)
    if not meshes:
        raise ValueError("meshes: expected at least one (vertices, faces) pair")
    checked = []
    for m, pair in enumerate(meshes):
        if len(pair) != 2:
            raise ValueError(f"meshes[{m}]: expected a (vertices, faces) pair")
        vertices, faces = pair
        if vertices.ndim not in (2, 3) or vertices.shape[-1] != 3 or not vertices.is_floating_point():
            raise ValueError(f"meshes[{m}] vertices: expected a float tensor of shape [B, V, 3] or [V, 3], got {list(vertices.shape)}")
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.is_floating_point() or faces.shape[0] == 0:
            raise ValueError(f"meshes[{m}] faces: expected an integer tensor of shape [F, 3] with F > 0, got {list(faces.shape)}")
        if faces.device != vertices.device or vertices.device != meshes[0][0].device:
            raise ValueError(f"meshes[{m}]: expected vertices and faces on {meshes[0][0].device}")
        checked.append((vertices, faces))
    return checked


def render(
    meshes: Sequence[tuple[torch.Tensor, torch.Tensor]],
    cameras: Sequence[PinholeCamera] | PinholeCamera,
    *,
    attributes: Sequence[torch.Tensor | None] | None = None,
    max_depth: float = 10.0,
    cache: BVHCache | None = None,
) -> RenderResult:
    """Ray-cast B frames of several meshes; see :class:`RenderResult` for the outputs.

    Args:
        meshes: list of M ``(vertices, faces)`` pairs, one per object: vertices [B, V_m, 3] [m]
            (or [V_m, 3]: the same in every frame), faces [F_m, 3] integer. All on one device;
            outputs take the first mesh's vertex dtype.
        cameras: list of B :class:`~warpavatar.camera.PinholeCamera` (one per frame, all of one
            image size H x W), or a single camera used for every frame.
        attributes: None, or a list of M per-vertex tensors [B, V_m, C] or [V_m, C] (or None for
            a mesh without attributes); C must agree across meshes.
        max_depth: farthest z-depth [m] that counts as a hit.
        cache: where BVHs are kept and refitted between calls; None uses a module-wide cache.
    """
    wp = init_warp()
    from ..kernels.raycast import raycast_first_hit

    meshes = _check_meshes(meshes)
    M = len(meshes)
    device = meshes[0][0].device
    dtype = meshes[0][0].dtype
    if not max_depth > 0:
        raise ValueError(f"max_depth: expected a positive depth in metres, got {max_depth}")

    batch_sizes = {v.shape[0] for v, _ in meshes if v.ndim == 3}
    if len(batch_sizes) > 1:
        raise ValueError(f"meshes: expected one frame count B across the [B, V, 3] vertices, got {sorted(batch_sizes)}")
    if isinstance(cameras, PinholeCamera):
        B = batch_sizes.pop() if batch_sizes else 1
        cameras = [cameras] * B
    else:
        cameras = list(cameras)
        B = len(cameras)
        if batch_sizes and batch_sizes != {B}:
            raise ValueError(f"meshes: expected vertices of shape [{B}, V, 3] to match the {B} cameras, got B={batch_sizes.pop()}")
    intrinsics32, rotations32, translations32 = stack_cameras(cameras, dtype=torch.float32, device=device)
    H, W = cameras[0].height, cameras[0].width
    pixel_count = H * W
    N = B * pixel_count

    vertices_b = [v.to(dtype) if v.ndim == 3 else v.to(dtype).unsqueeze(0).expand(B, -1, -1) for v, _ in meshes]
    faces_l = [f.long() for _, f in meshes]

    if attributes is not None:
        attributes = list(attributes)
        if len(attributes) != M:
            raise ValueError(f"attributes: expected a list of {M} entries (one per mesh), got {len(attributes)}")
        channels = None
        attr_b: list[torch.Tensor | None] = []
        for m, a in enumerate(attributes):
            if a is None:
                attr_b.append(None)
                continue
            V_m = vertices_b[m].shape[1]
            if not (a.ndim == 2 and a.shape[0] == V_m) and not (a.ndim == 3 and a.shape[:2] == (B, V_m)):
                raise ValueError(f"attributes[{m}]: expected shape [{B}, {V_m}, C] or [{V_m}, C], got {list(a.shape)}")
            if channels is not None and a.shape[-1] != channels:
                raise ValueError(f"attributes[{m}]: expected C={channels} channels like the other meshes, got {a.shape[-1]}")
            channels = a.shape[-1]
            attr_b.append(a if a.ndim == 3 else a.unsqueeze(0).expand(B, -1, -1))
        if channels is None:
            raise ValueError("attributes: expected at least one tensor (or attributes=None)")
        attr_dtype = dtype
        for a in attr_b:
            if a is not None:
                attr_dtype = torch.promote_types(attr_dtype, a.dtype)

    # ---- 1. visibility in Warp ------------------------------------------------------------
    cache = _DEFAULT_CACHE if cache is None else cache
    mesh_ids = np.zeros((B, M), dtype=np.uint64)
    # hold every BVH of this call: a small cache may evict one before the launch, and a
    # wp.Mesh freed while its id is in use is a dangling pointer
    live_meshes = []
    with torch.no_grad():
        for m, (verts, faces) in enumerate(meshes):
            if verts.ndim == 2:  # the same in every frame: one BVH serves all frames
                live_meshes.append(cache.mesh(m, 0, verts.detach().to(torch.float32), faces))
                mesh_ids[:, m] = live_meshes[-1].id
                continue
            for b in range(B):
                live_meshes.append(cache.mesh(m, b, verts[b].detach().to(torch.float32), faces))
                mesh_ids[b, m] = live_meshes[-1].id

    wdev = warp_device(device)
    hit_depth = torch.empty(N, dtype=torch.float32, device=device)
    hit_face = torch.empty(N, dtype=torch.int32, device=device)
    hit_label = torch.empty(N, dtype=torch.int32, device=device)
    with torch_stream(device):
        mesh_ids_wp = wp.array(mesh_ids, dtype=wp.uint64, device=wdev)
        wp.launch(
            raycast_first_hit,
            dim=N,
            inputs=[
                mesh_ids_wp,
                to_warp(intrinsics32, wp.vec4),
                to_warp(rotations32, wp.mat33),
                to_warp(translations32, wp.vec3),
                W,
                H,
                float(max_depth),
            ],
            outputs=[to_warp(hit_depth), to_warp(hit_face), to_warp(hit_label)],
            device=wdev,
        )
    label = hit_label.long()
    face_id = hit_face.long()

    # ---- 2. differentiable geometry in torch, on hit pixels only -----------------------------
    intrinsics, rotations, translations = stack_cameras(cameras, dtype=dtype, device=device)
    sel_all, depth_all, bary_all, points_all, normal_all, attr_sel, attr_val = [], [], [], [], [], [], []
    for m in range(M):
        sel = torch.nonzero(label == m).squeeze(1)
        frame = sel // pixel_count
        pixel = sel - frame * pixel_count
        row = torch.div(pixel, W, rounding_mode="floor")
        col = pixel - row * W
        k = intrinsics[frame]
        dir_cam = torch.stack(
            [(col.to(dtype) + 0.5 - k[:, 2]) / k[:, 0], (row.to(dtype) + 0.5 - k[:, 3]) / k[:, 1], torch.ones_like(k[:, 0])], dim=-1
        )
        R = rotations[frame]
        direction = torch.einsum("kji,kj->ki", R, dir_cam)  # Rᵀ d: camera z of direction is 1
        origin = -torch.einsum("kji,kj->ki", R, translations[frame])

        tri = faces_l[m][face_id[sel]]  # [K, 3]
        corners = vertices_b[m][frame.unsqueeze(1), tri]  # [K, 3 corners, 3]
        p0, p1, p2 = corners.unbind(1)
        # Möller–Trumbore with the triangle fixed: o + t d = (1 − u − v) p0 + u p1 + v p2
        e1, e2 = p1 - p0, p2 - p0
        pvec = torch.linalg.cross(direction, e2)
        det = (e1 * pvec).sum(-1)
        tvec = origin - p0
        u = (tvec * pvec).sum(-1) / det
        qvec = torch.linalg.cross(tvec, e1)
        v = (direction * qvec).sum(-1) / det
        t = (e2 * qvec).sum(-1) / det  # = z-depth, since the direction has camera z = 1
        bary = torch.stack([1.0 - u - v, u, v], dim=-1)
        normal = torch.nn.functional.normalize(torch.linalg.cross(e1, e2), dim=-1)
        facing = torch.where((normal * direction).sum(-1, keepdim=True) > 0, -1.0, 1.0).to(dtype)

        sel_all.append(sel)
        depth_all.append(t)
        bary_all.append(bary)
        points_all.append((bary.unsqueeze(-1) * corners).sum(1))
        normal_all.append(normal * facing)
        if attributes is not None and attr_b[m] is not None:
            values = attr_b[m].to(attr_dtype)[frame.unsqueeze(1), tri]  # [K, 3, C]
            attr_sel.append(sel)
            attr_val.append((bary.to(attr_dtype).unsqueeze(-1) * values).sum(1))

    sel = torch.cat(sel_all)

    def scatter(values: list[torch.Tensor], width: int | None, out_dtype=dtype, index=sel) -> torch.Tensor:
        shape = (N,) if width is None else (N, width)
        out = torch.zeros(shape, dtype=out_dtype, device=device)
        if index.numel() == 0:
            return out
        return out.index_put((index,), torch.cat(values))

    def image(x: torch.Tensor) -> torch.Tensor:
        return x.reshape(B, H, W, *x.shape[1:])

    attr_image = None
    if attributes is not None:
        attr_image = image(scatter(attr_val, channels, attr_dtype, torch.cat(attr_sel)) if attr_sel else torch.zeros(N, channels, dtype=attr_dtype, device=device))
    return RenderResult(
        depth=image(scatter(depth_all, None)),
        mask=image(label >= 0),
        normal=image(scatter(normal_all, 3)),
        label=image(label),
        face_id=image(face_id),
        bary=image(scatter(bary_all, 3)),
        points=image(scatter(points_all, 3)),
        attributes=attr_image,
    )
