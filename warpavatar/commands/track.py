"""``warpavatar track`` and ``warpavatar track-ablation``: hand-face joint tracking of a sequence."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser("track", help="refine a sequence's per-frame face and hand parameters (landmarks, depth order, contact, penetration, smoothness)")
    p.add_argument("sequence", help="sequence folder (with sequence.json)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--config-preset", default="full", help="full (default), landmarks, smooth, contact, depth, paper, released")
    p.add_argument("--iterations", type=int, default=None, help="total iterations (split 1:2 between stage 1 and stage 2)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch/Warp device")
    p.add_argument("--no-video", action="store_true", help="skip overlay PNGs and the mp4")
    p.add_argument("--depth", default="estimate", choices=["estimate", "sensor"],
                   help="what the depth terms read: the monocular depth_estimate/ calibrated to the face (default) or the metric "
                   "depth/ (sensor depth: also places the face)")
    p.set_defaults(func=_cmd_track)

    p = subparsers.add_parser("track-ablation", help="run the tracking ablation (landmarks only ... full) on synthetic sequences and print a table")
    p.add_argument("--sequences", nargs="*", default=None, help="sequence folders (default: generate the small benchmark set into OUT/sequences)")
    p.add_argument("--out", required=True, help="output folder (table.md, table.json)")
    p.add_argument("--frames", type=int, default=6, help="frames per generated sequence")
    p.add_argument("--resolution", type=int, default=96, help="image side of generated sequences [px]")
    p.add_argument("--subjects", type=int, nargs="*", default=[1, 2], help="subject seeds of generated sequences")
    p.add_argument("--difficulty", default="hard", choices=["easy", "hard"], help="relief of the generated subjects (as synth --difficulty)")
    p.add_argument("--types", nargs="*", default=["index_cheek", "palm_cheek", "chin_rest", "jaw_slide"], help="interaction types of generated sequences")
    p.add_argument("--iterations", type=int, default=None, help="total iterations per run (split 1:2 between the stages)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch/Warp device")
    p.set_defaults(func=_cmd_ablation)


def _config(preset: str, iterations: int | None, depth: str = "estimate"):
    from ..errors import UserError
    from ..tracking.tracker import config_preset

    overrides = {"depth_source": depth}
    if iterations is not None:
        if iterations < 2:
            raise UserError(f"--iterations: expected >= 2, got {iterations}")
        overrides.update(iterations_stage1=iterations // 3, iterations_stage2=iterations - iterations // 3)
    return config_preset(preset, **overrides)


def _cmd_track(args: argparse.Namespace) -> None:
    from ..data.sequence import load_sequence
    from ..tracking.outputs import track_sequence_to_folder

    config = _config(args.config_preset, args.iterations, args.depth)
    seq = load_sequence(args.sequence)
    summary = track_sequence_to_folder(seq, args.out, config=config, device=args.device, source=args.sequence, video=not args.no_video)
    print(f"wrote {args.out}: " + ", ".join(summary["files"]))
    if "metrics" in summary:
        s = summary["metrics"]["summary"]
        i = summary["metrics"]["initial"]
        print(f"relative translation {i['median_relative_translation_mm']:.1f} -> {s['median_relative_translation_mm']:.1f} mm (median), "
              f"max penetration {i['median_max_penetration_mm']:.1f} -> {s['median_max_penetration_mm']:.1f} mm, "
              f"landmarks {i['mean_landmark_px']:.2f} -> {s['mean_landmark_px']:.2f} px")


def _cmd_ablation(args: argparse.Namespace) -> None:
    from ..tracking.ablation import run_ablation

    config_overrides = {}
    if args.iterations is not None:
        config_overrides = {"iterations_stage1": args.iterations // 3, "iterations_stage2": args.iterations - args.iterations // 3}
    table = run_ablation(out=args.out, sequences=args.sequences, frames=args.frames, resolution=args.resolution,
                         subjects=args.subjects, types=args.types, device=args.device, config_overrides=config_overrides,
                         difficulty=args.difficulty)
    print(table)
