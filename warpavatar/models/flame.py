"""FLAME head model from the user's licensed files, as a :class:`ParametricModel` (kind "head").

Files (from flame.is.tue.mpg.de; users bring them):

* ``generic_model.pkl`` (FLAME 2020 / 2023): ``v_template`` [V, 3], ``f`` [F, 3],
  ``shapedirs`` [V, 3, 400] (300 identity components, then 100 expression components),
  ``posedirs`` [V, 3, 36], ``J_regressor`` [5, V] (scipy sparse), ``kintree_table`` [2, 5],
  ``weights`` [V, 5]. The official files have V = 5023 and F = 9976; any V is accepted as long as
  every array agrees with ``v_template`` (the tests use small synthetic files).
* landmarks, optional: DECA's ``landmark_embedding.npy`` (a pickled dict; its
  ``full_lmk_faces_idx`` [1, 68] and ``full_lmk_bary_coords`` [1, 68, 3] give 68 landmarks) or
  FLAME's ``flame_static_embedding.pkl`` (``lmk_face_idx`` [51], ``lmk_b_coords`` [51, 3]: 51
  landmarks). Without one the model has 0 landmarks: ``landmarks()`` returns [B, 0, 3].
* regions, optional: ``FLAME_masks.pkl``, a dict of vertex-id arrays, renamed by
  :data:`MASK_REGION_NAMES`; cheeks, chin and jaw are then derived by
  :func:`derive_face_regions`.

Every file is read with :mod:`warpavatar.models.pickle_io` (no chumpy, no scipy, nothing in the
file is executed); every problem raises :class:`UserError` naming the file and the key.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from ..errors import UserError
from .base import ParametricModel
from .pickle_io import AtLeast, ModelFile, load_model_pickle, load_npy, load_pickle

__all__ = [
    "FLAME_JOINT_NAMES",
    "FLAME_SHAPE_COMPONENTS",
    "MASK_REGION_NAMES",
    "CONTACT_REGIONS",
    "load_flame",
    "load_flame_landmarks",
    "load_flame_masks",
    "derive_face_regions",
]

FLAME_JOINT_NAMES = ["global", "neck", "jaw", "left_eye", "right_eye"]
FLAME_SHAPE_COMPONENTS = 300  # shapedirs[..., :300] is identity, shapedirs[..., 300:] expression
CONTACT_REGIONS = ["cheeks", "chin", "nose"]  # contact-prone areas (paper: cheeks, chin, nose)

# FLAME_masks.pkl key -> our region name; keys not listed keep their own name
MASK_REGION_NAMES = {
    "face": "face",
    "forehead": "forehead",
    "nose": "nose",
    "lips": "lips",
    "scalp": "scalp",
    "neck": "neck",
    "boundary": "boundary",
    "left_ear": "ear_left",
    "right_ear": "ear_right",
    "left_eye_region": "eye_left",
    "right_eye_region": "eye_right",
    "eye_region": "eyes",
    "left_eyeball": "eyeball_left",
    "right_eyeball": "eyeball_right",
}

_J = len(FLAME_JOINT_NAMES)


def load_flame(
    model_path: str | os.PathLike,
    *,
    landmark_path: str | os.PathLike | None = None,
    masks_path: str | os.PathLike | None = None,
    n_shape: int = 300,
    n_expr: int = 100,
) -> ParametricModel:
    """Build the FLAME head model from ``generic_model.pkl`` (and optional landmark / mask files).

    Args:
        model_path: the FLAME model pickle.
        landmark_path: ``landmark_embedding.npy`` (68 landmarks) or ``flame_static_embedding.pkl``
            (51 landmarks); None gives a model with 0 landmarks (empty landmark tensors).
        masks_path: ``FLAME_masks.pkl``; None gives a model without regions.
        n_shape: identity components kept (the first ``n_shape`` of FLAME's 300).
        n_expr: expression components kept (the first ``n_expr`` after the 300 identity ones).

    Returns:
        a :class:`ParametricModel` with kind "head", 5 joints (:data:`FLAME_JOINT_NAMES`),
        posedirs in the smplx layout [36, V·3], no joint limits; attributes ``source_path`` and
        ``contact_regions`` (those of :data:`CONTACT_REGIONS` that exist, else []).
    """
    if not 0 <= n_shape <= FLAME_SHAPE_COMPONENTS:
        raise UserError(f"n_shape: FLAME has {FLAME_SHAPE_COMPONENTS} shape components, got {n_shape}")
    if n_expr < 0:
        raise UserError(f"n_expr: expected >= 0, got {n_expr}")
    mf = ModelFile(model_path, load_model_pickle(model_path), what="FLAME model")
    v_template = mf.array("v_template", (None, 3))
    V = v_template.shape[0]
    faces = mf.faces("f", V)
    if n_expr > 0:
        need = AtLeast(FLAME_SHAPE_COMPONENTS + n_expr, f">= {FLAME_SHAPE_COMPONENTS}+{n_expr}")
    else:
        need = AtLeast(n_shape, f">= {n_shape}")
    shapedirs = mf.array(
        "shapedirs", (V, 3, need),
        hint=f"{FLAME_SHAPE_COMPONENTS} shape then the expression components; n_shape={n_shape}, n_expr={n_expr}",
    )
    posedirs = mf.array("posedirs", (V, 3, (_J - 1) * 9))
    j_regressor = mf.regressor("J_regressor", _J, V)
    parents = mf.kintree_parents("kintree_table", _J)
    weights = mf.skin_weights("weights", V, _J)

    if landmark_path is not None:
        lmk_faces, lmk_bary = load_flame_landmarks(landmark_path, face_count=faces.shape[0])
    else:
        lmk_faces, lmk_bary = np.zeros(0, np.int64), np.zeros((0, 3))
    regions: dict[str, np.ndarray] = {}
    if masks_path is not None:
        regions = load_flame_masks(masks_path, vertex_count=V)
        regions.update({k: v for k, v in derive_face_regions(v_template, regions).items() if k not in regions})

    t = torch.from_numpy
    model = ParametricModel(
        name="flame",
        kind="head",
        v_template=t(v_template),
        faces=t(faces),
        parents=t(parents),
        j_regressor=t(j_regressor),
        shapedirs=t(np.ascontiguousarray(shapedirs[:, :, :n_shape])),
        exprdirs=t(np.ascontiguousarray(shapedirs[:, :, FLAME_SHAPE_COMPONENTS : FLAME_SHAPE_COMPONENTS + n_expr])),
        # [V, 3, P] -> [P, V*3]: row p holds the displacement field of pose feature p
        posedirs=t(np.ascontiguousarray(posedirs.reshape(V * 3, -1).T)),
        lbs_weights=t(weights),
        landmark_faces=t(lmk_faces),
        landmark_bary=t(lmk_bary),
        joint_names=FLAME_JOINT_NAMES,
        regions={k: t(v) for k, v in regions.items()},
    )
    model.source_path = str(model_path)
    model.contact_regions = [r for r in CONTACT_REGIONS if r in model.regions]
    return model


def load_flame_landmarks(path: str | os.PathLike, *, face_count: int) -> tuple[np.ndarray, np.ndarray]:
    """Landmark triangles [L] (int64) and barycentric coordinates [L, 3] from a landmark file.

    Accepts DECA's ``landmark_embedding.npy`` (68 landmarks from ``full_lmk_faces_idx`` /
    ``full_lmk_bary_coords``) and FLAME's ``flame_static_embedding.pkl`` (51 landmarks from
    ``lmk_face_idx`` / ``lmk_b_coords``). Triangles must index the model's ``face_count`` faces.
    """
    source = str(path)
    if Path(path).suffix.lower() == ".npy":
        arr = load_npy(path, what="landmark file")
        data = arr.item() if isinstance(arr, np.ndarray) and arr.dtype == object and arr.ndim == 0 else arr
    else:
        data = load_pickle(path, what="landmark file")
    if not isinstance(data, dict):
        raise UserError(f"{source}: expected a dict of landmark arrays, got {type(data).__name__}")
    mf = ModelFile(path, {str(k): v for k, v in data.items()}, what="FLAME landmark embedding")
    if mf.has("full_lmk_faces_idx"):
        face_key, bary_key = "full_lmk_faces_idx", "full_lmk_bary_coords"
    elif mf.has("lmk_face_idx"):
        face_key, bary_key = "lmk_face_idx", "lmk_b_coords"
    else:
        raise UserError(
            f"{source}: no landmark embedding found: expected keys 'full_lmk_faces_idx' and "
            f"'full_lmk_bary_coords' (DECA) or 'lmk_face_idx' and 'lmk_b_coords' (FLAME); found {sorted(mf.data)}"
        )
    raw = mf.data[face_key]
    # DECA stores a leading batch axis of 1: [1, L] and [1, L, 3]
    lead = np.ndim(raw) == 2
    lmk_faces = mf.array(face_key, (1, None) if lead else (None,), integer=True).reshape(-1)
    L = lmk_faces.shape[0]
    lmk_bary = mf.array(bary_key, (1, L, 3) if lead else (L, 3)).reshape(L, 3)
    if L and (lmk_faces.min() < 0 or lmk_faces.max() >= face_count):
        raise mf.error(face_key, f"indexes triangles {int(lmk_faces.min())}..{int(lmk_faces.max())}, but the "
                       f"model has {face_count} triangles")
    if L and np.abs(lmk_bary.sum(1) - 1.0).max() > 1e-3:
        raise mf.error(bary_key, "rows must sum to 1 (barycentric coordinates)")
    return lmk_faces, lmk_bary


def load_flame_masks(path: str | os.PathLike, *, vertex_count: int) -> dict[str, np.ndarray]:
    """Vertex-id regions from ``FLAME_masks.pkl``, renamed by :data:`MASK_REGION_NAMES` (other keys
    keep their names). Each value must be a 1-D array of ids in [0, vertex_count)."""
    data = load_pickle(path, what="mask file")
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a dict of vertex-id arrays, got {type(data).__name__}")
    mf = ModelFile(path, {str(k): v for k, v in data.items()}, what="FLAME mask")
    regions = {}
    for key in sorted(mf.data):
        ids = mf.array(key, (None,), integer=True)
        if ids.size and (ids.min() < 0 or ids.max() >= vertex_count):
            raise mf.error(key, f"holds vertex ids {int(ids.min())}..{int(ids.max())}, but the model has "
                           f"{vertex_count} vertices")
        regions[MASK_REGION_NAMES.get(key, key)] = np.unique(ids)
    return regions


def derive_face_regions(vertices: np.ndarray, regions: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Cheeks, chin and jaw from the template's face region, by position.

    FLAME's frame: y up, z out of the face, x across (the subject's left is the side of
    ``ear_left`` / ``eye_left`` when those exist, else +x). Needs the regions face, nose and lips.
    With cx the mean x of the nose, w_nose and w_lips the largest |x − cx| over the nose and the
    lips, y_low the lowest y of the lips and y_high the lowest y of the eye regions (else the
    highest y of the nose), the candidates are the face vertices outside nose, lips, eye regions,
    eyeballs and forehead, and

    * cheek_left / cheek_right: candidates with y_low ≤ y ≤ y_high, farther than w_nose from the
      midline on that side; cheeks: both;
    * chin: candidates below y_low within w_lips of the midline;
    * jaw: candidates below y_low farther than w_lips from the midline.

    Args:
        vertices: template vertices [V, 3] (m).
        regions: {name: vertex ids}. Returns {} when face, nose or lips is missing.
    """
    if not all(k in regions and len(regions[k]) for k in ("face", "nose", "lips")):
        return {}
    v = np.asarray(vertices, dtype=np.float64)
    x, y = v[:, 0], v[:, 1]
    ids = {k: np.asarray(r, dtype=np.int64) for k, r in regions.items()}
    cx = x[ids["nose"]].mean()
    left = 1.0
    for a, b in (("ear_left", "ear_right"), ("eye_left", "eye_right")):
        if len(ids.get(a, ())) and len(ids.get(b, ())):
            left = 1.0 if x[ids[a]].mean() >= x[ids[b]].mean() else -1.0
            break
    w_nose = np.abs(x[ids["nose"]] - cx).max()
    w_lips = np.abs(x[ids["lips"]] - cx).max()
    y_low = y[ids["lips"]].min()
    eyes = [ids[k] for k in ("eye_left", "eye_right") if len(ids.get(k, ()))]
    y_high = y[np.concatenate(eyes)].min() if eyes else y[ids["nose"]].max()
    excluded = [ids[k] for k in ("nose", "lips", "eye_left", "eye_right", "eyes", "eyeball_left",
                                 "eyeball_right", "forehead") if k in ids]
    cand = np.setdiff1d(ids["face"], np.concatenate(excluded))
    side = left * (x[cand] - cx)  # > 0 on the subject's left
    band = (y[cand] >= y_low) & (y[cand] <= y_high)
    below = y[cand] < y_low
    out = {
        "cheek_left": cand[band & (side > w_nose)],
        "cheek_right": cand[band & (side < -w_nose)],
        "chin": cand[below & (np.abs(side) <= w_lips)],
        "jaw": cand[below & (np.abs(side) > w_lips)],
    }
    out["cheeks"] = np.union1d(out["cheek_left"], out["cheek_right"])
    return out
