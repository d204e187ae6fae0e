"""Indentation scenes and the elasticity they must reproduce: a bonded tissue slab pressed by a
rigid sphere, measured as a physicist would (dent profile, width at half depth, reaction force,
volume change), beside the closed-form answers.

Analytic references:
- Hertz, sphere of radius R on an elastic half space: F = 4/3 E/(1 − ν²) √R δ^{3/2}.
- Dimitriadis et al. (Biophys. J. 2002), sphere on a layer of thickness h bonded to a rigid
  substrate: F = Hertz × [1 − (2α₀/π) χ + (4α₀²/π²) χ² − (8/π³)(α₀³ + 4π²β₀/15) χ³
  + (16α₀/π⁴)(α₀³ + 3π²β₀/5) χ⁴], χ = √(Rδ)/h, α₀ = −(1.2876 − 1.4678ν + 1.3442ν²)/(1 − ν),
  β₀ = (0.6387 − 1.0277ν + 1.5164ν²)/(1 − ν). Both are small-strain results.
- A layer bonded at its base under its own weight, laterally confined (uniaxial strain): top sag
  ρ g h² / (2 M), M = λ + 2μ the P-wave modulus.

No torch here. Units: metres, newtons, pascals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .tissue import HandCollider, TissueModel, build_tissue_model, lame_parameters

__all__ = [
    "graded_coordinates",
    "graded_layers",
    "slab_skin",
    "build_slab",
    "sphere_mesh",
    "hertz_force",
    "bonded_layer_force",
    "gravity_sag",
    "DentMeasure",
    "measure_dent",
    "sphere_collider",
    "PressResult",
    "press_sphere_static",
]


def _graded_offsets(extent: float, spacing: float, fine_extent: float, growth: float) -> np.ndarray:
    """Offsets 0 … extent, ``spacing`` apart up to fine_extent, then each interval ``growth``
    times the previous (the last one ends on ``extent``, merged when under half a step)."""
    n = int(round(fine_extent / spacing))
    side = [i * spacing for i in range(n + 1)]
    step = spacing
    while side[-1] < extent - 1e-12:
        step *= growth
        nxt = side[-1] + step
        if nxt > extent or extent - nxt < 0.5 * step:
            nxt = extent
        side.append(nxt)
    return np.asarray(side)


def graded_coordinates(half_width: float, spacing: float, fine_half_width: float, growth: float = 1.2) -> np.ndarray:
    """Coordinates in [−half_width, half_width], ``spacing`` apart within ±fine_half_width, then
    spaced ``growth`` times wider per step (capped so the last interval ends on the edge)."""
    if not (0 < spacing <= fine_half_width <= half_width) or growth < 1.0:
        raise ValueError("graded_coordinates: expected 0 < spacing <= fine_half_width <= half_width and growth >= 1")
    side = _graded_offsets(half_width, spacing, fine_half_width, growth)
    return np.concatenate([-side[:0:-1], side])


def graded_layers(thickness: float, spacing: float, fine_depth: float, growth: float = 1.2) -> np.ndarray:
    """Layer surfaces for :func:`build_slab` (``layers=``) as fractions of ``thickness``:
    ``spacing`` apart down to ``fine_depth`` under the top, then ``growth`` times thicker per layer."""
    if not (0 < spacing <= fine_depth <= thickness) or growth < 1.0:
        raise ValueError("graded_layers: expected 0 < spacing <= fine_depth <= thickness and growth >= 1")
    return _graded_offsets(thickness, spacing, fine_depth, growth) / thickness


def slab_skin(xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Top surface of a slab: the grid xs × ys at z = 0, triangles wound to face +z."""
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    nx, ny = len(xs), len(ys)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    # alternate the diagonal so the mesh has no preferred direction
    flip = ((np.arange(nx - 1)[:, None] + np.arange(ny - 1)[None, :]) % 2).ravel().astype(bool)
    t1 = np.where(flip[:, None], np.stack([a, b, d], 1), np.stack([a, b, c], 1))
    t2 = np.where(flip[:, None], np.stack([b, c, d], 1), np.stack([a, c, d], 1))
    return v, np.concatenate([t1, t2]).astype(np.int64)


def build_slab(
    *,
    half_width: float = 0.03,
    thickness: float = 0.01,
    layers=10,
    spacing: float = 0.001,
    fine_half_width: float | None = None,
    growth: float = 1.2,
    youngs_modulus: float = 2.0e4,
    poisson_ratio: float = 0.45,
    density: float = 1000.0,
    copies: int = 1,
    device="cpu",
    copy_offsets=None,
) -> TissueModel:
    """A square slab of tissue (top at z = 0, base at z = −thickness bonded to the kinematic
    layer), ``spacing`` apart laterally within ±fine_half_width (default: everywhere) and graded
    outward from there; ``layers``: a count of equal layers or :func:`graded_layers`;
    ``copy_offsets`` [copies, 3] m: where each copy sits (:func:`~warpavatar.sims.tissue.build_tissue_model`)."""
    xs = graded_coordinates(half_width, spacing, half_width if fine_half_width is None else fine_half_width, growth)
    v, f = slab_skin(xs, xs)
    normals = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    return build_tissue_model(v, f, thickness=thickness, layers=layers, youngs_modulus=youngs_modulus, poisson_ratio=poisson_ratio,
                              density=density, normals=normals, copies=copies, device=device, copy_offsets=copy_offsets)


def sphere_mesh(radius: float, subdivisions: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere (vertices on the sphere, faces wound outward); subdivision 5 has 10,242
    vertices and lies within 0.08 % of the radius of the true sphere."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices), np.asarray(s.faces)


def hertz_force(depth, radius: float, youngs_modulus: float, poisson_ratio: float):
    """Hertz force [N] of a rigid sphere pressed ``depth`` [m] into an elastic half space."""
    d = np.asarray(depth, dtype=np.float64)
    return 4.0 / 3.0 * youngs_modulus / (1.0 - poisson_ratio**2) * np.sqrt(radius) * d**1.5


def bonded_layer_force(depth, radius: float, thickness: float, youngs_modulus: float, poisson_ratio: float):
    """Force [N] of a rigid sphere on a layer bonded to a rigid base (Dimitriadis et al. 2002)."""
    nu = poisson_ratio
    a0 = -(1.2876 - 1.4678 * nu + 1.3442 * nu**2) / (1.0 - nu)
    b0 = (0.6387 - 1.0277 * nu + 1.5164 * nu**2) / (1.0 - nu)
    chi = np.sqrt(radius * np.asarray(depth, dtype=np.float64)) / thickness
    pi = np.pi
    series = (1.0 - 2.0 * a0 / pi * chi + 4.0 * a0**2 / pi**2 * chi**2 - 8.0 / pi**3 * (a0**3 + 4.0 * pi**2 * b0 / 15.0) * chi**3
              + 16.0 * a0 / pi**4 * (a0**3 + 3.0 * pi**2 * b0 / 5.0) * chi**4)
    return hertz_force(depth, radius, youngs_modulus, poisson_ratio) * series


def gravity_sag(thickness: float, youngs_modulus: float, poisson_ratio: float, density: float = 1000.0, g: float = 9.81) -> float:
    """Top sag [m] of a laterally confined layer bonded at its base under its own weight."""
    mu, lam = lame_parameters(youngs_modulus, poisson_ratio)
    return float(density * g * thickness**2 / (2.0 * (lam + 2.0 * mu)))


@dataclass
class DentMeasure:
    """A dent in the slab's top: ``profile`` [m] (downward displacement, positive) at
    ``radii`` [m] from the indenter axis, ``max_dent`` over all top vertices, ``half_width``
    [m] (radius where the dent is half its centre value), ``volume_change`` (relative) and the
    indenter ``force`` [N] (upward reaction on the sphere)."""

    radii: np.ndarray
    profile: np.ndarray
    max_dent: float
    half_width: float
    volume_change: float
    force: float


def measure_dent(model: TissueModel, top_positions: np.ndarray, volume: float, force: float, *,
                 radii=(0.0, 0.002, 0.005, 0.010), copy: int = 0) -> DentMeasure:
    """Measure the dent of copy ``copy`` from its skin positions [V, 3] (the slab top), its
    tissue volume [m³] and the indenter force [N]. The profile is the mean downward displacement
    of top vertices binned by their rest radius (bins ±0.3 spacing, linear in r between bins)."""
    rest = model.particle_q_np[model.skin_particles(copy)].astype(np.float64)
    dz = -(np.asarray(top_positions, dtype=np.float64)[:, 2] - rest[:, 2])
    r = np.linalg.norm(rest[:, :2], axis=1)
    # radial profile by interpolation over sorted unique radii (vertex rings of the grid)
    ru, inv = np.unique(np.round(r, 7), return_inverse=True)
    mean = np.bincount(inv, weights=dz) / np.bincount(inv)
    profile = np.interp(np.asarray(radii, dtype=np.float64), ru, mean)
    centre = mean[0]
    below = np.nonzero(mean < 0.5 * centre)[0]
    if len(below) == 0:
        half = float(ru[-1])
    else:
        k = below[0]
        half = float(np.interp(0.5 * centre, [mean[k], mean[k - 1]], [ru[k], ru[k - 1]])) if k > 0 else float(ru[0])
    rest_volume = float(np.sum(model.tet_rest_volume_np[model.tet_copy_np == copy].astype(np.float64)))
    return DentMeasure(np.asarray(radii, dtype=np.float64), profile, float(dz.max()), half, volume / rest_volume - 1.0, float(force))


def sphere_collider(radius: float, centre, *, subdivisions: int = 5, device="cpu") -> HandCollider:
    """A rigid sphere as a collider mesh (:func:`sphere_mesh`) centred at ``centre``."""
    v, f = sphere_mesh(radius, subdivisions)
    return HandCollider(v + np.asarray(centre, dtype=np.float64), f, device=device)


@dataclass
class PressResult:
    """One solver's press of the slab: per depth [m] the :class:`DentMeasure`, the residual
    force left [N] (largest on a free particle, and summed), the inverted tet count, the wall
    seconds spent reaching that depth from the previous one, and the particle positions [N, 3] m
    (copy 0's model order)."""

    depths: np.ndarray
    dents: list
    residual_max: np.ndarray
    residual_total: np.ndarray
    inverted: np.ndarray
    seconds: np.ndarray
    positions: list


def press_sphere_static(model: TissueModel, radius: float, depths, *, max_increment: float = 5.0e-4, subdivisions: int = 5,
                        **solver_options) -> PressResult:
    """Press a rigid sphere of ``radius`` into the centre of a :func:`build_slab` slab to each of
    ``depths`` [m] in turn with :class:`~warpavatar.sims.static.SolverStatic` (``solver_options``
    go to it; contact margin 0 unless given), moving at most ``max_increment`` between solves
    (load stepping: each solve starts near its answer)."""
    import time

    from .static import SolverStatic

    solver_options.setdefault("contact_margin", 0.0)
    solver = SolverStatic(model, **solver_options)
    state, control = model.state(), model.control()
    sv, sf = sphere_mesh(radius, subdivisions)
    sphere = HandCollider(sv + [0.0, 0.0, radius], sf, device=model.device)
    control.set_colliders(0, sphere)
    out = dict(dents=[], residual_max=[], residual_total=[], inverted=[], seconds=[], positions=[])
    current = 0.0
    for depth in np.asarray(depths, dtype=np.float64):
        t0 = time.perf_counter()
        steps = max(1, int(np.ceil((depth - current) / max_increment - 1e-9)))
        for s in range(steps):
            z = current + (depth - current) * (s + 1) / steps
            sphere.update(sv + [0.0, 0.0, radius - z])
            report = solver.solve(state, control)
        current = depth
        out["seconds"].append(time.perf_counter() - t0)
        out["dents"].append(measure_dent(model, model.skin_positions(state)[0], model.copy_volumes(state)[0], -report.contact_force[0, 2]))
        out["residual_max"].append(report.residual_max[0])
        out["residual_total"].append(report.residual_total[0])
        out["inverted"].append(int((model.tet_volumes(state) <= 0).sum()))
        out["positions"].append(state.particle_q.numpy().astype(np.float64))
    return PressResult(np.asarray(depths, dtype=np.float64), out["dents"], *(np.asarray(out[k]) for k in ("residual_max", "residual_total", "inverted", "seconds")),
                       out["positions"])
