"""Choose a model by kind: a user-supplied FLAME / MANO file, or the procedural default; and the
record that tells every later step which models a sequence's parameters belong to.

A sequence made by ``warpavatar preprocess --flame FILE`` (or ``--mano FILE``) keeps its models in
``meta["parametric_models"]`` (:func:`model_record`): the files' absolute paths and SHA-256, so
that the tracker, the fit, export and eval pose the same head and hand, and refuse, in one line,
a file that has gone or changed. Sequences without the record use the procedural models.
"""

from __future__ import annotations

import pathlib

from ..errors import UserError
from ..fileio import file_sha256
from .base import ParametricModel

__all__ = ["load_model", "model_record", "load_models", "MODELS_META_KEY", "FLAME_SHAPE_KEPT", "FLAME_EXPRESSION_KEPT",
           "REQUIRED_HEAD_REGIONS"]

MODELS_META_KEY = "parametric_models"
# FLAME's identity / expression components the chain keeps (of 300 / 100): as IMavatar and the
# DECA-based trackers do; the rest add unknowns a monocular video does not constrain
FLAME_SHAPE_KEPT = 100
FLAME_EXPRESSION_KEPT = 50
# the head regions the tracker's contact term and eval's face region read (tracking.tracker,
# avatar.evaluate): a FLAME model gets them from FLAME_masks.pkl (models.flame.derive_face_regions)
REQUIRED_HEAD_REGIONS = ("face", "cheeks", "chin", "nose", "jaw", "lips")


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


def _file_entry(path, option: str) -> dict:
    f = pathlib.Path(path)
    if not f.is_file():
        raise UserError(f"{option}: {f}: no such file")
    return {"file": str(f.resolve()), "sha256": file_sha256(f)}


def model_record(*, flame=None, flame_landmarks=None, flame_masks=None, mano=None) -> dict:
    """The ``meta["parametric_models"]`` record of a sequence fitted with these files (None: the
    procedural model). FLAME needs its 68-point landmark embedding (DECA's
    ``landmark_embedding.npy``) and ``FLAME_masks.pkl`` (the tracker and eval read its regions);
    the files are loaded once here, so that a bad one is refused before any frame is read."""
    if flame is None and (flame_landmarks is not None or flame_masks is not None):
        raise UserError("--flame-landmarks / --flame-masks: only with --flame FILE")
    head: dict = {"kind": "procedural"}
    if flame is not None:
        if flame_landmarks is None:
            raise UserError("--flame: also pass --flame-landmarks FILE (DECA's landmark_embedding.npy, 68 landmarks)")
        if flame_masks is None:
            raise UserError("--flame: also pass --flame-masks FILE (FLAME_masks.pkl: the tracker and eval use the face regions)")
        head = {"kind": "flame", **_file_entry(flame, "--flame"), "landmarks": _file_entry(flame_landmarks, "--flame-landmarks"),
                "masks": _file_entry(flame_masks, "--flame-masks"), "shape_components": FLAME_SHAPE_KEPT,
                "expression_components": FLAME_EXPRESSION_KEPT}
    hand: dict = {"kind": "procedural"}
    if mano is not None:
        hand = {"kind": "mano", **_file_entry(mano, "--mano")}
    record = {"head": head, "hand": hand}
    _load_head(head, "--flame")
    if mano is not None:
        hand["side"] = _load_hand(hand, None, "--mano").side
    return record


def _checked_file(entry: dict, where: str) -> str:
    """The file of a record entry, refused in one line when it is gone or its bytes changed."""
    if not isinstance(entry, dict) or not isinstance(entry.get("file"), str):
        raise UserError(f"{where}: expected {{'file': PATH, 'sha256': HEX}}, got {entry!r}")
    f = pathlib.Path(entry["file"])
    if not f.is_file():
        raise UserError(f"{where}: {f} is not there (the sequence was made with it; put it back, or preprocess again)")
    if entry.get("sha256") is not None and file_sha256(f) != entry["sha256"]:
        raise UserError(f"{where}: {f} is not the file the sequence was made with (its SHA-256 differs; preprocess again)")
    return str(f)


def _load_head(entry: dict, where: str) -> ParametricModel:
    kind = entry.get("kind") if isinstance(entry, dict) else None
    if kind == "procedural":
        from .procedural_head import build_procedural_head

        return build_procedural_head()
    if kind != "flame":
        raise UserError(f"{where}: head model kind: expected 'procedural' or 'flame', got {kind!r}")
    from .flame import load_flame

    path = _checked_file(entry, where)
    landmarks = _checked_file(entry.get("landmarks"), f"{where} landmarks")
    masks = _checked_file(entry.get("masks"), f"{where} masks")
    head = load_flame(path, landmark_path=landmarks, masks_path=masks, n_shape=int(entry.get("shape_components", FLAME_SHAPE_KEPT)),
                      n_expr=int(entry.get("expression_components", FLAME_EXPRESSION_KEPT)))
    if head.landmark_faces.shape[0] != 68:
        raise UserError(f"{landmarks}: {head.landmark_faces.shape[0]} landmarks; the front end and the tracker need the 68 "
                        "of DECA's landmark_embedding.npy (iBUG-68 order)")
    missing = [r for r in REQUIRED_HEAD_REGIONS if r not in head.regions]
    if missing:
        raise UserError(f"{masks}: no region(s) {', '.join(missing)} (from FLAME_masks.pkl and the regions derived from it); "
                        f"found {', '.join(sorted(head.regions)) or 'none'}")
    return head


def _load_hand(entry: dict, hand_side: str | None, where: str) -> ParametricModel:
    kind = entry.get("kind") if isinstance(entry, dict) else None
    if kind == "procedural":
        from .procedural_hand import build_procedural_hand

        return build_procedural_hand(side=hand_side or "right")
    if kind != "mano":
        raise UserError(f"{where}: hand model kind: expected 'procedural' or 'mano', got {kind!r}")
    from .mano import load_mano

    hand = load_mano(_checked_file(entry, where))
    if hand_side is not None and hand.side is not None and hand.side != hand_side:
        raise UserError(f"{where}: {entry['file']} is the {hand.side} hand's model, but the sequence shows a {hand_side} hand "
                        f"(pass MANO_{hand_side.upper()}.pkl)")
    return hand


def load_models(record: dict | None, *, hand_side: str = "right", face_layout: str | None = None):
    """(head, hand) of a ``meta["parametric_models"]`` record (None: the procedural models). The
    procedural head's landmarks are embedded as the detector named by ``face_layout`` places them
    (:func:`~warpavatar.models.landmark_embedding.for_face_landmarks`); a FLAME head keeps the
    user's embedding."""
    from .landmark_embedding import for_face_landmarks

    where = f"meta.{MODELS_META_KEY}"
    if record is None:
        record = {"head": {"kind": "procedural"}, "hand": {"kind": "procedural"}}
    if not isinstance(record, dict):
        raise UserError(f"{where}: expected a dict with 'head' and 'hand', got {type(record).__name__}")
    head = _load_head(record.get("head", {"kind": "procedural"}), f"{where}.head")
    hand = _load_hand(record.get("hand", {"kind": "procedural"}), hand_side, f"{where}.hand")
    return for_face_landmarks(head, face_layout), hand
