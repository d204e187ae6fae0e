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

Surfaces: the SDF is negative inside; skimage's default ``gradient_direction = "descent"``
then winds the faces outward (positive volume).
"""

from __future__ import annotations

import pathlib
import sys
import time

import numpy as np
import torch

from ..errors import UserError

__all__ = ["extract_face_mesh", "export_run", "face_grid"]


def face_grid(head_vertices: torch.Tensor, resolution: int, *, padding: float = 0.15):
    """(grid points [nx, ny, nz, 3] m, origin [3], spacing float m) over a padded bounding box
    of ``head_vertices`` [V, 3] with ``resolution`` cells along its longest side."""
    v = head_vertices.detach().double().cpu()
    lo, hi = v.min(0).values, v.max(0).values
    pad = padding * (hi - lo).max()
    lo, hi = lo - pad, hi + pad
    spacing = float((hi - lo).max()) / int(resolution)
    counts = [int(np.ceil(float(hi[i] - lo[i]) / spacing)) + 1 for i in range(3)]
    axes = [lo[i] + spacing * torch.arange(counts[i], dtype=torch.float64) for i in range(3)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)
    return grid.float(), lo.numpy(), spacing


def extract_face_mesh(avatar, frame_state, resolution: int, *, keep_largest: bool = True):
    """Marching cubes of the deformed SDF of one frame. Returns (vertices [V, 3] m float32,
    faces [F, 3] int64, info dict). Raises RuntimeError when the SDF has no zero crossing."""
    from skimage.measure import marching_cubes

    grid, origin, spacing = face_grid(frame_state.head_vertices[0], resolution)
    shape = grid.shape[:3]
    dev = frame_state.head_vertices.device
    pts = grid.reshape(1, -1, 3).to(dev)
    with torch.no_grad():
        # intersect with the rendering's bounding sphere: the field is unconstrained outside it
        # (no ray samples there), and stray negative values far off would close onto the grid's
        # walls; only points inside the sphere need the (costly) network evaluation
        sphere = (pts[0] - frame_state.center[0]).norm(dim=-1) - frame_state.radius[0]
        sdf = sphere.clone()
        inside = sphere < 0
        if bool(inside.any()):
            sdf[inside] = torch.maximum(avatar.deformed_sdf(pts[:, inside], frame_state)[0], sphere[inside])
        sdf = sdf.reshape(shape).cpu().numpy()
    if not (sdf.min() < 0.0 < sdf.max()):
        raise RuntimeError(f"export: the deformed SDF has no zero crossing on the grid (range {sdf.min():.4f}..{sdf.max():.4f} m)")
    # one layer of "outside" around the grid: a surface reaching the grid's walls is closed there
    sdf = np.pad(sdf, 1, mode="constant", constant_values=spacing)
    origin = origin - spacing
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(spacing,) * 3, gradient_direction="descent")
    verts = verts + origin[None]
    faces = faces.astype(np.int64)
    components = 1
    if keep_largest and len(faces):
        import trimesh

        mesh = trimesh.Trimesh(verts, faces, process=True)
        parts = mesh.split(only_watertight=False)
        components = len(parts)
        if components > 1:
            mesh = max(parts, key=lambda m: len(m.faces))
        verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64)
    info = {"grid_shape": list(shape), "spacing_mm": spacing * 1000.0, "origin": origin.tolist(),
            "components": components, "vertices": int(len(verts)), "faces": int(len(faces))}
    return verts.astype(np.float32), faces, info


def _contact_magnitude_mm(avatar, state, verts: np.ndarray) -> np.ndarray:
    """|B_N| [mm] at the canonical points of deformed points ``verts`` [V, 3] (one frame)."""
    pts = torch.as_tensor(verts, dtype=torch.float32, device=state.head_vertices.device)[None]
    out = []
    with torch.no_grad():
        for s in range(0, pts.shape[1], 32768):
            c = avatar.canonicalize(pts[:, s : s + 32768], state)
            out.append((c["B_N"] * avatar.norm_radius).norm(dim=-1)[0])
    return (torch.cat(out).cpu().numpy() * 1000.0) if out else np.zeros(0)


def export_run(run, *, resolution: int = 96, frames=None, device: str = "cpu", out=None, video: bool = True,
               progress: bool = True, force: bool = False) -> dict:
    """Export a fit run (see the module docstring). ``frames``: frame indices or names (None: all).
    ``force``: export a model file that another run wrote (:mod:`warpavatar.avatar.provenance`).
    Returns the export.json content (with "files")."""
    from ..fileio import write_json, write_mesh_ply, write_png
    from ..fileio import write_video
    from ..interop import cpu_threads
    from .trainer import load_run
    from .render import normal_image, render_frame
    from ..viz import heat_colors, heat_picture

    if resolution < 8 or resolution > 1024:
        raise UserError(f"--resolution: expected 8..1024 cells, got {resolution}")
    avatar, data, info = load_run(run, device=device, force=force)
    out = pathlib.Path(out) if out is not None else pathlib.Path(run) / "export"
    indices = _select_frames(frames, data.names)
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
    summary = {
        "format": "warpavatar.export", "run": str(run), "checkpoint": info["checkpoint"], "iteration": info["iteration"],
        "resolution": int(resolution), "frames": per_frame, "contact_heat_max_mm": vmax,
        "seconds": time.perf_counter() - t0, "files": files,
    }  # fmt: skip
    write_json(out / "export.json", summary)
    return summary


def _select_frames(frames, names: list) -> list[int]:
    if frames is None or len(frames) == 0:
        return list(range(len(names)))
    out = []
    for f in frames:
        s = str(f)
        if s in names:
            out.append(names.index(s))
        elif s.lstrip("-").isdigit() and -len(names) <= int(s) < len(names):
            out.append(int(s) % len(names))
        else:
            raise UserError(f"--frames: unknown frame {s!r} (indices 0..{len(names) - 1} or names like {names[0]!r})")
    return sorted(set(out))
