"""Conditioned contact priors: one chart prior per cluster of a kind's events, chosen by the
contact a fit tracks (:class:`ChartMixture`).

One linear basis per contact kind does not span kinds whose dents change with where and how
deep the hand presses (a palm on the cheekbone against one on the jaw's soft tissue; issue 4's
held-out table: palm_cheek 44.5 %, jaw_slide 58.4 % at 30 components). A mixture splits a kind's
events by their contact condition (:func:`contact_conditions`: the contact vertex's rest
position and the press depth, each scaled by its spread over the kind), k-means in that space
(:func:`cluster_conditions`), and builds a chart prior per cluster; a fit places the component
whose centroid is nearest its tracked contact (:meth:`ChartMixture.choose`) and records which."""

from __future__ import annotations

import pathlib
from dataclasses import dataclass

import numpy as np

from ..errors import UserError
from ..fileio import atomic_path
from .chart import PARAMETRISATION, ChartPrior

__all__ = ["contact_conditions", "cluster_conditions", "ChartMixture"]


def contact_conditions(head_vertices, contact_vertex, depth) -> np.ndarray:
    """Condition of each event [N, 4]: its contact vertex's rest position [m] and its press depth
    [m]. head_vertices [V, 3]; contact_vertex int [N]; depth [N] m."""
    v = np.asarray(head_vertices, dtype=np.float64)
    c = np.asarray(contact_vertex, dtype=np.int64).reshape(-1)
    d = np.asarray(depth, dtype=np.float64).reshape(-1)
    if len(c) != len(d):
        raise ValueError(f"contact_vertex, depth: expected equal lengths, got {len(c)} and {len(d)}")
    return np.concatenate([v[c], d[:, None]], axis=1)


# columns of contact_conditions scaled together: the position is one metric space (its three
# axes keep their proportions), the depth another
CONDITION_GROUPS = ((0, 1, 2), (3,))


def cluster_conditions(conditions, count: int, *, seed: int = 0, restarts: int = 8, groups=CONDITION_GROUPS):
    """k-means of conditions [N, C] scaled by group (``groups``: column tuples; each group divided
    by the RMS standard deviation of its columns over the N events, 1 where they have none): the
    lowest within-cluster sum of squares of ``restarts`` runs of scipy's k-means from k-means++
    starts (one run can settle in a local optimum). Returns (centroids [count, C] in the scaled
    space, scale [C], labels int [N])."""
    from scipy.cluster.vq import kmeans2

    x = np.asarray(conditions, dtype=np.float64)
    if x.ndim != 2 or len(x) < count or count < 1:
        raise ValueError(f"conditions: expected [N, C] with N >= count = {count}, got {list(x.shape)}")
    if sorted(c for g in groups for c in g) != list(range(x.shape[1])):
        raise ValueError(f"groups: expected every column of {x.shape[1]} once, got {groups}")
    scale = np.ones(x.shape[1])
    for g in groups:
        spread = float(np.sqrt(np.mean(x[:, list(g)].var(0))))
        scale[list(g)] = spread if spread > 0 else 1.0
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(max(int(restarts), 1)):
        centroids, labels = kmeans2(x / scale, int(count), iter=100, minit="++", seed=rng, missing="raise")
        sse = float(((x / scale - centroids[labels]) ** 2).sum())
        if best is None or sse < best[0]:
            best = (sse, centroids, labels)
    return best[1], scale, best[2].astype(np.int64)


@dataclass
class ChartMixture:
    """Chart priors of one contact kind's clusters: ``components`` [M] :class:`ChartPrior` (one
    radius and resolution), ``centroids`` [M, C] (conditions divided by ``scale`` [C]), ``kind``."""

    components: list
    centroids: np.ndarray
    scale: np.ndarray
    kind: str = ""

    def choose(self, condition) -> tuple[int, float]:
        """(index of the component nearest ``condition`` [C] in the scaled space, that distance)."""
        q = np.asarray(condition, dtype=np.float64).reshape(-1)
        if q.shape != (self.centroids.shape[1],):
            raise ValueError(f"condition: expected {self.centroids.shape[1]} values, got {q.size}")
        d = np.linalg.norm(self.centroids - q / self.scale, axis=1)
        j = int(d.argmin())
        return j, float(d[j])

    def save(self, path) -> None:
        """.npz: kind = "chart_mixture", parametrisation, radius, resolution, centroids, scale,
        contact_kind, component_count, and each component's PCA fields prefixed ``c<j>_``."""
        first = self.components[0]
        fields = {}
        for j, comp in enumerate(self.components):
            if comp.radius != first.radius or comp.resolution != first.resolution:
                raise ValueError("components: expected one chart radius and resolution")
            fields.update({f"c{j}_{name}": value for name, value in comp.npz_fields().items()})
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, kind=np.str_("chart_mixture"), parametrisation=np.str_(PARAMETRISATION), radius=np.float64(first.radius),
                         resolution=np.int64(first.resolution), centroids=self.centroids.astype(np.float64),
                         scale=self.scale.astype(np.float64), contact_kind=np.str_(self.kind),
                         component_count=np.int64(len(self.components)), **fields)

    @classmethod
    def load(cls, path) -> "ChartMixture":
        path = pathlib.Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such file")
        with np.load(path, allow_pickle=False) as z:
            if "kind" not in z.files or str(z["kind"]) != "chart_mixture":
                raise UserError(f"{path}: not a chart-prior mixture (no kind = 'chart_mixture')")
            if str(z["parametrisation"]) != PARAMETRISATION:
                raise UserError(f"{path}: mixture of {str(z['parametrisation'])!r} charts; this version decodes {PARAMETRISATION!r}")
            M, G = int(z["component_count"]), int(z["resolution"])
            centroids, scale = z["centroids"], z["scale"]
            if M < 1 or centroids.shape[0] != M or centroids.ndim != 2 or scale.shape != (centroids.shape[1],):
                raise UserError(f"{path}: expected centroids [{M}, C] and scale [C], got {list(centroids.shape)} and {list(scale.shape)}")
            if not (np.isfinite(centroids).all() and np.isfinite(scale).all() and (scale > 0).all()):
                raise UserError(f"{path}: centroids and scale: expected finite values, scale > 0")
            components = [ChartPrior.from_npz(_Prefixed(z, f"c{j}_"), float(z["radius"]), G, f"{path}: component {j}") for j in range(M)]
            return cls(components, centroids, scale, str(z["contact_kind"]))


class _Prefixed:
    """The fields of an opened .npz whose names start with ``prefix``, read without it."""

    def __init__(self, z, prefix: str):
        self._z, self._prefix = z, prefix
        self.files = [k[len(prefix):] for k in z.files if k.startswith(prefix)]

    def __getitem__(self, name):
        return self._z[self._prefix + name]
