"""What tracking writes and reads: ``tracked_params.json`` (:func:`write_tracked_params`,
:func:`load_tracked_params`), overlays, the loss curve, and :func:`track_sequence_to_folder`,
the ``track`` command's whole job."""

from __future__ import annotations

import pathlib

import numpy as np
import torch

from ..errors import UserError
from ..data.sequence import sequence_fingerprint
from ..fileio import read_json, write_video
from ..viz import plot_loss_curve

__all__ = ["TRACKED_FORMAT", "write_tracked_params", "load_tracked_params", "render_overlays", "track_sequence_to_folder", "models_for_sequence"]


TRACKED_FORMAT = "warpavatar.tracked_params"


def _lists(a):
    return np.asarray(a, dtype=np.float64).tolist()


def write_tracked_params(path, result, sequence, *, source: str | None = None, metrics: dict | None = None) -> None:
    """Write ``tracked_params.json`` (see docs/tracking.md)."""
    from ..fileio import write_json

    f, h = result.params["face"], result.params["hand"]
    for part, params in (("face", f), ("hand", h)):
        for key, value in params.items():
            if key != "side" and not np.all(np.isfinite(np.asarray(value, dtype=np.float64))):
                # a diverged optimisation: nothing is written, so no later step reads NaN parameters
                raise UserError(f"{path}: not written: the tracked {part}.{key} holds NaN or Inf (the optimisation diverged; "
                                "check the sequence's estimates and landmarks)")
    data = {
        "format": TRACKED_FORMAT,
        "version": 1,
        "source_sequence": source,
        # content of the sequence tracked: a fit refuses these parameters for another sequence
        "sequence_fingerprint": sequence_fingerprint(source) if source is not None and pathlib.Path(source).is_dir() else None,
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


def _finite(value, where: str) -> np.ndarray:
    """``value`` as float64 numbers, all finite; one-line UserError naming ``where``."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise UserError(f"{where}: expected numbers, got {type(value).__name__}") from None
    if not np.all(np.isfinite(a)):
        raise UserError(f"{where}: expected finite numbers, got NaN or Inf")
    return a


def load_tracked_params(path) -> dict:
    """Read ``tracked_params.json`` into a params dict (numpy arrays) plus ``frame_names``, ``contact_gate``.

    Raises :class:`UserError` naming the field on a malformed file.
    """
    path = pathlib.Path(path)
    data = read_json(path)
    if not isinstance(data, dict) or data.get("format") != TRACKED_FORMAT:
        raise UserError(f"{path}: format: expected {TRACKED_FORMAT!r}")
    T = data.get("frame_count")
    out = {"frame_names": data.get("frame_names"), "contact_gate": np.asarray(data.get("contact_gate"), dtype=bool),
           "sequence_fingerprint": data.get("sequence_fingerprint")}
    shapes = {"face": {"expression": None, "pose": 15, "translation": 3}, "hand": {"rotation": 3, "pose": 45, "translation": 3}}
    for part, keys in shapes.items():
        if part not in data:
            raise UserError(f"{path}: missing field {part!r}")
        d = data[part]
        if not isinstance(d, dict):
            raise UserError(f"{path}: {part}: expected an object, got {type(d).__name__}")
        p = {"shape": _finite(d.get("shape"), f"{path}: {part}.shape"), "scale": float(_finite(d.get("scale", 1.0), f"{path}: {part}.scale"))}
        if p["scale"] <= 0.0:
            raise UserError(f"{path}: {part}.scale: expected > 0, got {p['scale']}")
        for k, n in keys.items():
            a = _finite(d.get(k), f"{path}: {part}.{k}")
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
    from ..ops.contact import interpenetration
    from ..ops.raycast import BVHCache, render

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


def models_for_sequence(sequence, device="cpu"):
    """The head and hand for tracking ``sequence``: its ``meta["parametric_models"]`` (the
    procedural ones without it), the procedural head's landmarks embedded as the sequence's
    detector places them (``meta.landmarks.face``; the model's own iBUG-68 otherwise)."""
    from ..models.loading import MODELS_META_KEY, load_models
    from .tracker import hand_side_of

    layouts = sequence.meta.get("landmarks")
    layout = layouts.get("face") if isinstance(layouts, dict) else None
    head, hand = load_models(sequence.meta.get(MODELS_META_KEY), hand_side=hand_side_of(sequence), face_layout=layout)
    return head.to(device), hand.to(device)


def track_sequence_to_folder(sequence, out, *, config=None, device="cpu", source=None, video: bool = True, progress: bool = True) -> dict:
    """Track ``sequence`` and write tracked_params.json, overlays/, overlay.mp4, loss_curve.png and
    (with ground truth) metrics.json into ``out``. Returns {"files": [...], "metrics": ...}."""
    from ..fileio import write_json, write_png
    from .tracker import HandFaceTracker, evaluate_tracking

    if device == "cuda" and not torch.cuda.is_available():
        raise UserError("device: cuda requested but no CUDA device is available")
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    head, hand = models_for_sequence(sequence, device)
    result = HandFaceTracker(head, hand, config, device=device, progress=progress).track(sequence)
    files = ["tracked_params.json", "loss_curve.png"]
    metrics = None
    if sequence.ground_truth is not None:
        # the ground truth's 2-D landmarks are the model's own iBUG-68 (the default models, built
        # on the CPU by evaluate_tracking), whatever embedding the tracker fitted the detections with
        metrics = evaluate_tracking(result, sequence)
        write_json(out / "metrics.json", metrics)
        files.append("metrics.json")
    write_tracked_params(out / "tracked_params.json", result, sequence, source=None if source is None else str(source), metrics=metrics)
    plot_loss_curve(out / "loss_curve.png", result.history, title="tracking")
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
