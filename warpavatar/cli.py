"""The ``warpavatar`` command. Each subcommand is a small function over the library API.

User mistakes raise :class:`warpavatar.errors.UserError`, and the operating system's refusals
(missing file, not a folder, no permission, disk full) an ``OSError``; both are printed as one
line on stderr with exit status 2. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys

from .errors import UserError

__all__ = ["main", "build_parser", "error_line"]


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage dump) and exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _cmd_model(args) -> None:
    from .models.loading import load_model

    model = load_model(args.kind, path=args.file, landmarks=args.landmarks)
    print(
        f"{model.name}: {model.vertex_count} vertices, {int(model.faces.shape[0])} faces, "
        f"{model.joint_count} joints, {model.shape_count} shape / {model.expression_count} expression "
        f"components, {int(model.landmark_faces.shape[0])} landmarks, regions: {', '.join(sorted(model.regions)) or '-'}"
    )
    if args.out:
        import torch

        from .fileio import write_mesh_ply

        with torch.no_grad():
            out = model(skinning="torch")
        write_mesh_ply(args.out, out.vertices[0].numpy(), model.faces.numpy())
        print(f"wrote {args.out}")


def _cmd_demo(args) -> None:
    from .demo import run_demo

    run_demo(out=args.out, device=args.device)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="warpavatar", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)

    p = sub.add_parser("model", help="load a head or hand model (procedural default, FLAME or MANO file), print it, export its mesh")
    p.add_argument("kind", choices=["head", "hand"], help="which model")
    p.add_argument("--file", default=None, help="FLAME generic_model.pkl (head) or MANO_RIGHT/LEFT.pkl (hand); default: procedural")
    p.add_argument("--landmarks", default=None, help="FLAME landmark embedding (.npy or .pkl), head only")
    p.add_argument("--out", default=None, help="write the template mesh as .ply")
    p.set_defaults(func=_cmd_model)

    p = sub.add_parser("demo", help="build the default head and hand, pose a hand-on-cheek scene, write meshes and a picture")
    p.add_argument("--out", default="runs/demo", help="output folder (default: runs/demo)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch/Warp device")
    p.set_defaults(func=_cmd_demo)

    import importlib

    from .commands import COMMAND_MODULES

    for name in COMMAND_MODULES:
        importlib.import_module(f"warpavatar.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        # Warp first, once and quietly (interop.init_warp): simulator code that allocates Warp
        # arrays before any op would otherwise initialise it with the native library's chatter
        from .interop import init_warp

        init_warp()
        args.func(args)
    except (UserError, OSError, KeyboardInterrupt) as exc:
        # OSError: the machine's answer about a path the user named (missing, not a folder, no
        # permission, disk full, name too long), not a bug of ours
        print(f"warpavatar {args.command}: error: {error_line(exc, args.command)}", file=sys.stderr)
        return 2
    return 0


def error_line(exc: BaseException, command: str) -> str:
    """The one-line message for a user error: the exception's text on one line, without a
    leading ``COMMAND:`` that would repeat the ``warpavatar COMMAND: error:`` prefix."""
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted"
    if isinstance(exc, OSError) and not isinstance(exc, UserError) and exc.strerror:
        where = exc.filename if exc.filename is not None else ""
        return f"{where}: {exc.strerror}" if where else exc.strerror
    msg = " ".join(str(exc).split())
    return msg[len(command) + 2 :] if msg.startswith(f"{command}: ") else msg


if __name__ == "__main__":
    sys.exit(main())
