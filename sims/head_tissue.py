"""Region-varying soft tissue under a head mesh: thickness and stiffness fields, tissue models.

Facial soft tissue is thin over bone (forehead ~4 mm, nose bridge ~3 mm, scalp ~5 mm) and thick
over the cheeks (~15 mm, buccal fat) and jaw (~10 mm); the chin is in between (~8 mm). The
fields here assign those values per region, blend them across region borders by uniform-Laplacian
smoothing over the mesh graph (so the tissue has no steps), and clamp the thickness so that the
inner ("skull") surface — the skin offset inward along the vertex normals — cannot fold over:
at most a fraction of the local convex radius of curvature and of the distance to the head centre.

Also: :func:`mesh_patch` cuts a sub-mesh around some vertices (the prior generator simulates only
the neighbourhood of a contact: the full head is ~100k tets and Warp CPU runs single-threaded),
and :func:`pin_skin_vertices` makes chosen skin columns kinematic (the patch's cut boundary stays
at rest, as the uncut tissue around it would hold it).

No torch here. Units: metres, pascals.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .tissue import TissueModel, build_tissue_model, vertex_normals

__all__ = [
    "DEFAULT_THICKNESS",
    "DEFAULT_YOUNGS",
    "head_tissue_thickness",
    "head_tissue_stiffness",
    "build_head_tissue",
    "mesh_edges",
    "mesh_patch",
    "pin_skin_vertices",
    "smooth_vertex_field",
    "smoothed_vertex_normals",
    "convex_curvature",
]

# Region thickness [m]; later entries win where regions overlap (the nose over the face, ...).
DEFAULT_THICKNESS = {
    "scalp": 0.005,
    "neck": 0.010,
    "face": 0.008,
    "jaw": 0.010,
    "cheeks": 0.015,
    "cheek_left": 0.015,
    "cheek_right": 0.015,
    "mouth": 0.011,
    "lips": 0.010,
    "chin": 0.008,
    "brows": 0.005,
    "forehead": 0.004,
    "eye_left": 0.004,
    "eye_right": 0.004,
    "nose": 0.003,
}
# Young's modulus [Pa] of the tissue under each region (same precedence): thin skin tight over
# bone is stiff, the cheek's fat pad and the lips are soft.
DEFAULT_YOUNGS = {
    "scalp": 4.0e4,
    "neck": 1.5e4,
    "face": 2.0e4,
    "jaw": 1.5e4,
    "cheeks": 1.0e4,
    "cheek_left": 1.0e4,
    "cheek_right": 1.0e4,
    "mouth": 1.0e4,
    "lips": 8.0e3,
    "chin": 2.5e4,
    "brows": 3.5e4,
    "forehead": 4.0e4,
    "nose": 4.0e4,
}


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Edges [2E, 2] int64 of a triangle mesh, each undirected edge once per direction."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    return np.concatenate([e, e[:, ::-1]])  # both directions


def smooth_vertex_field(values: np.ndarray, faces: np.ndarray, iterations: int, *, keep: float = 0.5) -> np.ndarray:
    """Uniform-Laplacian smoothing: ``iterations`` times v ← keep·v + (1 − keep)·mean(neighbours).

    ``values`` [V] or [V, C]; ``faces`` [F, 3]. Vertices in no edge keep their value."""
    v = np.asarray(values, dtype=np.float64).copy()
    e = mesh_edges(faces)
    deg = np.bincount(e[:, 0], minlength=len(v)).astype(np.float64)
    has = deg > 0
    shape = (-1,) + (1,) * (v.ndim - 1)
    for _ in range(int(iterations)):
        s = np.zeros_like(v)
        np.add.at(s, e[:, 0], v[e[:, 1]])
        mean = np.where(has.reshape(shape), s / np.maximum(deg, 1).reshape(shape), v)
        v = keep * v + (1.0 - keep) * mean
    return v


def smoothed_vertex_normals(vertices: np.ndarray, faces: np.ndarray, iterations: int = 4) -> np.ndarray:
    """Unit vertex normals [V, 3] smoothed over the mesh graph, so the skull offset and the
    press directions follow the skin's overall shape rather than its facets."""
    n = smooth_vertex_field(vertex_normals(vertices, faces), faces, iterations)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def convex_curvature(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """Largest convex normal curvature [1/m] per vertex (0 where the surface is concave or flat).

    Each edge (i, j) gives the curvature of the circle through x_j tangent at x_i:
    κ_ij = 2 n_i·(x_i − x_j) / |x_i − x_j|² (positive where the surface bends away from n_i)."""
    x = np.asarray(vertices, dtype=np.float64)
    n = vertex_normals(x, faces) if normals is None else np.asarray(normals, dtype=np.float64)
    e = mesh_edges(faces)
    d = x[e[:, 0]] - x[e[:, 1]]
    k = 2.0 * np.einsum("ij,ij->i", n[e[:, 0]], d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-18)
    out = np.zeros(len(x))
    np.maximum.at(out, e[:, 0], k)
    return out


def _region_field(V: int, regions: dict, table: dict, base: float, overrides: dict | None) -> np.ndarray:
    table = dict(table)
    if overrides:
        for name, value in overrides.items():
            if name not in regions:
                raise ValueError(f"overrides: no region {name!r}; known: {sorted(regions)}")
            table.pop(name, None)
            table[name] = float(value)  # re-inserted last: an override wins over every default
    out = np.full(V, float(base))
    for name, value in table.items():
        if name in regions:
            ids = np.asarray(regions[name], dtype=np.int64)
            if ids.size and (ids.min() < 0 or ids.max() >= V):
                raise ValueError(f"regions[{name!r}]: vertex ids must lie in [0, {V})")
            out[ids] = value
    return out


def head_tissue_thickness(
    vertices,
    regions: dict,
    *,
    faces=None,
    base: float = 0.006,
    overrides: dict | None = None,
    smoothing: int = 12,
    curvature_fraction: float = 0.5,
    centre_fraction: float = 0.25,
    minimum: float = 0.002,
) -> np.ndarray:
    """Tissue thickness [m] per skin vertex, shape [V].

    Args:
        vertices: skin positions [V, 3] m.
        regions: {name: vertex ids}; the names of :data:`DEFAULT_THICKNESS` get their values
            (later entries win on overlaps), other vertices get ``base``.
        faces: [F, 3]; needed for the smoothing and the curvature clamp (without it the raw
            region values are returned, clamped only by the centre distance).
        base: thickness [m] outside the known regions.
        overrides: {region: thickness [m]}, applied after (and over) the defaults.
        smoothing: Laplacian passes (each keeps half the value) blending across region borders.
        curvature_fraction: thickness ≤ this × the local convex radius of curvature, so the
            inward offset cannot fold over (it would at thickness = radius).
        centre_fraction: thickness ≤ this × the distance to the vertex centroid.
        minimum: lower bound [m] (keeps every tet non-degenerate).
    """
    x = np.asarray(vertices, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"vertices: expected shape [V, 3], got {list(x.shape)}")
    t = _region_field(len(x), regions, DEFAULT_THICKNESS, base, overrides)
    limit = centre_fraction * np.linalg.norm(x - x.mean(0), axis=1)
    if faces is not None:
        t = smooth_vertex_field(t, faces, smoothing)
        # curvature from smoothed normals, averaged over the 2-ring: the raw per-vertex estimate
        # spikes at creases (nose wings, lip corners, ear roots) and would punch holes in the field
        n = smooth_vertex_field(vertex_normals(x, faces), faces, 4)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        kappa = smooth_vertex_field(convex_curvature(x, faces, n), faces, 2)
        limit = np.minimum(limit, curvature_fraction / np.maximum(kappa, 1e-9))
        # projected smoothing: blend, then clamp again, so the clamp leaves no steps behind
        for _ in range(8):
            t = smooth_vertex_field(np.minimum(t, limit), faces, 1)
    return np.maximum(np.minimum(t, limit), minimum)


def head_tissue_stiffness(vertices, regions: dict, *, faces=None, base: float = 2.0e4, overrides: dict | None = None, smoothing: int = 6, poisson_ratio: float = 0.45):
    """(youngs_modulus [V] Pa, poisson_ratio [V]) per skin vertex, blended like the thickness."""
    x = np.asarray(vertices, dtype=np.float64)
    e = _region_field(len(x), regions, DEFAULT_YOUNGS, base, overrides)
    if faces is not None:
        e = smooth_vertex_field(e, faces, smoothing)
    return e, np.full(len(x), float(poisson_ratio))


def build_head_tissue(
    vertices,
    faces,
    regions: dict,
    *,
    layers: int = 2,
    copies: int = 1,
    device="cpu",
    thickness=None,
    youngs_modulus=None,
    poisson_ratio=None,
    density: float = 1000.0,
) -> TissueModel:
    """A :class:`TissueModel` under a head: region thickness and stiffness from this module
    (or the given per-vertex arrays), normals smoothed so the skull surface follows the skin's
    overall shape rather than its facets. ``vertices`` [V, 3] m, ``faces`` [F, 3]."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if thickness is None:
        thickness = head_tissue_thickness(v, regions, faces=f)
    if youngs_modulus is None or poisson_ratio is None:
        e, nu = head_tissue_stiffness(v, regions, faces=f)
        youngs_modulus = e if youngs_modulus is None else youngs_modulus
        poisson_ratio = nu if poisson_ratio is None else poisson_ratio
    normals = smoothed_vertex_normals(v, f)
    return build_tissue_model(
        v, f, thickness=thickness, layers=layers, youngs_modulus=youngs_modulus,
        poisson_ratio=poisson_ratio, density=density, normals=normals, copies=copies, device=device,
    )


def mesh_patch(faces, seed_vertices, vertex_count: int):
    """The faces with all three corners in ``seed_vertices``, re-indexed.

    Returns (vertex_ids [Vp] into the full mesh, patch faces [Fp, 3], boundary [Vp] bool: patch
    vertices that lost a face to the cut)."""
    f = np.asarray(faces, dtype=np.int64)
    keep = np.zeros(vertex_count, dtype=bool)
    keep[np.asarray(seed_vertices, dtype=np.int64)] = True
    inside = keep[f].all(1)
    ids = np.unique(f[inside])
    remap = -np.ones(vertex_count, dtype=np.int64)
    remap[ids] = np.arange(len(ids))
    cut = keep[f].any(1) & ~inside
    boundary_full = np.zeros(vertex_count, dtype=bool)
    boundary_full[f[cut].reshape(-1)] = True
    return ids, remap[f[inside]], boundary_full[ids]


def pin_skin_vertices(model: TissueModel, pinned) -> None:
    """Make every layer's particle under the skin vertices ``pinned`` (bool [V] or ids) kinematic
    in every copy (they follow the head transform at their rest positions)."""
    V = model.skin_vertex_count
    mask = np.zeros(V, dtype=bool)
    mask[np.asarray(pinned)] = True
    col = np.tile(mask, model.layers + 1)
    full = np.tile(col, model.copies)
    model.particle_inv_mass_np = np.where(full, 0.0, model.particle_inv_mass_np).astype(np.float32)
    model.particle_collide_np = np.where(full, 0, model.particle_collide_np).astype(np.int32)
    model.particle_inv_mass = wp.array(model.particle_inv_mass_np, dtype=float, device=model.device)
    model.particle_collide = wp.array(model.particle_collide_np, dtype=wp.int32, device=model.device)
