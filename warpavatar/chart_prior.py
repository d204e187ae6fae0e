"""Contact-centred PCA prior: hand-press displacements in a chart around the contact point.

A per-vertex PCA of presses spread over the face needs many components, because a fingertip dent
(~1 cm) can sit anywhere on a cheek, chin or jaw and each placement is a different direction in
vertex space (measured with the simulator: 100 index pokes on one cheek, 30 components, 72 % of
the held-out RMS displacement left). The dent itself varies far less once it is seen from the
contact. So each event's displacement is resampled into a chart around its contact vertex:

* frame: the smoothed normal n at the contact vertex, t1 = the head's up axis (blended toward
  its forward axis where the normal points up or down, so the frame turns continuously) made
  tangent, t2 = n × t1;
* chart: a G × G grid over [−R, R]² in (t1, t2); each grid point is lifted along n onto the rest
  skin (first hit of a ray cast along −n from above), so the grid samples the per-vertex field
  by linear interpolation on the hit triangle;
* value: the displacement at that surface point in the local frame (t1, t2, n components).

The PCA of the charts (:class:`ChartPrior`) is placed back on a head at any contact vertex by
:meth:`ChartPrior.at_vertex`: every chart vertex of the head (a vertex the ray at its own chart
coordinates hits first) takes the bilinear grid value, rotated back to the head frame; the
result is a per-vertex :class:`~warpavatar.prior.PcaPrior` for that contact site (what the
avatar's contact blend shapes are supervised with). Vertices outside the chart get zero.

Units: metres; grids [G, G, 3] in the chart frame.
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass

import numpy as np

from .errors import UserError
from .fileio import atomic_path

__all__ = [
    "ChartSurface",
    "ContactChart",
    "ChartPrior",
    "contact_frame",
    "contact_points",
    "contact_vertex",
    "build_chart_prior",
    "chart_reconstruction_curve",
    "load_default_chart_prior",
    "DEFAULT_CHART_PRIOR_PATH",
]

DEFAULT_CHART_PRIOR_PATH = pathlib.Path(__file__).parent / "assets" / "contact_chart_prior_procedural.npz"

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
    hand_vertices [T, Vh, 3] m in the head's frame. Returns (vertex ids int64 [T], depth [T])."""
    import torch

    from .ops.mesh_sdf import mesh_sdf

    hv = np.asarray(head_vertices, dtype=np.float64)
    faces = np.asarray(head_faces, dtype=np.int64)
    hand = torch.as_tensor(np.asarray(hand_vertices), dtype=torch.float32)
    res = mesh_sdf(hand, torch.as_tensor(hv, dtype=torch.float32), torch.as_tensor(faces), max_distance=1.0)
    deepest = torch.argmin(res.sdf, dim=1)  # [T]
    rows = torch.arange(len(deepest))
    face = res.face_id[rows, deepest].numpy()
    if np.any(face < 0):
        raise ValueError("hand_vertices: no head surface within 1 m of the hand")
    closest = res.closest[rows, deepest].double().numpy()  # [T, 3]
    corners = faces[face]  # [T, 3]
    head = hv if hv.ndim == 3 else np.broadcast_to(hv, (len(face),) + hv.shape)
    corner_points = head[np.arange(len(face))[:, None], corners]  # [T, 3, 3]
    pick = np.argmin(np.linalg.norm(corner_points - closest[:, None], axis=2), axis=1)
    depth = -res.sdf[rows, deepest].double().numpy()
    return corners[np.arange(len(face)), pick], depth


def contact_vertex(head_vertices, head_faces, hand_vertices) -> int:
    """The contact point of one hand pose (hand_vertices [Vh, 3] m) on a head (head_vertices
    [V, 3] m, head_faces [F, 3]) as a head vertex id; see :func:`contact_points`."""
    return int(contact_points(head_vertices, head_faces, np.asarray(hand_vertices)[None])[0][0])


class ChartSurface:
    """A rest head prepared for charts: vertices [V, 3] m, faces [F, 3], smoothed vertex normals,
    and a Warp BVH for the ray casts. ``device``: Warp device of the casts."""

    def __init__(self, vertices, faces, *, device="cpu"):
        import warp as wp

        from .interop import init_warp
        from .sims.head_tissue import smoothed_vertex_normals

        init_warp()
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"vertices: expected shape [V, 3], got {list(self.vertices.shape)}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces: expected shape [F, 3], got {list(self.faces.shape)}")
        self.normals = smoothed_vertex_normals(self.vertices, self.faces)
        self.device = wp.get_device(device)
        self._points = wp.array(self.vertices.astype(np.float32), dtype=wp.vec3, device=self.device)
        self._indices = wp.array(self.faces.reshape(-1).astype(np.int32), dtype=wp.int32, device=self.device)
        self._mesh = wp.Mesh(points=self._points, indices=self._indices)
        self._charts: dict = {}

    def cast(self, origins, direction) -> tuple[np.ndarray, np.ndarray]:
        """First hits of rays from ``origins`` [M, 3] along one unit ``direction`` [3]:
        (face [M] int, −1 for a miss; barycentrics [M, 3] of the hit on that face)."""
        import warp as wp

        from .kernels.raycast import raycast_rays

        o = np.asarray(origins, dtype=np.float64)
        d = np.broadcast_to(np.asarray(direction, dtype=np.float64), o.shape)
        M = len(o)
        t = wp.zeros(M, dtype=float, device=self.device)
        face = wp.zeros(M, dtype=wp.int32, device=self.device)
        wp.launch(raycast_rays, dim=M, inputs=[self._mesh.id, wp.array(o.astype(np.float32), dtype=wp.vec3, device=self.device),
                                               wp.array(np.ascontiguousarray(d, dtype=np.float32), dtype=wp.vec3, device=self.device), 1.0],
                  outputs=[t, face], device=self.device)
        face = face.numpy().astype(np.int64)
        bary = np.zeros((M, 3))
        hit = face >= 0
        if hit.any():
            tri = self.vertices[self.faces[face[hit]]]
            p = o[hit] + t.numpy()[hit, None].astype(np.float64) * d[hit]
            bary[hit] = _barycentric(p, tri)
        return face, bary

    def chart(self, centre: int, radius: float, resolution: int) -> "ContactChart":
        """The chart of half-width ``radius`` [m] and ``resolution``² grid points at vertex
        ``centre`` (cached per arguments)."""
        key = (int(centre), float(radius), int(resolution))
        if key not in self._charts:
            self._charts[key] = ContactChart.build(self, *key)
        return self._charts[key]


def _barycentric(points, triangles) -> np.ndarray:
    """Barycentric weights [M, 3] of points [M, 3] in the planes of triangles [M, 3, 3]."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e0, e1, d = b - a, c - a, points - a
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    d20, d21 = (d * e0).sum(1), (d * e1).sum(1)
    den = np.where(np.abs(d00 * d11 - d01 * d01) > 0, d00 * d11 - d01 * d01, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return np.stack([1.0 - v - w, v, w], 1)


@dataclass
class ContactChart:
    """Sampling maps between a head's per-vertex fields and one chart.

    ``centre`` vertex id, ``frame`` rows (t1, t2, n) [3, 3], ``radius`` [m], ``resolution`` G.
    Grid → surface: ``grid_face`` [G·G] (−1: the ray missed), ``grid_bary`` [G·G, 3].
    Surface → grid: ``vertex_ids`` [M] of the chart's vertices (seen first from above at their
    own chart coordinates), ``vertex_uv`` [M, 2] their chart coordinates [m]."""

    centre: int
    frame: np.ndarray
    radius: float
    resolution: int
    grid_face: np.ndarray
    grid_bary: np.ndarray
    vertex_ids: np.ndarray
    vertex_uv: np.ndarray
    faces: np.ndarray

    # rays start this far above the tangent plane: above any skin within the chart
    LIFT = 0.1

    @classmethod
    def build(cls, surface: ChartSurface, centre: int, radius: float, resolution: int) -> "ContactChart":
        if not 0 <= centre < len(surface.vertices):
            raise ValueError(f"centre: expected a vertex id in [0, {len(surface.vertices)}), got {centre}")
        if radius <= 0 or resolution < 2:
            raise ValueError(f"radius, resolution: expected > 0 and >= 2, got {radius}, {resolution}")
        fr = contact_frame(surface.normals[centre])
        c = surface.vertices[centre]
        axis = np.linspace(-radius, radius, resolution)
        gu, gv = np.meshgrid(axis, axis, indexing="ij")
        uv = np.stack([gu.ravel(), gv.ravel()], 1)
        grid_face, grid_bary = surface.cast(c + uv @ fr[:2] + cls.LIFT * fr[2], -fr[2])
        rel = (surface.vertices - c) @ fr.T
        inside = np.nonzero((np.abs(rel[:, 0]) <= radius) & (np.abs(rel[:, 1]) <= radius))[0]
        face, bary = surface.cast(c + rel[inside, :2] @ fr[:2] + cls.LIFT * fr[2], -fr[2])
        hit = np.zeros(len(inside), dtype=bool)
        ok = face >= 0
        hit_point = np.einsum("mk,mkc->mc", bary[ok], surface.vertices[surface.faces[face[ok]]])
        # a vertex belongs to the chart when the ray at its chart coordinates lands on it (not
        # on skin above it, e.g. the nose in front of a cheek vertex)
        hit[ok] = np.linalg.norm(hit_point - surface.vertices[inside[ok]], axis=1) < 1e-4
        return cls(int(centre), fr, float(radius), int(resolution), grid_face, grid_bary, inside[hit], rel[inside[hit], :2],
                   surface.faces)

    def encode(self, displacement) -> np.ndarray:
        """Per-vertex displacement [..., V, 3] (head frame) → chart [..., G, G, 3] (chart frame).
        Grid points whose ray missed the head are 0."""
        d = np.asarray(displacement, dtype=np.float64)
        G = self.resolution
        out = np.zeros(d.shape[:-2] + (G * G, 3))
        hit = self.grid_face >= 0
        corners = d[..., self.faces[self.grid_face[hit]], :]  # [..., H, 3, 3]
        out[..., hit, :] = np.einsum("hk,...hkc->...hc", self.grid_bary[hit], corners) @ self.frame.T
        return out.reshape(d.shape[:-2] + (G, G, 3))

    def decode(self, chart, vertex_count: int) -> np.ndarray:
        """Chart [..., G, G, 3] → per-vertex displacement [..., V, 3] (bilinear; 0 off the chart)."""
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
        out[..., self.vertex_ids, :] = val @ self.frame
        return out


@dataclass
class ChartPrior:
    """PCA of contact charts: ``mean`` [G, G, 3] m, ``basis`` [K, G, G, 3] orthonormal as K
    vectors of length 3G², ``explained_variance`` [K] m², ``explained_variance_ratio`` [K],
    ``total_variance`` m², ``n_samples``, chart ``radius`` [m] and ``resolution`` G, ``source``."""

    mean: np.ndarray
    basis: np.ndarray
    explained_variance: np.ndarray
    explained_variance_ratio: np.ndarray
    total_variance: float
    n_samples: int
    radius: float
    resolution: int
    source: str = ""

    @property
    def n_components(self) -> int:
        return int(self.basis.shape[0])

    def project(self, charts) -> np.ndarray:
        """Coefficients [..., K] of charts [..., G, G, 3]."""
        x = np.asarray(charts, dtype=np.float64) - self.mean
        return x.reshape(*x.shape[:-3], -1) @ self.basis.reshape(self.n_components, -1).astype(np.float64).T

    def reconstruct(self, coeffs) -> np.ndarray:
        """Charts [..., G, G, 3] from coefficients [..., k] (k ≤ K: the leading ones)."""
        c = np.asarray(coeffs, dtype=np.float64)
        k = c.shape[-1]
        flat = c @ self.basis[:k].reshape(k, -1).astype(np.float64)
        return flat.reshape(*c.shape[:-1], *self.mean.shape) + self.mean

    def at_vertex(self, surface: ChartSurface, centre: int, n_components: int | None = None):
        """The prior placed at contact vertex ``centre`` of ``surface``: a per-vertex
        :class:`~warpavatar.prior.PcaPrior` (mean and basis decoded from the chart, basis
        re-orthonormalised over the head's vertices with the chart variances carried over, as in
        :meth:`~warpavatar.prior.PcaPrior.localized`)."""
        from .prior import PcaPrior, pca_of_linear_image

        k = self.n_components if n_components is None else min(int(n_components), self.n_components)
        chart = surface.chart(centre, self.radius, self.resolution)
        V = len(surface.vertices)
        decoded = chart.decode(self.basis[:k], V).reshape(k, -1)  # [k, 3V], not orthonormal on vertices
        basis, var = pca_of_linear_image(decoded, self.explained_variance[:k], k)
        if len(var) < 1:
            raise UserError(f"centre: the chart at vertex {centre} covers no head vertex")
        return PcaPrior.from_directions(chart.decode(self.mean, V), basis.reshape(-1, V, 3), var, self.total_variance,
                                        self.n_samples, f"{self.source} (chart prior at vertex {centre})")

    def save(self, path) -> None:
        """.npz: mean, basis, explained_variance, explained_variance_ratio (float32),
        total_variance, n_samples, radius, resolution (scalars), source (str), kind = "chart"."""
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, kind=np.str_("chart"), mean=self.mean.astype(np.float32), basis=self.basis.astype(np.float32),
                         explained_variance=self.explained_variance.astype(np.float32),
                         explained_variance_ratio=self.explained_variance_ratio.astype(np.float32),
                         total_variance=np.float64(self.total_variance), n_samples=np.int64(self.n_samples),
                         radius=np.float64(self.radius), resolution=np.int64(self.resolution), source=np.str_(self.source))

    @classmethod
    def load(cls, path) -> "ChartPrior":
        path = pathlib.Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such file")
        with np.load(path, allow_pickle=False) as z:
            if "kind" not in z.files or str(z["kind"]) != "chart":
                raise UserError(f"{path}: not a chart prior (no kind = 'chart')")
            mean, basis = z["mean"], z["basis"]
            G = int(z["resolution"])
            if mean.shape != (G, G, 3) or basis.ndim != 4 or basis.shape[1:] != mean.shape:
                raise UserError(f"{path}: expected mean [{G}, {G}, 3] and basis [K, {G}, {G}, 3], got {list(mean.shape)} and {list(basis.shape)}")
            return cls(mean, basis, z["explained_variance"], z["explained_variance_ratio"], float(z["total_variance"]),
                       int(z["n_samples"]), float(z["radius"]), G, str(z["source"]))


def build_chart_prior(displacements, centres, surface: ChartSurface, *, n_components: int, radius: float = 0.06,
                      resolution: int = 61, source: str = "") -> ChartPrior:
    """PCA of events [N, V, 3] (head frame) charted at their contact vertices ``centres`` [N]."""
    from .prior import build_pca

    d = np.asarray(displacements)
    centres = np.asarray(centres, dtype=np.int64)
    if d.ndim != 3 or d.shape[1:] != (len(surface.vertices), 3):
        raise UserError(f"displacements: expected shape [N, {len(surface.vertices)}, 3], got {list(d.shape)}")
    if centres.shape != (len(d),):
        raise UserError(f"centres: expected shape [{len(d)}], got {list(centres.shape)}")
    charts = np.stack([surface.chart(int(c), radius, resolution).encode(e) for c, e in zip(centres, d)])
    G = resolution
    p = build_pca(charts.reshape(len(d), G * G, 3), n_components, source=source)
    return ChartPrior(p.mean.reshape(G, G, 3), p.basis.reshape(-1, G, G, 3), p.explained_variance, p.explained_variance_ratio,
                      p.total_variance, p.n_samples, float(radius), int(resolution), source)


def chart_reconstruction_curve(train, train_centres, test, test_centres, surface: ChartSurface, *,
                               components=(5, 10, 20, 30, 50, 100), radius: float = 0.06, resolution: int = 61) -> list[dict]:
    """Held-out error of the chart prior, measured on the PER-VERTEX fields: each test event is
    charted at its contact vertex, projected onto the leading k components, decoded back to the
    head's vertices and compared with its own per-vertex displacement (so the chart's sampling
    loss counts as error). Rows as in :func:`warpavatar.prior.reconstruction_curve`, plus
    ``chart_only`` (the error of the chart round trip without any PCA truncation)."""
    test = np.asarray(test, dtype=np.float64)
    V = test.shape[1]
    prior = build_chart_prior(train, train_centres, surface, n_components=max(components), radius=radius, resolution=resolution)
    charts = [surface.chart(int(c), radius, resolution) for c in test_centres]
    coeffs = np.stack([prior.project(ch.encode(e)) for ch, e in zip(charts, test)])
    ref2 = float((test**2).sum())
    n_vec = test.shape[0] * V
    trip = np.stack([ch.decode(ch.encode(e), V) for ch, e in zip(charts, test)])
    chart_only = float(np.sqrt(((trip - test) ** 2).sum() / ref2)) if ref2 > 0 else 0.0
    rows = []
    for k in components:
        kk = min(k, prior.n_components)
        rec = np.stack([ch.decode(prior.reconstruct(c[:kk]), V) for ch, c in zip(charts, coeffs)])
        err2 = float(((rec - test) ** 2).sum())
        rows.append({"components": int(k), "used": kk, "rms_mm": 1000.0 * np.sqrt(err2 / n_vec),
                     "relative": float(np.sqrt(err2 / ref2)) if ref2 > 0 else 0.0, "test_rms_mm": 1000.0 * np.sqrt(ref2 / n_vec),
                     "chart_only": chart_only})
    return rows


def load_default_chart_prior() -> ChartPrior:
    """The shipped chart prior of the default procedural head (see docs/prior.md)."""
    if not DEFAULT_CHART_PRIOR_PATH.exists():
        raise FileNotFoundError(f"{DEFAULT_CHART_PRIOR_PATH}: the shipped chart prior is missing from this install")
    return ChartPrior.load(DEFAULT_CHART_PRIOR_PATH)
