"""The tracking ablation: landmarks only, + smoothness, + contact, + depth order, full, on
synthetic sequences generated for it, pooled into one table (:func:`run_ablation`)."""

from __future__ import annotations

import pathlib
import time

import numpy as np

from ..errors import UserError
from .outputs import models_for_sequence

__all__ = ["format_table", "run_ablation"]


def _generate_set(folder: pathlib.Path, types, subjects, frames, resolution, device, difficulty="hard"):
    """The small benchmark set, generated in memory (and saved under ``folder`` for inspection)."""
    from ..data.sequence import save_sequence
    from ..data.subject import make_subject
    from ..data.synth import generate_sequence

    seqs = []
    for s in subjects:
        subject = make_subject(int(s), difficulty=difficulty)
        for kind in types:
            seq = generate_sequence(subject, kind, frames=frames, resolution=resolution, seed=0, device=device)
            name = f"{kind}_s{s}"
            try:
                save_sequence(seq, folder / name, overwrite=True, contact_sheet=False)
            except OSError:
                pass
            seqs.append((name, seq))
    return seqs


def format_table(rows: list[dict]) -> str:
    """Markdown table of the ablation rows."""
    head = "| method | median rel. translation [mm] | median max penetration [mm] | contact P | contact R | landmarks [px] |\n|---|---|---|---|---|---|\n"

    def f(x, nd=1):
        return "–" if x is None else f"{x:.{nd}f}"

    body = "".join(
        f"| {r['method']} | {f(r['median_relative_translation_mm'])} | {f(r['median_max_penetration_mm'])} | "
        f"{f(r['contact_precision'], 2)} | {f(r['contact_recall'], 2)} | {f(r['mean_landmark_px'], 2)} |\n"
        for r in rows
    )
    return head + body


def _pool(summaries: list[dict], per_frame: list[dict]) -> dict:
    rel = np.concatenate([m["relative_translation_mm"] for m in per_frame])
    pen = np.concatenate([m["max_penetration_mm"] for m in per_frame])
    lm = np.concatenate([m["landmark_px"] for m in per_frame])
    pred = sum(s["contact_counts"]["predicted"] for s in summaries)
    true = sum(s["contact_counts"]["true"] for s in summaries)
    both = sum(s["contact_counts"]["both"] for s in summaries)
    return {
        "median_relative_translation_mm": float(np.median(rel)),
        "median_max_penetration_mm": float(np.median(pen)),
        "contact_precision": both / pred if pred else None,
        "contact_recall": both / true if true else None,
        "mean_landmark_px": float(lm.mean()),
    }


def run_ablation(*, out, sequences=None, frames=6, resolution=96, subjects=(1, 2), types=("index_cheek", "palm_cheek", "chin_rest", "jaw_slide"),
                 device="cpu", config_overrides=None, difficulty="hard") -> str:
    """Run the ablation ladder (initial, landmarks only, + smoothness, + contact, + depth order, full)
    on each sequence; write ``table.md`` and ``table.json`` into ``out``; return the Markdown table.
    Medians are over all frames of all sequences; contact P/R pooled over all (frame, fingertip).
    ``difficulty``: the generated subjects' (:func:`warpavatar.data.subject.make_subject`)."""
    from ..data.sequence import load_sequence
    from ..fileio import write_json
    from .tracker import ABLATION, HandFaceTracker, config_preset, evaluate_params, initial_params

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if sequences:
        seqs = [(pathlib.Path(p).name, load_sequence(p)) for p in sequences]
    else:
        seqs = _generate_set(out / "sequences", types, subjects, frames, resolution, device, difficulty)
    for name, seq in seqs:
        if seq.ground_truth is None:
            raise UserError(f"{name}: the ablation needs sequences with ground truth (synthetic)")
    per_method = {"initial estimate": ([], [])}
    per_seq = {}
    overrides = dict(config_overrides or {})
    for name, seq in seqs:
        head, hand = models_for_sequence(seq, device)
        m = evaluate_params(initial_params(seq), seq, head, hand)
        per_method["initial estimate"][0].append(m["summary"])
        per_method["initial estimate"][1].append(m)
        per_seq.setdefault(name, {})["initial estimate"] = m["summary"]
        for label, preset in ABLATION:
            cfg = config_preset(preset, **overrides)
            res = HandFaceTracker(head, hand, cfg, device=device).track(seq)
            m = evaluate_params(res.params, seq, head, hand)
            per_method.setdefault(label, ([], []))
            per_method[label][0].append(m["summary"])
            per_method[label][1].append(m)
            per_seq[name][label] = m["summary"]
            import sys

            print(f"{name:>20s} {label:<26s} rel {m['summary']['median_relative_translation_mm']:6.1f} mm  pen {m['summary']['median_max_penetration_mm']:5.1f} mm  "
                  f"({res.timings['track_s']:.0f} s)", file=sys.stderr, flush=True)
    rows = [{"method": k, **_pool(*v)} for k, v in per_method.items()]
    table = format_table(rows)
    setup = {"sequences": [n for n, _ in seqs], "frames": [s.frame_count for _, s in seqs], "resolution": [s.width for _, s in seqs],
             "subject_difficulty": None if sequences else difficulty,  # given folders carry theirs in sequence.json
             "config": config_preset("full", **overrides).to_dict(), "device": device, "wall_s": time.perf_counter() - t0}
    (out / "table.md").write_text(table)
    write_json(out / "table.json", {"rows": rows, "per_sequence": per_seq, "setup": setup})
    return table
