"""A rigid sphere presses a bonded slab of tissue to equilibrium; the force against the thin-layer law.

    python examples/example_tissue_indentation.py --device cpu --depth-mm 3

The slab (6 × 6 cm, 10 mm thick, bottom bonded to the skull) is solved to quasi-static equilibrium
by the Newton solver (`warpavatar.sims.static.SolverStatic`) at every 0.5 mm of the press. Prints,
per depth, the dent at r = 0, 2, 5, 10 mm, the width at half depth, the indenter force beside the
thin-layer law (Dimitriadis et al. 2002) and the residual force left; writes the dent profile and
the force-depth curve as a picture. ``--spacing-mm 1 --layers 10`` is the benchmark's full slab
(`python -m warpavatar.bench.tissue_indentation`).
"""

import argparse
import pathlib

import numpy as np

from warpavatar.sims.indentation import bonded_layer_force, build_slab, press_sphere_static

RADIUS = 0.008
THICKNESS = 0.01


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--depth-mm", type=float, default=3.0, help="deepest press [mm], reached in 1 mm stations")
    p.add_argument("--spacing-mm", type=float, default=2.0, help="grid spacing near the centre [mm]")
    p.add_argument("--layers", type=int, default=5, help="tet layers through the 10 mm")
    p.add_argument("--youngs-kpa", type=float, default=20.0)
    p.add_argument("--poisson", type=float, default=0.45)
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/example_tissue_indentation"))
    args = p.parse_args(argv)
    if not 0 < args.depth_mm <= 6:
        p.error(f"--depth-mm: expected in (0, 6], got {args.depth_mm}")
    from warpavatar.interop import init_warp

    init_warp()
    device = "cuda:0" if args.device == "cuda" else "cpu"
    E = args.youngs_kpa * 1e3
    model = build_slab(thickness=THICKNESS, layers=args.layers, spacing=args.spacing_mm * 1e-3, fine_half_width=0.012, growth=1.25,
                       youngs_modulus=E, poisson_ratio=args.poisson, device=device)
    depths = np.arange(1, int(np.floor(args.depth_mm)) + 1) * 1e-3
    if len(depths) == 0 or depths[-1] < args.depth_mm * 1e-3 - 1e-9:
        depths = np.append(depths, args.depth_mm * 1e-3)
    result = press_sphere_static(model, RADIUS, depths)
    law = bonded_layer_force(depths, RADIUS, THICKNESS, E, args.poisson)
    print(f"slab: {model.particle_count} particles, {model.tet_count} tets; sphere R = 8 mm")
    print(f"{'depth':>6} {'r=0':>7} {'r=2':>7} {'r=5':>7} {'r=10':>7} {'w1/2':>6} {'F [N]':>8} {'law [N]':>8} {'residual [N]':>13} {'s':>6}")
    for k, d in enumerate(depths):
        dent = result.dents[k]
        print(f"{d * 1e3:>6.2f} " + " ".join(f"{x * 1e3:>7.3f}" for x in dent.profile) + f" {dent.half_width * 1e3:>6.2f} "
              f"{dent.force:>8.4f} {law[k]:>8.4f} {result.residual_max[k]:>13.2e} {result.seconds[k]:>6.1f}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from warpavatar.fileio import atomic_path

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    for k, d in enumerate(depths):
        ax[0].plot(result.dents[k].radii * 1e3, result.dents[k].profile * 1e3, "o-", label=f"{d * 1e3:.1f} mm")
    ax[0].set_xlabel("r [mm]"); ax[0].set_ylabel("dent [mm]"); ax[0].legend()
    ax[1].plot(depths * 1e3, [x.force for x in result.dents], "o-", label="static solver")
    ax[1].plot(depths * 1e3, law, "k--", label="thin-layer law")
    ax[1].set_xlabel("depth [mm]"); ax[1].set_ylabel("force [N]"); ax[1].legend()
    fig.tight_layout()
    path = args.out / "indentation.png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
