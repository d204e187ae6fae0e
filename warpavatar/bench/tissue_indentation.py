"""``python -m warpavatar.bench.tissue_indentation [--device cpu|cuda] [--quick] [--reference [rest|static]] [--no-xpbd] [--depths MM ...] [--slab-only] [--out DIR]``

Accuracy and time of the tissue solvers on a bonded slab pressed by a rigid sphere, against the
thin-layer law (Dimitriadis et al. 2002), an independent numpy/scipy FEM of the same mesh
(``--reference [rest|static]``: from rest in load steps, or from the static answer; minutes with
``--quick``, an hour at full size) and the XPBD press the priors were built with. Full size: the 6 × 6 cm,
10 mm slab of 1 mm layers, 1 mm apart within ±12 mm of the centre (graded outward), an 8 mm
sphere pressed 1–5 mm, E = 20 kPa, ν = 0.45. ``--quick``: 2 mm spacing, 5 layers, depths 1 and 3 mm.
Then a thick block (10 × 10 × 10 cm, 0.5 mm elements under the sphere; ``--quick``: 1 mm)
pressed 0.5–2 mm against Hertz, the material checks (force ∝ E with the dent unchanged; ν) and the
sag under gravity of a wide slab against ρ g h² / (2 (λ + 2μ)). Prints tables; with ``--out`` also writes
indentation.png (profiles and force–depth curves) and report.md.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

R_SPHERE = 0.008
THICKNESS = 0.01
BLOCK = 0.1  # the Hertz block's half width and depth [m]


def _slab(quick: bool, device: str, **material):
    from ..sims.indentation import build_slab

    if quick:
        return build_slab(thickness=THICKNESS, layers=5, spacing=0.002, fine_half_width=0.012, growth=1.25, device=device, **material)
    return build_slab(thickness=THICKNESS, layers=10, spacing=0.001, fine_half_width=0.012, growth=1.25, device=device, **material)


def _xpbd_press(model, depths, device):
    """simulate_press as the priors ran it (10 substeps × 10 iterations, 60 settle steps), the
    sphere as the hand; forces from the log-J energy evaluated at XPBD's states."""
    from ..sims.indentation import measure_dent, sphere_mesh
    from ..sims.solver import simulate_press
    from ..sims.static import SolverStatic

    sv, sf = sphere_mesh(R_SPHERE, 4)
    frames = [sv + [0.0, 0.0, R_SPHERE + 5e-4]] + [sv + [0.0, 0.0, R_SPHERE - d] for d in depths]
    state = model.state()
    probe = SolverStatic(model)
    dents, seconds, residual, inverted = [], [], [], []
    for k, d in enumerate(depths):
        t0 = time.perf_counter()
        simulate_press(model, np.asarray(frames[k : k + 2]), sf, substeps=10, iterations=10, settle_steps=60, state=state)
        seconds.append(time.perf_counter() - t0)
        wp_q = state.particle_q
        import warp as wp

        u = wp.empty_like(wp_q)
        from ..kernels import fem

        wp.launch(fem.position_displacements, dim=model.particle_count, inputs=[model.particle_q, wp_q], outputs=[u], device=model.device)
        probe._evaluate(u, model.control())
        rmax, rtotal, _ = probe._residual_stats()
        grad = probe._grad.numpy()
        free = model.particle_inv_mass_np > 0
        force = float(grad[~free, 2].sum())  # the skull's push up on the tissue = the indenter's load
        dents.append(measure_dent(model, model.skin_positions(state)[0], model.copy_volumes(state)[0], force))
        inverted.append(int((model.tet_volumes(state) <= 0).sum()))
        residual.append(rtotal[0] if inverted[-1] == 0 else np.nan)  # undefined past inversion
    return dents, np.asarray(seconds), np.asarray(residual), np.asarray(inverted)


def _row(name, depth, dent, law, residual, inverted, seconds):
    """One table row; ``law(depth)`` the reference force, compared at the nominal depth and at the
    skin's own displacement on the axis (the penalty contact lets the skin sit ~20 µm inside)."""
    p = dent.profile * 1e3
    return (f"{name:<10} {depth * 1e3:>5.1f} {p[0]:>7.3f} {p[1]:>7.3f} {p[2]:>7.3f} {p[3]:>7.3f} {dent.half_width * 1e3:>7.2f} "
            f"{dent.max_dent * 1e3:>7.3f} {dent.volume_change * 100:>8.3f} {dent.force:>8.4f} {(dent.force / law(depth) - 1) * 100:>+7.1f} "
            f"{(dent.force / law(dent.profile[0]) - 1) * 100:>+7.1f} {residual:>9.2e} {inverted:>5d} {seconds:>8.1f}")


HEADER = (f"{'solver':<10} {'depth':>5} {'r=0':>7} {'r=2':>7} {'r=5':>7} {'r=10':>7} {'w1/2':>7} {'max':>7} {'dV %':>8} "
          f"{'F [N]':>8} {'vs law':>7} {'@axis':>7} {'residual':>9} {'inv':>5} {'s':>8}")


def _block(quick: bool, device: str):
    """The thick block for Hertz: 10 × 10 cm, 10 cm deep, bonded at its base; 0.5 mm elements
    (quick: 1 mm) under the indenter, graded outward and downward."""
    from ..sims.indentation import build_slab, graded_layers

    spacing, fine, fine_depth = (0.001, 0.006, 0.003) if quick else (0.0005, 0.004, 0.002)
    return build_slab(half_width=BLOCK, thickness=BLOCK, layers=graded_layers(BLOCK, spacing, fine_depth, 1.3), spacing=spacing,
                      fine_half_width=fine, growth=1.3, device=device)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m warpavatar.bench.tissue_indentation", description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--quick", action="store_true", help="coarse slab, two depths (a minute on CPU)")
    parser.add_argument("--reference", nargs="?", const="rest", default=None, choices=["rest", "static"],
                        help="also solve with the numpy/scipy FEM reference: from rest in 0.5 mm load steps (default), or from the "
                             "static solver's answer at each depth ('static': says how far that answer is from the reference's "
                             "equilibrium; as slow); minutes with --quick, about an hour at full size")
    parser.add_argument("--no-xpbd", action="store_true", help="skip the XPBD rows")
    parser.add_argument("--depths", type=float, nargs="+", default=None, metavar="MM",
                        help="the slab's press depths [mm], ascending (default 1 2 3 4 5; --quick 1 3)")
    parser.add_argument("--slab-only", action="store_true", help="the slab rows only (no block, material scan or sag)")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="write indentation.png and report.md here")
    args = parser.parse_args(argv)
    import warp as wp

    from ..interop import init_warp
    from ..sims.indentation import bonded_layer_force, build_slab, gravity_sag, hertz_force, press_sphere_static
    from ..sims.static import SolverStatic

    init_warp()
    if args.device == "cuda" and not wp.is_cuda_available():
        print("python -m warpavatar.bench.tissue_indentation: error: --device cuda but Warp sees no CUDA device", file=sys.stderr)
        return 2
    device = "cuda:0" if args.device == "cuda" else "cpu"
    E, nu = 2.0e4, 0.45
    depths = np.array([0.001, 0.003]) if args.quick else np.array([0.001, 0.002, 0.003, 0.004, 0.005])
    if args.depths is not None:
        depths = np.asarray(args.depths, dtype=np.float64) * 1e-3
        if not (np.all(depths > 0) and np.all(np.diff(depths) > 0) and depths[-1] < THICKNESS):
            print(f"python -m warpavatar.bench.tissue_indentation: error: --depths: expected ascending depths in (0, {THICKNESS * 1e3:g}) mm, "
                  f"got {args.depths}", file=sys.stderr)
            return 2
    lines = []

    def say(text=""):
        print(text, flush=True)
        lines.append(text)

    model = _slab(args.quick, device, youngs_modulus=E, poisson_ratio=nu)
    say(f"device: {args.device}; slab {model.particle_count} particles, {model.tet_count} tets; sphere R = 8 mm; E = 20 kPa, ν = 0.45")
    say("dent [mm] at r [mm], width at half depth [mm], max dent [mm], volume change, indenter force vs the thin-layer law, "
        "residual = Σ|net force| on free particles [N] (XPBD's: of the log-J energy at its state; nan where tets inverted), "
        "inverted tets, seconds")
    say(HEADER)
    law = bonded_layer_force(depths, R_SPHERE, THICKNESS, E, nu)

    def layer_law(d):
        return float(bonded_layer_force(d, R_SPHERE, THICKNESS, E, nu))

    static = press_sphere_static(model, R_SPHERE, depths, force_tolerance=1e-5)
    for k, d in enumerate(depths):
        say(_row("static", d, static.dents[k], layer_law, static.residual_total[k], static.inverted[k], static.seconds[k]))
    results = {"static": static}
    if args.reference:
        from ..sims.fem_reference import solve_reference
        from ..sims.indentation import measure_dent

        free = model.particle_inv_mass_np > 0
        x = model.particle_q_np.astype(np.float64)
        ref_dents = []
        current = 0.0
        for k, d in enumerate(depths):
            t0 = time.perf_counter()
            if args.reference == "static":
                # one solve from the static solver's answer: Newton in the reference's own float64
                # model moves it to the reference's equilibrium (how far is printed)
                start = static.positions[k]
                r = solve_reference(model.particle_q_np, model.tet_indices_np, E, nu, free, sphere_centre=[0, 0, R_SPHERE - d],
                                    sphere_radius=R_SPHERE, start=start, force_tolerance=1e-6)
                x, iterations = r.positions, r.iterations
            else:
                # from rest in load steps of 0.5 mm, each from the previous equilibrium (1 mm steps
                # stalled at 2 mm on the full slab: the stiff exact-sphere penalty)
                start, iterations = None, 0
                steps = int(np.ceil((d - current) / 5e-4 - 1e-9))
                for s_ in range(steps):
                    z = current + (d - current) * (s_ + 1) / steps
                    r = solve_reference(model.particle_q_np, model.tet_indices_np, E, nu, free, sphere_centre=[0, 0, R_SPHERE - z],
                                        sphere_radius=R_SPHERE, start=x, force_tolerance=1e-6)
                    x, iterations = r.positions, iterations + r.iterations
                current = d
            vol = np.linalg.det(np.stack([x[model.tet_indices_np[:, j]] - x[model.tet_indices_np[:, 0]] for j in (1, 2, 3)], 2)).sum() / 6.0
            dent = measure_dent(model, x[: model.skin_vertex_count], vol, -r.contact_force[2])
            ref_dents.append(dent)
            state_of = "" if r.residual_max <= 1e-6 else "  NOT CONVERGED"
            moved = "" if start is None else f", moved {np.abs(x - start).max() * 1e3:.4f} mm from the static answer"
            say(_row("reference", d, dent, layer_law, r.residual_max, 0, time.perf_counter() - t0)
                + f"  (residual: max; {iterations} Newton iterations{moved}){state_of}")
            s = static.dents[k]
            say(f"{'':<10} static vs reference: profile {np.round((s.profile / dent.profile - 1) * 100, 1)} % at r = 0/2/5/10 mm, "
                f"width {(s.half_width / dent.half_width - 1) * 100:+.1f} %, force {(s.force / dent.force - 1) * 100:+.1f} %, "
                f"volume change {s.volume_change / dent.volume_change:.2f}×")
        results["reference"] = ref_dents
    if not args.no_xpbd:
        xm = _slab(args.quick, device, youngs_modulus=E, poisson_ratio=nu)
        dents, seconds, residual, inverted = _xpbd_press(xm, depths, device)
        for k, d in enumerate(depths):
            say(_row("xpbd", d, dents[k], layer_law, residual[k], inverted[k], seconds[k]))
        results["xpbd"] = dents
    say()
    say(f"laws at these depths: thin layer {np.round(law, 4).tolist()} N, Hertz (half space) {np.round(hertz_force(depths, R_SPHERE, E, nu), 4).tolist()} N")
    if args.slab_only:
        if args.out is not None:
            _write_outputs(args.out, depths, law, results, None, lines)
        return 0

    # a thick block: the half-space limit (Hertz), beside the layer law at the block's depth
    block = _block(args.quick, device)
    block_depths = np.array([0.0005, 0.001]) if args.quick else np.array([0.0005, 0.001, 0.002])
    say()
    say(f"thick block (10 × 10 × 10 cm, {block.particle_count} particles, {block.tet_count} tets), same sphere and material, vs Hertz: "
        "δ = the skin's displacement on the axis; a = √(R δ), Hertz's contact radius and width at half depth")
    say(f"{'depth':>5} {'δ axis':>7} {'F [N]':>8} {'Hertz':>8} {'vs':>6} {'h = 10 cm':>9} {'vs':>6} {'w1/2':>6} {'a':>6} {'residual':>9} {'inv':>4} {'s':>6}")
    hz = press_sphere_static(block, R_SPHERE, block_depths, force_tolerance=1e-5)
    for k, d in enumerate(block_depths):
        dent = hz.dents[k]
        da = float(dent.profile[0])
        fh, fl = float(hertz_force(da, R_SPHERE, E, nu)), float(bonded_layer_force(da, R_SPHERE, BLOCK, E, nu))
        say(f"{d * 1e3:>5.1f} {da * 1e3:>7.3f} {dent.force:>8.5f} {fh:>8.5f} {(dent.force / fh - 1) * 100:>+5.1f}% {fl:>9.5f} "
            f"{(dent.force / fl - 1) * 100:>+5.1f}% {dent.half_width * 1e3:>6.2f} {np.sqrt(R_SPHERE * da) * 1e3:>6.2f} "
            f"{hz.residual_max[k]:>9.1e} {hz.inverted[k]:>4d} {hz.seconds[k]:>6.1f}")

    # material: force ∝ E with the same dent (displacement control); ν through the law
    say()
    say("material at 3 mm (static): a press under displacement control keeps its dent when E scales, the force scales with E")
    say(f"{'E kPa':>6} {'ν':>5} {'r=0':>7} {'r=5':>7} {'w1/2':>7} {'dV %':>8} {'F [N]':>8} {'law [N]':>8} {'vs law':>7}")
    for e, n in ((2.0e4, 0.30), (2.0e4, 0.45), (2.0e4, 0.49), (2.0e5, 0.45)):
        mm = _slab(True, device, youngs_modulus=e, poisson_ratio=n)
        r = press_sphere_static(mm, R_SPHERE, [0.003], force_tolerance=1e-5 * e / 2.0e4).dents[0]
        lw = float(bonded_layer_force(0.003, R_SPHERE, THICKNESS, e, n))
        say(f"{e / 1e3:>6.0f} {n:>5.2f} {r.profile[0] * 1e3:>7.3f} {r.profile[2] * 1e3:>7.3f} {r.half_width * 1e3:>7.2f} "
            f"{r.volume_change * 100:>8.3f} {r.force:>8.4f} {lw:>8.4f} {(r.force / lw - 1) * 100:>+7.1f}")

    say()
    say("sag under gravity (static), wide slab (±10 cm, 10 mm thick) at its centre vs the laterally confined layer")
    for n in (0.30, 0.45):
        mm = build_slab(half_width=0.1, thickness=THICKNESS, layers=4, spacing=0.004, fine_half_width=0.02, growth=1.3, poisson_ratio=n, device=device)
        st = mm.state()
        rep = SolverStatic(mm, force_tolerance=1e-6, gravity=(0.0, 0.0, -9.81)).solve(st)
        top = mm.skin_positions(st)[0]
        c = int(np.argmin(np.linalg.norm(mm.particle_q_np[: mm.skin_vertex_count, :2], axis=1)))
        sag, ref = -float(top[c, 2]), gravity_sag(THICKNESS, 2.0e4, n)
        say(f"ν = {n:.2f}: sag {sag * 1e6:.3f} µm, analytic {ref * 1e6:.3f} µm ({(sag / ref - 1) * 100:+.2f} %), residual max {rep.residual_max[0]:.1e} N, {rep.seconds:.1f} s")

    if args.out is not None:
        _write_outputs(args.out, depths, law, results, (hz, lambda d: hertz_force(d, R_SPHERE, E, nu)), lines)
    return 0


def _write_outputs(out: pathlib.Path, depths, law, results, block, lines) -> None:
    """indentation.png (slab: profile at the deepest press, force-depth; block, unless None:
    force against the skin's axial displacement beside Hertz) and report.md."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..fileio import atomic_path

    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(1, 3 if block is not None else 2, figsize=(15 if block is not None else 10, 4))
    styles = {"static": "-", "reference": ":", "xpbd": "--"}
    for name, res in results.items():
        dents = res.dents if hasattr(res, "dents") else res
        ax[1].plot(depths * 1e3, [d.force for d in dents], styles[name] + "o", label=name)
        d = dents[-1]
        ax[0].plot(d.radii * 1e3, d.profile * 1e3, styles[name] + "o", label=f"{name}, {depths[-1] * 1e3:.0f} mm")
    ax[1].plot(depths * 1e3, law, "k-", lw=0.8, label="thin-layer law")
    ax[0].set_xlabel("r [mm]"); ax[0].set_ylabel("dent [mm]"); ax[0].legend(); ax[0].set_title("dent profile")
    ax[1].set_xlabel("depth [mm]"); ax[1].set_ylabel("force [N]"); ax[1].legend(); ax[1].set_title("force-depth")
    if block is not None:  # None: --slab-only
        press, hertz = block
        axial = np.array([d.profile[0] for d in press.dents])
        fine = np.linspace(0.0, axial.max() * 1.05, 50)
        ax[2].plot(axial * 1e3, [d.force for d in press.dents], "-o", label="static")
        ax[2].plot(fine * 1e3, hertz(fine), "k-", lw=0.8, label="Hertz")
        ax[2].set_xlabel("skin displacement on the axis [mm]"); ax[2].set_ylabel("force [N]"); ax[2].legend()
        ax[2].set_title("thick block vs Hertz")
    fig.tight_layout()
    with atomic_path(out / "indentation.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    with atomic_path(out / "report.md") as tmp:
        pathlib.Path(tmp).write_text("# Sphere indentation of a bonded slab\n\n```\n" + "\n".join(lines) + "\n```\n\n![](indentation.png)\n")
    print(f"wrote {out / 'indentation.png'} and {out / 'report.md'}")


if __name__ == "__main__":
    sys.exit(main())
