"""Differentiable signed distance and occupancy of query points w.r.t. deforming triangle meshes.

One ``wp.Mesh`` (with its BVH) per frame lives in a :class:`MeshSequence`; a new frame of vertex
positions refits the BVHs instead of rebuilding them. :func:`mesh_sdf` answers all frames and all
points in one Warp launch and differentiates the signed distance w.r.t. both the query points and
the mesh vertices with a hand-written adjoint kernel (envelope theorem, see
:mod:`warpavatar.kernels.mesh_sdf`). :func:`mesh_occupancy` is a sigmoid of it.

Sign convention: the signed distance is NEGATIVE INSIDE (trimesh's ``signed_distance`` is the
opposite), faces are expected to wind counter-clockwise seen from outside.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import torch
from torch.autograd.function import once_differentiable

from warpavatar.interop import WarpMesh, init_warp, to_warp, torch_stream, warp_device

__all__ = ["MeshSequence", "SdfResult", "mesh_sdf", "mesh_occupancy", "is_closed_surface"]

# Below this distance [m] the offset x - c is float32 rounding noise; the face normal is used as
# the gradient instead (1 µm is ~10 ulp at a 1 m scale, far below any geometric detail we model).
_SURFACE_EPSILON = 1.0e-6
# Accuracy parameter of Warp's fast winding number (dipole expansion): Warp's default.
_WINDING_ACCURACY = 2.0
_SIGN_MODES = {"winding": 0, "normal": 1}


def _kernels():
    init_warp()
    from warpavatar.kernels import mesh_sdf as kernels

    return kernels


def _as_frames(vertices: torch.Tensor, name: str = "vertices") -> torch.Tensor:
    """[V, 3] or [B, V, 3] → [B, V, 3]."""
    if vertices.ndim == 2 and vertices.shape[1] == 3:
        return vertices.unsqueeze(0)
    if vertices.ndim == 3 and vertices.shape[2] == 3:
        return vertices
    raise ValueError(f"{name}: expected shape [B, V, 3] or [V, 3], got {list(vertices.shape)}")


def _check_faces(faces: torch.Tensor) -> None:
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces: expected shape [F, 3], got {list(faces.shape)}")
    if faces.dtype.is_floating_point or faces.dtype.is_complex or faces.dtype == torch.bool:
        raise ValueError(f"faces: expected an integer tensor of shape [F, 3], got dtype {faces.dtype}")
    if faces.shape[0] == 0:
        raise ValueError("faces: expected shape [F, 3] with F >= 1, got F = 0")


def is_closed_surface(faces) -> bool:
    """Whether triangles [F, 3] (tensor or array) close up consistently: every directed edge (a, b)
    occurs exactly once and so does its reverse (b, a): no boundary, no flipped face, no
    non-manifold edge. Then both sign modes of :func:`mesh_sdf` are exact (the pseudo-normal one
    needs it), the winding-number sign flips only on the surface and the signed distance is
    1-Lipschitz in the query point (on an open mesh it jumps across the holes' caps)."""
    f = torch.as_tensor(faces).long().reshape(-1, 3)
    if f.numel() == 0:
        return False
    a = f.reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    n = int(f.max()) + 1
    key = a * n + b
    unique = torch.unique(key)
    if len(unique) != len(key):  # a directed edge twice: a flipped neighbour or a non-manifold edge
        return False
    return bool(torch.isin(b * n + a, unique).all())


class MeshSequence:
    """One BVH-backed Warp mesh per frame of a deforming triangle mesh.

    ``vertices`` [B, V, 3] (or [V, 3] for one frame) positions [m]; ``faces`` [F, 3] vertex
    indices shared by all frames. :meth:`update` with vertices of the same shape copies them in
    and refits the BVHs (mesh ids stay the same); a different vertex or face count rebuilds.

    ``ids`` is a Warp array [B] of uint64 mesh ids on the meshes' device, the input of the
    batched query kernels.
    """

    def __init__(self, vertices: torch.Tensor, faces: torch.Tensor):
        self._build(vertices, faces)

    def _build(self, vertices: torch.Tensor, faces: torch.Tensor) -> None:
        wp = init_warp()
        frames = _as_frames(vertices)
        _check_faces(faces)
        vertex_count = int(frames.shape[1])
        if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= vertex_count):
            raise ValueError(f"faces: expected indices in [0, {vertex_count}) for V = {vertex_count} vertices")
        self.device = frames.device
        self.frame_count = int(frames.shape[0])
        self.vertex_count = vertex_count
        self.face_count = int(faces.shape[0])
        # int32 copy kept on the device for the adjoint's scatter
        self.faces = faces.detach().to(device=self.device, dtype=torch.int32).contiguous()
        self.meshes = [WarpMesh(frame, self.faces) for frame in frames]
        self.ids = wp.array([m.id for m in self.meshes], dtype=wp.uint64, device=warp_device(self.device))
        self._source = None  # weakref of the tensor last copied in, and its version counter
        self._source_version = -1
        self._remember(vertices)

    def _remember(self, vertices: torch.Tensor) -> None:
        self._source = weakref.ref(vertices)
        self._source_version = vertices._version

    def holds(self, vertices: torch.Tensor) -> bool:
        """Whether ``vertices`` is the very tensor last copied in, unmodified since."""
        return self._source is not None and self._source() is vertices and vertices._version == self._source_version

    def update(self, vertices: torch.Tensor, faces: torch.Tensor | None = None) -> None:
        """Take new positions [B, V, 3] (or [V, 3]) [m]: refit when the shapes are unchanged.

        A change of vertex count, frame count or face count (``faces`` given) rebuilds the meshes;
        new ``faces`` of the same count as before are copied in and the meshes rebuilt as well,
        since connectivity changes invalidate the BVH's topology.
        """
        frames = _as_frames(vertices)
        if faces is not None:
            self._build(vertices, faces)
            return
        if frames.device != self.device:
            raise ValueError(f"vertices: expected a tensor on {self.device}, got {frames.device}")
        if int(frames.shape[0]) != self.frame_count or int(frames.shape[1]) != self.vertex_count:
            self._build(vertices, self.faces)
            return
        for mesh, frame in zip(self.meshes, frames):
            mesh.update(frame)
        self._remember(vertices)


@dataclass
class SdfResult:
    """Output of :func:`mesh_sdf`; leading dims [B, N] (or [N] for unbatched points).

    Only ``sdf`` is differentiable; ``closest``, ``normal``, ``face_id`` and ``bary`` are
    detached query results.
    """

    sdf: torch.Tensor  # signed distance [m], [B, N], negative inside
    closest: torch.Tensor  # closest surface point [m], [B, N, 3]
    normal: torch.Tensor  # unit d sdf / d point, [B, N, 3]; face normal for points on the surface
    face_id: torch.Tensor  # closest face index, [B, N] long (-1: nothing within max_distance)
    bary: torch.Tensor  # barycentrics of `closest` w.r.t. the face's vertices, [B, N, 3]


class _MeshSdfFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points, vertices, meshes, max_distance, sign_mode, winding_threshold):
        # points [B, N, 3], vertices [M, V, 3] (only their shape/dtype are used here: the BVHs in
        # `meshes` hold the same positions)
        wp = init_warp()
        kernels = _kernels()
        device = points.device
        batch, count = int(points.shape[0]), int(points.shape[1])
        points32 = points.detach().to(torch.float32).contiguous()
        sdf = torch.empty((batch, count), dtype=torch.float32, device=device)
        closest = torch.empty((batch, count, 3), dtype=torch.float32, device=device)
        normal = torch.empty((batch, count, 3), dtype=torch.float32, device=device)
        face_id = torch.empty((batch, count), dtype=torch.int32, device=device)
        bary = torch.empty((batch, count, 3), dtype=torch.float32, device=device)
        if batch * count > 0:
            with torch_stream(device):
                wp.launch(
                    kernels.mesh_sdf_forward_kernel,
                    dim=(batch, count),
                    inputs=[
                        meshes.ids,
                        to_warp(points32, dtype=wp.vec3),
                        float(max_distance),
                        int(sign_mode),
                        _WINDING_ACCURACY,
                        float(winding_threshold),
                        _SURFACE_EPSILON,
                    ],
                    outputs=[
                        to_warp(sdf),
                        to_warp(closest, dtype=wp.vec3),
                        to_warp(normal, dtype=wp.vec3),
                        to_warp(face_id),
                        to_warp(bary, dtype=wp.vec3),
                    ],
                    device=warp_device(device),
                )
        ctx.save_for_backward(normal, face_id, bary)
        ctx.meshes = meshes
        ctx.vertex_shape = tuple(vertices.shape)
        ctx.points_dtype = points.dtype
        ctx.vertices_dtype = vertices.dtype
        ctx.mark_non_differentiable(closest, normal, face_id, bary)
        return sdf.to(points.dtype), closest, normal, face_id.long(), bary

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_sdf, _grad_closest, _grad_normal, _grad_face, _grad_bary):
        wp = init_warp()
        kernels = _kernels()
        normal, face_id, bary = ctx.saved_tensors
        want_points, want_vertices = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        device = normal.device
        batch, count = int(normal.shape[0]), int(normal.shape[1])
        grad_points = torch.zeros((batch, count, 3), dtype=torch.float32, device=device)
        grad_vertices = torch.zeros(ctx.vertex_shape, dtype=torch.float32, device=device)
        if grad_sdf is not None and batch * count > 0 and (want_points or want_vertices):
            grad32 = grad_sdf.detach().to(torch.float32).contiguous()
            with torch_stream(device):
                wp.launch(
                    kernels.mesh_sdf_backward_kernel,
                    dim=(batch, count),
                    inputs=[
                        to_warp(grad32),
                        to_warp(normal, dtype=wp.vec3),
                        to_warp(face_id),
                        to_warp(bary, dtype=wp.vec3),
                        to_warp(ctx.meshes.faces),
                        int(want_vertices),
                    ],
                    outputs=[to_warp(grad_points, dtype=wp.vec3), to_warp(grad_vertices, dtype=wp.vec3)],
                    device=warp_device(device),
                )
        return (
            grad_points.to(ctx.points_dtype) if want_points else None,
            grad_vertices.to(ctx.vertices_dtype) if want_vertices else None,
            None,
            None,
            None,
            None,
        )


def mesh_sdf(
    points: torch.Tensor,
    vertices: torch.Tensor,
    faces: torch.Tensor,
    *,
    meshes: MeshSequence | None = None,
    max_distance: float = 1.0e3,
    sign: str = "winding",
    winding_threshold: float = 0.5,
) -> SdfResult:
    """Signed distance [m] from query points to a (per-frame) triangle mesh; negative inside.

    Args:
        points: query positions [m], shape [B, N, 3] (or [N, 3] against a single mesh).
        vertices: mesh vertex positions [m], shape [B, V, 3] (one mesh per frame of points),
            [V, 3] or [1, V, 3] (one mesh shared by all frames). Differentiable.
        faces: vertex indices [F, 3], counter-clockwise seen from outside.
        meshes: a :class:`MeshSequence` to reuse across calls (e.g. a training loop). It is
            refitted to ``vertices`` unless it already holds this very tensor, unmodified since
            (judged by torch's version counter, which in-place ops and optimizer steps bump but
            writes through ``tensor.data`` do not: call ``meshes.update`` after those); without
            it the BVHs are built for this call.
        max_distance: search radius [m]; points with no surface within it get
            ``sdf = +max_distance`` (taken as outside), ``face_id = -1`` and zero gradient.
        sign: ``"winding"`` (generalised winding number > ``winding_threshold`` is inside:
            robust near the surface and for meshes with small holes) or ``"normal"``
            (angle-weighted pseudo-normal: faster, needs a watertight mesh).
        winding_threshold: winding number above which a point counts as inside.

    Returns:
        :class:`SdfResult` with ``sdf`` [B, N], ``closest`` [B, N, 3], ``normal`` [B, N, 3] (the
        unit gradient of sdf w.r.t. the point: from the surface toward an outside point, the face
        normal for points on the surface), ``face_id`` [B, N] long, ``bary`` [B, N, 3]; leading
        [B] dropped for [N, 3] points. Only ``sdf`` carries gradients (w.r.t. points and vertices:
        d sdf/dx = normal, d sdf/dv_i = -b_i normal for the closest face's vertices); the other
        fields are not differentiable.
    """
    if sign not in _SIGN_MODES:
        raise ValueError(f"sign: expected one of {sorted(_SIGN_MODES)}, got {sign!r}")
    if not max_distance > 0.0:
        raise ValueError(f"max_distance: expected a positive distance [m], got {max_distance}")
    if not isinstance(points, torch.Tensor) or not points.dtype.is_floating_point:
        raise ValueError("points: expected a floating-point tensor of shape [B, N, 3] or [N, 3]")
    if not isinstance(vertices, torch.Tensor) or not vertices.dtype.is_floating_point:
        raise ValueError("vertices: expected a floating-point tensor of shape [B, V, 3] or [V, 3]")
    frames = _as_frames(vertices)
    _check_faces(faces)

    unbatched = points.ndim == 2
    if unbatched:
        if points.shape[1] != 3:
            raise ValueError(f"points: expected shape [N, 3] or [B, N, 3], got {list(points.shape)}")
        if frames.shape[0] != 1:
            raise ValueError(
                f"points: expected shape [B, N, 3] with B = {frames.shape[0]} (the vertices' frame count), "
                f"got {list(points.shape)}"
            )
        points_b = points.unsqueeze(0)
    elif points.ndim == 3 and points.shape[2] == 3:
        points_b = points
        if frames.shape[0] not in (1, points.shape[0]):
            raise ValueError(
                f"vertices: expected shape [{points.shape[0]}, V, 3] or [V, 3] to match points "
                f"[{points.shape[0]}, N, 3], got {list(vertices.shape)}"
            )
    else:
        raise ValueError(f"points: expected shape [B, N, 3] or [N, 3], got {list(points.shape)}")
    if points.device != vertices.device:
        raise ValueError(f"vertices: expected a tensor on the points' device {points.device}, got {vertices.device}")

    if meshes is None:
        meshes = MeshSequence(vertices, faces)
    else:
        if meshes.device != vertices.device:
            raise ValueError(f"meshes: expected a MeshSequence on {vertices.device}, got one on {meshes.device}")
        if meshes.face_count != faces.shape[0]:
            raise ValueError(f"faces: expected shape [{meshes.face_count}, 3] (the meshes' faces), got {list(faces.shape)}")
        if not meshes.holds(vertices):
            meshes.update(vertices)

    sdf, closest, normal, face_id, bary = _MeshSdfFunction.apply(
        points_b, frames, meshes, float(max_distance), _SIGN_MODES[sign], float(winding_threshold)
    )
    if unbatched:
        sdf, closest, normal, face_id, bary = (t.squeeze(0) for t in (sdf, closest, normal, face_id, bary))
    return SdfResult(sdf=sdf, closest=closest, normal=normal, face_id=face_id, bary=bary)


def mesh_occupancy(
    points: torch.Tensor,
    vertices: torch.Tensor,
    faces: torch.Tensor,
    *,
    tau: float = 1.0e-3,
    meshes: MeshSequence | None = None,
    sign: str = "winding",
) -> torch.Tensor:
    """Soft occupancy sigmoid(-sdf / tau) in (0, 1): 1 inside, 0.5 on the surface, 0 outside.

    ``tau`` [m] is the width of the transition; shapes and gradients as :func:`mesh_sdf`
    (returns [B, N], or [N] for [N, 3] points).
    """
    if not tau > 0.0:
        raise ValueError(f"tau: expected a positive transition width [m], got {tau}")
    result = mesh_sdf(points, vertices, faces, meshes=meshes, sign=sign)
    return torch.sigmoid(-result.sdf / tau)
