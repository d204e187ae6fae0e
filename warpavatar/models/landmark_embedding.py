"""Landmark embeddings per detector: where on the head model a detector's landmarks lie.

The procedural head's own iBUG-68 embedding (``landmark_faces`` / ``landmark_bary``) defines the
synthetic sequences' exact landmarks. A detector places its points by what it learned, not by
that definition: MediaPipe's face mesh, mapped to iBUG-68 (:data:`~warpavatar.data.detect.MEDIAPIPE_TO_IBUG68`),
puts the nose bridge's top ~8 mm lower, the outer brow ends ~10 mm higher and the jaw contour on
fixed surface points instead of the silhouette. Fitted with the model's own embedding, such
per-feature offsets turn into head pitch (measured: PnP rotation error 41° median on held-out
synthetic frames with the model's embedding, 5.5° with the detector's, 3.6° on exact points).

So a sequence records the layout of its face landmarks (``meta.landmarks.face``) and the fit to
them uses the embedding of that layout: :func:`for_face_landmarks`. The MediaPipe embedding of the
procedural head is shipped (``warpavatar/assets/procedural_head_mediapipe_ibug68.npz``) and is
rebuilt by ``python -m warpavatar.data.landmark_calibration`` (docs/preprocess.md). Other head
models (FLAME) keep their own embedding: their landmark file is already a detector-facing one.
"""

from __future__ import annotations

import copy
import functools
import json
from importlib import resources

import numpy as np
import torch

from ..errors import UserError

__all__ = ["MEDIAPIPE_LAYOUT", "MEDIAPIPE_EMBEDDING_FILE", "load_embedding", "save_embedding", "for_face_landmarks"]

# meta.landmarks.face of a sequence whose face landmarks are MediaPipe's, mapped to iBUG-68
MEDIAPIPE_LAYOUT = "ibug68 (MediaPipe face landmarker, mapped)"
MEDIAPIPE_EMBEDDING_FILE = "procedural_head_mediapipe_ibug68.npz"


def save_embedding(path, faces: np.ndarray, bary: np.ndarray, info: dict) -> None:
    """Write an embedding (triangle ids [L], barycentrics [L, 3], provenance ``info``) as an npz
    of plain arrays (no pickles), atomically."""
    from ..fileio import atomic_path

    with atomic_path(path) as tmp:
        np.savez(tmp, landmark_faces=np.asarray(faces, dtype=np.int64), landmark_bary=np.asarray(bary, dtype=np.float64),
                 info=np.array(json.dumps(info)))


def load_embedding(path, *, face_count: int, landmark_count: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """(triangle ids [L], barycentrics [L, 3], info) of an embedding file, checked against a model
    with ``face_count`` triangles and ``landmark_count`` landmarks."""
    with np.load(path, allow_pickle=False) as z:
        missing = {"landmark_faces", "landmark_bary", "info"} - set(z.files)
        if missing:
            raise UserError(f"{path}: expected arrays landmark_faces, landmark_bary, info; missing {sorted(missing)}")
        faces, bary, info = z["landmark_faces"].astype(np.int64), z["landmark_bary"].astype(np.float64), json.loads(str(z["info"]))
    if faces.shape != (landmark_count,) or bary.shape != (landmark_count, 3):
        raise UserError(f"{path}: expected landmark_faces [{landmark_count}] and landmark_bary [{landmark_count}, 3], "
                        f"got {list(faces.shape)} and {list(bary.shape)}")
    if faces.min() < 0 or faces.max() >= face_count:
        raise UserError(f"{path}: landmark_faces: expected triangle ids in 0..{face_count - 1}, got {faces.min()}..{faces.max()}")
    if not (np.isfinite(bary).all() and (bary >= -1e-6).all() and np.allclose(bary.sum(1), 1.0, atol=1e-5)):
        raise UserError(f"{path}: landmark_bary: expected barycentric rows (non-negative, summing to 1)")
    return faces, bary, info


@functools.lru_cache(maxsize=1)
def _mediapipe_procedural(face_count: int, landmark_count: int):
    with resources.as_file(resources.files("warpavatar.assets") / MEDIAPIPE_EMBEDDING_FILE) as path:
        return load_embedding(path, face_count=face_count, landmark_count=landmark_count)


def for_face_landmarks(head, layout: str | None):
    """``head``, or a copy whose landmark embedding is that of the detector named by ``layout``
    (a sequence's ``meta["landmarks"]["face"]``). Only the procedural head has a detector
    embedding (MediaPipe's); any other model or layout returns ``head`` itself."""
    if layout != MEDIAPIPE_LAYOUT or getattr(head, "name", None) != "procedural_head":
        return head
    faces, bary, _ = _mediapipe_procedural(int(head.faces.shape[0]), int(head.landmark_faces.shape[0]))
    out = copy.deepcopy(head)
    out.landmark_faces = torch.as_tensor(faces, dtype=torch.long, device=head.landmark_faces.device)
    out.landmark_bary = torch.as_tensor(bary, dtype=head.landmark_bary.dtype, device=head.landmark_bary.device)
    return out
