"""Export a fitted avatar: per-frame meshes, renders, normal maps, contact heat maps, a video.

``export_run(run, resolution=R, frames=None)`` writes into ``RUN/export/``::

    meshes/face_<name>.ply      marching cubes (skimage) of the deformed SDF at level 0 (intersected
                                with the rendering's bounding sphere) on an R-cell grid (longest side) over the posed head model's bounding
                                box + 15 % padding, in world metres; largest connected component
    meshes/hand_<name>.ply      the tracked hand mesh the avatar was trained with (world m)
    renders/<name>.png          RGB of every pixel by HeadAvatar.render_rays (sequence camera)
    normals/<name>.png          the rendered face normals in the camera frame ((n + 1) / 2)
    contact/<name>.png          |B_N| [mm] of the learned contact deformation, per vertex of the
                                exported face mesh, ray-cast through the frame's camera
                                (inferno colour map, 0 .. the run's max over frames; the hand grey)
    video.mp4                   render | normals | contact heat map per frame ('mp4v', atomic)
    export.json                 grid, mesh sizes, heat-map scale, timings
    avatar.glb / .usd / .usdz   with ``formats``: the rigged, animated avatar (docs/rig.md)
    rig/rig.json, rig/posed.png the rig's round trip against the per-frame meshes; a picture

The meshes come from :mod:`warpavatar.avatar.surface`.
"""

from __future__ import annotations

import pathlib
import sys
import time

import numpy as np
import torch

from ..errors import UserError
from .frames import select_frames
from .surface import extract_face_mesh

__all__ = ["export_run", "RIG_FORMATS"]


def _contact_magnitude_mm(avatar, state, verts: np.ndarray) -> np.ndarray:
    """|B_N| [mm] at the canonical points of deformed points ``verts`` [V, 3] (one frame)."""
    pts = torch.as_tensor(verts, dtype=torch.float32, device=state.head_vertices.device)[None]
    out = []
    with torch.no_grad():
        for s in range(0, pts.shape[1], 32768):
            c = avatar.canonicalize(pts[:, s : s + 32768], state)
            out.append((c["B_N"] * avatar.norm_radius).norm(dim=-1)[0])
    return (torch.cat(out).cpu().numpy() * 1000.0) if out else np.zeros(0)


RIG_FORMATS = ("glb", "usd", "usdz")


def export_run(run, *, resolution: int = 96, frames=None, device: str = "cpu", out=None, video: bool = True,
               progress: bool = True, force: bool = False, formats=(), fps: float | None = None) -> dict:
    """Export a fit run (see the module docstring). ``frames``: frame indices or names (None: all).
    ``force``: export a model file that another run wrote (:mod:`warpavatar.avatar.provenance`).
    ``formats``: also the rigged avatar (:mod:`warpavatar.avatar.rig`) in these of
    :data:`RIG_FORMATS`, animated at ``fps`` (default: the sequence's, else 25).
    Returns the export.json content (with "files")."""
    from ..fileio import write_json, write_mesh_ply, write_png
    from ..fileio import write_video
    from ..interop import cpu_threads
    from .trainer import load_run
    from .render import normal_image, render_frame
    from ..viz import heat_colors, heat_picture

    if resolution < 8 or resolution > 1024:
        raise UserError(f"--resolution: expected 8..1024 cells, got {resolution}")
    if fps is not None and not (np.isfinite(fps) and fps > 0):
        raise UserError(f"--fps: expected a positive frame rate, got {fps}")
    formats = list(dict.fromkeys(formats or ()))
    unknown = [f for f in formats if f not in RIG_FORMATS]
    if unknown:
        raise UserError(f"--format: expected {', '.join(RIG_FORMATS)}, got {unknown[0]!r}")
    if formats:  # the file libraries, before minutes of marching cubes
        _require_rig_libraries(formats)
    avatar, data, info = load_run(run, device=device, force=force)
    out = pathlib.Path(out) if out is not None else pathlib.Path(run) / "export"
    indices = select_frames(frames, data.names)
    t0 = time.perf_counter()
    per_frame = []
    with cpu_threads(info["fit"].get("cpu_threads", 1), device):
        meshes = {}
        for k, i in enumerate(indices):
            name = data.names[i]
            frame = data.batch([i], device, images=False)
            state = avatar.prepare(frame)
            fv, ff, minfo = extract_face_mesh(avatar, state, resolution)
            write_mesh_ply(out / "meshes" / f"face_{name}.ply", fv, ff)
            hv = None if data.hand_vertices is None else data.hand_vertices[i].numpy()
            if hv is not None:
                write_mesh_ply(out / "meshes" / f"hand_{name}.ply", hv, data.hand_faces.numpy())
            mag = _contact_magnitude_mm(avatar, state, fv)
            meshes[i] = (fv, ff, hv, mag)
            r = render_frame(avatar, data, i, device=device)
            write_png(out / "renders" / f"{name}.png", r["rgb"])
            write_png(out / "normals" / f"{name}.png", normal_image(r["normal"], data.cameras[i]))
            per_frame.append({"frame": name, **minfo, "contact_max_mm": float(mag.max()) if mag.size else 0.0,
                              "contact_mean_mm": float(mag.mean()) if mag.size else 0.0})
            if progress:
                print(f"\rexport {k + 1}/{len(indices)} frames {time.perf_counter() - t0:6.1f} s", end="", file=sys.stderr, flush=True)
        if progress:
            print(file=sys.stderr)
        vmax = max([float(m[3].max()) for m in meshes.values() if m[3].size] + [1e-3])
        video_frames = []
        import cv2

        for i in indices:
            name = data.names[i]
            fv, ff, hv, mag = meshes[i]
            heat = heat_picture(fv, ff, heat_colors(mag, vmax), hv, data.hand_faces, data.cameras[i])
            write_png(out / "contact" / f"{name}.png", heat)
            if video:
                rgb = cv2.imread(str(out / "renders" / f"{name}.png"))[..., ::-1]
                nrm = cv2.imread(str(out / "normals" / f"{name}.png"))[..., ::-1]
                video_frames.append(np.concatenate([rgb, nrm, (heat * 255 + 0.5).astype(np.uint8)], axis=1))
        files = ["meshes/", "renders/", "normals/", "contact/"]
        if video and video_frames:
            write_video(out / "video.mp4", video_frames, fps=8)
            files.append("video.mp4")
        rig_summary = None
        if formats:
            rate = fps if fps is not None else _sequence_fps(info.get("sequence"))
            rig_summary = _export_rig(avatar, data, indices, meshes, out, formats, resolution=resolution, fps=float(rate),
                                      progress=progress)
            files += rig_summary["files"]
    summary = {
        "format": "warpavatar.export", "run": str(run), "checkpoint": info["checkpoint"], "iteration": info["iteration"],
        "resolution": int(resolution), "frames": per_frame, "contact_heat_max_mm": vmax,
        "seconds": time.perf_counter() - t0, "files": files,
    }  # fmt: skip
    if rig_summary is not None:
        summary["rig"] = {k: v for k, v in rig_summary.items() if k != "files"}
    write_json(out / "export.json", summary)
    return summary


def _sequence_fps(sequence) -> float:
    """The frame rate the fitted sequence records (a preprocessed video's), else 25."""
    from ..fileio import read_json

    try:
        fps = read_json(pathlib.Path(sequence) / "sequence.json").get("meta", {}).get("fps")
    except (OSError, UserError, TypeError, AttributeError):
        return 25.0
    return float(fps) if isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0 else 25.0


def _require_rig_libraries(formats) -> None:
    try:
        if "glb" in formats:
            import pygltflib  # noqa: F401
        if {"usd", "usdz"} & set(formats):
            import pxr.UsdSkel  # noqa: F401
    except ImportError as exc:
        raise UserError(f"--format: the rig's file libraries are missing ({exc.name}); `make` installs them, by hand: "
                        "pip install pygltflib usd-core") from None


def _export_rig(avatar, data, indices, meshes, out, formats, *, resolution: int, fps: float, progress: bool) -> dict:
    """The rig of the exported frames as files, its round trip against their meshes and a picture."""
    from ..fileio import write_json, write_png
    from ..viz import heat_picture, hstack_images
    from .frames import canonical_template
    from .rig import pose_rig, rig_face_mask, rig_from_run, rig_round_trip
    from .rig_files import write_glb, write_usd

    t0 = time.perf_counter()
    report = (lambda k, n: print(f"\rrig {k}/{n} frames sampled", end="", file=sys.stderr, flush=True)) if progress else None
    rig, info = rig_from_run(avatar, data, resolution=resolution, fps=fps, frames=indices, progress=report)
    if progress:
        print(file=sys.stderr)
    face = rig_face_mask(rig, avatar.head_model, canonical_template(avatar.head_model, data, "cpu"))
    trips = [rig_round_trip(rig, k, meshes[i][0], meshes[i][1], mask=face) for k, i in enumerate(indices)]
    files = []
    for fmt in formats:
        name = f"avatar.{fmt}"
        (write_glb if fmt == "glb" else write_usd)(rig, out / name)
        files.append(name)
    # a picture: the first frame as fitted, and the same frame with an expression and jaw of its own
    first = rig.frame(0)
    novel = dict(first)
    novel["expression"] = np.asarray(first["expression"]).copy()
    novel["expression"][: min(3, len(novel["expression"]))] += np.array([2.0, -1.5, 1.5])[: min(3, len(novel["expression"]))]
    novel["pose"] = np.asarray(first["pose"]).copy()
    novel["pose"][6] += 0.25  # jaw open (FLAME layout: joint 2)
    camera = data.cameras[indices[0]]
    big = camera.resized(256)
    pics = [heat_picture(pose_rig(rig, **p), rig.faces, rig.colors, None, None, big) for p in (first, novel)]
    write_png(out / "rig" / "posed.png", hstack_images(pics))
    files.append("rig/posed.png")
    summary = {"files": files, "vertices": int(len(rig.vertices)), "face_vertices": int(face.sum()), "joints": rig.joint_names,
               "morph_targets": {"expression": len(rig.expression_shapes), "pose": len(rig.pose_shapes), "contact": len(rig.contact_shapes)},
               "fps": fps, "round_trip": trips, "round_trip_mean_mm": float(np.mean([r["mean_mm"] for r in trips])),
               "round_trip_max_mm": float(np.max([r["max_mm"] for r in trips])), "seconds": time.perf_counter() - t0, **info}
    write_json(out / "rig" / "rig.json", summary)
    files.append("rig/rig.json")
    return summary
