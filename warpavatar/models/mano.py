"""MANO hand model from the user's licensed ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl`` (kind "hand").

The file (mano.is.tue.mpg.de; users bring it) holds ``v_template`` [V, 3], ``f`` [F, 3],
``shapedirs`` [V, 3, 10] (a chumpy array), ``posedirs`` [V, 3, 135], ``J_regressor`` [16, V]
(scipy sparse), ``kintree_table`` [2, 16], ``weights`` [V, 16], ``hands_components`` [45, 45]
and ``hands_mean`` [45]. The official files have V = 778, F = 1538; any V is accepted when all
arrays agree with ``v_template`` (then pass the fingertip vertex ids yourself).

The model's landmarks are the 21 hand keypoints in OpenPose order (wrist; thumb, index, middle,
ring, pinky from base to tip), assembled by :func:`hand_keypoints` from the 16 joints and 5
fingertip vertices.

Known gap: some releases of ``MANO_LEFT.pkl`` have the x column of ``shapedirs`` flipped; the
usual fix compares against the right hand's file, so it is not applied here.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..errors import UserError
from .base import ParametricModel
from .pickle_io import AtLeast, ModelFile, load_model_pickle

__all__ = [
    "MANO_JOINT_NAMES",
    "MANO_FINGERTIP_VERTICES",
    "OPENPOSE_FROM_MANO",
    "MANOModel",
    "hand_keypoints",
    "load_mano",
]

MANO_JOINT_NAMES = [
    "wrist",
    "index1", "index2", "index3",
    "middle1", "middle2", "middle3",
    "pinky1", "pinky2", "pinky3",
    "ring1", "ring2", "ring3",
    "thumb1", "thumb2", "thumb3",
]  # fmt: skip
# fingertip vertex ids of the official 778-vertex MANO mesh: thumb, index, middle, ring, pinky
MANO_FINGERTIP_VERTICES = [745, 317, 444, 556, 673]
# OpenPose keypoint k = row k of cat(16 MANO joints, 5 fingertips (thumb, index, middle, ring, pinky))
OPENPOSE_FROM_MANO = [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20]

_J = len(MANO_JOINT_NAMES)
_MANO_VERTEX_COUNT = 778


def hand_keypoints(joints: torch.Tensor, vertices: torch.Tensor, fingertip_vertices) -> torch.Tensor:
    """The 21 OpenPose hand keypoints from MANO-ordered joints and fingertip vertices.

    Args:
        joints: posed joints [B, 16, 3] (m), MANO order (:data:`MANO_JOINT_NAMES`).
        vertices: posed vertices [B, V, 3] (m).
        fingertip_vertices: [5] vertex ids of the thumb, index, middle, ring and pinky tips.

    Returns:
        keypoints [B, 21, 3] (m): wrist, then per finger (thumb, index, middle, ring, pinky)
        its three joints from the base and its tip.
    """
    if joints.ndim != 3 or joints.shape[1:] != (16, 3):
        raise ValueError(f"joints: expected shape [B, 16, 3], got {list(joints.shape)}")
    if vertices.ndim != 3 or vertices.shape[0] != joints.shape[0] or vertices.shape[2] != 3:
        raise ValueError(f"vertices: expected shape [{joints.shape[0]}, V, 3], got {list(vertices.shape)}")
    tips = torch.as_tensor(fingertip_vertices, dtype=torch.long, device=vertices.device).reshape(-1)
    if tips.shape[0] != 5:
        raise ValueError(f"fingertip_vertices: expected 5 ids, got {tips.shape[0]}")
    order = torch.as_tensor(OPENPOSE_FROM_MANO, dtype=torch.long, device=joints.device)
    return torch.cat([joints, vertices[:, tips]], dim=1)[:, order]


class MANOModel(ParametricModel):
    """A :class:`ParametricModel` whose landmarks are the 21 OpenPose hand keypoints.

    Attributes besides the base ones:
        fingertip_vertices [5] long: thumb, index, middle, ring, pinky tip vertex ids.
        pose_mean [45]: mean articulation (radians). With ``flat_hand_mean=True`` it is zero;
            otherwise it is the file's ``hands_mean``, and the caller adds it to the 45-D
            articulation (``pose[:, 3:]``) before calling the model; the model does not.
        pose_components [K, 45]: the file's ``hands_components`` (PCA basis of the articulation).
        side: "right", "left" or None (from the file name).
    """

    def __init__(self, *, fingertip_vertices, pose_mean, pose_components, side=None, **kwargs):
        super().__init__(**kwargs)
        self.register_buffer("fingertip_vertices", torch.as_tensor(fingertip_vertices, dtype=torch.long))
        self.register_buffer("pose_mean", torch.as_tensor(pose_mean, dtype=torch.float32))
        self.register_buffer("pose_components", torch.as_tensor(pose_components, dtype=torch.float32))
        self.side = side

    def landmarks(self, vertices: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
        return hand_keypoints(joints, vertices, self.fingertip_vertices)


def load_mano(
    model_path: str | os.PathLike,
    *,
    flat_hand_mean: bool = True,
    fingertip_vertices: Sequence[int] | None = None,
) -> MANOModel:
    """Build the MANO hand model from ``MANO_RIGHT.pkl`` or ``MANO_LEFT.pkl``.

    Args:
        model_path: the MANO model pickle.
        flat_hand_mean: True: a zero articulation is the flat hand (``pose_mean`` is zero).
            False: ``pose_mean`` is the file's ``hands_mean`` [45], for the caller to add.
        fingertip_vertices: 5 tip vertex ids (thumb, index, middle, ring, pinky); by default
            :data:`MANO_FINGERTIP_VERTICES`, which needs the official 778-vertex mesh.

    Returns:
        a :class:`MANOModel` (kind "hand", 16 joints, 10 or so shape components, no expression,
        posedirs in the smplx layout [135, V·3], 21 keypoint landmarks).
    """
    mf = ModelFile(model_path, load_model_pickle(model_path), what="MANO model")
    v_template = mf.array("v_template", (None, 3))
    V = v_template.shape[0]
    faces = mf.faces("f", V)
    shapedirs = mf.array("shapedirs", (V, 3, AtLeast(1)))
    posedirs = mf.array("posedirs", (V, 3, (_J - 1) * 9))
    j_regressor = mf.regressor("J_regressor", _J, V)
    parents = mf.kintree_parents("kintree_table", _J)
    weights = mf.skin_weights("weights", V, _J)
    n_art = (_J - 1) * 3
    components = mf.array("hands_components", (AtLeast(1, "<= 45"), n_art))
    if components.shape[0] > n_art:
        raise mf.error("hands_components", f"has shape {components.shape}, expected (<= {n_art}, {n_art})")
    hands_mean = mf.array("hands_mean", (n_art,))

    if fingertip_vertices is None:
        if V != _MANO_VERTEX_COUNT:
            raise UserError(
                f"{model_path}: the mesh has {V} vertices, not MANO's {_MANO_VERTEX_COUNT}; pass "
                "fingertip_vertices (thumb, index, middle, ring, pinky tip ids)"
            )
        fingertip_vertices = MANO_FINGERTIP_VERTICES
    tips = np.asarray(fingertip_vertices, dtype=np.int64).reshape(-1)
    if tips.shape[0] != 5 or tips.min() < 0 or tips.max() >= V:
        raise UserError(f"fingertip_vertices: expected 5 vertex ids in [0, {V}), got {tips.tolist()}")

    stem = Path(model_path).stem.lower()
    side = "left" if "left" in stem else ("right" if "right" in stem else None)
    t = torch.from_numpy
    model = MANOModel(
        name=f"mano_{side}" if side else "mano",
        kind="hand",
        v_template=t(v_template),
        faces=t(faces),
        parents=t(parents),
        j_regressor=t(j_regressor),
        shapedirs=t(shapedirs),
        exprdirs=torch.zeros(V, 3, 0),
        # [V, 3, P] -> [P, V*3]: row p holds the displacement field of pose feature p
        posedirs=t(np.ascontiguousarray(posedirs.reshape(V * 3, -1).T)),
        lbs_weights=t(weights),
        landmark_faces=torch.zeros(0, dtype=torch.long),
        landmark_bary=torch.zeros(0, 3),
        joint_names=MANO_JOINT_NAMES,
        fingertip_vertices=tips,
        pose_mean=np.zeros(n_art) if flat_hand_mean else hands_mean,
        pose_components=components,
        side=side,
    )
    model.source_path = str(model_path)
    return model
