"""Hand-on-face contact scenarios: parametrised hand trajectories in the HEAD frame.

Five kinds (:data:`SCENARIO_KINDS`):

* ``index_poke``: index finger extended, the others curled; the tip presses along the inward
  normal of a target vertex.
* ``two_finger_press``: index and middle extended; their two tips press together.
* ``palm_cheek``: a flat palm pressed onto a cheek.
* ``chin_rest``: the chin resting on a cupped palm from below (motion mostly upward).
* ``jaw_slide``: the pads of index and middle touch the jaw line, press, then slide along it.

A trajectory (:func:`scenario_hand_frames`) starts ``gap`` metres outside the rest skin, moves
straight along the approach direction until the hand's deepest vertex is ``depth`` inside the
UNDEFORMED head (signed distance by :func:`warpavatar.ops.mesh_sdf.mesh_sdf`, offset found by
bisection), (slides, re-pressed to the same depth at every slide frame), then holds.

Head frame: metres, y up, the face looks along +z, +x is the subject's left. Hand frame (MANO
layout): fingers along +x, palm facing −y.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

__all__ = ["SCENARIO_KINDS", "ScenarioParams", "HeadSurface", "sample_scenario", "pressed_vertex", "presses_target", "scenario_hand_frames", "scenario_hand_frames_many", "offset_for_depth", "offsets_for_depth", "hand_penetration_depth", "tissue_depth_ratio", "classify_contact"]

SCENARIO_KINDS = ("index_poke", "two_finger_press", "palm_cheek", "chin_rest", "jaw_slide")

# target regions each kind samples from (the first one that exists on the head is used per draw)
_KIND_REGIONS = {
    "index_poke": ("cheek_left", "cheek_right", "chin", "nose", "forehead", "jaw"),
    "two_finger_press": ("cheek_left", "cheek_right", "forehead", "chin", "jaw"),
    "palm_cheek": ("cheek_left", "cheek_right"),
    "chin_rest": ("chin",),
    "jaw_slide": ("jaw",),
}


@dataclass
class ScenarioParams:
    """One contact event. Angles in radians, lengths in metres.

    kind: one of :data:`SCENARIO_KINDS`. region: head region of the target. target_vertex: head
    vertex id whose (smoothed) normal sets the approach. depth: how deep the hand's deepest vertex
    gets into the undeformed head at the press frame (2–15 mm). gap: start distance outside the
    skin. tilt, tilt_azimuth: the approach direction is the inward normal tilted by ``tilt`` about
    a tangent axis at ``tilt_azimuth``. roll: hand rotation about the approach direction.
    pose: hand pose [48] (axis-angle, within the hand's limits, global part zero).
    slide_length, slide_sign: jaw_slide only (0 otherwise). approach_frames: frames from the
    hover frame to the press frame (press_frame = approach_frames). slide_frames, hold_frames:
    after the press. seed: the draw's seed (for the metadata). view: unit direction (head frame)
    from the target toward the camera that films the event, or None (the prior's events, filmed by
    no camera). With a view, pokes and presses turn the back of the hand toward the camera instead
    of up, and a chin rest comes up from in front of the chin, its back toward the camera: the
    hand is seen as a hand, not edge-on (a palm on the cheek already shows its back).
    """

    kind: str
    region: str
    target_vertex: int
    depth: float
    gap: float = 0.004
    tilt: float = 0.0
    tilt_azimuth: float = 0.0
    roll: float = 0.0
    pose: list = field(default_factory=lambda: [0.0] * 48)
    slide_length: float = 0.0
    slide_sign: float = 1.0
    approach_frames: int = 3
    slide_frames: int = 0
    hold_frames: int = 1
    seed: int = 0
    view: list | None = None

    @property
    def press_frame(self) -> int:
        return self.approach_frames

    @property
    def frames(self) -> int:
        return self.approach_frames + 1 + self.slide_frames + self.hold_frames

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class HeadSurface:
    """The rest head a scenario is placed on: ``vertices`` [V, 3] m, ``faces`` [F, 3],
    ``regions`` {name: vertex ids}. :meth:`from_model` takes a head ParametricModel's template."""

    vertices: np.ndarray
    faces: np.ndarray
    regions: dict

    @functools.cached_property
    def normals(self) -> np.ndarray:
        """Smoothed vertex normals [V, 3] (computed once: sampling thousands of events read them
        per event, and recomputing them was most of the time of planning a prior run)."""
        from ..sims.head_tissue import smoothed_vertex_normals

        return smoothed_vertex_normals(self.vertices, self.faces)

    def head_mesh(self, device="cpu"):
        """(vertices float32 [V, 3], faces int64 [F, 3] tensors, their
        :class:`~warpavatar.ops.mesh_sdf.MeshSequence`) of the rest head on ``device``, built
        once per device: every query reuses the same tensors, so the BVH is never refit (a
        prior run placed each batch, each tissue check and each palm redraw on a BVH of its own,
        ~0.04 s a build here)."""
        from ..ops.mesh_sdf import MeshSequence

        cache = self.__dict__.setdefault("_head_meshes", {})
        key = str(torch.device(device))
        if key not in cache:
            V_t = torch.as_tensor(self.vertices, dtype=torch.float32, device=device)
            faces = torch.as_tensor(self.faces, dtype=torch.int64, device=device)
            cache[key] = (V_t, faces, MeshSequence(V_t, faces))
        return cache[key]

    @functools.cached_property
    def closed(self) -> bool:
        """Whether the head is a closed, consistently wound surface
        (:func:`~warpavatar.ops.mesh_sdf.is_closed_surface`; checked once, ~0.1 s here)."""
        from ..ops.mesh_sdf import is_closed_surface

        return bool(is_closed_surface(torch.as_tensor(self.faces, dtype=torch.int64)))

    @classmethod
    def from_model(cls, head, vertices=None):
        v = head.v_template if vertices is None else vertices
        return cls(
            np.asarray(torch.as_tensor(v).detach().cpu().numpy(), dtype=np.float64),
            np.asarray(head.faces.cpu().numpy(), dtype=np.int64),
            {k: np.asarray(torch.as_tensor(x).cpu().numpy(), dtype=np.int64) for k, x in head.regions.items()},
        )


def _surface(head, vertices=None) -> HeadSurface:
    if isinstance(head, HeadSurface):
        if vertices is None:
            return head
        return HeadSurface(np.asarray(vertices, dtype=np.float64), head.faces, head.regions)
    return HeadSurface.from_model(head, vertices)


def _unit(v):
    return v / np.linalg.norm(v)


def _rodrigues(axis, angle) -> np.ndarray:
    a = _unit(np.asarray(axis, dtype=np.float64))
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _frame(primary, secondary) -> np.ndarray:
    """Orthonormal columns (primary, secondary ⟂ primary, primary × secondary)."""
    p = _unit(primary)
    s = np.asarray(secondary, dtype=np.float64) - (np.asarray(secondary) @ p) * p
    if np.linalg.norm(s) < 1e-6:  # secondary parallel to primary: any perpendicular
        s = np.cross(p, [1.0, 0.0, 0.0] if abs(p[0]) < 0.9 else [0.0, 1.0, 0.0])
    s = _unit(s)
    return np.stack([p, s, np.cross(p, s)], axis=1)


# -- hand poses ------------------------------------------------------------------------------

_FINGER_JOINTS = {"index": (1, 2, 3), "middle": (4, 5, 6), "pinky": (7, 8, 9), "ring": (10, 11, 12), "thumb": (13, 14, 15)}


def _base_pose(kind: str, hand) -> np.ndarray:
    from ..models.procedural_hand import fist_pose

    curl = {"index_poke": 0.9, "two_finger_press": 0.9, "palm_cheek": 0.08, "chin_rest": 0.35, "jaw_slide": 0.08}[kind]
    pose = fist_pose(hand, amount=curl)[0].numpy().astype(np.float64)
    straight = {"index_poke": ("index",), "two_finger_press": ("index", "middle")}.get(kind, ())
    for name in straight:
        for j in _FINGER_JOINTS[name]:
            pose[3 * j : 3 * j + 3] = 0.0
    if kind in ("index_poke", "two_finger_press"):  # the thumb tucked in, not across the tips
        for j in _FINGER_JOINTS["thumb"]:
            pose[3 * j : 3 * j + 3] *= 0.7
    return pose


def _hand_vertices(hand, poses) -> tuple[np.ndarray, np.ndarray]:
    """Posed hand vertices [E, Vh, 3] and joints [E, J, 3] (hand frame, m) of poses [E, 48], in
    one batched forward."""
    with torch.no_grad():
        out = hand(pose=torch.as_tensor(np.asarray(poses), dtype=torch.float32).reshape(-1, 48), skinning="torch")
    return out.vertices.double().numpy(), out.joints.double().numpy()


def _contact_geometry(kind: str, hand, verts, joints):
    """(contact point, hand-frame direction to align with the approach, hand-frame direction to
    align with the scene's secondary axis), all in the hand frame."""
    tips = hand.fingertip_vertices.numpy()
    if kind == "index_poke":
        p = verts[tips[1]]
        a = _unit(verts[tips[1]] - joints[3])
        return p, a, np.array([0.0, 1.0, 0.0])
    if kind == "two_finger_press":
        p = 0.5 * (verts[tips[1]] + verts[tips[2]])
        a = _unit(verts[tips[1]] - joints[3] + verts[tips[2]] - joints[6])
        return p, a, np.array([0.0, 1.0, 0.0])
    palm_normal = np.array([0.0, -1.0, 0.0])
    fingers = np.array([1.0, 0.0, 0.0])
    if kind == "jaw_slide":  # pads of the distal phalanges of index and middle
        ids = []
        for f_name, tip, dip in (("index", tips[1], 3), ("middle", tips[2], 6)):
            reg = hand.regions[f_name].numpy()
            near = reg[np.linalg.norm(verts[reg] - joints[dip], axis=1) < 0.02]
            ids.append(near[verts[near, 1] < joints[dip, 1]])
        return verts[np.concatenate(ids)].mean(0), palm_normal, fingers
    palm = hand.regions["palm"].numpy()
    palmar = palm[verts[palm, 1] < verts[palm, 1].mean()]
    return verts[palmar].mean(0), palm_normal, fingers


# -- sampling --------------------------------------------------------------------------------


def _candidates(kind: str, surf: HeadSurface, region: str, normals) -> np.ndarray:
    ids = np.asarray(surf.regions[region], dtype=np.int64)
    n = normals[ids]
    if kind == "chin_rest":  # the underside of the chin
        sel = ids[n[:, 1] < -0.3]
        return sel if len(sel) else ids[np.argsort(surf.vertices[ids, 1])[: max(1, len(ids) // 4)]]
    if kind == "jaw_slide":  # the lower lateral border of the mandible
        sel = ids[(np.abs(n[:, 0]) > 0.45) & (n[:, 1] < 0.0)]
        return sel if len(sel) else ids
    if kind in ("index_poke", "two_finger_press", "palm_cheek"):
        sel = ids[n[:, 2] > -0.2]  # the front-facing part (the hand comes from in front)
        return sel if len(sel) else ids
    return ids


def sample_scenario(
    kind: str,
    head,
    hand,
    rng,
    *,
    region: str | None = None,
    depth_range=(0.002, 0.015),
    max_tilt: float = 0.25,
    pose_jitter: float = 0.08,
    slide_range=(0.008, 0.025),
    approach_frames: int = 3,
    hold_frames: int = 1,
    slide_frames: int = 3,
    camera_position=None,
    max_depth=None,
) -> ScenarioParams:
    """Draw a random event of ``kind`` on ``head`` (a head ParametricModel or :class:`HeadSurface`).

    ``camera_position`` [3] (head frame, m): where the camera that films the event stands; it sets
    the event's ``view`` (see :class:`ScenarioParams`) and draws nothing from the generator.

    ``rng``: a ``numpy.random.Generator`` or an int seed. ``pose_jitter``: uniform noise on the
    finger pose, as a fraction of each joint's range (clamped to the limits). Depth is uniform in
    ``depth_range`` [m], the tilt of the approach uniform in [0, ``max_tilt``] rad. ``max_depth``
    [V] m (optional): a bound per head vertex, e.g. a fraction of the tissue over the skull; the
    depth is then uniform in [min(lo, b/2), min(hi, b)] with b the target vertex's bound (one draw
    either way, so the other parameters of the stream do not change).

    ``palm_cheek`` draws again (up to :data:`PALM_ATTEMPTS` times, from the same generator) until
    the placed palm's deepest point at the press frame lies on the target cheek: a flat palm set
    on a lateral cheek reaches the ear, the scalp or the brow before the cheek (about half of the
    draws without this), and such an event presses skin that is not the cheek it names. A filmed
    ``chin_rest`` (``camera_position`` given) draws again until it presses the chin first. Where
    no draw does, the first one is returned with a warning."""
    from ..errors import UserError

    if kind not in SCENARIO_KINDS:
        raise UserError(f"kind: unknown scenario {kind!r}; known: {', '.join(SCENARIO_KINDS)}")
    seed = int(rng) if isinstance(rng, (int, np.integer)) else int(rng.integers(0, 2**31 - 1))
    g = np.random.default_rng(seed)
    surf = _surface(head)
    if region is not None and region not in surf.regions:
        raise UserError(f"region: the head has no region {region!r}; known: {sorted(surf.regions)}")
    options = [region] if region is not None else [r for r in _KIND_REGIONS[kind] if r in surf.regions and len(surf.regions[r])]
    if not options:
        raise UserError(f"{kind}: the head has none of the regions {list(_KIND_REGIONS[kind])}")
    first = None
    # redrawn until the hand presses its target first: every palm on the cheek, and a filmed chin
    # rest (turned toward the camera, its thumb reaches the nose or its palm the cheek first in
    # about half of the draws; the prior's unfilmed chin rests keep their draws, from which the
    # shipped priors were built)
    checked = kind == "palm_cheek" or (kind == "chin_rest" and camera_position is not None)
    for _ in range(PALM_ATTEMPTS if checked else 1):
        params = _draw_event(kind, surf, hand, g, options, region is not None, seed, depth_range=depth_range, max_depth=max_depth,
                             max_tilt=max_tilt,
                             pose_jitter=pose_jitter, slide_range=slide_range, approach_frames=approach_frames,
                             hold_frames=hold_frames, slide_frames=slide_frames)
        if camera_position is not None:
            params.view = [float(x) for x in _unit(np.asarray(camera_position, dtype=np.float64) - surf.vertices[params.target_vertex])]
        if not checked or presses_target(params, surf, hand):
            return params
        if first is None:
            first = params
    warnings.warn(f"{kind} (seed {seed}): no hand of {PALM_ATTEMPTS} draws pressed the target {first.region} first; "
                  "keeping the first draw", stacklevel=2)
    return first


PALM_ATTEMPTS = 32  # draws of a checked event (palm_cheek, filmed chin_rest) before sample_scenario keeps the first one


def _draw_event(kind, surf, hand, g, options, named, seed, *, depth_range, max_tilt, pose_jitter, slide_range, approach_frames,
                hold_frames, slide_frames, max_depth=None) -> ScenarioParams:
    """One draw of an event's parameters from ``g`` (the region among ``options``, or the named one)."""
    # a named region is not drawn (and draws nothing from g): the streams of earlier versions hold
    region = options[0] if named else options[int(g.integers(len(options)))]
    cand = _candidates(kind, surf, region, surf.normals)
    target = int(cand[g.integers(len(cand))])
    pose = _base_pose(kind, hand)
    lo, hi = hand.pose_lower.double().numpy(), hand.pose_upper.double().numpy()
    noise = g.uniform(-1.0, 1.0, pose.shape) * pose_jitter * (hi - lo)
    noise[:3] = 0.0
    pose = np.clip(pose + noise, lo, hi)
    pose[:3] = 0.0
    roll_range = {"index_poke": 0.6, "two_finger_press": 0.4}.get(kind, 0.25)
    slide = kind == "jaw_slide"
    lo_depth, hi_depth = depth_range
    if max_depth is not None:
        bound = float(np.asarray(max_depth)[target])
        lo_depth, hi_depth = min(lo_depth, 0.5 * bound), min(hi_depth, bound)
    return ScenarioParams(
        kind=kind,
        region=region,
        target_vertex=target,
        depth=float(g.uniform(lo_depth, hi_depth)),
        gap=float(g.uniform(0.003, 0.006)),
        tilt=float(g.uniform(0.0, max_tilt)),
        tilt_azimuth=float(g.uniform(-np.pi, np.pi)),
        roll=float(g.uniform(-roll_range, roll_range)),
        pose=[float(x) for x in pose],
        slide_length=float(g.uniform(*slide_range)) if slide else 0.0,
        slide_sign=float(g.choice([-1.0, 1.0])) if slide else 1.0,
        approach_frames=int(approach_frames),
        slide_frames=int(slide_frames) if slide else 0,
        hold_frames=int(hold_frames),
        seed=seed,
    )


def pressed_vertex(params: ScenarioParams, head, hand) -> int:
    """The head vertex the event presses deepest at its press frame
    (:func:`warpavatar.prior.chart.contact_points` of the placed hand on the rest head)."""
    from .chart import contact_points

    surf = _surface(head)
    frames = scenario_hand_frames_many([params], surf, hand)[0]
    vertex, _ = contact_points(surf.vertices, surf.faces, frames[params.press_frame][None])
    return int(vertex[0])


def presses_target(params: ScenarioParams, head, hand) -> bool:
    """Whether :func:`pressed_vertex` lies in the event's target region and in no ear region
    (ears overlap the cheeks at their edges). An event that cannot be placed does not."""
    surf = _surface(head)
    try:
        v = pressed_vertex(params, surf, hand)
    except ValueError:
        return False
    in_ear = any(v in set(np.asarray(ids).tolist()) for name, ids in surf.regions.items() if name.startswith("ear"))
    return v in set(np.asarray(surf.regions[params.region]).tolist()) and not in_ear


# -- trajectories ----------------------------------------------------------------------------

_SCAN_OFFSETS = 77  # coarse scan samples over [lo, hi] (2.5 mm apart for the default range)
_BISECTION_STEPS = 14  # (b − a) = 2.5 mm / 2¹⁴ ≈ 0.15 µm, far below the simulator's resolution
_QUERY_POINTS = 1 << 22  # query points per mesh_sdf launch: bounds its buffers (~60 B a point)
_FULL_RADIUS = 1.0  # search radius [m] of an unrestricted penetration query
_RADIUS_MARGIN = 0.005  # slack [m] on the restricted search radius of the depth search
# slack [m] on the Lipschitz bounds of the depth search: far above the float32 rounding of the
# points and distances (~1e-8 m at head scale), far below anything the search resolves
_LIPSCHITZ_SLACK = 1.0e-6


def _signed_distance(points: torch.Tensor, V_t, faces, meshes, max_distance: float) -> torch.Tensor:
    """Signed distance [m] [S, N] float64 (negative inside) of points [S, N, 3] (any float dtype,
    on the meshes' device) to the head held by ``meshes``, in launches of at most
    ``_QUERY_POINTS`` points."""
    from ..ops.mesh_sdf import mesh_sdf

    per = max(1, _QUERY_POINTS // max(1, int(points.shape[1])))
    out = []
    with torch.no_grad():
        for c in range(0, int(points.shape[0]), per):
            sdf = mesh_sdf(points[c : c + per].to(torch.float32), V_t, faces, meshes=meshes, max_distance=max_distance).sdf
            out.append(sdf.double())
    return torch.cat(out) if out else torch.zeros((0, int(points.shape[1])), dtype=torch.float64, device=points.device)


def _penetration(points: torch.Tensor, V_t, faces, meshes, max_distance: float) -> torch.Tensor:
    """Deepest penetration [m] (max over points of −sdf) of each point set [S, N, 3]: [S] float64."""
    return -_signed_distance(points, V_t, faces, meshes, max_distance).min(dim=1).values


def hand_penetration_depth(hand_points, head_vertices, head_faces, *, meshes=None) -> np.ndarray:
    """Deepest penetration [m] of points into the (rest) head, per frame: max over points of
    −signed distance (negative: the points are that far outside). ``hand_points`` [K, N, 3]."""
    from ..ops.mesh_sdf import MeshSequence

    pts = torch.as_tensor(np.asarray(hand_points), dtype=torch.float32)
    if pts.ndim == 2:
        pts = pts[None]
    # pass tensors through unchanged so a given MeshSequence recognises them and skips the refit
    verts = head_vertices if torch.is_tensor(head_vertices) else torch.as_tensor(np.asarray(head_vertices), dtype=torch.float32)
    faces = head_faces if torch.is_tensor(head_faces) else torch.as_tensor(np.asarray(head_faces), dtype=torch.int64)
    if meshes is None:
        meshes = MeshSequence(verts, faces)
    return _penetration(pts.to(meshes.device), verts, faces, meshes, _FULL_RADIUS).cpu().numpy()


def tissue_depth_ratio(hand_points, head, thickness, *, device="cpu") -> np.ndarray:
    """How deep the hand presses relative to the tissue under it, per frame: the max over hand
    points inside the rest head of (penetration / tissue thickness at the nearest head vertex).
    ``hand_points`` [K, N, 3] (every event's frames together, for one query), ``head`` a
    :class:`HeadSurface` (or a head model), ``thickness`` [V] m. A palm set on the cheek also
    reaches the nose, a second finger other skin than the first: the target's tissue alone does
    not say whether a press is possible."""
    surf = _surface(head)
    verts, faces, meshes = surf.head_mesh(device)
    pts = torch.as_tensor(np.asarray(hand_points), dtype=torch.float32, device=meshes.device)
    if pts.ndim == 2:
        pts = pts[None]
    depth = -_signed_distance(pts, verts, faces, meshes, _FULL_RADIUS)  # [K, N], > 0 inside
    t = torch.as_tensor(np.asarray(thickness), dtype=torch.float64, device=meshes.device)
    out = np.zeros(len(pts))
    inside = depth > 0
    frame, point = torch.nonzero(inside, as_tuple=True)
    if len(frame):
        # nearest head vertex of each inside point (brute force over the few inside points)
        nearest = torch.cat([torch.cdist(pts[frame[c : c + 4096], point[c : c + 4096]].double(), verts.double()).argmin(1)
                             for c in range(0, len(frame), 4096)])
        ratio = depth[frame, point] / t[nearest]
        best = torch.zeros(len(pts), dtype=torch.float64, device=meshes.device).scatter_reduce(0, frame, ratio, reduce="amax")
        out = best.cpu().numpy()
    return out


def _depth_search(points, directions, job_set, job_depth, V_t, faces, meshes, *, lo, hi, job_names=None, closed=None) -> np.ndarray:
    """Offsets s [J] [m] such that point set ``job_set[j]`` moved by s·direction penetrates the
    head by ``job_depth[j]`` [m]: the first crossing from outside of a scan of ``_SCAN_OFFSETS``
    samples over [lo, hi], then ``_BISECTION_STEPS`` bisection steps, all jobs together (each scan
    round and each bisection step is one mesh query).

    points [S, N, 3] and directions [S, 3]: float64 tensors on the meshes' device; job_set [J]
    long, job_depth [J] float64 (jobs of one set share its scan). ``job_names[j]`` prefixes job
    j's error message (an unplaceable job raises ValueError). ``closed``: whether the head is a
    closed surface (default: checked from ``faces``).

    On an open head every scan sample is queried in one launch and every query searches the
    full radius. On a closed head the signed distance is 1-Lipschitz, so a point moves its
    penetration by at most ``reach`` (the sample step times the direction's length) per sample,
    and the same crossings and bisection decisions come from far fewer and cheaper queries:

    * scan: a sample at penetration p rules out the next ⌈(depth − p)/reach⌉ − 1 samples, so
      each round queries every set's next sample that could reach its shallowest uncrossed depth;
    * radius: a point farther than r from the skin reads "r outside", which decides "penetration
      ≥ depth" exactly for −r < depth unless some point is deeper than r. Before a job's first
      crossing the previous sample is shallower than its depth, so no point is deeper than
      depth + reach < r at any queried sample or bisection midpoint; only sample 0, having no
      predecessor, is queried at the full radius;
    * bisection: a point whose penetration at the bracket's outer end plus reach stays below the
      depth cannot decide any midpoint's comparison and is dropped.
    """
    dev = points.device
    S, N, J = int(points.shape[0]), int(points.shape[1]), int(job_set.shape[0])
    K = _SCAN_OFFSETS
    from ..ops.mesh_sdf import is_closed_surface

    closed = is_closed_surface(faces) if closed is None else bool(closed)
    ss = torch.as_tensor(np.linspace(lo, hi, K), dtype=torch.float64, device=dev)
    reach = (float(ss[1] - ss[0]) * directions.norm(dim=1)).clamp(min=1e-12)  # [S]
    radius = _FULL_RADIUS
    if closed:
        bound = torch.maximum(-job_depth, job_depth + reach[job_set]).max()
        radius = min(_FULL_RADIUS, float(bound) + _RADIUS_MARGIN)
    window = 1 if closed else K  # samples per set per scan round
    steps = torch.arange(window, device=dev)

    # 1. scan: crossing[j] = first sample at or beyond job j's depth (−1: none so far)
    crossing = torch.full((J,), -1, dtype=torch.int64, device=dev)
    next_sample = torch.zeros(S, dtype=torch.int64, device=dev)
    row_of = torch.empty(S, dtype=torch.int64, device=dev)
    uncrossed = torch.ones(J, dtype=torch.bool, device=dev)
    first_round = True
    while True:
        need = torch.full((S,), float("inf"), dtype=torch.float64, device=dev)  # shallowest uncrossed depth
        need.scatter_reduce_(0, job_set[uncrossed], job_depth[uncrossed], "amin")
        active = torch.nonzero(torch.isfinite(need) & (next_sample < K)).flatten()
        if active.numel() == 0:
            break
        A = int(active.numel())
        row_of[active] = torch.arange(A, device=dev)
        idx = next_sample[active, None] + steps  # [A, window]
        valid = idx < K
        offsets = ss[idx.clamp(max=K - 1)]
        per = max(1, _QUERY_POINTS // (window * N))  # sets per launch
        pen = torch.cat([
            _penetration(
                (points[active[c : c + per], None] + offsets[c : c + per, :, None, None] * directions[active[c : c + per], None, None]).reshape(-1, N, 3),
                V_t, faces, meshes, _FULL_RADIUS if first_round else radius,
            ).view(-1, window)
            for c in range(0, A, per)
        ])
        pen = torch.where(valid, pen, torch.full_like(pen, -float("inf")))
        first_round = False
        in_round = torch.zeros(S, dtype=torch.bool, device=dev)
        in_round[active] = True
        jobs = torch.nonzero(uncrossed & in_round[job_set]).flatten()
        rows = row_of[job_set[jobs]]
        hit = pen[rows] >= job_depth[jobs, None]  # [Ja, window]
        has = hit.any(dim=1)
        first_hit = torch.argmax(hit.to(torch.int32), dim=1)
        crossing[jobs[has]] = idx[rows[has], first_hit[has]]
        uncrossed[jobs[has]] = False
        jump = torch.ones(A, dtype=torch.int64, device=dev)
        if closed:
            need.fill_(float("inf"))
            need.scatter_reduce_(0, job_set[uncrossed], job_depth[uncrossed], "amin")
            gain = (need[active] - pen[:, -1] - _LIPSCHITZ_SLACK) / reach[active]
            jump = torch.ceil(gain.clamp(min=1.0, max=float(K))).to(torch.int64)
        next_sample[active] = idx[:, -1] + jump
    bad = torch.nonzero(crossing <= 0).flatten()
    if bad.numel():
        j = int(bad[0])
        s = int(job_set[j])
        full = _penetration(points[s][None] + ss[:, None, None] * directions[s], V_t, faces, meshes, _FULL_RADIUS)
        name = "" if job_names is None else job_names[j]
        raise ValueError(
            f"{name}could not place the hand at depth {float(job_depth[j]) * 1000:.2f} mm "
            f"(scan depths {float(full.min()) * 1000:.1f}..{float(full.max()) * 1000:.1f} mm)"
        )

    # 2. bisection of [a, b] = the samples around the crossing, all jobs per query
    a, b = ss[crossing - 1], ss[crossing]
    P, D = points[job_set], directions[job_set][:, None]
    if closed:
        outer = -_signed_distance(P + a[:, None, None] * D, V_t, faces, meshes, radius)  # [J, N]
        keep = outer + reach[job_set, None] >= job_depth[:, None] - _LIPSCHITZ_SLACK
        count = keep.sum(dim=1)  # >= 1: the deepest point at b is kept
        order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, : int(count.max())]
        # pad with a kept point of the same set: a duplicate leaves the max unchanged
        order = torch.where(torch.arange(order.shape[1], device=dev) < count[:, None], order, order[:, :1])
        P = torch.gather(P, 1, order[..., None].expand(-1, -1, 3))
    for _ in range(_BISECTION_STEPS):
        m = 0.5 * (a + b)
        inside = _penetration(P + m[:, None, None] * D, V_t, faces, meshes, radius) >= job_depth
        b = torch.where(inside, m, b)
        a = torch.where(inside, a, m)
    return (0.5 * (a + b)).cpu().numpy()


def _head_tensors(head_vertices, head_faces, meshes):
    """(vertices, faces) as tensors on the meshes' device (the given tensors when they already
    are: a MeshSequence recognises the very tensor it holds and skips the refit)."""
    dev = meshes.device
    verts = head_vertices if torch.is_tensor(head_vertices) else torch.as_tensor(np.asarray(head_vertices), dtype=torch.float32, device=dev)
    faces = head_faces if torch.is_tensor(head_faces) else torch.as_tensor(np.asarray(head_faces), dtype=torch.int64, device=dev)
    return verts, faces


def offsets_for_depth(points, directions, depths, head_vertices, head_faces, meshes, *, lo=-0.15, hi=0.04) -> np.ndarray:
    """Offsets s [m] such that each point set + s·direction penetrates the head by ``depths`` [m]
    (first crossing from outside: a coarse scan over [lo, hi], then bisection), for all sets at
    once: one mesh query for every scan, then one per bisection step.

    points: [E, N, 3] [m], or a list of E arrays [N_e, 3]. directions: [E, 3] (or [3] for all).
    depths: [E] (one per set) or [E, D] (D depths per set, sharing its scan). Returns [E] or
    [E, D]. ``meshes``: a :class:`~warpavatar.ops.mesh_sdf.MeshSequence` holding
    ``head_vertices``. Raises ValueError naming the set and the depth it cannot be placed at."""
    if isinstance(points, (list, tuple)):
        sets = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in points]
        if not sets or min(len(p) for p in sets) == 0:
            raise ValueError("points: expected a non-empty list of non-empty arrays [N_e, 3]")
        n = max(len(p) for p in sets)
        # pad with copies of a set's own point: the max over the set is unchanged
        points = np.stack([np.concatenate([p, np.repeat(p[:1], n - len(p), 0)]) for p in sets])
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[2] != 3 or points.shape[1] == 0:
        raise ValueError(f"points: expected shape [E, N, 3] with N >= 1, got {list(points.shape)}")
    E = points.shape[0]
    directions = np.array(np.broadcast_to(np.asarray(directions, dtype=np.float64), (E, 3)))
    depths = np.asarray(depths, dtype=np.float64)
    if depths.ndim not in (1, 2) or depths.shape[0] != E:
        raise ValueError(f"depths: expected shape [{E}] or [{E}, D], got {list(depths.shape)}")
    per_set = depths.reshape(E, -1)
    dev = meshes.device
    verts, faces = _head_tensors(head_vertices, head_faces, meshes)
    job_set = np.repeat(np.arange(E), per_set.shape[1])
    out = _depth_search(
        torch.as_tensor(points, device=dev),
        torch.as_tensor(directions, device=dev),
        torch.as_tensor(job_set, device=dev),
        torch.as_tensor(per_set.reshape(-1), device=dev),
        verts, faces, meshes, lo=lo, hi=hi,
        job_names=[f"point set {e}: " for e in job_set],
    )
    return out.reshape(depths.shape)


def offset_for_depth(points, direction, depth, head_vertices, head_faces, meshes, *, lo=-0.15, hi=0.04) -> float:
    """Offset s [m] such that points [N, 3] + s·direction penetrate the head by ``depth`` [m]
    (first crossing from outside: a coarse scan over [lo, hi], then bisection). ``meshes`` is a
    :class:`~warpavatar.ops.mesh_sdf.MeshSequence` holding ``head_vertices``. One set of
    :func:`offsets_for_depth`."""
    dev = meshes.device
    verts, faces = _head_tensors(head_vertices, head_faces, meshes)
    out = _depth_search(
        torch.as_tensor(np.asarray(points, dtype=np.float64).reshape(1, -1, 3), device=dev),
        torch.as_tensor(np.asarray(direction, dtype=np.float64).reshape(1, 3), device=dev),
        torch.zeros(1, dtype=torch.int64, device=dev),
        torch.tensor([float(depth)], dtype=torch.float64, device=dev),
        verts, faces, meshes, lo=lo, hi=hi,
    )
    return float(out[0])


# per-event geometry (numpy, head frame) shared by the single and the batched entry points

_UP = np.array([0.0, 1.0, 0.0])


def _approach_direction(params: ScenarioParams, n_t) -> np.ndarray:
    """Unit approach direction (inward) at a target of smoothed normal ``n_t``, tilted."""
    base_dir = -n_t
    if params.kind == "chin_rest":  # mostly upward; filmed, from in front so the back of the hand faces the camera
        base_dir = _unit(0.3 * -n_t + _UP - (_CHIN_REST_VIEW_TILT * _horizontal(params.view) if params.view is not None else 0.0))
    tangent = _frame(base_dir, _UP)
    axis = np.cos(params.tilt_azimuth) * tangent[:, 1] + np.sin(params.tilt_azimuth) * tangent[:, 2]
    return _rodrigues(axis, params.tilt) @ base_dir


# how far a filmed chin rest's approach leans away from the camera (per unit of the upward part):
# the back of the hand then faces the camera at ~35 deg instead of edge-on. Measured (synth
# scene framing, seeds 1-3, 18 frames): MediaPipe found the hand in 17 at 1.6, 10 at 0.8
_CHIN_REST_VIEW_TILT = 1.6


def _horizontal(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return _unit(v - (v @ _UP) * _UP)


def _scene_secondary(kind: str, hand, p_t, view=None) -> np.ndarray:
    """The head-frame direction the hand's secondary axis turns toward."""
    if kind in ("index_poke", "two_finger_press") and view is not None:
        return np.asarray(view, dtype=np.float64)  # filmed pokes and presses: the back of the hand toward the camera
    if kind in ("index_poke", "two_finger_press", "palm_cheek"):
        return _UP  # pokes and presses: the back of the hand up; palm_cheek: fingers up the face
    if kind == "chin_rest":  # fingers across, wrist on the hand's side
        return np.array([1.0 if getattr(hand, "side", "right") == "right" else -1.0, 0.0, 0.0])
    return np.array([0.0, -0.11, 0.08]) - p_t  # jaw_slide: fingers along the jaw line, toward the chin


def _slide_tangent(params: ScenarioParams, p_t, n_t) -> np.ndarray:
    """Unit slide direction along the jaw line: toward the ear (or back toward the chin)."""
    ear = np.array([np.sign(p_t[0]) * 0.07, -0.01, -0.01])
    t = ear - p_t
    return _unit(t - (t @ n_t) * n_t) * params.slide_sign


def _place_event(params: ScenarioParams, surf: HeadSurface, normals, hand, verts, joints):
    """(hand vertices with the contact point on the target vertex [Vh, 3], approach direction [3],
    rotation [3, 3], slid copies [slide_frames, Vh, 3]) of one event; ``verts``/``joints`` the
    posed hand in its own frame."""
    p_t = surf.vertices[params.target_vertex]
    n_t = normals[params.target_vertex]
    d = _approach_direction(params, n_t)
    # hand orientation: hand direction a_h → d, hand secondary → scene secondary, then the roll
    c_h, a_h, s_h = _contact_geometry(params.kind, hand, verts, joints)
    R = _rodrigues(d, params.roll) @ _frame(d, _scene_secondary(params.kind, hand, p_t, params.view)) @ _frame(a_h, s_h).T
    placed = (verts - c_h) @ R.T + p_t
    slid = np.zeros((0,) + placed.shape)
    if params.slide_frames:
        t = _slide_tangent(params, p_t, n_t)
        slid = np.stack([placed + (params.slide_length * k / params.slide_frames) * t for k in range(1, params.slide_frames + 1)])
    return placed, d, R, slid


def _event_frames(params: ScenarioParams, placed, d, slid, s_hover, s_press, s_slide):
    """Frames [frames, Vh, 3] float32 and per-frame offsets of one event from its searched offsets."""
    frames, offsets = [], []
    for k in range(params.approach_frames + 1):
        s = s_hover + (s_press - s_hover) * k / max(params.approach_frames, 1)
        frames.append(placed + s * d)
        offsets.append(s)
    for shifted, s in zip(slid, s_slide):
        frames.append(shifted + s * d)
        offsets.append(s)
    for _ in range(params.hold_frames):
        frames.append(frames[-1].copy())
        offsets.append(offsets[-1])
    return np.stack(frames).astype(np.float32), np.array(offsets)


def scenario_hand_frames_many(params_list, head, hand, head_vertices=None, *, device="cpu", return_info: bool = False):
    """Hand vertices [frames_e, Vh, 3] (head frame, metres) of each event in ``params_list``: the
    frames of :func:`scenario_hand_frames` for every event, computed together (the head's normals
    and BVH once, one batched hand forward, one mesh query for all coarse scans, then one per
    bisection step). Returns a list (and with ``return_info`` a list of info dicts as well).
    Raises ValueError naming the event and the depth when an event cannot be placed."""
    params_list = list(params_list)
    if not params_list:
        return ([], []) if return_info else []
    surf = _surface(head, head_vertices)
    normals = surf.normals
    verts, joints = _hand_vertices(hand, np.stack([np.asarray(p.pose, dtype=np.float64) for p in params_list]))
    placements = [_place_event(p, surf, normals, hand, v, j) for p, v, j in zip(params_list, verts, joints)]
    # point sets: each event's placed hand (hover and press search it), then its slid copies
    sets, dirs, job_set, job_depth, names = [], [], [], [], []
    for i, (p, (placed, d, _, slid)) in enumerate(zip(params_list, placements)):
        base = len(sets)
        sets.append(placed)
        dirs.append(d)
        job_set += [base, base]
        job_depth += [-p.gap, p.depth]
        names += [f"event {i} ({p.kind}, hover): ", f"event {i} ({p.kind}, press): "]
        for k, shifted in enumerate(slid, 1):
            job_set.append(len(sets))
            job_depth.append(p.depth)
            names.append(f"event {i} ({p.kind}, slide frame {k}): ")
            sets.append(shifted)
            dirs.append(d)
    V_t, faces, meshes = surf.head_mesh(device)
    offsets = _depth_search(
        torch.as_tensor(np.stack(sets), device=device),
        torch.as_tensor(np.stack(dirs), device=device),
        torch.as_tensor(job_set, dtype=torch.int64, device=device),
        torch.as_tensor(job_depth, dtype=torch.float64, device=device),
        V_t, faces, meshes, lo=-0.15, hi=0.04, job_names=names, closed=surf.closed,
    )
    out, infos, j = [], [], 0
    for p, (placed, d, R, slid) in zip(params_list, placements):
        n = 2 + len(slid)
        frames, offs = _event_frames(p, placed, d, slid, offsets[j], offsets[j + 1], offsets[j + 2 : j + n])
        j += n
        out.append(frames)
        infos.append({"direction": d, "rotation": R, "offsets": offs})
    return (out, infos) if return_info else out


def scenario_hand_frames(params: ScenarioParams, head, hand, head_vertices=None, *, return_info: bool = False, device="cpu"):
    """Hand vertices [frames, Vh, 3] (head frame, metres) of the event ``params``.

    ``head_vertices`` [V, 3]: the rest head the depth is measured against (default: the head's
    template). Frame 0 hovers ``gap`` outside, frame ``press_frame`` penetrates the rest head by
    ``depth``; jaw_slide then slides ``slide_length`` along the jaw line at the same depth; the last
    ``hold_frames`` repeat the final pose. With ``return_info`` also a dict (approach direction,
    rotation, per-frame offsets). ``device``: where the depth queries run (cuda for big batches).
    Many events: :func:`scenario_hand_frames_many` (same frames, far faster)."""
    frames, infos = scenario_hand_frames_many([params], head, hand, head_vertices, device=device, return_info=True)
    return (frames[0], infos[0]) if return_info else frames[0]


# -- which kind a contact resembles ----------------------------------------------------------

# hand part of each MANO-layout joint (MANO_JOINT_NAMES order): the wrist joint carries the palm
_PART_OF_JOINT = {0: "palm", **{j: finger for finger, joints in _FINGER_JOINTS.items() for j in joints}}
_JOINT_PART = tuple(_PART_OF_JOINT[j] for j in range(len(_PART_OF_JOINT)))
_HAND_PARTS = ("palm", "thumb", "index", "middle", "ring", "pinky")
# base joint (MCP) of each long finger, for its extension
_FINGER_BASE = {f: js[0] for f, js in _FINGER_JOINTS.items() if f != "thumb"}
_TIP_SLOT = {"index": 1, "middle": 2, "ring": 3, "pinky": 4}  # rows of fingertip_vertices (thumb first)
# a finger counts as extended when its tip-to-knuckle distance keeps this share of the rest
# hand's (the scenario poses: extended fingers ~0.99, a fist's curl 0.9 ~0.5, a flat hand ~0.98)
_EXTENDED = 0.8


def classify_contact(head, hand, hand_vertices, *, margin: float = 0.003, max_gap: float = 0.01, slide: float = 0.005) -> dict | None:
    """Which scenario kind (:data:`SCENARIO_KINDS`) a hand contact resembles, from the hand's
    shape and the part of it that touches: the key to a contact prior built from like events.

    ``head``: a :class:`HeadSurface` (or head model) in the frame the hand is given in; only its
    template's normals matter for "from below", so a posed head of the same vertex order works
    when its rotation is small. ``hand``: the hand model (MANO layout: ``lbs_weights``,
    ``j_regressor``, ``fingertip_vertices``, ``v_template``, ``faces``). ``hand_vertices`` [T, Vh, 3] m.

    In the frame where the hand reaches deepest into the head, hand vertices closer than
    ``margin`` [m] to the skin (or inside) touch, weighted by margin − signed distance; each
    belongs to the part (palm, thumb, a finger) of its strongest skinning joint. A long finger
    is extended when its tip-to-knuckle distance is ≥ 80 % of the rest hand's. Rules, in order:
    the palm carries ≥ half the touch, the skin there faces down (normal y < −0.3, under the
    chin) and the touching hand faces up more than sideways (the touch-weighted mean of its vertex
    normals, ``hand_facing``: an earlobe's underside also faces down, but a palm on the ear
    presses it sideways) → chin_rest; only the index extended and it carries ≥ half →
    index_poke; exactly two fingers extended → two_finger_press; the palm carries ≥ half →
    palm_cheek; the contact point moves more than ``slide`` [m] over the frames pressed at least
    half as deep as the deepest → jaw_slide; palm and thumb carry ≥ half → palm_cheek; otherwise
    (the fingers of a flat hand) → jaw_slide.

    Returns None when the hand stays farther than ``max_gap`` [m] outside the head in every
    frame, else {"kind", "frame", "depth_m", "shares" {part: share of the touch}, "extended"
    [finger names], "normal_y" (head normal at the contact vertex), "hand_facing" [3] (unit),
    "contact_vertex", "slide_m" (how far the contact vertex moves over those frames)}."""
    from .chart import contact_points
    from ..ops.mesh_sdf import mesh_sdf
    from ..sims.tissue import vertex_normals

    surf = _surface(head)
    hv = np.asarray(hand_vertices, dtype=np.float64)
    if hv.ndim != 3 or hv.shape[2] != 3:
        raise ValueError(f"hand_vertices: expected shape [T, Vh, 3], got {list(hv.shape)}")
    weights = hand.lbs_weights.detach().cpu().numpy()
    if weights.shape != (hv.shape[1], len(_JOINT_PART)):
        raise ValueError(f"hand: expected a MANO-layout hand of {hv.shape[1]} vertices and {len(_JOINT_PART)} joints, "
                         f"got lbs_weights {list(weights.shape)}")
    vertices, depth = contact_points(surf.vertices, surf.faces, hv)
    t = int(np.argmax(depth))
    if not float(depth[t]) > -float(max_gap):
        return None
    with torch.no_grad():
        sdf = mesh_sdf(torch.as_tensor(hv[t][None], dtype=torch.float32), torch.as_tensor(surf.vertices, dtype=torch.float32),
                       torch.as_tensor(surf.faces), max_distance=1.0).sdf[0].double().numpy()
    # the deepest frame may only come within max_gap: then the nearest vertices touch
    w = np.clip(max(float(margin), float(-depth[t]) + 1e-4) - sdf, 0.0, None)
    part = np.asarray(_JOINT_PART)[weights.argmax(axis=1)]
    shares = {p: float(w[part == p].sum() / w.sum()) for p in _HAND_PARTS}
    facing = (w[:, None] * vertex_normals(hv[t], hand.faces.detach().cpu().numpy())).sum(axis=0)
    facing = facing / max(float(np.linalg.norm(facing)), 1e-12)
    regressor = hand.j_regressor.detach().cpu().double().numpy()
    tips = hand.fingertip_vertices.detach().cpu().numpy()
    rest = hand.v_template.detach().cpu().double().numpy()
    joints, joints_rest = regressor @ hv[t], regressor @ rest

    def reach(v, j, finger):
        return np.linalg.norm(v[tips[_TIP_SLOT[finger]]] - j[_FINGER_BASE[finger]])

    extended = [f for f in _FINGER_BASE if reach(hv[t], joints, f) >= _EXTENDED * reach(rest, joints_rest, f)]
    contact = int(vertices[t])
    normal_y = float(surf.normals[contact, 1])
    # frames pressed at least half as deep as the deepest (the approach frames of a flat palm
    # reach the skin first at other points, which is no slide)
    held = depth >= 0.5 * depth[t] if depth[t] > 0 else depth >= depth[t]
    touching = surf.vertices[vertices[held]]
    slide_m = float(np.linalg.norm(touching[:, None] - touching[None], axis=2).max())
    if shares["palm"] >= 0.5 and normal_y < -0.3 and facing[1] > abs(facing[0]):
        kind = "chin_rest"
    elif extended == ["index"] and shares["index"] >= 0.5:
        kind = "index_poke"
    elif len(extended) == 2:
        kind = "two_finger_press"
    elif shares["palm"] >= 0.5:
        kind = "palm_cheek"
    elif slide_m > float(slide):
        kind = "jaw_slide"
    elif shares["palm"] + shares["thumb"] >= 0.5:
        kind = "palm_cheek"
    else:
        kind = "jaw_slide"
    return {"kind": kind, "frame": t, "depth_m": float(depth[t]), "shares": shares, "extended": extended,
            "normal_y": normal_y, "hand_facing": facing.tolist(), "contact_vertex": contact, "slide_m": slide_m}
