"""XPBD solver for :class:`~warpavatar.sims.tissue.TissueModel`, and a quasi-static press driver.

One :meth:`SolverXPBD.step`:

1. predict free particles x* = x + dt (v + dt g) (gravity off by default: the head is supported);
   kinematic (skull) particles go to the head transform or to the explicit targets;
2. reset the Lagrange multipliers, then ``iterations`` times: project the stable Neo-Hookean tet
   constraints (coupled deviatoric + hydrostatic 2×2 solve per tet) colour by colour, then push
   hand-surface samples out of the skin triangles (when ``hand_samples`` are given: the skin of
   every copy sits in one shared, refitted BVH), then push particles out of the hand colliders
   (contact margin, optional Coulomb friction against the hand surface motion);
3. v = (x − x_start) / dt, damped by ``max(0, 1 − damping · dt)``.

Determinism: the tet sweep is Gauss-Seidel over a graph colouring (tets of one colour share no
free particle), particle contacts write only their own particle, and the hand-sample pushes onto
shared skin vertices are summed with integer (fixed-point) atomics, which are exact and order
independent; so results are bitwise reproducible on CPU and GPU for a given input. On CPU, where Warp runs a launch's
threads serially, all colours go in one launch (identical result, far fewer launches); on GPU one
launch per colour. Copies never share particles, so a batched model gives per copy the result
of a single-copy model, bitwise, also with hand samples: the shared skin BVH (copies shifted
apart) only finds a near triangle, and the closest one is chosen again among its vertex
neighbours in the copy's own unshifted coordinates. (Without that second choice the shift's
float rounding flipped near-ties and copies drifted up to 60 µm from single runs.)
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import pbd
from .skin_surface import SkinSurface
from .tissue import HandCollider, HandSurfaceSamples, TissueControl, TissueModel, TissueState, hand_surface_samples

__all__ = ["SolverXPBD", "simulate_press"]


class SolverXPBD:
    """Extended position-based dynamics for soft tissue.

    Args:
        model: the tissue model.
        iterations: constraint sweeps per step.
        damping: velocity damping rate [1/s]; ``damping · dt >= 1`` zeroes velocities each step
            (quasi-static stepping).
        gravity: [m/s²] (default zero: the head's own support carries the tissue's weight).
        contact_margin: particles are kept this far outside colliders [m].
        friction: Coulomb coefficient against the collider surface (0: frictionless).
        query_distance: colliders farther than this from a particle are ignored [m]; must exceed
            the deepest a particle can get inside a collider within one step (the finger radius).
        winding_number: inside test by winding number (open hand meshes; colliders must be built
            with ``winding_number=True``) instead of angle-weighted normals.
        color_launches: one launch per colour even on CPU (on GPU always).
        hand_samples: :class:`~warpavatar.sims.tissue.HandSurfaceSamples` of the colliders' mesh
            (every collider must share those faces): these points of the hand push the skin
            triangles they get under, so a finger cannot slip between skin vertices. None: only
            skin vertices collide (a coarse skin then tents around a narrow finger).
    """

    def __init__(
        self,
        model: TissueModel,
        *,
        iterations: int = 10,
        damping: float = 10.0,
        gravity=(0.0, 0.0, 0.0),
        contact_margin: float = 2.0e-4,
        friction: float = 0.0,
        query_distance: float = 0.02,
        winding_number: bool = False,
        color_launches: bool | None = None,
        hand_samples: HandSurfaceSamples | None = None,
    ):
        if iterations < 1:
            raise ValueError(f"iterations: expected >= 1, got {iterations}")
        self.model = model
        self.iterations = int(iterations)
        self.damping = float(damping)
        self.gravity = wp.vec3(*[float(g) for g in gravity])
        self.contact_margin = float(contact_margin)
        self.friction = float(friction)
        self.query_distance = float(query_distance)
        self.winding_number = bool(winding_number)
        device = model.device
        if color_launches is None:
            color_launches = not device.is_cpu
        self.tet_ranges = model.tet_color_ranges if color_launches else [(0, model.tet_count)]
        self._q_start = wp.zeros(model.particle_count, dtype=wp.vec3, device=device)
        self._lambda = wp.zeros(model.tet_count, dtype=wp.vec2, device=device)
        self._no_targets = wp.zeros(1, dtype=wp.vec3, device=device)
        self._skin = None if hand_samples is None or hand_samples.count == 0 else SkinSurface(model, hand_samples, self.query_distance)

    def select_hand_samples(self, state: TissueState, control: TissueControl, *, reset: bool = True) -> int:
        """Restrict the hand-sample contact to samples within ``query_distance`` of the skin
        with the colliders where they are now (``reset=False``: add to the last selection, e.g.
        for the end pose of a move). Returns the number selected. Why: most of a hand is far
        from the face, and each step would otherwise query the skin BVH from every sample of
        every copy. The selection must cover every pose the hand takes until the next call
        (:func:`simulate_press` selects with the start and end pose of each frame's move)."""
        sk = self._skin
        if sk is None:
            return 0
        m, dev = self.model, self.model.device
        K = control.collider_ids.shape[1]
        total = m.copies * K * sk.samples
        if reset or sk.flags is None or sk.flags.shape[0] != total:
            sk.flags = wp.zeros(total, dtype=wp.int32, device=dev)
        sk.refresh(state.particle_q)
        wp.launch(pbd.flag_hand_samples_near_skin, dim=total,
                  inputs=[sk.mesh.id, control.collider_ids, sk.sample_face, sk.sample_uv, sk.lo, sk.hi,
                          self.query_distance, sk.grid, sk.spacing],
                  outputs=[sk.flags], device=dev)
        ids = np.nonzero(sk.flags.numpy())[0].astype(np.int32)
        sk.active = wp.array(ids, dtype=wp.int32, device=dev)
        sk.active_total = total
        return int(len(ids))

    def _push_skin_from_hand(self, q: wp.array, control: TissueControl, dt: float) -> None:
        m, sk, dev = self.model, self._skin, self.model.device
        K = control.collider_ids.shape[1]
        total = m.copies * K * sk.samples
        if sk.active is None or sk.active_total != total:
            sk.active = wp.array(np.arange(total, dtype=np.int32), dtype=wp.int32, device=dev)
            sk.active_total = total
        if sk.active.shape[0] == 0:
            return
        sk.refresh(q)
        wp.launch(
            pbd.push_skin_from_hand_samples,
            dim=sk.active.shape[0],
            inputs=[sk.mesh.id, q, sk.indices, sk.particle, m.particle_inv_mass, control.collider_ids,
                    sk.sample_face, sk.sample_uv, sk.active, sk.lo, sk.hi, self._q_start, self.contact_margin,
                    self.query_distance, self.friction, dt, sk.grid, sk.spacing, sk.face_ring_start, sk.face_ring],
            outputs=[sk.accumulator],
            device=dev,
        )
        wp.launch(pbd.apply_skin_push, dim=m.copies * m.skin_vertex_count, inputs=[sk.particle], outputs=[sk.accumulator, q], device=dev)

    def step(self, state_in: TissueState, state_out: TissueState, control: TissueControl | None, dt: float) -> None:
        """Advance ``state_in`` by ``dt`` [s] into ``state_out`` (may be the same object)."""
        m = self.model
        dev = m.device
        if control is None:
            control = m.control()
        n = m.particle_count
        q = state_out.particle_q
        wp.launch(
            pbd.predict_positions,
            dim=n,
            inputs=[state_in.particle_q, state_in.particle_qd, m.particle_inv_mass, self.gravity, dt],
            outputs=[self._q_start, q],
            device=dev,
        )
        targets = control.kinematic_targets
        wp.launch(
            pbd.set_kinematic_positions,
            dim=n,
            inputs=[
                m.particle_q,
                m.particle_inv_mass,
                m.particle_copy,
                control.head_transforms,
                targets if targets is not None else self._no_targets,
                0 if targets is None else 1,
            ],
            outputs=[q],
            device=dev,
        )
        self._lambda.zero_()
        has_colliders = any(len(c) for c in control.colliders) if control.colliders else True
        for _ in range(self.iterations):
            for start, end in self.tet_ranges:
                wp.launch(
                    pbd.solve_tets_neo_hookean,
                    dim=end - start,
                    inputs=[
                        m.tet_indices,
                        m.tet_Dm_inv,
                        m.tet_rest_volume,
                        m.tet_compliance_volume,
                        m.tet_compliance_deviatoric,
                        m.particle_inv_mass,
                        dt,
                        start,
                    ],
                    outputs=[q, self._lambda],
                    device=dev,
                )
            if has_colliders and self._skin is not None:
                self._push_skin_from_hand(q, control, dt)
            if has_colliders:
                wp.launch(
                    pbd.collide_particles_mesh,
                    dim=n,
                    inputs=[
                        self._q_start,
                        m.particle_inv_mass,
                        m.particle_collide,
                        m.particle_copy,
                        control.collider_ids,
                        self.contact_margin,
                        self.query_distance,
                        self.friction,
                        dt,
                        int(self.winding_number),
                    ],
                    outputs=[q],
                    device=dev,
                )
        wp.launch(
            pbd.update_velocities,
            dim=n,
            inputs=[q, self._q_start, dt, max(0.0, 1.0 - self.damping * dt)],
            outputs=[state_out.particle_qd],
            device=dev,
        )


def simulate_press(
    model: TissueModel,
    hand_frames,
    hand_faces,
    *,
    substeps: int = 10,
    iterations: int = 10,
    dt: float = 0.01,
    settle_steps: int = 200,
    settle_tolerance: float = 1.0e-6,
    friction: float = 0.5,
    contact_margin: float = 2.0e-4,
    winding_number: bool = True,
    hand_sample_spacing: float | None = 0.002,
    state: TissueState | None = None,
    solver: str = "xpbd",
    force_tolerance: float = 1.0e-5,
    reports: list | None = None,
    newton_iterations: int = 60,
) -> np.ndarray:
    """Quasi-static skin response to a kinematic hand, frame by frame.

    For every frame the hand moves linearly from its previous vertices to the frame's over
    ``substeps`` solver steps (velocities zeroed each step), then the hand holds still for up to
    ``settle_steps`` more steps until no skin particle moves more than ``settle_tolerance`` [m]
    in a step.

    Args:
        model: tissue model with ``copies`` C.
        hand_frames: hand vertices in the head frame [frames, Vh, 3] m (the same hand for every
            copy) or [frames, C, Vh, 3] (one hand per copy). The tissue starts at rest with the
            hand at frame 0's vertices (frame 0 should not touch, or touches from rest).
        hand_faces: [Fh, 3] int, wound outward.
        substeps, iterations, dt: solver steps per frame, sweeps per step, step length [s].
        settle_steps, settle_tolerance: extra steps per frame and the stop criterion [m].
        hand_sample_spacing: [m] spacing of the hand-surface samples that push skin triangles
            (:func:`~warpavatar.sims.tissue.hand_surface_samples`); None: skin vertices only.
        friction, contact_margin, winding_number: see :class:`SolverXPBD`. Friction defaults to
            0.5 (finger on skin): without it a finger tip pressing a vertex of a coarse skin can
            make the vertex slip around the tip instead of denting. ``winding_number`` (default
            True, both solvers): both reach every particle within their 2 cm query distance of
            the hand, and Warp's angle-weighted-normal sign was measured wrong there: a skin
            particle 17 mm outside a posed palm classified inside, pushed with 836 N by the
            static solver (its press stalled at 6e-3 N) and projected onto the palm by XPBD (a
            13.6 mm spike in a press whose dent is 3.8 mm; docs/tissue.md); the winding number
            classifies as trimesh does. The shipped priors were simulated with the normal sign.
        state: start state (default: the rest state); updated in place.
        solver: "xpbd" (the steps above) or "static": each of the ``substeps`` hand poses of a
            frame's move is solved to equilibrium by :class:`~warpavatar.sims.static.SolverStatic`
            until every free particle's net force is below ``force_tolerance`` [N] (no settle
            steps; ``iterations``, ``dt``, ``settle_*`` unused), with the same hand samples;
            friction acts through the hand samples only (none without them); each solve stops
            after at most ``newton_iterations`` Newton iterations.
        reports: when a list, the static solver's :class:`~warpavatar.sims.static.EquilibriumReport`
            of each frame's last pose is appended to it.

    Returns:
        skin displacement from rest [frames, V, 3] m when C == 1, else [frames, C, V, 3].
    """
    frames = np.asarray(hand_frames, dtype=np.float32)
    C = model.copies
    if frames.ndim == 3:
        frames = np.repeat(frames[:, None], C, axis=1)
    if frames.ndim != 4 or frames.shape[1] != C or frames.shape[3] != 3:
        raise ValueError(f"hand_frames: expected shape [frames, Vh, 3] or [frames, {C}, Vh, 3], got {list(np.shape(hand_frames))}")
    if solver == "static":
        return _press_static(model, frames, hand_faces, substeps=substeps, contact_margin=contact_margin, winding_number=winding_number,
                             hand_sample_spacing=hand_sample_spacing, friction=friction, force_tolerance=force_tolerance, state=state,
                             reports=reports, newton_iterations=newton_iterations)
    if solver != "xpbd":
        raise ValueError(f"solver: expected 'xpbd' or 'static', got {solver!r}")
    solver = SolverXPBD(
        model,
        iterations=iterations,
        damping=1.0 / dt,
        contact_margin=contact_margin,
        friction=friction,
        winding_number=winding_number,
        hand_samples=None if hand_sample_spacing is None else hand_surface_samples(frames[0, 0], hand_faces, spacing=hand_sample_spacing),
    )
    control, hands, state, skin, rest, out = _press_setup(model, frames, hand_faces, winding_number, state)
    prev = frames[0]
    for f in range(len(frames)):
        # hand samples near the skin at the move's end and start pose (the move is a straight
        # blend between them, shorter than the query distance per frame in practice)
        for c in range(C):
            hands[c].update(frames[f, c], None)
        solver.select_hand_samples(state, control, reset=True)
        for c in range(C):
            hands[c].update(prev[c], None)
        solver.select_hand_samples(state, control, reset=False)
        for s in range(substeps):
            alpha = (s + 1) / substeps
            for c in range(C):
                hands[c].update(prev[c] + (frames[f, c] - prev[c]) * alpha, dt)
            solver.step(state, state, control, dt)
        for c in range(C):
            hands[c].update(frames[f, c], None)
        last = state.particle_q.numpy()[skin]
        for _ in range(settle_steps):
            solver.step(state, state, control, dt)
            now = state.particle_q.numpy()[skin]
            moved = float(np.max(np.abs(now - last)))
            last = now
            if moved < settle_tolerance:
                break
        out[f] = (last - rest).reshape(C, model.skin_vertex_count, 3)
        prev = frames[f]
    return out[:, 0] if C == 1 else out


def _press_setup(model, frames, hand_faces, winding_number, state):
    """What both press paths start from: a control with one hand collider per copy at frame 0,
    the state (rest by default), the skin particle ids, their rest positions and the output."""
    C = model.copies
    control = model.control()
    hands = []
    for c in range(C):
        hand = HandCollider(frames[0, c], hand_faces, device=model.device, winding_number=winding_number)
        control.set_colliders(c, hand)
        hands.append(hand)
    if state is None:
        state = model.state()
    skin = np.concatenate([np.arange(model.skin_vertex_count) + c * model.particles_per_copy for c in range(C)])
    out = np.zeros((len(frames), C, model.skin_vertex_count, 3), dtype=np.float32)
    return control, hands, state, skin, model.particle_q_np[skin], out


def _press_static(model, frames, hand_faces, *, substeps, contact_margin, winding_number, hand_sample_spacing, friction, force_tolerance, state,
                  reports, newton_iterations=60):
    """:func:`simulate_press` with ``solver="static"``: equilibrium at every substep pose."""
    from .static import SolverStatic

    C = model.copies
    samples = None if hand_sample_spacing is None else hand_surface_samples(frames[0, 0], hand_faces, spacing=hand_sample_spacing)
    solver = SolverStatic(model, force_tolerance=force_tolerance, contact_margin=contact_margin, winding_number=winding_number,
                          hand_samples=samples, friction=friction if samples is not None else 0.0, max_iterations=newton_iterations)
    control, hands, state, skin, rest, out = _press_setup(model, frames, hand_faces, winding_number, state)
    prev = frames[0]
    for f in range(len(frames)):
        report = None
        for s in range(max(1, substeps)):
            alpha = (s + 1) / max(1, substeps)
            for c in range(C):
                hands[c].update(prev[c] + (frames[f, c] - prev[c]) * alpha, None)
            report = solver.solve(state, control)
        if reports is not None:
            reports.append(report)
        out[f] = (state.particle_q.numpy()[skin] - rest).reshape(C, model.skin_vertex_count, 3)
        prev = frames[f]
    return out[:, 0] if C == 1 else out
