"""Quasi-static equilibrium of a :class:`~warpavatar.sims.tissue.TissueModel`: Newton's method
with a preconditioned conjugate-gradient solve, stopped by a force tolerance.

Why not XPBD for presses: a quasi-static press asks for the minimum of the elastic energy with the
hand held still. XPBD with a fixed number of Gauss-Seidel sweeps per step does not get there on a
tissue layer: at dt = 0.01 s the compliances α/(V dt²) are ~10⁻³ of the constraints' inverse-mass
terms, so each sweep projects the tets nearly rigidly towards their rest shape, and with the
multipliers reset every step the state it settles in balances the projections, not the forces
(measured on a 6 × 6 × 1 cm slab: 53–114 N left unbalanced on the free particles where the
reaction is ~1 N, a dent that does not depend on ν). Gauss-Seidel also needs O(n²) sweeps to carry
a load across n elements. This solver minimises

    Π(x) = Σ_tets Ψ(x) + Σ_particles [ k/2 min(0, d)² − m g·x ]

(Ψ: the same per-tet energy, :mod:`warpavatar.kernels.fem`; d: signed distance to a hand collider
minus the contact margin; k: a penalty stiffness, ``contact_stiffness`` × the particle's own
elastic stiffness; the penalty is smoothed to C² over ``contact_smoothing``), plus, with
``hand_samples``, the same penalty on points of the hand against the skin triangles they are under
and optional lagged friction on those (:mod:`warpavatar.kernels.fem`, hand-sample section), over
the free particles, with the kinematic (skull, pinned) particles where the control puts them:

1. gradient g and a Gauss-Newton Hessian H (positive semi-definite); hand-sample pairs are made
   afresh at the start of every iteration and held fixed within it;
2. H d = −g by conjugate gradients with a 3×3 block-Jacobi preconditioner, to a relative residual
   ``cg_tolerance``;
3. backtracking line search on Π (Armijo), refusing steps that take any tet below
   ``min_det`` × its rest volume (no inverted tets);

until the largest net force on any free particle, |∂Π/∂x_i|, is below ``force_tolerance`` [N].
:class:`EquilibriumReport` says what was reached. Copies are independent systems: every scalar of
the solve is per copy, copies that have converged stop moving, and a batched model gives each
copy the result of a single-copy model, bitwise.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..kernels import fem, pbd
from .skin_surface import SkinSurface
from .tissue import HandSurfaceSamples, TissueControl, TissueModel, TissueState

__all__ = ["SolverStatic", "EquilibriumReport"]


@dataclass
class EquilibriumReport:
    """What :meth:`SolverStatic.solve` reached, per copy (arrays of shape [copies]).

    ``residual_max`` [N]: the largest net force on a free particle; ``residual_total`` [N]: the
    sum of their magnitudes; ``converged``: residual_max <= the force tolerance;
    ``newton_iterations``, ``cg_iterations`` (summed over Newton iterations); ``energy`` [J];
    ``min_det``: the smallest tet volume ratio det F; ``penetration`` [m]: the deepest a particle
    sits inside a collider, or a hand sample inside the skin, beyond the contact margin; ``contact_force`` [copies, 3] N: what the
    colliders push on the tissue; ``support_force`` [copies, 3] N: what the kinematic particles
    (skull, pinned rim) push on it; ``seconds``: wall time of the solve."""

    converged: np.ndarray
    newton_iterations: np.ndarray
    cg_iterations: np.ndarray
    residual_max: np.ndarray
    residual_total: np.ndarray
    energy: np.ndarray
    min_det: np.ndarray
    penetration: np.ndarray
    contact_force: np.ndarray
    support_force: np.ndarray
    seconds: float


class SolverStatic:
    """Newton-PCG solver for the tissue's quasi-static equilibrium (module docstring).

    Args:
        model: the tissue model (any number of copies).
        force_tolerance: stop when every free particle's net force is below this [N].
        max_iterations: Newton iterations at most per :meth:`solve`.
        cg_tolerance: relative residual of each linear solve.
        max_cg_iterations: conjugate-gradient iterations at most per Newton iteration.
        contact_stiffness: penalty stiffness per particle, as a multiple of the particle's
            elastic stiffness at rest (the trace/3 of its diagonal block); a contact pushing with
            force f leaves the particle f/k inside, reported as ``penetration``.
        contact_margin: particles are kept this far outside colliders [m].
        contact_smoothing: the contact's force ramps up smoothly over this distance around the
            margin [m] (:func:`~warpavatar.kernels.fem.contact_penalty`).
        query_distance: colliders farther than this from a particle are ignored [m]; must exceed
            the deepest a particle can be inside a collider at the start of a solve.
        winding_number: inside test by winding number (open hand meshes, and any collider whose
            far points the angle-weighted normal may misclassify: a posed hand, :func:`simulate_press`).
        gravity: [m/s²] (default zero: the head carries the tissue's weight).
        min_det: line-search floor on every tet's volume ratio J = det F.
        check_every: conjugate-gradient iterations between convergence checks (host syncs).
        hand_samples: :class:`~warpavatar.sims.tissue.HandSurfaceSamples` of the colliders' mesh
            (every collider must share those faces): these points of the hand also push the skin
            triangles they are under (penalty as for particles, stiffness interpolated over the
            triangle), so a finger narrower than the skin's triangles cannot slip between its
            vertices. Paired with their closest triangle at the start of every Newton iteration.
        sample_band: samples farther outside the skin than this are not paired [m].
        friction: Coulomb coefficient of the hand samples on the skin (0: frictionless). Lagged
            as in incremental potential contact: each Newton iteration takes a pair's normal
            force from the pairing pose, and the skin point under a sample may slip against the
            hand, since the solve began (the hand's move of one substep), by ``friction_slip`` [m]
            before it slides (the smoothed static regime).
        pair_hysteresis: a sample keeps its triangle within a solve while its projection stays
            inside the triangle grown by this much in barycentric terms.
    """

    def __init__(
        self,
        model: TissueModel,
        *,
        force_tolerance: float = 1.0e-5,
        max_iterations: int = 60,
        cg_tolerance: float = 1.0e-2,
        max_cg_iterations: int = 4000,
        contact_stiffness: float = 300.0,
        contact_margin: float = 2.0e-4,
        contact_smoothing: float = 5.0e-5,
        query_distance: float = 0.02,
        winding_number: bool = False,
        gravity=(0.0, 0.0, 0.0),
        min_det: float = 0.05,
        check_every: int = 8,
        hand_samples: HandSurfaceSamples | None = None,
        sample_band: float = 1.0e-3,
        friction: float = 0.0,
        friction_slip: float = 1.0e-5,
        pair_hysteresis: float = 0.2,
    ):
        for name, value in (("force_tolerance", force_tolerance), ("cg_tolerance", cg_tolerance), ("contact_stiffness", contact_stiffness)):
            if not value > 0:
                raise ValueError(f"{name}: expected > 0, got {value}")
        if max_iterations < 1 or max_cg_iterations < 1 or check_every < 1:
            raise ValueError("max_iterations, max_cg_iterations and check_every: expected >= 1")
        self.model = model
        self.force_tolerance = float(force_tolerance)
        self.max_iterations = int(max_iterations)
        self.cg_tolerance = float(cg_tolerance)
        self.max_cg_iterations = int(max_cg_iterations)
        self.contact_margin = float(contact_margin)
        self.contact_smoothing = float(contact_smoothing)
        self.query_distance = float(query_distance)
        self.winding_number = bool(winding_number)
        self.gravity = wp.vec3(*[float(g) for g in gravity])
        self.min_det = float(min_det)
        self.check_every = int(check_every)
        m, dev = model, model.device
        N, T, C = m.particle_count, m.tet_count, m.copies

        # each particle's (tet, corner) pairs in a fixed order, for the gathers
        flat = m.tet_indices_np.reshape(-1).astype(np.int64)
        order = np.argsort(flat, kind="stable")
        start = np.searchsorted(flat[order], np.arange(N + 1)).astype(np.int32)
        self._incident_start = wp.array(start, dtype=wp.int32, device=dev)
        self._incident = wp.array(order.astype(np.int32), dtype=wp.int32, device=dev)
        # each copy's tets contiguously (the model stores them colour-major)
        self._tet_order = wp.array(np.argsort(m.tet_copy_np, kind="stable").astype(np.int32), dtype=wp.int32, device=dev)
        self._tet_copy = wp.array(m.tet_copy_np.astype(np.int32), dtype=wp.int32, device=dev)
        self._no_order = wp.zeros(1, dtype=wp.int32, device=dev)
        self._no_targets = wp.zeros(1, dtype=wp.vec3, device=dev)

        vec = lambda: wp.zeros(N, dtype=wp.vec3, device=dev)  # noqa: E731
        self._grad, self._r, self._z, self._p, self._hp, self._d, self._u0 = (vec() for _ in range(7))
        self._u, self._q = vec(), vec()  # the solve's variable (displacement from rest) and X + u
        self._u_start = vec()  # u when the solve began (friction's slip is measured from it)
        self._p_grad = vec()
        self._zero_vec = vec()
        self._p_hess = wp.zeros(N, dtype=wp.mat33, device=dev)
        self._diag = wp.zeros(N, dtype=wp.mat33, device=dev)
        self._diag_inv = wp.zeros(N, dtype=wp.mat33, device=dev)
        self._zero_mat = wp.zeros(N, dtype=wp.mat33, device=dev)
        self._p_energy = wp.zeros(N, dtype=wp.float64, device=dev)
        self._gap = wp.zeros(N, dtype=float, device=dev)
        self._scalar_items = wp.zeros(max(N, T), dtype=wp.float64, device=dev)
        self._tet_energy = wp.zeros(T, dtype=wp.float64, device=dev)
        self._corner = wp.zeros((T, 4), dtype=wp.vec3, device=dev)
        self._corner_block = wp.zeros((T, 4), dtype=wp.mat33, device=dev)
        self._cof = wp.zeros(T, dtype=wp.mat33, device=dev)
        self._det = wp.zeros(T, dtype=float, device=dev)
        self._twist = wp.zeros((T, 3), dtype=wp.mat33, device=dev)
        self._twist_coefficient = wp.zeros(T, dtype=wp.vec3, device=dev)
        self._partial_particles = wp.zeros((C, -(-m.particles_per_copy // fem.REDUCE_CHUNK)), dtype=wp.float64, device=dev)
        self._partial_tets = wp.zeros((C, -(-m.tets_per_copy // fem.REDUCE_CHUNK)), dtype=wp.float64, device=dev)
        self._copy_sum = wp.zeros(C, dtype=wp.float64, device=dev)

        # penalty stiffness: a multiple of each particle's elastic stiffness at rest
        self._stiffness = wp.zeros(N, dtype=float, device=dev)
        self._elastic_terms(self._u)  # at rest
        self._diagonal(include_contact=False)
        block = self._diag.numpy()
        k = np.trace(block, axis1=1, axis2=2) / 3.0 * float(contact_stiffness)
        self._stiffness.assign(k.astype(np.float32))

        # hand samples against skin triangles: pairs fixed per Newton iteration (kernels/fem.py)
        self.sample_band = float(sample_band)
        if friction < 0 or friction_slip <= 0:
            raise ValueError("friction: expected >= 0, friction_slip: expected > 0")
        self.friction = float(friction)
        self.friction_slip = float(friction_slip)
        self._last_point = None  # each sample thread's point at the previous solve's end (the hand's last pose)
        self._pair_face = None  # each sample thread's triangle at the last pairing (-1: none)
        self.pair_hysteresis = float(pair_hysteresis)
        self._skin = None if hand_samples is None or hand_samples.count == 0 else SkinSurface(model, hand_samples, query_distance)
        self._pairs = 0
        self._s_hess = wp.zeros(N, dtype=wp.mat33, device=dev)
        self._no_entries = wp.zeros(N + 1, dtype=wp.int32, device=dev)
        self._set_pairs(None)

    # -- building blocks -------------------------------------------------------------------
    def _launch(self, kernel, dim, inputs, outputs=()):
        wp.launch(kernel, dim=dim, inputs=inputs, outputs=list(outputs), device=self.model.device)

    def _elastic_terms(self, u: wp.array) -> None:
        m = self.model
        self._launch(fem.tet_energy_gradient, m.tet_count,
                     [u, m.tet_indices, m.tet_Dm_inv, m.tet_rest_volume, m.tet_compliance_volume, m.tet_compliance_deviatoric],
                     [self._tet_energy, self._corner, self._cof, self._det, self._twist, self._twist_coefficient])

    def _contact_terms(self, u: wp.array, control: TissueControl) -> None:
        m = self.model
        self._launch(fem.contact_penalty, m.particle_count,
                     [m.particle_q, u, m.particle_inv_mass, m.particle_mass, m.particle_collide, m.particle_copy, control.collider_ids,
                      self._stiffness, self.contact_margin, self.contact_smoothing, self.query_distance, int(self.winding_number), self.gravity],
                     [self._p_energy, self._p_grad, self._p_hess, self._gap])

    def _set_pairs(self, found: dict | None) -> None:
        """Install the hand-sample pairs (``found``: the numpy output of
        :func:`~warpavatar.kernels.fem.hand_sample_pairs` for the found ones, in thread order) and
        each particle's (pair, corner) entries in a fixed order, for the gathers."""
        dev, N = self.model.device, self.model.particle_count
        if found is None or len(found["particles"]) == 0:
            self._pairs = 0
            self._pair_arrays = None
            self._entry_start, self._entry = self._no_entries, self._no_entries
            self._s_hess.zero_()
            return
        P = len(found["particles"])
        corner_particle = found["particles"].reshape(-1).astype(np.int64)
        order = np.argsort(corner_particle, kind="stable")
        self._entry_start = wp.array(np.searchsorted(corner_particle[order], np.arange(N + 1)).astype(np.int32), dtype=wp.int32, device=dev)
        self._entry = wp.array(order.astype(np.int32), dtype=wp.int32, device=dev)
        self._pairs = P
        self._pair_arrays = dict(
            particles=wp.array(found["particles"], dtype=wp.vec3i, device=dev),
            weights=wp.array(found["weights"], dtype=wp.vec3, device=dev),
            normal=wp.array(found["normal"], dtype=wp.vec3, device=dev),
            point=wp.array(found["point"], dtype=wp.vec3, device=dev),
            hand_move=wp.array(found["hand_move"], dtype=wp.vec3, device=dev),
            normal_force=wp.zeros(P, dtype=float, device=dev),
            energy=wp.zeros(P, dtype=wp.float64, device=dev),
            force=wp.zeros(P, dtype=wp.vec3, device=dev),
            stiffness=wp.zeros(P, dtype=wp.mat33, device=dev),
            penalty=wp.zeros(P, dtype=wp.vec3, device=dev),
            gap=wp.zeros(P, dtype=float, device=dev),
            product=wp.zeros(P, dtype=wp.vec3, device=dev),
            copy=self.model.particle_copy_np[found["particles"][:, 0]],
            thread=found["thread"],
        )

    def _pair_hand_samples(self, q: wp.array, control: TissueControl, *, reset: bool = False) -> None:
        """Pair every hand sample near its copy's skin (positions ``q``) with its closest
        triangle, or the one it had, within the hysteresis (``reset``: forget those)."""
        sk = self._skin
        if sk is None:
            return
        m, dev = self.model, self.model.device
        total = m.copies * control.collider_ids.shape[1] * sk.samples
        sk.refresh(q)
        out = dict(particles=wp.zeros(total, dtype=wp.vec3i, device=dev), weights=wp.zeros(total, dtype=wp.vec3, device=dev),
                   normal=wp.zeros(total, dtype=wp.vec3, device=dev), point=wp.zeros(total, dtype=wp.vec3, device=dev))
        found = wp.zeros(total, dtype=wp.int32, device=dev)
        if reset or self._pair_face is None or self._pair_face.shape[0] != total:
            self._pair_face = wp.array(np.full(total, -1, dtype=np.int32), dtype=wp.int32, device=dev)
        face = wp.empty(total, dtype=wp.int32, device=dev)
        self._launch(fem.hand_sample_pairs, total,
                     [sk.mesh.id, q, sk.indices, sk.particle, control.collider_ids, sk.sample_face, sk.sample_uv, sk.lo, sk.hi,
                      self.sample_band + self.contact_margin, sk.grid, sk.spacing, sk.face_ring_start, sk.face_ring, self._pair_face,
                      self.pair_hysteresis],
                     [out["particles"], out["weights"], out["normal"], out["point"], found, face])
        self._pair_face = face
        keep = np.nonzero(found.numpy())[0]
        pairs = {k: v.numpy()[keep] for k, v in out.items()}
        pairs["thread"] = keep
        # friction's slip is measured against the hand's move since the solve began (from the
        # sample's point at the previous solve's end) and the skin's since then (self._u_start)
        before = pairs["point"] if self._last_point is None or len(self._last_point) != total else self._last_point[keep]
        pairs["hand_move"] = (pairs["point"] - before).astype(np.float32)
        self._set_pairs(pairs)
        if self._pairs and self.friction > 0:
            # the lagged normal force: |φ'| at the pairing pose (q = X + self._u)
            self._sample_terms(self._u, gather=False)
            pa = self._pair_arrays
            pa["normal_force"].assign(np.abs(pa["penalty"].numpy()[:, 1]).astype(np.float32))

    def _remember_hand_pose(self, control: TissueControl) -> None:
        """Keep every sample's current point: the next solve measures the hand's move from it."""
        sk = self._skin
        if sk is None:
            return
        m, dev = self.model, self.model.device
        total = m.copies * control.collider_ids.shape[1] * sk.samples
        points = wp.zeros(total, dtype=wp.vec3, device=dev)
        self._launch(fem.hand_sample_points, total, [control.collider_ids, sk.sample_face, sk.sample_uv], [points])
        self._last_point = points.numpy()

    def _sample_terms(self, u: wp.array, *, gather: bool = True) -> None:
        """Add the hand-sample pairs' energy and gradient to the particle terms; their Hessian
        diagonal blocks into ``self._s_hess`` (``gather=False``: the per-pair terms only)."""
        if self._pairs == 0:
            return
        m, pa = self.model, self._pair_arrays
        self._launch(fem.hand_sample_pair_terms, self._pairs,
                     [m.particle_q, u, self._u_start, pa["particles"], pa["weights"], pa["normal"], pa["point"], pa["hand_move"],
                      pa["normal_force"], self._stiffness,
                      self.contact_margin, self.contact_smoothing, self.friction, self.friction_slip],
                     [pa["energy"], pa["force"], pa["stiffness"], pa["penalty"], pa["gap"]])
        if gather:
            self._launch(fem.gather_hand_sample_terms, m.particle_count,
                         [self._entry_start, self._entry, pa["weights"], pa["energy"], pa["force"], pa["stiffness"]],
                         [self._p_energy, self._p_grad, self._s_hess])

    def _sample_penetration(self) -> np.ndarray:
        """The deepest hand sample inside the skin per copy [m] (0 when none)."""
        out = np.zeros(self.model.copies)
        if self._pairs:
            np.minimum.at(out, self._pair_arrays["copy"], self._pair_arrays["gap"].numpy().astype(np.float64))
        return np.maximum(0.0, -out)

    def _per_copy_sum(self, values: wp.array, *, tets: bool) -> wp.array:
        m = self.model
        partial = self._partial_tets if tets else self._partial_particles
        length = m.tets_per_copy if tets else m.particles_per_copy
        order = self._tet_order if tets else self._no_order
        self._launch(fem.chunk_sums, (m.copies, partial.shape[1]), [values, order, int(tets), length], [partial])
        out = wp.zeros(m.copies, dtype=wp.float64, device=m.device)
        self._launch(fem.sum_chunks, m.copies, [partial], [out])
        return out

    def _dot(self, a: wp.array, b: wp.array) -> wp.array:
        m = self.model
        self._launch(fem.free_dot, m.particle_count, [a, b, m.particle_inv_mass], [self._scalar_items])
        return self._per_copy_sum(self._scalar_items, tets=False)

    def _evaluate(self, u: wp.array, control: TissueControl) -> wp.array:
        """Π per copy at displacements ``u``; leaves X + u in ``self._q``, ∂Π/∂x in
        ``self._grad`` (all particles: the kinematic ones hold what their support must push) and
        the Hessian's ingredients cached."""
        m = self.model
        self._launch(fem.displacement_positions, m.particle_count, [m.particle_q, u], [self._q])
        self._elastic_terms(u)
        self._contact_terms(u, control)
        self._sample_terms(u)
        self._launch(fem.gather_corner_vectors, m.particle_count, [self._corner, self._incident_start, self._incident, self._p_grad], [self._grad])
        energy = self._per_copy_sum(self._tet_energy, tets=True)
        contact = self._per_copy_sum(self._p_energy, tets=False)
        return wp.array(energy.numpy() + contact.numpy(), dtype=wp.float64, device=m.device)

    def _diagonal(self, *, include_contact: bool = True) -> None:
        m = self.model
        self._launch(fem.tet_hessian_diagonal, m.tet_count,
                     [m.tet_Dm_inv, m.tet_rest_volume, m.tet_compliance_volume, m.tet_compliance_deviatoric, self._cof, self._twist,
                      self._twist_coefficient], [self._corner_block])
        self._launch(fem.gather_corner_blocks, m.particle_count,
                     [self._corner_block, self._incident_start, self._incident, self._p_hess if include_contact else self._zero_mat], [self._diag])
        if include_contact and self._pairs:
            self._launch(fem.add_blocks, m.particle_count, [self._s_hess], [self._diag])
        self._launch(fem.invert_blocks, m.particle_count, [self._diag, m.particle_inv_mass], [self._diag_inv])

    def _hessian_product(self, v: wp.array, out: wp.array) -> None:
        m = self.model
        self._launch(fem.tet_hessian_product, m.tet_count,
                     [v, m.tet_indices, m.tet_Dm_inv, m.tet_rest_volume, m.tet_compliance_volume, m.tet_compliance_deviatoric, self._cof,
                      self._twist, self._twist_coefficient], [self._corner])
        self._launch(fem.gather_corner_vectors, m.particle_count, [self._corner, self._incident_start, self._incident, self._zero_vec], [out])
        self._launch(fem.add_block_product, m.particle_count, [self._p_hess, v, m.particle_inv_mass], [out])
        if self._pairs:
            pa = self._pair_arrays
            self._launch(fem.hand_sample_pair_product, self._pairs, [v, pa["particles"], pa["weights"], pa["stiffness"]], [pa["product"]])
            self._launch(fem.gather_hand_sample_product, m.particle_count,
                         [self._entry_start, self._entry, pa["weights"], pa["product"], m.particle_inv_mass], [out])

    def _residual_stats(self):
        """(largest free-particle force, sum of their magnitudes, deepest gap) per copy, numpy."""
        m = self.model
        rmax = wp.zeros(m.copies, dtype=float, device=m.device)
        gmin = wp.zeros(m.copies, dtype=float, device=m.device)
        self._launch(fem.copy_extrema, m.particle_count, [self._grad, m.particle_inv_mass, m.particle_copy, self._gap], [rmax, gmin])
        self._launch(fem.free_norm, m.particle_count, [self._grad, m.particle_inv_mass], [self._scalar_items])
        total = self._per_copy_sum(self._scalar_items, tets=False)
        return rmax.numpy().astype(np.float64), total.numpy(), gmin.numpy().astype(np.float64)

    def _min_det(self) -> np.ndarray:
        m = self.model
        out = wp.array(np.full(m.copies, np.inf, dtype=np.float32), dtype=float, device=m.device)
        self._launch(fem.copy_min_det, m.tet_count, [self._det, self._tet_copy], [out])
        return out.numpy().astype(np.float64)

    def _linear_solve(self, active: np.ndarray) -> np.ndarray:
        """PCG on H d = −g for the ``active`` copies (d in ``self._d``); iterations per copy."""
        m, dev = self.model, self.model.device
        C, N = m.copies, m.particle_count
        self._d.zero_()
        self._launch(fem.negate_free, N, [self._grad, m.particle_inv_mass], [self._r])
        self._launch(fem.apply_blocks, N, [self._diag_inv, self._r], [self._z])
        wp.copy(self._p, self._z)
        rz = self._dot(self._r, self._z)
        r0 = np.sqrt(self._dot(self._r, self._r).numpy())
        running = active & (r0 > 0)
        flags = wp.array(running.astype(np.int32), dtype=wp.int32, device=dev)
        iterations = np.zeros(C, dtype=np.int64)
        alpha = wp.zeros(C, dtype=wp.float64, device=dev)
        beta = wp.zeros(C, dtype=wp.float64, device=dev)
        for k in range(self.max_cg_iterations):
            if not running.any():
                break
            self._hessian_product(self._p, self._hp)
            php = self._dot(self._p, self._hp)
            self._launch(fem.cg_coefficients, C, [rz, php, flags], [alpha])
            self._launch(fem.axpy_per_copy, N, [self._p, alpha, 1.0, m.particle_copy, m.particle_inv_mass], [self._d])
            self._launch(fem.axpy_per_copy, N, [self._hp, alpha, -1.0, m.particle_copy, m.particle_inv_mass], [self._r])
            iterations += running
            if (k + 1) % self.check_every == 0:
                rr = np.sqrt(self._dot(self._r, self._r).numpy())
                running = running & (rr > self.cg_tolerance * r0)
                flags.assign(running.astype(np.int32))
            self._launch(fem.apply_blocks, N, [self._diag_inv, self._r], [self._z])
            rz_new = self._dot(self._r, self._z)
            self._launch(fem.cg_coefficients, C, [rz_new, rz, flags], [beta])
            self._launch(fem.xpay_per_copy, N, [self._z, beta, m.particle_copy], [self._p])
            rz = rz_new
        return iterations

    # -- the solve ---------------------------------------------------------------------------
    def solve(self, state: TissueState, control: TissueControl | None = None) -> EquilibriumReport:
        """Move ``state.particle_q`` (in place) to the equilibrium with the kinematic particles
        and colliders of ``control``; velocities are zeroed."""
        t0 = time.perf_counter()
        m, dev = self.model, self.model.device
        C, N = m.copies, m.particle_count
        if control is None:
            control = m.control()
        q, u = state.particle_q, self._u
        targets = control.kinematic_targets
        self._launch(pbd.set_kinematic_positions, N,
                     [m.particle_q, m.particle_inv_mass, m.particle_copy, control.head_transforms,
                      targets if targets is not None else self._no_targets, 0 if targets is None else 1], [q])
        self._launch(fem.position_displacements, N, [m.particle_q, q], [u])
        wp.copy(self._u_start, u)
        self._pair_hand_samples(q, control, reset=True)
        energy = self._evaluate(u, control).numpy()
        newton = np.zeros(C, dtype=np.int64)
        cg = np.zeros(C, dtype=np.int64)
        stuck = np.zeros(C, dtype=bool)
        paired_here = True  # the pairs were made at the current pose
        for _ in range(self.max_iterations):
            if not paired_here:
                # re-pair at the new pose: the energy changes with the pairs, so re-evaluate
                self._pair_hand_samples(self._q, control)
                energy = self._evaluate(u, control).numpy()
                paired_here = True
            rmax, _, _ = self._residual_stats()
            active = (rmax > self.force_tolerance) & ~stuck
            if not active.any():
                break
            self._diagonal()
            cg += self._linear_solve(active)
            newton += active
            slope = self._dot(self._grad, self._d).numpy()  # φ'(0) per copy, < 0 for a descent direction
            active &= slope < 0
            stuck |= ~active & (rmax > self.force_tolerance)
            step = np.where(active, 1.0, 0.0)
            wp.copy(self._u0, u)
            accepted = ~active
            new_energy = energy.copy()
            for _ in range(30):
                self._launch(fem.step_positions, N, [self._u0, self._d, wp.array(np.where(accepted, 0.0, step), dtype=wp.float64, device=dev),
                                                     m.particle_copy, m.particle_inv_mass], [u])
                trial = self._evaluate(u, control).numpy()
                det_ok = self._min_det() > self.min_det
                # Armijo, with room for the float32 rounding of Π near convergence
                noise = 1.0e-7 * np.abs(energy)
                ok = det_ok & (trial <= energy + 1.0e-4 * step * slope + noise)
                newly = ok & ~accepted
                new_energy[newly] = trial[newly]
                accepted |= ok
                if accepted.all():
                    break
                step = np.where(accepted, step, 0.5 * step)
            failed = ~accepted
            stuck |= failed
            final_step = np.where(accepted & active, step, 0.0)
            self._launch(fem.step_positions, N, [self._u0, self._d, wp.array(final_step, dtype=wp.float64, device=dev),
                                                 m.particle_copy, m.particle_inv_mass], [u])
            energy = self._evaluate(u, control).numpy()
            paired_here = self._skin is None
        if not paired_here:
            self._pair_hand_samples(self._q, control)
            energy = self._evaluate(u, control).numpy()
        if self._skin is not None:
            self._remember_hand_pose(control)
        rmax, rtotal, gmin = self._residual_stats()
        wp.copy(q, self._q)
        state.particle_qd.zero_()
        grad = self._grad.numpy().astype(np.float64).reshape(C, m.particles_per_copy, 3)
        free = (m.particle_inv_mass_np > 0).reshape(C, m.particles_per_copy)
        mass = m.particle_mass_np.astype(np.float64).reshape(C, m.particles_per_copy, 1)
        p_grad = self._p_grad.numpy().astype(np.float64).reshape(C, m.particles_per_copy, 3)
        gravity = np.array([self.gravity[0], self.gravity[1], self.gravity[2]], dtype=np.float64)
        contact = -((p_grad + mass * gravity) * free[..., None]).sum(1)
        support = (grad * (~free)[..., None]).sum(1)
        return EquilibriumReport(
            converged=rmax <= self.force_tolerance,
            newton_iterations=newton,
            cg_iterations=cg,
            residual_max=rmax,
            residual_total=rtotal,
            energy=energy,
            min_det=self._min_det(),
            penetration=np.maximum(np.maximum(0.0, -gmin), self._sample_penetration()),
            contact_force=contact,
            support_force=support,
            seconds=time.perf_counter() - t0,
        )
