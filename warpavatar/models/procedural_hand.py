"""The procedural default hand: a MANO-layout skinned hand mesh built from a few measurements.

Real MANO files are licensed; this model runs without them and has MANO's layout, so code written
against it works unchanged with a real MANO model:

* 16 joints in MANO order: 0 wrist, 1-3 index, 4-6 middle, 7-9 pinky, 10-12 ring, 13-15 thumb
  (each chain's first joint is parented to the wrist); pose = 48 axis-angle values (global 3 +
  articulation 45), expressed, as in MANO, in the (world-aligned) rest frame of each joint.
* Frame: metres, wrist joint at the origin, fingers along +x in the rest (flat) pose, palm facing
  -y (dorsal side +y). With x forward and y up, +z is to the right (x cross y = z), so a right
  hand lying palm-down has its thumb on the -z side and a left hand on +z: the two sides are
  mirror images z -> -z. Wrist to middle fingertip ~0.187 m, palm ~0.085 m wide.

How the mesh is built (deterministic, no random numbers, ~1000 vertices): a structured quad mesh
in the spirit of box modelling, so it is watertight and 2-manifold by construction.

1. The palm is a tube of rings (rounded-rectangle cross-sections, 36 vertices each) running from
   a flat cap at the wrist to the knuckle grid: a 4 x 16 vertex grid across the distal end.
2. The knuckle grid holds four 3 x 3-quad "ports" (one per finger) separated by one-quad webs;
   the palm's radial side holds a fifth port for the thumb. Each port's 12 boundary vertices
   are the first ring of a finger tube; the tube's rings follow the finger's bones, tapering to a
   hemispherical tip closed by a single pole vertex: the fingertip vertex.
3. Quads are split into triangles and a few Taubin (shrink-free Laplacian) steps smooth the joins.

Shape space: each blend shape is the difference between the mesh built with one measurement
changed (hand size, palm length/width/thickness, finger thickness, each finger's length, finger
spread) and the canonical mesh, so one unit of a coefficient is one stated change (e.g. +5 %).
Skinning weights follow the construction: a vertex of a finger tube belongs to the bone at its
arc length, blended with smoothsteps across each joint; palm vertices blend into the nearest
finger's proximal bone near the knuckles and into the thumb metacarpal near the thenar.

Pose correctives (posedirs) are zero: MANO's are learned from scans of real hands and this model
has no such data; the blended weights keep plain LBS free of collapse over the joint limits
(the tests check self-intersection over random poses), which is what the pipeline needs from a
hand: a plausible closed surface for occupancy, contact and landmarks.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .base import ParametricModel
from .mano import MANO_JOINT_NAMES, hand_keypoints  # one joint order and keypoint assembly for both hands

__all__ = [
    "HandModel",
    "build_procedural_hand",
    "sample_hand_pose",
    "MANO_JOINT_NAMES",
    "OPENPOSE_HAND_JOINTS",
    "SHAPE_COMPONENTS",
    "fist_pose",
    "extended_pose",
    "vertex_normals",
    "buried_vertex_fraction",
]

MANO_PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]

# The mesh is constructed as the LEFT hand (thumb on +z); the right hand is its mirror image.
# fingers in port order across the knuckles, radial (+z, next to the thumb) to ulnar (-z)
_FINGERS = ("index", "middle", "ring", "pinky")
_CHAINS = {"index": (1, 2, 3), "middle": (4, 5, 6), "pinky": (7, 8, 9), "ring": (10, 11, 12), "thumb": (13, 14, 15)}
_TIP_ORDER = ("thumb", "index", "middle", "ring", "pinky")  # fingertip_vertices order

# OpenPose hand order: wrist, then thumb, index, middle, ring, pinky, each base -> tip. Entries
# are MANO joint ids, or ("tip", finger) for the fingertip vertex.
OPENPOSE_HAND_JOINTS = [0] + [
    item for f in _TIP_ORDER for item in (*_CHAINS[f], ("tip", f))
]

SHAPE_COMPONENTS = [
    "size +5%",
    "finger length +5%",
    "palm length +5%",
    "palm width +5%",
    "finger thickness +8%",
    "thumb length +6%",
    "index length +6%",
    "middle length +6%",
    "ring length +6%",
    "pinky length +6%",
    "palm thickness +10%",
    "finger spread +3 deg",
]
_SHAPE_FACTORS = [
    ("size", 1.05),
    ("finger_len", 1.05),
    ("palm_len", 1.05),
    ("palm_width", 1.05),
    ("thickness", 1.08),
    ("len_thumb", 1.06),
    ("len_index", 1.06),
    ("len_middle", 1.06),
    ("len_ring", 1.06),
    ("len_pinky", 1.06),
    ("palm_thick", 1.10),
    ("spread_deg", 3.0),
]

# ---- canonical measurements of the constructed (left) hand (m, degrees) --------------------
_MCP = {  # knuckle (MCP joint) centres
    "index": (0.090, 0.0, 0.0295),
    "middle": (0.094, 0.0, 0.0098),
    "ring": (0.089, 0.0, -0.0098),
    "pinky": (0.080, 0.0, -0.0280),
}
_SPLAY_DEG = {"index": 5.0, "middle": 0.0, "ring": -4.0, "pinky": -9.0}  # rest direction in x-z
_SPREAD_SIGN = {"index": 1.0, "middle": 0.0, "ring": -0.7, "pinky": -1.4}  # per unit spread
_LENGTHS = {  # proximal, middle, distal (DIP -> tip)
    "index": (0.041, 0.025, 0.021),
    "middle": (0.044, 0.027, 0.022),
    "ring": (0.042, 0.026, 0.022),
    "pinky": (0.033, 0.020, 0.019),
}
_RADII = {"index": (0.0080, 0.0066), "middle": (0.0082, 0.0068), "ring": (0.0078, 0.0064), "pinky": (0.0068, 0.0057)}
_THUMB_CMC = (0.020, -0.010, 0.030)  # inside the thenar
_THUMB_MCP = (0.050, -0.018, 0.064)
_THUMB_DIR = (0.80, -0.30, 0.45)  # direction of the phalanges
_THUMB_PHALANGES = (0.031, 0.028)  # MCP->IP, IP->tip
_THUMB_RADII = (0.0125, 0.0092, 0.0074)  # base of the tube (at the port), at the MCP, tip
_PALM_X0 = -0.012  # wrist-end cap
_PALM_MID = dict(half_width=0.0450, dorsal=0.0125, palmar=0.0165, z=0.003)
_PALM_WRIST = dict(half_width=0.031, dorsal=0.0105, palmar=0.0115, z=0.0)
_FINGER_FLATTEN = 0.88  # finger cross-section height / width

_NCOL = 16  # knuckle grid columns: 4 ports x 4 vertex columns
_NROW = 4  # knuckle grid rows: dorsal .. palmar (3 quads)
_N_PALM_RINGS = 7
_THUMB_PORT_RING = 1  # the thumb port spans palm rings 1..4
_RING = 12  # vertices per finger ring (boundary of a 3 x 3-quad port)
_PHI = np.deg2rad(45.0 - 30.0 * np.arange(_RING))  # ring angles, 0 = dorsal, 90 deg = side


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _normalize(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _port_cells(c0: int):
    """(row, column) of a finger port's 12 boundary vertices in ring-angle order."""
    return [(0, c0), (0, c0 + 1), (0, c0 + 2), (0, c0 + 3), (1, c0 + 3), (2, c0 + 3),
            (3, c0 + 3), (3, c0 + 2), (3, c0 + 1), (3, c0), (2, c0), (1, c0)]  # fmt: skip


def _palm_cycle():
    """(row, column) of a palm ring's 36 vertices: dorsal row, ulnar side, palmar row, radial side."""
    cyc = [(0, c) for c in range(_NCOL)] + [(r, _NCOL - 1) for r in (1, 2)]
    cyc += [(3, c) for c in range(_NCOL - 1, -1, -1)] + [(r, 0) for r in (2, 1)]
    return cyc


class _Builder:
    def __init__(self):
        self.pos: list[np.ndarray] = []
        self.part: list[int] = []  # -1 palm, 0..3 finger (port order), 4 thumb
        self.arc: list[float] = []  # arc length along the finger chain (tube vertices)
        self.quads: list[tuple] = []
        self.tris: list[tuple] = []

    def add(self, p, part=-1, arc=0.0) -> int:
        self.pos.append(np.asarray(p, dtype=np.float64))
        self.part.append(part)
        self.arc.append(arc)
        return len(self.pos) - 1

    def tube(self, first_ring: list[int], rings: list[list[int]]):
        """Quads between consecutive rings (each in ring-angle order), outward facing."""
        prev = first_ring
        for ring in rings:
            n = len(prev)
            for i in range(n):
                j = (i + 1) % n
                self.quads.append((prev[i], ring[i], ring[j], prev[j]))
            prev = ring


def _ring_points(center, axis, radius, height_factor, up_hint=(0.0, 1.0, 0.0)):
    up = np.asarray(up_hint, dtype=np.float64)
    up = _normalize(up - axis * (up @ axis))
    side = np.cross(axis, up)
    return center + radius * (np.cos(_PHI)[:, None] * up * height_factor + np.sin(_PHI)[:, None] * side)


def _finger_stations(lengths, r_tip):
    """Arc lengths and radius scale of a finger's rings after the port, and the pole arc length."""
    L1, L2, L3 = lengths
    L = L1 + L2 + L3
    s = [0.25 * L1, 0.55 * L1, 0.82 * L1, L1, L1 + 0.4 * L2, L1 + 0.75 * L2, L1 + L2, L1 + L2 + 0.35 * L3]
    bulge = [0.98, 0.96, 0.98, 1.03, 0.97, 0.97, 1.02, 0.99]
    centre = L - r_tip
    hemi = []
    for psi in (0.0, 35.0, 65.0):
        p = math.radians(psi)
        hemi.append((centre + r_tip * math.sin(p), math.cos(p)))
    return s, bulge, hemi, L


def _construct(f: dict):
    """Build the left-hand mesh for measurement factors ``f``; the topology never depends on ``f``."""
    b = _Builder()
    size = f["size"]
    pl, pw, pt = f["palm_len"], f["palm_width"], f["palm_thick"]

    def palm_scale(p):
        p = np.asarray(p, dtype=np.float64)
        return np.array([p[0] * pl, p[1] * pt, p[2] * pw])

    joints = np.zeros((16, 3))
    tips: dict[str, int] = {}
    station_rings: dict[str, dict[int, list[int]]] = {}  # chain joint id -> ring vertex ids

    # 1. finger ports (the knuckle grid) and finger tubes
    grid = {}
    finger_frames = {}
    for fi, name in enumerate(_FINGERS):
        mcp = palm_scale(_MCP[name])
        ang = math.radians(_SPLAY_DEG[name] + _SPREAD_SIGN[name] * f["spread_deg"])
        d = np.array([math.cos(ang), 0.0, math.sin(ang)])
        lengths = np.array(_LENGTHS[name]) * f["finger_len"] * f[f"len_{name}"]
        r0, rt = np.array(_RADII[name]) * f["thickness"]
        finger_frames[name] = (mcp, d, lengths)
        j1, j2, j3 = _CHAINS[name]
        joints[j1] = mcp
        joints[j2] = mcp + lengths[0] * d
        joints[j3] = mcp + (lengths[0] + lengths[1]) * d
        L_total = lengths.sum()

        def radius(s):
            return r0 + (rt - r0) * min(s / (L_total - rt), 1.0)

        port_pts = _ring_points(mcp, d, r0, _FINGER_FLATTEN)
        port = []
        for cell, p in zip(_port_cells(4 * fi), port_pts):
            vid = b.add(p, part=fi, arc=0.0)
            grid[cell] = vid
            port.append(vid)
        s_list, bulge, hemi, L = _finger_stations(lengths, rt)
        rings = []
        for s, k in zip(s_list, bulge):
            pts = _ring_points(mcp + s * d, d, k * radius(s), _FINGER_FLATTEN)
            rings.append([b.add(p, part=fi, arc=s) for p in pts])
        for s, k in hemi:
            pts = _ring_points(mcp + s * d, d, k * rt, 0.5 * (1.0 + _FINGER_FLATTEN) if k < 1 else _FINGER_FLATTEN)
            rings.append([b.add(p, part=fi, arc=s) for p in pts])
        b.tube(port, rings)
        pole = b.add(mcp + L * d, part=fi, arc=L)
        last = rings[-1]
        for i in range(_RING):
            b.tris.append((last[i], pole, last[(i + 1) % _RING]))
        tips[name] = pole
        station_rings[name] = {j1: port + rings[0], j2: rings[3], j3: rings[6]}

    # 2. palm rings from the wrist cap to the knuckle grid
    cycle = _palm_cycle()
    K = np.array([b.pos[grid[cell]] for cell in cycle])  # knuckle ring positions
    zc = 0.5 * (K[:, 2].max() + K[:, 2].min())
    wK = 0.5 * (K[:, 2].max() - K[:, 2].min())
    hK = np.abs(K[:, 1]).max()
    theta = np.arctan2(K[:, 1] / hK, (K[:, 2] - zc) / wK)
    cos_t, sin_t = np.cos(theta), np.sin(theta)

    def section(prof):
        e = 2.0 / 2.6  # superellipse exponent 2.6: a rounded rectangle
        z = prof["z"] * pw + prof["half_width"] * pw * np.sign(cos_t) * np.abs(cos_t) ** e
        h = np.where(sin_t > 0, prof["dorsal"], prof["palmar"]) * pt
        y = h * np.sign(sin_t) * np.abs(sin_t) ** e
        return np.stack([y, z], axis=1)

    S_wrist, S_mid = section(_PALM_WRIST), section(_PALM_MID)
    S_knuckle = K[:, 1:3]
    x0 = _PALM_X0 * pl
    t_mid = 0.5
    palm_rings = []
    for k in range(_N_PALM_RINGS):
        t = k / _N_PALM_RINGS
        if t <= t_mid:
            a = _smoothstep(t / t_mid)
            yz = (1 - a) * S_wrist + a * S_mid
        else:
            a = _smoothstep((t - t_mid) / (1 - t_mid))
            yz = (1 - a) * S_mid + a * S_knuckle
        x = x0 + t * (K[:, 0] - x0)
        ring = [b.add((x[i], yz[i, 0], yz[i, 1]), part=-1) for i in range(len(cycle))]
        palm_rings.append(ring)
    knuckle_ring = [grid[cell] for cell in cycle]

    # palm tube quads, leaving the thumb port open on the radial side
    side_pairs = {(cycle[i], cycle[(i + 1) % len(cycle)]) for i in range(len(cycle))
                  if cycle[i][1] == 0 and cycle[(i + 1) % len(cycle)][1] == 0}  # fmt: skip
    all_rings = palm_rings + [knuckle_ring]
    n = len(cycle)
    t0 = _THUMB_PORT_RING
    for k in range(len(all_rings) - 1):
        a_ring, b_ring = all_rings[k], all_rings[k + 1]
        for i in range(n):
            j = (i + 1) % n
            if t0 <= k < t0 + 3 and (cycle[i], cycle[j]) in side_pairs:
                continue
            b.quads.append((a_ring[i], b_ring[i], b_ring[j], a_ring[j]))

    # wrist cap: a 3 x 15-quad grid across ring 0, bulging slightly proximally
    ring0 = {cell: vid for cell, vid in zip(cycle, palm_rings[0])}
    cap = dict(ring0)
    for c in range(1, _NCOL - 1):
        top, bot = b.pos[ring0[(0, c)]], b.pos[ring0[(3, c)]]
        for r in (1, 2):
            p = top + (bot - top) * (r / 3.0)
            p = p + np.array([-0.004 * pl, 0.0, 0.0])
            cap[(r, c)] = b.add(p, part=-1)
    for r in range(_NROW - 1):
        for c in range(_NCOL - 1):
            b.quads.append((cap[(r, c)], cap[(r, c + 1)], cap[(r + 1, c + 1)], cap[(r + 1, c)]))
    # knuckle webs between the ports
    for fi in range(3):
        c = 4 * fi + 3
        for r in range(_NROW - 1):
            b.quads.append((grid[(r, c)], grid[(r + 1, c)], grid[(r + 1, c + 1)], grid[(r, c + 1)]))

    # 3. thumb: port on the radial side of palm rings t0..t0+3; the metacarpal part of the tube
    # leaves the port along the side's normal and bends (a cubic Bezier) into the phalanges
    cmc = palm_scale(_THUMB_CMC)
    thumb_len = f["finger_len"] * f["len_thumb"]
    mcp_t = cmc + (palm_scale(_THUMB_MCP) - cmc) * thumb_len
    dt = _normalize(_THUMB_DIR)
    l_meta = float(np.linalg.norm(mcp_t - cmc))
    L2, L3 = np.array(_THUMB_PHALANGES) * thumb_len
    tl = np.array([l_meta, L2, L3])
    rb, rm, rt = np.array(_THUMB_RADII) * f["thickness"]
    joints[13] = cmc
    joints[14] = mcp_t
    joints[15] = mcp_t + L2 * dt
    side_ring = [{cell: vid for cell, vid in zip(cycle, palm_rings[k])} for k in range(_N_PALM_RINGS)]
    port_cells = [(t0, 0), (t0 + 1, 0), (t0 + 2, 0), (t0 + 3, 0), (t0 + 3, 1), (t0 + 3, 2),
                  (t0 + 3, 3), (t0 + 2, 3), (t0 + 1, 3), (t0, 3), (t0, 2), (t0, 1)]  # fmt: skip
    thumb_port = [side_ring[k][(r, 0)] for k, r in port_cells]
    n_side = np.array([0.0, 0.0, 1.0])
    p0 = np.mean([b.pos[v] for v in thumb_port], axis=0) + 0.004 * n_side
    reach = 0.35 * float(np.linalg.norm(mcp_t - p0))
    ctrl = [p0, p0 + reach * n_side, mcp_t - reach * dt, mcp_t]
    s_start = float((p0 - cmc) @ (mcp_t - cmc)) / l_meta
    rings = []
    for u, k in zip((0.0, 0.35, 0.7, 1.0), (1.0, 1.0, 1.0, 1.03)):
        c = (1 - u) ** 3 * ctrl[0] + 3 * u * (1 - u) ** 2 * ctrl[1] + 3 * u * u * (1 - u) * ctrl[2] + u**3 * ctrl[3]
        tangent = 3 * (1 - u) ** 2 * (ctrl[1] - ctrl[0]) + 6 * u * (1 - u) * (ctrl[2] - ctrl[1]) + 3 * u * u * (ctrl[3] - ctrl[2])
        s = s_start + u * (l_meta - s_start)
        pts = _ring_points(c, _normalize(tangent), k * (rb + (rm - rb) * u), 0.85)
        rings.append([b.add(p, part=4, arc=s) for p in pts])
    for ds, k in zip((0.4 * L2, 0.75 * L2, L2, L2 + 0.35 * L3), (0.97, 0.97, 1.02, 0.99)):
        r = rm + (rt - rm) * min(ds / (L2 + L3 - rt), 1.0)
        pts = _ring_points(mcp_t + ds * dt, dt, k * r, 0.85)
        rings.append([b.add(p, part=4, arc=l_meta + ds) for p in pts])
    _, _, hemi, L = _finger_stations(tl, rt)
    for s, k in hemi:
        pts = _ring_points(mcp_t + (s - l_meta) * dt, dt, k * rt, 0.85 if k >= 1 else 0.92)
        rings.append([b.add(p, part=4, arc=s) for p in pts])
    b.tube(thumb_port, rings)
    pole = b.add(mcp_t + (L - l_meta) * dt, part=4, arc=L)
    for i in range(_RING):
        b.tris.append((rings[-1][i], pole, rings[-1][(i + 1) % _RING]))
    tips["thumb"] = pole
    station_rings["thumb"] = {13: thumb_port, 14: rings[3], 15: rings[6]}
    d_meta = (mcp_t - cmc) / l_meta

    # 4. triangles, drop the unused port-centre vertices, smooth
    tris = list(b.tris)
    for a, bb, c, d in b.quads:
        tris += [(a, bb, c), (a, c, d)]
    faces = np.array(tris, dtype=np.int64)
    used = np.unique(faces)
    remap = -np.ones(len(b.pos), dtype=np.int64)
    remap[used] = np.arange(len(used))
    faces = remap[faces]
    verts = np.array(b.pos)[used]
    part = np.array(b.part)[used]
    arc = np.array(b.arc)[used]
    verts = _taubin(verts, faces, iterations=6)
    verts = verts * size
    joints = joints * size
    info = dict(
        part=part,
        arc=arc * size,
        tips={k: int(remap[v]) for k, v in tips.items()},
        station_rings={f_: {j: remap[np.array(r)] for j, r in d.items()} for f_, d in station_rings.items()},
        finger_frames={k: (m * size, d, l * size) for k, (m, d, l) in finger_frames.items()},
        thumb_frame=(cmc * size, d_meta, tl * size),
    )
    return verts, faces, joints, info


class _Neighbours:
    """Uniform neighbour averaging on a mesh's vertex graph (sparse, via the edge list)."""

    def __init__(self, faces: np.ndarray, V: int):
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        e = np.unique(np.sort(e, axis=1), axis=0)
        self.src = np.concatenate([e[:, 0], e[:, 1]])
        self.dst = np.concatenate([e[:, 1], e[:, 0]])
        self.degree = np.bincount(self.src, minlength=V).astype(np.float64)
        self.V = V

    def mean(self, x: np.ndarray) -> np.ndarray:
        """Average of each vertex's neighbours' rows of ``x`` [V, C]."""
        out = np.zeros((self.V, x.shape[1]))
        np.add.at(out, self.src, x[self.dst])
        return out / self.degree[:, None]


def _taubin(verts, faces, *, iterations, lam=0.5, mu=-0.53):
    nb = _Neighbours(faces, len(verts))
    v = verts.copy()
    for _ in range(iterations):
        v = v + lam * (nb.mean(v) - v)
        v = v + mu * (nb.mean(v) - v)
    return v


def _chain_partition(s, bounds, widths):
    """Weights [N, 4] of (parent, bone 1, bone 2, bone 3) along a finger at arc lengths s [N]."""
    S = np.stack([_smoothstep((s - b) / (2 * w) + 0.5) for b, w in zip(bounds, widths)], axis=1)
    S = np.minimum.accumulate(S, axis=1)  # bone k is only reached after bone k-1
    w = np.empty((len(s), 4))
    w[:, 0] = 1 - S[:, 0]
    w[:, 1] = S[:, 0] - S[:, 1]
    w[:, 2] = S[:, 1] - S[:, 2]
    w[:, 3] = S[:, 2]
    return w


def _skinning_weights(verts, faces, info) -> np.ndarray:
    V = len(verts)
    part, arc = info["part"], info["arc"]
    W = np.zeros((V, 16))
    # palm vertices: the nearest finger (across the palm) by lateral offset from its axis
    lateral, s_fing = [], []
    for name in _FINGERS:
        mcp, d, _ = info["finger_frames"][name]
        side = np.cross(d, np.array([0.0, 1.0, 0.0]))
        rel = verts - mcp
        lateral.append(np.abs(rel @ side))
        s_fing.append(rel @ d)
    nearest = np.argmin(np.stack(lateral, 1), axis=1)
    s_fing = np.stack(s_fing, 1)
    for fi, name in enumerate(_FINGERS):
        _, _, lengths = info["finger_frames"][name]
        bounds = (0.0, lengths[0], lengths[0] + lengths[1])
        widths = (0.009, 0.005, 0.004)
        chain = (0, *_CHAINS[name])
        tube = part == fi
        palm = (part == -1) & (nearest == fi)
        s = np.where(tube, arc, s_fing[:, fi])
        sel = tube | palm
        W[np.ix_(sel, chain)] = _chain_partition(s[sel], bounds, widths)
    # thumb: its tube, and the thenar part of the palm blending into the metacarpal
    cmc, dt, tl = info["thumb_frame"]
    rel = verts - cmc
    s_t = rel @ dt
    lat_t = np.linalg.norm(rel - s_t[:, None] * dt, axis=1)
    bounds = (0.0, tl[0], tl[0] + tl[1])
    widths = (0.010, 0.006, 0.005)
    chain = (0, 13, 14, 15)
    thumb_w = np.zeros((V, 16))
    thumb_w[:, chain] = _chain_partition(np.where(part == 4, arc, s_t), bounds, widths)
    omega = np.where(part == 4, 1.0, 0.0)
    thenar = (part == -1) & (s_t > -0.01)
    near = 1.0 - _smoothstep((lat_t - 0.012) / 0.014)
    omega = np.where(thenar, near * _smoothstep((s_t + 0.01) / 0.02), omega)
    W = (1 - omega)[:, None] * W + omega[:, None] * thumb_w
    # two diffusion steps over the mesh soften the remaining kinks (rows keep summing to 1)
    nb = _Neighbours(faces, V)
    for _ in range(2):
        W = 0.5 * W + 0.5 * nb.mean(W)
    # ...but a finger (its knuckle ring included) follows only its own chain and the wrist, so
    # bending one finger never drags the side of its neighbour across the web
    for fi, name in enumerate((*_FINGERS, "thumb")):
        keep = np.zeros(16, dtype=bool)
        keep[[0, *_CHAINS[name]]] = True
        W[np.ix_(part == fi, ~keep)] = 0.0
    return W / W.sum(1, keepdims=True)


def _joint_regressor(verts, joints, info, *, k_nearest=20) -> np.ndarray:
    """J [16, V]: each joint is an affine combination of nearby vertices of its own chain that
    reproduces the rest joint exactly (uniform weights plus the minimum-norm correction)."""
    V = len(verts)
    part = info["part"]
    R = np.zeros((16, V))
    owner = {0: -1}
    for fi, name in enumerate(_FINGERS):
        for j in _CHAINS[name]:
            owner[j] = fi
    for j in _CHAINS["thumb"]:
        owner[j] = 4
    for j in range(16):
        if j == 0:
            allowed = np.nonzero(part == -1)[0]
        elif j == 13:
            allowed = np.nonzero((part == -1) | (part == 4))[0]  # the CMC sits inside the thenar
        else:
            allowed = np.nonzero(part == owner[j])[0]
        dist = np.linalg.norm(verts[allowed] - joints[j], axis=1)
        idx = allowed[np.argsort(dist)[:k_nearest]]
        A = np.vstack([verts[idx].T, np.ones(len(idx))])  # [4, k]
        w0 = np.full(len(idx), 1.0 / len(idx))
        target = np.append(joints[j], 1.0)
        w = w0 + A.T @ np.linalg.solve(A @ A.T, target - A @ w0)
        R[j, idx] = w
    return R


class HandModel(ParametricModel):
    """A MANO-layout hand whose landmarks are the 21 OpenPose hand keypoints.

    Extra attributes: ``fingertip_vertices`` LongTensor [5] (thumb, index, middle, ring, pinky
    tip vertex ids); ``side`` ("right" or "left"); ``shape_components`` (what one unit of each
    shape coefficient means); ``flexion_direction`` [48] (+1 / -1: the sign of a pose component
    that curls the hand, 0: not a flexion component; see :func:`fist_pose`).
    """

    fingertip_vertices: torch.Tensor

    def landmarks(self, vertices: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
        """OpenPose hand keypoints [B, 21, 3] (m): wrist, then thumb, index, middle, ring, pinky
        from base to tip; the 4th point of each finger is its fingertip vertex, the rest are joints."""
        return hand_keypoints(joints, vertices, self.fingertip_vertices)


def _flexion_direction() -> np.ndarray:
    """[48] in {-1, 0, +1}: the sign of each pose component that curls the constructed (left)
    hand into a fist (fingers flex about -z; the thumb about ~(0.65, 0, -0.76), +x with -z)."""
    d = np.zeros((16, 3))
    d[1:13, 2] = -1.0
    d[13:16, 0] = 1.0
    d[13:16, 2] = -1.0
    return d.reshape(-1)


def _pose_limits() -> tuple[np.ndarray, np.ndarray]:
    """Box limits [48] on the axis-angle pose of the constructed (left) hand (radians).

    Rest joint frames are aligned with the world, so for a finger along +x: rotation about -z
    flexes toward the palm (-y), about y abducts (+y: toward the pinky side, -z, for the left
    hand), about x twists. Ranges were tuned so that uniform samples stay free of gross
    self-intersection (tests/test_procedural_hand.py): flexion 0..92 deg (MCP), 0..100 deg (PIP),
    0..69 deg (DIP) with a little hyperextension at the MCP, abduction within about +-6..20 deg,
    twist within +-6 deg; the thumb CMC opposes across the palm up to ~23 deg about x.
    """
    lo = np.zeros((16, 3))
    hi = np.zeros((16, 3))
    lo[0], hi[0] = -math.pi, math.pi
    # MCP abduction (y): fingers spread more outward than toward their neighbours
    mcp_abd = {"index": (-0.30, 0.10), "middle": (-0.10, 0.10), "ring": (-0.10, 0.18), "pinky": (-0.08, 0.35)}
    for name in _FINGERS:
        j1, j2, j3 = _CHAINS[name]
        lo[j1], hi[j1] = (-0.10, mcp_abd[name][0], -1.60), (0.10, mcp_abd[name][1], 0.25)
        lo[j2], hi[j2] = (-0.05, -0.05, -1.75), (0.05, 0.05, 0.0)
        lo[j3], hi[j3] = (-0.05, -0.05, -1.20), (0.05, 0.05, 0.05)
    # thumb: CMC swings the thumb across the palm (+x) and toward/away from the index (y)
    lo[13], hi[13] = (-0.15, -0.30, -0.45), (0.40, 0.12, 0.15)
    # thumb MCP / IP flex about ~(0.65, 0, -0.76): +x together with -z bends toward the palm
    lo[14], hi[14] = (-0.10, -0.10, -0.60), (0.50, 0.10, 0.10)
    lo[15], hi[15] = (-0.10, -0.08, -0.90), (0.70, 0.08, 0.10)
    return lo.reshape(-1), hi.reshape(-1)


def build_procedural_hand(*, side: str = "right", seed: int = 0) -> HandModel:
    """The procedural MANO-layout hand.

    Args:
        side: "right" (thumb on -z) or "left" (thumb on +z): mirror images z -> -z, with the
            joint limits mirrored too.
        seed: 0 gives the canonical hand; any other seed gives a deterministic individual, the
            canonical template moved by shape coefficients drawn from N(0, 0.5^2) (clipped to +-1).

    Returns:
        A :class:`HandModel` with V ~ 1000 vertices, 16 joints, 12 shape components, no
        expression, zero pose correctives, joint limits, regions and ``fingertip_vertices``.
    """
    if side not in ("right", "left"):
        raise ValueError(f"side: expected 'right' or 'left', got {side!r}")
    base = {name: 1.0 for name, _ in _SHAPE_FACTORS}
    base["spread_deg"] = 0.0
    verts, faces, joints, info = _construct(base)
    dirs = []
    for name, value in _SHAPE_FACTORS:
        f = dict(base)
        f[name] = value
        v, _, _, _ = _construct(f)
        dirs.append(v - verts)
    shapedirs = np.stack(dirs, axis=2)  # [V, 3, n_shape]
    lbs = _skinning_weights(verts, faces, info)
    jreg = _joint_regressor(verts, joints, info)
    tips = np.array([info["tips"][name] for name in _TIP_ORDER])
    V = len(verts)

    # regions (rest pose, constructed side; mirroring does not change them)
    normals = vertex_normals(torch.as_tensor(verts)[None], torch.as_tensor(faces))[0].numpy()
    part = info["part"]
    regions = {"palm": np.nonzero(part == -1)[0], "thumb": np.nonzero(part == 4)[0]}
    tip_near = []
    for fi, name in enumerate(_FINGERS):
        regions[name] = np.nonzero(part == fi)[0]
    for fi, name in zip((4, 0, 1, 2, 3), _TIP_ORDER):
        ids = np.nonzero(part == fi)[0]
        tip_near.append(ids[np.linalg.norm(verts[ids] - verts[info["tips"][name]], axis=1) < 0.010])
    regions["fingertips"] = np.sort(np.concatenate(tip_near))
    regions["back"] = np.nonzero(normals[:, 1] > 0.35)[0]

    lo, hi = _pose_limits()
    flex = _flexion_direction()
    if seed != 0:
        rng = np.random.default_rng(seed)
        beta = np.clip(rng.normal(0.0, 0.5, shapedirs.shape[2]), -1.0, 1.0)
        verts = verts + shapedirs @ beta
        joints = jreg @ verts
    if side == "right":  # the construction is the left hand
        flip = np.array([1.0, 1.0, -1.0])
        verts, joints = verts * flip, joints * flip
        shapedirs = shapedirs * flip[None, :, None]
        faces = faces[:, [0, 2, 1]]  # mirroring reverses the winding
        # a mirror M = diag(1, 1, -1) maps an axis-angle w to det(M) M w = (-wx, -wy, wz)
        lo3, hi3 = lo.reshape(16, 3), hi.reshape(16, 3)
        lo, hi = lo3.copy(), hi3.copy()
        lo[:, :2], hi[:, :2] = -hi3[:, :2], -lo3[:, :2]
        lo, hi = lo.reshape(-1), hi.reshape(-1)
        flex = (flex.reshape(16, 3) * np.array([-1.0, -1.0, 1.0])).reshape(-1)

    # landmark embedding for the base class: nearest vertex of each keypoint, as a face corner
    keypoints = []
    for item in OPENPOSE_HAND_JOINTS:
        keypoints.append(verts[info["tips"][item[1]]] if isinstance(item, tuple) else joints[item])
    lm_faces, lm_bary = [], []
    for p in keypoints:
        vid = int(np.argmin(np.linalg.norm(verts - p, axis=1)))
        fid, corner = np.argwhere(faces == vid)[0]
        bary = np.zeros(3)
        bary[corner] = 1.0
        lm_faces.append(fid)
        lm_bary.append(bary)

    t = torch.as_tensor
    model = HandModel(
        name=f"procedural_hand_{side}",
        kind="hand",
        v_template=t(verts),
        faces=t(faces),
        parents=t(MANO_PARENTS),
        j_regressor=t(jreg),
        shapedirs=t(shapedirs),
        exprdirs=torch.zeros(V, 3, 0),
        posedirs=torch.zeros(15 * 9, V * 3),
        lbs_weights=t(lbs),
        landmark_faces=t(np.array(lm_faces)),
        landmark_bary=t(np.array(lm_bary)),
        joint_names=MANO_JOINT_NAMES,
        regions={k: t(v) for k, v in regions.items()},
        pose_lower=t(lo),
        pose_upper=t(hi),
    )
    model.register_buffer("fingertip_vertices", t(tips, dtype=torch.long))
    model.side = side
    model.flexion_direction = t(flex, dtype=torch.float32)
    model.shape_components = list(SHAPE_COMPONENTS)
    return model


def sample_hand_pose(model: ParametricModel, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Poses [batch, 48] drawn uniformly within the model's joint limits, global rotation zero."""
    if model.pose_lower is None:
        raise ValueError(f"{model.name}: the model has no joint limits")
    lo, hi = model.pose_lower, model.pose_upper
    u = torch.rand(batch, lo.shape[0], generator=generator, dtype=lo.dtype)
    pose = lo + u * (hi - lo)
    pose[:, :3] = 0.0
    return pose


def fist_pose(model: HandModel, *, amount: float = 1.0) -> torch.Tensor:
    """Pose [1, 48]: every flexing component at ``amount`` of the way to its flexion limit
    (1 = the tightest fist the limits allow), the other components zero."""
    flex = model.flexion_direction
    bound = torch.where(flex > 0, model.pose_upper, model.pose_lower)
    return (amount * torch.where(flex != 0, bound, torch.zeros_like(bound)))[None]


def extended_pose(model: HandModel) -> torch.Tensor:
    """Pose [1, 48]: every flexing component at its extension limit (full extension), others zero."""
    flex = model.flexion_direction
    bound = torch.where(flex > 0, model.pose_lower, model.pose_upper)
    return torch.where(flex != 0, bound, torch.zeros_like(bound))[None]


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals [B, V, 3] of meshes ``vertices`` [B, V, 3], ``faces`` [F, 3]."""
    a, b, c = (vertices[:, faces[:, k]] for k in range(3))
    fn = torch.cross(b - a, c - a, dim=-1)  # length = 2 x area
    n = torch.zeros_like(vertices)
    for k in range(3):
        n.index_add_(1, faces[:, k], fn)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def buried_vertex_fraction(vertices: torch.Tensor, faces: torch.Tensor, *, offset: float = 1e-3) -> torch.Tensor:
    """Fraction [B] of vertices buried inside their own mesh (a self-intersection measure).

    Each vertex is pushed ``offset`` metres out along its normal; a closed mesh that does not
    pass through itself has all such points outside (winding number ~0). Points whose winding
    number exceeds 0.5 lie inside another part of the hand. vertices [B, V, 3] (m), faces [F, 3].
    Runs Warp's fast winding number (``kernels.hand_checks``) on the vertices' device.
    """
    from ..interop import WarpMesh, init_warp, to_warp, torch_stream
    from ..kernels.hand_checks import points_inside_mesh

    wp = init_warp()
    if vertices.ndim != 3 or vertices.shape[2] != 3:
        raise ValueError(f"vertices: expected shape [B, V, 3], got {list(vertices.shape)}")
    verts = vertices.detach().to(torch.float32)
    probes = (verts + offset * vertex_normals(verts, faces.to(verts.device))).contiguous()
    out = []
    for b in range(verts.shape[0]):
        # a fresh mesh per pose: cheap at this size, and its winding-number data match the pose
        mesh = WarpMesh(verts[b], faces, support_winding_number=True)
        inside = torch.zeros(verts.shape[1], dtype=torch.int32, device=verts.device)
        with torch_stream(verts.device):
            wp.launch(
                points_inside_mesh,
                dim=verts.shape[1],
                inputs=[mesh.mesh.id, to_warp(probes[b], wp.vec3), 2.0, 0.5],
                outputs=[to_warp(inside)],
                device=mesh.mesh.device,
            )
        out.append(inside.to(torch.float32).mean())
    return torch.stack(out)
