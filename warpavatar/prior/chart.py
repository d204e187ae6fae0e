"""Contact-centred PCA prior: hand-press displacements in a chart around the contact point.

A per-vertex PCA of presses spread over the face needs many components, because a fingertip dent
(~1 cm) can sit anywhere on a cheek, chin or jaw and each placement is a different direction in
vertex space (measured with the simulator: 100 index pokes on one cheek, 30 components, 72 % of
the held-out RMS displacement left). The dent itself varies far less once it is seen from the
contact. So each event's displacement is resampled into a chart around its contact vertex:

* chart: a discrete exponential map (DEM, after Schmidt, Grimm & Wyvill 2006) around the
  contact vertex. Vertices are settled in Dijkstra order over the mesh edges; each gets chart
  coordinates uv (≈ geodesic polar coordinates: |uv| ≈ geodesic distance) by stepping from its
  already-settled neighbours in their tangent planes, and an orthonormal frame (t1, t2, n)
  carried from its best parent by the minimal rotation onto its own smoothed normal. The
  centre's frame: n its smoothed normal, t1 = the head's up axis (blended toward its forward
  axis where the normal points up or down, so the frame turns continuously) made tangent,
  t2 = n × t1. Skin that curves away from the contact (under the jaw, the sides of the nose)
  stays in the chart, at its distance along the skin;
* grid: G × G points over [−R, R]² in uv, each located on a face of the uv triangulation
  (barycentrics in uv; where faces fold over, the one nearest the centre);
* value: each vertex's displacement in ITS OWN frame (t1, t2, n components), interpolated, so
  a push along the local normal reads the same wherever the skin faces.

The PCA of the charts (:class:`ChartPrior`) is placed back on a head at any contact vertex by
:meth:`ChartPrior.at_vertex`: every chart vertex of the head (|u|, |v| ≤ R) takes the bilinear
grid value at its uv, rotated back from its frame to the head frame; the result is a
per-vertex :class:`~warpavatar.prior.pca.PcaPrior` for that contact site (what the avatar's
contact blend shapes are supervised with). Vertices outside the chart get zero. Saved priors
carry ``parametrisation = "dem"``; one without it (the earlier ray-cast height-field charts)
is refused with a message to rebuild it.

Units: metres; grids [G, G, 3] in the (transported) vertex frames, uv in metres along the skin.
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import UserError
from ..fileio import atomic_path

if TYPE_CHECKING:  # prior imports this module lazily; at run time the PCA class is imported where used
    from .pca import PcaPrior

__all__ = [
    "ChartSurface",
    "ContactChart",
    "ChartPrior",
    "contact_frame",
    "contact_points",
    "contact_vertex",
    "build_chart_prior",
    "chart_errors",
    "chart_reconstruction_curve",
    "chart_reconstruction_by_kind",
    "load_default_chart_prior",
    "DEFAULT_CHART_PRIOR_PATH",
    "PARAMETRISATION",
    "discrete_exponential_map",
]

DEFAULT_CHART_PRIOR_PATH = pathlib.Path(__file__).parents[1] / "assets" / "contact_chart_prior_procedural.npz"

# how charts are built; a saved prior of any other parametrisation decodes wrongly and is refused
PARAMETRISATION = "dem"

_UP = np.array([0.0, 1.0, 0.0])
_FORWARD = np.array([0.0, 0.0, 1.0])


def contact_frame(normal) -> np.ndarray:
    """Rows (t1, t2, n) [3, 3] of the chart frame at a unit outward ``normal`` [3] (head frame:
    y up, z forward). t1 follows the up axis; where |n_y| > 0.6 (under the chin, on the crown)
    the reference blends linearly toward the forward axis, reaching it at |n_y| = 0.9."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    s = float(np.clip((abs(n[1]) - 0.6) / 0.3, 0.0, 1.0))
    ref = (1.0 - s) * _UP + s * _FORWARD * (-np.sign(n[1]) if n[1] != 0 else 1.0)
    t1 = ref - (ref @ n) * n
    if np.linalg.norm(t1) < 1e-6:  # the reference along the normal: any tangent
        t1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    t1 /= np.linalg.norm(t1)
    return np.stack([t1, np.cross(n, t1), n])


def contact_points(head_vertices, head_faces, hand_vertices) -> tuple[np.ndarray, np.ndarray]:
    """Where a hand presses a head, per frame, in one signed-distance query
    (:func:`warpavatar.ops.mesh_sdf.mesh_sdf`): the head vertex nearest to the surface point
    closest to the hand's deepest vertex (most inside, or least outside, the head), and that
    vertex's depth [m] (> 0 inside, < 0 a gap).

    head_vertices [V, 3] (one head for every frame) or [T, V, 3] m; head_faces [F, 3];
    hand_vertices [T, Vh, 3] m in the head's frame. Returns (vertex ids int64 [T], depth [T]);
    a frame whose hand is farther than 1 m from every head triangle gets vertex −1 and depth −inf
    (no contact: a far hand is a gap, not an error)."""
    import torch

    from ..ops.mesh_sdf import mesh_sdf

    hv = np.asarray(head_vertices, dtype=np.float64)
    faces = np.asarray(head_faces, dtype=np.int64)
    hand = torch.as_tensor(np.asarray(hand_vertices), dtype=torch.float32)
    res = mesh_sdf(hand, torch.as_tensor(hv, dtype=torch.float32), torch.as_tensor(faces), max_distance=1.0)
    deepest = torch.argmin(res.sdf, dim=1)  # [T]
    rows = torch.arange(len(deepest))
    face = res.face_id[rows, deepest].numpy()
    far = face < 0
    closest = res.closest[rows, deepest].double().numpy()  # [T, 3]
    corners = faces[np.where(far, 0, face)]  # [T, 3]
    head = hv if hv.ndim == 3 else np.broadcast_to(hv, (len(face),) + hv.shape)
    corner_points = head[np.arange(len(face))[:, None], corners]  # [T, 3, 3]
    pick = np.argmin(np.linalg.norm(corner_points - closest[:, None], axis=2), axis=1)
    depth = -res.sdf[rows, deepest].double().numpy()
    vertex = corners[np.arange(len(face)), pick]
    vertex[far] = -1
    depth[far] = -np.inf
    return vertex, depth


def contact_vertex(head_vertices, head_faces, hand_vertices) -> int:
    """The contact point of one hand pose (hand_vertices [Vh, 3] m) on a head (head_vertices
    [V, 3] m, head_faces [F, 3]) as a head vertex id; see :func:`contact_points`."""
    return int(contact_points(head_vertices, head_faces, np.asarray(hand_vertices)[None])[0][0])


class ChartSurface:
    """A rest head prepared for charts: vertices [V, 3] m, faces [F, 3], smoothed vertex normals
    [V, 3] and the mesh's edge graph (for the charts' Dijkstra propagation). Charts are built
    with numpy on the host."""

    def __init__(self, vertices, faces):
        from ..sims.head_tissue import mesh_edges, smoothed_vertex_normals

        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"vertices: expected shape [V, 3], got {list(self.vertices.shape)}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces: expected shape [F, 3], got {list(self.faces.shape)}")
        self.normals = smoothed_vertex_normals(self.vertices, self.faces)
        e = mesh_edges(self.faces)
        e = e[np.lexsort((e[:, 1], e[:, 0]))]
        length = np.linalg.norm(self.vertices[e[:, 1]] - self.vertices[e[:, 0]], axis=1)
        split = np.searchsorted(e[:, 0], np.arange(1, len(self.vertices)))
        # Python lists: the Dijkstra loop reads them one vertex at a time, far faster than numpy
        self._neighbours = [a.tolist() for a in np.split(e[:, 1], split)]
        self._lengths = [a.tolist() for a in np.split(length, split)]
        self._edges = e  # [2E, 2] both directions, sorted by the first vertex
        self.max_edge = float(length.max()) if len(length) else 0.0
        self._charts: dict = {}

    CACHED_CHARTS = 64

    def chart(self, centre: int, radius: float, resolution: int) -> "ContactChart":
        """The chart of half-width ``radius`` [m] and ``resolution``² grid points at vertex
        ``centre`` (the last :attr:`CACHED_CHARTS` are cached; prior-build reads its events in
        contact-vertex order, so each chart is built once per pass)."""
        key = (int(centre), float(radius), int(resolution))
        if key not in self._charts:
            if len(self._charts) >= self.CACHED_CHARTS:  # ~0.8 MB each at 81²: forget the oldest
                self._charts.pop(next(iter(self._charts)))
            self._charts[key] = ContactChart.build(self, *key)
        return self._charts[key]


# graph (edge-path) distances overestimate geodesic ones by up to 2/√3 on a regular triangulation
_GRAPH_OVER_GEODESIC = 2.0 / np.sqrt(3.0)


def _dijkstra(surface: ChartSurface, centre: int, limit: float):
    """Vertices within graph distance ``limit`` [m] of ``centre``, in settling order.

    Returns (ids [S], parent [S] position of each one's best parent (−1 for the centre),
    level [S] (1 + the largest level among the neighbours settled before it; the centre 0),
    upwind edges [E, 2] (position of a vertex, position of a neighbour settled before it))."""
    import heapq

    nbr, lng = surface._neighbours, surface._lengths
    V = len(surface.vertices)
    pos = [-1] * V
    best = [np.inf] * V
    best[centre] = 0.0
    heap = [(0.0, centre, -1)]
    ids, parent, level = [], [], []
    while heap:
        d, q, p = heapq.heappop(heap)
        if pos[q] >= 0:
            continue
        k = len(ids)
        pos[q] = k
        ids.append(q)
        parent.append(pos[p] if p >= 0 else -1)
        lev = 0
        for r, l in zip(nbr[q], lng[q]):
            pr = pos[r]
            if pr >= 0:
                if level[pr] >= lev:
                    lev = level[pr] + 1
            else:
                nd = d + l
                if nd <= limit and nd < best[r]:
                    best[r] = nd
                    heapq.heappush(heap, (nd, r, q))
        level.append(lev)
    at = np.asarray(pos, dtype=np.int64)
    e = at[surface._edges]  # [2E, 2] positions, −1 where not reached
    up = e[(e[:, 1] >= 0) & (e[:, 1] < e[:, 0])]
    return np.asarray(ids, dtype=np.int64), np.asarray(parent, dtype=np.int64), np.asarray(level, dtype=np.int64), up


def _cross(a, b) -> np.ndarray:
    """Row-wise a × b of [K, 3] arrays (np.cross costs more than the work at these sizes)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], 1)


def _transport(frames, n_to) -> np.ndarray:
    """Frames [K, 3, 3] (rows t1, t2, n) turned by the minimal rotation taking each n onto the
    unit normal ``n_to`` [K, 3] (Rodrigues: R v = v + c×v + c×(c×v)/(1 + n·n_to), c = n × n_to),
    then re-orthonormalised so rounding does not accumulate along the propagation."""
    n0 = frames[:, 2]
    c = _cross(n0, n_to)
    s = 1.0 / np.maximum(1.0 + np.einsum("kc,kc->k", n0, n_to), 1e-12)
    t = frames[:, 0]
    cxt = _cross(c, t)
    t = t + cxt + _cross(c, cxt) * s[:, None]
    t = t - np.einsum("kc,kc->k", t, n_to)[:, None] * n_to
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return np.stack([t, _cross(n_to, t), n_to], 1)


def discrete_exponential_map(surface: ChartSurface, centre: int, reach: float):
    """Discrete exponential map (after Schmidt, Grimm & Wyvill 2006) of the skin around vertex
    ``centre``, over the vertices within graph distance ``reach`` [m].

    Vertices are settled in Dijkstra order. Each carries a frame (rows t1, t2, n): the centre's
    is :func:`contact_frame` of its smoothed normal, every other one its best parent's frame
    turned by the minimal rotation onto its own smoothed normal (parallel transport along the
    shortest edge path). Its coordinates are the upwind average, weighted by 1/|q − p|, of
    uv(p) + the step q − p written in p's tangent axes (rescaled to the edge's length), over the
    neighbours p settled before it whose value lies within half that edge of the best parent's
    (the others reached it around the other side of a cut locus). Vertices of equal level depend only on lower levels, so each
    level is one vectorised step.

    Returns (ids [S] in settling order, uv [S, 2] m, frames [S, 3, 3])."""
    x, nrm = surface.vertices, surface.normals
    ids, parent, level, up = _dijkstra(surface, int(centre), float(reach))
    S = len(ids)
    frames = np.empty((S, 3, 3))
    frames[0] = contact_frame(nrm[ids[0]])
    uv = np.zeros((S, 2))
    if S > 1:
        Lmax = int(level.max())
        by_level = np.argsort(level, kind="stable")
        bounds = np.searchsorted(level[by_level], np.arange(Lmax + 2))
        up = up[np.argsort(level[up[:, 0]], kind="stable")]
        edge_bounds = np.searchsorted(level[up[:, 0]], np.arange(Lmax + 2))
        step = x[ids[up[:, 0]]] - x[ids[up[:, 1]]]  # [E, 3] from the upwind neighbour
        length = np.linalg.norm(step, axis=1)
        weight = 1.0 / np.maximum(length, 1e-12)
        for L in range(1, Lmax + 1):
            q = by_level[bounds[L]:bounds[L + 1]]
            frames[q] = _transport(frames[parent[q]], nrm[ids[q]])
            e = slice(edge_bounds[L], edge_bounds[L + 1])
            child, src = up[e, 0], up[e, 1]
            tangent = np.einsum("eac,ec->ea", frames[src, :2], step[e])  # [E, 2]
            tangent *= (length[e] / np.maximum(np.linalg.norm(tangent, axis=1), 1e-12))[:, None]
            cand = uv[src] + tangent  # [E, 2] what each upwind neighbour says
            # children of this level are the positions in q (sorted): index them by rank in q
            slot = np.searchsorted(q, child)
            by_parent = np.zeros((len(q), 2))
            from_parent = src == parent[child]
            by_parent[slot[from_parent]] = cand[from_parent]
            # near the cut locus (the back of the neck seen from the chin) neighbours settled
            # around opposite sides disagree by far more than an edge; averaging them would put
            # the vertex near the centre, so only those agreeing with the best parent count
            tol = 0.5 * length[e] + 0.2 * np.linalg.norm(by_parent[slot], axis=1)
            w = weight[e] * (np.linalg.norm(cand - by_parent[slot], axis=1) <= tol)
            wsum = np.bincount(slot, w, minlength=len(q))
            val = cand * w[:, None]
            uv[q, 0] = np.bincount(slot, val[:, 0], minlength=len(q)) / wsum
            uv[q, 1] = np.bincount(slot, val[:, 1], minlength=len(q)) / wsum
    return ids, uv, frames


@dataclass
class ContactChart:
    """Sampling maps between a head's per-vertex fields and one chart.

    ``centre`` vertex id, ``frame`` rows (t1, t2, n) [3, 3] at the centre, ``radius`` [m],
    ``resolution`` G, ``faces`` [F, 3] of the head.
    Surface → grid (decode): ``vertex_ids`` [M] of the chart's vertices (|u|, |v| ≤ radius),
    ``vertex_uv`` [M, 2] their chart coordinates [m], ``vertex_frames`` [M, 3, 3] their own
    frames (rows t1, t2, n).
    Grid → surface (encode): ``grid_face`` [G·G] the head face under each grid point (−1: on no
    face of the chart), ``grid_bary`` [G·G, 3] its barycentrics in uv, ``grid_corners``
    [G·G, 3] its corners as rows of ``support_ids`` [S] (vertex ids) and ``support_frames``
    [S, 3, 3] (their frames)."""

    centre: int
    frame: np.ndarray
    radius: float
    resolution: int
    grid_face: np.ndarray
    grid_bary: np.ndarray
    vertex_ids: np.ndarray
    vertex_uv: np.ndarray
    faces: np.ndarray
    vertex_frames: np.ndarray
    grid_corners: np.ndarray
    support_ids: np.ndarray
    support_frames: np.ndarray

    # a uv triangle with an edge this many times longer than on the skin bridges the cut locus
    # (the two sides of a nose reached around both ways), not a piece of the chart
    MAX_STRETCH = 3.0

    @classmethod
    def build(cls, surface: ChartSurface, centre: int, radius: float, resolution: int) -> "ContactChart":
        if not 0 <= centre < len(surface.vertices):
            raise ValueError(f"centre: expected a vertex id in [0, {len(surface.vertices)}), got {centre}")
        if radius <= 0 or resolution < 2:
            raise ValueError(f"radius, resolution: expected > 0 and >= 2, got {radius}, {resolution}")
        R, G = float(radius), int(resolution)
        # the square's corners are R·√2 away along the surface; graph distances run longer
        ids, uv, frames = discrete_exponential_map(surface, centre, _GRAPH_OVER_GEODESIC * R * np.sqrt(2.0) + 2.0 * surface.max_edge)
        V = len(surface.vertices)
        pos = np.full(V, -1, dtype=np.int64)
        pos[ids] = np.arange(len(ids))
        inside = np.nonzero(np.all(np.abs(uv) <= R, axis=1))[0]

        # grid → surface: locate every grid point in the uv triangulation of the reached faces
        corners = pos[surface.faces]  # [F, 3]
        tri = np.nonzero(np.all(corners >= 0, axis=1))[0]
        c = corners[tri]
        t_uv = uv[c]  # [T, 3, 2]
        e_uv = np.linalg.norm(t_uv[:, [1, 2, 0]] - t_uv, axis=2)
        xyz = surface.vertices[ids[c]]
        e_3d = np.linalg.norm(xyz[:, [1, 2, 0]] - xyz, axis=2)
        area = 0.5 * ((t_uv[:, 1, 0] - t_uv[:, 0, 0]) * (t_uv[:, 2, 1] - t_uv[:, 0, 1])
                      - (t_uv[:, 1, 1] - t_uv[:, 0, 1]) * (t_uv[:, 2, 0] - t_uv[:, 0, 0]))
        keep = (np.all(e_uv <= cls.MAX_STRETCH * e_3d + 1e-9, axis=1)) & (np.abs(area) > 1e-14)
        tri, c, t_uv, area = tri[keep], c[keep], t_uv[keep], area[keep]
        # where faces overlap in uv (folds), the one settled first (nearest the centre) wins,
        # unfolded faces before folded ones
        rank = c.max(axis=1) + len(ids) * (area < 0)
        f = (t_uv + R) / (2.0 * R) * (G - 1)  # grid index coordinates [T, 3, 2]
        lo = np.clip(np.ceil(f.min(axis=1) - 1e-9), 0, G - 1).astype(np.int64)  # [T, 2]
        hi = np.clip(np.floor(f.max(axis=1) + 1e-9), 0, G - 1).astype(np.int64)
        span = np.where((f.max(axis=1) >= -1e-9) & (f.min(axis=1) <= G - 1 + 1e-9), hi - lo + 1, 0)
        span = np.maximum(span, 0)
        count = span[:, 0] * span[:, 1]
        which = np.repeat(np.arange(len(tri)), count)
        local = np.arange(len(which)) - np.repeat(np.cumsum(count) - count, count)
        gi = lo[which, 0] + local // np.maximum(span[which, 1], 1)
        gj = lo[which, 1] + local % np.maximum(span[which, 1], 1)
        p = np.stack([gi, gj], 1) * (2.0 * R / (G - 1)) - R
        a, b, d = t_uv[which, 0], t_uv[which, 1], t_uv[which, 2]
        det = 2.0 * area[which]
        wb = ((p[:, 0] - a[:, 0]) * (d[:, 1] - a[:, 1]) - (p[:, 1] - a[:, 1]) * (d[:, 0] - a[:, 0])) / det
        wc = ((b[:, 0] - a[:, 0]) * (p[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (p[:, 0] - a[:, 0])) / det
        bary = np.stack([1.0 - wb - wc, wb, wc], 1)
        hit = np.all(bary >= -1e-9, axis=1)
        which, bary, g = which[hit], bary[hit], gi[hit] * G + gj[hit]
        first = np.lexsort((rank[which], g))
        g_sorted = g[first]
        take = first[np.r_[True, g_sorted[1:] != g_sorted[:-1]]] if len(first) else first
        grid_face = np.full(G * G, -1, dtype=np.int64)
        grid_bary = np.zeros((G * G, 3))
        grid_pos = np.zeros((G * G, 3), dtype=np.int64)
        g = g[take]
        grid_face[g] = tri[which[take]]
        grid_bary[g] = np.clip(bary[take], 0.0, 1.0)
        grid_bary[g] /= grid_bary[g].sum(axis=1, keepdims=True)
        grid_pos[g] = c[which[take]]
        support, grid_corners = np.unique(grid_pos, return_inverse=True)
        return cls(int(centre), frames[0].copy(), R, G, grid_face, grid_bary, ids[inside], uv[inside], surface.faces,
                   frames[inside], grid_corners.reshape(G * G, 3), ids[support], frames[support])

    def encode(self, displacement) -> np.ndarray:
        """Per-vertex displacement [..., V, 3] (head frame) → chart [..., G, G, 3]: each vertex's
        displacement in its own frame (t1, t2, n components), interpolated in uv. Grid points on
        no face of the chart are 0."""
        d = np.asarray(displacement, dtype=np.float64)
        G = self.resolution
        local = np.einsum("sij,...sj->...si", self.support_frames, d[..., self.support_ids, :])  # [..., S, 3]
        out = np.einsum("gk,...gkc->...gc", self.grid_bary, local[..., self.grid_corners, :])
        return out.reshape(d.shape[:-2] + (G, G, 3))

    def decode(self, chart, vertex_count: int) -> np.ndarray:
        """Chart [..., G, G, 3] → per-vertex displacement [..., V, 3]: the bilinear grid value at
        each chart vertex's uv, turned back from its own frame to the head frame; 0 off the chart."""
        g = np.asarray(chart, dtype=np.float64)
        G, R = self.resolution, self.radius
        f = (self.vertex_uv + R) / (2 * R) * (G - 1)
        i0 = np.clip(np.floor(f).astype(np.int64), 0, G - 2)
        a = f - i0
        wu = (1.0 - a[:, 0])[:, None], a[:, 0][:, None]
        wv = (1.0 - a[:, 1])[:, None], a[:, 1][:, None]
        val = 0.0
        for di in (0, 1):
            for dj in (0, 1):
                val = val + g[..., i0[:, 0] + di, i0[:, 1] + dj, :] * (wu[di] * wv[dj])
        out = np.zeros(g.shape[:-3] + (vertex_count, 3))
        out[..., self.vertex_ids, :] = np.einsum("mji,...mj->...mi", self.vertex_frames, val)
        return out


@dataclass
class ChartPrior:
    """PCA of contact charts: ``pca`` a :class:`~warpavatar.prior.pca.PcaPrior` whose "vertices" are
    the G·G grid points (mean [G², 3] m, basis [K, G², 3] orthonormal as K vectors of length
    3G²), with the chart ``radius`` [m] and ``resolution`` G. ``mean`` / ``basis`` read it as grids
    ([G, G, 3], [K, G, G, 3])."""

    pca: PcaPrior
    radius: float
    resolution: int

    @property
    def n_components(self) -> int:
        return self.pca.n_components

    @property
    def mean(self) -> np.ndarray:
        return self.pca.mean.reshape(self.resolution, self.resolution, 3)

    @property
    def basis(self) -> np.ndarray:
        return self.pca.basis.reshape(-1, self.resolution, self.resolution, 3)

    def project(self, charts) -> np.ndarray:
        """Coefficients [..., K] of charts [..., G, G, 3]."""
        x = np.asarray(charts)
        return self.pca.project(x.reshape(*x.shape[:-3], -1, 3))

    def reconstruct(self, coeffs) -> np.ndarray:
        """Charts [..., G, G, 3] from coefficients [..., k] (k ≤ K: the leading ones)."""
        c = np.asarray(coeffs)
        return self.pca.reconstruct(c).reshape(*c.shape[:-1], self.resolution, self.resolution, 3)

    def at_vertex(self, surface: ChartSurface, centre: int, n_components: int | None = None):
        """The prior placed at contact vertex ``centre`` of ``surface``: a per-vertex
        :class:`~warpavatar.prior.pca.PcaPrior` (mean and basis decoded from the chart, basis
        re-orthonormalised over the head's vertices with the chart variances carried over, as in
        :meth:`~warpavatar.prior.pca.PcaPrior.localized`)."""
        from .pca import PcaPrior, pca_of_linear_image

        k = self.n_components if n_components is None else min(int(n_components), self.n_components)
        chart = surface.chart(centre, self.radius, self.resolution)
        V = len(surface.vertices)
        decoded = chart.decode(self.basis[:k], V).reshape(k, -1)  # [k, 3V], not orthonormal on vertices
        basis, var = pca_of_linear_image(decoded, self.pca.explained_variance[:k], k)
        if len(var) < 1:
            raise UserError(f"centre: the chart at vertex {centre} covers no head vertex")
        return PcaPrior.from_directions(chart.decode(self.mean, V), basis.reshape(-1, V, 3), var, self.pca.total_variance,
                                        self.pca.n_samples, f"{self.pca.source} (chart prior at vertex {centre})")

    def save(self, path) -> None:
        """.npz: the PCA's fields (:meth:`~warpavatar.prior.pca.PcaPrior.npz_fields`) with mean
        [G, G, 3] and basis [K, G, G, 3], radius and resolution (scalars), kind = "chart",
        parametrisation = "dem" (how the charts were built: :data:`PARAMETRISATION`)."""
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, kind=np.str_("chart"), parametrisation=np.str_(PARAMETRISATION), radius=np.float64(self.radius),
                         resolution=np.int64(self.resolution), **self.npz_fields())

    def npz_fields(self) -> dict:
        """The PCA's fields (:meth:`~warpavatar.prior.pca.PcaPrior.npz_fields`) with mean
        [G, G, 3] and basis [K, G, G, 3] float32: what :meth:`save` writes beside the chart's
        scalars, and each component of a :class:`~warpavatar.prior.mixture.ChartMixture`."""
        return dict(self.pca.npz_fields(), mean=self.mean.astype(np.float32), basis=self.basis.astype(np.float32))

    @classmethod
    def from_npz(cls, z, radius: float, resolution: int, where: str) -> "ChartPrior":
        """The chart prior of fields ``z`` written from :meth:`npz_fields` (an opened .npz or a
        view of one), with the chart's ``radius`` and ``resolution``; ``where`` names them in
        the one-line error of a wrong-shaped mean or basis."""
        from .pca import PcaPrior

        G = int(resolution)
        mean, basis = z["mean"], z["basis"]
        if mean.shape != (G, G, 3) or basis.ndim != 4 or basis.shape[1:] != mean.shape:
            raise UserError(f"{where}: expected mean [{G}, {G}, 3] and basis [K, {G}, {G}, 3], got {list(mean.shape)} and {list(basis.shape)}")
        return cls(PcaPrior.from_npz(z, mean.reshape(G * G, 3), basis.reshape(len(basis), G * G, 3)), float(radius), G)

    @classmethod
    def load(cls, path) -> "ChartPrior":
        path = pathlib.Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such file")
        with np.load(path, allow_pickle=False) as z:
            if "kind" not in z.files or str(z["kind"]) != "chart":
                raise UserError(f"{path}: not a chart prior (no kind = 'chart')")
            tag = str(z["parametrisation"]) if "parametrisation" in z.files else None
            if tag != PARAMETRISATION:
                made = "ray-cast height-field charts (no parametrisation tag)" if tag is None else f"{tag!r} charts"
                raise UserError(f"{path}: chart prior made of {made}; this version decodes {PARAMETRISATION!r} "
                                f"(discrete exponential map) charts: rebuild it with `warpavatar prior-build`")
            return cls.from_npz(z, float(z["radius"]), int(z["resolution"]), str(path))


def _centred_chunks(events, centres, surface: ChartSurface, size: int = 256):
    """Yield (contact vertices [B], dense displacements [B, V, 3]) of ``events`` (array or
    dataset, :func:`~warpavatar.prior.pca.event_chunks`) with their ``centres`` [N], after
    checking the shapes."""
    from .pca import event_chunks, event_count

    centres = np.asarray(centres, dtype=np.int64)
    N = event_count(events)
    if centres.shape != (N,):
        raise UserError(f"centres: expected shape [{N}], got {list(centres.shape)}")
    start = 0
    for d in event_chunks(events, size):
        if d.shape[1] != len(surface.vertices):
            raise UserError(f"displacements: expected shape [N, {len(surface.vertices)}, 3], got {list(d.shape)}")
        yield centres[start : start + len(d)], d
        start += len(d)


def build_chart_prior(displacements, centres, surface: ChartSurface, *, n_components: int, radius: float = 0.06,
                      resolution: int = 61, source: str = "") -> ChartPrior:
    """PCA of events (head frame) charted at their contact vertices ``centres`` [N]:
    ``displacements`` an array [N, V, 3] (exact PCA) or a
    :class:`~warpavatar.prior.dataset.PriorDataset` (charted and merged a chunk at a time,
    :class:`~warpavatar.prior.pca.IncrementalPca` of :func:`~warpavatar.prior.pca.streaming_rank`)."""
    from .pca import IncrementalPca, streaming_rank

    if n_components < 1:
        raise UserError(f"n_components: expected >= 1, got {n_components}")
    G = int(resolution)
    acc = IncrementalPca(G * G, rank=streaming_rank(n_components) if hasattr(displacements, "chunks") else None)
    for c, d in _centred_chunks(displacements, centres, surface):
        acc.update(np.stack([surface.chart(int(ci), radius, G).encode(e) for ci, e in zip(c, d)]).reshape(len(d), G * G, 3))
    return ChartPrior(acc.prior(n_components, source=source), float(radius), G)


def chart_errors(prior: ChartPrior, chart: ContactChart, displacement, ks) -> tuple[np.ndarray, float]:
    """One event's displacement [V, 3] charted by ``chart`` (at its contact vertex), projected
    on the leading k components of ``prior`` for each k in ``ks`` and decoded back to the head's
    vertices: (squared per-vertex error per k [len(ks)], squared error of the chart round trip
    alone), both summed over the vertices."""
    e = np.asarray(displacement, dtype=np.float64)
    V = len(e)
    encoded = chart.encode(e)
    coeffs = prior.project(encoded)
    trip2 = float(((chart.decode(encoded, V) - e) ** 2).sum())
    return np.array([float(((chart.decode(prior.reconstruct(coeffs[:k]), V) - e) ** 2).sum()) for k in ks]), trip2


def chart_reconstruction_curve(train, train_centres, test, test_centres, surface: ChartSurface, *,
                               components=(5, 10, 20, 30, 50, 100), radius: float = 0.06, resolution: int = 61) -> list[dict]:
    """Held-out error of the chart prior, measured on the PER-VERTEX fields: each test event is
    charted at its contact vertex, projected onto the leading k components, decoded back to the
    head's vertices and compared with its own per-vertex displacement (so the chart's sampling
    loss counts as error). Rows as in :func:`warpavatar.prior.pca.reconstruction_curve`, plus
    ``chart_only`` (the error of the chart round trip without any PCA truncation). Arrays or
    datasets, as :func:`build_chart_prior` reads them."""
    prior = build_chart_prior(train, train_centres, surface, n_components=max(components), radius=radius, resolution=resolution)
    ks = [min(k, prior.n_components) for k in components]
    V = len(surface.vertices)
    err2, ref2, trip2, n_vec = np.zeros(len(ks)), 0.0, 0.0, 0
    for c, te in _centred_chunks(test, test_centres, surface):
        for ci, e in zip(c, te):
            e_err2, e_trip2 = chart_errors(prior, surface.chart(int(ci), radius, resolution), e, ks)
            err2 += e_err2
            trip2 += e_trip2
            ref2 += float((e**2).sum())
            n_vec += V
    chart_only = float(np.sqrt(trip2 / ref2)) if ref2 > 0 else 0.0
    rows = []
    for k, kk, e in zip(components, ks, err2):
        rows.append({"components": int(k), "used": kk, "rms_mm": 1000.0 * np.sqrt(e / n_vec) if n_vec else 0.0,
                     "relative": float(np.sqrt(e / ref2)) if ref2 > 0 else 0.0,
                     "test_rms_mm": 1000.0 * np.sqrt(ref2 / n_vec) if n_vec else 0.0, "chart_only": chart_only})
    return rows


def chart_reconstruction_by_kind(train, train_centres, train_kinds, test, test_centres, test_kinds, surface: ChartSurface, *,
                                 components=(5, 10, 20, 30, 50, 100), radius: float = 0.06, resolution: int = 61,
                                 min_train: int = 2) -> dict:
    """Held-out error of one chart prior PER CONTACT KIND (each built from its kind's training
    events and tested on its kind's test events; :func:`chart_reconstruction_curve` rows), and
    the error pooled over all tested kinds: relative = sqrt(Σ_k n_k·rms_k² / Σ_k n_k·test_rms_k²)
    (every event has the same vertex count, so this is the RMS error over all their vertices).
    Kinds with fewer than ``min_train`` training events or no test event are skipped.

    Returns {"kinds": {kind: rows}, "pooled": rows ({"components", "relative", "rms_mm"}),
    "skipped": [kind, ...]}. Arrays or datasets, as :func:`build_chart_prior` reads them."""
    from .pca import select_events

    train_kinds, test_kinds = np.asarray(train_kinds), np.asarray(test_kinds)
    rows_by_kind, skipped = {}, []
    for kind in sorted(set(train_kinds.tolist()) | set(test_kinds.tolist())):
        tr, te = train_kinds == kind, test_kinds == kind
        if tr.sum() < max(2, int(min_train)) or te.sum() == 0:
            skipped.append(kind)
            continue
        rows_by_kind[kind] = chart_reconstruction_curve(select_events(train, tr), np.asarray(train_centres)[tr], select_events(test, te),
                                                        np.asarray(test_centres)[te], surface, components=components,
                                                        radius=radius, resolution=resolution)
    pooled = []
    counts = {k: int((test_kinds == k).sum()) for k in rows_by_kind}
    for i, k in enumerate(components):
        err = sum(counts[kind] * rows[i]["rms_mm"] ** 2 for kind, rows in rows_by_kind.items())
        ref = sum(counts[kind] * rows[i]["test_rms_mm"] ** 2 for kind, rows in rows_by_kind.items())
        n = sum(counts.values())
        pooled.append({"components": int(k), "relative": float(np.sqrt(err / ref)) if ref > 0 else 0.0,
                       "rms_mm": float(np.sqrt(err / n)) if n else 0.0})
    return {"kinds": rows_by_kind, "pooled": pooled if rows_by_kind else [], "skipped": skipped}


def load_default_chart_prior() -> ChartPrior:
    """The shipped chart prior of the default procedural head (see docs/prior.md)."""
    if not DEFAULT_CHART_PRIOR_PATH.exists():
        raise FileNotFoundError(f"{DEFAULT_CHART_PRIOR_PATH}: the shipped chart prior is missing from this install")
    return ChartPrior.load(DEFAULT_CHART_PRIOR_PATH)
