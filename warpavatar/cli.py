"""The ``warpavatar`` command. Each subcommand is a small function over the library API.

User mistakes raise :class:`warpavatar.errors.UserError` (or ``FileNotFoundError``); they are
printed as one line on stderr with exit status 2. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys

from .errors import UserError

__all__ = ["main", "build_parser"]


def _cmd_demo(args) -> None:
    from .demo import run_demo

    run_demo(out=args.out, device=args.device)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="warpavatar", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("demo", help="build the default head and hand, pose a hand-on-cheek scene, write meshes and a picture")
    p.add_argument("--out", default="runs/demo", help="output folder (default: runs/demo)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch/Warp device")
    p.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except (UserError, FileNotFoundError, KeyboardInterrupt) as exc:
        msg = "interrupted" if isinstance(exc, KeyboardInterrupt) else str(exc)
        print(f"warpavatar {args.command}: error: {msg}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
