"""The demo job behind ``make demo``: default head and hand in a hand-on-cheek pose.

1. Build the procedural head (FLAME layout) and hand (MANO layout).
2. Give the head a slight smile and turn, and curl the fingers a little.
3. Place the right hand flat against the right cheek: the palm normal points into the cheek, the
   fingers point up along the face, and the hand is pushed in along the cheek normal until the
   deepest hand vertex sits ``touch_depth`` inside the head, found with the Warp mesh SDF op.
4. Write the posed meshes (.ply) and a ray-cast picture (front and three-quarter views).
"""

from __future__ import annotations

import pathlib
import time

import torch

__all__ = ["run_demo", "place_hand_on_cheek"]


def _rotation_from_axes(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Rotation whose columns are x, y (made orthonormal) and z = x × y."""
    x = x / x.norm()
    y = y - (y @ x) * x
    y = y / y.norm()
    return torch.stack([x, y, torch.linalg.cross(x, y)], dim=1)


def place_hand_on_cheek(
    head, hand, head_vertices: torch.Tensor, *, region: str = "cheek_right", touch_depth: float = 0.001, hand_pose=None, finger_tilt_deg: float = 30.0
):
    """Rotation [3, 3] and translation [3] that put the palm on a head region.

    ``head_vertices`` [V, 3] is the posed head. The hand's palm normal (−y in its frame) is
    turned to face into the region, its fingers (+x) point up the face; then the hand moves along
    the region normal until its deepest vertex is ``touch_depth`` [m] inside the head surface.
    Returns (R, t, hand_vertices [V_h, 3]).
    """
    from .ops.mesh_sdf import MeshSequence
    from .prior.scenarios import offset_for_depth

    ids = head.region(region)
    centre = head_vertices[ids].mean(0)
    # region normal: from the head centre out through the region centroid, flattened sideways
    normal = centre - head_vertices.mean(0)
    normal = normal / normal.norm()
    tilt = torch.deg2rad(torch.tensor(finger_tilt_deg, dtype=head_vertices.dtype))
    up = torch.stack([torch.zeros(()), torch.cos(tilt), -torch.sin(tilt)]).to(head_vertices.dtype)
    # hand frame axes in the world: fingers (+x) up along the cheek, palm normal (−y) into the cheek
    R = _rotation_from_axes(up - (up @ normal) * normal, normal)
    with torch.no_grad():
        rest = hand(pose=hand_pose, skinning="warp").vertices[0]
    palm = rest[hand.region("palm")].mean(0)
    placed = (rest - palm) @ R.T + centre  # palm centre on the region centroid
    # slide along −normal (from outside) until the deepest hand vertex is touch_depth inside
    verts = head_vertices.detach().to(torch.float32).contiguous()
    faces = head.faces.to(verts.device)
    s = offset_for_depth(placed.numpy(), (-normal).numpy(), touch_depth, verts, faces, MeshSequence(verts, faces))
    shift = -float(s) * normal
    return R, centre + shift - R @ palm, placed + shift


def run_demo(*, out: str = "runs/demo", device: str = "cpu", resolution: int = 384) -> dict:
    """Build, pose and write the scene; returns the paths written."""
    from .fileio import write_json, write_mesh_ply, write_png
    from .models.procedural_hand import build_procedural_hand
    from .models.procedural_head import build_procedural_head
    from .viz import hstack_images, orbit_cameras, render_meshes

    t0 = time.perf_counter()
    out_dir = pathlib.Path(out)
    torch_device = torch.device(device)
    head = build_procedural_head()
    hand = build_procedural_hand(side="right")

    with torch.no_grad():
        expression = torch.zeros(1, head.expression_count)
        expression[0, :3] = torch.tensor([0.3, 0.8, 0.0])[: head.expression_count]
        head_out = head(expression=expression, skinning="warp")
    head_vertices = head_out.vertices[0]
    hand_pose = torch.zeros(1, hand.pose_size)
    # a relaxed hand: every finger joint flexed a little about its bending axis, clamped to the limits
    hand_pose[0, 3:] = 0.3 * (hand.pose_upper[3:] if hand.pose_upper is not None else 0.0)
    hand_pose = hand.clamp_pose(hand_pose)
    R, t, hand_vertices = place_hand_on_cheek(head, hand, head_vertices, hand_pose=hand_pose)

    paths = {
        "head": out_dir / "head.ply",
        "hand": out_dir / "hand.ply",
        "picture": out_dir / "scene.png",
        "summary": out_dir / "summary.json",
    }
    write_mesh_ply(paths["head"], head_vertices.numpy(), head.faces.numpy())
    write_mesh_ply(paths["hand"], hand_vertices.numpy(), hand.faces.numpy())

    meshes = [
        (head_vertices.to(torch_device), head.faces.to(torch_device)),
        (hand_vertices.to(torch_device), hand.faces.to(torch_device)),
    ]
    cams = orbit_cameras(torch.cat([head_vertices, hand_vertices]), yaws_deg=(0.0, -40.0), width=resolution, height=resolution)
    views = [render_meshes(meshes, [cam])[0] for cam in cams]
    write_png(paths["picture"], hstack_images(views))

    from .ops.contact import interpenetration

    pen = interpenetration(hand_vertices, hand.faces, head_vertices, head.faces)
    summary = {
        "head": {"vertices": head.vertex_count, "faces": int(head.faces.shape[0])},
        "hand": {"vertices": hand.vertex_count, "faces": int(hand.faces.shape[0])},
        "hand_rotation": R.tolist(),
        "hand_translation_m": t.tolist(),
        "hand_vertices_inside_head": int(pen.a_in_b_count),
        "max_penetration_mm": float(pen.max_depth_mm),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    write_json(paths["summary"], summary)
    for name, path in paths.items():
        print(f"wrote {path}")
    return {k: str(v) for k, v in paths.items()}
