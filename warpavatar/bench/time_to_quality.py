"""``python -m warpavatar.bench.time_to_quality [--variants V ...] [--minutes M] [--reference-factor K] [--evals N] [--kind K] [--frames T] [--resolution R] [--seed S] [--device cpu|cuda] [--export-resolution N] [--score-frames N] [--out DIR] [--time-limit S]``

Time to quality of avatar fits: each variant trains on the same synthetic sequence (ground-truth
parameters and sensor depth: the geometry's upper bound, as issue 24 asks) for a wall-clock
budget, and is scored at ``--evals`` evenly spaced moments of its training time (the clock stops
while it is scored) on ``--score-frames`` frames spread over the sequence: face CD,
contact-region CD (raw and after rigid alignment, `eval`'s figures) and the PSNR of the
validation frame over its face pixels. The first variant is the reference and trains
``--reference-factor`` times as long; the table gives, per variant, its steps per second, its
figures at the end, and its *time to quality*: the training time at which its face CD and
contact CD first reached the reference's final values (– if never), and the ratio of the
reference's time to it.

Variants: ``full`` (the full preset), ``full-hashgrid`` (the full preset with hash-grid
encodings, ``fit --encoding hashgrid``), ``full-occupancy`` (empty-space skipping of the march,
``FitConfig.occupancy_grid`` 32), ``full-hashgrid-occupancy`` (both), ``full-tf32``,
``full-occupancy-tf32``, ``full-hashgrid-occupancy-tf32`` (TF32 matrix products,
``FitConfig.matmul_precision`` "high"), ``full-occupancy-rays8k`` (the grid and 8192 rays a
step instead of 2048), ``full-rays8k`` (8192 rays), ``full-frames4`` (four frames of 2048 rays a
step), ``full-refine8`` (the first bracket in 8 parts, 2 secant steps), ``tiny``,
``tiny-hashgrid``, ``tiny-occupancy``. With ``--out``: report.md,
results.json and curves.png (face CD against training time); each variant's run folders stay
under ``DIR/runs``. With ``--time-limit S`` a call stops after S seconds and the same command
continues it (the sequence, the finished variants and the running one's clock, curve and
checkpoint are kept in ``DIR``): a GPU machine's calls may be shorter than the reference's run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys
import tempfile
import time

import numpy as np

from ..errors import UserError

_HASH = {"geometry_encoding": "hashgrid", "render_encoding": "hashgrid"}
_SKIP = {"occupancy_grid": 32}
_TF32 = {"matmul_precision": "high"}
# name: (preset, AvatarConfig overrides, FitConfig overrides)
VARIANTS = {
    "full": ("full", {}, {}),
    "full-hashgrid": ("full", _HASH, {}),
    "full-occupancy": ("full", {}, _SKIP),
    "full-hashgrid-occupancy": ("full", _HASH, _SKIP),
    "full-tf32": ("full", {}, _TF32),
    "full-occupancy-tf32": ("full", {}, {**_SKIP, **_TF32}),
    "full-hashgrid-occupancy-tf32": ("full", _HASH, {**_SKIP, **_TF32}),
    "full-occupancy-rays8k": ("full", {"rays_per_frame": 8192}, _SKIP),
    # the GPU step is launch-bound (docs/fit.md, "Speed on a GPU"): more rays a step cost little
    "full-rays8k": ("full", {"rays_per_frame": 8192}, {}),
    "full-frames4": ("full", {}, {"frames_per_step": 4}),
    "full-refine8": ("full", {"march_refine": 8, "secant_steps": 2}, {}),
    "tiny": ("tiny", {}, {}),
    "tiny-hashgrid": ("tiny", _HASH, {}),
    "tiny-occupancy": ("tiny", {}, _SKIP),
}
KEYS = (("chamfer_mm", "face CD"), ("contact_chamfer_mm", "contact CD"), ("aligned_chamfer_mm", "aligned CD"),
        ("aligned_contact_chamfer_mm", "aligned contact CD"))


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Peak signal-to-noise ratio [dB] of two images in [0, 1], over the pixels of ``mask`` [H, W]
    (None: all)."""
    err = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2
    mse = float(err[np.asarray(mask, bool)].mean() if mask is not None else err.mean())
    return float("inf") if mse == 0 else 10.0 * math.log10(1.0 / mse)


def score_frames(frame_count: int, validation: int, count: int) -> list[int]:
    """``count`` frame indices spread evenly over the sequence, the validation frame among them."""
    picked = {int(round(x)) for x in np.linspace(0, frame_count - 1, max(1, count))}
    picked = sorted(picked - {min(picked, key=lambda i: abs(i - validation))} | {validation}) if count > 1 else [validation]
    return picked


def _score(trainer, run: pathlib.Path, seq, sequence_path, *, device: str, export_resolution: int, frames: list[int]) -> dict:
    """Export and evaluate the trainer's current state on ``frames``, and the validation frame's PSNR."""
    import contextlib
    import io

    from ..avatar.evaluate import evaluate_run
    from ..avatar.export import export_run
    from ..avatar.render import render_frame

    trainer.save_final()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        export_run(run, resolution=export_resolution, frames=frames, device=device, video=False, progress=False, force=True)
        metrics = evaluate_run(run, seq, device=device, simulate=False, sequence_path=sequence_path, force=True)
    i = trainer.validation_frame
    was = trainer.avatar.training
    trainer.avatar.eval()
    try:
        rgb = render_frame(trainer.avatar, trainer.data, i, device=device)["rgb"]
    finally:
        trainer.avatar.train(was)
    out = {k: metrics["mean"].get(k) for k, _ in KEYS}
    # every mean figure of eval (F5, the posed template's CDs beside the fit's, ...): the full
    # preset's table of a run (issue 23) comes from the same scorings
    out["eval"] = {k: v for k, v in metrics["mean"].items() if v is None or isinstance(v, (int, float))}
    # over the true face pixels: the avatar renders no background, so a whole-image PSNR would
    # measure the backdrop (measured: 6.6 dB at every scoring of a first GPU run)
    out["psnr_db"] = psnr(rgb, trainer.data.images[i].numpy(), trainer.data.face_masks[i].numpy())
    return out


class TimeLimitReached(Exception):
    """This call's ``--time-limit`` ran out; the variant's state is saved for the next call."""


def _state_path(run: pathlib.Path) -> pathlib.Path:
    return run / "ttq_state.json"


def run_variant(name: str, seq, sequence_path, out: pathlib.Path, *, minutes: float, evals: int, device: str,
                export_resolution: int, score_count: int = 4, deadline: float | None = None, log=print) -> dict:
    """Train variant ``name`` for ``minutes`` of training time, scored ``evals`` times.

    The variant's clock, scorings and a checkpoint are kept in its run folder
    (``ttq_state.json``, ``checkpoints/``): when ``deadline`` (a ``time.perf_counter()`` value)
    passes, the state is saved and :class:`TimeLimitReached` raised, and the next call with the
    same folder continues the clock and the curve from there (a finished variant is read back).
    Why: a GPU call may be shorter than the reference's 40 minutes."""
    from ..avatar.fit_config import FitConfig
    from ..avatar.frames import build_models, frame_data_from_params, resolve_params
    from ..avatar.trainer import Trainer, latest_checkpoint
    from ..fileio import read_json, write_json
    from ..tracking.tracker import hand_side_of

    run = out / name
    saved = read_json(_state_path(run)) if _state_path(run).is_file() else None
    if saved is not None and saved.get("minutes") != minutes:
        raise UserError(f"{_state_path(run)}: variant {name} was started for {saved.get('minutes')} min, not {minutes}; "
                        "use another --out")
    if saved is not None and saved.get("done"):
        log(f"[time_to_quality] {name}: finished in an earlier call ({saved['curve'][-1]['train_s']:.0f} s), read back")
        return saved["result"]
    preset, avatar_overrides, fit_overrides = VARIANTS[name]
    config = FitConfig.preset_named(preset, device=device, depth="sensor", iterations=10**7, checkpoint_every=0, image_every=0,
                                    progress=False, params_source="ground_truth", **fit_overrides)
    config = dataclasses.replace(config, avatar_overrides={**config.avatar_overrides, **avatar_overrides})
    if device == "cpu" and preset == "full":
        config = dataclasses.replace(config, cpu_threads=None)
    head, hand = build_models(hand_side_of(seq))
    data = frame_data_from_params(seq, resolve_params(seq, "ground_truth"), head, hand, depth=config.depth)
    resuming = saved is not None and latest_checkpoint(run) is not None
    trainer = Trainer(data, config, run, sequence_path=pathlib.Path(sequence_path).resolve(), head=head, resume=resuming)
    trainer.write_setup()
    trained, curve = 0.0, []
    if resuming:
        trainer.resume()
        trained, curve = float(saved["trained"]), list(saved["curve"])
        log(f"[time_to_quality] {name}: continuing at {trained:.0f} s of training, step {trainer.iteration}")
    budget = 60.0 * minutes
    marks = [budget * (k + 1) / evals for k in range(evals)]
    frames = score_frames(data.frame_count, trainer.validation_frame, score_count)

    def save_state(done: bool = False, result: dict | None = None) -> None:
        if not done:
            trainer.save_checkpoint()
        write_json(_state_path(run), {"variant": name, "minutes": minutes, "trained": trained, "curve": curve, "done": done,
                                      "result": result})

    from ..interop import cpu_threads
    from .common import synchronize

    with cpu_threads(config.cpu_threads, device):
        for mark in marks[len(curve):]:
            synchronize(device)
            t0 = time.perf_counter()
            stopped = False
            while trained + (time.perf_counter() - t0) < mark:
                if deadline is not None and time.perf_counter() >= deadline:
                    stopped = True
                    break
                logs = trainer.step()
                if not math.isfinite(logs["total"]):
                    raise RuntimeError(f"{name}: the loss became {logs['total']} at step {trainer.iteration}")
            synchronize(device)
            trained += time.perf_counter() - t0
            # a scoring that the deadline would cut off (as long as the last one) is left to the
            # next call, which scores at once: it finds the clock at this mark
            expected = curve[-1]["score_s"] if curve else 0.0
            if stopped or (deadline is not None and time.perf_counter() + expected > deadline):
                save_state()
                raise TimeLimitReached(f"{name}: stopped by --time-limit at {trained:.0f} s of {budget:.0f} s of training "
                                       f"(step {trainer.iteration}); the same command continues it")
            t1 = time.perf_counter()
            point = {"train_s": round(trained, 2), "steps": trainer.iteration,
                     **_score(trainer, run, seq, sequence_path, device=device, export_resolution=export_resolution, frames=frames)}
            point["score_s"] = round(time.perf_counter() - t1, 1)
            curve.append(point)
            save_state()
            log(f"[time_to_quality] {name}: {trained:.0f} s, {trainer.iteration} steps, face CD {point['chamfer_mm']:.2f} mm, "
                f"contact CD {_fmt(point['contact_chamfer_mm'])} mm, PSNR {point['psnr_db']:.2f} dB (scored in {point['score_s']:.0f} s)")
    result = {"variant": name, "preset": preset, "avatar_overrides": avatar_overrides, "fit_overrides": fit_overrides,
              "minutes": minutes, "score_frames": frames, "curve": curve,
              "steps_per_s": curve[-1]["steps"] / max(curve[-1]["train_s"], 1e-9)}
    save_state(done=True, result=result)
    for ckpt in (run / "checkpoints").glob("ckpt_*.pt"):  # finished: model.pt holds its last state
        ckpt.unlink()
    return result


def _fmt(x, fmt=".2f"):
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def time_to(curve: list[dict], targets: dict) -> float | None:
    """The first training time [s] of ``curve`` at which every metric of ``targets`` is at or
    below its target value (metrics a point lacks count as not reached); None if never."""
    for p in curve:
        if all(p.get(k) is not None and p[k] <= v for k, v in targets.items()):
            return p["train_s"]
    return None


def format_table(results: list[dict]) -> str:
    ref = results[0]
    final = ref["curve"][-1]
    targets = {k: final[k] for k in ("chamfer_mm", "contact_chamfer_mm") if final.get(k) is not None}
    ref_time = time_to(ref["curve"], targets)
    lines = ["| variant | minutes | steps/s | face CD | contact CD | aligned CD | aligned contact CD | PSNR dB | time to the reference's final CDs | ratio |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        last = r["curve"][-1]
        t = time_to(r["curve"], targets)
        ratio = "–" if t is None or ref_time is None else f"{ref_time / t:.2f}×"
        lines.append(f"| {r['variant']} | {r['minutes']:g} | {r['steps_per_s']:.2f} | {_fmt(last['chamfer_mm'])} | "
                     f"{_fmt(last['contact_chamfer_mm'])} | {_fmt(last['aligned_chamfer_mm'])} | {_fmt(last['aligned_contact_chamfer_mm'])} | "
                     f"{_fmt(last['psnr_db'])} | {'–' if t is None else f'{t:.0f} s'} | {ratio} |")
    return "\n".join(lines)


def _plot(results: list[dict], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for r in results:
        t = [p["train_s"] / 60 for p in r["curve"]]
        for ax, key in zip(axes, ("chamfer_mm", "contact_chamfer_mm", "psnr_db")):
            ax.plot(t, [np.nan if p[key] is None else p[key] for p in r["curve"]], marker="o", label=r["variant"])
    for ax, title in zip(axes, ("face CD [mm]", "contact CD [mm]", "validation PSNR [dB]")):
        ax.set_xlabel("training time [min]")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


_SEQUENCE_ARGS = ("kind", "frames", "resolution", "seed")


def _sequence(args, out: pathlib.Path) -> pathlib.Path:
    """The synthetic sequence of ``args`` in ``out/sequence``: generated, or the one an earlier
    call of the same kind, frames, resolution and seed left there (refused if it was another)."""
    from ..data.sequence import save_sequence
    from ..data.subject import make_subject
    from ..data.synth import generate_sequence
    from ..fileio import read_json, write_json

    made = {k: getattr(args, k) for k in _SEQUENCE_ARGS}
    record = out / "ttq_sequence.json"
    if record.is_file() and (out / "sequence").is_dir():
        old = read_json(record)
        if old != made:
            raise UserError(f"{record}: --out holds a sequence of other settings ({old}, not {made}); use another --out")
        return out / "sequence"
    t0 = time.perf_counter()
    seq = generate_sequence(make_subject(args.seed), args.kind, frames=args.frames, resolution=args.resolution, seed=args.seed,
                            device=args.device)
    path = save_sequence(seq, out / "sequence", overwrite=True)
    write_json(record, made)
    print(f"[time_to_quality] sequence {args.kind} s{args.seed}, {args.frames} frames at {args.resolution} px "
          f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    return path


def main(argv=None) -> int:
    from ..data.synth import SEQUENCE_TYPES

    parser = argparse.ArgumentParser(prog="python -m warpavatar.bench.time_to_quality", description=__doc__.split("\n\n")[1])
    parser.add_argument("--variants", nargs="+", default=["full", "full-hashgrid"], choices=list(VARIANTS),
                        help="the first is the reference (default: full full-hashgrid)")
    parser.add_argument("--minutes", type=float, default=10.0, help="training time of each variant but the first (default 10)")
    parser.add_argument("--reference-factor", type=float, default=4.0, help="the reference trains this many times as long (default 4)")
    parser.add_argument("--evals", type=int, default=5, help="scorings per variant, evenly spaced in its training time (default 5)")
    parser.add_argument("--kind", default="index_cheek", help="interaction kind of the synthetic sequence (default index_cheek)")
    parser.add_argument("--frames", type=int, default=100, help="frames (default 100)")
    parser.add_argument("--resolution", type=int, default=256, help="image side [px] (default 256)")
    parser.add_argument("--seed", type=int, default=1, help="subject and motion seed (default 1)")
    parser.add_argument("--device", default="cuda", choices=["cpu", "cuda"])
    parser.add_argument("--export-resolution", type=int, default=128, help="marching-cubes cells for the scorings (default 128)")
    parser.add_argument("--score-frames", type=int, default=4, help="frames scored, spread over the sequence, the validation frame "
                        "among them (default 4)")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="folder for report.md, results.json, curves.png and the runs; "
                        "a folder of an earlier call of the same settings is continued (its sequence, finished variants, "
                        "the clock of an unfinished one)")
    parser.add_argument("--time-limit", type=float, default=None, metavar="S",
                        help="stop after S seconds of this call, saving the running variant's state in --out for the next call")
    args = parser.parse_args(argv)
    try:
        if args.kind not in SEQUENCE_TYPES:
            raise UserError(f"--kind: expected one of {', '.join(SEQUENCE_TYPES)}, got {args.kind!r}")
        if not (args.minutes > 0 and args.reference_factor > 0 and args.evals >= 1):
            raise UserError("--minutes, --reference-factor: expected > 0; --evals: expected >= 1")
        if args.device == "cuda":
            import torch

            if not torch.cuda.is_available():
                raise UserError("--device: cuda requested but no CUDA device is available")
        if args.time_limit is not None and not (args.time_limit > 0 and args.out is not None):
            raise UserError("--time-limit: expected a number of seconds > 0, with --out (where the state is kept)")
        deadline = None if args.time_limit is None else time.perf_counter() + args.time_limit
        with tempfile.TemporaryDirectory(prefix="warpavatar-ttq-") as tmp:
            out = args.out if args.out is not None else pathlib.Path(tmp)
            out.mkdir(parents=True, exist_ok=True)
            seq_path = _sequence(args, out)
            from ..data.sequence import load_sequence

            seq = load_sequence(seq_path)
            results = []
            try:
                for k, name in enumerate(args.variants):
                    minutes = args.minutes * (args.reference_factor if k == 0 else 1.0)
                    results.append(run_variant(name, seq, seq_path, out / "runs", minutes=minutes, evals=args.evals, device=args.device,
                                               export_resolution=args.export_resolution, score_count=args.score_frames,
                                               deadline=deadline, log=lambda s: print(s, file=sys.stderr, flush=True)))
            except TimeLimitReached as exc:
                print(f"[time_to_quality] {exc}; finished so far: {', '.join(r['variant'] for r in results) or 'none'}",
                      file=sys.stderr, flush=True)
                return 0
            table = format_table(results)
            print(table)
            if args.out is not None:
                (out / "results.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "results": results},
                                                             indent=2))
                command = "python -m warpavatar.bench.time_to_quality " + " ".join(sys.argv[1:] if argv is None else argv)
                (out / "report.md").write_text(f"# Time to quality\n\n`{command.strip()}`\n\nReference: {args.variants[0]} "
                                               f"({args.minutes * args.reference_factor:g} min).\n\n{table}\n\n![curves](curves.png)\n")
                _plot(results, out / "curves.png")
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
