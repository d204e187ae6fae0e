"""Volumetric soft-tissue model of the face: a layer of tets between the skin and a rigid skull.

Newton-style split: :func:`build_tissue_model` (or :class:`TissueBuilder`) makes a static
:class:`TissueModel`; :meth:`TissueModel.state` makes a :class:`TissueState` (positions and
velocities); :meth:`TissueModel.control` makes a :class:`TissueControl` holding the per-step
inputs (head transform, kinematic targets, hand colliders). :class:`warpavatar.sims.solver.SolverXPBD`
advances a state.

Geometry. The inner ("skull") surface is the skin offset inward along the area-weighted vertex
normal by ``thickness[v]``; ``layers`` prism layers fill the gap, each prism (one skin triangle,
one layer) split into 3 tets. The split is consistent across neighbouring prisms: every side quad
is cut along the diagonal from its smaller-skin-index vertex on the outer layer to its larger one
on the inner layer, a rule that depends only on the quad's own edge, so both prisms sharing the
quad cut it the same way and the tets form a conforming mesh.

Particle layout per copy (``particles_per_copy = V · (layers + 1)``): layer 0 is the skin (particle
``i`` is skin vertex ``i``), layers 1..layers−1 are intermediate, layer ``layers`` is the skull
(kinematic, inverse mass 0). Copy ``c`` occupies particles ``[c·P0, (c+1)·P0)``. Tets are stored
colour-major (all copies of colour 0, then colour 1, ...): tets of one colour share no free
particle, so the solver can run each colour as one parallel Gauss-Seidel sweep.

Units: metres, kilograms, seconds, pascals.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

__all__ = [
    "TissueBuilder",
    "TissueModel",
    "TissueState",
    "TissueControl",
    "HandCollider",
    "HandSurfaceSamples",
    "hand_surface_samples",
    "build_tissue_model",
    "vertex_normals",
    "lame_parameters",
]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals [V, 3] of a triangle mesh (faces wound counter-clockwise
    seen from outside give outward normals)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 · area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    if np.any(length == 0.0):
        raise ValueError("skin_faces: some vertices belong to no triangle (or only degenerate ones)")
    return n / length


def lame_parameters(youngs_modulus, poisson_ratio):
    """Lamé (μ, λ) [Pa] from Young's modulus [Pa] and Poisson's ratio (arrays broadcast)."""
    e = np.asarray(youngs_modulus, dtype=np.float64)
    nu = np.asarray(poisson_ratio, dtype=np.float64)
    mu = e / (2.0 * (1.0 + nu))
    lam = e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    return mu, lam


def _per_vertex(name: str, value, count: int) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        return np.full(count, float(a))
    if a.shape != (count,):
        raise ValueError(f"{name}: expected a scalar or shape [{count}], got {list(a.shape)}")
    return a


def _prism_tets(faces: np.ndarray, layers: int, V: int) -> np.ndarray:
    """Tets [F·layers·3, 4] of the prism layers (particle ids of copy 0, not yet oriented)."""
    a, b, c = np.sort(faces, axis=1).T  # a < b < c by skin index: the split rule keys on this order
    tets = []
    for layer in range(layers):
        top, bot = layer * V, (layer + 1) * V
        A, B, C = a + top, b + top, c + top
        A2, B2, C2 = a + bot, b + bot, c + bot
        # diagonals a–b', b–c', a–c' (smaller index outer → larger index inner)
        tets.append(np.stack([A, B, C, C2], 1))
        tets.append(np.stack([A, B, B2, C2], 1))
        tets.append(np.stack([A, A2, B2, C2], 1))
    return np.concatenate(tets, 0)


def _greedy_colors(tets: np.ndarray, free: np.ndarray) -> np.ndarray:
    """Colour [T] such that tets of one colour share no free particle (greedy, deterministic)."""
    particle_colors: dict[int, set] = {}
    colors = np.empty(len(tets), dtype=np.int32)
    for t, tet in enumerate(tets.tolist()):
        used = set()
        for p in tet:
            if free[p]:
                used |= particle_colors.get(p, set())
        col = 0
        while col in used:
            col += 1
        colors[t] = col
        for p in tet:
            if free[p]:
                particle_colors.setdefault(p, set()).add(col)
    return colors


@dataclass
class TissueState:
    """Time-varying tissue state: positions ``particle_q`` [m] and velocities ``particle_qd``
    [m/s], each a ``wp.array(dtype=wp.vec3)`` of shape [particle_count]."""

    particle_q: wp.array
    particle_qd: wp.array


class HandCollider:
    """A moving, deforming triangle mesh (the hand, in the head frame) that particles cannot enter.

    Holds a ``wp.Mesh`` with per-vertex velocities; :meth:`update` moves it to new vertices,
    sets velocities = (new − old) / dt (used for friction) and refits the BVH (id stays valid).
    ``vertices`` [Vh, 3] m, ``faces`` [Fh, 3] wound outward. ``winding_number=True`` builds winding
    number support so open meshes (a hand cut at the wrist) classify inside/outside robustly.
    """

    def __init__(self, vertices, faces, *, device="cpu", winding_number: bool = False):
        vertices = np.asarray(vertices, dtype=np.float32)
        faces = np.asarray(faces, dtype=np.int32)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices: expected shape [Vh, 3], got {list(vertices.shape)}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces: expected shape [Fh, 3], got {list(faces.shape)}")
        self.device = wp.get_device(device)
        self.vertex_count = vertices.shape[0]
        self.winding_number = bool(winding_number)
        self._points = wp.array(vertices, dtype=wp.vec3, device=self.device)
        self._velocities = wp.zeros(self.vertex_count, dtype=wp.vec3, device=self.device)
        self._indices = wp.array(faces.reshape(-1), dtype=wp.int32, device=self.device)
        self.mesh = wp.Mesh(
            points=self._points,
            indices=self._indices,
            velocities=self._velocities,
            support_winding_number=self.winding_number,
        )
        self._host_points = vertices.copy()

    @property
    def id(self) -> int:
        return int(self.mesh.id)

    @property
    def vertices(self) -> np.ndarray:
        """Current vertices [Vh, 3] (host copy)."""
        return self._host_points.copy()

    def update(self, vertices, dt: float | None = None) -> None:
        """Move to ``vertices`` [Vh, 3]; with ``dt`` [s] the vertex velocities become
        (new − old)/dt, without it they are zero (a teleport)."""
        vertices = np.asarray(vertices, dtype=np.float32)
        if vertices.shape != (self.vertex_count, 3):
            raise ValueError(f"vertices: expected shape [{self.vertex_count}, 3], got {list(vertices.shape)}")
        vel = np.zeros_like(vertices) if dt is None else (vertices - self._host_points) / np.float32(dt)
        self._velocities.assign(vel)
        self._points.assign(vertices)
        self.mesh.refit()
        self._host_points = vertices.copy()


@dataclass
class HandSurfaceSamples:
    """Points on a hand mesh given by triangle and barycentric coordinates, so they follow the
    mesh as it moves: ``face`` int32 [S], ``uv`` float32 [S, 2] (Warp's ``mesh_eval_position``
    (face, u, v) convention). Shared by every collider built on the same faces."""

    face: np.ndarray
    uv: np.ndarray

    @property
    def count(self) -> int:
        return int(len(self.face))


def hand_surface_samples(vertices, faces, *, spacing: float = 0.002) -> HandSurfaceSamples:
    """Samples covering every triangle of a hand mesh at most ``spacing`` [m] apart along its
    edges (a barycentric lattice of n = ceil(longest edge / spacing) steps per triangle,
    corners and edges included)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if spacing <= 0:
        raise ValueError(f"spacing: expected > 0, got {spacing}")
    edges = np.stack([np.linalg.norm(v[f[:, a]] - v[f[:, b]], axis=1) for a, b in ((0, 1), (1, 2), (2, 0))], 1)
    steps = np.maximum(1, np.ceil(edges.max(1) / spacing)).astype(np.int64)
    face_ids, uvs = [], []
    for n in np.unique(steps):
        ids = np.nonzero(steps == n)[0]
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = (i + j) <= n
        lattice = np.stack([i[keep], j[keep]], 1).astype(np.float64) / n  # [L, 2]
        face_ids.append(np.repeat(ids, len(lattice)))
        uvs.append(np.tile(lattice, (len(ids), 1)))
    face_ids, uvs = np.concatenate(face_ids), np.concatenate(uvs)
    # corners and edge points are shared by neighbouring triangles: keep one sample per point
    tri = v[f[face_ids]]
    points = uvs[:, :1] * tri[:, 0] + uvs[:, 1:] * tri[:, 1] + (1.0 - uvs.sum(1, keepdims=True)) * tri[:, 2]
    _, first = np.unique(np.round(points / (1e-3 * spacing)).astype(np.int64), axis=0, return_index=True)
    first = np.sort(first)
    return HandSurfaceSamples(face_ids[first].astype(np.int32), uvs[first].astype(np.float32))


@dataclass
class TissueControl:
    """Per-step inputs of :class:`~warpavatar.sims.solver.SolverXPBD`.

    ``head_transforms``: ``wp.array(dtype=wp.transform)`` [copies], the rigid head pose that
    carries the skull particles (identity: the model's own frame, where the hand is given).
    ``kinematic_targets``: optional ``wp.array(dtype=wp.vec3)`` [particle_count]; when set,
    kinematic particles go there instead (jaw motion); free-particle entries are ignored.
    ``collider_ids``: ``wp.array2d(dtype=wp.uint64)`` [copies, max_colliders], mesh ids (0: empty).
    ``colliders``: the :class:`HandCollider` objects per copy (kept alive here).
    """

    head_transforms: wp.array
    collider_ids: wp.array
    kinematic_targets: wp.array | None = None
    colliders: list = field(default_factory=list)

    def set_colliders(self, copy: int, colliders) -> None:
        """Make ``colliders`` (a list of :class:`HandCollider`, or one) the colliders of ``copy``."""
        if isinstance(colliders, HandCollider):
            colliders = [colliders]
        ids = self.collider_ids.numpy()
        if len(colliders) > ids.shape[1]:
            raise ValueError(f"colliders: at most {ids.shape[1]} per copy (max_colliders), got {len(colliders)}")
        ids[copy, :] = 0
        for k, col in enumerate(colliders):
            ids[copy, k] = col.id
        self.collider_ids.assign(ids)
        self.colliders[copy] = list(colliders)

    def set_head_transform(self, copy: int, rotation=None, translation=None) -> None:
        """Rigid head pose of ``copy``: ``rotation`` [3, 3] and ``translation`` [3] m."""
        r = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        t = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64)
        q = wp.quat_from_matrix(wp.mat33(*r.reshape(-1).tolist()))
        arr = self.head_transforms.numpy()
        arr[copy] = np.array(wp.transform(wp.vec3(*t.tolist()), q), dtype=np.float32)
        self.head_transforms.assign(arr)


class TissueModel:
    """Static tissue model (see the module docstring for the layout).

    Counts: ``copies``, ``skin_vertex_count`` (V), ``layers``, ``particles_per_copy``,
    ``particle_count``, ``tets_per_copy``, ``tet_count``.
    Particle arrays (shape [particle_count]): ``particle_q`` rest positions [m] (vec3),
    ``particle_mass`` [kg], ``particle_inv_mass`` [1/kg] (0: kinematic skull), ``particle_copy``
    (int32), ``particle_layer`` (int32, 0 = skin), ``particle_collide`` (int32 flag).
    Tet arrays (shape [tet_count], colour-major): ``tet_indices`` [T, 4] int32 (positively
    oriented), ``tet_rest_volume`` [m³], ``tet_Dm_inv`` (mat33, inverse rest edge matrix),
    ``tet_compliance_volume`` = 1/λ and ``tet_compliance_deviatoric`` = 1/(2μ) [1/Pa] (Lamé
    parameters from the per-vertex E, ν; see :mod:`warpavatar.kernels.pbd` for the constraints).
    ``tet_color_ranges``: list of (start, end) tet index ranges, one per colour.
    Host copies (numpy) of the same data carry an ``_np`` suffix.
    """

    def __init__(self):
        pass  # filled by TissueBuilder.finalize

    # -- state / control -------------------------------------------------------------------
    def state(self) -> TissueState:
        """A state at rest with zero velocity."""
        return TissueState(
            particle_q=wp.array(self.particle_q_np, dtype=wp.vec3, device=self.device),
            particle_qd=wp.zeros(self.particle_count, dtype=wp.vec3, device=self.device),
        )

    def control(self, *, max_colliders: int = 1) -> TissueControl:
        """A control with identity head transforms and no colliders."""
        ident = np.tile(np.array([0, 0, 0, 0, 0, 0, 1], dtype=np.float32), (self.copies, 1))
        return TissueControl(
            head_transforms=wp.array(ident, dtype=wp.transform, device=self.device),
            collider_ids=wp.zeros((self.copies, max_colliders), dtype=wp.uint64, device=self.device),
            colliders=[[] for _ in range(self.copies)],
        )

    # -- views -----------------------------------------------------------------------------
    def skin_particles(self, copy: int = 0) -> slice:
        """Particle index range of the skin vertices of ``copy``."""
        start = copy * self.particles_per_copy
        return slice(start, start + self.skin_vertex_count)

    def skin_positions(self, state: TissueState) -> np.ndarray:
        """Skin vertex positions [copies, V, 3] m."""
        q = state.particle_q.numpy().reshape(self.copies, self.particles_per_copy, 3)
        return q[:, : self.skin_vertex_count].copy()

    def skin_displacement(self, state: TissueState) -> np.ndarray:
        """Skin displacement from rest [copies, V, 3] m."""
        rest = self.particle_q_np.reshape(self.copies, self.particles_per_copy, 3)[:, : self.skin_vertex_count]
        return self.skin_positions(state) - rest

    def tet_volumes(self, state: TissueState) -> np.ndarray:
        """Current signed volume of every tet [tet_count] m³."""
        from ..kernels.pbd import tet_volumes

        out = wp.zeros(self.tet_count, dtype=float, device=self.device)
        wp.launch(tet_volumes, dim=self.tet_count, inputs=[state.particle_q, self.tet_indices], outputs=[out], device=self.device)
        return out.numpy()

    def copy_volumes(self, state: TissueState) -> np.ndarray:
        """Total tissue volume of each copy [copies] m³."""
        return np.bincount(self.tet_copy_np, weights=self.tet_volumes(state).astype(np.float64), minlength=self.copies)


class TissueBuilder:
    """Builds a :class:`TissueModel` from a skin surface; see :func:`build_tissue_model`."""

    def __init__(
        self,
        skin_vertices,
        skin_faces,
        *,
        thickness=0.01,
        layers=2,
        youngs_modulus=2.0e4,
        poisson_ratio=0.45,
        density: float = 1000.0,
        normals=None,
    ):
        v = np.asarray(skin_vertices, dtype=np.float64)
        f = np.asarray(skin_faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"skin_vertices: expected shape [V, 3], got {list(v.shape)}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"skin_faces: expected shape [F, 3], got {list(f.shape)}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"skin_faces: indices must lie in [0, {len(v)})")
        if np.ndim(layers) == 0:
            if int(layers) < 1:
                raise ValueError(f"layers: expected >= 1, got {layers}")
            fractions = np.linspace(0.0, 1.0, int(layers) + 1)
        else:
            fractions = np.asarray(layers, dtype=np.float64)
            if (fractions.ndim != 1 or len(fractions) < 2 or fractions[0] != 0.0 or fractions[-1] != 1.0
                    or np.any(np.diff(fractions) <= 0)):
                raise ValueError("layers: expected a layer count or the layer surfaces' depths as fractions of the thickness, "
                                 "strictly increasing from 0 (skin) to 1 (skull)")
        V = len(v)
        self.skin_vertices = v
        self.skin_faces = f
        self.layers = len(fractions) - 1
        self.layer_fractions = fractions
        self.thickness = _per_vertex("thickness", thickness, V)
        if np.any(self.thickness <= 0):
            raise ValueError("thickness: must be > 0 everywhere")
        self.youngs_modulus = _per_vertex("youngs_modulus", youngs_modulus, V)
        self.poisson_ratio = _per_vertex("poisson_ratio", poisson_ratio, V)
        if np.any(self.poisson_ratio >= 0.5) or np.any(self.poisson_ratio < 0):
            raise ValueError("poisson_ratio: must lie in [0, 0.5)")
        self.density = float(density)
        if normals is None:
            self.normals = vertex_normals(v, f)
        else:
            self.normals = np.asarray(normals, dtype=np.float64)
            if self.normals.shape != (V, 3):
                raise ValueError(f"normals: expected shape [{V}, 3], got {list(self.normals.shape)}")

    def finalize(self, *, copies: int = 1, device="cpu", copy_offsets=None) -> TissueModel:
        """Build the model with ``copies`` independent replicas on ``device``; ``copy_offsets``
        [copies, 3] m (default zero) translates each replica (:func:`build_tissue_model`)."""
        if copies < 1:
            raise ValueError(f"copies: expected >= 1, got {copies}")
        offsets = np.zeros((copies, 3)) if copy_offsets is None else np.asarray(copy_offsets, dtype=np.float64)
        if offsets.shape != (copies, 3) or not np.isfinite(offsets).all():
            raise ValueError(f"copy_offsets: expected finite [{copies}, 3], got {list(offsets.shape)}")
        device = wp.get_device(device)
        v, f, L = self.skin_vertices, self.skin_faces, self.layers
        V = len(v)

        # 1. particles of one copy, layer by layer from skin (s=0) to skull (s=1)
        inner = v - self.normals * self.thickness[:, None]
        q0 = np.concatenate([v + (inner - v) * self.layer_fractions[layer] for layer in range(L + 1)], 0)
        P0 = len(q0)
        layer_of = np.repeat(np.arange(L + 1, dtype=np.int32), V)
        free = layer_of < L

        # 2. tets, positively oriented
        tets = _prism_tets(f, L, V)
        x = q0[tets]
        vol6 = np.einsum("ij,ij->i", x[:, 1] - x[:, 0], np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]))
        flip = vol6 < 0
        tets[flip] = tets[flip][:, [0, 2, 1, 3]]
        x = q0[tets]
        Dm = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)  # columns
        vol = np.linalg.det(Dm) / 6.0
        if np.any(vol <= 1e-18):
            raise ValueError("degenerate tets: thickness too large for the surface curvature, or degenerate skin triangles")
        Dm_inv = np.linalg.inv(Dm)

        # 3. material per tet from the skin vertices above its particles
        skin_of = np.tile(np.arange(V), L + 1)
        E = self.youngs_modulus[skin_of[tets]].mean(1)
        nu = self.poisson_ratio[skin_of[tets]].mean(1)
        mu, lam = lame_parameters(E, nu)
        compliance_dev = 1.0 / (2.0 * mu)  # energy μ|F − R|² = C_D² / (2 α_D)
        compliance_vol = 1.0 / lam

        # 4. lumped masses: a quarter of each tet's mass to each of its particles
        mass = np.zeros(P0)
        np.add.at(mass, tets.reshape(-1), np.repeat(vol * self.density / 4.0, 4))
        inv_mass = np.where(free, 1.0 / np.maximum(mass, 1e-30), 0.0)

        # 5. colour-major order, then replicate over copies (same colours in every copy)
        colors = _greedy_colors(tets, free)
        order = np.argsort(colors, kind="stable")
        n_colors = int(colors.max()) + 1
        counts = np.bincount(colors, minlength=n_colors)
        T0 = len(tets)

        def rep_tets(a):
            # [T0, ...] per copy → colour-major over copies
            a = a[order]
            chunks = []
            start = 0
            for cnt in counts:
                chunks.append(np.concatenate([a[start : start + cnt]] * copies, 0))
                start += cnt
            return np.concatenate(chunks, 0)

        offsets_tets = tets[order]
        all_tets, tet_copy = [], []
        start = 0
        for cnt in counts:
            for c in range(copies):
                all_tets.append(offsets_tets[start : start + cnt] + c * P0)
                tet_copy.append(np.full(cnt, c, dtype=np.int32))
            start += cnt
        all_tets = np.concatenate(all_tets, 0).astype(np.int32)
        tet_copy = np.concatenate(tet_copy, 0)
        ranges = []
        s = 0
        for cnt in counts:
            ranges.append((s, s + int(cnt) * copies))
            s += int(cnt) * copies

        m = TissueModel()
        m.device = device
        m.copies = int(copies)
        m.skin_vertex_count = V
        m.layers = L
        m.particles_per_copy = P0
        m.particle_count = P0 * copies
        m.tets_per_copy = T0
        m.tet_count = T0 * copies
        m.skin_faces = f.astype(np.int32)
        m.skull_vertices = inner
        m.thickness = self.thickness
        m.density = self.density

        m.copy_offsets = offsets
        m.particle_q_np = (np.tile(q0, (copies, 1)) + np.repeat(offsets, P0, axis=0)).astype(np.float32)
        m.particle_mass_np = np.tile(mass, copies).astype(np.float32)
        m.particle_inv_mass_np = np.tile(inv_mass, copies).astype(np.float32)
        m.particle_copy_np = np.repeat(np.arange(copies, dtype=np.int32), P0)
        m.particle_layer_np = np.tile(layer_of, copies)
        m.particle_collide_np = np.tile(free.astype(np.int32), copies)
        m.particle_skin_vertex_np = np.tile(skin_of.astype(np.int32), copies)
        m.tet_indices_np = all_tets
        m.tet_copy_np = tet_copy
        m.tet_rest_volume_np = rep_tets(vol).astype(np.float32)
        m.tet_Dm_inv_np = rep_tets(Dm_inv).astype(np.float32)
        m.tet_compliance_volume_np = rep_tets(compliance_vol).astype(np.float32)
        m.tet_compliance_deviatoric_np = rep_tets(compliance_dev).astype(np.float32)
        m.tet_color_ranges = ranges

        m.particle_q = wp.array(m.particle_q_np, dtype=wp.vec3, device=device)
        m.particle_mass = wp.array(m.particle_mass_np, dtype=float, device=device)
        m.particle_inv_mass = wp.array(m.particle_inv_mass_np, dtype=float, device=device)
        m.particle_copy = wp.array(m.particle_copy_np, dtype=wp.int32, device=device)
        m.particle_layer = wp.array(m.particle_layer_np, dtype=wp.int32, device=device)
        m.particle_collide = wp.array(m.particle_collide_np, dtype=wp.int32, device=device)
        m.tet_indices = wp.array(m.tet_indices_np, dtype=wp.int32, device=device)
        m.tet_rest_volume = wp.array(m.tet_rest_volume_np, dtype=float, device=device)
        m.tet_Dm_inv = wp.array(m.tet_Dm_inv_np, dtype=wp.mat33, device=device)
        m.tet_compliance_volume = wp.array(m.tet_compliance_volume_np, dtype=float, device=device)
        m.tet_compliance_deviatoric = wp.array(m.tet_compliance_deviatoric_np, dtype=float, device=device)
        return m


def build_tissue_model(
    skin_vertices,
    skin_faces,
    *,
    thickness=0.01,
    layers=2,
    youngs_modulus=2.0e4,
    poisson_ratio=0.45,
    density: float = 1000.0,
    normals=None,
    copies: int = 1,
    device="cpu",
    copy_offsets=None,
) -> TissueModel:
    """Tissue layer under a skin mesh.

    Args:
        skin_vertices: skin positions [V, 3] m (the head frame), faces wound outward.
        skin_faces: triangles [F, 3] int.
        thickness: tissue depth [m], scalar or per skin vertex [V].
        layers: prism layers between skin and skull (tets per copy = 3 · F · layers), equally
            thick; or the depths of the layer surfaces as fractions of ``thickness``, strictly
            increasing from 0 (skin) to 1 (skull), for layers graded in depth (thin under the skin
            where strains concentrate, thicker towards the skull).
        youngs_modulus: [Pa], scalar or per skin vertex [V] (regions: cheek soft, forehead stiff).
        poisson_ratio: scalar or [V], in [0, 0.5); soft tissue is nearly incompressible (~0.45–0.49).
        density: [kg/m³].
        normals: optional unit vertex normals [V, 3] to offset along (default: area-weighted).
        copies: independent replicas (batched contact events in one launch).
        device: Warp device.
        copy_offsets: [copies, 3] m added to each replica's positions (default zero). Contact is
            computed from float32 world positions, resolved to about 1e-7 of their magnitude: a
            head-sized scene (0.1 m) puts 1e-8 m of noise into every penalty gap, ~1e-4 N at the
            contact stiffness, above the static solver's default tolerance. Moving each replica
            (and its colliders, by the same offset) so that its contact sits at the origin
            removes that floor (the prior's event simulation in :mod:`warpavatar.prior.dataset` does).
    """
    builder = TissueBuilder(
        skin_vertices,
        skin_faces,
        thickness=thickness,
        layers=layers,
        youngs_modulus=youngs_modulus,
        poisson_ratio=poisson_ratio,
        density=density,
        normals=normals,
    )
    return builder.finalize(copies=copies, device=device, copy_offsets=copy_offsets)
