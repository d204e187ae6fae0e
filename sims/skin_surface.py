"""The skin of every copy of a tissue model in one refitted BVH, and the hand-surface samples that
query it: what both solvers' hand-sample contact stands on (:class:`~warpavatar.sims.solver.SolverXPBD`
pushes skin triangles with it, :class:`~warpavatar.sims.static.SolverStatic` pairs samples with them).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import pbd
from .tissue import HandSurfaceSamples, TissueModel

__all__ = ["SkinSurface", "face_vertex_rings"]


def face_vertex_rings(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each triangle of ``faces`` [F, 3], the triangles that share a vertex with it
    (itself included), ascending, as CSR: ``ring[start[f]:start[f + 1]]``; int32 arrays
    [F + 1] and [sum of ring sizes]."""
    faces = np.asarray(faces, dtype=np.int64)
    F = len(faces)
    corner_face = np.repeat(np.arange(F), 3)
    corner_vertex = faces.reshape(-1)
    # (face, vertex) incidence, then faces of each vertex, then for each face the union over its vertices
    order = np.argsort(corner_vertex, kind="stable")
    vertex_start = np.searchsorted(corner_vertex[order], np.arange(corner_vertex.max() + 2))
    rings = []
    for f in range(F):
        near = [corner_face[order[vertex_start[v] : vertex_start[v + 1]]] for v in faces[f]]
        rings.append(np.unique(np.concatenate(near)))
    start = np.zeros(F + 1, dtype=np.int32)
    start[1:] = np.cumsum([len(r) for r in rings])
    return start, np.concatenate(rings).astype(np.int32)


class SkinSurface:
    """The skin of every copy in one BVH, refitted as it moves, and the hand-surface samples that
    query it: copy c's skin is shifted by ``pbd.copy_offset`` so that a query from copy c (shifted
    the same) finds only copy c's triangles. The spacing keeps every copy's skin box, grown by
    the query distance and room for deformation, apart from the next copy's. Used by both
    solvers' hand-sample contact."""

    def __init__(self, model: TissueModel, samples: HandSurfaceSamples, query_distance: float):
        dev = model.device
        C, V, P0 = model.copies, model.skin_vertex_count, model.particles_per_copy
        self.model = model
        # every copy's skin at rest (copies may sit apart: build_tissue_model's copy_offsets)
        rest = model.particle_q_np.reshape(C, P0, 3)[:, :V].reshape(-1, 3).astype(np.float64)
        grow = query_distance + 0.02  # the query reach plus room for the skin to move
        lo, hi = rest.min(0) - grow, rest.max(0) + grow
        self.spacing = float((hi - lo).max() + 2.0 * query_distance + 0.01)
        grid = int(np.ceil(C ** (1.0 / 3.0) - 1e-9))
        while grid**3 < C:
            grid += 1
        self.grid = grid
        self.lo, self.hi = wp.vec3(*lo.tolist()), wp.vec3(*hi.tolist())
        copies = np.repeat(np.arange(C, dtype=np.int32), V)
        particle = (copies * P0 + np.tile(np.arange(V, dtype=np.int32), C)).astype(np.int32)
        faces = (np.asarray(model.skin_faces, dtype=np.int64)[None] + (np.arange(C) * V)[:, None, None]).reshape(-1)
        self.particle = wp.array(particle, dtype=wp.int32, device=dev)  # BVH point -> particle
        self.copy = wp.array(copies, dtype=wp.int32, device=dev)
        self.points = wp.zeros(C * V, dtype=wp.vec3, device=dev)
        self.indices = wp.array(faces.astype(np.int32), dtype=wp.int32, device=dev)
        self.accumulator = wp.zeros((C * V, 4), dtype=wp.int64, device=dev)
        self.sample_face = wp.array(samples.face, dtype=wp.int32, device=dev)
        self.sample_uv = wp.array(samples.uv, dtype=wp.vec2, device=dev)
        self.samples = samples.count
        ring_start, ring = face_vertex_rings(model.skin_faces)
        self.face_ring_start = wp.array(ring_start, dtype=wp.int32, device=dev)
        self.face_ring = wp.array(ring, dtype=wp.int32, device=dev)
        self._gather(model.particle_q)
        self.mesh = wp.Mesh(points=self.points, indices=self.indices)
        self.active = None  # every (copy, collider, sample) until a selection narrows it
        self.active_total = 0
        self.flags = None

    def _gather(self, q: wp.array) -> None:
        m = self.model
        wp.launch(pbd.gather_skin_surface, dim=m.copies * m.skin_vertex_count, inputs=[q, self.particle, self.copy, self.grid, self.spacing],
                  outputs=[self.points], device=m.device)

    def refresh(self, q: wp.array) -> None:
        """Move the BVH's skin to the positions ``q`` and refit it."""
        self._gather(q)
        self.mesh.refit()
