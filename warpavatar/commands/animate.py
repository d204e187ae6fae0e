"""``warpavatar animate RIG.glb --out mesh.ply``: pose an exported avatar with new parameters (docs/rig.md)."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser("animate", help="pose an exported rigged avatar (export --format glb) with new expression, pose and "
                              "contact parameters, numpy only (no networks)")
    p.add_argument("rig", help="avatar.glb written by `warpavatar export RUN --format glb`")
    p.add_argument("--out", required=True, help="mesh to write (.ply, binary, with the rig's vertex colours)")
    p.add_argument("--frame", default=None, help="start from this fitted frame's parameters (index or name; default: the neutral avatar)")
    p.add_argument("--expression", default=None, metavar="V0,V1,...", help="expression coefficients ψ (the first ones; the rest keep "
                   "their value)")
    p.add_argument("--pose", action="append", default=None, metavar="JOINT=RX,RY,RZ",
                   help="a joint's axis-angle rotation [rad], e.g. jaw=0.3,0,0 (repeat for several joints)")
    p.add_argument("--contact", default=None, metavar="PHI0,PHI1,...", help="contact coefficients φ (the first ones)")
    p.add_argument("--translation", default=None, metavar="X,Y,Z", help="global translation [m]")
    p.add_argument("--scale", type=float, default=None, help="global scale")
    p.set_defaults(func=_cmd_animate)


def _numbers(text: str, what: str) -> list[float]:
    import math

    from ..errors import UserError

    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--{what}: expected comma-separated numbers, got {text!r}") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise UserError(f"--{what}: expected finite comma-separated numbers, got {text!r}")
    return values


def _cmd_animate(args: argparse.Namespace) -> None:
    import numpy as np

    from ..avatar.frames import select_frames
    from ..avatar.rig import pose_rig
    from ..avatar.rig_files import read_glb
    from ..errors import UserError
    from ..fileio import write_mesh_ply

    if not str(args.out).lower().endswith(".ply"):
        raise UserError(f"--out: expected a .ply file name, got {args.out}")
    rig = read_glb(args.rig)
    if args.frame is None:
        params = {"expression": np.zeros(len(rig.expression_shapes)), "pose": np.zeros(3 * rig.joint_count), "translation": np.zeros(3),
                  "scale": 1.0, "contact": np.zeros(len(rig.contact_shapes))}
    else:
        if not rig.frame_names:
            raise UserError(f"--frame: {args.rig} has no animation frames")
        (t,) = select_frames([args.frame], rig.frame_names, option="--frame")
        params = {k: (np.array(v, dtype=np.float64, copy=True) if k != "scale" else v) for k, v in rig.frame(t).items()}
    for key, count in (("expression", len(rig.expression_shapes)), ("contact", len(rig.contact_shapes))):
        text = getattr(args, key)
        if text is not None:
            values = _numbers(text, key)
            if len(values) > count:
                raise UserError(f"--{key}: the rig has {count} {key} coefficients, got {len(values)}")
            params[key][: len(values)] = values
    for item in args.pose or []:
        joint, _, text = item.partition("=")
        if joint not in rig.joint_names:
            raise UserError(f"--pose: unknown joint {joint!r} (the rig's joints: {', '.join(rig.joint_names)})")
        values = _numbers(text, "pose")
        if len(values) != 3:
            raise UserError(f"--pose: {joint}: expected three axis-angle numbers, got {len(values)}")
        j = rig.joint_names.index(joint)
        params["pose"][3 * j : 3 * j + 3] = values
    if args.translation is not None:
        values = _numbers(args.translation, "translation")
        if len(values) != 3:
            raise UserError(f"--translation: expected X,Y,Z, got {len(values)} numbers")
        params["translation"] = np.array(values)
    if args.scale is not None:
        if not (np.isfinite(args.scale) and args.scale > 0):
            raise UserError(f"--scale: expected a positive number, got {args.scale}")
        params["scale"] = float(args.scale)
    vertices = pose_rig(rig, **params)
    colors = (np.clip(rig.colors, 0, 1) * 255 + 0.5).astype(np.uint8)
    write_mesh_ply(args.out, vertices, rig.faces, vertex_colors=colors)
    print(f"wrote {args.out}: {len(vertices)} vertices posed from {'frame ' + str(args.frame) if args.frame is not None else 'neutral'}")
