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

__all__ = ["SimSettings", "simulate_deformation", "PriorDataset", "load_dataset", "generate_prior_dataset"]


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

@dataclass
class PriorDataset:
    """Simulated contact events.

    ``displacements`` [N, V, 3] float32 m: skin displacement of each event's last frame (the
    hand holding at depth, after the slide for jaw_slide), canonical head frame.
    ``meta``: per-event arrays [N]: kind (str), region (str), target_vertex (int),
    contact_vertex (int: the head vertex under the hand's deepest vertex in the last frame, see
    :func:`warpavatar.prior.chart.contact_points`; −1 in files of older versions), depth [m],
    gap [m], slide_length [m], seed (the event's draw seed), residual [N] (the static solver's
    largest unbalanced force at the last frame; NaN for XPBD and in files of older versions); and
    hand_pose [N, 48].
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


def _bounded_by_tissue(members, params, placed, surf, hand, thickness, fraction, device, rounds: int = 3):
    """``placed`` (each event's hand frames) with every event pressing at most ``fraction`` of the
    tissue under any part of the hand (:func:`~warpavatar.prior.scenarios.tissue_depth_ratio`
    over the frames from the press on), not only at its target: an event beyond that has its
    depth scaled by fraction / ratio and is placed again (``params`` updated in place; a few
    rounds, since the ratio is not exactly linear in the depth)."""
    from .scenarios import scenario_hand_frames_many, tissue_depth_ratio

    placed = list(placed)
    for _ in range(rounds):
        over = []
        for k, i in enumerate(members):
            p = params[i]
            ratio = float(tissue_depth_ratio(placed[k][p.press_frame :], surf.vertices, surf.faces, thickness).max())
            if ratio > fraction * (1.0 + 1e-3):
                over.append((k, i, ratio))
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

    disp = np.zeros((events, V, 3), dtype=np.float32)
    contact = np.full(events, -1, dtype=np.int32)
    residual = np.full(events, np.nan, dtype=np.float32)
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
            if "residual" in z.files:
                residual[:] = z["residual"]
            if "depth" in z.files:  # the depths the bound by the tissue left (see _bounded_by_tissue)
                for i, d in enumerate(z["depth"]):
                    params[i] = dataclasses.replace(params[i], depth=float(d))
    t0 = time.perf_counter()
    new = 0
    for b, members in enumerate(batches):
        if done[b]:
            continue
        if max_batches is not None and new >= max_batches:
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
        disp[members] = out[-1]
        contact[members] = contact_points(surf.vertices, surf.faces, np.stack([t[-1] for t in trajectories]))[0]
        done[b] = True
        new += 1
        if ckpt is not None:
            with atomic_path(ckpt) as tmp:
                with open(tmp, "wb") as fh:
                    np.savez(fh, config_json=json.dumps(config), done=done, displacements=disp, contact_vertex=contact, residual=residual,
                             depth=np.array([p.depth for p in params], dtype=np.float64))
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
    meta = {k: v[keep] for k, v in meta.items()}
    return PriorDataset(disp[keep], meta, dict(config, complete=complete))
