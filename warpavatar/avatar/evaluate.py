"""Evaluate a fitted and exported avatar against a synthetic sequence's ground truth.

Per frame (and the mean over frames), written to ``metrics.json`` and ``report.md``:

* **face**: :func:`warpavatar.ops.metrics.mesh_metrics` of the exported face mesh
  (``export/meshes/face_<name>.ply``) against the ground-truth face mesh, restricted to the
  *face region* of the ground truth: the head model's regions ``FACE_REGIONS`` (frontal face,
  forehead, brows, eyes, nose, mouth, lips, chin, cheeks) minus ``EXCLUDED_REGIONS`` (scalp,
  neck, ears, which overlap them at the edges). The scalp / hair cap, ears, neck stump and the
  back of the head are left out: a monocular front video does not see them, and the
  marching-cubes surface closes them arbitrarily. The restriction follows mesh_metrics'
  ``region_gt``: gt samples on region faces, pred samples whose closest gt face is a region face.
  Chamfer [mm], F-score at 5 and 10 mm [%], normal consistency [%].
* **contact region**: the same, restricted to the gt head vertices within ``contact_radius``
  (2 cm) of that frame's ground-truth hand mesh, in *any* region of the head (a chin rest
  touches the neck, a hand may hold an ear: the contact region follows the hand, not the face
  region). ``None`` for a frame where fewer than ``MIN_REGION_VERTICES`` vertices are that
  close, with the reason in ``frames[i].unmeasured`` and the report; the mean skips such frames.
* **pressed region**: the same, restricted to the gt head vertices within ``PRESSED_MARGIN``
  (1 cm) of a vertex that the frame's ground-truth contact field moves by more than
  ``PRESSED_THRESHOLD`` (1 mm) (``None`` where the field moves none). Why beside the contact
  region: most of the skin within 2 cm of a hand is skin the hand does not move, so there a
  perfect dent and no dent at all score almost alike (docs/eval.md, "Which region measures the
  dent"); the pressed region is the dent and a rim where a too-wide dent shows.
* **penetration**: :func:`warpavatar.ops.contact.interpenetration` of the hand the avatar was
  trained with (the tracked hand, ``export/meshes/hand_<name>.ply``) against the reconstructed
  face: hand vertices inside the face (winding number), their max / mean depth [mm], overlap
  volume [mm³]. These are measured on the marching-cubes mesh, whose cells (``export
  --resolution``, ~3.4 mm at the default 96) are coarser than the sub-millimetre penetrations
  they are meant to show, so beside them:
* **surface penetration**: the same hand vertices against the learned implicit surface itself,
  ``HeadAvatar.deformed_sdf`` < 0 (no grid: the SDF is eikonal-regularised, so ≈ metres near the
  surface): how many are inside and the deepest [mm].
* **vertex error**: the signed distance [mm] of each gt face vertex to the exported face mesh
  (:func:`vertex_error_mm`: positive where the reconstruction stands outside the gt skin, negative
  where it is sunk below it), its mean (the bias) and RMS over the face and the contact region
  (the mean over frames of the latter is ``contact_vertex_rms_mm``: unlike the Chamfer mean it
  weighs a missing or too-deep dent by its square), and
  a picture per frame, ``error/<frame>.png``: the gt face coloured by it (red outside, blue
  inside, white on the skin, clipped at ±``ERROR_HEAT_MM``; grey outside the face region) with the
  gt hand, through the frame's camera at ``ERROR_PICTURE_SIZE`` px. Where the CD says how far off,
  the picture says where and which way.
* **rigid alignment**: every metric above (face, contact, pressed, vertex error) also after
  aligning the reconstruction rigidly to the gt face region (point-to-plane ICP,
  :func:`warpavatar.ops.metrics.rigid_icp`, pairs on gt face-region triangles only), as face
  benchmarks (NoW) align before they measure: a monocular fit's depth is free along the rays,
  and the raw metrics are then dominated by one rigid offset. ``frames[i].aligned`` holds the
  aligned metrics and the alignment (rotation [deg, axis-angle], translation [mm]); the posed
  template gets its own alignment, so the two compare shape against shape.
* **deformation**: the learned contact offsets B_N at the canonical head vertices (the head
  model's template + shape blend of the fit's shape), ``HeadAvatar.contact_offsets``, against
  (a) the PBD tissue simulator (:func:`warpavatar.prior.dataset.simulate_deformation`) re-run on that
  canonical head with the *same* hand the avatar saw, carried into the head frame (the neck
  joint's transform, as the synthetic generator defines it), and (b) the ground-truth contact
  field stored in the sequence (``contact/<name>.npy``). Both via
  :func:`warpavatar.prior.pca.deformation_error` (RMS / max of the error vector length [mm]) over the
  vertices where the reference moves more than 0.1 mm in some frame, or within 2 cm of the hand
  ("near"), and over all vertices ("all").
"""

from __future__ import annotations

import copy
import json
import math
import os
import pathlib
import time

import numpy as np
import torch

from ..errors import UserError

__all__ = [
    "FACE_REGIONS",
    "EVAL_SEED",
    "face_region_mask",
    "contact_region_mask",
    "pressed_region_mask",
    "evaluate_run",
    "frame_mesh_metrics",
    "vertex_error_mm",
    "headline",
    "HEADLINE_KEYS",
    "TEMPLATE_PAIRS",
    "format_against_template",
]

EXCLUDED_REGIONS = ("scalp", "neck", "ear_left", "ear_right")  # removed from the face region even where they overlap it
FACE_REGIONS = ("face", "forehead", "brows", "eye_left", "eye_right", "nose", "lips", "mouth", "chin", "cheeks")
EVAL_SEED = 1234  # seeds mesh_metrics' surface samples (frame t uses EVAL_SEED + t)
CONTACT_RADIUS = 0.02  # [m] gt face vertices this close to the gt hand form the contact region
PRESSED_THRESHOLD = 1.0e-3  # [m] gt contact displacement that marks a vertex as pressed
PRESSED_MARGIN = 0.01  # [m] the pressed region: gt face vertices this close to a pressed vertex
MOVING_THRESHOLD = 1.0e-4  # [m] a reference displacement above this marks a vertex as "moving"
# fewer gt vertices than this in a region: no metrics there (None), and the frame is left out of that region's mean
MIN_REGION_VERTICES = 3
# the error pictures' colour scale: fixed (not per run) so that two runs' pictures compare
ERROR_HEAT_MM = 2.0
ERROR_PICTURE_SIZE = 256  # [px] longest side of the error pictures (the sequences' own are often 64)

HEADLINE_KEYS = [
    ("contact_chamfer_mm", "contact CD [mm]"),
    ("pressed_chamfer_mm", "pressed CD [mm]"),
    ("contact_vertex_rms_mm", "contact vertex RMS [mm]"),
    ("penetration_max_mm", "penetration max [mm]"),
    ("surface_penetration_max_mm", "surface pen. max [mm]"),
    ("chamfer_mm", "CD [mm]"),
    ("fscore@5", "F5 [%]"),
    ("fscore@10", "F10 [%]"),
    ("normal_consistency", "NC [%]"),
    ("deformation_vs_sim_rms_mm", "B_N vs PBD RMS [mm]"),
    ("deformation_vs_gt_rms_mm", "B_N vs GT RMS [mm]"),
]


def vertex_error_mm(gt_vertices: torch.Tensor, pred_vertices: torch.Tensor, pred_faces: torch.Tensor) -> np.ndarray:
    """Signed distance [mm] of each gt vertex [V, 3] to the reconstructed mesh: positive where the
    gt vertex lies inside the reconstruction (the reconstruction stands proud of the skin),
    negative where it lies outside (the reconstruction is sunk). Sign by winding number."""
    from ..ops.mesh_sdf import mesh_sdf

    with torch.no_grad():
        sdf = mesh_sdf(torch.as_tensor(gt_vertices, dtype=torch.float32)[None], torch.as_tensor(pred_vertices, dtype=torch.float32),
                       torch.as_tensor(pred_faces, dtype=torch.long), max_distance=1.0).sdf[0]
    return -1000.0 * sdf.double().cpu().numpy()


def _error_summary(err: np.ndarray, mask: torch.Tensor) -> dict | None:
    """Mean / RMS / largest magnitude of ``err`` over ``mask`` (None for a region as small as the
    Chamfer metrics skip, so that both means cover the same frames)."""
    e = err[mask.cpu().numpy()]
    return None if e.size < MIN_REGION_VERTICES else {"mean_mm": float(e.mean()), "rms_mm": float(np.sqrt((e * e).mean())),
                                     "max_abs_mm": float(np.abs(e).max()), "vertices": int(e.size)}


def face_region_mask(head_model, vertex_count: int) -> torch.Tensor:
    """bool [V]: the vertices of ``FACE_REGIONS`` of the head model (gt meshes share its topology)."""
    if head_model.vertex_count != vertex_count:
        raise UserError(f"--gt: the ground-truth face has {vertex_count} vertices, the head model {head_model.vertex_count}")
    mask = torch.zeros(vertex_count, dtype=torch.bool)
    for name in FACE_REGIONS:
        if name in head_model.regions:
            mask[head_model.regions[name].long()] = True
    for name in EXCLUDED_REGIONS:  # regions overlap (the chin ellipse reaches under the jaw into the neck)
        if name in head_model.regions:
            mask[head_model.regions[name].long()] = False
    return mask


def contact_region_mask(gt_face_vertices: torch.Tensor, gt_hand_vertices: torch.Tensor, *, radius: float = CONTACT_RADIUS) -> torch.Tensor:
    """bool [V]: gt face vertices [V, 3] within ``radius`` m of a gt hand vertex [Vh, 3]."""
    from ..ops.metrics import nearest_points

    _, d = nearest_points(gt_face_vertices.float(), gt_hand_vertices.float())
    return d < radius


def pressed_region_mask(gt_face_vertices: torch.Tensor, gt_contact: torch.Tensor, *, threshold: float = PRESSED_THRESHOLD,
                        margin: float = PRESSED_MARGIN) -> torch.Tensor:
    """bool [V]: gt face vertices [V, 3] within ``margin`` m of a vertex whose gt contact
    displacement (``gt_contact`` [V, 3] m, same vertex order) is longer than ``threshold`` m."""
    from ..ops.metrics import nearest_points

    pressed = gt_contact.norm(dim=-1) > threshold
    if not bool(pressed.any()):
        return torch.zeros(gt_face_vertices.shape[0], dtype=torch.bool)
    _, d = nearest_points(gt_face_vertices.float(), gt_face_vertices[pressed].float())
    return d <= margin


def frame_mesh_metrics(pred_v, pred_f, gt_v, gt_f, region: torch.Tensor, *, samples: int, seed: int) -> dict:
    """mesh_metrics restricted to ``region`` with a seeded generator (what evaluate_run calls)."""
    from ..ops.metrics import mesh_metrics

    gen = torch.Generator(device="cpu")
    gen.manual_seed(int(seed))
    return mesh_metrics(torch.as_tensor(pred_v, dtype=torch.float32), torch.as_tensor(pred_f, dtype=torch.long),
                        torch.as_tensor(gt_v, dtype=torch.float32), torch.as_tensor(gt_f, dtype=torch.long),
                        samples=samples, region_gt=region, generator=gen)


def _load_ply(path):
    import trimesh

    if not pathlib.Path(path).exists():
        raise UserError(f"{path}: missing (run `warpavatar export RUN` first)")
    m = trimesh.load(str(path), process=False, force="mesh")
    return np.asarray(m.vertices, dtype=np.float32), np.asarray(m.faces, dtype=np.int64)


def deformation_comparison(avatar, data, head, gt_contact=None, *, device="cpu", simulate: bool = True) -> dict:
    """Learned B_N at the canonical head vertices vs the PBD simulator (same hand) and the gt field."""
    from ..prior.dataset import simulate_deformation
    from ..prior.pca import deformation_error
    from .frames import canonical_template

    canon = canonical_template(head, data, "cpu")
    T = data.frame_count
    frame = data.batch(list(range(T)), device, images=False)
    with torch.no_grad():
        learned = avatar.contact_offsets(canon.to(device), frame).cpu().double().numpy()  # [T, V, 3] m
    out = {"learned_rms_mm": float(np.sqrt((np.linalg.norm(learned, axis=-1) ** 2).mean()) * 1000.0),
           "learned_max_mm": float(np.linalg.norm(learned, axis=-1).max() * 1000.0)}
    from .frames import hand_in_head_frame

    hand_head = hand_in_head_frame(head, data)
    from ..ops.metrics import nearest_points

    _, d = nearest_points(canon, torch.as_tensor(hand_head.reshape(-1, 3), dtype=torch.float32))
    near = (d < CONTACT_RADIUS).numpy()
    refs = {}
    t0 = time.perf_counter()
    if simulate:
        regions = {k: v.numpy() for k, v in head.regions.items()}
        refs["sim"] = simulate_deformation(canon.double().numpy(), head.faces.numpy(), regions, hand_head,
                                           data.hand_faces.numpy(), device=str(device))
        out["simulation_s"] = time.perf_counter() - t0
    if gt_contact is not None:
        refs["gt"] = np.asarray(gt_contact, dtype=np.float64)
    for key, ref in refs.items():
        moving = (np.linalg.norm(ref, axis=-1) > MOVING_THRESHOLD).any(0) | near
        out[f"vs_{key}"] = {"near": deformation_error(learned, ref, mask=moving), "all": deformation_error(learned, ref),
                            "near_vertices": int(moving.sum()),
                            "per_frame_near_rms_mm": [deformation_error(learned[t], ref[t], mask=moving)["rms_mm"] for t in range(T)]}
    return out


def _mean(values):
    vals = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return float(np.mean(vals)) if vals else None


def headline(metrics: dict) -> dict:
    """The numbers of the ablation table (means over frames)."""
    m = metrics["mean"]
    return {k: m.get(k) for k, _ in HEADLINE_KEYS}


def evaluate_run(run, gt_sequence, *, out=None, samples: int = 20_000, device: str = "cpu", simulate: bool = True,
                 sequence_path=None, force: bool = False) -> dict:
    """Evaluate ``run`` (exported) against ``gt_sequence`` (a Sequence with ground truth), loaded
    from ``sequence_path``: a run made from another sequence is refused unless ``force``
    (:mod:`warpavatar.avatar.provenance`). Writes ``metrics.json`` and ``report.md`` into ``out``
    (default: RUN). Returns the metrics."""
    from ..fileio import atomic_path, write_json, write_png
    from ..ops.contact import interpenetration
    from ..ops.metrics import rigid_icp
    from ..interop import cpu_threads
    from .provenance import check_sequence
    from .trainer import load_run
    from ..viz import heat_picture, signed_heat_colors

    run = pathlib.Path(run)
    gt = gt_sequence.ground_truth
    if gt is None:
        raise UserError("--gt: the sequence has no ground truth (sequence.json 'ground_truth' and meshes/)")
    avatar, data, info = load_run(run, device=device, force=force)
    check_sequence(info.get("sequence_fingerprint"), sequence_path, subject=f"RUN {run}", force=force)
    if not np.all(np.isfinite(gt.face_vertices)) or not np.all(np.isfinite(gt.hand_vertices)):
        raise UserError("--gt: the ground-truth meshes hold NaN or Inf vertices")
    export_dir = run / "export"
    if not (export_dir / "export.json").exists():
        raise UserError(f"RUN: {run} has no export/export.json (run `warpavatar export {run}` first)")
    export = json.loads((export_dir / "export.json").read_text())
    names = [f["frame"] for f in export["frames"]]
    seq_names = list(gt_sequence.frame_names)
    for n in names:
        if n not in seq_names:
            raise UserError(f"--gt: frame {n!r} of the run is not in the sequence (frames {seq_names[0]}..{seq_names[-1]})")
    if gt_sequence.frame_count != data.frame_count:
        raise UserError(f"--gt: the sequence has {gt_sequence.frame_count} frames, the run {data.frame_count}")
    # a host copy of the head model for the numpy-side references (the avatar's own copy lives on
    # the fit's device: on CUDA its buffers met the host-side frame data in one einsum and failed)
    head = copy.deepcopy(avatar.head_model).cpu()
    gt_faces = torch.as_tensor(np.asarray(gt.face_faces), dtype=torch.long)
    face_mask = face_region_mask(head, int(gt.face_vertices.shape[1]))
    face_triangles = face_mask[gt_faces].all(1)  # the gt triangles the rigid alignment may pair with
    out = pathlib.Path(out) if out is not None else run
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    frames = []
    with cpu_threads(info["fit"].get("cpu_threads", 1), device):
        for name in names:
            t = seq_names.index(name)
            pv, pf = _load_ply(export_dir / "meshes" / f"face_{name}.ply")
            gv = torch.as_tensor(np.asarray(gt.face_vertices[t]), dtype=torch.float32)
            ghv = torch.as_tensor(np.asarray(gt.hand_vertices[t]), dtype=torch.float32)
            region = contact_region_mask(gv, ghv)
            pressed = (pressed_region_mask(gv, torch.as_tensor(np.asarray(gt.contact[t]), dtype=torch.float32))
                       if gt.contact is not None else torch.zeros_like(face_mask))

            def region_metrics(v, f):
                """Face, contact-region and pressed-region metrics of mesh (v, f) against this frame's
                gt (a region with fewer than 3 vertices: None)."""
                def on(mask):
                    return frame_mesh_metrics(v, f, gv, gt_faces, mask, samples=samples, seed=EVAL_SEED + t)

                return {"face": on(face_mask), "contact_region": on(region) if int(region.sum()) >= MIN_REGION_VERTICES else None,
                        "pressed_region": on(pressed) if int(pressed.sum()) >= MIN_REGION_VERTICES else None}

            def aligned_metrics(v, f):
                """region_metrics and vertex errors of mesh (v, f) after its rigid alignment to the gt face region."""
                R, shift, icp = rigid_icp(torch.as_tensor(np.asarray(v), dtype=torch.float64), gv, gt_faces, face_mask=face_triangles,
                                          device=device)
                va = (np.asarray(v, dtype=np.float64) @ R.T + shift).astype(np.float32)
                e = vertex_error_mm(gv, va, f)
                from scipy.spatial.transform import Rotation

                rot = Rotation.from_matrix(R).as_rotvec()
                return {**region_metrics(va, f), "vertex_error": {"face": _error_summary(e, face_mask), "contact_region": _error_summary(e, region)},
                        "alignment": {"rotation_deg": float(np.degrees(np.linalg.norm(rot))), "axis_angle_deg": np.degrees(rot).tolist(),
                                      "translation_mm": (shift * 1000.0).tolist(), "translation_norm_mm": float(np.linalg.norm(shift) * 1000.0),
                                      "icp": icp}}

            entry = {"frame": name, **region_metrics(pv, pf), "contact_region_vertices": int(region.sum()),
                     "pressed_region_vertices": int(pressed.sum()),
                     "unmeasured": _unmeasured(int(region.sum()), int(pressed.sum()), gt.contact is not None)}
            err = vertex_error_mm(gv, pv, pf)
            entry["vertex_error"] = {"face": _error_summary(err, face_mask), "contact_region": _error_summary(err, region)}
            entry["aligned"] = aligned_metrics(pv, pf)
            colours = np.where(face_mask.numpy()[:, None], signed_heat_colors(err, ERROR_HEAT_MM), np.float32(0.8))
            hand_faces = None if data.hand_faces is None else data.hand_faces.numpy()
            picture = heat_picture(gv.numpy(), gt_faces.numpy(), colours, None if hand_faces is None else ghv.numpy(), hand_faces,
                                   data.cameras[t].resized(ERROR_PICTURE_SIZE))
            write_png(out / "error" / f"{name}.png", picture)
            # the template baseline: the posed head model at the fit's parameters (what the template
            # anchor pulls the surface towards; no learned geometry, no dent), on the same regions
            with torch.no_grad():
                tv = avatar.prepare(data.batch([t], device, images=False)).head_vertices[0].cpu()
            entry["template"] = region_metrics(tv, head.faces)
            entry["template"]["vertex_error"] = {"contact_region": _error_summary(vertex_error_mm(gv, tv, head.faces), region)}
            entry["template"]["aligned"] = aligned_metrics(tv.numpy(), head.faces)
            hand_path = export_dir / "meshes" / f"hand_{name}.ply"
            if hand_path.exists():
                hv, hf = _load_ply(hand_path)
                ip = interpenetration(torch.as_tensor(hv), torch.as_tensor(hf), torch.as_tensor(pv), torch.as_tensor(pf),
                                      volume_samples=8192)
                entry["penetration"] = {"hand_vertices_inside": ip.a_in_b_count, "max_depth_mm": ip.max_depth_mm,
                                        "mean_depth_mm": ip.mean_depth_mm, "volume_mm3": ip.volume_mm3}
                with torch.no_grad():
                    sdf_hand = avatar.deformed_sdf(torch.as_tensor(hv, dtype=torch.float32, device=device)[None],
                                                   data.batch([t], device, images=False))[0]
                entry["surface_penetration"] = {"hand_vertices_inside": int((sdf_hand < 0).sum()),
                                                "max_depth_mm": max(0.0, -1000.0 * float(sdf_hand.min()))}
            else:
                entry["penetration"] = entry["surface_penetration"] = None
            frames.append(entry)
        deformation = None
        if data.hand_vertices is not None:
            gt_contact = None if gt.contact is None else np.asarray(gt.contact)
            deformation = deformation_comparison(avatar, data, head, gt_contact, device=device, simulate=simulate)
    mean = {}
    for k in ("chamfer_mm", "fscore@5", "fscore@10", "normal_consistency"):
        mean[k] = _mean([f["face"][k] for f in frames])
    mean["contact_chamfer_mm"] = _mean([f["contact_region"]["chamfer_mm"] if f["contact_region"] else None for f in frames])
    mean["contact_fscore@5"] = _mean([f["contact_region"]["fscore@5"] if f["contact_region"] else None for f in frames])
    mean["contact_normal_consistency"] = _mean([f["contact_region"]["normal_consistency"] if f["contact_region"] else None for f in frames])
    mean["contact_vertex_rms_mm"] = _mean([f["vertex_error"]["contact_region"]["rms_mm"] if f["vertex_error"]["contact_region"] else None
                                           for f in frames])
    mean["pressed_chamfer_mm"] = _mean([f["pressed_region"]["chamfer_mm"] if f["pressed_region"] else None for f in frames])
    mean["penetration_max_mm"] = _mean([f["penetration"]["max_depth_mm"] if f["penetration"] else None for f in frames])
    mean["surface_penetration_max_mm"] = _mean([f["surface_penetration"]["max_depth_mm"] if f["surface_penetration"] else None
                                                for f in frames])
    for key, region in (("template_chamfer_mm", "face"), ("template_contact_chamfer_mm", "contact_region"),
                        ("template_pressed_chamfer_mm", "pressed_region")):
        mean[key] = _mean([f["template"][region]["chamfer_mm"] if f["template"][region] else None for f in frames])
    mean["template_contact_vertex_rms_mm"] = _mean([f["template"]["vertex_error"]["contact_region"]["rms_mm"]
                                                    if f["template"]["vertex_error"]["contact_region"] else None for f in frames])
    mean["penetration_mean_mm"] = _mean([f["penetration"]["mean_depth_mm"] if f["penetration"] else None for f in frames])
    for prefix, pick in (("aligned_", lambda f: f["aligned"]), ("template_aligned_", lambda f: f["template"]["aligned"])):
        mean[prefix + "chamfer_mm"] = _mean([pick(f)["face"]["chamfer_mm"] for f in frames])
        mean[prefix + "fscore@5"] = _mean([pick(f)["face"]["fscore@5"] for f in frames])
        for key, region in (("contact_chamfer_mm", "contact_region"), ("pressed_chamfer_mm", "pressed_region")):
            mean[prefix + key] = _mean([pick(f)[region]["chamfer_mm"] if pick(f)[region] else None for f in frames])
        mean[prefix + "contact_vertex_rms_mm"] = _mean([pick(f)["vertex_error"]["contact_region"]["rms_mm"]
                                                        if pick(f)["vertex_error"]["contact_region"] else None for f in frames])
        mean[prefix + "translation_mm"] = _mean([pick(f)["alignment"]["translation_norm_mm"] for f in frames])
        mean[prefix + "rotation_deg"] = _mean([pick(f)["alignment"]["rotation_deg"] for f in frames])
    if deformation is not None:
        mean["deformation_vs_sim_rms_mm"] = deformation["vs_sim"]["near"]["rms_mm"] if "vs_sim" in deformation else None
        mean["deformation_vs_gt_rms_mm"] = deformation["vs_gt"]["near"]["rms_mm"] if "vs_gt" in deformation else None
    metrics = {
        "format": "warpavatar.eval", "run": str(run), "sequence": None if sequence_path is None else str(sequence_path),
        "checkpoint": info["checkpoint"], "iteration": info["iteration"], "fit": info["fit"],
        "settings": {"samples": samples, "face_regions": list(FACE_REGIONS), "contact_radius_m": CONTACT_RADIUS, "error_heat_mm": ERROR_HEAT_MM,
                     "seed": EVAL_SEED, "moving_threshold_m": MOVING_THRESHOLD, "pressed_threshold_m": PRESSED_THRESHOLD,
                     "pressed_margin_m": PRESSED_MARGIN},
        "frames": frames, "mean": mean, "deformation": deformation, "seconds": time.perf_counter() - t0,
    }  # fmt: skip
    write_json(out / "metrics.json", metrics)
    text = _report(metrics, run, out, export)
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text(text)
    return metrics


def _unmeasured(contact_vertices: int, pressed_vertices: int, has_contact_field: bool) -> dict:
    """Why a region's metrics are missing in a frame ({} where both are measured)."""
    out = {}
    if contact_vertices < MIN_REGION_VERTICES:
        out["contact_region"] = (f"{contact_vertices} ground-truth vertices within {CONTACT_RADIUS * 100:.0f} cm of the hand "
                                 f"(fewer than {MIN_REGION_VERTICES}): the hand does not touch")
    if not has_contact_field:
        out["pressed_region"] = "the sequence has no ground-truth contact field"
    elif pressed_vertices < MIN_REGION_VERTICES:
        out["pressed_region"] = f"the ground-truth contact field moves no vertex by more than {PRESSED_THRESHOLD * 1000:.0f} mm"
    return out


def _fmt(x, nd=2):
    return "–" if x is None else f"{x:.{nd}f}"


def _error_cell(summary: dict | None) -> str:
    return "–" if summary is None else f"{summary['mean_mm']:+.2f} / {summary['rms_mm']:.2f}"


# the metrics measured for both the fit and the posed template: (fit key, template key, label)
TEMPLATE_PAIRS = (
    ("chamfer_mm", "template_chamfer_mm", "CD [mm]"),
    ("contact_chamfer_mm", "template_contact_chamfer_mm", "contact CD [mm]"),
    ("pressed_chamfer_mm", "template_pressed_chamfer_mm", "pressed CD [mm]"),
    ("contact_vertex_rms_mm", "template_contact_vertex_rms_mm", "contact vertex RMS [mm]"),
    ("aligned_chamfer_mm", "template_aligned_chamfer_mm", "aligned CD [mm]"),
    ("aligned_contact_chamfer_mm", "template_aligned_contact_chamfer_mm", "aligned contact CD [mm]"),
    ("aligned_pressed_chamfer_mm", "template_aligned_pressed_chamfer_mm", "aligned pressed CD [mm]"),
    ("aligned_contact_vertex_rms_mm", "template_aligned_contact_vertex_rms_mm", "aligned contact vertex RMS [mm]"),
)


def format_against_template(mean: dict) -> str:
    """A plain-text table of the fit's mean metrics beside the posed template's (the head model
    at the fit's parameters, without learned geometry or dent: the baseline a fit must beat),
    with which of the two is lower; "" when the metrics have no template baseline."""
    if mean.get("template_chamfer_mm") is None:
        return ""
    rows = [("", "fit", "posed template", "")]
    for key, tkey, label in TEMPLATE_PAIRS:
        a, b = mean.get(key), mean.get(tkey)
        # judged at the printed precision, so that the verdict never contradicts the two numbers
        verdict = "" if a is None or b is None else {-1: "fit lower", 0: "equal", 1: "template lower"}[int(np.sign(round(a, 2) - round(b, 2)))]
        rows.append((label, _fmt(a), _fmt(b), verdict))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    return "\n".join(f"{r[0]:<{widths[0]}}  {r[1]:>{widths[1]}}  {r[2]:>{widths[2]}}  {r[3]}".rstrip() for r in rows)


def _report(metrics: dict, run: pathlib.Path, out: pathlib.Path, export: dict) -> str:
    """report.md with the pictures embedded by paths relative to the report."""

    def rel(p: pathlib.Path) -> str:
        return pathlib.Path(os.path.relpath(p, out)).as_posix()

    fit = metrics["fit"]
    m = metrics["mean"]
    ablation = [k for k, on in (("no PCA prior", fit.get("use_prior", True)), ("no contact loss", fit.get("contact_loss", True)),
                                ("no contact network", fit.get("contact_net", True))) if not on]  # fmt: skip
    lines = [
        f"# Avatar evaluation: `{run}`", "",
        f"Fit: preset **{fit['preset']}**, {metrics['iteration']} iterations, parameters from **{fit.get('params_source')}**"
        + (f", ablation: {', '.join(ablation)}" if ablation else "") + ".  ",
        f"Ground truth: `{metrics['sequence']}`. Export grid: {export['resolution']} cells (longest side).", "",
        "## Mean over frames", "",
        "| metric | value |", "|---|---|",
    ]  # fmt: skip
    for k, label in HEADLINE_KEYS:
        lines.append(f"| {label} | {_fmt(m.get(k))} |")
    lines += [f"| contact F5 [%] | {_fmt(m.get('contact_fscore@5'))} |", f"| contact NC [%] | {_fmt(m.get('contact_normal_consistency'))} |",
              f"| penetration mean [mm] | {_fmt(m.get('penetration_mean_mm'))} |", ""]
    if m.get("template_chamfer_mm") is not None:
        lines += ["Against the template baseline (the posed head model at the fit's parameters: no learned geometry, no dent), "
                  "raw and after each mesh's rigid alignment to the gt face region (ICP; mean alignment of the fit "
                  f"{_fmt(m.get('aligned_translation_mm'))} mm, {_fmt(m.get('aligned_rotation_deg'))}°, of the template "
                  f"{_fmt(m.get('template_aligned_translation_mm'))} mm, {_fmt(m.get('template_aligned_rotation_deg'))}°):", "",
                  "```", format_against_template(m), "```", ""]
    unmeasured = [(f["frame"], region, why) for f in metrics["frames"] for region, why in (f.get("unmeasured") or {}).items()]
    if unmeasured:
        lines += ["Not measured (–): " + "; ".join(f"frame {n}, {r.replace('_', ' ')}: {why}" for n, r, why in unmeasured) + ".", ""]
    lines += ["## Per frame", "", "| frame | CD | F5 | F10 | NC | contact CD | contact verts | pressed CD | pressed verts | pen. max | hand verts inside "
              "| surface pen. max | inside the surface | vertex err. mean / RMS | contact vertex err. mean / RMS | aligned CD | aligned contact CD "
              "| alignment [mm, °] |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for f in metrics["frames"]:
        c, p, q, sp = f["contact_region"], f["penetration"], f["pressed_region"], f["surface_penetration"]
        lines.append(f"| {f['frame']} | {_fmt(f['face']['chamfer_mm'])} | {_fmt(f['face']['fscore@5'])} | {_fmt(f['face']['fscore@10'])} | "
                     f"{_fmt(f['face']['normal_consistency'])} | {_fmt(c['chamfer_mm'] if c else None)} | {f['contact_region_vertices']} | "
                     f"{_fmt(q['chamfer_mm'] if q else None)} | {f['pressed_region_vertices']} | "
                     f"{_fmt(p['max_depth_mm'] if p else None)} | {p['hand_vertices_inside'] if p else '–'} | "
                     f"{_fmt(sp['max_depth_mm'] if sp else None)} | {sp['hand_vertices_inside'] if sp else '–'} | "
                     f"{_error_cell(f['vertex_error']['face'])} | {_error_cell(f['vertex_error']['contact_region'])} | "
                     f"{_fmt(f['aligned']['face']['chamfer_mm'])} | "
                     f"{_fmt(f['aligned']['contact_region']['chamfer_mm'] if f['aligned']['contact_region'] else None)} | "
                     f"{_fmt(f['aligned']['alignment']['translation_norm_mm'], 1)}, {_fmt(f['aligned']['alignment']['rotation_deg'], 2)} |")
    d = metrics.get("deformation")
    if d:
        lines += ["", "## Learned contact deformation B_N", "",
                  f"Learned |B_N| over the canonical head: RMS {_fmt(d['learned_rms_mm'], 3)} mm, max {_fmt(d['learned_max_mm'], 3)} mm.", "",
                  "| reference | vertices (near) | RMS err near [mm] | max err near [mm] | reference RMS near [mm] | RMS err all [mm] |",
                  "|---|---|---|---|---|---|"]
        for key, label in (("vs_sim", "PBD simulator, same (tracked) hand"), ("vs_gt", "ground-truth contact field")):
            if key in d:
                e = d[key]
                lines.append(f"| {label} | {e['near_vertices']} | {_fmt(e['near']['rms_mm'], 3)} | {_fmt(e['near']['max_mm'], 3)} | "
                             f"{_fmt(e['near']['sim_rms_mm'], 3)} | {_fmt(e['all']['rms_mm'], 3)} |")
    lines += ["", "## Pictures", ""]
    if (run / "loss_curve.png").exists():
        lines += [f"![loss curve]({rel(run / 'loss_curve.png')})", ""]
    vals = sorted((run / "val").glob("iter_*.png"))
    if vals:
        lines += ["Validation frame (render | ground truth | normals | |difference|), last iteration:", "",
                  f"![validation]({rel(vals[-1])})", ""]
    lines += ["Per frame: render, normals, learned contact |B_N| heat map "
              f"(0 – {export['contact_heat_max_mm']:.3f} mm, inferno), and the reconstruction's error on the gt face (signed "
              f"distance of the gt vertices to the exported mesh: red = reconstruction outside the skin, blue = sunk below it, "
              f"±{metrics['settings']['error_heat_mm']:.0f} mm; grey: outside the face region).", ""]
    for f in metrics["frames"]:
        n = f["frame"]
        pics = [run / "export" / sub / f"{n}.png" for sub in ("renders", "normals", "contact")] + [out / "error" / f"{n}.png"]
        lines.append(f"{n}: " + " ".join(f"![{p.parent.name} {n}]({rel(p)})" for p in pics if p.exists()))
        lines.append("")
    lines += ["## Definitions", "",
              f"Face region: gt vertices of the head model's regions {', '.join(FACE_REGIONS)} minus {', '.join(EXCLUDED_REGIONS)} (scalp / hair cap, ears, "
              "neck stump and back of the head excluded). Contact region: gt head vertices of any region (chin, neck and ears included) within "
              f"{CONTACT_RADIUS * 100:.0f} cm of the frame's gt hand. Pressed region: gt head vertices within "
              f"{PRESSED_MARGIN * 100:.0f} cm of a vertex that the frame's gt contact field moves by more than {PRESSED_THRESHOLD * 1000:.0f} mm. Metrics by `warpavatar.ops.metrics.mesh_metrics` "
              f"({metrics['settings']['samples']} samples per mesh, point-to-surface). Penetration: tracked hand vertices inside "
              "the reconstructed face (winding number) and their depth. B_N errors over vertices where the reference moves "
              f"> {MOVING_THRESHOLD * 1000:.1f} mm in some frame or within {CONTACT_RADIUS * 100:.0f} cm of the hand. Aligned: the same "
              "metrics after the mesh's rigid alignment to the gt face region (point-to-plane ICP on face-region triangles, pairs beyond 3x "
              "their median distance dropped).", ""]
    return "\n".join(lines)
