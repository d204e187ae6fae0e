"""The on-disk sequence format: a folder of frames plus ONE ``sequence.json``.

Layout (every file and field is documented in ``docs/sequence_format.md``)::

    SEQ/
      sequence.json             format, sizes, per-frame cameras / landmarks / estimates / ground truth
      images/00000.png          RGB, H x W
      masks/face/00000.png      face mask (0 / 255), H x W
      masks/hand/00000.png      hand mask (optional)
      depth/00000.npy           metric z-depth [m] float32 [H, W], 0 = background (optional)
      depth_estimate/00000.npy  monocular depth estimate float32 [H, W], unknown scale/shift (optional)
      normals/00000.npy         camera-frame unit normals float32 [H, W, 3], 0 = background (optional)
      meshes/face_00000.ply     ground-truth face mesh (optional, synthetic data)
      meshes/hand_00000.ply     ground-truth hand mesh (optional)
      contact/00000.npy         ground-truth canonical contact displacement float32 [V, 3] m (optional)
      contact_sheet.png         a picture of some frames (not read back)

:func:`save_sequence` writes into a temporary folder beside the target and renames it into place,
so a half-written sequence never appears under the final name. :func:`load_sequence` checks every
file and field and raises :class:`~warpavatar.errors.UserError` naming the file or field and what
was expected.
"""

from __future__ import annotations

import math
import hashlib
import json
import os
import pathlib
import shutil
import tempfile
from dataclasses import dataclass, field

import numpy as np

from ..camera import PinholeCamera
from ..errors import UserError
from ..fileio import read_json, update_digest

__all__ = ["Sequence", "GroundTruth", "load_sequence", "save_sequence", "sequence_fingerprint", "is_sequence_folder", "write_contact_sheet", "FORMAT", "VERSION"]

FORMAT = "warpavatar.sequence"
VERSION = 1
FACE_LANDMARKS = 68  # iBUG-68
HAND_LANDMARKS = 21  # OpenPose hand order (wrist, thumb..pinky base to tip)

# parameter arrays: (name, per-frame?, length or None for "any")
_FACE_PARAMS = {"expression": None, "pose": 15, "translation": 3}
_HAND_PARAMS = {"rotation": 3, "pose": 45, "translation": 3}


@dataclass
class GroundTruth:
    """What a synthetic sequence knows exactly (T frames, V face / Vh hand vertices).

    face: {"shape": [S], "expression": [T, E], "pose": [T, 15] (FLAME axis-angle), "translation": [T, 3] m}.
    hand: {"shape": [Sh], "rotation": [T, 3] (global axis-angle about the wrist), "pose": [T, 45],
        "translation": [T, 3] m}; with ``hand_side``.
    face_vertices [T, V, 3], hand_vertices [T, Vh, 3]: world meshes [m] (the deformed face incl.
        the subject's detail and the contact deformation); face_faces [F, 3], hand_faces [Fh, 3].
    contact [T, V, 3]: canonical (head-frame) contact displacement [m], added before posing.
    landmarks_face_3d [T, 68, 3], landmarks_hand_3d [T, 21, 3]: world [m]; *_2d [T, L, 2] their exact
        projections (pixels, (u, v) with pixel centres at +0.5); visibility_* [T, L] bool.
    depth_estimate_model: the parameters of the emulated monocular depth (see the docs).
    models: {"face": model name, "hand": model name}.
    """

    face: dict
    hand: dict
    hand_side: str
    face_vertices: np.ndarray
    face_faces: np.ndarray
    hand_vertices: np.ndarray
    hand_faces: np.ndarray
    contact: np.ndarray
    landmarks_face_3d: np.ndarray
    landmarks_face_2d: np.ndarray
    visibility_face: np.ndarray
    landmarks_hand_3d: np.ndarray
    landmarks_hand_2d: np.ndarray
    visibility_hand: np.ndarray
    depth_estimate_model: dict = field(default_factory=dict)
    models: dict = field(default_factory=dict)


@dataclass
class Sequence:
    """A video of T frames of size H x W with per-frame cameras and (optional) estimates.

    images [T, H, W, 3] uint8 RGB; face_masks / hand_masks [T, H, W] bool (hand_masks may be None);
    cameras: T :class:`~warpavatar.camera.PinholeCamera`; frame_names: T strings.
    depth [T, H, W] float32 metric z-depth [m] (0: background) or None;
    depth_estimate [T, H, W] float32 (monocular, affine-ambiguous) or None;
    normals [T, H, W, 3] float32 unit camera-frame normals (0: background) or None;
    landmarks_face [T, 68, 2], landmarks_hand [T, 21, 2]: detected 2D landmarks (pixels), NaN where
        not detected (e.g. hidden by the hand); or None.
    estimate: initial parameter estimates {"face": {"shape": [S], "expression": [T, E], "pose": [T, 15],
        "translation": [T, 3]}, "hand": {"shape": [Sh], "rotation": [T, 3], "pose": [T, 45],
        "translation": [T, 3]}} (either part may be missing), or None.
    ground_truth: :class:`GroundTruth` or None (real data).
    meta: free-form JSON-able information (name, source, kind, subject seed, ...).
    """

    images: np.ndarray
    face_masks: np.ndarray
    cameras: list
    frame_names: list
    hand_masks: np.ndarray | None = None
    depth: np.ndarray | None = None
    depth_estimate: np.ndarray | None = None
    normals: np.ndarray | None = None
    landmarks_face: np.ndarray | None = None
    landmarks_hand: np.ndarray | None = None
    estimate: dict | None = None
    ground_truth: GroundTruth | None = None
    meta: dict = field(default_factory=dict)

    @property
    def frame_count(self) -> int:
        return int(self.images.shape[0])

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])


# ------------------------------------------------------------------------------------------
# JSON helpers


def _list(a) -> list:
    """An array as nested lists, NaN → None (JSON has no NaN)."""
    a = np.asarray(a)
    if a.dtype == bool:
        return a.tolist()
    out = a.astype(np.float64).tolist()

    def fix(x):
        if isinstance(x, list):
            return [fix(y) for y in x]
        return None if (x is None or (isinstance(x, float) and math.isnan(x))) else x

    return fix(out)


def _points_json(a) -> list:
    """[L, 2] points as [[u, v] or null] (null where a point is NaN: not detected)."""
    return [None if np.isnan(p).any() else [float(p[0]), float(p[1])] for p in np.asarray(a, dtype=np.float64)]


def _points(value, count: int, where: str) -> np.ndarray:
    """[count, 2] float with NaN for null entries; UserError on a wrong shape."""
    if not isinstance(value, list) or len(value) != count:
        raise UserError(f"{where}: expected a list of {count} [u, v] points (or null), got {_describe(value)}")
    out = np.full((count, 2), np.nan)
    for i, p in enumerate(value):
        # an undetected point is null; [null, null] (written by older saves) means the same
        if p is None or (isinstance(p, list) and len(p) == 2 and all(c is None for c in p)):
            continue
        if not isinstance(p, list) or len(p) != 2 or not all(isinstance(c, (int, float)) and math.isfinite(c) for c in p):
            # NaN / Infinity (which JSON readers accept) is no position: an undetected point is null
            raise UserError(f"{where}[{i}]: expected [u, v] of finite numbers, or null, got {p!r}")
        out[i] = p
    return out


def _describe(value) -> str:
    if isinstance(value, list):
        return f"a list of {len(value)}"
    return type(value).__name__


MAX_NAME = 200  # characters of a frame name: it becomes file names (<name>.png, face_<name>.ply), and 255 bytes is the usual limit


def _meta(value, where: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise UserError(f"{where}: meta: expected an object, got {_describe(value)}")
    return dict(value)


def _field(d: dict, key: str, where: str):
    if not isinstance(d, dict):
        raise UserError(f"{where}: expected an object, got {_describe(d)}")
    if key not in d:
        raise UserError(f"{where}: missing field {key!r}")
    return d[key]


def _array(value, shape: tuple, where: str, dtype=np.float64) -> np.ndarray:
    """value as an array of ``shape`` (None entries: any size); UserError naming ``where``."""
    try:
        a = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        raise UserError(f"{where}: expected numbers of shape {_shape_str(shape)}, got {_describe(value)}") from None
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        raise UserError(f"{where}: expected shape {_shape_str(shape)}, got {list(a.shape)}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise UserError(f"{where}: expected finite numbers, got NaN or Inf")
    return a


def _shape_str(shape) -> str:
    return "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"


# ------------------------------------------------------------------------------------------
# saving


def _params_split(params: dict, per_frame: dict) -> tuple[dict, list[dict]]:
    """Sequence-level entries (shape, ...) and per-frame entries of a parameter dict."""
    static = {k: _list(v) for k, v in params.items() if k not in per_frame}
    T = None
    frames = []
    for k in per_frame:
        if k in params:
            T = len(params[k])
    for t in range(T or 0):
        frames.append({k: _list(params[k][t]) for k in per_frame if k in params})
    return static, frames


def _sequence_json(seq: Sequence) -> dict:
    T = seq.frame_count
    frames = []
    est_static, est_frames = {}, {}
    if seq.estimate is not None:
        for part, per_frame in (("face", _FACE_PARAMS), ("hand", _HAND_PARAMS)):
            if part in seq.estimate and seq.estimate[part] is not None:
                est_static[part], est_frames[part] = _params_split(seq.estimate[part], per_frame)
    gt = seq.ground_truth
    gt_static, gt_frames = {}, {}
    if gt is not None:
        for part, per_frame, params in (("face", _FACE_PARAMS, gt.face), ("hand", _HAND_PARAMS, gt.hand)):
            gt_static[part], gt_frames[part] = _params_split(params, per_frame)
        gt_static["hand"]["side"] = gt.hand_side
    for t in range(T):
        entry = {"name": seq.frame_names[t], "camera": seq.cameras[t].to_dict()}
        if seq.landmarks_face is not None or seq.landmarks_hand is not None:
            entry["landmarks"] = {}
            if seq.landmarks_face is not None:
                entry["landmarks"]["face"] = _points_json(seq.landmarks_face[t])
            if seq.landmarks_hand is not None:
                entry["landmarks"]["hand"] = _points_json(seq.landmarks_hand[t])
        if est_frames:
            entry["estimate"] = {part: fr[t] for part, fr in est_frames.items() if fr}
        if gt is not None:
            entry["ground_truth"] = {
                "face": gt_frames["face"][t],
                "hand": gt_frames["hand"][t],
                "landmarks_3d": {"face": _list(gt.landmarks_face_3d[t]), "hand": _list(gt.landmarks_hand_3d[t])},
                "landmarks_2d": {"face": _list(gt.landmarks_face_2d[t]), "hand": _list(gt.landmarks_hand_2d[t])},
                "visibility": {"face": _list(gt.visibility_face[t]), "hand": _list(gt.visibility_hand[t])},
            }
        frames.append(entry)
    data = {
        "format": FORMAT,
        "version": VERSION,
        "frame_count": T,
        "width": seq.width,
        "height": seq.height,
        "meta": seq.meta,
        "files": {
            "hand_masks": seq.hand_masks is not None,
            "depth": seq.depth is not None,
            "depth_estimate": seq.depth_estimate is not None,
            "normals": seq.normals is not None,
            "meshes": gt is not None,
            "contact": gt is not None,
        },
        "frames": frames,
    }
    if seq.estimate is not None:
        data["estimate"] = est_static
    if gt is not None:
        data["ground_truth"] = {
            "face": gt_static["face"],
            "hand": gt_static["hand"],
            "models": gt.models,
            "depth_estimate_model": gt.depth_estimate_model,
        }
    return data


def _check_before_save(seq: Sequence) -> None:
    T, H, W = seq.frame_count, seq.height, seq.width
    if seq.images.ndim != 4 or seq.images.shape[3] != 3 or seq.images.dtype != np.uint8:
        raise ValueError(f"images: expected uint8 [T, H, W, 3], got {seq.images.dtype} {list(seq.images.shape)}")
    checks = [("face_masks", seq.face_masks, (T, H, W)), ("hand_masks", seq.hand_masks, (T, H, W)),
              ("depth", seq.depth, (T, H, W)), ("depth_estimate", seq.depth_estimate, (T, H, W)),
              ("normals", seq.normals, (T, H, W, 3)), ("landmarks_face", seq.landmarks_face, (T, FACE_LANDMARKS, 2)),
              ("landmarks_hand", seq.landmarks_hand, (T, HAND_LANDMARKS, 2))]
    for name, a, shape in checks:
        if a is not None and tuple(a.shape) != shape:
            raise ValueError(f"{name}: expected shape {list(shape)}, got {list(a.shape)}")
    if len(seq.cameras) != T or len(seq.frame_names) != T:
        raise ValueError(f"cameras, frame_names: expected {T} entries each, got {len(seq.cameras)}, {len(seq.frame_names)}")
    if len(set(seq.frame_names)) != T or any(not n or "/" in n or n.startswith(".") for n in seq.frame_names):
        raise ValueError("frame_names: expected T distinct plain file stems")


def is_sequence_folder(path) -> bool:
    """Whether ``path`` is a folder holding a warpavatar ``sequence.json`` (what ``--overwrite`` may replace)."""
    path = pathlib.Path(path)
    try:
        return path.is_dir() and json.loads((path / "sequence.json").read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def sequence_fingerprint(path) -> str:
    """SHA-256 (hex) of a sequence folder's content: ``sequence.json`` and every file below the
    folder except hidden ones and the contact sheet (a picture of the rest), in path order. Runs
    and tracked parameters record it, so that a later step can tell whether it is handed the
    sequence they were made from."""
    root = pathlib.Path(path)
    digest = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = f.relative_to(root).as_posix()
        if rel == "contact_sheet.png" or any(part.startswith(".") for part in f.relative_to(root).parts):
            continue
        digest.update(rel.encode() + b"\0")
        update_digest(digest, f)
        digest.update(b"\0")
    return digest.hexdigest()


def save_sequence(seq: Sequence, path, *, overwrite: bool = False, contact_sheet: bool = True) -> pathlib.Path:
    """Write ``seq`` as the folder ``path`` (see the module docstring); returns the path.

    The folder is written under a temporary name beside ``path`` and renamed when complete.
    ``overwrite`` replaces an existing folder (it is removed only after the new one is complete);
    without it an existing ``path`` is a :class:`UserError`.
    """
    from ..fileio import write_json, write_mesh_ply, write_png

    _check_before_save(seq)
    path = pathlib.Path(path)
    if path.exists() and not overwrite:
        raise UserError(f"{path}: already exists (pass overwrite / --overwrite to replace it)")
    if path.exists() and not is_sequence_folder(path):
        # --overwrite replaces only what warpavatar wrote: a folder with its sequence.json
        raise UserError(f"{path}: exists and is not a warpavatar sequence folder (no sequence.json of format {FORMAT!r}); "
                        "refusing to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        gt = seq.ground_truth
        for t, name in enumerate(seq.frame_names):
            write_png(tmp / "images" / f"{name}.png", seq.images[t])
            write_png(tmp / "masks" / "face" / f"{name}.png", seq.face_masks[t].astype(np.uint8) * 255)
            if seq.hand_masks is not None:
                write_png(tmp / "masks" / "hand" / f"{name}.png", seq.hand_masks[t].astype(np.uint8) * 255)
            for folder, arr in (("depth", seq.depth), ("depth_estimate", seq.depth_estimate), ("normals", seq.normals)):
                if arr is not None:
                    (tmp / folder).mkdir(exist_ok=True)
                    np.save(tmp / folder / f"{name}.npy", np.asarray(arr[t], dtype=np.float32))
            if gt is not None:
                write_mesh_ply(tmp / "meshes" / f"face_{name}.ply", gt.face_vertices[t], gt.face_faces)
                write_mesh_ply(tmp / "meshes" / f"hand_{name}.ply", gt.hand_vertices[t], gt.hand_faces)
                (tmp / "contact").mkdir(exist_ok=True)
                np.save(tmp / "contact" / f"{name}.npy", np.asarray(gt.contact[t], dtype=np.float32))
        write_json(tmp / "sequence.json", _sequence_json(seq))
        if contact_sheet:
            write_contact_sheet(seq, tmp / "contact_sheet.png")
        if path.exists():
            old = pathlib.Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.replace(path, old / "seq")
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _depth_colours(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """[H, W] depth → [H, W, 3] float: near = bright, far = dark; background black."""
    import matplotlib

    valid = depth > 0
    t = np.clip((depth - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    rgb = matplotlib.colormaps["viridis"](1.0 - t)[..., :3]
    return np.where(valid[..., None], rgb, 0.0)


def write_contact_sheet(seq: Sequence, path, *, max_frames: int = 8, tile: int = 160) -> None:
    """A grid PNG: one row per sampled frame; columns RGB, face mask, hand mask, depth, depth estimate."""
    import cv2

    from ..fileio import write_png

    T = seq.frame_count
    picks = np.unique(np.linspace(0, T - 1, min(T, max_frames)).round().astype(int))
    scale = tile / max(seq.height, seq.width)
    size = (max(1, int(round(seq.width * scale))), max(1, int(round(seq.height * scale))))

    def fit(img):
        return cv2.resize(np.ascontiguousarray(img, dtype=np.float32), size, interpolation=cv2.INTER_NEAREST if scale < 1 else cv2.INTER_LINEAR)

    rows = []
    for t in picks:
        cols = [seq.images[t].astype(np.float32) / 255.0, np.repeat(seq.face_masks[t, ..., None], 3, -1).astype(np.float32)]
        if seq.hand_masks is not None:
            cols.append(np.repeat(seq.hand_masks[t, ..., None], 3, -1).astype(np.float32))
        if seq.depth is not None:
            d = seq.depth[t]
            fg = d[d > 0]
            lo, hi = (float(fg.min()), float(fg.max())) if fg.size else (0.0, 1.0)
            cols.append(_depth_colours(d, lo, hi))
        if seq.depth_estimate is not None:
            e = seq.depth_estimate[t]
            fg = seq.face_masks[t] | (seq.hand_masks[t] if seq.hand_masks is not None else False)
            ref = e[fg] if fg.any() else e.reshape(-1)
            lo, hi = float(ref.min()), float(ref.max())
            # shifted so the nearest foreground value is just above 0 (0 is "background" there)
            cols.append(_depth_colours(np.where(fg, e - lo + 1e-6, 0.0), 0.0, hi - lo))
        rows.append(np.concatenate([fit(c) for c in cols], axis=1))
    write_png(path, np.concatenate(rows, axis=0))


# ------------------------------------------------------------------------------------------
# loading


def _read_png(path: pathlib.Path, shape: tuple, what: str) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise UserError(f"{path}: missing {what} file")
    flag = cv2.IMREAD_COLOR if len(shape) == 3 else cv2.IMREAD_GRAYSCALE
    img = cv2.imread(str(path), flag | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise UserError(f"{path}: not a readable image ({what})")
    if tuple(img.shape) != shape:
        raise UserError(f"{path}: expected a {shape[1]}x{shape[0]} {what}, got {img.shape[1]}x{img.shape[0]}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def _read_npy(path: pathlib.Path, shape: tuple, what: str) -> np.ndarray:
    if not path.is_file():
        raise UserError(f"{path}: missing {what} file")
    try:
        a = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise UserError(f"{path}: not a readable .npy ({exc})") from None
    if tuple(a.shape) != tuple(shape):
        raise UserError(f"{path}: expected {what} of shape {list(shape)}, got {list(a.shape)}")
    if not np.issubdtype(a.dtype, np.floating):
        raise UserError(f"{path}: expected float {what}, got dtype {a.dtype}")
    return a.astype(np.float32)


def _read_ply(path: pathlib.Path, vertex_count: int | None, what: str):
    import trimesh

    if not path.is_file():
        raise UserError(f"{path}: missing {what} mesh file")
    try:
        mesh = trimesh.load(str(path), file_type="ply", process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types on bad files
        raise UserError(f"{path}: not a readable PLY mesh ({exc})") from None
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if vertex_count is not None and len(v) != vertex_count:
        raise UserError(f"{path}: expected {vertex_count} vertices like the first frame, got {len(v)}")
    return v, f


def _frame_params(frames: list, part: str, section: str, names: dict, where: str) -> dict:
    out = {}
    for key, n in names.items():
        rows = []
        for t, fr in enumerate(frames):
            sec = _field(fr, section, f"{where}.frames[{t}]")
            p = _field(sec, part, f"{where}.frames[{t}].{section}")
            rows.append(_array(_field(p, key, f"{where}.frames[{t}].{section}.{part}"), (n,), f"{where}.frames[{t}].{section}.{part}.{key}"))
        lengths = {len(r) for r in rows}
        if len(lengths) > 1:
            raise UserError(f"{where}.frames[*].{section}.{part}.{key}: expected one length in every frame, got {sorted(lengths)}")
        out[key] = np.stack(rows) if rows else np.zeros((0, n or 0))
    return out


def load_sequence(path) -> Sequence:
    """Read and validate a sequence folder written by :func:`save_sequence` (or by hand).

    Raises :class:`UserError` naming the file or JSON field and what was expected when a file is
    missing, an image has the wrong size, an array the wrong shape or a field is missing.
    """
    root = pathlib.Path(path)
    jpath = root / "sequence.json"
    if not root.is_dir():
        raise UserError(f"{root}: not a sequence folder (no such directory)")
    data = read_json(jpath, missing="a sequence folder holds one sequence.json")
    where = str(jpath)
    fmt = _field(data, "format", where)
    if fmt != FORMAT:
        raise UserError(f"{where}: format: expected {FORMAT!r}, got {fmt!r}")
    version = _field(data, "version", where)
    if version != VERSION:
        raise UserError(f"{where}: version: expected {VERSION}, got {version!r}")
    T = _field(data, "frame_count", where)
    W = _field(data, "width", where)
    H = _field(data, "height", where)
    for k, v in (("frame_count", T), ("width", W), ("height", H)):
        if not isinstance(v, int) or v <= 0:
            raise UserError(f"{where}: {k}: expected a positive integer, got {v!r}")
    files = _field(data, "files", where)
    frames = _field(data, "frames", where)
    if not isinstance(frames, list) or len(frames) != T:
        raise UserError(f"{where}: frames: expected a list of frame_count={T} entries, got {_describe(frames)}")
    names, cameras = [], []
    for t, fr in enumerate(frames):
        name = _field(fr, "name", f"{where}: frames[{t}]")
        if not isinstance(name, str) or not name or "/" in name or "\\" in name or name.startswith(".") or len(name) > MAX_NAME:
            raise UserError(f"{where}: frames[{t}].name: expected a plain file stem of at most {MAX_NAME} characters, "
                            f"got {_describe(name) if not isinstance(name, str) else repr(name[:40]) + ('…' if len(name) > 40 else '')}")
        names.append(name)
        try:
            cam = PinholeCamera.from_dict(_field(fr, "camera", f"{where}: frames[{t}]"))
        except (ValueError, TypeError) as exc:
            if isinstance(exc, UserError):
                raise
            raise UserError(f"{where}: frames[{t}].camera: {exc}") from None
        if (cam.width, cam.height) != (W, H):
            raise UserError(f"{where}: frames[{t}].camera: expected image size {W}x{H}, got {cam.width}x{cam.height}")
        cameras.append(cam)

    flag = {k: bool(_field(files, k, f"{where}: files")) for k in ("hand_masks", "depth", "depth_estimate", "normals", "meshes", "contact")}
    images = np.stack([_read_png(root / "images" / f"{n}.png", (H, W, 3), "image") for n in names])
    face_masks = np.stack([_read_png(root / "masks" / "face" / f"{n}.png", (H, W), "face mask") > 127 for n in names])
    hand_masks = None
    if flag["hand_masks"]:
        hand_masks = np.stack([_read_png(root / "masks" / "hand" / f"{n}.png", (H, W), "hand mask") > 127 for n in names])
    arrays = {}
    for folder, shape, what in (("depth", (H, W), "depth"), ("depth_estimate", (H, W), "depth estimate"), ("normals", (H, W, 3), "normals")):
        arrays[folder] = np.stack([_read_npy(root / folder / f"{n}.npy", shape, what) for n in names]) if flag[folder] else None

    landmarks_face = landmarks_hand = None
    if any("landmarks" in fr for fr in frames):
        lf, lh = [], []
        for t, fr in enumerate(frames):
            lm = _field(fr, "landmarks", f"{where}: frames[{t}]")
            if "face" in lm:
                lf.append(_points(lm["face"], FACE_LANDMARKS, f"{where}: frames[{t}].landmarks.face"))
            if "hand" in lm:
                lh.append(_points(lm["hand"], HAND_LANDMARKS, f"{where}: frames[{t}].landmarks.hand"))
        for lst, part in ((lf, "face"), (lh, "hand")):
            if lst and len(lst) != T:
                raise UserError(f"{where}: frames[*].landmarks.{part}: expected in all {T} frames or none, got {len(lst)}")
        landmarks_face = np.stack(lf) if lf else None
        landmarks_hand = np.stack(lh) if lh else None

    estimate = None
    if "estimate" in data:
        estimate = {}
        est = data["estimate"]
        for part, per_frame in (("face", _FACE_PARAMS), ("hand", _HAND_PARAMS)):
            if part not in _field(frames[0], "estimate", f"{where}: frames[0]"):
                continue
            params = _frame_params(frames, part, "estimate", per_frame, where + ":")
            static = _field(est, part, f"{where}: estimate")
            params["shape"] = _array(_field(static, "shape", f"{where}: estimate.{part}"), (None,), f"{where}: estimate.{part}.shape")
            estimate[part] = params

    gt = None
    if "ground_truth" in data:
        if not (flag["meshes"] and flag["contact"]):
            raise UserError(f"{where}: files: ground_truth needs meshes and contact set to true")
        g = data["ground_truth"]
        gw = f"{where}: ground_truth"
        face = _frame_params(frames, "face", "ground_truth", _FACE_PARAMS, where + ":")
        hand = _frame_params(frames, "hand", "ground_truth", _HAND_PARAMS, where + ":")
        face["shape"] = _array(_field(_field(g, "face", gw), "shape", gw + ".face"), (None,), gw + ".face.shape")
        ghand = _field(g, "hand", gw)
        hand["shape"] = _array(_field(ghand, "shape", gw + ".hand"), (None,), gw + ".hand.shape")
        side = _field(ghand, "side", gw + ".hand")
        lm = {}
        for kind, key, n, dim in (("landmarks_3d", "face", 68, 3), ("landmarks_3d", "hand", 21, 3), ("landmarks_2d", "face", 68, 2), ("landmarks_2d", "hand", 21, 2)):
            lm[(kind, key)] = np.stack([
                _array(_field(_field(fr["ground_truth"], kind, f"{where}: frames[{t}].ground_truth"), key, f"{where}: frames[{t}].ground_truth.{kind}"),
                       (n, dim), f"{where}: frames[{t}].ground_truth.{kind}.{key}")
                for t, fr in enumerate(frames)
            ])
        vis = {}
        for key, n in (("face", 68), ("hand", 21)):
            vis[key] = np.stack([
                _array(_field(_field(fr["ground_truth"], "visibility", f"{where}: frames[{t}].ground_truth"), key, f"{where}: frames[{t}].ground_truth.visibility"),
                       (n,), f"{where}: frames[{t}].ground_truth.visibility.{key}", dtype=bool)
                for t, fr in enumerate(frames)
            ])
        fv, hv = [], []
        face_faces = hand_faces = None
        for n in names:
            v, f = _read_ply(root / "meshes" / f"face_{n}.ply", None if not fv else len(fv[0]), "ground-truth face")
            fv.append(v)
            face_faces = f if face_faces is None else face_faces
            if f.shape != face_faces.shape or not np.array_equal(f, face_faces):
                raise UserError(f"{root / 'meshes' / f'face_{n}.ply'}: expected the same faces in every frame")
            v, f = _read_ply(root / "meshes" / f"hand_{n}.ply", None if not hv else len(hv[0]), "ground-truth hand")
            hv.append(v)
            hand_faces = f if hand_faces is None else hand_faces
        V = len(fv[0])
        contact = np.stack([_read_npy(root / "contact" / f"{n}.npy", (V, 3), "contact displacement") for n in names])
        gt = GroundTruth(
            face=face, hand=hand, hand_side=str(side),
            face_vertices=np.stack(fv).astype(np.float32), face_faces=face_faces,
            hand_vertices=np.stack(hv).astype(np.float32), hand_faces=hand_faces,
            contact=contact,
            landmarks_face_3d=lm[("landmarks_3d", "face")], landmarks_face_2d=lm[("landmarks_2d", "face")],
            visibility_face=vis["face"],
            landmarks_hand_3d=lm[("landmarks_3d", "hand")], landmarks_hand_2d=lm[("landmarks_2d", "hand")],
            visibility_hand=vis["hand"],
            depth_estimate_model=dict(_field(g, "depth_estimate_model", gw)),
            models=dict(_field(g, "models", gw)),
        )
    return Sequence(
        images=images, face_masks=face_masks, cameras=cameras, frame_names=names, hand_masks=hand_masks,
        depth=arrays["depth"], depth_estimate=arrays["depth_estimate"], normals=arrays["normals"],
        landmarks_face=landmarks_face, landmarks_hand=landmarks_hand, estimate=estimate, ground_truth=gt,
        meta=_meta(data.get("meta"), where),
    )
