"""``warpavatar fit | export | eval | run | fit-ablation``: the head-avatar steps (docs/fit.md)."""

from __future__ import annotations

import argparse

from . import finite_float
from .preprocess import add_model_options, model_options


def register(subparsers) -> None:
    p = subparsers.add_parser("fit", help="fit the head avatar to a sequence (checkpoints, resume, loss curve, validation renders)")
    p.add_argument("sequence", help="sequence folder (with sequence.json)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--preset", default="tiny", choices=["tiny", "full"], help="tiny (CPU, minutes; default) or full (GPU)")
    p.add_argument("--iterations", type=int, default=None, help="total optimisation steps (preset default: tiny 1000, full 50000)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch/Warp device")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    p.add_argument("--tracked", default=None, help="tracked parameters: a `warpavatar track` folder or its tracked_params.json "
                   "(default: the sequence's initial estimates)")
    p.add_argument("--gt-params", action="store_true", help="UPPER BOUND ONLY: train with the synthetic ground-truth parameters")
    p.add_argument("--no-prior", action="store_true", help="ablation: no PCA prior (contact blendshapes unsupervised)")
    p.add_argument("--no-contact-loss", action="store_true", help="ablation: no contact loss")
    p.add_argument("--no-contact-net", action="store_true", help="ablation: no contact deformation network (B_N = 0)")
    p.add_argument("--checkpoint-every", type=int, default=None, help="checkpoint every K iterations")
    p.add_argument("--image-every", type=int, default=None, help="validation picture every K iterations")
    p.add_argument("--seed", type=int, default=0, help="seed of the initialisation and random draws (default 0)")
    p.add_argument("--anchor-weight", type=finite_float, default=None,
                   help="template anchor weight (preset default: tiny 5, full 1; 0: off, the paper's losses only)")
    p.add_argument("--geometry-warmup", type=int, default=None,
                   help="steps of the geometry warm start on the template's SDF, for --geometry free (preset default: tiny 1000, "
                   "full 0; 0: off)")
    p.add_argument("--main-lr-final", type=finite_float, default=None,
                   help="the main learning rate's cosine decay ends at this fraction of it (default 0.05; 1: constant)")
    p.add_argument("--geometry", default=None, choices=["template-residual", "free"],
                   help="the canonical SDF: the head-model template's signed distance plus a learned residual, or a free network "
                   "warm-started on it (preset default: tiny template-residual, full free)")
    p.add_argument("--encoding", default=None, choices=["frequency", "hashgrid"],
                   help="how the geometry and colour networks see the canonical point: positional encoding alone, or also a "
                   "multi-resolution hash grid (Warp kernels; preset default frequency)")
    p.add_argument("--occupancy-grid", type=int, default=None, metavar="G",
                   help="empty-space skipping of the march: G cells per side of each frame's grid of the deformed SDF "
                   "(default 0: off; the GPU measurements in docs/fit.md used 32)")
    p.add_argument("--frames-per-step", type=int, default=None, help="frames drawn per optimisation step (default 1)")
    p.add_argument("--matmul-precision", default=None, choices=["highest", "high"],
                   help="float32 matrix products: highest (full float32, default) or high (TF32 tensor cores on a GPU)")
    p.add_argument("--no-contact-gate", action="store_true",
                   help="let every frame deform (default: frames whose hand stays over 2 mm off the head get no contact deformation)")
    p.add_argument("--depth", default="none", choices=["none", "sensor", "estimate"],
                   help="depth supervision: the sequence's metric depth/ maps (sensor), its monocular depth_estimate/ calibrated per "
                   "frame against the posed template (estimate), or none (default)")
    p.add_argument("--depth-weight", type=finite_float, default=None, help="weight of the depth term (default 1)")
    _prior_args(p)
    _force_arg(p)
    p.set_defaults(func=_cmd_fit)

    p = subparsers.add_parser("export", help="export a fit run: per-frame meshes (marching cubes), renders, normals, contact heat maps, video")
    p.add_argument("run", help="fit run folder")
    p.add_argument("--resolution", type=int, default=96, help="marching-cubes cells along the longest side of the head box (default 96)")
    p.add_argument("--frames", nargs="*", default=None, help="frame indices or names (default: all)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch/Warp device")
    p.add_argument("--no-video", action="store_true", help="skip video.mp4")
    p.add_argument("--format", dest="formats", action="append", choices=["glb", "usd", "usdz"], default=None,
                   help="also write the rigged avatar (skinning, expression / pose / contact blend shapes, the fit as an animation) "
                   "as export/avatar.FORMAT; repeat for several (docs/rig.md)")
    p.add_argument("--fps", type=finite_float, default=None, help="the rig animation's frame rate (default: the sequence's, else 25)")
    _force_arg(p)
    p.set_defaults(func=_cmd_export)

    p = subparsers.add_parser("eval", help="evaluate an exported fit run against a synthetic sequence's ground truth (report.md, metrics.json)")
    p.add_argument("run", help="fit run folder (exported)")
    p.add_argument("--gt", required=True, help="sequence folder with ground truth")
    p.add_argument("--out", default=None, help="where report.md and metrics.json go (default: RUN)")
    p.add_argument("--samples", type=int, default=20000, help="surface samples per mesh for the metrics (default 20000)")
    p.add_argument("--no-sim", action="store_true", help="skip the PBD re-simulation of the learned deformation")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch/Warp device")
    _force_arg(p)
    p.set_defaults(func=_cmd_eval)

    p = subparsers.add_parser("run", help="track -> fit -> export -> eval a sequence (or --synthetic-demo: synth first)")
    p.add_argument("sequence", nargs="?", default=None, help="sequence folder, or a video / image folder to preprocess into "
                   "OUT/sequence first (omit with --synthetic-demo)")
    p.add_argument("--out", required=True, help="output folder (track/, fit/, run.json)")
    p.add_argument("--synthetic-demo", action="store_true", help="first synthesise a small sequence into OUT/sequence (4 frames, 64 px)")
    p.add_argument("--preset", default="tiny", choices=["tiny", "full"], help="fit preset (default tiny)")
    p.add_argument("--iterations", type=int, default=None, help="fit iterations (preset default)")
    p.add_argument("--track-iterations", type=int, default=None, help="tracking iterations (tracker default)")
    p.add_argument("--export-resolution", type=int, default=None, help="marching-cubes resolution (tiny 96, full 256)")
    p.add_argument("--no-track", action="store_true", help="skip tracking: fit on the sequence's initial estimates")
    p.add_argument("--depth", default="none", choices=["none", "sensor", "estimate"],
                   help="sensor: track and fit with the sequence's metric depth/ (preprocess --depth DIR writes it); estimate: fit "
                   "with its monocular depth_estimate/ too; none (default)")
    p.add_argument("--depth-dir", default=None, metavar="DIR",
                   help="a video or image-folder input only: sensor depth maps for its preprocess step (preprocess --depth DIR); "
                        "use with --depth sensor")
    add_model_options(p)
    p.add_argument("--frames", type=int, default=None, help="--synthetic-demo: frames (default 4)")
    p.add_argument("--resolution", type=int, default=None, help="--synthetic-demo: image side [px] (default 64)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch/Warp device")
    _force_arg(p)
    p.set_defaults(func=_cmd_run)

    p = subparsers.add_parser("fit-ablation", help="fit full / no PCA prior / no contact loss / no contact network on one sequence, evaluate, print a table")
    p.add_argument("sequence", help="sequence folder with ground truth")
    p.add_argument("--out", required=True, help="output folder (one run per variant, ablation.md, ablation.json)")
    p.add_argument("--preset", default="tiny", choices=["tiny", "full"], help="fit preset (default tiny)")
    p.add_argument("--iterations", type=int, default=None, help="fit iterations per variant (preset default)")
    p.add_argument("--tracked", default=None, help="tracked parameters (default: track once into OUT/track)")
    p.add_argument("--gt-params", action="store_true", help="UPPER BOUND ONLY: fit with the ground-truth parameters")
    p.add_argument("--variants", nargs="*", default=None, help="subset of: full no_prior no_contact_loss no_contact_net")
    p.add_argument("--seeds", nargs="+", type=int, default=None,
                   help="fit every variant once per seed; the table gives mean ± standard deviation (default: seed 0 only)")
    p.add_argument("--no-sim", action="store_true", help="skip the evaluation's PBD re-simulation of the learned deformation")
    p.add_argument("--depth", default="none", choices=["none", "sensor", "estimate"], help="every variant's depth supervision (as fit --depth)")
    p.add_argument("--geometry", default=None, choices=["template-residual", "free"], help="every variant's canonical SDF (as fit --geometry)")
    _prior_args(p)
    p.add_argument("--export-resolution", type=int, default=None, help="marching-cubes resolution")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch/Warp device")
    p.set_defaults(func=_cmd_ablation)


def _force_arg(p) -> None:
    p.add_argument("--force", action="store_true",
                   help="go on where the inputs differ from what the run or tracked file records (another sequence, "
                        "tracked parameters, settings or model file); default: stop with one line naming both")


def _prior_args(p) -> None:
    p.add_argument("--prior-kind", default=None, choices=["chart", "localized", "global"],
                   help="prior of the contact blend shapes: chart (default; placed at the contact vertex), "
                        "localized (per-vertex PCA cut to 3 cm of the hand) or global (per-vertex PCA)")
    p.add_argument("--prior-path", default=None, help="the prior file of that kind (default: the shipped asset)")
    from ..prior.scenarios import SCENARIO_KINDS

    p.add_argument("--prior-contact-kind", default=None, choices=["auto", "pooled", *SCENARIO_KINDS],
                   help="chart prior: the events it is built from: auto (default: the kind the tracked contact resembles, "
                        "from PRIOR_<kind>.npz beside the chart file), pooled (all kinds: the chart file itself) or one kind")
    p.add_argument("--no-prior-mixture", action="store_true",
                   help="chart prior: place the kind's single prior even where its mixture PRIOR_<kind>_mixture.npz lies beside it "
                        "(default: the mixture's cluster nearest the tracked contact)")


def _check_positive(value, name):
    from ..errors import UserError

    if value is not None and value < 1:
        raise UserError(f"{name}: expected >= 1, got {value}")


def _cmd_fit(args: argparse.Namespace) -> None:
    from ..errors import UserError
    from ..pipeline import fit_sequence
    from ..avatar.fit_config import FitConfig

    for v, n in ((args.iterations, "--iterations"), (args.checkpoint_every, "--checkpoint-every"), (args.image_every, "--image-every")):
        _check_positive(v, n)
    overrides = {"device": args.device, "seed": args.seed, "use_prior": not args.no_prior, "contact_loss": not args.no_contact_loss,
                 "contact_net": not args.no_contact_net}
    if args.prior_kind is not None:
        overrides["prior_kind"] = args.prior_kind
    if args.prior_path is not None:
        import pathlib

        overrides["prior_path"] = str(pathlib.Path(args.prior_path).resolve())
    if args.prior_contact_kind is not None:
        overrides["prior_contact_kind"] = args.prior_contact_kind
    if args.no_prior_mixture:
        overrides["prior_mixture"] = False
    if args.no_contact_gate:
        overrides["contact_gate"] = None
    overrides["depth"] = args.depth
    if args.depth_weight is not None:
        if args.depth_weight < 0:
            raise UserError(f"--depth-weight: expected a number >= 0, got {args.depth_weight}")
        overrides.setdefault("avatar_overrides", {})["depth_weight"] = float(args.depth_weight)
    if args.geometry is not None:
        overrides.setdefault("avatar_overrides", {})["geometry_template_residual"] = args.geometry == "template-residual"
    if args.encoding is not None:
        overrides.setdefault("avatar_overrides", {}).update(geometry_encoding=args.encoding, render_encoding=args.encoding)
    if args.anchor_weight is not None:
        if args.anchor_weight < 0:
            raise UserError(f"--anchor-weight: expected >= 0, got {args.anchor_weight}")
        overrides["anchor_weight"] = args.anchor_weight
    if args.geometry_warmup is not None:
        if args.geometry_warmup < 0:
            raise UserError(f"--geometry-warmup: expected >= 0, got {args.geometry_warmup}")
        overrides["geometry_warmup"] = args.geometry_warmup
    if args.main_lr_final is not None:
        if not 0.0 < args.main_lr_final <= 1.0:
            raise UserError(f"--main-lr-final: expected a fraction in (0, 1], got {args.main_lr_final}")
        overrides["main_lr_final"] = args.main_lr_final
    if args.occupancy_grid is not None:
        if args.occupancy_grid != 0 and args.occupancy_grid < 2:
            raise UserError(f"--occupancy-grid: expected 0 (off) or >= 2 cells per side, got {args.occupancy_grid}")
        overrides["occupancy_grid"] = args.occupancy_grid
    if args.frames_per_step is not None:
        if args.frames_per_step < 1:
            raise UserError(f"--frames-per-step: expected >= 1, got {args.frames_per_step}")
        overrides["frames_per_step"] = args.frames_per_step
    if args.matmul_precision is not None:
        overrides["matmul_precision"] = args.matmul_precision
    for key, v in (("iterations", args.iterations), ("checkpoint_every", args.checkpoint_every), ("image_every", args.image_every)):
        if v is not None:
            overrides[key] = v
    config = FitConfig.preset_named(args.preset, **overrides)
    trainer = fit_sequence(args.sequence, args.out, config, tracked=args.tracked, gt_params=args.gt_params, resume=args.resume,
                           force=args.force)
    last = trainer.history[-1] if trainer.history else {}
    print(f"wrote {args.out}: model.pt, checkpoints/, loss_curve.png, val/ ({trainer.iteration} iterations, "
          f"final loss {last.get('total', float('nan')):.4g}, {trainer.timings.get('fit_s', 0.0):.1f} s)")


def _cmd_export(args: argparse.Namespace) -> None:
    from ..avatar.export import export_run

    s = export_run(args.run, resolution=args.resolution, frames=args.frames, device=args.device, video=not args.no_video, force=args.force,
                   formats=args.formats or (), fps=args.fps)
    print(f"wrote {args.run}/export: {len(s['frames'])} frames, " + ", ".join(s["files"]) + f" ({s['seconds']:.1f} s)")
    if "rig" in s:
        r = s["rig"]
        print(f"rig: {r['vertices']} vertices, {sum(r['morph_targets'].values())} morph targets; posed with each frame's parameters it lies "
              f"{r['round_trip_mean_mm']:.3f} mm (mean; max {r['round_trip_max_mm']:.2f} mm) from that frame's mesh on the face")


def _cmd_eval(args: argparse.Namespace) -> None:
    import pathlib

    from ..errors import UserError
    from ..avatar.evaluate import evaluate_run
    from ..data.sequence import load_sequence

    run = pathlib.Path(args.run)
    if not run.is_dir():
        raise UserError(f"RUN: {run} is not a folder")
    if not pathlib.Path(args.gt).exists():
        raise UserError(f"--gt: {args.gt} does not exist")
    _check_positive(args.samples, "--samples")
    seq = load_sequence(args.gt)
    m = evaluate_run(run, seq, out=args.out, samples=args.samples, device=args.device, simulate=not args.no_sim, sequence_path=args.gt,
                     force=args.force)
    _print_mean(m["mean"])
    print(f"wrote {args.out or run}/report.md, metrics.json")


def _print_mean(mean: dict) -> None:
    from ..avatar.evaluate import HEADLINE_KEYS, format_against_template

    print(", ".join(f"{label} {'-' if mean.get(k) is None else format(mean[k], '.2f')}" for k, label in HEADLINE_KEYS))
    table = format_against_template(mean)
    if table:
        print("\nmean over frames, against the baseline the fit must beat:\n" + table)


def _cmd_run(args: argparse.Namespace) -> None:
    from ..errors import UserError
    from ..pipeline import run_chain, synthetic_demo

    _check_positive(args.iterations, "--iterations")
    if args.synthetic_demo:
        if args.sequence is not None:
            raise UserError("SEQ: give either SEQ or --synthetic-demo, not both")
        if args.depth_dir is not None or any(v is not None for v in model_options(args).values()):
            raise UserError("--depth-dir, --flame, --mano: only for a video or image-folder input, not with --synthetic-demo")
        info = synthetic_demo(args.out, preset=args.preset, iterations=args.iterations, device=args.device, frames=args.frames,
                              resolution=args.resolution, track_iterations=args.track_iterations, export_resolution=args.export_resolution,
                              depth=args.depth)
    else:
        if args.sequence is None:
            raise UserError("SEQ is required (or pass --synthetic-demo)")
        import pathlib

        from ..data.video import is_video_input

        given = pathlib.Path(args.sequence)
        if is_video_input(given) or (given.is_dir() and not (given / "sequence.json").exists()):
            # a video or a folder of images: preprocess it into OUT/sequence first (once)
            from ..data.preprocess import preprocess

            seq_dir = pathlib.Path(args.out) / "sequence"
            if not (seq_dir / "sequence.json").exists():
                preprocess(given, seq_dir, depth_dir=args.depth_dir, **model_options(args))
            args.sequence = str(seq_dir)
        elif args.depth_dir is not None:
            raise UserError(f"--depth-dir: only for a video or image-folder input; {given} is a sequence (its depth/ is read as is)")
        elif any(v is not None for v in model_options(args).values()):
            raise UserError(f"--flame, --mano: only for a video or image-folder input; {given} is a sequence (it records its models)")
        info = run_chain(args.sequence, args.out, preset=args.preset, iterations=args.iterations, device=args.device,
                         track_iterations=args.track_iterations, export_resolution=args.export_resolution, skip_track=args.no_track,
                         force=args.force, depth=args.depth)
    t = info["timings"]
    print("timings: " + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in t.items()) + f" (load average at start {info['load_average_start']})")
    if info.get("mean"):
        _print_mean(info["mean"])
        print(f"report (metrics, pictures, per-frame table): {info['report']}")


def _cmd_ablation(args: argparse.Namespace) -> None:
    from ..pipeline import run_fit_ablation

    _check_positive(args.iterations, "--iterations")
    r = run_fit_ablation(args.sequence, args.out, preset=args.preset, iterations=args.iterations, device=args.device, tracked=args.tracked,
                         gt_params=args.gt_params, export_resolution=args.export_resolution, variants=args.variants,
                         prior_kind=args.prior_kind, prior_path=args.prior_path, prior_contact_kind=args.prior_contact_kind,
                         prior_mixture=False if args.no_prior_mixture else None, seeds=args.seeds, simulate=not args.no_sim, depth=args.depth, geometry=args.geometry)
    from ..pipeline import _prior_note

    print(f"preset {r['preset']}, {r['iterations']} iterations, parameters {r['params']}, {r['seconds']:.0f} s, "
          f"prior {_prior_note(r['rows'])}")
    print(r["table"])
    if r["paired"]:
        from ..pipeline import format_paired_comparison

        print("\nseed by seed against full:")
        print(format_paired_comparison(r["paired"]))
    print(f"wrote {args.out}/ablation.md, ablation.json")
