"""``python -m warpavatar.bench.preprocess_accuracy [--kinds K ...] [--seeds S ...] [--frames T] [--resolution R] [--framing head|scene] [--out DIR] [--run [--iterations N]] [--no-segmentation]``

The video front end scored against ground truth: synthetic sequences of each interaction kind are
rendered, only their RGB frames are written as a folder of PNGs, ``warpavatar preprocess`` runs on
that folder with its defaults (intrinsics estimated, nothing else given), and its output is
compared with the synthetic ground truth:

* face found: frames with a face detection, of the frames where the face is visible (at least
  34 of its 68 landmarks not hidden: a palm over the face hides it) and of all frames;
* hand found: frames whose hand came from a detection (``meta.hand_frames``), of the frames where
  the hand is visible (at least 11 of its 21 keypoints inside the picture and not hidden);
* face / hand 2-D: median pixel error of the iBUG-68 / OpenPose-21 points in the input frame's
  pixels (the crop mapped back through ``meta.crop_boxes``), over detected frames;
* head rotation: angle [deg] between the fitted head's orientation in the camera and the truth's
  (the neck joint's frame: global and neck rotation together);
* hand relative to the head [mm]: the 21 fitted hand keypoints' offsets from the head's neck joint
  against the truth's, in camera axes, on frames with a hand detection, after one global scale
  per sequence (``scale``: a monocular video cannot know it; chosen as the least-squares fit of the
  fitted head's 3-D landmarks onto the truth's, so the head sets the unit);
* mask IoU of the face and the hand in the crop (the true masks warped by the same crop).

Prints a table (one row per sequence and a mean row); with ``--out`` also writes report.md,
results.json and a picture per sequence (its middle frame: truth in green, preprocess in red).

``--run`` (needs ``--out``): then ``warpavatar run`` (track, fit, export, eval; tiny preset) twice
per sequence, on the preprocessed sequence (the ground truth carried into its camera frame, so
that eval can score it; the fit's metric scale is the models' size prior's) and on the synthetic
sequence from its emulated estimates, and a second table of their eval means side by side.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import pathlib
import sys
import tempfile
import time

import numpy as np

from ..data.synth import SEQUENCE_TYPES

KINDS = tuple(SEQUENCE_TYPES)
VISIBLE_KEYPOINTS = 11  # a hand is "visible" in a frame with at least this many of its 21 keypoints in view
VISIBLE_FACE_LANDMARKS = 34  # a face is "visible" with at least half of its 68 landmarks unhidden (a palm over it: not)


def _to_full(points: np.ndarray, box, resolution: int) -> np.ndarray:
    """Crop pixels [..., 2] -> input-frame pixels, for a crop box (cu, cv, side)."""
    cu, cv, side = box
    return points * (side / resolution) + np.array([cu - side / 2, cv - side / 2])


def _rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angles [deg] of Ra[i]ᵀ Rb[i] for stacks [N, 3, 3]."""
    c = (np.einsum("nij,nij->n", Ra, Rb) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else float("nan")


def score(synthetic, prep) -> dict:
    """Metrics (see the module docstring) of preprocessed sequence ``prep`` against ``synthetic``
    (a :class:`~warpavatar.data.synth.SyntheticSequence` whose frames went in)."""
    import torch

    from ..data.preprocess import _crop
    from ..models.procedural_hand import build_procedural_hand
    from ..models.procedural_head import build_procedural_head
    from ..tracking.tracker import pose_models

    gt, T, R = synthetic.ground_truth, synthetic.frame_count, prep.width
    boxes = np.asarray(prep.meta["crop_boxes"], dtype=np.float64)
    face_found = np.isfinite(prep.landmarks_face).all(-1).any(-1)
    hand_found = np.array([s == "detected" for s in prep.meta["hand_frames"]])
    visible = gt.visibility_hand.sum(-1) >= VISIBLE_KEYPOINTS
    face_visible = gt.visibility_face.sum(-1) >= VISIBLE_FACE_LANDMARKS

    face_px = [np.nanmedian(np.linalg.norm(_to_full(prep.landmarks_face[t], boxes[t], R) - gt.landmarks_face_2d[t], axis=-1))
               for t in range(T) if face_found[t]]
    hand_px = [np.median(np.linalg.norm(_to_full(prep.landmarks_hand[t], boxes[t], R) - gt.landmarks_hand_2d[t], axis=-1))
               for t in range(T) if hand_found[t]]

    # 3-D: the truth in its camera's frame, the estimate in preprocess's (the camera's) frame
    cam = synthetic.cameras[0]
    Rc, tc = cam.R.numpy(), cam.t.numpy()
    with torch.no_grad():
        gt_head, _ = pose_models(synthetic.subject.head, synthetic.subject.hand, {"face": gt.face, "hand": gt.hand})
        est_head, est_hand = pose_models(build_procedural_head(), build_procedural_hand(side=prep.meta.get("hand_side", "right")),
                                         prep.estimate)
    R_gt = np.einsum("ij,tjk->tik", Rc, gt_head["rotations"][:, 1].double().numpy())
    R_est = est_head["rotations"][:, 1].double().numpy()
    rot_err = _rotation_angle_deg(R_est, R_gt)

    def in_cam(x):
        return x @ Rc.T + tc

    neck_gt = in_cam(gt_head["joints"][:, 1].double().numpy())
    neck_est = est_head["joints"][:, 1].double().numpy()
    lm_gt = in_cam(gt.landmarks_face_3d)
    lm_est = est_head["landmarks"].double().numpy()
    scale = float((lm_est * lm_gt).sum() / (lm_est * lm_est).sum())
    kp_gt = in_cam(gt.landmarks_hand_3d) - neck_gt[:, None]
    kp_est = scale * (est_hand["landmarks"].double().numpy() - neck_est[:, None])
    hand_mm = np.linalg.norm(kp_est - kp_gt, axis=-1).mean(-1) * 1000.0

    face_iou, hand_iou = [], []
    for t in range(T):
        label = synthetic.face_masks[t].astype(np.uint8) + 2 * synthetic.hand_masks[t].astype(np.uint8)
        warped = _crop(label, boxes[t], R, nearest=True)[0]
        face_iou.append(_iou(warped == 1, prep.face_masks[t]))
        if visible[t]:
            hand_iou.append(_iou(warped == 2, prep.hand_masks[t]))
    det = hand_found & visible
    return {
        "frames": T,
        "face_found": int(face_found.sum()),
        "face_visible": int(face_visible.sum()),
        "face_found_visible": int((face_found & face_visible).sum()),
        "hand_visible": int(visible.sum()),
        "hand_found_visible": int(det.sum()),
        "hand_found_not_visible": int((hand_found & ~visible).sum()),
        "face_px": float(np.median(face_px)) if face_px else float("nan"),
        "hand_px": float(np.median(hand_px)) if hand_px else float("nan"),
        "head_rotation_deg": float(np.median(rot_err)),
        "hand_rel_head_mm": float(np.median(hand_mm[det])) if det.any() else float("nan"),
        "scale": scale,
        "face_iou": float(np.nanmean(face_iou)),
        "hand_iou": float(np.nanmean(hand_iou)) if hand_iou else float("nan"),
    }


def _rigid_params_in_camera(model, params: dict, rot_key: str, Rc: np.ndarray, tc: np.ndarray) -> dict:
    """``params`` of a model posed in the world, re-expressed for the camera frame x_c = Rc x + tc:
    the global rotation (axis-angle under ``rot_key``, first 3 values) turns by Rc, and the
    translation follows the root joint j0 (posing rotates about it: x = R (x0 − j0) + j0 + t)."""
    import torch
    from scipy.spatial.transform import Rotation

    out = {k: np.array(v, dtype=np.float64, copy=True) for k, v in params.items()}
    with torch.no_grad():
        j0 = model(shape=torch.as_tensor(out["shape"], dtype=torch.float32)[None], skinning="torch").joints[0, 0].double().numpy()
    rot = out[rot_key][:, :3]
    out[rot_key][:, :3] = (Rotation.from_matrix(Rc) * Rotation.from_rotvec(rot)).as_rotvec()
    out["translation"] = (out["translation"] + j0) @ Rc.T + tc - j0
    return out


def ground_truth_in_camera(synthetic, prep):
    """The synthetic ground truth in preprocessed sequence ``prep``'s frame: its world is the
    camera's (R = I), its 2-D points those of the crops. Returns a GroundTruth."""
    import dataclasses

    gt = synthetic.ground_truth
    cam = synthetic.cameras[0]
    Rc, tc = cam.R.numpy(), cam.t.numpy()
    boxes = np.asarray(prep.meta["crop_boxes"], dtype=np.float64)
    scale = prep.width / boxes[:, 2]
    corner = boxes[:, :2] - boxes[:, 2:3] / 2

    def crop(points):
        return (points - corner[:, None]) * scale[:, None, None]

    return dataclasses.replace(
        gt,
        face=_rigid_params_in_camera(synthetic.subject.head, gt.face, "pose", Rc, tc),
        hand=_rigid_params_in_camera(synthetic.subject.hand, gt.hand, "rotation", Rc, tc),
        face_vertices=(gt.face_vertices.astype(np.float64) @ Rc.T + tc).astype(np.float32),
        hand_vertices=(gt.hand_vertices.astype(np.float64) @ Rc.T + tc).astype(np.float32),
        landmarks_face_3d=gt.landmarks_face_3d @ Rc.T + tc, landmarks_hand_3d=gt.landmarks_hand_3d @ Rc.T + tc,
        landmarks_face_2d=crop(gt.landmarks_face_2d), landmarks_hand_2d=crop(gt.landmarks_hand_2d),
    )


# eval means (metrics.json "mean") shown for each run
RUN_COLUMNS = [("chamfer_mm", "CD"), ("contact_chamfer_mm", "contact CD"), ("aligned_chamfer_mm", "aligned CD"),
               ("aligned_contact_chamfer_mm", "aligned contact CD"), ("template_aligned_chamfer_mm", "template aligned CD"),
               ("penetration_max_mm", "penetration")]


def _run_means(info: dict) -> dict:
    """The eval means ``run_chain`` returns, under RUN_COLUMNS' keys (None where unmeasured)."""
    mean = info.get("mean") or {}
    return {k: mean.get(k) for k, _ in RUN_COLUMNS}


def format_run_table(rows: list[dict]) -> str:
    lines = ["| sequence | input | " + " | ".join(c[1] for c in RUN_COLUMNS) + " |", "|" + "---|" * (len(RUN_COLUMNS) + 2)]
    for row in rows:
        for source in ("preprocessed", "emulated"):
            vals = row[source]
            lines.append(f"| {row['name']} | {source} | " + " | ".join("–" if vals[k] is None else f"{vals[k]:.2f}" for k, _ in RUN_COLUMNS) + " |")
    return "\n".join(lines)


def _picture(synthetic, prep, path: pathlib.Path) -> None:
    import cv2

    t = synthetic.frame_count // 2 + 1 if synthetic.frame_count > 2 else 0
    gt = synthetic.ground_truth
    img = np.ascontiguousarray(synthetic.images[t][..., ::-1])
    box, R = prep.meta["crop_boxes"][t], prep.width
    for pts, colour in ((gt.landmarks_face_2d[t], (0, 200, 0)), (gt.landmarks_hand_2d[t], (0, 200, 0)),
                        (_to_full(prep.landmarks_face[t], box, R), (0, 0, 230)), (_to_full(prep.landmarks_hand[t], box, R), (0, 0, 230))):
        for u, v in pts:
            if np.isfinite(u) and np.isfinite(v):
                cv2.circle(img, (int(round(u)), int(round(v))), 1, colour, -1)
    cu, cv, side = box
    cv2.rectangle(img, (int(cu - side / 2), int(cv - side / 2)), (int(cu + side / 2), int(cv + side / 2)), (230, 160, 0), 1)
    cv2.imwrite(str(path), img)


COLUMNS = [("face_found", "face found (of visible; of all)", "{}"), ("hand_found_visible", "hand found (of visible)", "{}"),
           ("face_px", "face 2-D px", "{:.2f}"), ("hand_px", "hand 2-D px", "{:.2f}"), ("head_rotation_deg", "head rot deg", "{:.2f}"),
           ("hand_rel_head_mm", "hand rel. head mm", "{:.1f}"), ("scale", "scale", "{:.3f}"), ("face_iou", "face IoU", "{:.3f}"),
           ("hand_iou", "hand IoU", "{:.3f}")]


def format_table(rows: list[dict]) -> str:
    head = "| sequence | " + " | ".join(c[1] for c in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 1)]

    def cell(row, key, fmt):
        if key == "face_found":
            return f"{row['face_found_visible']}/{row['face_visible']}; {row['face_found']}/{row['frames']}"
        if key == "hand_found_visible":
            return f"{row['hand_found_visible']}/{row['hand_visible']}"
        v = row[key]
        return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)

    for row in rows:
        lines.append(f"| {row['name']} | " + " | ".join(cell(row, k, f) for k, _, f in COLUMNS) + " |")
    if len(rows) > 1:
        total = {k: sum(r[k] for r in rows) for k in ("face_found", "face_found_visible", "face_visible", "frames", "hand_found_visible",
                                                       "hand_visible")}
        for k, _, _ in COLUMNS[2:]:
            vals = [r[k] for r in rows if np.isfinite(r[k])]
            total[k] = float(np.mean(vals)) if vals else float("nan")
        total["name"] = "all (sums; means of the medians)"
        lines.append(f"| {total['name']} | " + " | ".join(cell(total, k, f) for k, _, f in COLUMNS) + " |")
    return "\n".join(lines)


def run(kinds, seeds, *, frames: int, resolution: int, framing: str, out: pathlib.Path | None, log=print,
        chain: bool = False, iterations: int | None = None, segmentation: bool = True) -> list[dict]:
    """Score each kind × seed (module docstring); with ``chain`` (needs ``out``) also run the
    avatar chain on both inputs (row keys "preprocessed" and "emulated")."""
    import dataclasses

    from ..data.preprocess import preprocess
    from ..data.sequence import load_sequence, save_sequence
    from ..pipeline import run_chain
    from ..data.subject import make_subject
    from ..data.synth import generate_sequence
    from ..fileio import write_png

    rows = []
    with tempfile.TemporaryDirectory(prefix="warpavatar-prep-acc-") as tmp:
        for seed in seeds:
            subject = make_subject(seed)
            for kind in kinds:
                t0 = time.perf_counter()
                syn = generate_sequence(subject, kind, frames=frames, resolution=resolution, seed=seed, framing=framing)
                folder = pathlib.Path(tmp) / f"{kind}_{seed}"
                folder.mkdir()
                for t, img in enumerate(syn.images):
                    write_png(folder / f"{t:05d}.png", img)
                with contextlib.redirect_stderr(io.StringIO()):
                    preprocess(folder, folder.with_suffix(".seq"), resolution=resolution, segmentation=segmentation, progress=False)
                prep = load_sequence(folder.with_suffix(".seq"))
                row = {"name": f"{kind} s{seed}", "kind": kind, "seed": int(seed), **score(syn, prep),
                       "seconds": round(time.perf_counter() - t0, 1)}
                rows.append(row)
                if out is not None:
                    _picture(syn, prep, out / f"{kind}_s{seed}.png")
                if chain:
                    base = out / f"{kind}_s{seed}"
                    prep_gt = dataclasses.replace(prep, ground_truth=ground_truth_in_camera(syn, prep))
                    save_sequence(prep_gt, base / "preprocessed_sequence", overwrite=True)
                    save_sequence(syn, base / "synthetic_sequence", overwrite=True)
                    for source, seq_dir in (("preprocessed", "preprocessed_sequence"), ("emulated", "synthetic_sequence")):
                        with contextlib.redirect_stderr(io.StringIO()):
                            info = run_chain(base / seq_dir, base / f"run_{source}", iterations=iterations)
                        row[source] = _run_means(info)
                        log(f"{row['name']}: run on the {source} sequence: {row[source]}")
                log(f"{row['name']}: face {row['face_found_visible']}/{row['face_visible']} visible ({row['face_found']}/{row['frames']}), hand {row['hand_found_visible']}/{row['hand_visible']} "
                    f"({row['seconds']} s)")
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m warpavatar.bench.preprocess_accuracy", description="The video front end scored against ground truth: the RGB frames of synthetic sequences go through warpavatar preprocess and its output is compared with the truth (the module docstring lists every figure).")
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=list(KINDS), help="interaction kinds (default: all five)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2], help="subject and motion seeds (default 1 2)")
    parser.add_argument("--frames", type=int, default=6, help="frames per sequence (default 6)")
    parser.add_argument("--resolution", type=int, default=256, help="image side [px] of the synthetic frames and of preprocess (default 256)")
    parser.add_argument("--framing", default="scene", choices=["head", "scene"], help="synth's camera framing (default scene)")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="folder for report.md, results.json and pictures")
    parser.add_argument("--run", action="store_true", help="also `warpavatar run` each sequence, preprocessed and from its emulated estimates")
    parser.add_argument("--iterations", type=int, default=None, help="--run: fit iterations (tiny preset default 1000)")
    parser.add_argument("--no-segmentation", action="store_true", help="preprocess without the selfie segmenter (its --no-segmentation)")
    args = parser.parse_args(argv)
    if args.run and args.out is None:
        parser.error("--run needs --out (the runs are written there)")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    rows = run(args.kinds, args.seeds, frames=args.frames, resolution=args.resolution, framing=args.framing, out=args.out,
               log=lambda line: print(line, file=sys.stderr, flush=True), chain=args.run, iterations=args.iterations,
               segmentation=not args.no_segmentation)
    table = format_table(rows)
    if args.run:
        table += "\n\n`warpavatar run` (tiny preset), eval means [mm]:\n\n" + format_run_table(rows)
    print(table)
    if args.out is not None:
        (args.out / "results.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}, indent=1))
        (args.out / "report.md").write_text(
            f"# preprocess against ground truth\n\n`python -m warpavatar.bench.preprocess_accuracy {' '.join(argv or sys.argv[1:])}`\n\n"
            f"{table}\n\nPictures: the middle frame of each sequence, truth green, preprocess red, the crop blue.\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
