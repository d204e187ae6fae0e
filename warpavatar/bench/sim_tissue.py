"""Benchmark of the XPBD tissue solver on the full procedural head.

The reference it replaces is simulating contact events one model at a time: the same solver
with ``copies=1``, timed in the same run and multiplied by the number of events. A hand (the
procedural hand, posed flat, 1 cm in front of the cheek) is a collider of every copy, with its
surface samples (2 mm) selected near the skin as ``simulate_press`` does, so both contact
passes (skin vertices vs hand, hand samples vs skin triangles) are part of the step. Events per minute assume ``STEPS_PER_EVENT`` solver steps per event (3 frames of 6
substeps plus settling, as in ``warpavatar sim-prior``).
"""

from __future__ import annotations

import numpy as np
import torch

from .common import BenchRow, time_call

STEPS_PER_EVENT = 54


def _setup(copies: int, device: str, iterations: int):
    import warp as wp

    from ..interop import init_warp
    from ..models.procedural_hand import build_procedural_hand
    from ..models.procedural_head import build_procedural_head
    from ..sims.head_tissue import build_head_tissue
    from ..sims.solver import SolverXPBD
    from ..sims.tissue import HandCollider, hand_surface_samples

    init_warp()
    head = build_procedural_head()
    hand = build_procedural_hand()
    v = head.v_template.numpy()
    regions = {k: t.numpy() for k, t in head.regions.items()}
    model = build_head_tissue(v, head.faces.numpy(), regions, copies=copies, device=device)
    with torch.no_grad():
        hv = hand(skinning="torch").vertices[0].numpy()  # no Warp CPU kernel: GPU hosts may lack the CPU compiler
    # hand flat in front of the right cheek, 1 cm out: contact queries run, no contact force
    cheek = v[regions["cheek_right"]].mean(0)
    hv = hv - hv.mean(0) + cheek + np.array([-0.01, 0.0, 0.02])
    control = model.control()
    for c in range(copies):
        control.set_colliders(c, HandCollider(hv, hand.faces.numpy(), device=wp.get_device(device)))
    solver = SolverXPBD(model, iterations=iterations, damping=100.0, hand_samples=hand_surface_samples(hv, hand.faces.numpy()))
    a, b = model.state(), model.state()
    solver.select_hand_samples(a, control)  # as simulate_press does once per frame
    return model, solver, control, a, b


def cases(device: str, quick: bool) -> list[BenchRow]:
    iterations = 10
    if device == "cpu":
        batch_sizes = [2] if quick else [4]
    else:
        batch_sizes = [8, 64] if quick else [16, 128, 512]
    dt = 0.01
    model1, solver1, control1, a1, b1 = _setup(1, device, iterations)
    single = time_call(lambda: solver1.step(a1, b1, control1, dt), device, repeats=5)
    rows = []
    for C in batch_sizes:
        model, solver, control, a, b = _setup(C, device, iterations)
        t = time_call(lambda: solver.step(a, b, control, dt), device, repeats=5)
        events_per_min = C * 60.0 / (STEPS_PER_EVENT * t)
        rows.append(
            BenchRow(
                op=f"SolverXPBD.step x{C} events",
                size=(
                    f"{model.particle_count} particles {model.tet_count} tets it={iterations}; "
                    f"~{events_per_min:.0f} events/min"
                ),
                items=model.tet_count * iterations,
                time_s=t,
                reference=f"{C} x one-event model ({model1.tet_count} tets)",
                reference_time_s=single * C,
            )
        )
    return rows
