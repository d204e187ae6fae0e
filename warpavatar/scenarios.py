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

from dataclasses import asdict, dataclass, field

import numpy as np
import torch

__all__ = [
    "SCENARIO_KINDS",
    "ScenarioParams",
    "HeadSurface",
    "sample_scenario",
    "scenario_hand_frames",
    "hand_penetration_depth",
]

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
    after the press. seed: the draw's seed (for the metadata).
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
    from .models.procedural_hand import fist_pose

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


def _hand_vertices(hand, pose) -> tuple[np.ndarray, np.ndarray]:
    with torch.no_grad():
        out = hand(pose=torch.as_tensor(np.asarray(pose), dtype=torch.float32)[None], skinning="torch")
    return out.vertices[0].double().numpy(), out.joints[0].double().numpy()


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
) -> ScenarioParams:
    """Draw a random event of ``kind`` on ``head`` (a head ParametricModel or :class:`HeadSurface`).

    ``rng``: a ``numpy.random.Generator`` or an int seed. ``pose_jitter``: uniform noise on the
    finger pose, as a fraction of each joint's range (clamped to the limits). Depth is uniform in
    ``depth_range`` [m], the tilt of the approach uniform in [0, ``max_tilt``] rad."""
    from .errors import UserError

    if kind not in SCENARIO_KINDS:
        raise UserError(f"kind: unknown scenario {kind!r}; known: {', '.join(SCENARIO_KINDS)}")
    seed = int(rng) if isinstance(rng, (int, np.integer)) else int(rng.integers(0, 2**31 - 1))
    g = np.random.default_rng(seed)
    surf = _surface(head)
    if region is None:
        options = [r for r in _KIND_REGIONS[kind] if r in surf.regions and len(surf.regions[r])]
        if not options:
            raise UserError(f"{kind}: the head has none of the regions {list(_KIND_REGIONS[kind])}")
        region = options[int(g.integers(len(options)))]
    elif region not in surf.regions:
        raise UserError(f"region: the head has no region {region!r}; known: {sorted(surf.regions)}")
    from .sims.head_tissue import smoothed_vertex_normals

    normals = smoothed_vertex_normals(surf.vertices, surf.faces)
    cand = _candidates(kind, surf, region, normals)
    target = int(cand[g.integers(len(cand))])
    pose = _base_pose(kind, hand)
    lo, hi = hand.pose_lower.double().numpy(), hand.pose_upper.double().numpy()
    noise = g.uniform(-1.0, 1.0, pose.shape) * pose_jitter * (hi - lo)
    noise[:3] = 0.0
    pose = np.clip(pose + noise, lo, hi)
    pose[:3] = 0.0
    roll_range = {"index_poke": 0.6, "two_finger_press": 0.4}.get(kind, 0.25)
    slide = kind == "jaw_slide"
    return ScenarioParams(
        kind=kind,
        region=region,
        target_vertex=target,
        depth=float(g.uniform(*depth_range)),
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


# -- trajectories ----------------------------------------------------------------------------


def hand_penetration_depth(hand_points, head_vertices, head_faces, *, meshes=None) -> np.ndarray:
    """Deepest penetration [m] of points into the (rest) head, per frame: max over points of
    −signed distance (negative: the points are that far outside). ``hand_points`` [K, N, 3]."""
    from .ops.mesh_sdf import mesh_sdf

    pts = torch.as_tensor(np.asarray(hand_points), dtype=torch.float32)
    if pts.ndim == 2:
        pts = pts[None]
    if meshes is not None:
        pts = pts.to(meshes.device)
    # pass tensors through unchanged so a given MeshSequence recognises them and skips the refit
    verts = head_vertices if torch.is_tensor(head_vertices) else torch.as_tensor(np.asarray(head_vertices), dtype=torch.float32)
    faces = head_faces if torch.is_tensor(head_faces) else torch.as_tensor(np.asarray(head_faces), dtype=torch.int64)
    with torch.no_grad():
        sdf = mesh_sdf(pts, verts, faces, meshes=meshes, max_distance=1.0).sdf
    return (-sdf.min(dim=1).values).double().cpu().numpy()


def offset_for_depth(points, direction, depth, head_vertices, head_faces, meshes, *, lo=-0.15, hi=0.04):
    """Offset s [m] such that points [N, 3] + s·direction penetrate the head by ``depth`` [m]
    (first crossing from outside: a coarse scan over [lo, hi], then bisection). ``meshes`` is a
    :class:`~warpavatar.ops.mesh_sdf.MeshSequence` holding ``head_vertices``."""
    ss = np.linspace(lo, hi, 77)  # 2.5 mm apart
    d = hand_penetration_depth(points[None] + ss[:, None, None] * direction, head_vertices, head_faces, meshes=meshes)
    above = np.nonzero(d >= depth)[0]
    if len(above) == 0 or above[0] == 0:
        raise ValueError(f"could not place the hand at depth {depth * 1000:.2f} mm (scan depths {d.min() * 1000:.1f}..{d.max() * 1000:.1f} mm)")
    a, b = ss[above[0] - 1], ss[above[0]]
    for _ in range(14):  # (b − a) = 2.5 mm / 2¹⁴ ≈ 0.15 µm, far below the simulator's resolution
        m = 0.5 * (a + b)
        if hand_penetration_depth(points + m * direction, head_vertices, head_faces, meshes=meshes)[0] >= depth:
            b = m
        else:
            a = m
    return 0.5 * (a + b)


def scenario_hand_frames(params: ScenarioParams, head, hand, head_vertices=None, *, return_info: bool = False, device="cpu"):
    """Hand vertices [frames, Vh, 3] (head frame, metres) of the event ``params``.

    ``head_vertices`` [V, 3]: the rest head the depth is measured against (default: the head's
    template). Frame 0 hovers ``gap`` outside, frame ``press_frame`` penetrates the rest head by
    ``depth``; jaw_slide then slides ``slide_length`` along the jaw line at the same depth; the last
    ``hold_frames`` repeat the final pose. With ``return_info`` also a dict (approach direction,
    rotation, per-frame offsets). ``device``: where the depth queries run (cuda for big batches)."""
    from .ops.mesh_sdf import MeshSequence

    surf = _surface(head, head_vertices)
    V = surf.vertices
    from .sims.head_tissue import smoothed_vertex_normals

    normals = smoothed_vertex_normals(V, surf.faces)
    p_t = V[params.target_vertex]
    n_t = normals[params.target_vertex]
    up = np.array([0.0, 1.0, 0.0])
    # 1. approach direction (inward), tilted
    if params.kind == "chin_rest":
        base_dir = _unit(0.3 * -n_t + up)  # mostly upward
    else:
        base_dir = -n_t
    tangent = _frame(base_dir, up)
    axis = np.cos(params.tilt_azimuth) * tangent[:, 1] + np.sin(params.tilt_azimuth) * tangent[:, 2]
    d = _rodrigues(axis, params.tilt) @ base_dir
    # 2. hand orientation: hand direction a_h → d, hand secondary → scene secondary
    verts, joints = _hand_vertices(hand, params.pose)
    c_h, a_h, s_h = _contact_geometry(params.kind, hand, verts, joints)
    if params.kind in ("index_poke", "two_finger_press"):
        s_w = up  # the back of the hand up
    elif params.kind == "palm_cheek":
        s_w = up  # fingers up the face
    elif params.kind == "chin_rest":
        s_w = np.array([1.0 if getattr(hand, "side", "right") == "right" else -1.0, 0.0, 0.0])  # fingers across, wrist on the hand's side
    else:  # jaw_slide: fingers along the jaw line, toward the chin
        s_w = np.array([0.0, -0.11, 0.08]) - p_t
    R = _rodrigues(d, params.roll) @ _frame(d, s_w) @ _frame(a_h, s_h).T
    placed = (verts - c_h) @ R.T + p_t  # contact point on the target vertex
    faces = torch.as_tensor(surf.faces, dtype=torch.int64, device=device)
    V_t = torch.as_tensor(V, dtype=torch.float32, device=device)  # one tensor for the BVH and every query: no refits
    meshes = MeshSequence(V_t, faces)
    s_hover = offset_for_depth(placed, d, -params.gap, V_t, faces, meshes)
    s_press = offset_for_depth(placed, d, params.depth, V_t, faces, meshes)
    frames, offsets = [], []
    for k in range(params.approach_frames + 1):
        s = s_hover + (s_press - s_hover) * k / max(params.approach_frames, 1)
        frames.append(placed + s * d)
        offsets.append(s)
    if params.slide_frames:
        # slide along the jaw line: the tangent toward the ear (or back toward the chin)
        ear = np.array([np.sign(p_t[0]) * 0.07, -0.01, -0.01])
        t = ear - p_t
        t = _unit(t - (t @ n_t) * n_t) * params.slide_sign
        for k in range(1, params.slide_frames + 1):
            shifted = placed + (params.slide_length * k / params.slide_frames) * t
            s = offset_for_depth(shifted, d, params.depth, V_t, faces, meshes)
            frames.append(shifted + s * d)
            offsets.append(s)
    for _ in range(params.hold_frames):
        frames.append(frames[-1].copy())
        offsets.append(offsets[-1])
    out = np.stack(frames).astype(np.float32)
    if return_info:
        return out, {"direction": d, "rotation": R, "offsets": np.array(offsets)}
    return out
