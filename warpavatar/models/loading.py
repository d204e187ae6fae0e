"""Choose a model by kind: a user-supplied FLAME / MANO file, or the procedural default."""

from __future__ import annotations

import pathlib

from ..errors import UserError
from .base import ParametricModel

__all__ = ["load_model"]


def load_model(kind: str, *, path: str | None = None, landmarks: str | None = None, side: str = "right") -> ParametricModel:
    """``kind`` "head" or "hand"; ``path`` a FLAME / MANO pickle, or None for the procedural model."""
    if kind not in ("head", "hand"):
        raise UserError(f"model kind: expected 'head' or 'hand', got {kind!r}")
    if path is not None and not pathlib.Path(path).is_file():
        raise UserError(f"{path}: no such file")
    if landmarks is not None and kind != "head":
        raise UserError("--landmarks applies to a head model only")
    if kind == "head":
        if path is None:
            from .procedural_head import build_procedural_head

            return build_procedural_head()
        from .flame import load_flame

        return load_flame(path, landmark_path=landmarks)
    if path is None:
        from .procedural_hand import build_procedural_hand

        return build_procedural_hand(side=side)
    from .mano import load_mano

    return load_mano(path)
