"""A procedural head model in FLAME's layout, for running everything without licensed files.

The mesh is a cube-sphere tessellation of the unit sphere whose vertices are pushed out along
their own direction to ``r(d)``: a smooth union of a cranium ellipsoid, a tilted jaw ellipsoid
and a neck cylinder, plus a smooth relief (nose, eye sockets, eyeballs, brow ridge, cheekbones,
lips, chin, ears). Because every vertex stays on its own ray from the origin with ``r > 0``, the
surface is a radial graph over the sphere: watertight, 2-manifold, consistently wound, with
positive volume and no fold-overs whatever the relief is (each triangle spans a positive
tetrahedron with the origin).

Frame: metres, y up, +z is where the face looks, +x toward the subject's left; the origin is
near the head centre, eye level is y ≈ 0.

Layout (FLAME): joints ``global, neck, jaw, left_eye, right_eye`` with parents ``[-1, 0, 1, 1, 1]``;
68 iBUG landmarks embedded in triangles; shape, expression and pose-corrective blend shapes are
smooth, compactly windowed displacement fields (metres per unit coefficient, a N(0, 1)
coefficient moves the skin by a few millimetres up to about a centimetre).
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from .base import ParametricModel

__all__ = ["build_procedural_head", "HEAD_JOINT_NAMES", "HEAD_PARENTS", "IBUG68_MIRROR"]

HEAD_JOINT_NAMES = ["global", "neck", "jaw", "left_eye", "right_eye"]
HEAD_PARENTS = [-1, 0, 1, 1, 1]

# cube-sphere edge subdivisions: 6·n² + 2 vertices (n = 38 → 8666)
_CUBE_N = 38

# iBUG-68 left/right mirror partner of each landmark (the landmark itself on the midline)
IBUG68_MIRROR = (
    list(range(16, -1, -1))
    + list(range(26, 16, -1))
    + [27, 28, 29, 30]
    + [35, 34, 33, 32, 31]
    + [45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40]
    + [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55]
    + [64, 63, 62, 61, 60, 67, 66, 65]
)

# ------------------------------------------------------------------------------------------
# anatomy (metres); x > 0 is the subject's left
EYE_X, EYE_Y = 0.0315, 0.0  # pupil centres (interpupillary distance 63 mm)
MOUTH_Y = -0.069  # the closed mouth line
MOUTH_HALF_WIDTH = 0.025
NOSE_TIP_Y = -0.034
JAW_HINGE = np.array([0.0, -0.028, 0.004])  # midpoint of the two temporomandibular joints
EAR_CENTER = np.array([0.0, -0.004, -0.012])  # x filled from the surface; (y, z) of the ear


# ------------------------------------------------------------------------------------------
# small smooth building blocks


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _window(p, center, radii):
    """Compact C² bump (1 − q²)³ with q the ellipsoidal distance to ``center``; zero outside."""
    q2 = (((p - np.asarray(center)) / np.asarray(radii)) ** 2).sum(-1)
    return np.clip(1.0 - q2, 0.0, None) ** 3


def _gauss2(a, b, a0, b0, sa, sb):
    return np.exp(-0.5 * (((a - a0) / sa) ** 2 + ((b - b0) / sb) ** 2))


def _smax(a, b, k):
    """Polynomial smooth maximum (C¹); equals max(a, b) where |a − b| > k."""
    h = np.clip(k - np.abs(a - b), 0.0, None) / k
    return np.maximum(a, b) + h * h * k * 0.25


def _smin(a, b, k):
    h = np.clip(k - np.abs(a - b), 0.0, None) / k
    return np.minimum(a, b) - h * h * k * 0.25


def _ray_ellipsoid(d, center, radii, rot=None):
    """Distance along unit rays ``d`` [N, 3] from the origin to the far side of an ellipsoid that
    contains the origin (the positive root of |A⁻¹R(r·d − c)|² = 1)."""
    if rot is not None:
        d = d @ rot.T
        center = rot @ center
    dd = d / radii
    cc = center / radii
    a = (dd * dd).sum(-1)
    b = dd @ cc
    c = cc @ cc - 1.0
    return (b + np.sqrt(b * b - a * c)) / a


def _ray_neck(d, *, zc, rx, rz, y_bottom, k):
    """Distance to the neck stump: an elliptic cylinder (axis x = 0, z = zc) cut by y ≤ 0 and
    y ≥ y_bottom, with a rounded bottom rim (smooth min of side and cap)."""
    a = (d[:, 0] / rx) ** 2 + (d[:, 2] / rz) ** 2
    b = d[:, 2] * zc / rz**2
    c = (zc / rz) ** 2 - 1.0
    side = (b + np.sqrt(b * b - a * c)) / np.maximum(a, 1e-12)
    down = d[:, 1] < -1e-9
    cap = np.where(down, y_bottom / np.where(down, d[:, 1], -1.0), 10.0)
    r = _smin(np.minimum(side, 10.0), cap, k)
    # fade the stump out toward horizontal rays, where the cranium is wider anyway: keeps r(d)
    # continuous without a cut plane through the skull
    return r * _smoothstep(-d[:, 1] / 0.8)


# ------------------------------------------------------------------------------------------
# tessellation


def _cube_sphere(n: int):
    """Unit directions [V, 3] and quads [Q, 4] (counter-clockwise seen from outside) of an
    equal-angle cube-sphere with n × n quads per cube face; shared edge vertices are merged."""
    s = np.tan(np.linspace(-np.pi / 4, np.pi / 4, n + 1))
    s[n // 2] = 0.0
    s = 0.5 * (s - s[::-1])  # exactly odd, so the mesh is mirror-symmetric in x
    A, B = np.meshgrid(s, s, indexing="ij")
    one = np.ones_like(A)
    faces_pts = []
    # (normal axis, sign, u axis, v axis) chosen so that u × v points outward
    for axis, sign in ((0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1)):
        u_ax, v_ax = [(1, 2), (2, 0), (0, 1)][axis]
        if sign < 0:
            u_ax, v_ax = v_ax, u_ax
        P = np.zeros((n + 1, n + 1, 3))
        P[..., axis] = sign * one
        P[..., u_ax] = A
        P[..., v_ax] = B
        faces_pts.append(P)
    pts = np.stack(faces_pts).reshape(-1, 3)
    dirs = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    key = np.round(dirs * 1e9).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(first)  # keep vertices in first-seen order (deterministic)
    remap = np.empty_like(order)
    remap[order] = np.arange(order.size)
    vid = remap[inverse].reshape(6, n + 1, n + 1)
    dirs = dirs[first[order]]
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    quads = np.stack(
        [vid[:, i, j], vid[:, i + 1, j], vid[:, i + 1, j + 1], vid[:, i, j + 1]], axis=-1
    ).reshape(-1, 4)
    return dirs, quads


def _triangulate(quads, verts):
    """Split every quad along its shorter diagonal (better triangles; mirror-invariant rule)."""
    a, b, c, d = (verts[quads[:, k]] for k in range(4))
    use_ac = np.linalg.norm(a - c, axis=1) <= np.linalg.norm(b - d, axis=1)
    t1 = np.where(use_ac[:, None], quads[:, [0, 1, 2]], quads[:, [0, 1, 3]])
    t2 = np.where(use_ac[:, None], quads[:, [0, 2, 3]], quads[:, [1, 2, 3]])
    return np.concatenate([t1, t2])


# ------------------------------------------------------------------------------------------
# geometry: radial base shape and relief


def _rot_x(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _base_radius(d):
    cranium = _ray_ellipsoid(d, np.array([0.0, 0.016, -0.006]), np.array([0.0765, 0.101, 0.098]))
    # jaw / lower face: an ellipsoid tilted so its long axis runs from the ears down to the chin
    jaw = _ray_ellipsoid(d, np.array([0.0, -0.052, 0.018]), np.array([0.063, 0.078, 0.072]), rot=_rot_x(-0.35))
    neck = _ray_neck(d, zc=-0.018, rx=0.056, rz=0.051, y_bottom=-0.165, k=0.012)
    r = _smax(cranium, jaw, 0.025)
    return _smax(r, neck, 0.04)


def _relief(p):
    """Radial relief [m] at base-surface points ``p`` [N, 3]: the face and the ears."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    ax = np.abs(x)
    front = _smoothstep((z - 0.02) / 0.04)
    h = np.zeros(len(p))
    # eye sockets (deeper under the brow and toward the nose) and the eyeballs inside them
    h -= 0.013 * _gauss2(ax, y, EYE_X, EYE_Y + 0.002, 0.015, 0.010)
    h += 0.0075 * _gauss2(ax, y, EYE_X, EYE_Y, 0.0085, 0.0065)
    # brow ridge: a band over both eyes, strongest above the inner-middle of each eye
    h += 0.0055 * np.exp(-0.5 * ((y - 0.021 + 0.0015 * (ax / 0.03) ** 2) / 0.0065) ** 2) * _smoothstep((0.062 - ax) / 0.02)
    # cheekbones
    h += 0.0065 * _gauss2(ax, y, 0.048, -0.018, 0.016, 0.012)
    # nose: a ridge from the nasion to the tip, its height and width growing downward, cut off
    # steeply under the tip (columella); alae on both sides of the tip
    t = np.clip((0.012 - y) / (0.012 - NOSE_TIP_Y), 0.0, None)
    height = 0.0215 * np.minimum(t, 1.0) ** 1.35 + 0.0015
    below = np.where(y < NOSE_TIP_Y, np.exp(-0.5 * ((y - NOSE_TIP_Y) / 0.0075) ** 2), 1.0)
    above = np.where(y > 0.012, np.exp(-0.5 * ((y - 0.012) / 0.008) ** 2), 1.0)
    width = 0.0055 + 0.0045 * np.minimum(t, 1.1)
    h += height * below * above * np.exp(-0.5 * (x / width) ** 2)
    h += 0.0065 * _gauss2(ax, y, 0.0145, NOSE_TIP_Y - 0.006, 0.0055, 0.0055)
    # lips: one bulge, tapering toward the corners, with the mouth line cut into it; the upper
    # lip rises a little at the middle (cupid's bow)
    taper = np.clip(1.0 - (x / 0.028) ** 2, 0.0, None)
    h += 0.0075 * taper**0.8 * np.exp(-0.5 * ((y - MOUTH_Y - 0.001) / 0.0085) ** 2)
    h += 0.002 * _gauss2(x, y, 0.0, -0.052, 0.008, 0.006)
    line_y = MOUTH_Y + 0.0025 * (x / MOUTH_HALF_WIDTH) ** 2 - 0.001
    h -= 0.003 * np.exp(-0.5 * ((y - line_y) / 0.0014) ** 2) * _smoothstep((MOUTH_HALF_WIDTH + 0.002 - ax) / 0.008)
    # groove under the lower lip and the chin prominence
    h -= 0.0025 * _gauss2(x, y, 0.0, -0.087, 0.016, 0.004)
    h += 0.006 * _gauss2(x, y, 0.0, -0.100, 0.016, 0.010)
    h *= front
    # ears: a raised shell with a hollow (concha) inside, on each side of the head
    side = _smoothstep((ax - 0.045) / 0.02)
    ey, ez = y - EAR_CENTER[1], z - EAR_CENTER[2]
    q = (ey / 0.030) ** 2 + (ez / 0.017) ** 2
    shell = np.clip(1.0 - q, 0.0, None) ** 0.7
    concha = _gauss2(ey, ez, -0.006, 0.004, 0.008, 0.006)
    h += side * (0.016 * shell - 0.010 * concha * shell)
    return h


def _head_vertices(dirs):
    r_base = _base_radius(dirs)
    r = r_base + _relief(dirs * r_base[:, None])
    return dirs * r[:, None]


# ------------------------------------------------------------------------------------------
# landmarks: rays cast onto the mesh, the hit stored as (triangle, barycentric)


def _ray_hits(verts, faces, origins, dirs):
    """First hit (smallest t > 0) of each ray on the mesh: (face ids [R], barycentric [R, 3])."""
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    e1, e2 = v1 - v0, v2 - v0
    fid, bary = [], []
    for o, d in zip(origins, dirs):  # Möller–Trumbore against all faces at once
        pv = np.cross(d, e2)
        det = (e1 * pv).sum(1)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tv = o - v0
        u = (tv * pv).sum(1) * inv
        qv = np.cross(tv, e1)
        w = (qv @ d) * inv
        t = (qv * e2).sum(1) * inv
        hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0)
        if not hit.any():
            raise RuntimeError(f"landmark ray from {o} along {d} misses the head")
        k = np.nonzero(hit)[0][np.argmin(t[hit])]
        fid.append(k)
        bary.append([1.0 - u[k] - w[k], u[k], w[k]])
    return np.array(fid), np.array(bary)


def _landmark_rays():
    """68 iBUG rays: the jaw contour (0–16) as rays from the head centre through points of the
    mandible line; the inner face (17–67) as frontal rays (along −z) at (x, y) targets."""
    s = np.linspace(-1.0, 1.0, 17)  # −1: subject's right ear side, 0: chin, +1: left
    a = np.abs(s)
    contour = np.stack(
        [0.072 * np.sin(s * np.pi / 2),
         -0.118 + 0.118 * a**1.7,
         0.080 - 0.065 * a**1.6],
        axis=1,
    )
    right = {  # subject's right side (x < 0) and midline targets; the left side is mirrored
        17: (-0.058, 0.016), 18: (-0.048, 0.025), 19: (-0.036, 0.028), 20: (-0.024, 0.027), 21: (-0.013, 0.023),
        27: (0.0, 0.010), 28: (0.0, -0.003), 29: (0.0, -0.018), 30: (0.0, NOSE_TIP_Y),
        31: (-0.0135, -0.043), 32: (-0.007, -0.0455), 33: (0.0, -0.0465),
        36: (-0.0455, 0.0), 37: (-0.036, 0.006), 38: (-0.026, 0.006), 39: (-0.0175, 0.0),
        40: (-0.026, -0.0045), 41: (-0.036, -0.0045),
        48: (-MOUTH_HALF_WIDTH, MOUTH_Y + 0.0015), 49: (-0.016, -0.0625), 50: (-0.007, -0.0595), 51: (0.0, -0.0605),
        57: (0.0, -0.0805), 58: (-0.007, -0.0795), 59: (-0.016, -0.077),
        60: (-0.021, MOUTH_Y + 0.001), 61: (-0.009, MOUTH_Y + 0.0003), 62: (0.0, MOUTH_Y + 0.0001),
        66: (0.0, MOUTH_Y - 0.0021), 67: (-0.009, MOUTH_Y - 0.0019),
    }
    xy = np.full((68, 2), np.nan)
    for i, v in right.items():
        xy[i] = v
        m = IBUG68_MIRROR[i]
        xy[m] = (-v[0], v[1])
    origins = np.zeros((68, 3))
    dirs = np.zeros((68, 3))
    dirs[:17] = contour / np.linalg.norm(contour, axis=1, keepdims=True)
    origins[17:, :2] = xy[17:]
    origins[17:, 2] = 0.5
    dirs[17:] = (0.0, 0.0, -1.0)
    return origins, dirs


# ------------------------------------------------------------------------------------------
# skinning weights, joints, regions


def _jaw_weight(p):
    """Smooth jaw skinning weight: below the plane through the hinge and the mouth line, and in
    front of the plane through the hinge and the chin-throat junction."""
    yz = p[:, 1:] - JAW_HINGE[1:]
    to_mouth = np.array([MOUTH_Y - JAW_HINGE[1], 0.09 - JAW_HINGE[2]])
    n1 = np.array([to_mouth[1], -to_mouth[0]])  # to_mouth turned toward −y
    n1 = -n1 / np.linalg.norm(n1) if n1[0] > 0 else n1 / np.linalg.norm(n1)
    to_throat = np.array([-0.112 - JAW_HINGE[1], 0.035 - JAW_HINGE[2]])
    n2 = np.array([-to_throat[1], to_throat[0]])  # turned toward +z
    n2 = n2 / np.linalg.norm(n2) * np.sign(n2[1])
    # narrow transition across the lips (they part), wider toward the cheeks and the hinge
    width = 0.009 + 0.012 * _smoothstep(np.abs(p[:, 0]) / 0.06)
    below = _smoothstep((yz @ n1) / width + 0.4)
    # the jaw swings the under-chin skin backward by ~θ·8 cm: spread that over > 4 cm so the
    # skin there stretches instead of folding (no flipped triangles up to ~0.35 rad)
    ahead = _smoothstep((yz @ n2) / 0.05 + 0.45)
    lateral = _smoothstep((0.085 - np.abs(p[:, 0])) / 0.02)
    return below * ahead * lateral


def _skin_weights(p):
    V = len(p)
    w = np.zeros((V, 5))
    root = _smoothstep((-0.128 - p[:, 1]) / 0.03)
    jaw = _jaw_weight(p) * (1.0 - root)
    # the eyeball's visible cap (cornea ≈ 8 cm in front of the centre) follows the eye joint
    eye_l = _window(p, (EYE_X, EYE_Y, 0.08), (0.0075, 0.0075, 0.03))
    eye_r = _window(p, (-EYE_X, EYE_Y, 0.08), (0.0075, 0.0075, 0.03))
    w[:, 0] = root
    w[:, 2] = jaw
    w[:, 3] = eye_l * (1.0 - jaw)
    w[:, 4] = eye_r * (1.0 - jaw)
    w[:, 1] = np.clip(1.0 - w.sum(1), 0.0, None)
    return w / w.sum(1, keepdims=True)


def _mean_weights(mask):
    w = mask.astype(np.float64)
    return w / w.sum()


def _joint_regressor(p):
    """Each joint a convex combination of vertices: means of small surface patches, two patches
    mixed where the joint lies inside the head."""
    V = len(p)
    R = np.zeros((5, V))
    x, y, z = p.T
    # global: the centre of the neck stump's bottom cap
    R[0] = _mean_weights(y < p[:, 1].min() + 0.002)
    # neck: a ring around the top of the neck, below the skull (mean lies on the neck axis)
    R[1] = _mean_weights((np.abs(y + 0.075) < 0.006) & (z < 0.02))
    # jaw: both temporomandibular joints (just in front of the ears) → their midpoint
    near_tmj = (np.abs(y - JAW_HINGE[1]) < 0.007) & (np.abs(z - JAW_HINGE[2]) < 0.007) & (np.abs(x) > 0.05)
    R[2] = _mean_weights(near_tmj)
    # eyes: centre of the eyeball, 12 mm behind the cornea, on the segment from the cornea patch
    # to a patch at the back of the head on the same (x, y)
    for j, sx in ((3, 1.0), (4, -1.0)):
        patch = ((x - sx * EYE_X) ** 2 + (y - EYE_Y) ** 2 < 0.004**2)
        front, back = patch & (z > 0), patch & (z < 0)
        pf, pb = p[front].mean(0), p[back].mean(0)
        alpha = 0.012 / np.linalg.norm(pf - pb)
        R[j] = (1.0 - alpha) * _mean_weights(front) + alpha * _mean_weights(back)
    return R


def _regions(p, w_jaw):
    x, y, z = p.T
    ax = np.abs(x)

    def ell(cx, cy, rx, ry):
        return ((x - cx) / rx) ** 2 + ((y - cy) / ry) ** 2 <= 1.0

    frontal = z > 0.03
    reg = {}
    reg["face"] = frontal & ell(0.0, -0.025, 0.072, 0.098)
    reg["forehead"] = (z > 0.04) & (y > 0.03) & (y < 0.088) & (ax < 0.058)
    reg["brow_left"] = (z > 0.04) & (y > 0.008) & (y < 0.042) & (x > 0.004) & (x < 0.068)
    reg["brow_right"] = (z > 0.04) & (y > 0.008) & (y < 0.042) & (x < -0.004) & (x > -0.068)
    reg["brows"] = reg["brow_left"] | reg["brow_right"]
    reg["eye_left"] = (z > 0.04) & ell(EYE_X, EYE_Y, 0.022, 0.015)
    reg["eye_right"] = (z > 0.04) & ell(-EYE_X, EYE_Y, 0.022, 0.015)
    t = np.clip((0.014 - y) / 0.06, 0.0, 1.0)
    reg["nose"] = (z > 0.07) & (y > -0.05) & (y < 0.016) & (ax < 0.009 + 0.017 * t)
    reg["lips"] = (z > 0.05) & ell(0.0, MOUTH_Y, 0.032, 0.016)
    reg["mouth"] = (z > 0.04) & ell(0.0, MOUTH_Y + 0.002, 0.046, 0.027)
    reg["chin"] = (z > 0.03) & ell(0.0, -0.103, 0.032, 0.022)
    reg["jaw"] = w_jaw > 0.5
    reg["cheek_left"] = (z > 0.0) & (x > 0.02) & ell(0.05, -0.035, 0.03, 0.037)
    reg["cheek_right"] = (z > 0.0) & (x < -0.02) & ell(-0.05, -0.035, 0.03, 0.037)
    reg["cheeks"] = reg["cheek_left"] | reg["cheek_right"]
    ear = (((y - EAR_CENTER[1]) / 0.036) ** 2 + ((z - EAR_CENTER[2]) / 0.024) ** 2 <= 1.0) & (ax > 0.05)
    reg["ear_left"] = ear & (x > 0)
    reg["ear_right"] = ear & (x < 0)
    reg["neck"] = (y < -0.09) & (z < 0.045)
    reg["scalp"] = ((y > 0.088) | ((z < -0.035) & (y > -0.05))) & ~ear
    return {k: np.nonzero(v)[0] for k, v in reg.items()}


# ------------------------------------------------------------------------------------------
# blend shapes: each a smooth displacement field [V, 3] in metres per unit coefficient


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _shape_fields(p, normals):
    x, y, z = p.T
    sx = np.sign(x)
    zero = np.zeros_like(x)
    front = _smoothstep((z - 0.0) / 0.05)
    out = []

    def vec(dx=zero, dy=zero, dz=zero):
        return np.stack([dx + zero, dy + zero, dz + zero], 1)

    out.append(vec(dx=0.05 * x))  # head width
    out.append(vec(dy=0.035 * y))  # head height
    out.append(vec(dz=0.035 * z))  # head depth
    lower = _smoothstep((-0.02 - y) / 0.04) * front * _smoothstep((y + 0.14) / 0.02)
    out.append(vec(dx=0.06 * x * lower))  # lower-face width
    out.append(vec(dy=0.05 * np.minimum(y, 0.0) * front * _smoothstep((y + 0.14) / 0.02)))  # face length
    w = _window(p, (0.0, -0.08, 0.02), (0.09, 0.045, 0.07))
    out.append(vec(dx=0.06 * x * w))  # jaw width
    w = _window(p, (0.0, -0.03, 0.11), (0.022, 0.04, 0.04))
    out.append(vec(dz=0.005 * w))  # nose projection
    out.append(vec(dx=0.15 * x * w))  # nose width
    out.append(vec(dy=0.004 * _window(p, (0.0, -0.04, 0.1), (0.025, 0.03, 0.05))))  # nose height
    w = _window(p, (0.0, -0.105, 0.08), (0.04, 0.03, 0.05))
    out.append(vec(dz=0.005 * w, dy=-0.002 * w))  # chin projection
    w = _window(p, (0.0, 0.022, 0.095), (0.07, 0.02, 0.04))
    out.append(vec(dz=0.004 * w))  # brow prominence
    w = _window(p, (0.048, -0.018, 0.07), (0.025, 0.02, 0.04)) + _window(p, (-0.048, -0.018, 0.07), (0.025, 0.02, 0.04))
    out.append(0.004 * w[:, None] * normals)  # cheekbones
    w = _window(p, (EYE_X, EYE_Y, 0.08), (0.02, 0.016, 0.04)) + _window(p, (-EYE_X, EYE_Y, 0.08), (0.02, 0.016, 0.04))
    out.append(vec(dx=0.003 * sx * w))  # eye spacing
    out.append(vec(dz=-0.003 * w))  # eye depth
    w = _window(p, (0.0, MOUTH_Y, 0.09), (0.035, 0.018, 0.04))
    out.append(vec(dz=0.003 * w))  # lip fullness
    w = _window(p, (0.0, MOUTH_Y, 0.09), (0.05, 0.03, 0.05))
    out.append(vec(dx=0.12 * x * w))  # mouth width
    for sgn in (1.0,):
        e_l = _window(p, (0.078, EAR_CENTER[1], EAR_CENTER[2]), (0.035, 0.04, 0.03))
        e_r = _window(p, (-0.078, EAR_CENTER[1], EAR_CENTER[2]), (0.035, 0.04, 0.03))
        ear_c = np.array([0.0, EAR_CENTER[1], EAR_CENTER[2]])
        rel = p - ear_c
        rel[:, 0] = 0.0
        out.append(0.12 * (e_l + e_r)[:, None] * rel)  # ear size
        out.append(vec(dx=0.004 * sgn * (e_l - e_r)))  # ear protrusion
    w = _smoothstep((y - 0.02) / 0.03) * front
    out.append(vec(dz=-0.04 * np.maximum(y - 0.02, 0.0) * w))  # forehead slope
    out.append(vec(dy=0.004 * _smoothstep((y - 0.05) / 0.06)))  # crown height
    neck = _smoothstep((-0.07 - y) / 0.03)
    out.append(vec(dx=0.06 * x * neck, dz=0.06 * (z + 0.018) * neck))  # neck thickness
    # low-order radial modes (smooth, global): asymmetries and overall roundness
    r = np.linalg.norm(p, axis=1)
    d = p / r[:, None]
    for f in (d[:, 0] * d[:, 1], d[:, 1] * d[:, 2], d[:, 0] * d[:, 2], d[:, 1] ** 2 - 1 / 3, d[:, 0]):
        out.append(0.006 * f[:, None] * d)
    return np.stack(out, axis=2)


def _expression_fields(p, normals, w_jaw, landmarks):
    """(names, regions, fields [V, 3, n]) of the expression blend shapes."""
    x, y, z = p.T
    zero = np.zeros_like(x)
    names, regions, fields = [], [], []

    def add(name, region, field):
        names.append(name)
        regions.append(region)
        fields.append(field)

    def vec(dx=zero, dy=zero, dz=zero):
        return np.stack([dx + zero, dy + zero, dz + zero], 1)

    # jaw drop: the lower face turns down about the hinge axis (x), weighted by the jaw weight
    rel = p - JAW_HINGE
    rot = np.stack([zero, -rel[:, 2], rel[:, 1]], 1)  # (x̂ × rel), per radian
    add("jaw_open", "jaw", 0.08 * (w_jaw**2)[:, None] * rot)
    for side, name_s in ((1.0, "left"), (-1.0, "right")):
        add(f"jaw_{name_s}", "jaw", vec(dx=0.005 * side * w_jaw**2))
    corner = lambda s: (s * MOUTH_HALF_WIDTH, MOUTH_Y, 0.085)  # noqa: E731
    wl = _window(p, corner(1.0), (0.018, 0.016, 0.03))
    wr = _window(p, corner(-1.0), (0.018, 0.016, 0.03))
    add("smile", "mouth", vec(dx=0.002 * (wl - wr), dy=0.004 * (wl + wr), dz=-0.003 * (wl + wr)))
    add("smile_left", "mouth", vec(dx=0.002 * wl, dy=0.004 * wl, dz=-0.003 * wl))
    add("smile_right", "mouth", vec(dx=-0.002 * wr, dy=0.004 * wr, dz=-0.003 * wr))
    add("frown", "mouth", vec(dy=-0.004 * (wl + wr), dz=-0.001 * (wl + wr)))
    add("mouth_stretch", "mouth", vec(dx=0.004 * (wl - wr)))
    cl = _window(p, (0.052, -0.045, 0.06), (0.022, 0.024, 0.04))
    cr = _window(p, (-0.052, -0.045, 0.06), (0.022, 0.024, 0.04))
    add("cheek_puff", "cheeks", 0.006 * (cl + cr)[:, None] * normals)
    add("cheek_puff_left", "cheek_left", 0.006 * cl[:, None] * normals)
    add("cheek_puff_right", "cheek_right", 0.006 * cr[:, None] * normals)
    add("cheek_suck", "cheeks", -0.004 * (cl + cr)[:, None] * normals)
    bl = _window(p, (0.033, 0.025, 0.09), (0.03, 0.016, 0.04))
    br = _window(p, (-0.033, 0.025, 0.09), (0.03, 0.016, 0.04))
    add("brow_raise", "brows", vec(dy=0.005 * (bl + br)))
    add("brow_raise_left", "brow_left", vec(dy=0.005 * bl))
    add("brow_raise_right", "brow_right", vec(dy=0.005 * br))
    il = _window(p, (0.016, 0.022, 0.09), (0.016, 0.014, 0.04))
    ir = _window(p, (-0.016, 0.022, 0.09), (0.016, 0.014, 0.04))
    add("brow_furrow", "brows", vec(dx=-0.003 * (il - ir), dy=-0.003 * (il + ir), dz=0.001 * (il + ir)))
    lips = _window(p, (0.0, MOUTH_Y, 0.09), (0.033, 0.0175, 0.04))
    add("lip_pucker", "lips", vec(dx=-0.12 * x * lips, dz=0.006 * lips))
    add("lip_press", "lips", vec(dy=-0.25 * (y - MOUTH_Y) * lips, dz=-0.002 * lips))
    up = _window(p, (0.0, MOUTH_Y + 0.008, 0.09), (0.03, 0.015, 0.04))
    lo = _window(p, (0.0, MOUTH_Y - 0.008, 0.09), (0.026, 0.0125, 0.04))
    add("upper_lip_raise", "lips", vec(dy=0.004 * up))
    add("lower_lip_depress", "lips", vec(dy=-0.004 * lo))
    add("lower_lip_out", "lips", vec(dz=0.004 * lo))
    for s, name_s in ((1.0, "left"), (-1.0, "right")):
        lid = _window(p, (s * EYE_X, EYE_Y + 0.004, 0.085), (0.019, 0.0115, 0.04))
        add(f"eye_close_{name_s}", f"eye_{name_s}", vec(dy=-0.006 * lid, dz=0.001 * lid))
        sq = _window(p, (s * EYE_X, EYE_Y - 0.004, 0.08), (0.019, 0.0115, 0.04))
        add(f"eye_squint_{name_s}", f"eye_{name_s}", vec(dy=0.003 * sq))
        add(f"eye_wide_{name_s}", f"eye_{name_s}", vec(dy=0.003 * lid))
    nose = _window(p, (0.0, -0.008, 0.11), (0.016, 0.021, 0.04))
    add("nose_wrinkle", "nose", vec(dy=0.003 * nose, dz=-0.001 * nose))
    ala = _window(p, (0.0145, NOSE_TIP_Y - 0.006, 0.1), (0.015, 0.015, 0.04)) + _window(
        p, (-0.0145, NOSE_TIP_Y - 0.006, 0.1), (0.015, 0.015, 0.04)
    )
    add("nostril_flare", "nose", vec(dx=0.003 * np.sign(x) * ala))
    tip = _window(p, (0.0, NOSE_TIP_Y, 0.12), (0.018, 0.018, 0.04))
    add("nose_tip_down", "nose", vec(dy=-0.003 * tip))
    chin = _window(p, (0.0, -0.101, 0.085), (0.026, 0.019, 0.04))
    add("chin_raise", "chin", vec(dy=0.003 * chin, dz=0.002 * chin))
    fh = _window(p, (0.0, 0.058, 0.09), (0.05, 0.03, 0.05))
    add("forehead_wrinkle", "forehead", 0.002 * fh[:, None] * np.stack([zero, np.sin((y - 0.058) * 2 * np.pi / 0.04), zero], 1))
    # localised smooth bumps along the surface normal, centred on landmarks inside regions,
    # until there are 50 components
    bumps = [
        ("cheek_left", np.array([0.05, -0.045, 0.0]), 0.018),
        ("cheek_right", np.array([-0.05, -0.045, 0.0]), 0.018),
        ("cheek_left", landmarks[14] * 0.35 + landmarks[35] * 0.65, 0.012),
        ("cheek_right", landmarks[2] * 0.35 + landmarks[31] * 0.65, 0.012),
        ("cheek_left", landmarks[46] * 0.45 + landmarks[54] * 0.55, 0.011),
        ("cheek_right", landmarks[41] * 0.45 + landmarks[48] * 0.55, 0.011),
        ("chin", landmarks[8] * 0.5 + landmarks[57] * 0.5, 0.012),
        ("chin", landmarks[7] * 0.4 + landmarks[58] * 0.6, 0.01),
        ("chin", landmarks[9] * 0.4 + landmarks[56] * 0.6, 0.01),
        ("nose", landmarks[28], 0.008),
        ("nose", landmarks[30], 0.008),
        ("nose", landmarks[31] * 0.5 + landmarks[30] * 0.5, 0.007),
        ("nose", landmarks[35] * 0.5 + landmarks[30] * 0.5, 0.007),
        ("forehead", np.array([0.0, 0.06, 0.0]), 0.018),
        ("forehead", np.array([0.03, 0.055, 0.0]), 0.016),
        ("forehead", np.array([-0.03, 0.055, 0.0]), 0.016),
        ("lips", landmarks[51], 0.008),
        ("lips", landmarks[57], 0.008),
        ("brow_left", landmarks[24], 0.01),
        ("brow_right", landmarks[19], 0.01),
        ("eye_left", landmarks[47] * 0.5 + landmarks[46] * 0.5, 0.007),
        ("eye_right", landmarks[40] * 0.5 + landmarks[41] * 0.5, 0.007),
    ]
    k = 0
    while len(names) < 50:
        region, c, radius = bumps[k]
        c = np.array(c, dtype=np.float64)
        if c[2] == 0.0:  # centre given by (x, y) only: the front-half vertex nearest in (x, y)
            near = np.argmin(((p[:, :2] - c[:2]) ** 2).sum(1) + 1.0 * (p[:, 2] < 0.0))
            c = p[near]
        radius = max(radius, 0.017)  # ≥ ~4 vertex spacings: smooth at this mesh resolution
        w = _window(p, c, (radius, radius, radius))
        add(f"bump_{region}_{k}", region, 0.004 * w[:, None] * normals)
        k += 1
    return names, regions, np.stack(fields, axis=2)


def _pose_correctives(p, normals, w_jaw):
    """posedirs [36, V·3]. Jaw opening (rotation about x) stretches the lower cheeks inward;
    nodding the neck (about x) bulges the throat; turning it (about y) bulges the neck side
    opposite to the turn (a sternocleidomastoid-like bump)."""
    V = len(p)
    x, y, z = p.T
    P = np.zeros((4, 3, 3, V, 3))  # [joint-1, row, col] feature → field

    def about_x(field):
        # (R − I)[2, 1] = sin θ, (R − I)[1, 2] = −sin θ: this pair reads the x-rotation angle
        return [((2, 1), 0.5 * field), ((1, 2), -0.5 * field)]

    def about_y(field):
        return [((0, 2), 0.5 * field), ((2, 0), -0.5 * field)]

    lower_cheeks = _window(p, (0.05, -0.06, 0.05), (0.03, 0.035, 0.06)) + _window(p, (-0.05, -0.06, 0.05), (0.03, 0.035, 0.06))
    jaw_fix = -0.012 * lower_cheeks[:, None] * normals
    throat = _window(p, (0.0, -0.105, 0.04), (0.035, 0.025, 0.04))
    neck_fix = 0.01 * throat[:, None] * normals
    side_l = _window(p, (0.045, -0.11, 0.0), (0.03, 0.04, 0.04))
    side_r = _window(p, (-0.045, -0.11, 0.0), (0.03, 0.04, 0.04))
    turn_fix = 0.006 * (side_r - side_l)[:, None] * normals
    for (r, c), f in about_x(jaw_fix):
        P[1, r, c] += f  # jaw is joint 2 → slot 1
    for (r, c), f in about_x(neck_fix) + about_y(turn_fix):
        P[0, r, c] += f  # neck is joint 1 → slot 0
    return P.reshape(36, V * 3)


def _vertex_normals(verts, faces):
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    vn = np.zeros_like(verts)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return _unit(vn)


def _smooth_vertex_field(values, faces, iterations):
    """Uniform-Laplacian smoothing of a per-vertex field (used for the normals that carry the
    normal-direction blend shapes, so they vary smoothly across sharp relief)."""
    V = len(values)
    nbr_sum = np.zeros_like(values)
    deg = np.zeros(V)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    for _ in range(iterations):
        nbr_sum[:] = 0.0
        np.add.at(nbr_sum, edges[:, 0], values[edges[:, 1]])
        if deg.sum() == 0:
            np.add.at(deg, edges[:, 0], 1.0)
        values = 0.5 * values + 0.5 * nbr_sum / deg[:, None]
    return values


# ------------------------------------------------------------------------------------------
# assembly


@functools.lru_cache(maxsize=2)
def _build_arrays():
    dirs, quads = _cube_sphere(_CUBE_N)
    verts = _head_vertices(dirs)
    faces = _triangulate(quads, verts)
    normals = _unit(_smooth_vertex_field(_vertex_normals(verts, faces), faces, 8))
    origins, ray_dirs = _landmark_rays()
    lmk_faces, lmk_bary = _ray_hits(verts, faces, origins, ray_dirs)
    landmarks = (verts[faces[lmk_faces]] * lmk_bary[:, :, None]).sum(1)
    weights = _skin_weights(verts)
    w_jaw = weights[:, 2]
    shapedirs = _shape_fields(verts, normals)
    expr_names, expr_regions, exprdirs = _expression_fields(verts, normals, w_jaw, landmarks)
    arrays = dict(
        v_template=verts,
        faces=faces,
        j_regressor=_joint_regressor(verts),
        shapedirs=shapedirs,
        exprdirs=exprdirs,
        posedirs=_pose_correctives(verts, normals, w_jaw),
        lbs_weights=weights,
        landmark_faces=lmk_faces,
        landmark_bary=lmk_bary,
    )
    regions = _regions(verts, w_jaw)
    for a in arrays.values():
        a.setflags(write=False)
    return arrays, regions, tuple(expr_names), tuple(expr_regions)


def build_procedural_head(*, seed: int = 0) -> ParametricModel:
    """The procedural FLAME-layout head (kind "head", name "procedural_head").

    Args:
        seed: identity of the template. ``seed=0`` is the mean head (mirror-symmetric in x);
            any other seed adds a deterministic draw of 0.5·N(0, 1) shape coefficients to the
            template (landmark embedding, regions and blend shapes stay those of the mean head).

    Returns:
        a fresh :class:`ParametricModel` (its buffers are copies, safe to modify) with
        8666 vertices, 17328 faces, 5 joints, 26 shape and 50 expression components, 68 iBUG
        landmarks, and the plain attributes ``regions`` {name: vertex ids},
        ``expression_names`` / ``expression_regions`` (the region each expression component is
        meant to move), ``shape_names`` and ``contact_regions = ["cheeks", "chin", "nose"]``.
    """
    arrays, regions, expr_names, expr_regions = _build_arrays()
    t = {k: torch.from_numpy(np.array(v)) for k, v in arrays.items()}
    v_template = t["v_template"]
    if seed != 0:
        gen = torch.Generator().manual_seed(int(seed))
        beta = 0.5 * torch.randn(t["shapedirs"].shape[2], generator=gen, dtype=torch.float64)
        v_template = v_template + t["shapedirs"] @ beta
    pose_lower = torch.tensor([-np.pi] * 3 + [-0.8, -1.2, -0.6] + [-0.05, -0.2, -0.2] + [-0.6] * 6)  # jaw: opens about +x
    pose_upper = torch.tensor([np.pi] * 3 + [0.8, 1.2, 0.6] + [0.35, 0.2, 0.2] + [0.6] * 6)  # skin stays fold-free to 0.35 rad
    model = ParametricModel(
        name="procedural_head",
        kind="head",
        v_template=v_template,
        faces=t["faces"],
        parents=torch.tensor(HEAD_PARENTS),
        j_regressor=t["j_regressor"],
        shapedirs=t["shapedirs"],
        exprdirs=t["exprdirs"],
        posedirs=t["posedirs"],
        lbs_weights=t["lbs_weights"],
        landmark_faces=t["landmark_faces"],
        landmark_bary=t["landmark_bary"],
        joint_names=HEAD_JOINT_NAMES,
        regions={k: torch.from_numpy(v.copy()) for k, v in regions.items()},
        pose_lower=pose_lower,
        pose_upper=pose_upper,
    )
    model.expression_names = list(expr_names)
    model.expression_regions = list(expr_regions)
    model.shape_names = list(SHAPE_NAMES)
    model.contact_regions = ["cheeks", "chin", "nose"]
    return model


SHAPE_NAMES = [
    "head_width", "head_height", "head_depth", "lower_face_width", "face_length", "jaw_width",
    "nose_projection", "nose_width", "nose_height", "chin_projection", "brow_prominence",
    "cheekbones", "eye_spacing", "eye_depth", "lip_fullness", "mouth_width", "ear_size",
    "ear_protrusion", "forehead_slope", "crown_height", "neck_thickness",
    "radial_xy", "radial_yz", "radial_xz", "radial_y2", "radial_x",
]
