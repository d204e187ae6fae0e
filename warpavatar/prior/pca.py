"""The PCA contact prior: a linear basis of hand-induced vertex displacements
(:class:`PcaPrior`, :func:`build_pca`), its held-out reconstruction curves, the shipped
default, DECAF import and the explained-variance / component pictures."""

from __future__ import annotations

import pathlib
from dataclasses import dataclass

import numpy as np

from ..errors import UserError
from ..fileio import atomic_path

__all__ = ["deformation_error", "DEFAULT_PRIOR_PATH", "FLAME_VERTEX_COUNT", "PcaPrior", "pca_of_linear_image", "event_count", "event_chunks", "select_events", "IncrementalPca", "streaming_rank", "build_pca", "project_errors", "reconstruction_curve", "event_sites", "site_reconstruction_curve", "import_decaf_deforms", "load_default_prior", "plot_explained_variance", "plot_components"]


DEFAULT_PRIOR_PATH = pathlib.Path(__file__).parents[1] / "assets" / "contact_prior_procedural.npz"
FLAME_VERTEX_COUNT = 5023


# -- PCA ----------------------------------------------------------------------------------------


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


def event_count(events) -> int:
    """N of ``events``: an array [N, V, 3] or a :class:`~warpavatar.prior.dataset.PriorDataset`."""
    return int(events.event_count) if hasattr(events, "chunks") else int(np.shape(events)[0])


def event_chunks(events, size: int = 256):
    """Yield dense float64 chunks [B, V, 3] of ``events`` in order: an array [N, V, 3] (one chunk:
    it is in memory already) or a :class:`~warpavatar.prior.dataset.PriorDataset` (decoded
    ``size`` events at a time, so no more than that is ever dense)."""
    if hasattr(events, "chunks"):
        for _, d in events.chunks(size=size):
            yield d.astype(np.float64)
    else:
        d = np.asarray(events)
        if d.ndim != 3 or d.shape[2] != 3:
            raise UserError(f"displacements: expected shape [N, V, 3], got {list(d.shape)}")
        yield d.astype(np.float64)


def select_events(events, mask):
    """The events where ``mask`` (bool [N]) is set, of the same type as ``events``."""
    m = np.asarray(mask, dtype=bool)
    return events.subset(np.nonzero(m)[0]) if hasattr(events, "chunks") else np.asarray(events)[m]


class IncrementalPca:
    """Principal directions of samples [P, 3] seen a chunk at a time.

    Each :meth:`update` merges a chunk into the kept directions as in incremental PCA (Ross et
    al. 2008): the kept directions scaled by their singular values, the chunk centred on its own
    mean and one row for the shift between the two means span the centred data of everything
    seen, and their SVD (from the Gram matrix of those few rows, in float64) gives the new
    directions. ``rank``: directions kept between chunks (None: all, and the result is the exact
    PCA; a bound keeps memory at (rank + chunk) × 3P, exact while no more samples than that have
    been seen, and otherwise truncates the spectrum's tail, which moves the leading directions
    little: tests/test_prior_dataset.py measures it). The mean and the total variance are always exact."""

    def __init__(self, point_count: int, *, rank: int | None = None):
        if rank is not None and rank < 1:
            raise ValueError(f"rank: expected None or >= 1, got {rank}")
        self.point_count, self.rank = int(point_count), rank
        self.n = 0
        self.mean = np.zeros(3 * self.point_count)
        self.scatter = 0.0  # Σ |x − mean|² over every sample seen
        self.directions = np.zeros((0, 3 * self.point_count))  # orthonormal rows
        self.singular_values = np.zeros(0)

    def update(self, samples) -> None:
        """Add samples [B, P, 3] (m)."""
        x = np.asarray(samples, dtype=np.float64)
        if x.ndim != 3 or x.shape[1:] != (self.point_count, 3):
            raise ValueError(f"samples: expected shape [B, {self.point_count}, 3], got {list(x.shape)}")
        B = len(x)
        if B == 0:
            return
        x = x.reshape(B, -1)
        chunk_mean = x.mean(0)
        rows = x - chunk_mean
        n = self.n
        shift = np.sqrt(n * B / (n + B)) * (self.mean - chunk_mean)
        self.scatter += float((rows**2).sum()) + float(shift @ shift)
        if n:
            rows = np.vstack([self.singular_values[:, None] * self.directions, rows, shift[None]])
        self.mean = (n * self.mean + B * chunk_mean) / (n + B)
        self.n = n + B
        w, u = np.linalg.eigh(rows @ rows.T)
        w, u = w[::-1], u[:, ::-1]
        keep = int((w > max(w[0], 0.0) * 1e-12).sum()) if w[0] > 0 else 0
        if self.rank is not None:
            keep = min(keep, self.rank)
        s = np.sqrt(w[:keep])
        raw = (u[:, :keep].T @ rows) / s[:, None]  # unit rows, orthogonal up to rounding
        q, _ = np.linalg.qr(raw.T)  # re-orthonormalise, keeping the order
        signs = np.sign(np.einsum("ij,ij->j", q, raw.T))
        self.directions = (q * np.where(signs == 0, 1.0, signs)).T
        self.singular_values = s

    def prior(self, n_components: int, *, source: str = "") -> "PcaPrior":
        """The leading ``n_components`` (at most N − 1, the rank of centred data) as a float32
        :class:`PcaPrior`: variances 1/(N − 1) normalised, ratios against the exact total."""
        N = self.n
        if N < 2:
            raise UserError(f"displacements: need at least 2 samples, got {N}")
        if n_components < 1:
            raise UserError(f"n_components: expected >= 1, got {n_components}")
        k = int(min(n_components, N - 1, len(self.singular_values)))
        if k < 1:
            raise UserError("displacements: all samples are equal (no variance)")
        var = self.singular_values[:k] ** 2 / (N - 1)
        total = self.scatter / (N - 1)
        P = self.point_count
        return PcaPrior(
            mean=self.mean.reshape(P, 3).astype(np.float32),
            basis=self.directions[:k].reshape(k, P, 3).astype(np.float32),
            explained_variance=var.astype(np.float32),
            explained_variance_ratio=(var / total if total > 0 else np.zeros(k)).astype(np.float32),
            total_variance=total,
            n_samples=N,
            source=source,
        )


def streaming_rank(n_components: int) -> int:
    """Directions :class:`IncrementalPca` keeps when a prior of ``n_components`` is built from a
    dataset read in chunks: twice as many (at least 64 more), so the truncated tail stays far
    below the components that are kept."""
    return max(2 * int(n_components), int(n_components) + 64)


def build_pca(displacements, n_components: int, *, source: str = "", chunk: int = 256) -> PcaPrior:
    """PCA of displacements (m): the top ``n_components`` principal directions.

    ``displacements``: an array [N, V, 3] — one :class:`IncrementalPca` update over all of it, the
    exact PCA from the N × N Gram matrix of the centred data in float64 (N is a few thousand at
    most, 3V tens of thousands: far cheaper than an SVD of N × 3V) — or a
    :class:`~warpavatar.prior.dataset.PriorDataset`, read ``chunk`` events at a time and kept to
    :func:`streaming_rank` directions between chunks (exact up to that many events).
    ``n_components`` is capped at N − 1 (the rank of centred data)."""
    if n_components < 1:
        raise UserError(f"n_components: expected >= 1, got {n_components}")
    acc = None
    for d in event_chunks(displacements, chunk):
        if acc is None:
            acc = IncrementalPca(d.shape[1], rank=streaming_rank(n_components) if hasattr(displacements, "chunks") else None)
        acc.update(d)
    if acc is None:
        raise UserError("displacements: need at least 2 samples, got 0")
    return acc.prior(n_components, source=source)


def _curve_rows(components, used, err2, ref2, n_vec) -> list[dict]:
    return [{"components": int(k), "used": int(u), "rms_mm": 1000.0 * np.sqrt(e / n_vec) if n_vec else 0.0,
             "relative": float(np.sqrt(e / ref2)) if ref2 > 0 else 0.0, "test_rms_mm": 1000.0 * np.sqrt(ref2 / n_vec) if n_vec else 0.0}
            for k, u, e in zip(components, used, err2)]


def project_errors(prior: PcaPrior, test, ks) -> np.ndarray:
    """Σ over ``test`` [M, V, 3] of the squared reconstruction error with the leading k components, per k."""
    coeffs = prior.project(test)
    return np.array([float(((prior.reconstruct(coeffs[..., :k]) - test) ** 2).sum()) for k in ks])


def reconstruction_curve(train, test, components=(5, 10, 20, 30, 50, 100)) -> list[dict]:
    """Held-out error: PCA of ``train``, reconstruct ``test`` with the leading k components for
    each k (arrays [N, V, 3] or datasets, see :func:`build_pca`); rows {components, used, rms_mm,
    relative, test_rms_mm} (k capped at the rank)."""
    prior = build_pca(train, max(components))
    ks = [min(k, prior.n_components) for k in components]
    err2, ref2, n_vec = np.zeros(len(ks)), 0.0, 0
    for te in event_chunks(test):
        err2 += project_errors(prior, te, ks)
        ref2 += float((te**2).sum())
        n_vec += te.shape[0] * te.shape[1]
    return _curve_rows(components, ks, err2, ref2, n_vec)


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
    than 2 training events reconstruct their test events as zero). Arrays or datasets, as
    :func:`build_pca` reads them."""
    train_sites, test_sites = np.asarray(train_sites).astype(str), np.asarray(test_sites).astype(str)
    err2 = np.zeros(len(components))
    used = np.zeros(len(components), dtype=np.int64)
    ref2, n_vec = 0.0, 0
    for site in np.unique(test_sites):
        tr = train_sites == site
        prior = build_pca(select_events(train, tr), min(max(components), int(tr.sum()) - 1)) if tr.sum() >= 2 else None
        ks = [min(k, prior.n_components) for k in components] if prior is not None else [0] * len(components)
        used = np.maximum(used, ks)
        for te in event_chunks(select_events(test, test_sites == site)):
            ref2 += float((te**2).sum())
            n_vec += te.shape[0] * te.shape[1]
            err2 += project_errors(prior, te, ks) if prior is not None else float((te**2).sum())
    return _curve_rows(components, used, err2, ref2, n_vec)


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

    from ..fileio import write_png
    from ..viz import orbit_cameras, render_meshes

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
