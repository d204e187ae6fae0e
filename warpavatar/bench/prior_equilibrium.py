"""How close the contact prior's simulated events come to elastic equilibrium.

    python -m warpavatar.bench.prior_equilibrium [--kinds K ...] [--events N] [--seed S]
        [--max-depth-fraction F | --library-depths] [--newton-iterations N] [--no-xpbd] [--device cpu|cuda] [--out DIR]

Draws ``--events`` events of each kind as ``warpavatar sim-prior`` does
(:func:`~warpavatar.prior.dataset.generate_prior_dataset`, one batch per kind) and simulates them
with the static solver to its force tolerance and, unless ``--no-xpbd``, with the XPBD steps the
shipped priors were built with. Per event: depth against the tissue over the skull at the
target, the static solver's largest unbalanced force on a free particle (the residual it
reached), the largest dent of each solver, how much skin moved (> 0.1 mm) and the RMS of their
difference over the skin that moved in either, relative to the XPBD field's RMS ("rel"). Writes
report.md and results.json into ``--out`` when given.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

MOVED_M = 1.0e-4  # a skin vertex "moved" when displaced more than this


def run(kinds, *, events: int, seed: int, max_depth_fraction, newton_iterations: int, xpbd: bool, device: str, log=print) -> list[dict]:
    from ..interop import init_warp
    from ..models.procedural_hand import build_procedural_hand
    from ..models.procedural_head import build_procedural_head
    from ..prior.dataset import SimSettings, _head_fields, generate_prior_dataset

    init_warp()
    head, hand = build_procedural_head(), build_procedural_hand()
    regions = {k: v.numpy() for k, v in head.regions.items()}
    thickness = _head_fields(head.v_template.numpy(), head.faces.numpy(), regions)["thickness"]
    rows = []
    for kind in kinds:
        common = dict(events=events, seed=seed, kinds=[kind], batch=events, device=device, max_depth_fraction=max_depth_fraction)
        t0 = time.perf_counter()
        static = generate_prior_dataset(head, hand, settings=SimSettings(solver="static", newton_iterations=newton_iterations), **common)
        static_s = time.perf_counter() - t0
        ref = None
        if xpbd:
            t0 = time.perf_counter()
            ref = generate_prior_dataset(head, hand, settings=SimSettings(), **common)
            xpbd_s = time.perf_counter() - t0
        for i in range(static.event_count):
            a = static.displacements[i].astype(np.float64)
            row = {
                "kind": kind, "event": i, "depth_mm": 1e3 * float(static.meta["depth"][i]),
                "tissue_mm": 1e3 * float(thickness[int(static.meta["target_vertex"][i])]),
                "residual_n": float(static.meta["residual"][i]), "static_dent_mm": 1e3 * float(np.linalg.norm(a, axis=1).max()),
                "static_moved": int((np.linalg.norm(a, axis=1) > MOVED_M).sum()), "static_s": static_s / static.event_count,
            }
            if ref is not None:
                b = ref.displacements[i].astype(np.float64)
                moved = (np.linalg.norm(a, axis=1) > MOVED_M) | (np.linalg.norm(b, axis=1) > MOVED_M)
                rms_b = np.sqrt((b[moved] ** 2).sum(1).mean()) if moved.any() else 0.0
                row.update(xpbd_dent_mm=1e3 * float(np.linalg.norm(b, axis=1).max()), xpbd_moved=int((np.linalg.norm(b, axis=1) > MOVED_M).sum()),
                           rel=float(np.sqrt(((a - b)[moved] ** 2).sum(1).mean()) / rms_b) if rms_b > 0 else None,
                           xpbd_s=xpbd_s / ref.event_count)
            rows.append(row)
            log(format_row(row))
    return rows


def format_row(r: dict) -> str:
    out = (f"| {r['kind']} {r['event']} | {r['depth_mm']:.1f} / {r['tissue_mm']:.1f} | {r['residual_n']:.1e} | "
           f"{r['static_dent_mm']:.2f} | {r['static_moved']} | {r['static_s']:.0f} |")
    if "xpbd_dent_mm" in r:
        rel = "–" if r["rel"] is None else f"{r['rel']:.2f}"
        out += f" {r['xpbd_dent_mm']:.2f} | {r['xpbd_moved']} | {rel} | {r['xpbd_s']:.0f} |"
    return out


def table_header(xpbd: bool) -> str:
    head = "| event | depth / tissue mm | static residual N | static max dent mm | static moved | static s/event |"
    rule = "|---|---|---|---|---|---|"
    if xpbd:
        head += " XPBD max dent mm | XPBD moved | rel | XPBD s/event |"
        rule += "---|---|---|---|"
    return f"{head}\n{rule}"


def format_table(rows: list[dict], tolerance: float = 1.0e-5) -> str:
    done = sum(r["residual_n"] <= tolerance for r in rows)
    return "\n".join([table_header(bool(rows) and "xpbd_dent_mm" in rows[0]), *map(format_row, rows), "",
                      f"{done} of {len(rows)} events within {tolerance:g} N"])


def main(argv=None) -> int:
    from ..prior.dataset import PRESS_DEPTH_FRACTION
    from ..prior.scenarios import SCENARIO_KINDS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kinds", nargs="+", default=list(SCENARIO_KINDS), choices=list(SCENARIO_KINDS), help="contact kinds (default: all)")
    p.add_argument("--events", type=int, default=4, help="events per kind (default 4), simulated as one batch")
    p.add_argument("--seed", type=int, default=11, help="the events' draw seed (default 11)")
    depth = p.add_mutually_exclusive_group()
    depth.add_argument("--max-depth-fraction", type=float, default=PRESS_DEPTH_FRACTION,
                       help=f"depth at most this fraction of the tissue at the target (default {PRESS_DEPTH_FRACTION}, as sim-prior)")
    depth.add_argument("--library-depths", action="store_true", help="the scenario library's depths alone (2-15 mm), as the shipped priors")
    p.add_argument("--newton-iterations", type=int, default=200, help="static solver: Newton iterations per pose at most (default 200)")
    p.add_argument("--no-xpbd", action="store_true", help="the static solver only")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--out", default=None, help="folder for report.md and results.json")
    args = p.parse_args(argv)
    fraction = None if args.library_depths else args.max_depth_fraction
    print(table_header(not args.no_xpbd), file=sys.stderr)  # the rows follow as each kind finishes
    rows = run(args.kinds, events=args.events, seed=args.seed, max_depth_fraction=fraction, newton_iterations=args.newton_iterations,
               xpbd=not args.no_xpbd, device=args.device, log=lambda line: print(line, file=sys.stderr, flush=True))
    table = format_table(rows)
    print(table)
    if args.out:
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        settings = {"kinds": args.kinds, "events": args.events, "seed": args.seed, "max_depth_fraction": fraction,
                    "newton_iterations": args.newton_iterations, "device": args.device}
        (out / "results.json").write_text(json.dumps({"settings": settings, "rows": rows}, indent=1))
        (out / "report.md").write_text(f"# Prior events: static equilibrium and XPBD\n\nSettings: {json.dumps(settings)}\n\n{table}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
