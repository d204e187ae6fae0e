"""Subcommands of the ``warpavatar`` CLI, one module per capability.

Each module exposes ``register(subparsers)``, which adds its subcommands with
``subparsers.add_parser(...)`` and sets ``func`` to a handler taking the parsed args. Modules
import only argparse at the top, so ``warpavatar --help`` stays fast; handlers import the
library lazily. User mistakes raise :class:`warpavatar.errors.UserError`.
"""

# registration order is the order in `warpavatar --help`
COMMAND_MODULES = ["prior", "synth", "preprocess", "track", "avatar", "animate"]


def finite_float(text: str) -> float:
    """argparse type: a finite real number (``nan``, ``inf`` and non-numbers are refused: a NaN
    weight would silently switch its term off)."""
    import argparse
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value
