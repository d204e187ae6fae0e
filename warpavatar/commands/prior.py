"""``warpavatar sim-prior``, ``prior-build`` and ``prior-from-decaf``: build contact-deformation priors."""

from __future__ import annotations

import argparse

from . import finite_float


def register(subparsers) -> None:
    p = subparsers.add_parser("sim-prior", help="simulate hand-press events on the procedural head and build the contact PCA prior")
    p.add_argument("--out", required=True, help="dataset .npz to write (displacements + per-event metadata)")
    p.add_argument("--events", type=int, required=True, help="number of contact events (>= 2)")
    p.add_argument("--seed", type=int, default=0, help="random seed (event i uses default_rng([seed, i]))")
    p.add_argument("--kinds", nargs="+", default=None, help="scenario kinds (default: all five)")
    p.add_argument("--components", type=int, default=50, help="PCA components kept (default 50)")
    p.add_argument("--batch", type=int, default=8, help="events simulated together in one batched model (default 8)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="Warp device for the simulation")
    p.add_argument("--pca-out", default=None, help="PCA .npz (default: OUT_pca.npz beside --out)")
    p.add_argument("--solver", default="xpbd", choices=["xpbd", "static"],
                   help="tissue solver: xpbd (fixed sweeps; the shipped priors) or static (elastic equilibrium to --force-tolerance; docs/tissue.md)")
    p.add_argument("--force-tolerance", type=finite_float, default=1.0e-5,
                   help="static solver: stop when every free particle's net force is below this [N] (default 1e-5)")
    p.add_argument("--newton-iterations", type=int, default=200, help="static solver: Newton iterations at most per hand pose (default 200)")
    p.add_argument("--time-limit", type=finite_float, default=None,
                   help="start no new batch after this many seconds; the dataset then holds the batches done (the checkpoint resumes the rest)")
    p.add_argument("--build", action=argparse.BooleanOptionalAction, default=True,
                   help="build the priors and the report after simulating (default on; --no-build: the dataset only, for prior-build later)")
    _chart_and_holdout_options(p)
    p.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True, help="continue from OUT.partial.npz if present (default on)")
    p.set_defaults(func=_cmd_sim_prior)

    p = subparsers.add_parser("prior-build", help="build the priors and the report of existing sim-prior datasets (no simulation)")
    p.add_argument("dataset", nargs="+", help="dataset .npz written by sim-prior; several (e.g. runs of other seeds) are built as one")
    p.add_argument("--components", type=int, default=50, help="PCA components kept (default 50)")
    p.add_argument("--pca-out", default=None, help="PCA .npz (default: DATASET_pca.npz)")
    _chart_and_holdout_options(p)
    p.set_defaults(func=_cmd_prior_build)

    p = subparsers.add_parser("prior-from-decaf", help="build a FLAME-topology PCA prior from DECAF's deforms.npy")
    p.add_argument("deforms", help="DECAF deforms.npy [frames, 5023, 3]")
    p.add_argument("--out", required=True, help="PCA .npz to write")
    p.add_argument("--components", type=int, default=50, help="PCA components kept (default 50)")
    p.set_defaults(func=_cmd_from_decaf)


def _chart_and_holdout_options(p) -> None:
    p.add_argument("--chart-radius", type=finite_float, default=0.1, help="half-width [m] of the contact chart of the chart prior (default 0.1: a palm dents more than 7 cm around its centre)")
    p.add_argument("--chart-resolution", type=int, default=81, help="grid points per side of the contact chart (default 81: 2.5 mm)")
    p.add_argument("--holdout", type=finite_float, default=0.2, help="fraction of events held out for the reconstruction report (default 0.2)")
    p.add_argument("--kind-components", type=int, default=20,
                   help="components of each per-kind chart prior OUT_chart_<kind>.npz (default 20; the full avatar uses 20)")
    p.add_argument("--kind-mixtures", type=int, default=0,
                   help="also split each kind's events into M clusters by contact position and depth and write a chart prior per "
                        "cluster, OUT_chart_<kind>_mixture.npz, which a fit places by its tracked contact (default 0: none)")


def _check_prior_options(args) -> None:
    from ..errors import UserError

    if args.components < 1:
        raise UserError(f"--components: expected >= 1, got {args.components}")
    if args.chart_radius <= 0 or args.chart_resolution < 2:
        raise UserError(f"--chart-radius, --chart-resolution: expected > 0 and >= 2, got {args.chart_radius}, {args.chart_resolution}")
    if args.kind_components < 1:
        raise UserError(f"--kind-components: expected >= 1, got {args.kind_components}")
    if args.kind_mixtures < 0 or args.kind_mixtures == 1:
        raise UserError(f"--kind-mixtures: expected 0 (none) or >= 2 clusters, got {args.kind_mixtures}")
    if not 0.0 <= args.holdout < 1.0:
        raise UserError(f"--holdout: expected a fraction in [0, 1), got {args.holdout}")


def _progress_printer():
    import sys

    def show(done, total, seconds):
        rate = done / max(seconds, 1e-9) * 60.0
        print(f"\rsim-prior: {done}/{total} events, {rate:.1f} events/min", end="", file=sys.stderr, flush=True)
        if done == total:
            print(file=sys.stderr)

    return show


def _cmd_sim_prior(args) -> None:
    import pathlib

    from ..errors import UserError

    if args.events < 2:
        raise UserError(f"--events: expected >= 2, got {args.events}")
    if args.batch < 1:
        raise UserError(f"--batch: expected >= 1, got {args.batch}")
    _check_prior_options(args)
    if not args.force_tolerance > 0 or args.newton_iterations < 1:
        raise UserError(f"--force-tolerance, --newton-iterations: expected > 0 and >= 1, got {args.force_tolerance}, {args.newton_iterations}")
    if args.time_limit is not None and not args.time_limit > 0:
        raise UserError(f"--time-limit: expected > 0 seconds, got {args.time_limit}")
    from ..prior.scenarios import SCENARIO_KINDS

    if args.kinds:
        bad = [k for k in args.kinds if k not in SCENARIO_KINDS]
        if bad:
            raise UserError(f"--kinds: unknown {', '.join(bad)}; known: {', '.join(SCENARIO_KINDS)}")
    out = pathlib.Path(args.out)
    stem = out.with_suffix("")
    pca_out = pathlib.Path(args.pca_out) if args.pca_out else pathlib.Path(f"{stem}_pca.npz")
    ckpt = pathlib.Path(f"{stem}.partial.npz")
    if ckpt.exists() and not args.resume:
        ckpt.unlink()

    import time

    from ..models.procedural_hand import build_procedural_hand
    from ..models.procedural_head import build_procedural_head
    from ..prior.dataset import SimSettings, generate_prior_dataset

    head = build_procedural_head()
    hand = build_procedural_hand(side="right")
    settings = SimSettings(solver=args.solver, force_tolerance=args.force_tolerance, newton_iterations=args.newton_iterations)
    t0 = time.perf_counter()
    ds = generate_prior_dataset(head, hand, events=args.events, seed=args.seed, kinds=args.kinds, batch=args.batch, settings=settings,
                                device=args.device, checkpoint=ckpt, progress=_progress_printer(), time_limit=args.time_limit)
    seconds = time.perf_counter() - t0
    complete = bool(ds.config.get("complete", True))
    if not complete:
        import sys

        print(f"sim-prior: --time-limit reached after {ds.event_count} of {args.events} events; {out} holds those, "
              f"{ckpt} resumes the rest", file=sys.stderr)
    ds.save_dataset(out)
    written = []
    if args.build:
        written = _write_priors(ds, head, stem, pca_out, args,
                                header=[f"- events: {ds.event_count} (seed {args.seed}, batch {args.batch}, device {args.device}, solver {args.solver})",
                                        f"- simulation time this run: {seconds:.0f} s"])
    if complete and ckpt.exists():
        ckpt.unlink()
    for path in [out] + written:
        print(f"wrote {path}")


def _cmd_prior_build(args) -> None:
    import json
    import pathlib

    from ..errors import UserError
    from ..models.procedural_head import build_procedural_head
    from ..prior.dataset import concatenate_datasets, load_dataset

    _check_prior_options(args)
    ds = concatenate_datasets([load_dataset(path) for path in args.dataset], names=args.dataset)
    head = build_procedural_head()
    if ds.vertex_count != head.vertex_count:
        raise UserError(f"{args.dataset[0]}: displacements of {ds.vertex_count} vertices; the procedural head has {head.vertex_count}")
    if "contact_vertex" not in ds.meta or (ds.meta["contact_vertex"] < 0).any():
        raise UserError(f"{args.dataset[0]}: no contact_vertex per event (a dataset of an older version); regenerate it with sim-prior")
    stem = pathlib.Path(args.dataset[0]).with_suffix("")
    pca_out = pathlib.Path(args.pca_out) if args.pca_out else pathlib.Path(f"{stem}_pca.npz")
    cfg = ds.config or {}
    seeds = sorted({part.get("seed") for part in cfg.get("parts", [cfg])}, key=str)
    header = [f"- events: {ds.event_count} (seed {', '.join(map(str, seeds))}, batch {cfg.get('batch')}; priors rebuilt by prior-build"
              + (f" from {len(args.dataset)} datasets" if len(args.dataset) > 1 else "") + ")",
              f"- generation settings: {json.dumps(cfg.get('settings', {}))}"]
    for path in _write_priors(ds, head, stem, pca_out, args, header=header, seed=int(cfg.get("seed", 0))):
        print(f"wrote {path}")


def _write_priors(ds, head, stem, pca_out, args, *, header: list, seed: int | None = None) -> list:
    """Per-vertex PCA, chart prior (pooled, and one per contact kind), plots and the report
    (held-out curves) of a dataset (:func:`warpavatar.prior.build.build_dataset_priors`)."""
    import pathlib

    import numpy as np

    from ..prior.build import build_dataset_priors
    from ..prior.chart import ChartSurface
    from ..fileio import atomic_path
    from ..prior.pca import plot_components, plot_explained_variance

    seed = args.seed if seed is None else seed
    source = f"warpavatar sim-prior --events {ds.event_count} --seed {seed}"
    surface = ChartSurface(head.v_template.numpy(), head.faces.numpy())
    built = build_dataset_priors(ds, surface, components=args.components, kind_components=args.kind_components,
                                 radius=args.chart_radius, resolution=args.chart_resolution, holdout=args.holdout, seed=seed,
                                 source=source, kind_mixtures=args.kind_mixtures)
    prior = built.pca
    prior.save(pca_out)
    chart_out = pathlib.Path(f"{stem}_chart.npz")
    built.chart.save(chart_out)
    # one chart prior per contact kind, beside the pooled one: the fit picks the kind its tracked
    # contact resembles (FitConfig.prior_contact_kind)
    kind_outs = []
    for kind, kind_prior in built.kind_charts.items():
        kind_out = pathlib.Path(f"{stem}_chart_{kind}.npz")
        kind_prior.save(kind_out)
        kind_outs.append(kind_out)
    for kind, mixture in built.kind_mixtures.items():
        mixture_out = pathlib.Path(f"{stem}_chart_{kind}_mixture.npz")
        mixture.save(mixture_out)
        kind_outs.append(mixture_out)
    curve, site_curve, chart_curve, by_kind = built.curve, built.site_curve, built.chart_curve, built.by_kind
    n_test, sites, ks = int(built.test.sum()), built.sites, [r["components"] for r in built.curve]
    ev_png = pathlib.Path(f"{stem}_variance.png")
    comp_png = pathlib.Path(f"{stem}_components.png")
    plot_explained_variance(prior, ev_png, curve=curve)
    plot_components(prior, head.v_template.numpy(), head.faces.numpy(), comp_png)

    cum = np.cumsum(prior.explained_variance_ratio)
    kinds, counts = np.unique(ds.meta["kind"], return_counts=True)
    lines = ["# Contact-deformation prior", "", *header,
             f"- kinds: {', '.join(f'{k} {c}' for k, c in zip(kinds, counts))}",
             f"- head vertices: {prior.vertex_count}, components kept: {prior.n_components}",
             "", "| components | explained variance |", "| --- | --- |"]
    for k in (5, 10, 30):
        if k <= prior.n_components:
            lines.append(f"| {k} | {100 * cum[k - 1]:.1f} % |")
    if curve:
        lines += ["", f"Held-out reconstruction ({n_test} events not used to build the PCA):", "",
                  "| components | RMS error [mm] | relative to RMS displacement |", "| --- | --- | --- |"]
        lines += [f"| {r['used']} | {r['rms_mm']:.4f} | {100 * r['relative']:.1f} % |" for r in curve]
        site_names, site_counts = np.unique(sites, return_counts=True)
        lines += ["", "The same held-out events, each reconstructed by the PCA of the training events at its own",
                  f"contact site ({', '.join(f'{k} {c}' for k, c in zip(site_names, site_counts))}):", "",
                  "| components per site | RMS error [mm] | relative to RMS displacement |", "| --- | --- | --- |"]
        lines += [f"| {r['components']} | {r['rms_mm']:.4f} | {100 * r['relative']:.1f} % |" for r in site_curve]
        lines += ["", f"The same held-out events with the contact-centred chart prior ({chart_out.name}: radius "
                  f"{args.chart_radius * 100:.0f} cm, {args.chart_resolution}² grid; error measured on the head's vertices "
                  f"after decoding; the chart round trip alone leaves {100 * chart_curve[0]['chart_only']:.1f} %):", "",
                  "| components | RMS error [mm] | relative to RMS displacement |", "| --- | --- | --- |"]
        lines += [f"| {r['used']} | {r['rms_mm']:.4f} | {100 * r['relative']:.1f} % |" for r in chart_curve]
        if by_kind and by_kind["kinds"]:
            names = list(by_kind["kinds"])
            lines += ["", "The same held-out events, each kind reconstructed by a chart prior of its own kind's training events "
                      "(relative RMS error; pooled: over all these events' vertices"
                      + (f"; skipped for too few events: {', '.join(by_kind['skipped'])}" if by_kind["skipped"] else "") + "):", "",
                      "| components | " + " | ".join(names) + " | pooled |", "|" + " --- |" * (len(names) + 2)]
            for i, k in enumerate(ks):
                # (n): the kind's prior has only n components (fewer training events than k)
                cells = [f"{100 * r['relative']:.1f} %" + (f" ({r['used']})" if r["used"] < k else "")
                         for r in (by_kind["kinds"][n][i] for n in names)]
                lines.append(f"| {k} | " + " | ".join(cells) + f" | {100 * by_kind['pooled'][i]['relative']:.1f} % |")
        mix = built.by_kind_mixture
        if mix and by_kind:
            names = [n for n in sorted(mix) if n in by_kind["kinds"]]
            lines += ["", f"The same held-out events of each kind, by its kind's single chart prior and by its mixture of "
                      f"{args.kind_mixtures} (clusters of the training events by contact position and depth; each held-out event "
                      "placed in the cluster nearest its own), relative RMS error single / mixture:", "",
                      "| components | " + " | ".join(names) + " |", "|" + " --- |" * (len(names) + 1)]
            for i, k in enumerate(ks):
                cells = [f"{100 * by_kind['kinds'][n][i]['relative']:.1f} % / {100 * mix[n][i]['relative']:.1f} %" for n in names]
                lines.append(f"| {k} | " + " | ".join(cells) + " |")
    report = pathlib.Path(f"{stem}_report.md")
    with atomic_path(report) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return [pca_out, chart_out, *kind_outs, ev_png, comp_png, report]


def _cmd_from_decaf(args) -> None:
    from ..errors import UserError
    from ..prior.pca import build_pca, import_decaf_deforms

    if args.components < 1:
        raise UserError(f"--components: expected >= 1, got {args.components}")
    deforms = import_decaf_deforms(args.deforms)
    prior = build_pca(deforms, args.components, source=f"DECAF deforms {args.deforms}")
    prior.save(args.out)
    print(f"wrote {args.out} ({prior.n_components} components from {deforms.shape[0]} frames)")
