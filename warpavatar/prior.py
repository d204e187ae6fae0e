"""The contact-deformation prior: simulated hand-press displacements of the skin and their PCA.

1. :func:`generate_prior_dataset` draws contact events (:mod:`warpavatar.scenarios`), simulates
   them with the XPBD tissue simulator (:mod:`warpavatar.sims`) ``batch`` at a time in ONE
   batched tissue model (``copies = batch``) and keeps each event's final skin displacement
   (canonical, per head vertex, metres). To make a CPU run affordable each batch simulates only
   the skin near its hands (vertices within ``active_radius`` of a hand vertex, a patch whose cut
   boundary is held at rest); the rest of the head has zero displacement. Completed batches go to
   a checkpoint ``OUT.partial.npz`` so an interrupted run resumes where it stopped.
2. :func:`build_pca` turns displacements [N, V, 3] into a :class:`PcaPrior` (mean, orthonormal
   basis, explained variance) that supervises the contact blend shapes N of the avatar.
3. :func:`import_decaf_deforms` reads DECAF's released ``deforms.npy`` (FLAME topology) so a
   FLAME prior can be built by the same :func:`build_pca`.
4. :func:`simulate_deformation` / :func:`deformation_error`: re-simulate a hand trajectory on a
   head and score a predicted deformation against it.

File fields are documented in docs/prior.md and on :class:`PcaPrior` / :class:`PriorDataset`.
"""

from __future__ import annotations

import json
import pathlib
import time
from dataclasses import dataclass, field

import numpy as np

from .errors import UserError
from .fileio import atomic_path

__all__ = [
    "PriorDataset",
    "PcaPrior",
    "SimSettings",
    "generate_prior_dataset",
    "load_dataset",
    "build_pca",
    "reconstruction_curve",
    "pca_of_linear_image",
    "event_sites",
    "site_reconstruction_curve",
    "import_decaf_deforms",
    "simulate_deformation",
    "deformation_error",
    "plot_explained_variance",
    "plot_components",
    "load_default_prior",
    "DEFAULT_PRIOR_PATH",
]

DEFAULT_PRIOR_PATH = pathlib.Path(__file__).parent / "assets" / "contact_prior_procedural.npz"
FLAME_VERTEX_COUNT = 5023


# -- simulation ---------------------------------------------------------------------------------


@dataclass
class SimSettings:
    """Solver settings of the quasi-static press (see :func:`warpavatar.sims.solver.simulate_press`).

    substeps: solver steps per trajectory frame. iterations: constraint sweeps per step.
    settle_steps / settle_tolerance [m]: extra steps per frame until the skin stops moving.
    dt [s]: step length. friction: finger-on-skin Coulomb coefficient. layers: tet layers.
    active_radius [m]: skin farther than this from every hand vertex (over the frames) is not
    simulated (None: the whole head)."""

    substeps: int = 6
    iterations: int = 6
    settle_steps: int = 12
    settle_tolerance: float = 2.0e-6
    dt: float = 0.01
    friction: float = 0.5
    layers: int = 2
    active_radius: float | None = 0.02


def _head_fields(vertices, faces, regions):
    from .sims.head_tissue import head_tissue_stiffness, head_tissue_thickness, smoothed_vertex_normals

    thickness = head_tissue_thickness(vertices, regions, faces=faces)
    youngs, poisson = head_tissue_stiffness(vertices, regions, faces=faces)
    normals = smoothed_vertex_normals(vertices, faces)
    return dict(thickness=thickness, youngs=youngs, poisson=poisson, normals=normals)


def _near_hand(vertices, hand_frames, radius) -> np.ndarray:
    """bool [V]: head vertices within ``radius`` of any hand vertex of any frame (brute force)."""
    import torch

    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float32)
    near = torch.zeros(len(v), dtype=torch.bool)
    h = torch.as_tensor(np.asarray(hand_frames).reshape(-1, 3), dtype=torch.float32)
    # only hand vertices near the head's bounding box matter
    lo, hi = v.min(0).values - radius, v.max(0).values + radius
    h = h[((h >= lo) & (h <= hi)).all(1)]
    for start in range(0, len(h), 4096):
        d = torch.cdist(v, h[start : start + 4096])
        near |= (d < radius).any(1)
    return near.numpy()


def _simulate_copies(vertices, faces, fields, frames_per_copy, hand_faces, settings: SimSettings, *, device="cpu"):
    """Simulate C hand trajectories (each [T, Vh, 3], one T) on copies of one tissue patch.

    Returns the skin displacement [T, C, V, 3] float32 over the full head (0 outside the patch)."""
    import warp as wp

    from .interop import init_warp
    from .sims.head_tissue import mesh_patch, pin_skin_vertices
    from .sims.solver import simulate_press
    from .sims.tissue import build_tissue_model

    init_warp()
    frames = np.stack([np.asarray(f, dtype=np.float32) for f in frames_per_copy], axis=1)  # [T, C, Vh, 3]
    T, C = frames.shape[:2]
    V = len(vertices)
    out = np.zeros((T, C, V, 3), dtype=np.float32)
    if settings.active_radius is None:
        active = np.ones(V, dtype=bool)
    else:
        active = _near_hand(vertices, frames, settings.active_radius)
    ids, pfaces, boundary = mesh_patch(faces, np.nonzero(active)[0], V)
    if len(pfaces) == 0:
        return out  # no skin near any hand: nothing moves
    model = build_tissue_model(
        vertices[ids], pfaces, thickness=fields["thickness"][ids], layers=settings.layers,
        youngs_modulus=fields["youngs"][ids], poisson_ratio=fields["poisson"][ids],
        normals=fields["normals"][ids], copies=C, device=wp.get_device(device),
    )
    if boundary.any():
        pin_skin_vertices(model, boundary)
    disp = simulate_press(
        model, frames, hand_faces, substeps=settings.substeps, iterations=settings.iterations,
        dt=settings.dt, settle_steps=settings.settle_steps, settle_tolerance=settings.settle_tolerance,
        friction=settings.friction,
    )
    disp = disp.reshape(T, C, len(ids), 3)
    out[:, :, ids] = disp
    return out


def simulate_deformation(
    head_vertices,
    head_faces,
    regions: dict,
    hand_frames,
    hand_faces,
    *,
    device="cpu",
    iterations: int = 10,
    substeps: int = 8,
    settle_steps: int = 40,
    friction: float = 0.5,
    layers: int = 2,
    active_radius: float | None = 0.03,
) -> np.ndarray:
    """Simulated skin displacement [T, V, 3] m of a rest head pressed by a kinematic hand.

    Args:
        head_vertices: rest skin [V, 3] m (head frame); head_faces [F, 3]; regions {name: ids}
            (sets the tissue thickness and stiffness, :mod:`warpavatar.sims.head_tissue`).
        hand_frames: hand vertices [T, Vh, 3] in the head frame (frame 0 should not touch);
            hand_faces [Fh, 3], wound outward.
        device: Warp device. iterations, substeps, settle_steps, friction, layers: solver
            settings (:class:`SimSettings`). active_radius [m]: simulate only skin within this
            distance of the hand (None: all of it).
    """
    v = np.asarray(head_vertices, dtype=np.float64)
    f = np.asarray(head_faces, dtype=np.int64)
    frames = np.asarray(hand_frames, dtype=np.float32)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"head_vertices: expected shape [V, 3], got {list(v.shape)}")
    if frames.ndim != 3 or frames.shape[2] != 3:
        raise ValueError(f"hand_frames: expected shape [T, Vh, 3], got {list(frames.shape)}")
    regions = {k: np.asarray(x) for k, x in regions.items()}
    settings = SimSettings(substeps=substeps, iterations=iterations, settle_steps=settle_steps, friction=friction,
                           layers=layers, active_radius=active_radius)
    out = _simulate_copies(v, f, _head_fields(v, f, regions), [frames], np.asarray(hand_faces), settings, device=device)
    return out[:, 0]


def deformation_error(pred, sim, *, mask=None) -> dict:
    """Compare displacements [T, V, 3] (or [V, 3]) m: ``rms_mm`` (RMS of the per-vertex error
    vector length), ``max_mm``, ``relative`` (error RMS / RMS of ``sim``), ``sim_rms_mm``.
    ``mask``: bool [V] of the vertices that count (default: all)."""
    p = np.asarray(pred, dtype=np.float64)
    s = np.asarray(sim, dtype=np.float64)
    if p.shape != s.shape or p.shape[-1] != 3:
        raise ValueError(f"pred, sim: expected equal shapes [T, V, 3], got {list(p.shape)} and {list(s.shape)}")
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        p, s = p[..., m, :], s[..., m, :]
    err = np.linalg.norm(p - s, axis=-1)
    ref = np.linalg.norm(s, axis=-1)
    rms = float(np.sqrt(np.mean(err**2))) if err.size else 0.0
    sim_rms = float(np.sqrt(np.mean(ref**2))) if ref.size else 0.0
    return {
        "rms_mm": rms * 1000.0,
        "max_mm": float(err.max()) * 1000.0 if err.size else 0.0,
        "relative": rms / sim_rms if sim_rms > 0 else (0.0 if rms == 0 else float("inf")),
        "sim_rms_mm": sim_rms * 1000.0,
    }


# -- dataset ------------------------------------------------------------------------------------

@dataclass
class PriorDataset:
    """Simulated contact events.

    ``displacements`` [N, V, 3] float32 m: skin displacement of each event's last frame (the
    hand holding at depth, after the slide for jaw_slide), canonical head frame.
    ``meta``: per-event arrays [N]: kind (str), region (str), target_vertex (int),
    contact_vertex (int: the head vertex under the hand's deepest vertex in the last frame, see
    :func:`warpavatar.chart_prior.contact_points`; −1 in files of older versions), depth [m],
    gap [m], slide_length [m], seed (the event's draw seed); and hand_pose [N, 48].
    ``config``: the generation settings (dict; resuming requires the same)."""

    displacements: np.ndarray
    meta: dict
    config: dict = field(default_factory=dict)

    @property
    def event_count(self) -> int:
        return int(self.displacements.shape[0])

    def save_dataset(self, path) -> None:
        """Write an .npz (atomically): ``displacements``, the meta fields, ``config_json``."""
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, displacements=self.displacements.astype(np.float32), config_json=json.dumps(self.config),
                         **{k: np.asarray(v) for k, v in self.meta.items()})


def load_dataset(path) -> PriorDataset:
    """Read a dataset written by :meth:`PriorDataset.save_dataset`."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    with np.load(path, allow_pickle=False) as z:
        if "displacements" not in z.files:
            raise UserError(f"{path}: not a prior dataset (no 'displacements' array)")
        meta = {k: z[k] for k in z.files if k not in ("displacements", "config_json")}
        return PriorDataset(z["displacements"], meta, json.loads(str(z["config_json"])) if "config_json" in z.files else {})


def _plan(head_surf, hand, events, seed, kinds, batch, sample_kwargs):
    """Event parameters and their batches (deterministic in the arguments)."""
    from .scenarios import sample_scenario

    params = []
    for i in range(events):
        g = np.random.default_rng([int(seed), i])
        kind = kinds[int(g.integers(len(kinds)))]
        params.append(sample_scenario(kind, head_surf, hand, g, **sample_kwargs))
    # batch events that touch the same part of the face, so one patch serves a whole batch
    v = head_surf.vertices
    key = [(p.region, p.kind != "palm_cheek", float(np.arctan2(v[p.target_vertex, 1], v[p.target_vertex, 0]))) for p in params]
    order = sorted(range(events), key=lambda i: key[i])
    return params, [order[s : s + batch] for s in range(0, events, batch)]


def generate_prior_dataset(
    head,
    hand,
    *,
    events: int,
    seed: int,
    kinds=None,
    frames_per_event: int = 3,
    device: str = "cpu",
    batch: int = 8,
    settings: SimSettings | None = None,
    checkpoint=None,
    max_batches: int | None = None,
    progress=None,
) -> PriorDataset:
    """Simulate ``events`` random contact events and return their final skin displacements.

    Args:
        head: head ParametricModel (its template is the rest skin) or a
            :class:`~warpavatar.scenarios.HeadSurface`.
        hand: hand model (MANO layout, e.g. ``build_procedural_hand()``).
        events, seed: how many events; event i is drawn from ``numpy.random.default_rng([seed, i])``.
        kinds: scenario kinds to draw from (default: all of :data:`~warpavatar.scenarios.SCENARIO_KINDS`).
        frames_per_event: approach frames from hover to press (then slide frames, one hold).
        device: Warp device for the simulation. batch: events simulated together (copies).
        settings: :class:`SimSettings`.
        checkpoint: path of the resume file; completed batches are saved there after each batch
            and skipped when it already holds them for the same configuration.
        max_batches: stop after simulating this many NEW batches (the result then holds only the
            completed events; ``config["complete"]`` is False).
        progress: callback(done_events, total_events, seconds) after each batch.
    """
    from .chart_prior import contact_points
    from .scenarios import SCENARIO_KINDS, HeadSurface, scenario_hand_frames_many

    if events < 1:
        raise UserError(f"events: expected >= 1, got {events}")
    if batch < 1:
        raise UserError(f"batch: expected >= 1, got {batch}")
    kinds = list(SCENARIO_KINDS if kinds is None else kinds)
    bad = [k for k in kinds if k not in SCENARIO_KINDS]
    if bad or not kinds:
        raise UserError(f"kinds: unknown {bad or kinds}; known: {', '.join(SCENARIO_KINDS)}")
    settings = settings or SimSettings()
    surf = head if isinstance(head, HeadSurface) else HeadSurface.from_model(head)
    V = len(surf.vertices)
    sample_kwargs = dict(approach_frames=int(frames_per_event))
    config = dict(events=int(events), seed=int(seed), kinds=kinds, batch=int(batch), frames_per_event=int(frames_per_event),
                  vertex_count=V, settings=settings.__dict__, hand=getattr(hand, "name", "hand"))
    params, batches = _plan(surf, hand, events, seed, kinds, batch, sample_kwargs)
    fields = _head_fields(surf.vertices, surf.faces, surf.regions)
    hand_faces = hand.faces.cpu().numpy()

    disp = np.zeros((events, V, 3), dtype=np.float32)
    contact = np.full(events, -1, dtype=np.int32)
    done = np.zeros(len(batches), dtype=bool)
    ckpt = pathlib.Path(checkpoint) if checkpoint is not None else None
    if ckpt is not None and ckpt.exists():
        with np.load(ckpt, allow_pickle=False) as z:
            saved = json.loads(str(z["config_json"]))
            if saved != json.loads(json.dumps(config)):
                raise UserError(f"{ckpt}: checkpoint of a different run ({saved.get('events')} events, seed {saved.get('seed')}); delete it or use --no-resume")
            if "contact_vertex" not in z.files:
                raise UserError(f"{ckpt}: checkpoint of an older version (no contact_vertex); delete it or use --no-resume")
            done[:] = z["done"]
            disp[:] = z["displacements"]
            contact[:] = z["contact_vertex"]
    t0 = time.perf_counter()
    new = 0
    for b, members in enumerate(batches):
        if done[b]:
            continue
        if max_batches is not None and new >= max_batches:
            break
        # the approach frames are collinear and the hold frames repeat the last one: simulating
        # hover → press (→ slide frames) follows the same path with far fewer settle phases
        trajectories = []
        for i, frames in zip(members, scenario_hand_frames_many([params[i] for i in members], surf, hand, device=device)):
            p = params[i]
            trajectories.append(frames[[0] + list(range(p.press_frame, p.press_frame + p.slide_frames + 1))])
        T = max(len(t) for t in trajectories)
        trajectories = [np.concatenate([t, np.repeat(t[-1:], T - len(t), 0)]) for t in trajectories]  # pad: hold
        out = _simulate_copies(surf.vertices, surf.faces, fields, trajectories, hand_faces, settings, device=device)
        disp[members] = out[-1]
        contact[members] = contact_points(surf.vertices, surf.faces, np.stack([t[-1] for t in trajectories]))[0]
        done[b] = True
        new += 1
        if ckpt is not None:
            with atomic_path(ckpt) as tmp:
                with open(tmp, "wb") as fh:
                    np.savez(fh, config_json=json.dumps(config), done=done, displacements=disp, contact_vertex=contact)
        if progress is not None:
            progress(int(sum(len(batches[k]) for k in np.nonzero(done)[0])), events, time.perf_counter() - t0)
    complete = bool(done.all())
    keep = np.zeros(events, dtype=bool)
    for b in np.nonzero(done)[0]:
        keep[batches[b]] = True
    meta = {
        "kind": np.array([p.kind for p in params]),
        "region": np.array([p.region for p in params]),
        "target_vertex": np.array([p.target_vertex for p in params], dtype=np.int32),
        "contact_vertex": contact,
        "depth": np.array([p.depth for p in params], dtype=np.float32),
        "gap": np.array([p.gap for p in params], dtype=np.float32),
        "slide_length": np.array([p.slide_length for p in params], dtype=np.float32),
        "seed": np.array([p.seed for p in params], dtype=np.int64),
        "hand_pose": np.array([p.pose for p in params], dtype=np.float32),
    }
    meta = {k: v[keep] for k, v in meta.items()}
    return PriorDataset(disp[keep], meta, dict(config, complete=complete))


# -- PCA ----------------------------------------------------------------------------------------


@dataclass
class PcaPrior:
    """A linear displacement prior d ≈ mean + Σ_k c_k basis_k.

    ``mean`` [V, 3] m; ``basis`` [K, V, 3], orthonormal as K vectors of length 3V (unitless);
    ``explained_variance`` [K] m² (variance of the data along each basis vector, 1/(N−1)
    normalised); ``explained_variance_ratio`` [K] (share of the total variance);
    ``total_variance`` m² (sum over all 3V directions); ``n_samples`` N; ``source`` a note."""

    mean: np.ndarray
    basis: np.ndarray
    explained_variance: np.ndarray
    explained_variance_ratio: np.ndarray
    total_variance: float
    n_samples: int
    source: str = ""

    @property
    def n_components(self) -> int:
        return int(self.basis.shape[0])

    @property
    def vertex_count(self) -> int:
        return int(self.mean.shape[0])

    def project(self, d) -> np.ndarray:
        """Coefficients [..., K] (m) of displacements ``d`` [..., V, 3]."""
        d = np.asarray(d, dtype=np.float64)
        if d.shape[-2:] != self.mean.shape:
            raise ValueError(f"d: expected shape [..., {self.vertex_count}, 3], got {list(d.shape)}")
        x = (d - self.mean).reshape(*d.shape[:-2], -1)
        return x @ self.basis.reshape(self.n_components, -1).astype(np.float64).T

    def reconstruct(self, coeffs) -> np.ndarray:
        """Displacements [..., V, 3] m from coefficients [..., k] (k ≤ K: the leading ones)."""
        c = np.asarray(coeffs, dtype=np.float64)
        k = c.shape[-1]
        if k > self.n_components:
            raise ValueError(f"coeffs: expected at most {self.n_components} components, got {k}")
        flat = c @ self.basis[:k].reshape(k, -1).astype(np.float64)
        return flat.reshape(*c.shape[:-1], self.vertex_count, 3) + self.mean

    def truncated(self, k: int) -> "PcaPrior":
        return PcaPrior(self.mean, self.basis[:k], self.explained_variance[:k], self.explained_variance_ratio[:k],
                        self.total_variance, self.n_samples, self.source)

    def localized(self, mask, n_components: int | None = None) -> "PcaPrior":
        """The prior restricted to the vertices ``mask`` (bool [V]): zero mean and basis elsewhere.

        Its basis is the eigen-decomposition of the prior's covariance restricted to those
        vertices, Σ_SS = B_S diag(λ) B_Sᵀ — what a PCA of the same data cut to the vertex set S
        gives, up to the prior's own truncation — so a contact deformation near S is expressed
        without the components' energy at other contact sites. Computed from the K × K matrix
        diag(√λ) B_S B_Sᵀ diag(√λ). ``n_components``: keep at most this many (default K)."""
        m = np.asarray(mask, dtype=bool)
        if m.shape != (self.vertex_count,):
            raise ValueError(f"mask: expected shape [{self.vertex_count}], got {list(m.shape)}")
        K = self.n_components
        local, var = pca_of_linear_image(self.basis[:, m].reshape(K, -1), self.explained_variance, n_components or K)
        if len(var) < 1:
            raise UserError("mask: the prior has no variance on these vertices")
        basis = np.zeros((len(var), self.vertex_count, 3), dtype=np.float32)
        basis[:, m] = local.reshape(len(var), -1, 3)
        mean = np.where(m[:, None], self.mean, 0.0).astype(np.float32)
        return PcaPrior.from_directions(mean, basis, var, self.total_variance, self.n_samples,
                                        f"{self.source} (localised to {int(m.sum())} vertices)")

    @classmethod
    def from_directions(cls, mean, basis, variance, total_variance: float, n_samples: int, source: str) -> "PcaPrior":
        """A float32 prior from orthonormal ``basis`` [k, V, 3] and its ``variance`` [k] m²
        (the ratios taken against ``total_variance``)."""
        var = np.asarray(variance, dtype=np.float64)
        ratio = var / total_variance if total_variance > 0 else np.zeros(len(var))
        return cls(np.asarray(mean, dtype=np.float32), np.asarray(basis, dtype=np.float32), var.astype(np.float32),
                   ratio.astype(np.float32), float(total_variance), int(n_samples), source)

    def npz_fields(self) -> dict:
        """What :meth:`save` writes: float32 arrays mean, basis, explained_variance,
        explained_variance_ratio; total_variance and n_samples (scalars); source (str)."""
        return dict(mean=self.mean.astype(np.float32), basis=self.basis.astype(np.float32),
                    explained_variance=self.explained_variance.astype(np.float32),
                    explained_variance_ratio=self.explained_variance_ratio.astype(np.float32),
                    total_variance=np.float64(self.total_variance), n_samples=np.int64(self.n_samples), source=np.str_(self.source))

    @classmethod
    def from_npz(cls, z, mean, basis) -> "PcaPrior":
        """The prior of an opened .npz ``z`` written from :meth:`npz_fields`, with ``mean`` and
        ``basis`` as given (the caller reads and checks their shapes)."""
        return cls(mean, basis, z["explained_variance"], z["explained_variance_ratio"], float(z["total_variance"]),
                   int(z["n_samples"]), str(z["source"]) if "source" in z.files else "")

    def save(self, path) -> None:
        """.npz of :meth:`npz_fields` (written atomically)."""
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **self.npz_fields())

    @classmethod
    def load(cls, path) -> "PcaPrior":
        path = pathlib.Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such file")
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("mean", "basis", "explained_variance") if k not in z.files]
            if missing:
                raise UserError(f"{path}: not a PCA prior (missing {', '.join(missing)})")
            mean, basis = z["mean"], z["basis"]
            if mean.ndim != 2 or mean.shape[1] != 3 or basis.ndim != 3 or basis.shape[1:] != mean.shape:
                raise UserError(f"{path}: expected mean [V, 3] and basis [K, V, 3], got {list(mean.shape)} and {list(basis.shape)}")
            return cls.from_npz(z, mean, basis)


def pca_of_linear_image(directions, variances, max_components: int) -> tuple[np.ndarray, np.ndarray]:
    """Principal directions of data x = Bᵀ c with independent coefficients of ``variances``
    [k] (m²) along the rows of ``directions`` B [k, D] (not necessarily orthonormal): the
    eigen-decomposition of the covariance Bᵀ diag(λ) B, from the k × k matrix
    diag(√λ) B Bᵀ diag(√λ). Returns (orthonormal rows [keep, D], variances [keep]) in
    decreasing order, keep ≤ ``max_components``; directions of no variance (relative 1e-10)
    are dropped. Used to restrict a prior to a vertex subset and to map a chart prior onto a
    head, both linear images of a PCA."""
    B = np.asarray(directions, dtype=np.float64)
    sq = np.sqrt(np.maximum(np.asarray(variances, dtype=np.float64), 0.0))
    w, u = np.linalg.eigh(sq[:, None] * (B @ B.T) * sq[None, :])
    w, u = w[::-1], u[:, ::-1]
    keep = int(min(max_components, int((w > max(w[0], 0.0) * 1e-10).sum())))
    rows = ((B.T * sq) @ u[:, :keep]) / np.sqrt(w[:keep])  # [D, keep], orthonormal columns
    return rows.T, w[:keep]


def build_pca(displacements, n_components: int, *, source: str = "") -> PcaPrior:
    """PCA of displacements [N, V, 3] (m): the top ``n_components`` principal directions.

    Computed from the N × N Gram matrix of the centred data in float64 (N is a few thousand at
    most, 3V tens of thousands: far cheaper than an SVD of N × 3V), so the variances are exact to
    float64 rounding. ``n_components`` is capped at N − 1 (the rank of centred data)."""
    d = np.asarray(displacements)
    if d.ndim != 3 or d.shape[2] != 3:
        raise UserError(f"displacements: expected shape [N, V, 3], got {list(d.shape)}")
    N, V, _ = d.shape
    if N < 2:
        raise UserError(f"displacements: need at least 2 samples, got {N}")
    if n_components < 1:
        raise UserError(f"n_components: expected >= 1, got {n_components}")
    x = d.reshape(N, -1).astype(np.float64)
    mean = x.mean(0)
    x -= mean
    gram = x @ x.T
    w, u = np.linalg.eigh(gram)
    w, u = w[::-1], u[:, ::-1]
    total = float(np.trace(gram)) / (N - 1)
    k = int(min(n_components, N - 1, int((w > w[0] * 1e-12).sum()) if w[0] > 0 else 0))
    if k < 1:
        raise UserError("displacements: all samples are equal (no variance)")
    s = np.sqrt(np.maximum(w[:k], 0.0))
    basis = (x.T @ u[:, :k]) / s  # [3V, k], unit columns
    basis, _ = np.linalg.qr(basis)  # re-orthonormalise (rounding), keeps the column order
    signs = np.sign(np.einsum("ij,ij->j", basis, x.T @ u[:, :k]))
    basis *= np.where(signs == 0, 1.0, signs)
    var = w[:k] / (N - 1)
    return PcaPrior(
        mean=mean.reshape(V, 3).astype(np.float32),
        basis=basis.T.reshape(k, V, 3).astype(np.float32),
        explained_variance=var.astype(np.float32),
        explained_variance_ratio=(var / total if total > 0 else np.zeros(k)).astype(np.float32),
        total_variance=total,
        n_samples=N,
        source=source,
    )


def reconstruction_curve(train, test, components=(5, 10, 20, 30, 50, 100)) -> list[dict]:
    """Held-out error: PCA of ``train`` [N, V, 3], reconstruct ``test`` [M, V, 3] with the leading k
    components for each k; rows {components, rms_mm, relative, test_rms_mm} (k capped at the rank)."""
    prior = build_pca(train, max(components))
    coeffs = prior.project(test)
    rows = []
    for k in components:
        kk = min(k, prior.n_components)
        err = deformation_error(prior.reconstruct(coeffs[..., :kk]), test)
        rows.append({"components": int(k), "used": kk, "rms_mm": err["rms_mm"], "relative": err["relative"], "test_rms_mm": err["sim_rms_mm"]})
    return rows


# regions that span both sides of the face: their events form one site per side
_BILATERAL_REGIONS = ("jaw", "forehead", "chin", "nose")


def event_sites(regions, target_vertices, head_vertices, *, midline: float = 0.01) -> np.ndarray:
    """Contact site of each event: its region, split into ``<region>_left`` / ``_right`` /
    ``_centre`` for regions that span both sides (the target vertex's x beyond ±``midline`` m;
    +x is the subject's left). regions: str [N]; target_vertices: int [N]; head_vertices [V, 3]."""
    regions = np.asarray(regions).astype(str)
    x = np.asarray(head_vertices)[np.asarray(target_vertices, dtype=np.int64), 0]
    side = np.where(x > midline, "_left", np.where(x < -midline, "_right", "_centre"))
    split = np.isin(regions, _BILATERAL_REGIONS)
    return np.where(split, np.char.add(regions, side), regions)


def site_reconstruction_curve(train, train_sites, test, test_sites, components=(5, 10, 20, 30, 50, 100)) -> list[dict]:
    """Held-out error of per-site priors: each test event is reconstructed by the PCA of the
    training events of its own site (the prior a capture at that site would give). Rows as in
    :func:`reconstruction_curve`; ``relative`` = RMS error over all test events / their RMS
    displacement; ``used`` = the largest component count any site could use (sites with fewer
    than 2 training events reconstruct their test events as zero)."""
    train, test = np.asarray(train), np.asarray(test)
    train_sites, test_sites = np.asarray(train_sites).astype(str), np.asarray(test_sites).astype(str)
    err2 = np.zeros(len(components))
    used = np.zeros(len(components), dtype=np.int64)
    ref2 = float((test.astype(np.float64) ** 2).sum())
    for site in np.unique(test_sites):
        te = test[test_sites == site].astype(np.float64)
        tr = train[train_sites == site]
        if len(tr) < 2:
            err2 += float((te**2).sum())
            continue
        prior = build_pca(tr, min(max(components), len(tr) - 1))
        coeffs = prior.project(te)
        for i, k in enumerate(components):
            kk = min(k, prior.n_components)
            used[i] = max(used[i], kk)
            err2[i] += float(((prior.reconstruct(coeffs[..., :kk]) - te) ** 2).sum())
    n_vec = test.shape[0] * test.shape[1]
    rows = []
    for i, k in enumerate(components):
        rows.append({"components": int(k), "used": int(used[i]), "rms_mm": 1000.0 * np.sqrt(err2[i] / n_vec),
                     "relative": float(np.sqrt(err2[i] / ref2)) if ref2 > 0 else 0.0, "test_rms_mm": 1000.0 * np.sqrt(ref2 / n_vec)})
    return rows


def import_decaf_deforms(path) -> np.ndarray:
    """DECAF's released ``deforms.npy``: per-frame FLAME vertex displacements [frames, 5023, 3]
    (float32, metres as released). Raises UserError naming the file for any other shape."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        a = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise UserError(f"{path}: not a plain .npy array ({exc})") from None
    if not isinstance(a, np.ndarray) or a.ndim != 3 or a.shape[1:] != (FLAME_VERTEX_COUNT, 3) or a.shape[0] < 1:
        raise UserError(f"{path}: expected DECAF deforms of shape [frames, {FLAME_VERTEX_COUNT}, 3], got {list(np.shape(a))}")
    if not np.issubdtype(a.dtype, np.floating):
        raise UserError(f"{path}: expected float displacements, got dtype {a.dtype}")
    if not np.isfinite(a).all():
        raise UserError(f"{path}: contains NaN or infinite values")
    return a.astype(np.float32)


def load_default_prior() -> PcaPrior:
    """The shipped prior of the default procedural head (8666 vertices); see docs/prior.md."""
    if not DEFAULT_PRIOR_PATH.exists():
        raise FileNotFoundError(f"{DEFAULT_PRIOR_PATH}: the shipped contact prior is missing from this install")
    return PcaPrior.load(DEFAULT_PRIOR_PATH)


# -- pictures -----------------------------------------------------------------------------------


def plot_explained_variance(prior: PcaPrior, path, *, curve: list[dict] | None = None) -> None:
    """PNG: cumulative explained variance ratio over components (and the held-out error curve)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = np.arange(1, prior.n_components + 1)
    fig, axes = plt.subplots(1, 2 if curve else 1, figsize=(10 if curve else 5, 4), squeeze=False)
    ax = axes[0, 0]
    ax.plot(k, np.cumsum(prior.explained_variance_ratio), "-o", ms=2)
    ax.set_xlabel("components")
    ax.set_ylabel("cumulative explained variance")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(f"PCA of {prior.n_samples} contact events")
    if curve:
        ax = axes[0, 1]
        ax.plot([r["components"] for r in curve], [100 * r["relative"] for r in curve], "-o")
        ax.set_xlabel("components")
        ax.set_ylabel("held-out RMS error / RMS displacement [%]")
        ax.grid(alpha=0.3)
        ax.set_title("held-out reconstruction")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def plot_components(prior: PcaPrior, head_vertices, head_faces, path, *, count: int = 6, resolution: int = 256) -> None:
    """PNG: the first ``count`` components as heat maps of |basis_k| per vertex on the head
    (ray-cast, front view), one panel each, normalised per component."""
    import matplotlib

    matplotlib.use("Agg")
    import torch

    from .fileio import write_png
    from .viz import orbit_cameras, render_meshes

    verts = torch.as_tensor(np.asarray(head_vertices), dtype=torch.float32)
    faces = torch.as_tensor(np.asarray(head_faces), dtype=torch.int64)
    cmap = matplotlib.colormaps["inferno"]
    cams = orbit_cameras(verts, yaws_deg=(0.0,), width=resolution, height=resolution)
    panels = []
    for k in range(min(count, prior.n_components)):
        mag = np.linalg.norm(prior.basis[k], axis=1)
        colors = cmap(mag / max(mag.max(), 1e-12))[:, :3] * 0.9 + 0.05  # never pure black (0 = no attribute)
        img = render_meshes([(verts, faces)], cams, attributes=[torch.as_tensor(colors, dtype=torch.float32)])[0]
        panels.append(img)
    while len(panels) % 3:
        panels.append(np.ones_like(panels[0]))
    rows = [np.concatenate(panels[r : r + 3], axis=1) for r in range(0, len(panels), 3)]
    write_png(path, np.concatenate(rows, axis=0))
