"""Importers from other pipelines' data layouts into a :class:`~warpavatar.data.sequence.Sequence`.

IMavatar / HandHeadAvatar layout (one capture folder)::

    DIR/flame_params.json   {"frames": [...], "intrinsics": [fx, fy, cx, cy], "shape_params": [100]}
    DIR/image/<n>.png       RGB frames, named by each frame's "file_path" ("./image/1" → image/1.png)
    DIR/mask/<n>.png        foreground (head) masks, same names (HandHeadAvatar: mask/%07d.png)
    DIR/hand_mask/...       optional hand masks (HandHeadAvatar: hand_mask/%07d.png of index − 1)

Conventions, as in those projects' data loaders (zhengyuf/IMavatar ``code/datasets/real_dataset.py``,
haonanhe/HandHeadAvatar ``code/datasets/real_dataset.py``) and the IMavatar author's notes:

* ``intrinsics``: if the 4th value is > 1 they are pixels of a 512 x 512 image (an old format),
  scaled by size/512; otherwise they are normalised by the image size (fx, cx × width; fy, cy ×
  height). ``fx`` is stored negated (the camera looks along −z); we take |fx|.
* ``world_mat``: world-to-camera [R | t] (3 x 4 or 4 x 4) of a camera with x right, y up and
  z backward (OpenGL-like). OpenCV's camera is that one turned about x: R_cv = F R, t_cv = F t with
  F = diag(1, −1, −1).
* The FLAME head is scaled by 4 in those worlds, so translations are divided by ``world_scale``
  (default 4) to get metres.

Per-frame "expression" [50] and "pose" [15] (and HandHeadAvatar's "head_transl" [3],
"global_orient" [3], "hand_pose" [45], "betas", "hand_transl" [3] when present) become the
sequence's *estimate*; there is no ground truth.
"""

from __future__ import annotations

import pathlib

import numpy as np

from ..camera import PinholeCamera
from ..errors import UserError
from ..fileio import read_json
from .sequence import Sequence

__all__ = ["import_imavatar"]

_FLIP = np.diag([1.0, -1.0, -1.0])


def _read_image(path: pathlib.Path, *, grey: bool, what: str) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), (cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise UserError(f"{path}: missing or unreadable {what}")
    return img if grey else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _frame_index(file_path: str) -> int | None:
    stem = pathlib.PurePosixPath(file_path).name
    return int(stem) if stem.isdigit() else None


def _find_mask(root: pathlib.Path, folder: str, image_rel: pathlib.PurePosixPath, index: int | None, offsets) -> pathlib.Path | None:
    """The mask of an image: same name under ``folder``, else ``%07d.png`` of index + offset."""
    same = root / folder / (image_rel.name + ".png")
    if same.is_file():
        return same
    if index is not None:
        for off in offsets:
            p = root / folder / f"{index + off:07d}.png"
            if p.is_file():
                return p
    return None


def import_imavatar(path, *, json_name: str = "flame_params.json", world_scale: float = 4.0) -> Sequence:
    """Read an IMavatar / HandHeadAvatar capture folder (see the module docstring).

    Args:
        path: the folder holding ``json_name``, ``image/`` and ``mask/``.
        json_name: the parameter file's name.
        world_scale: world units per metre (IMavatar scales FLAME by 4).

    Returns:
        a :class:`Sequence` with images, face masks (the foreground masks), hand masks when present,
        cameras, and the per-frame FLAME (and MANO) parameters as ``estimate``; ``ground_truth`` None.
    """
    root = pathlib.Path(path)
    jpath = root / json_name
    data = read_json(jpath, missing=f"an IMavatar folder holds {json_name}")
    for key in ("frames", "intrinsics", "shape_params"):
        if key not in data:
            raise UserError(f"{jpath}: missing field {key!r}")
    frames = data["frames"]
    if not isinstance(frames, list) or not frames:
        raise UserError(f"{jpath}: frames: expected a non-empty list")
    intr = np.asarray(data["intrinsics"], dtype=np.float64).reshape(-1)
    if intr.shape != (4,):
        raise UserError(f"{jpath}: intrinsics: expected [fx, fy, cx, cy], got {len(intr)} values")
    shape = np.asarray(data["shape_params"], dtype=np.float64).reshape(-1)

    images, face_masks, hand_masks, cameras, names = [], [], [], [], []
    expr, pose, head_t = [], [], []
    hand = {"rotation": [], "pose": [], "translation": [], "shape": []}
    size = None
    for i, fr in enumerate(frames):
        where = f"{jpath}: frames[{i}]"
        for key in ("file_path", "world_mat", "expression", "pose"):
            if key not in fr:
                raise UserError(f"{where}: missing field {key!r}")
        file_path = str(fr["file_path"])
        rel = pathlib.PurePosixPath(file_path[2:] if file_path.startswith("./") else file_path)
        img_path = root / (str(rel) + ".png")
        img = _read_image(img_path, grey=False, what="image")
        if size is None:
            size = img.shape[:2]
        elif img.shape[:2] != size:
            raise UserError(f"{img_path}: expected a {size[1]}x{size[0]} image like the first frame, got {img.shape[1]}x{img.shape[0]}")
        index = _frame_index(str(rel))
        mask_path = _find_mask(root, "mask", rel, index, (0,))
        if mask_path is None:
            raise UserError(f"{root / 'mask' / (rel.name + '.png')}: missing mask of frame {i}")
        mask = _read_image(mask_path, grey=True, what="mask")
        if mask.shape != size:
            raise UserError(f"{mask_path}: expected a {size[1]}x{size[0]} mask, got {mask.shape[1]}x{mask.shape[0]}")
        hpath = _find_mask(root, "hand_mask", rel, index, (-1,)) if (root / "hand_mask").is_dir() else None
        if (root / "hand_mask").is_dir() and hpath is None:
            raise UserError(f"{root / 'hand_mask'}: no hand mask for frame {i} ({rel.name})")
        if hpath is not None:
            hm = _read_image(hpath, grey=True, what="hand mask")
            if hm.shape != size:
                raise UserError(f"{hpath}: expected a {size[1]}x{size[0]} hand mask, got {hm.shape[1]}x{hm.shape[0]}")
            hand_masks.append(hm > 127)
        H, W = size
        wm = np.asarray(fr["world_mat"], dtype=np.float64)
        if wm.shape not in ((3, 4), (4, 4)):
            raise UserError(f"{where}.world_mat: expected a 3x4 or 4x4 matrix, got shape {list(wm.shape)}")
        if intr[3] > 1.0:  # pixels of a 512 x 512 image
            fx, fy, cx, cy = intr[0] * W / 512, intr[1] * H / 512, intr[2] * W / 512, intr[3] * H / 512
        else:
            fx, fy, cx, cy = intr[0] * W, intr[1] * H, intr[2] * W, intr[3] * H
        R = _FLIP @ wm[:3, :3]
        t = _FLIP @ wm[:3, 3] / float(world_scale)
        # IMavatar projects u = cx + fx·x/z, v = cy + fy·y/z in its own camera frame; with
        # (x, y, z)_cv = F (x, y, z) that is fx_cv = −fx, fy_cv = fy
        cameras.append(PinholeCamera(fx=-fx, fy=fy, cx=cx, cy=cy, width=W, height=H, R=R, t=t))
        e = np.asarray(fr["expression"], dtype=np.float64).reshape(-1)
        p = np.asarray(fr["pose"], dtype=np.float64).reshape(-1)
        if p.shape != (15,):
            raise UserError(f"{where}.pose: expected 15 values (FLAME: 5 joints x axis-angle), got {len(p)}")
        if expr and len(e) != len(expr[0]):
            raise UserError(f"{where}.expression: expected {len(expr[0])} values like frame 0, got {len(e)}")
        expr.append(e)
        pose.append(p)
        head_t.append(np.asarray(fr.get("head_transl", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(3) / float(world_scale))
        if "global_orient" in fr:
            hand["rotation"].append(np.asarray(fr["global_orient"], dtype=np.float64).reshape(3))
            hand["pose"].append(np.asarray(fr["hand_pose"], dtype=np.float64).reshape(45))
            hand["translation"].append(np.asarray(fr.get("hand_transl", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(3) / float(world_scale))
            hand["shape"].append(np.asarray(fr.get("betas", []), dtype=np.float64).reshape(-1))
        images.append(img)
        face_masks.append(mask > 127)
        names.append(f"{i:05d}")
    if hand_masks and len(hand_masks) != len(images):
        raise UserError(f"{root / 'hand_mask'}: hand masks for {len(hand_masks)} of {len(images)} frames")
    estimate = {"face": {"shape": shape, "expression": np.stack(expr), "pose": np.stack(pose), "translation": np.stack(head_t)}}
    if hand["rotation"]:
        if len(hand["rotation"]) != len(images):
            raise UserError(f"{jpath}: MANO parameters (global_orient) in {len(hand['rotation'])} of {len(images)} frames")
        estimate["hand"] = {
            "shape": hand["shape"][0],
            "rotation": np.stack(hand["rotation"]),
            "pose": np.stack(hand["pose"]),
            "translation": np.stack(hand["translation"]),
        }
    return Sequence(
        images=np.stack(images).astype(np.uint8),
        face_masks=np.stack(face_masks),
        cameras=cameras,
        frame_names=names,
        hand_masks=np.stack(hand_masks) if hand_masks else None,
        estimate=estimate,
        meta={"name": root.name, "source": "imavatar", "source_path": str(root), "world_scale": float(world_scale),
              "source_files": [str(f["file_path"]) for f in frames]},
    )
