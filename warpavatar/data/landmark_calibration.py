"""``python -m warpavatar.data.landmark_calibration [--seeds S ...] [--kinds K ...] [--frames T] [--resolution R] [--out FILE] [--report DIR]``

Where MediaPipe puts its (iBUG-68-mapped) face landmarks on the procedural head: the embedding
that :func:`warpavatar.models.landmark_embedding.for_face_landmarks` gives the fits of
preprocessed sequences.

Synthetic sequences are rendered (the ``synth`` subjects and kinds, scene framing), MediaPipe's
face landmarker runs on their RGB frames, and each detected point that the ground truth shows
unoccluded is cast as a camera ray onto the true posed head: the hit's triangle and barycentric
coordinates, applied to the template (same topology), say where on the model the detector saw
that landmark. Per landmark, the coordinate-wise median of those template points over all frames
is snapped to the template's surface (closest point) and stored as (triangle, barycentric).

Writes ``--out`` (default: the shipped asset) and, with ``--report``, report.md (per-landmark
shift from the model's own embedding, spread and count) and embedding.png (the template's front
view, the model's landmarks in green, the detector's in red).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

from .synth import SEQUENCE_TYPES

__all__ = ["surface_hits", "embedding_from_hits", "calibrate", "main"]

KINDS = tuple(SEQUENCE_TYPES)
MIN_HITS = 5  # a landmark seen unoccluded in fewer frames keeps the model's own embedding


def surface_hits(points_2d: np.ndarray, camera, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The first surface point of the mesh ``(vertices [V, 3] world, faces [F, 3])`` on the camera
    ray through each pixel point of ``points_2d`` [L, 2] (continuous pixel frame; NaN rows are
    skipped): (triangle ids [L], −1 where no hit, barycentrics [L, 3])."""
    import trimesh

    L = len(points_2d)
    tri_out, bary_out = np.full(L, -1, dtype=np.int64), np.zeros((L, 3))
    ok = np.isfinite(points_2d).all(1)
    if not ok.any():
        return tri_out, bary_out
    R, t = camera.R.double().numpy(), camera.t.double().numpy()
    p = points_2d[ok]
    d_cam = np.stack([(p[:, 0] - camera.cx) / camera.fx, (p[:, 1] - camera.cy) / camera.fy, np.ones(len(p))], 1)
    d_world = d_cam @ R  # Rᵀ d for each row
    d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
    origin = -R.T @ t
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    loc, ray, tri = mesh.ray.intersects_location(np.repeat(origin[None], len(p), 0), d_world, multiple_hits=False)
    rows = np.nonzero(ok)[0]
    if len(tri):
        bary = trimesh.triangles.points_to_barycentric(mesh.vertices[mesh.faces[tri]], loc)
        tri_out[rows[ray]] = tri
        bary_out[rows[ray]] = bary
    return tri_out, bary_out


def embedding_from_hits(hits_tri: np.ndarray, hits_bary: np.ndarray, template: np.ndarray, faces: np.ndarray,
                        default_faces: np.ndarray, default_bary: np.ndarray, *, min_hits: int = MIN_HITS) -> dict:
    """Pool per-frame hits [N, L] / [N, L, 3] (triangle −1: none) into one embedding of the
    template ``(template [V, 3], faces)``: the coordinate-wise median of each landmark's template
    points, snapped to the surface. Landmarks with fewer than ``min_hits`` hits keep
    ``default_faces`` / ``default_bary``. Returns faces [L], bary [L, 3], count [L], spread_m [L]
    (median distance of the hits from the pooled point) and shift_m [L, 3] (from the default)."""
    import trimesh

    N, L = hits_tri.shape
    pts = np.full((N, L, 3), np.nan)
    hit = hits_tri >= 0
    pts[hit] = (template[faces[hits_tri[hit]]] * hits_bary[hit][:, :, None]).sum(1)
    count = hit.sum(0)
    default_pts = (template[faces[default_faces]] * default_bary[:, :, None]).sum(1)
    out_faces, out_bary = default_faces.astype(np.int64).copy(), default_bary.astype(np.float64).copy()
    spread = np.full(L, np.nan)
    mesh = trimesh.Trimesh(template, faces, process=False)
    use = np.nonzero(count >= min_hits)[0]
    if len(use):
        pooled = np.nanmedian(pts[:, use], axis=0)
        closest, _, tri = trimesh.proximity.closest_point(mesh, pooled)
        out_faces[use] = tri
        out_bary[use] = trimesh.triangles.points_to_barycentric(template[faces[tri]], closest)
        spread[use] = np.nanmedian(np.linalg.norm(pts[:, use] - closest[None], axis=-1), axis=0)
    out_bary = np.clip(out_bary, 0.0, None)
    out_bary /= out_bary.sum(1, keepdims=True)
    new_pts = (template[faces[out_faces]] * out_bary[:, :, None]).sum(1)
    return {"faces": out_faces, "bary": out_bary, "count": count, "spread_m": spread, "shift_m": new_pts - default_pts}


def calibrate(seeds, kinds=KINDS, *, frames: int = 6, resolution: int = 256, models_dir=None, log=print) -> dict:
    """Render, detect and pool (see the module docstring). Returns :func:`embedding_from_hits`'s
    dict plus ``frames`` (frames with a face detection) and ``sequences``."""
    from ..models.procedural_head import build_procedural_head
    from .detect import LandmarkDetector
    from .subject import make_subject
    from .synth import generate_sequence

    head = build_procedural_head()
    template = head.v_template.double().numpy()
    faces = head.faces.numpy()
    tris, barys, names = [], [], []
    with LandmarkDetector(models_dir=models_dir, hand=False) as detector:
        for seed in seeds:
            subject = make_subject(int(seed))
            for kind in kinds:
                t0 = time.perf_counter()
                syn = generate_sequence(subject, kind, frames=frames, resolution=resolution, seed=int(seed), framing="scene")
                gt = syn.ground_truth
                found = 0
                for t in range(syn.frame_count):
                    lm = detector.detect(syn.images[t], hand=False)
                    if lm.face is None:
                        continue
                    found += 1
                    points = lm.face68()
                    points[~gt.visibility_face[t].astype(bool)] = np.nan  # the hand hides it: not this landmark
                    tri, bary = surface_hits(points, syn.cameras[t], gt.face_vertices[t], gt.face_faces)
                    tris.append(tri)
                    barys.append(bary)
                names.append(f"{kind} s{seed}")
                log(f"landmark calibration: {kind} s{seed}: face in {found}/{syn.frame_count} frames ({time.perf_counter() - t0:.0f} s)")
    if not tris:
        from ..errors import UserError

        raise UserError("landmark calibration: MediaPipe found the face in none of the frames")
    res = embedding_from_hits(np.stack(tris), np.stack(barys), template, faces, head.landmark_faces.numpy(),
                              head.landmark_bary.double().numpy())
    res["frames"], res["sequences"] = len(tris), names
    return res


def _picture(res: dict, path: pathlib.Path) -> None:
    """The template seen from the front, the model's landmarks (green) and the detector's (red)."""
    import cv2

    from ..models.procedural_head import build_procedural_head

    head = build_procedural_head()
    V = head.v_template.double().numpy()
    F = head.faces.numpy()
    S, scale = 512, 2600.0  # pixels, pixels per metre
    centre = np.array([0.0, -0.01])

    def px(p):
        return np.stack([S / 2 + (p[:, 0] - centre[0]) * scale, S / 2 - (p[:, 1] - centre[1]) * scale], 1)

    img = np.full((S, S, 3), 255, np.uint8)
    front = F[(V[F][:, :, 2].mean(1) > 0.0)]
    for tri in front[::3]:
        cv2.polylines(img, [np.round(px(V[tri])).astype(np.int32)], True, (215, 215, 215), 1)
    old = (V[F[head.landmark_faces.numpy()]] * head.landmark_bary.double().numpy()[:, :, None]).sum(1)
    new = (V[F[res["faces"]]] * res["bary"][:, :, None]).sum(1)
    for a, b in zip(px(old), px(new)):
        cv2.line(img, tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int)), (120, 120, 120), 1)
        cv2.circle(img, tuple(np.round(a).astype(int)), 3, (0, 160, 0), -1)
        cv2.circle(img, tuple(np.round(b).astype(int)), 3, (0, 0, 220), -1)
    cv2.imwrite(str(path), img)


def _report(res: dict, seeds, command: str) -> str:
    shift = np.linalg.norm(res["shift_m"], axis=1) * 1000
    lines = ["# MediaPipe's landmarks on the procedural head", "", f"`{command}`", "",
             f"{res['frames']} frames with a face, {len(res['sequences'])} sequences (seeds {', '.join(map(str, seeds))}).",
             "Shift: from the model's own embedding to the detector's [mm] (x: subject's left, y: up, z: forward); "
             "spread: median distance of the per-frame hits from the pooled point [mm].", "",
             "| landmark | hits | shift x | shift y | shift z | |shift| | spread |", "|---|---|---|---|---|---|---|"]
    for k in range(len(shift)):
        sx, sy, sz = res["shift_m"][k] * 1000
        spread = res["spread_m"][k] * 1000
        lines.append(f"| {k} | {res['count'][k]} | {sx:.1f} | {sy:.1f} | {sz:.1f} | {shift[k]:.1f} | "
                     f"{'–' if not np.isfinite(spread) else f'{spread:.1f}'} |")
    lines += ["", f"Mean |shift|: jaw contour (0-16) {shift[:17].mean():.1f} mm, inner face (17-67) {shift[17:].mean():.1f} mm.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    from importlib import resources

    from ..errors import UserError
    from ..models.landmark_embedding import MEDIAPIPE_EMBEDDING_FILE, save_embedding

    parser = argparse.ArgumentParser(prog="python -m warpavatar.data.landmark_calibration", description=__doc__.split("\n\n")[1])
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3], help="subject and motion seeds (default 1 2 3)")
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=list(KINDS), help="interaction kinds (default: all five)")
    parser.add_argument("--frames", type=int, default=6, help="frames per sequence (default 6)")
    parser.add_argument("--resolution", type=int, default=256, help="image side [px] (default 256)")
    parser.add_argument("--models", default=None, help="folder with face_landmarker.task (default: as preprocess looks)")
    parser.add_argument("--out", type=pathlib.Path, default=None, help=f"embedding file (default: the shipped warpavatar/assets/{MEDIAPIPE_EMBEDDING_FILE})")
    parser.add_argument("--report", type=pathlib.Path, default=None, help="folder for report.md and embedding.png")
    args = parser.parse_args(argv)
    try:
        if args.frames < 1:
            raise UserError(f"--frames: expected at least 1, got {args.frames}")
        res = calibrate(args.seeds, args.kinds, frames=args.frames, resolution=args.resolution, models_dir=args.models,
                        log=lambda s: print(s, file=sys.stderr))
        out = args.out if args.out is not None else pathlib.Path(str(resources.files("warpavatar.assets") / MEDIAPIPE_EMBEDDING_FILE))
        command = "python -m warpavatar.data.landmark_calibration " + " ".join(sys.argv[1:] if argv is None else argv)
        info = {"detector": "MediaPipe face landmarker (face_landmarker.task), mapped to iBUG-68", "model": "procedural_head",
                "command": command.strip(), "seeds": list(args.seeds), "kinds": list(args.kinds), "frames": int(res["frames"]),
                "resolution": args.resolution, "hits": res["count"].tolist()}
        save_embedding(out, res["faces"], res["bary"], info)
        print(f"landmark calibration: {res['frames']} frames; wrote {out}")
        if args.report is not None:
            args.report.mkdir(parents=True, exist_ok=True)
            (args.report / "report.md").write_text(_report(res, args.seeds, info["command"]))
            _picture(res, args.report / "embedding.png")
            print(f"landmark calibration: report in {args.report}")
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
