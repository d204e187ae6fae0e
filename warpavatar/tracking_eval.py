"""Tracking outputs (tracked_params.json, overlays, video, loss curve) and the ablation runner.

``tracked_params.json`` is the contract with the next stage (avatar fitting); it is documented
field by field in ``docs/tracking.md`` and read back by :func:`load_tracked_params`.
"""

from __future__ import annotations

import json
import os
import pathlib
import tempfile
import time

import numpy as np
import torch

from .errors import UserError

__all__ = [
    "TRACKED_FORMAT",
    "write_tracked_params",
    "load_tracked_params",
    "render_overlays",
    "write_video",
    "write_loss_curve",
    "track_sequence_to_folder",
    "run_ablation",
    "format_table",
]

TRACKED_FORMAT = "warpavatar.tracked_params"


def _lists(a):
    return np.asarray(a, dtype=np.float64).tolist()


def write_tracked_params(path, result, sequence, *, source: str | None = None, metrics: dict | None = None) -> None:
    """Write ``tracked_params.json`` (see docs/tracking.md)."""
    from .fileio import write_json

    f, h = result.params["face"], result.params["hand"]
    data = {
        "format": TRACKED_FORMAT,
        "version": 1,
        "source_sequence": source,
        "frame_count": sequence.frame_count,
        "frame_names": list(sequence.frame_names),
        "face": {"model": "procedural_head", "shape": _lists(f["shape"]), "scale": float(f["scale"]),
                 "expression": _lists(f["expression"]), "pose": _lists(f["pose"]), "translation": _lists(f["translation"])},
        "hand": {"model": "procedural_hand", "side": h.get("side", "right"), "shape": _lists(h["shape"]), "scale": float(h["scale"]),
                 "rotation": _lists(h["rotation"]), "pose": _lists(h["pose"]), "translation": _lists(h["translation"])},
        "contact_gate": np.asarray(result.contact_gate, dtype=bool).tolist(),
        "config": result.config.to_dict(),
        "final_losses": {k: v[-1] for k, v in result.history.items() if v},
    }
    if metrics is not None:
        data["metrics_summary"] = metrics.get("summary")
    write_json(path, data)


def load_tracked_params(path) -> dict:
    """Read ``tracked_params.json`` into a params dict (numpy arrays) plus ``frame_names``, ``contact_gate``.

    Raises :class:`UserError` naming the field on a malformed file.
    """
    path = pathlib.Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: missing") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != TRACKED_FORMAT:
        raise UserError(f"{path}: format: expected {TRACKED_FORMAT!r}")
    T = data.get("frame_count")
    out = {"frame_names": data.get("frame_names"), "contact_gate": np.asarray(data.get("contact_gate"), dtype=bool)}
    shapes = {"face": {"expression": None, "pose": 15, "translation": 3}, "hand": {"rotation": 3, "pose": 45, "translation": 3}}
    for part, keys in shapes.items():
        if part not in data:
            raise UserError(f"{path}: missing field {part!r}")
        d = data[part]
        p = {"shape": np.asarray(d.get("shape"), dtype=np.float64), "scale": float(d.get("scale", 1.0))}
        for k, n in keys.items():
            a = np.asarray(d.get(k), dtype=np.float64)
            if a.ndim != 2 or a.shape[0] != T or (n is not None and a.shape[1] != n):
                raise UserError(f"{path}: {part}.{k}: expected shape [{T}, {n or '*'}], got {list(a.shape)}")
            p[k] = a
        if part == "hand":
            p["side"] = d.get("side", "right")
        out[part] = p
    return out


def render_overlays(result, sequence, *, alpha: float = 0.55, device="cpu") -> list[np.ndarray]:
    """Per-frame RGB uint8 [H, W, 3]: tracked face (blue) and hand (orange) over the image, hand
    vertices inside the face in red; shaded by the ray-cast normals and alpha-blended."""
    from .models.procedural_hand import vertex_normals
    from .ops.contact import interpenetration
    from .ops.raycast import BVHCache, render

    T = sequence.frame_count
    fv = torch.as_tensor(result.face_vertices, device=device)
    hv = torch.as_tensor(result.hand_vertices, device=device)
    ff = torch.as_tensor(result.face_faces, dtype=torch.long, device=device)
    hf = torch.as_tensor(result.hand_faces, dtype=torch.long, device=device)
    face_col = torch.tensor([0.35, 0.6, 1.0], device=device).expand(fv.shape[1], 3)
    hand_cols = []
    for t in range(T):
        inside = interpenetration(hv[t], hf, fv[t], ff, volume_samples=0).a_inside_b.to(device)
        c = torch.tensor([1.0, 0.65, 0.25], device=device).expand(hv.shape[1], 3).clone()
        c[inside] = torch.tensor([1.0, 0.0, 0.0], device=device)
        hand_cols.append(c)
    hand_col = torch.stack(hand_cols)
    cams = [c.to(device, torch.float32) for c in sequence.cameras]
    with torch.no_grad():
        r = render([(fv, ff), (hv, hf)], cams, attributes=[face_col.expand(T, -1, -1), hand_col], cache=BVHCache(4 * T + 4))
        dirs = torch.stack([c.rays(dtype=torch.float32, device=device)[1].reshape(c.height, c.width, 3) for c in cams])
        shade = (0.35 + 0.65 * (-(r.normal * dirs).sum(-1)).clamp(0, 1))[..., None]
        colour = (r.attributes * shade).clamp(0, 1)
    img = torch.as_tensor(sequence.images, dtype=torch.float32, device=device) / 255.0
    a = alpha * r.mask[..., None].float()
    out = img * (1 - a) + colour * a
    return [(o * 255 + 0.5).clamp(0, 255).to(torch.uint8).cpu().numpy() for o in out]


def write_video(path, frames: list[np.ndarray], *, fps: int = 8) -> None:
    """An mp4 ('mp4v') of RGB frames, written under a temporary name and renamed into place."""
    import cv2

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    H, W = frames[0].shape[:2]
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp.mp4", dir=path.parent)
    os.close(fd)
    try:
        writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
        if not writer.isOpened():
            raise OSError(f"{path}: could not open an mp4v video writer")
        for f in frames:
            writer.write(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR))
        writer.release()
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_loss_curve(path, history: dict) -> None:
    """A PNG of every loss term per iteration (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .fileio import atomic_path

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    for name, values in history.items():
        v = np.asarray(values, dtype=np.float64)
        if np.isfinite(v).any() and np.nanmax(v) > 0:
            ax.plot(np.arange(len(v)), np.where(v > 0, v, np.nan), label=name, lw=2.0 if name == "total" else 1.0)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("weighted loss")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def _models(sequence, device):
    from .models.procedural_hand import build_procedural_hand
    from .models.procedural_head import build_procedural_head
    from .tracking import hand_side_of

    return build_procedural_head().to(device), build_procedural_hand(side=hand_side_of(sequence)).to(device)


def track_sequence_to_folder(sequence, out, *, config=None, device="cpu", source=None, video: bool = True, progress: bool = True) -> dict:
    """Track ``sequence`` and write tracked_params.json, overlays/, overlay.mp4, loss_curve.png and
    (with ground truth) metrics.json into ``out``. Returns {"files": [...], "metrics": ...}."""
    from .fileio import write_json, write_png
    from .tracking import HandFaceTracker, evaluate_tracking

    if device == "cuda" and not torch.cuda.is_available():
        raise UserError("device: cuda requested but no CUDA device is available")
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    head, hand = _models(sequence, device)
    result = HandFaceTracker(head, hand, config, device=device, progress=progress).track(sequence)
    files = ["tracked_params.json", "loss_curve.png"]
    metrics = None
    if sequence.ground_truth is not None:
        metrics = evaluate_tracking(result, sequence, head, hand)
        write_json(out / "metrics.json", metrics)
        files.append("metrics.json")
    write_tracked_params(out / "tracked_params.json", result, sequence, source=None if source is None else str(source), metrics=metrics)
    write_loss_curve(out / "loss_curve.png", result.history)
    if video:
        frames = render_overlays(result, sequence, device=device)
        for name, img in zip(sequence.frame_names, frames):
            write_png(out / "overlays" / f"{name}.png", img)
        write_video(out / "overlay.mp4", frames)
        files += ["overlays/", "overlay.mp4"]
    summary = {"files": files, "result": result}
    if metrics is not None:
        summary["metrics"] = metrics
    return summary


# ------------------------------------------------------------------------------------------
# ablation


def _generate_set(folder: pathlib.Path, types, subjects, frames, resolution, device):
    """The small benchmark set, generated in memory (and saved under ``folder`` for inspection)."""
    from .sequence import save_sequence
    from .subject import make_subject
    from .synth import generate_sequence

    seqs = []
    for s in subjects:
        subject = make_subject(int(s))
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
                 device="cpu", config_overrides=None) -> str:
    """Run the ablation ladder (initial, landmarks only, + smoothness, + contact, + depth order, full)
    on each sequence; write ``table.md`` and ``table.json`` into ``out``; return the Markdown table.
    Medians are over all frames of all sequences; contact P/R pooled over all (frame, fingertip)."""
    from .fileio import write_json
    from .sequence import load_sequence
    from .tracking import ABLATION, HandFaceTracker, config_preset, evaluate_params, initial_params

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if sequences:
        seqs = [(pathlib.Path(p).name, load_sequence(p)) for p in sequences]
    else:
        seqs = _generate_set(out / "sequences", types, subjects, frames, resolution, device)
    for name, seq in seqs:
        if seq.ground_truth is None:
            raise UserError(f"{name}: the ablation needs sequences with ground truth (synthetic)")
    per_method = {"initial estimate": ([], [])}
    per_seq = {}
    overrides = dict(config_overrides or {})
    for name, seq in seqs:
        head, hand = _models(seq, device)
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
             "config": config_preset("full", **overrides).to_dict(), "device": device, "wall_s": time.perf_counter() - t0}
    (out / "table.md").write_text(table)
    write_json(out / "table.json", {"rows": rows, "per_sequence": per_seq, "setup": setup})
    return table
