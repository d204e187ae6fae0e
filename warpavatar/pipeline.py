"""Chains of the avatar steps: fit a sequence folder, ``run`` (track → fit → export → eval),
the synthetic demo, and the fit ablation (full / no PCA prior / no contact loss / no contact
network on one sequence, one table).

Folder layout of ``run`` (OUT)::

    OUT/track/      warpavatar track output (tracked_params.json, overlays, ...)
    OUT/fit/        the fit run (see warpavatar.avatar.trainer), with export/ and, with ground truth,
                    report.md + metrics.json
    OUT/run.json    the steps' wall times and the load average when the chain started
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import shutil
import sys
import time

import numpy as np

from .errors import ProvenanceMismatch, UserError

__all__ = ["fit_sequence", "run_chain", "synthetic_demo", "run_fit_ablation", "ABLATIONS", "format_ablation_table"]

# name -> FitConfig switches
ABLATIONS = {
    "full": {},
    "no_prior": {"use_prior": False},
    "no_contact_loss": {"contact_loss": False},
    "no_contact_net": {"contact_net": False},
}

DEMO = {"subject": 0, "difficulty": "hard", "sequence": "index_cheek", "frames": 4, "resolution": 64, "seed": 0}


def _load_sequence(path):
    from .data.sequence import load_sequence

    p = pathlib.Path(path)
    if not p.exists():
        raise UserError(f"SEQ: {p} does not exist")
    return load_sequence(p)


def fit_sequence(sequence_path, out, config, *, tracked=None, gt_params: bool = False, resume: bool = False, sequence=None,
                 force: bool = False):
    """Fit the avatar to a sequence folder. Parameters: ``tracked`` (folder / json) if given,
    the ground truth with ``gt_params``, else the sequence's initial estimates. Returns the Trainer.
    ``force``: go on where the inputs do not match what the run or the tracked file record
    (:mod:`warpavatar.avatar.provenance`)."""
    from .avatar.trainer import Trainer
    from .avatar.frames import build_models, frame_data_from_params, resolve_params

    seq = sequence if sequence is not None else _load_sequence(sequence_path)
    if tracked is not None and gt_params:
        raise UserError("--tracked and --gt-params: give at most one parameter source")
    source = "tracked" if tracked is not None else ("ground_truth" if gt_params else "estimate")
    config = dataclasses.replace(config, params_source=source)
    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out: {out} is a file, not a folder")
    if not resume and ((out / "model.pt").exists() or (out / "fit_config.json").exists()
                       or ((out / "checkpoints").exists() and any((out / "checkpoints").glob("ckpt_*.pt")))):
        raise UserError(f"--out: {out} already holds a fit run (pass --resume to continue it, or pick another folder)")
    params = resolve_params(seq, source, tracked)
    tracked_file = None
    if tracked is not None:
        from .avatar.provenance import check_tracked_sequence

        tracked_file = pathlib.Path(tracked) / "tracked_params.json" if pathlib.Path(tracked).is_dir() else pathlib.Path(tracked)
        check_tracked_sequence(tracked_file, params, sequence_path, force=force)
    from .models.loading import MODELS_META_KEY
    from .tracking.tracker import hand_side_of

    head, hand = build_models(hand_side_of(seq), seq.meta.get(MODELS_META_KEY))
    data = frame_data_from_params(seq, params, head, hand, depth=config.depth)
    trainer = Trainer(data, config, out, sequence_path=None if sequence_path is None else pathlib.Path(sequence_path).resolve(), head=head,
                      resume=resume, tracked_path=tracked_file, force=force)
    trainer.fit(resume=resume)
    return trainer


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def run_chain(sequence_path, out, *, preset: str = "tiny", iterations: int | None = None, device: str = "cpu",
              track_iterations: int | None = None, export_resolution: int | None = None, skip_track: bool = False,
              extra_timings: dict | None = None, force: bool = False, depth: str = "none", refit_changed: bool = False) -> dict:
    """track → fit → export → eval (eval when the sequence has ground truth). Returns run.json.
    ``depth``: "sensor" tracks and fits with the sequence's metric depth/ maps, "estimate" fits
    with its monocular depth_estimate/ as well (tracking always reads it), "none" (docs/fit.md, "Depth").
    A fit already in OUT/fit is resumed only when it was made from the same sequence and settings,
    unless ``force`` (:mod:`warpavatar.avatar.provenance`); with ``refit_changed`` one made from
    other inputs is deleted and fitted afresh instead of refused (the demo's own folder, whose
    inputs change with the code that makes them)."""
    from .avatar.evaluate import evaluate_run
    from .avatar.export import export_run
    from .fileio import write_json
    from .avatar.fit_config import FitConfig

    out = pathlib.Path(out)
    seq = _load_sequence(sequence_path)
    timings = dict(extra_timings or {})
    info = {"format": "warpavatar.run", "sequence": str(sequence_path), "preset": preset, "depth": depth, "load_average_start": _loadavg(),
            "cpu_count": os.cpu_count()}
    tracked = None
    if not skip_track:
        from .commands.track import _config
        from .tracking.outputs import track_sequence_to_folder

        t0 = time.perf_counter()
        cfg = _config("full", track_iterations, "sensor" if depth == "sensor" else "estimate")
        track_sequence_to_folder(seq, out / "track", config=cfg, device=device, source=str(sequence_path), video=True)
        timings["track_s"] = time.perf_counter() - t0
        tracked = out / "track"
    t0 = time.perf_counter()
    overrides = {"device": device, "depth": depth}
    if iterations is not None:
        overrides["iterations"] = int(iterations)
    config = FitConfig.preset_named(preset, **overrides)
    if preset == "full" and device == "cpu":
        config = dataclasses.replace(config, cpu_threads=None)
    fit_dir = out / "fit"
    try:
        fit_sequence(sequence_path, fit_dir, config, tracked=tracked, sequence=seq,
                     resume=(fit_dir / "checkpoints").exists() or (fit_dir / "model.pt").exists(), force=force)
    except ProvenanceMismatch as exc:
        if not refit_changed:
            raise
        print(f"run: {fit_dir} was made from other inputs ({exc}); fitting afresh", file=sys.stderr)
        shutil.rmtree(fit_dir)
        fit_sequence(sequence_path, fit_dir, config, tracked=tracked, sequence=seq, force=force)
    if (fit_dir / "model.pt").exists():
        # the finished fit's model.pt is all that export and eval read, and a rerun resumes from
        # it; the intermediate checkpoints (two more copies of model and optimiser) only serve
        # `fit --resume` of an unfinished fit
        shutil.rmtree(fit_dir / "checkpoints", ignore_errors=True)
    timings["fit_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = export_resolution or (96 if preset == "tiny" else 256)
    export_run(out / "fit", resolution=res, device=device, force=force)
    timings["export_s"] = time.perf_counter() - t0
    metrics = None
    if seq.ground_truth is not None:
        t0 = time.perf_counter()
        metrics = evaluate_run(out / "fit", seq, device=device, sequence_path=sequence_path, force=force)
        timings["eval_s"] = time.perf_counter() - t0
    timings["total_s"] = sum(v for k, v in timings.items() if k.endswith("_s") and k != "total_s")
    info.update(timings=timings, load_average_end=_loadavg(), report=str(out / "fit" / "report.md") if metrics else None,
                mean=metrics["mean"] if metrics else None)
    write_json(out / "run.json", info)
    return info


def synthetic_demo(out, *, preset: str = "tiny", iterations: int | None = None, device: str = "cpu", frames: int | None = None,
                   resolution: int | None = None, track_iterations: int | None = None, export_resolution: int | None = None,
                   depth: str = "none") -> dict:
    """synth (small defaults, ``DEMO``) into OUT/sequence, then :func:`run_chain` on it (``depth``: see there;
    a synthetic sequence's depth/ is its ground truth, so "sensor" shows what a depth camera would add)."""
    from .data.sequence import save_sequence
    from .data.subject import make_subject
    from .data.synth import generate_sequence

    out = pathlib.Path(out)
    seq_dir = out / "sequence"
    t0 = time.perf_counter()
    load0 = _loadavg()
    seq = generate_sequence(make_subject(DEMO["subject"], difficulty=DEMO["difficulty"]), DEMO["sequence"], frames=frames or DEMO["frames"],
                            resolution=resolution or DEMO["resolution"], seed=DEMO["seed"], device=device)
    if (seq_dir / "sequence.json").exists():
        # a demo folder of another version: its sequence stays only if this code makes the same
        # one (then the fit resumes); otherwise it is replaced, and run_chain fits afresh
        from .data.sequence import sequence_fingerprint

        fresh = out / "sequence.new"
        shutil.rmtree(fresh, ignore_errors=True)
        save_sequence(seq, fresh, overwrite=False)
        if sequence_fingerprint(fresh) == sequence_fingerprint(seq_dir):
            shutil.rmtree(fresh)
        else:
            print(f"run: {seq_dir} was made by other code; replaced by this version's", file=sys.stderr)
            shutil.rmtree(seq_dir)
            fresh.rename(seq_dir)
    else:
        save_sequence(seq, seq_dir, overwrite=False)
    synth_s = time.perf_counter() - t0
    info = run_chain(seq_dir, out, preset=preset, iterations=iterations, device=device, track_iterations=track_iterations,
                     export_resolution=export_resolution, extra_timings={"synth_s": synth_s}, depth=depth, refit_changed=True)
    info["load_average_start"] = load0
    from .fileio import write_json

    write_json(out / "run.json", info)
    return info


def format_ablation_table(rows: list[dict]) -> str:
    """One Markdown row per variant: its headline metrics (mean ± standard deviation over seeds
    where a row has ``spread``)."""
    from .avatar.evaluate import HEADLINE_KEYS

    head = "| variant | " + " | ".join(label for _, label in HEADLINE_KEYS) + " |"
    sep = "|---" * (len(HEADLINE_KEYS) + 1) + "|"
    lines = [head, sep]
    for r in rows:
        spread = r.get("spread") or {}
        vals = ["–" if r["metrics"].get(k) is None else f"{r['metrics'][k]:.2f}" + (f" ± {spread[k]:.2f}" if spread.get(k) is not None else "")
                for k, _ in HEADLINE_KEYS]
        lines.append(f"| {r['variant']} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def _seed_mean(per_seed: list[dict]) -> tuple[dict, dict]:
    """(mean, sample standard deviation) of each headline metric over seeds (None where a seed
    lacks it; no deviation from a single seed)."""
    keys = {k for m in per_seed for k in m}
    mean, spread = {}, {}
    for k in keys:
        vals = [m[k] for m in per_seed if m.get(k) is not None]
        mean[k] = float(np.mean(vals)) if len(vals) == len(per_seed) else None
        spread[k] = float(np.std(vals, ddof=1)) if mean[k] is not None and len(vals) > 1 else None
    return mean, spread


# what the paired comparison reports: the metrics of the contact model (lower is better)
PAIRED_KEYS = (("contact_chamfer_mm", "contact CD"), ("pressed_chamfer_mm", "pressed CD"), ("contact_vertex_rms_mm", "contact vertex RMS"),
               ("penetration_max_mm", "penetration max"), ("surface_penetration_max_mm", "surface pen. max"))
PAIRED_TIE_MM = 0.005  # |difference| below this [mm] counts as a tie (the table prints 0.01 mm)


def paired_comparison(rows: list[dict], reference: str = "full", keys=PAIRED_KEYS, tie: float = PAIRED_TIE_MM) -> list[dict]:
    """Seed-by-seed comparison of ``reference`` with every other variant (rows with ``per_seed``
    and the same seeds): per metric of ``keys`` the differences d_s = variant_s − reference_s
    [mm] (> 0: the reference is better at seed s), their mean and sample standard deviation, and
    how many seeds the reference wins (d > ``tie``), ties (|d| ≤ ``tie``) and loses, and the paired
    t statistic mean / (sd / √n) (None with fewer than two seeds or no spread). Why: the
    seeds' spread of one variant is mostly the fit's own (the same seed with the warm start at
    two threads instead of one moved contact CD from 0.82 to 1.16 mm), shared by the variants
    at one seed; the paired differences remove it. Returns [] without a reference row or seeds."""
    ref = next((r for r in rows if r["variant"] == reference and r.get("per_seed")), None)
    if ref is None:
        return []
    out = []
    for r in rows:
        if r is ref or not r.get("per_seed"):
            continue
        if r.get("seeds") != ref.get("seeds"):
            raise ValueError(f"paired comparison: {r['variant']} has seeds {r.get('seeds')}, {reference} {ref.get('seeds')}")
        for key, label in keys:
            d = [b[key] - a[key] for a, b in zip(ref["per_seed"], r["per_seed"]) if a.get(key) is not None and b.get(key) is not None]
            if not d:
                continue
            sd = float(np.std(d, ddof=1)) if len(d) > 1 else None
            t = float(np.mean(d)) / (sd / np.sqrt(len(d))) if sd else None
            out.append({"variant": r["variant"], "metric": key, "label": label, "seeds": len(d),
                        "mean_difference": float(np.mean(d)), "std_difference": sd, "t": t,
                        "wins": sum(x > tie for x in d), "ties": sum(abs(x) <= tie for x in d), "losses": sum(x < -tie for x in d)})
    return out


def format_paired_comparison(pairs: list[dict], reference: str = "full") -> str:
    """Markdown table of :func:`paired_comparison`: one row per (variant, metric)."""
    if not pairs:
        return ""
    lines = [f"| variant | metric | variant − {reference} [mm] (mean ± sd over seeds) | paired t | {reference} better / tie / worse |",
             "|---|---|---|---|---|"]
    for p in pairs:
        sd = f" ± {p['std_difference']:.2f}" if p["std_difference"] is not None else ""
        t = f"{p['t']:.1f}" if p.get("t") is not None else "–"
        lines.append(f"| {p['variant']} | {p['label']} | {p['mean_difference']:+.2f}{sd} | {t} | {p['wins']} / {p['ties']} / {p['losses']} of {p['seeds']} |")
    return "\n".join(lines)


def _prior_note(rows: list[dict]) -> str:
    """The prior of the first variant that uses one (kind, what supervised N, source, centre)."""
    for r in rows:
        p = r.get("prior") or {}
        if p.get("kind"):
            extra = f", centre vertex {p['centre_vertex']}" if p.get("centre_vertex") is not None else ""
            if p.get("contact_kind_used"):
                extra += f", contact kind {p['contact_kind_used']}"
            fb = f", fallback: {p['fallback']}" if p.get("fallback") else ""
            return f"{p['kind']} (used: {p['used']}, {p.get('components')} components, `{p.get('source')}`{extra}{fb})"
    return "none"


def run_fit_ablation(sequence_path, out, *, preset: str = "tiny", iterations: int | None = None, device: str = "cpu",
                     tracked=None, gt_params: bool = False, export_resolution: int | None = None, variants=None,
                     track_iterations: int | None = None, prior_kind: str | None = None, prior_path=None,
                     prior_contact_kind: str | None = None, prior_mixture: bool | None = None, seeds=None, simulate: bool = True,
                     depth: str = "none", geometry: str | None = None) -> dict:
    """Fit, export and evaluate every variant of ``ABLATIONS`` on one sequence (same parameters:
    ``tracked``, else the tracker is run once into OUT/track unless ``gt_params``).
    ``prior_kind`` / ``prior_path`` / ``prior_contact_kind`` / ``prior_mixture``: the FitConfig
    prior of every variant that uses one (None: the FitConfig defaults). ``seeds``: fit each variant once per seed
    (FitConfig.seed; default [0]) into OUT/<variant> (one seed) or OUT/<variant>_seed<S>; a row
    then holds the mean of its seeds' metrics, their standard deviation (``spread``) and each
    seed's (``per_seed``). ``simulate``: the evaluation's PBD re-simulation (B_N vs PBD).
    ``depth``: every variant's FitConfig.depth (and, as in :func:`run_chain`, "sensor" tracks with
    the metric maps too); ``geometry``: "template-residual" or "free" for every variant (None: the
    preset's)."""
    from .avatar.evaluate import evaluate_run, headline
    from .avatar.export import export_run
    from .fileio import atomic_path, write_json
    from .avatar.fit_config import FitConfig

    out = pathlib.Path(out)
    seq = _load_sequence(sequence_path)
    if seq.ground_truth is None:
        raise UserError("SEQ: the fit ablation needs a sequence with ground truth (a synthetic sequence)")
    t_start = time.perf_counter()
    load0 = _loadavg()
    if tracked is None and not gt_params:
        from .commands.track import _config
        from .tracking.outputs import track_sequence_to_folder

        if not (out / "track" / "tracked_params.json").exists():
            cfg = _config("full", track_iterations, "sensor" if depth == "sensor" else "estimate")
            track_sequence_to_folder(seq, out / "track", config=cfg, device=device, source=str(sequence_path), video=False)
        tracked = out / "track"
    rows = []
    names = variants or list(ABLATIONS)
    seeds = [0] if not seeds else [int(x) for x in seeds]
    if len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds: expected distinct seeds, got {seeds}")
    for name in names:
        if name not in ABLATIONS:
            raise UserError(f"--variants: unknown {name!r}; choose from {', '.join(ABLATIONS)}")
    for name in names:
        overrides = dict(ABLATIONS[name], device=device, depth=depth)
        if geometry is not None:
            overrides["avatar_overrides"] = {"geometry_template_residual": geometry == "template-residual"}
        if prior_kind is not None:
            overrides["prior_kind"] = prior_kind
        if prior_path is not None:
            overrides["prior_path"] = str(pathlib.Path(prior_path).resolve())
        if prior_contact_kind is not None:
            overrides["prior_contact_kind"] = prior_contact_kind
        if prior_mixture is not None:
            overrides["prior_mixture"] = bool(prior_mixture)
        if iterations is not None:
            overrides["iterations"] = int(iterations)
        t0 = time.perf_counter()
        per_seed, prior, its = [], None, None
        for seed in seeds:
            config = FitConfig.preset_named(preset, **overrides, seed=seed)
            run_dir = out / (name if len(seeds) == 1 else f"{name}_seed{seed}")
            print(f"fit-ablation: {name}" + (f" (seed {seed})" if len(seeds) > 1 else ""), file=sys.stderr)
            fit_sequence(sequence_path, run_dir, config, tracked=tracked, gt_params=gt_params, sequence=seq,
                         resume=(run_dir / "checkpoints").exists())
            export_run(run_dir, resolution=export_resolution or (96 if preset == "tiny" else 256), device=device)
            metrics = evaluate_run(run_dir, seq, device=device, sequence_path=sequence_path, simulate=simulate)
            prior = json.loads((run_dir / "fit_config.json").read_text()).get("prior")
            per_seed.append(headline(metrics))
            its = metrics["iteration"]
        mean, spread = _seed_mean(per_seed)
        row = {"variant": name, "metrics": mean, "seconds": time.perf_counter() - t0, "iterations": its, "prior": prior,
               "seeds": seeds}
        if len(seeds) > 1:
            row.update(spread=spread, per_seed=per_seed)
        rows.append(row)
    table = format_ablation_table(rows)
    pairs = paired_comparison(rows)
    result = {"format": "warpavatar.fit_ablation", "sequence": str(sequence_path), "preset": preset,
              "iterations": rows[0]["iterations"] if rows else None, "params": "ground_truth" if gt_params else "tracked",
              "device": device, "seeds": seeds, "depth": depth, "geometry": geometry, "prior_kind": prior_kind, "prior_path": None if prior_path is None else str(prior_path),
              "load_average_start": load0, "load_average_end": _loadavg(),
              "seconds": time.perf_counter() - t_start, "rows": rows, "paired": pairs}
    write_json(out / "ablation.json", result)
    with atomic_path(out / "ablation.md") as tmp:
        seeds_note = f"seed {seeds[0]}" if len(seeds) == 1 else f"mean ± standard deviation over seeds {', '.join(map(str, seeds))}"
        dirs = [r["variant"] if len(seeds) == 1 else f"{r['variant']}_seed{seeds[0]}" for r in rows]
        tmp.write_text(f"# Fit ablation on `{sequence_path}`\n\npreset {preset}, {result['iterations']} iterations, "
                       f"parameters: {result['params']}, device {device}, {seeds_note}, depth {depth}, "
                       f"geometry {geometry or 'preset'}, prior {_prior_note(rows)}\n\n{table}\n\n"
                       + (f"Seed by seed against full (d = variant − full at the same seed; tie: |d| ≤ {PAIRED_TIE_MM} mm):\n\n"
                          f"{format_paired_comparison(pairs)}\n\n" if pairs else "")
                       + "Per-variant reports: " + ", ".join(f"[{r['variant']}]({d}/report.md)" for r, d in zip(rows, dirs)) + "\n")
    result["table"] = table
    return result
