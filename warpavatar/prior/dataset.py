"""The contact-deformation dataset: hand-press events drawn from the scenario library and
simulated by the XPBD skin model (:func:`generate_prior_dataset`), the deformation of given
hand frames (:func:`simulate_deformation`) and its comparison with a prediction."""

from __future__ import annotations

import json
import pathlib
import time
import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..errors import UserError
from ..fileio import atomic_path

__all__ = ["SimSettings", "simulate_deformation", "DISPLACEMENT_ENERGY_TAIL", "DISPLACEMENT_FLOOR", "DATASET_FORMAT", "sparse_events", "PriorDataset", "load_dataset",
           "concatenate_datasets", "generate_prior_dataset"]


# -- simulation ---------------------------------------------------------------------------------


@dataclass
class SimSettings:
    """Solver settings of the quasi-static press (see :func:`warpavatar.sims.solver.simulate_press`).

    substeps: solver steps per trajectory frame. iterations: constraint sweeps per step.
    settle_steps / settle_tolerance [m]: extra steps per frame until the skin stops moving.
    dt [s]: step length. friction: finger-on-skin Coulomb coefficient. layers: tet layers.
    active_radius [m]: skin farther than this from every hand vertex (over the frames) is not
    simulated (None: the whole head). solver: "xpbd" or "static" (equilibrium at every substep
    pose to ``force_tolerance`` [N], with at most ``newton_iterations`` per pose;
    :func:`~warpavatar.sims.solver.simulate_press`). The shipped priors were built with "xpbd"."""

    substeps: int = 6
    iterations: int = 6
    settle_steps: int = 12
    settle_tolerance: float = 2.0e-6
    dt: float = 0.01
    friction: float = 0.5
    layers: int = 2
    active_radius: float | None = 0.02
    solver: str = "xpbd"
    force_tolerance: float = 1.0e-5
    newton_iterations: int = 200


# the deepest a prior event presses, as a fraction of the tissue over the skull at its target:
# deeper, the kinematic hand would have to pass the bone (generate_prior_dataset)
PRESS_DEPTH_FRACTION = 0.6


def _head_fields(vertices, faces, regions):
    from ..sims.head_tissue import head_tissue_stiffness, head_tissue_thickness, smoothed_vertex_normals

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


def _contact_origins(skin_vertices, hand_per_copy) -> np.ndarray:
    """[C, 3]: for each copy's hand [C, Vh, 3], the skin vertex closest to it (brute force)."""
    import torch

    skin = torch.as_tensor(np.asarray(skin_vertices), dtype=torch.float64)
    out = np.zeros((len(hand_per_copy), 3))
    for c, hand in enumerate(hand_per_copy):
        d = torch.cdist(skin, torch.as_tensor(np.asarray(hand), dtype=torch.float64))
        out[c] = skin[int(d.min(1).values.argmin())].numpy()
    return out


def _simulate_copies(vertices, faces, fields, frames_per_copy, hand_faces, settings: SimSettings, *, device="cpu"):
    """Simulate C hand trajectories (each [T, Vh, 3], one T) on copies of one tissue patch.

    Returns (the skin displacement [T, C, V, 3] float32 over the full head, 0 outside the patch;
    the static solver's residual [C] N at the last frame's equilibrium, NaN for XPBD)."""
    import warp as wp

    from ..interop import init_warp
    from ..sims.head_tissue import mesh_patch, pin_skin_vertices
    from ..sims.solver import simulate_press
    from ..sims.tissue import build_tissue_model

    init_warp()
    frames = np.stack([np.asarray(f, dtype=np.float32) for f in frames_per_copy], axis=1)  # [T, C, Vh, 3]
    T, C = frames.shape[:2]
    V = len(vertices)
    out = np.zeros((T, C, V, 3), dtype=np.float32)
    residual = np.full(C, np.nan, dtype=np.float32)
    if settings.active_radius is None:
        active = np.ones(V, dtype=bool)
    else:
        active = _near_hand(vertices, frames, settings.active_radius)
    ids, pfaces, boundary = mesh_patch(faces, np.nonzero(active)[0], V)
    if len(pfaces) == 0:
        return out, np.zeros(C, dtype=np.float32)  # no skin near any hand: nothing moves, in equilibrium
    # each copy moved so that its contact sits at the origin, hand and tissue alike: the contact's
    # float32 world positions then resolve the gap to ~1e-10 m instead of ~1e-8 m at head scale,
    # which was the static solver's residual floor (~1e-4 N; sims.tissue.build_tissue_model)
    offsets = -_contact_origins(vertices[ids], frames[-1])
    model = build_tissue_model(
        vertices[ids], pfaces, thickness=fields["thickness"][ids], layers=settings.layers,
        youngs_modulus=fields["youngs"][ids], poisson_ratio=fields["poisson"][ids],
        normals=fields["normals"][ids], copies=C, device=wp.get_device(device), copy_offsets=offsets,
    )
    if boundary.any():
        pin_skin_vertices(model, boundary)
    reports = []
    disp = simulate_press(
        model, (frames + offsets[None, :, None, :]).astype(np.float32), hand_faces, substeps=settings.substeps, iterations=settings.iterations,
        dt=settings.dt, settle_steps=settings.settle_steps, settle_tolerance=settings.settle_tolerance,
        friction=settings.friction, solver=settings.solver, force_tolerance=settings.force_tolerance, reports=reports,
        newton_iterations=settings.newton_iterations,
    )
    if reports:
        residual[:] = reports[-1].residual_max
    disp = disp.reshape(T, C, len(ids), 3)
    out[:, :, ids] = disp
    return out, residual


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
    solver: str = "xpbd",
) -> np.ndarray:
    """Simulated skin displacement [T, V, 3] m of a rest head pressed by a kinematic hand.

    Args:
        head_vertices: rest skin [V, 3] m (head frame); head_faces [F, 3]; regions {name: ids}
            (sets the tissue thickness and stiffness, :mod:`warpavatar.sims.head_tissue`).
        hand_frames: hand vertices [T, Vh, 3] in the head frame (frame 0 should not touch);
            hand_faces [Fh, 3], wound outward.
        device: Warp device. iterations, substeps, settle_steps, friction, layers: solver
            settings (:class:`SimSettings`). active_radius [m]: simulate only skin within this
            distance of the hand (None: all of it). solver: "xpbd" or "static" (:class:`SimSettings`).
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
                           layers=layers, active_radius=active_radius, solver=solver)
    out, _ = _simulate_copies(v, f, _head_fields(v, f, regions), [frames], np.asarray(hand_faces), settings, device=device)
    return out[:, 0]


# -- dataset ------------------------------------------------------------------------------------

# an event keeps its largest displacements that together hold all but this share of its squared
# displacement: the dropped rim is at most 1 % of the event's RMS (a tenth of a percent of the
# prior's held-out error, which adds in quadrature), and the event ~3x smaller than at the floor
# alone (measured on ten procedural-head XPBD events: 150-400 of the 575-990 vertices above the floor)
DISPLACEMENT_ENERGY_TAIL = 1.0e-4

# displacements below this length [m] are never stored (0.1 µm: far below the float16 rounding
# of a millimetre dent, ~0.5 µm)
DISPLACEMENT_FLOOR = 1.0e-7

# the on-disk layout of save_dataset: each event's non-negligible vertices, float16 in mm
DATASET_FORMAT = "sparse-float16-mm/1"

_META_FIELDS = ("kind", "region", "target_vertex", "contact_vertex", "depth", "gap", "slide_length", "seed", "hand_pose", "residual")


def sparse_events(displacements, *, floor: float = DISPLACEMENT_FLOOR, energy_tail: float = DISPLACEMENT_ENERGY_TAIL):
    """Dense displacements [N, V, 3] m → (offsets int64 [N + 1], vertex ids int32 [M],
    values float16 [M, 3] mm): event i's kept vertices are ``ids[offsets[i]:offsets[i + 1]]``
    (ascending), their displacements in mm beside them. Kept: the fewest largest displacements
    holding at least 1 − ``energy_tail`` of the event's Σ|d|², none shorter than ``floor`` [m]
    (energy_tail 0: every vertex at or above the floor)."""
    d = np.asarray(displacements, dtype=np.float32)
    if d.ndim != 3 or d.shape[2] != 3:
        raise ValueError(f"displacements: expected shape [N, V, 3], got {list(d.shape)}")
    sq = (d.astype(np.float64) ** 2).sum(2)  # [N, V]
    keep = sq >= floor**2
    if energy_tail > 0 and d.shape[1]:
        order = np.argsort(-sq, axis=1, kind="stable")
        ranked = np.take_along_axis(sq, order, 1)
        before = np.cumsum(ranked, axis=1) - ranked  # energy of the larger ones
        needed = before < (1.0 - energy_tail) * ranked.sum(1, keepdims=True)
        chosen = np.zeros_like(keep)
        np.put_along_axis(chosen, order, needed, 1)
        keep &= chosen
    event, vertex = np.nonzero(keep)
    offsets = np.zeros(len(d) + 1, dtype=np.int64)
    np.cumsum(keep.sum(1), out=offsets[1:])
    return offsets, vertex.astype(np.int32), (d[event, vertex] * 1000.0).astype(np.float16)


@dataclass
class PriorDataset:
    """Simulated contact events, stored sparse: each event's displacement only where it is not
    negligible (:func:`sparse_events`), float16 in mm (a 4000-event dense float32 copy of the
    8666-vertex head is 416 MB; this one about 2 kB per event).

    ``vertex_count`` V of the head; ``offsets`` int64 [N + 1], ``vertex_ids`` int32 [M],
    ``values_mm`` float16 [M, 3]: event i's skin displacement at its last frame (the hand holding
    at depth, after the slide for jaw_slide), canonical head frame, at vertices
    ``vertex_ids[offsets[i]:offsets[i + 1]]``. Read it dense with :meth:`event_displacements`
    (some events) or :meth:`chunks` (all of them, a bounded number at a time).
    ``meta``: per-event arrays [N]: kind (str), region (str), target_vertex (int),
    contact_vertex (int: the head vertex under the hand's deepest vertex in the last frame, see
    :func:`warpavatar.prior.chart.contact_points`; −1 in files of older versions), depth [m],
    gap [m], slide_length [m], seed (the event's draw seed), residual [N] (the static solver's
    largest unbalanced force at the last frame; NaN for XPBD and in files of older versions); and
    hand_pose [N, 48].
    ``config``: the generation settings (dict; resuming requires the same)."""

    vertex_count: int
    offsets: np.ndarray
    vertex_ids: np.ndarray
    values_mm: np.ndarray
    meta: dict
    config: dict = field(default_factory=dict)

    @classmethod
    def from_dense(cls, displacements, meta: dict, config: dict | None = None) -> "PriorDataset":
        """The dataset of dense displacements [N, V, 3] m (negligible values dropped, :func:`sparse_events`)."""
        offsets, ids, values = sparse_events(displacements)
        return cls(int(np.shape(displacements)[1]), offsets, ids, values, dict(meta), dict(config or {}))

    @property
    def event_count(self) -> int:
        return int(len(self.offsets) - 1)

    @property
    def displacements(self) -> np.ndarray:
        """All events dense, [N, V, 3] float32 m (N·V·12 bytes: for small datasets; large ones
        are read with :meth:`chunks`)."""
        return self.event_displacements(np.arange(self.event_count))

    def event_displacements(self, indices) -> np.ndarray:
        """Dense displacements [len(indices), V, 3] float32 m of the given events."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        out = np.zeros((len(idx), self.vertex_count, 3), dtype=np.float32)
        for row, i in enumerate(idx):
            a, b = self.offsets[i], self.offsets[i + 1]
            out[row, self.vertex_ids[a:b]] = self.values_mm[a:b].astype(np.float32) * 1e-3
        return out

    def chunks(self, indices=None, size: int = 256):
        """Yield (event indices [B], dense displacements [B, V, 3] float32 m) over ``indices``
        (default all events, in order), at most ``size`` events at a time."""
        idx = np.arange(self.event_count) if indices is None else np.asarray(indices, dtype=np.int64).reshape(-1)
        size = max(int(size), 1)
        for s in range(0, len(idx), size):
            yield idx[s : s + size], self.event_displacements(idx[s : s + size])

    def subset(self, indices) -> "PriorDataset":
        """The events ``indices`` (in that order) as a dataset of their own."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        counts = self.offsets[idx + 1] - self.offsets[idx]
        offsets = np.zeros(len(idx) + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        take = np.concatenate([np.arange(self.offsets[i], self.offsets[i + 1]) for i in idx]) if len(idx) else np.zeros(0, np.int64)
        return PriorDataset(self.vertex_count, offsets, self.vertex_ids[take], self.values_mm[take],
                            {k: np.asarray(v)[idx] for k, v in self.meta.items()}, dict(self.config))

    def save_dataset(self, path) -> None:
        """Write a compressed .npz (atomically): ``format`` (:data:`DATASET_FORMAT`),
        ``vertex_count``, ``offsets``, ``vertex_ids``, ``values_mm``, the meta fields and
        ``config_json``."""
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, format=np.str_(DATASET_FORMAT), vertex_count=np.int64(self.vertex_count),
                                    offsets=self.offsets.astype(np.int64), vertex_ids=self.vertex_ids.astype(np.int32),
                                    values_mm=self.values_mm.astype(np.float16), config_json=json.dumps(self.config),
                                    **{k: np.asarray(v) for k, v in self.meta.items()})


def load_dataset(path) -> PriorDataset:
    """Read a dataset written by :meth:`PriorDataset.save_dataset` (or a dense one of an older
    version: ``displacements`` [N, V, 3] m, stored sparse on reading)."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: not a prior dataset ({exc})") from None
    with z:
        files = set(z.files)
        meta = {k: z[k] for k in z.files if k in _META_FIELDS}
        config = json.loads(str(z["config_json"])) if "config_json" in files else {}
        if "displacements" in files:  # dense, as written before DATASET_FORMAT
            d = z["displacements"]
            if d.ndim != 3 or d.shape[2] != 3:
                raise UserError(f"{path}: displacements: expected shape [N, V, 3], got {list(d.shape)}")
            if not np.isfinite(d).all():
                raise UserError(f"{path}: displacements holds NaN or infinite values")
            ds = PriorDataset.from_dense(d, meta, config)
        elif "format" in files:
            if str(z["format"]) != DATASET_FORMAT:
                raise UserError(f"{path}: dataset format {str(z['format'])!r}; this version reads {DATASET_FORMAT!r}")
            missing = [k for k in ("vertex_count", "offsets", "vertex_ids", "values_mm") if k not in files]
            if missing:
                raise UserError(f"{path}: prior dataset without {', '.join(missing)}")
            V, offsets, ids, values = int(z["vertex_count"]), z["offsets"], z["vertex_ids"], z["values_mm"]
            M = len(ids)
            if (offsets.ndim != 1 or len(offsets) < 1 or offsets[0] != 0 or offsets[-1] != M or (np.diff(offsets) < 0).any()
                    or values.shape != (M, 3) or (M and (ids.min() < 0 or ids.max() >= V))):
                raise UserError(f"{path}: inconsistent sparse events: offsets [N + 1] rising from 0 to {M} (the vertex_ids "
                                f"count), values_mm [{M}, 3] and vertex ids in [0, {V}) expected")
            if not np.isfinite(values).all():
                raise UserError(f"{path}: values_mm holds NaN or infinite displacements")
            ds = PriorDataset(V, offsets.astype(np.int64), ids.astype(np.int32), values.astype(np.float16), meta, config)
        else:
            raise UserError(f"{path}: not a prior dataset (no 'format' or 'displacements' field)")
    bad = [k for k, v in ds.meta.items() if len(v) != ds.event_count]
    if bad:
        raise UserError(f"{path}: per-event fields {', '.join(bad)}: expected {ds.event_count} entries (one per event)")
    return ds


def concatenate_datasets(datasets, *, names=None) -> PriorDataset:
    """The events of several datasets of one head as one (e.g. runs of different seeds from
    separate GPU calls); ``config`` keeps the first one's settings and lists every part's under
    ``parts``. ``names`` (the files, for messages)."""
    datasets = list(datasets)
    names = list(names) if names is not None else [f"dataset {i}" for i in range(len(datasets))]
    if not datasets:
        raise UserError("datasets: expected at least one")
    V = datasets[0].vertex_count
    for ds, name in zip(datasets, names):
        if ds.vertex_count != V:
            raise UserError(f"{name}: events of a {ds.vertex_count}-vertex head; {names[0]} has {V}")
        if set(ds.meta) != set(datasets[0].meta):
            raise UserError(f"{name}: per-event fields {sorted(ds.meta)}; {names[0]} has {sorted(datasets[0].meta)}")
    if len(datasets) == 1:
        return datasets[0]
    shift = np.cumsum([0] + [len(ds.vertex_ids) for ds in datasets[:-1]])
    offsets = np.concatenate([[0]] + [ds.offsets[1:] + s for ds, s in zip(datasets, shift)]).astype(np.int64)
    meta = {k: np.concatenate([np.asarray(ds.meta[k]) for ds in datasets]) for k in datasets[0].meta}
    config = dict(datasets[0].config, parts=[ds.config for ds in datasets])
    return PriorDataset(V, offsets, np.concatenate([ds.vertex_ids for ds in datasets]),
                        np.concatenate([ds.values_mm for ds in datasets]), meta, config)


def _plan(head_surf, hand, events, seed, kinds, batch, sample_kwargs):
    """Event parameters and their batches (deterministic in the arguments). Drawn on the CPU
    whatever the simulation's device: a palm's redraws hang on where its placed hand presses
    first (:func:`~warpavatar.prior.scenarios.presses_target`), and float rounding of another
    device could flip such a decision and with it the events of a seed."""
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


def _bounded_by_tissue(members, params, placed, surf, hand, thickness, fraction, device, rounds: int = 3):
    """``placed`` (each event's hand frames) with every event pressing at most ``fraction`` of the
    tissue under any part of the hand (:func:`~warpavatar.prior.scenarios.tissue_depth_ratio`
    over the frames from the press on), not only at its target: an event beyond that has its
    depth scaled by fraction / ratio and is placed again (``params`` updated in place; a few
    rounds, since the ratio is not exactly linear in the depth)."""
    from .scenarios import scenario_hand_frames_many, tissue_depth_ratio

    placed = list(placed)
    for _ in range(rounds):
        # every event's frames from the press on, in one query
        pressed = [placed[k][params[i].press_frame :] for k, i in enumerate(members)]
        per_frame = tissue_depth_ratio(np.concatenate(pressed), surf, thickness, device=device)
        ends = np.cumsum([len(f) for f in pressed])
        over = []
        for k, (i, ratio) in enumerate(zip(members, np.maximum.reduceat(per_frame, ends - [len(f) for f in pressed]))):
            if ratio > fraction * (1.0 + 1e-3):
                over.append((k, i, float(ratio)))
        if not over:
            break
        for k, i, ratio in over:
            params[i] = dataclasses.replace(params[i], depth=params[i].depth * fraction / ratio)
        for (k, i, _), frames in zip(over, scenario_hand_frames_many([params[i] for _, i, _ in over], surf, hand, device=device)):
            placed[k] = frames
    return placed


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
    max_depth_fraction: float | None = PRESS_DEPTH_FRACTION,
    time_limit: float | None = None,
) -> PriorDataset:
    """Simulate ``events`` random contact events and return their final skin displacements.

    Args:
        head: head ParametricModel (its template is the rest skin) or a
            :class:`~warpavatar.prior.scenarios.HeadSurface`.
        hand: hand model (MANO layout, e.g. ``build_procedural_hand()``).
        events, seed: how many events; event i is drawn from ``numpy.random.default_rng([seed, i])``.
        kinds: scenario kinds to draw from (default: all of :data:`~warpavatar.prior.scenarios.SCENARIO_KINDS`).
        frames_per_event: approach frames from hover to press (then slide frames, one hold).
        device: Warp device for the simulation. batch: events simulated together (copies).
        settings: :class:`SimSettings`.
        checkpoint: path of the resume file; completed batches are saved there after each batch
            and skipped when it already holds them for the same configuration.
        max_batches: stop after simulating this many NEW batches (the result then holds only the
            completed events; ``config["complete"]`` is False).
        progress: callback(done_events, total_events, seconds) after each batch.
        max_depth_fraction: each event presses at most this fraction of the tissue over the skull:
            its depth drawn within that fraction of the tissue at its target vertex, then scaled
            down where any part of the placed hand presses deeper against the tissue under it
            (a palm on the cheek also reaches the nose). None: the scenario library's depths
            alone, as the shipped priors were drawn. A kinematic hand pressed past the tissue
            has no elastic equilibrium: it would pass the bone (docs/tissue.md).
        time_limit: [s] start no new batch after this long, though at least one per call (like
            ``max_batches``: the result holds the completed events, ``config["complete"]``
            False; the checkpoint resumes).
    """
    from .chart import contact_points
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
    if max_depth_fraction is not None and not 0.0 < max_depth_fraction <= 1.0:
        raise UserError(f"max_depth_fraction: expected None or in (0, 1], got {max_depth_fraction}")
    fields = _head_fields(surf.vertices, surf.faces, surf.regions)
    sample_kwargs = dict(approach_frames=int(frames_per_event))
    if max_depth_fraction is not None:
        sample_kwargs["max_depth"] = float(max_depth_fraction) * fields["thickness"]
    config = dict(events=int(events), seed=int(seed), kinds=kinds, batch=int(batch), frames_per_event=int(frames_per_event),
                  vertex_count=V, settings=settings.__dict__, hand=getattr(hand, "name", "hand"),
                  max_depth_fraction=None if max_depth_fraction is None else float(max_depth_fraction))
    params, batches = _plan(surf, hand, events, seed, kinds, batch, sample_kwargs)
    hand_faces = hand.faces.cpu().numpy()

    # each event's sparse displacement (vertex ids, float16 mm), filled batch by batch
    event_ids = [np.zeros(0, np.int32)] * events
    event_values = [np.zeros((0, 3), np.float16)] * events
    contact = np.full(events, -1, dtype=np.int32)
    residual = np.full(events, np.nan, dtype=np.float32)
    done = np.zeros(len(batches), dtype=bool)
    ckpt = pathlib.Path(checkpoint) if checkpoint is not None else None
    if ckpt is not None and ckpt.exists():
        with np.load(ckpt, allow_pickle=False) as z:
            saved = json.loads(str(z["config_json"]))
            if saved != json.loads(json.dumps(config)):
                raise UserError(f"{ckpt}: checkpoint of a different run ({saved.get('events')} events, seed {saved.get('seed')}); delete it or use --no-resume")
            if "values_mm" not in z.files:
                raise UserError(f"{ckpt}: checkpoint of an older version (dense displacements); delete it or use --no-resume")
            done[:] = z["done"]
            o = z["offsets"]
            ids, values = z["vertex_ids"], z["values_mm"]
            for i in range(events):
                event_ids[i], event_values[i] = ids[o[i] : o[i + 1]], values[o[i] : o[i + 1]]
            contact[:] = z["contact_vertex"]
            residual[:] = z["residual"]
            for i, d in enumerate(z["depth"]):  # the depths the bound by the tissue left (see _bounded_by_tissue)
                params[i] = dataclasses.replace(params[i], depth=float(d))

    def compact():
        offsets = np.zeros(events + 1, dtype=np.int64)
        np.cumsum([len(a) for a in event_ids], out=offsets[1:])
        return offsets, np.concatenate(event_ids), np.concatenate(event_values)

    t0 = time.perf_counter()
    new = 0
    # batches in a seeded shuffle of their (face-part) order, so that a run stopped early
    # (max_batches, time_limit) holds events from all over the face, not its first regions
    for b in np.random.default_rng([int(seed), len(batches)]).permutation(len(batches)):
        members = batches[b]
        if done[b]:
            continue
        if max_batches is not None and new >= max_batches:
            break
        if time_limit is not None and new > 0 and time.perf_counter() - t0 > time_limit:
            break
        # the approach frames are collinear and the hold frames repeat the last one: simulating
        # hover → press (→ slide frames) follows the same path with far fewer settle phases
        placed = scenario_hand_frames_many([params[i] for i in members], surf, hand, device=device)
        if max_depth_fraction is not None:
            placed = _bounded_by_tissue(members, params, placed, surf, hand, fields["thickness"], max_depth_fraction, device)
        trajectories = []
        for i, frames in zip(members, placed):
            p = params[i]
            trajectories.append(frames[[0] + list(range(p.press_frame, p.press_frame + p.slide_frames + 1))])
        T = max(len(t) for t in trajectories)
        trajectories = [np.concatenate([t, np.repeat(t[-1:], T - len(t), 0)]) for t in trajectories]  # pad: hold
        out, residual[members] = _simulate_copies(surf.vertices, surf.faces, fields, trajectories, hand_faces, settings, device=device)
        o, ids, values = sparse_events(out[-1])
        for k, i in enumerate(members):
            event_ids[i], event_values[i] = ids[o[k] : o[k + 1]], values[o[k] : o[k + 1]]
        contact[members] = contact_points(surf.vertices, surf.faces, np.stack([t[-1] for t in trajectories]))[0]
        done[b] = True
        new += 1
        if ckpt is not None:
            with atomic_path(ckpt) as tmp:
                with open(tmp, "wb") as fh:
                    offsets, ids, values = compact()
                    np.savez(fh, config_json=json.dumps(config), done=done, offsets=offsets, vertex_ids=ids, values_mm=values,
                             contact_vertex=contact, residual=residual, depth=np.array([p.depth for p in params], dtype=np.float64))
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
        "residual": residual,
    }
    offsets, ids, values = compact()
    full = PriorDataset(V, offsets, ids, values, meta, dict(config, complete=complete))
    return full if keep.all() else full.subset(np.nonzero(keep)[0])
