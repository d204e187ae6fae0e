"""An independent finite-element reference for the tissue solvers: numpy and scipy, float64.

It shares nothing with the Warp solvers but the mesh and the material: the same per-tet energy
Ψ = V [μ |F − R|² + λ/2 (log J)²] (:mod:`warpavatar.kernels.fem`), its first Piola stress written
out again here, a Hessian taken by central differences of that stress in float64 (not the analytic
eigensystem the Warp solver uses), projected to be positive semi-definite by an eigen-decomposition
per tet, assembled into a sparse matrix and solved directly (SuperLU, symmetric ordering), and the indenter an exact
sphere with a stiff penalty. Newton with a backtracking line search runs until the largest net
force on a free particle is below ``force_tolerance``. Slow (about 17 s per Newton iteration on 10⁵ tets, one core), meant for
benchmarks and small test scenes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

__all__ = ["ReferenceResult", "solve_reference"]


def _polar(F: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(F)
    flip = np.linalg.det(U) * np.linalg.det(Vt) < 0
    U[flip, :, 2] *= -1.0
    return U @ Vt


def _cofactor(F: np.ndarray) -> np.ndarray:
    f1, f2, f3 = F[:, :, 0], F[:, :, 1], F[:, :, 2]
    return np.stack([np.cross(f2, f3), np.cross(f3, f1), np.cross(f1, f2)], axis=2)


def _stress(F, mu, lam):
    """First Piola stress ∂Ψ/∂F per unit rest volume [T, 3, 3]."""
    J = np.linalg.det(F)
    return 2.0 * mu[:, None, None] * (F - _polar(F)) + (lam * np.log(J) / J)[:, None, None] * _cofactor(F)


def _energy_density(F, mu, lam):
    S = F - _polar(F)
    J = np.linalg.det(F)
    return mu * np.einsum("tij,tij->t", S, S) + 0.5 * lam * np.log(J) ** 2


@dataclass
class ReferenceResult:
    """Positions [N, 3] m at equilibrium, the largest free-particle residual [N], the indenter
    force on the tissue [3] N, Newton iterations, wall seconds."""

    positions: np.ndarray
    residual_max: float
    contact_force: np.ndarray
    iterations: int
    seconds: float


def solve_reference(
    rest: np.ndarray,
    tets: np.ndarray,
    youngs_modulus,
    poisson_ratio,
    free: np.ndarray,
    *,
    sphere_centre=None,
    sphere_radius: float = 0.0,
    gravity=(0.0, 0.0, 0.0),
    density: float = 1000.0,
    start: np.ndarray | None = None,
    force_tolerance: float = 1.0e-7,
    max_iterations: int = 80,
    penalty: float = 1.0e4,
) -> ReferenceResult:
    """Static equilibrium of the tet mesh (``rest`` [N, 3], ``tets`` [T, 4]) with particles where
    ``free`` is False held at ``start`` (default: rest), pressed by a rigid frictionless sphere
    (optional) under gravity. ``youngs_modulus``, ``poisson_ratio``: scalars or per tet.
    ``penalty``: the sphere's stiffness on a particle as a multiple of its elastic stiffness."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    t0 = time.perf_counter()
    X = np.asarray(rest, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    N, T = len(X), len(tets)
    E = np.broadcast_to(np.asarray(youngs_modulus, dtype=np.float64), (T,))
    nu = np.broadcast_to(np.asarray(poisson_ratio, dtype=np.float64), (T,))
    mu = E / (2.0 * (1.0 + nu))
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    Dm = np.stack([X[tets[:, k]] - X[tets[:, 0]] for k in (1, 2, 3)], axis=2)
    vol = np.linalg.det(Dm) / 6.0
    if np.any(vol <= 0):
        raise ValueError("tets: expected positively oriented tets")
    Dm_inv = np.linalg.inv(Dm)
    # B [T, 4, 3]: shape-function gradients, F = Σ_a x_a ⊗ B[:, a]
    B = np.concatenate([-Dm_inv.sum(1, keepdims=True), Dm_inv], axis=1)
    mass = np.zeros(N)
    np.add.at(mass, tets.reshape(-1), np.repeat(vol * density / 4.0, 4))
    g = np.asarray(gravity, dtype=np.float64)
    free = np.asarray(free, dtype=bool)
    x = X.copy() if start is None else np.asarray(start, dtype=np.float64).copy()
    centre = None if sphere_centre is None else np.asarray(sphere_centre, dtype=np.float64)

    # sparsity: the 12 dofs of each tet
    dof = (3 * tets[:, :, None] + np.arange(3)).reshape(T, 12)
    rows = np.repeat(dof, 12, axis=1).reshape(-1)
    cols = np.tile(dof, (1, 12)).reshape(-1)
    free_dof = np.repeat(free, 3)
    idx = np.nonzero(free_dof)[0]

    def deformation(x):
        return np.einsum("tai,taj->tij", x[tets], B)

    # penalty stiffness: ``penalty`` × the particle's rest elastic stiffness (diagonal of K)
    diag_rest = np.zeros(N)
    np.add.at(diag_rest, tets.reshape(-1), (vol[:, None] * (2.0 * mu + lam)[:, None] * (B**2).sum(2)).reshape(-1))
    k_contact = penalty * diag_rest

    def contact(x):
        if centre is None:
            return 0.0, np.zeros((N, 3)), np.zeros((N, 3, 3))
        d = x - centre
        r = np.linalg.norm(d, axis=1)
        gap = r - sphere_radius
        act = (gap < 0) & free
        n = d / np.maximum(r, 1e-12)[:, None]
        e = 0.5 * np.sum(k_contact[act] * gap[act] ** 2)
        gr = np.zeros((N, 3))
        gr[act] = (k_contact[act] * gap[act])[:, None] * n[act]
        h = np.zeros((N, 3, 3))
        h[act] = k_contact[act, None, None] * np.einsum("ni,nj->nij", n[act], n[act])
        return e, gr, h

    def total(x):
        F = deformation(x)
        e = np.sum(vol * _energy_density(F, mu, lam)) - np.sum(mass[free] * (x[free] @ g))
        ec, grc, hc = contact(x)
        P = _stress(F, mu, lam) * vol[:, None, None]
        corner = np.einsum("tij,taj->tai", P, B)
        grad = np.zeros((N, 3))
        np.add.at(grad, tets.reshape(-1), corner.reshape(-1, 3))
        grad -= mass[:, None] * g
        grad += grc
        return e + ec, grad, F, hc, grc

    def hessian(F, hc):
        # ∂P/∂F by central differences of the stress (float64), 9 × 9 per tet, projected PSD
        h = 1.0e-6
        HF = np.empty((T, 9, 9))
        for k in range(9):
            dF = np.zeros((1, 3, 3))
            dF.reshape(9)[k] = h
            HF[:, :, k] = ((_stress(F + dF, mu, lam) - _stress(F - dF, mu, lam)) / (2 * h)).reshape(T, 9)
        HF = 0.5 * (HF + HF.transpose(0, 2, 1))
        w, Q = np.linalg.eigh(HF)
        HF = np.einsum("tik,tk,tjk->tij", Q, np.maximum(w, 0.0), Q) * vol[:, None, None]
        # dF_ij/dx_{a,k} = δ_ik B_aj: G [T, 9, 12]
        G = np.zeros((T, 3, 3, 4, 3))
        for i in range(3):
            G[:, i, :, :, i] = B.transpose(0, 2, 1)
        G = G.reshape(T, 9, 12)
        K = np.einsum("tpa,tpq,tqb->tab", G, HF, G)
        H = sp.coo_matrix((K.reshape(-1), (rows, cols)), shape=(3 * N, 3 * N)).tocsr()
        H = H + sp.block_diag(list(hc), format="csr")
        return H[idx][:, idx].tocsc()

    energy, grad, F, hc, grc = total(x)
    it = 0
    for it in range(1, max_iterations + 1):
        res = np.linalg.norm(grad[free], axis=1).max()
        if res < force_tolerance:
            it -= 1
            break
        H = hessian(F, hc)
        step = np.zeros(3 * N)
        # the matrix is symmetric: a symmetric ordering (minimum degree on A + Aᵀ) and diagonal
        # pivots fill in 2.6× less than the default COLAMD and factor 4× faster on a 10⁵-tet slab
        lu = spla.splu(H, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
        step[idx] = lu.solve(-grad.reshape(-1)[idx])
        d = step.reshape(N, 3)
        slope = float(np.sum(grad * d))
        alpha, accepted = 1.0, None
        for _ in range(40):
            xt = x + alpha * d
            Ft = deformation(xt)
            if np.linalg.det(Ft).min() > 0.0:  # the log-volume energy is undefined past inversion
                trial = total(xt)
                if trial[0] <= energy + 1.0e-4 * alpha * slope + 1.0e-12 * abs(energy):
                    accepted = (xt,) + trial
                    break
            alpha *= 0.5
        if accepted is None:
            break  # no descent left at float64 resolution: report the residual reached
        x, energy, grad, F, hc, grc = accepted
    res = float(np.linalg.norm(grad[free], axis=1).max())
    return ReferenceResult(x, res, -grc[free].sum(0), it, time.perf_counter() - t0)
