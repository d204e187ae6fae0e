"""``warpavatar synth``: render a synthetic hand-face interaction sequence with ground truth."""

from __future__ import annotations

import argparse

SEQUENCE_CHOICES = ("index_cheek", "palm_cheek", "chin_rest", "jaw_slide", "two_finger_press")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "synth",
        help="render a synthetic hand-face sequence (RGB, masks, depth, normals, GT meshes, contact field, noisy estimates)",
        description="Render a synthetic hand-face interaction sequence with ground truth into a sequence folder "
        "(format: docs/sequence_format.md) plus a contact sheet.",
    )
    p.add_argument("--out", required=True, help="output sequence folder (must not exist unless --overwrite)")
    p.add_argument("--subject", type=int, default=0, help="subject seed (identity, texture, hand shape); default 0")
    p.add_argument("--difficulty", default="hard", choices=["easy", "hard"],
                   help="hard (default): person-specific relief the head model's shape space cannot express (brow ridge, "
                   "cheekbones, jaw line, ...; the posed template scores a face CD of 1.5-2.1 mm); easy: without it (0.2-0.6 mm; "
                   "docs/sequence_format.md)")
    p.add_argument("--sequence", default="index_cheek", help=f"interaction type: {', '.join(SEQUENCE_CHOICES)} (default index_cheek)")
    p.add_argument("--frames", type=int, default=8, help="number of frames, >= 3 (default 8)")
    p.add_argument("--resolution", type=int, default=256, help="image side in pixels (default 256)")
    p.add_argument("--seed", type=int, default=0, help="seed of the motion, contact event and estimate noise (default 0)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch/Warp device (default cpu)")
    p.add_argument("--framing", default="head", choices=["head", "scene"],
                   help="head (default): a ~31 deg view of the head, the hand may leave the picture; scene: the view widened "
                   "until head and hand stay in every frame, as a phone filming the touch would (what the video front end is scored on)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> None:
    import pathlib
    import sys
    import time

    from ..errors import UserError

    if args.sequence not in SEQUENCE_CHOICES:
        raise UserError(f"--sequence: unknown type {args.sequence!r}; choose one of {', '.join(SEQUENCE_CHOICES)}")
    if args.frames < 3:
        raise UserError(f"--frames: expected at least 3, got {args.frames}")
    if args.resolution < 16 or args.resolution > 4096:
        raise UserError(f"--resolution: expected 16..4096 pixels, got {args.resolution}")
    out = pathlib.Path(args.out)
    if out.exists() and not args.overwrite:
        raise UserError(f"--out: {out} already exists (pass --overwrite to replace it)")
    if out.exists() and not out.is_dir():
        raise UserError(f"--out: {out} exists and is not a folder")

    from ..data.sequence import is_sequence_folder

    if out.exists() and not is_sequence_folder(out):  # checked before the minutes of rendering, and again when saving
        raise UserError(f"--out: {out} exists and is not a warpavatar sequence folder; refusing to replace it")

    from ..data.sequence import save_sequence
    from ..data.subject import make_subject
    from ..data.synth import generate_sequence

    t0 = time.perf_counter()

    def progress(stage: str) -> None:
        print(f"\rsynth {args.sequence}: {stage:<10} {time.perf_counter() - t0:6.1f} s", end="", file=sys.stderr, flush=True)

    subject = make_subject(args.subject, difficulty=args.difficulty)
    progress("subject")
    seq = generate_sequence(subject, args.sequence, frames=args.frames, resolution=args.resolution, seed=args.seed, device=args.device,
                             framing=args.framing, progress=progress)
    save_sequence(seq, out, overwrite=args.overwrite)
    elapsed = time.perf_counter() - t0
    print(file=sys.stderr)
    print(
        f"wrote {out} ({seq.frame_count} frames {args.resolution}x{args.resolution}, "
        f"max contact displacement {seq.meta['max_contact_displacement_mm']:.1f} mm, {elapsed:.1f} s, "
        f"{60.0 * seq.frame_count / elapsed:.1f} frames/min)"
    )
