"""Writing outputs safely: every file appears complete or not at all.

Outputs are written to a temporary name in the same folder and renamed into place when
complete (a rename within one filesystem is atomic), so an interrupted job never leaves a
half-written file that a later step, or a resume, would mistake for a finished one.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pathlib
import re
import tempfile

import numpy as np

__all__ = ["atomic_path", "file_sha256", "update_digest", "read_json", "remove_stale_temporaries", "write_json", "write_png", "write_mesh_ply", "write_video"]


def update_digest(digest, path) -> None:
    """Feed the bytes of the file ``path`` to ``digest`` (a hashlib object), a megabyte at a time."""
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)


def file_sha256(path) -> str:
    """SHA-256 (hex) of the file ``path``: what runs, sequences and model records use to tell
    whether they are handed the file they were made from."""
    digest = hashlib.sha256()
    update_digest(digest, path)
    return digest.hexdigest()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside ``path``; rename it to ``path`` if the block succeeds."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    try:
        yield pathlib.Path(tmp)
        # mkstemp makes the file private (0600); give it the mode a plain open() would have
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


# the names atomic_path gives its temporaries: ".<stem>.<8 random characters>.tmp<suffix>"
_TEMPORARY_NAME = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp(\.[A-Za-z0-9]+)?$")


def remove_stale_temporaries(folder) -> list[pathlib.Path]:
    """Delete the temporaries that :func:`atomic_path` left in ``folder`` when its process was
    killed before the rename (a fit's are 10-15 MB each); returns what was removed. Only names of
    that exact pattern are touched."""
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for f in folder.iterdir():
        if f.is_file() and _TEMPORARY_NAME.match(f.name):
            with contextlib.suppress(FileNotFoundError):
                f.unlink()
                removed.append(f)
    return removed


def read_json(path, *, missing: str = ""):
    """The JSON document in ``path``; a one-line :class:`~warpavatar.errors.UserError` naming
    the file when it is missing (followed by ``missing``, e.g. what folder should hold it) or not
    valid JSON."""
    from .errors import UserError

    path = pathlib.Path(path)
    if not path.is_file():
        raise UserError(f"{path}: missing" + (f" ({missing})" if missing else ""))
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not valid JSON ({exc})") from None


def write_json(path, data) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")


def write_png(path, image: np.ndarray) -> None:
    """``image`` [H, W, 3] RGB (uint8, or float in [0, 1]) or [H, W] grey."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), img):
            raise OSError(f"{path}: could not encode PNG")


def write_mesh_ply(path, vertices: np.ndarray, faces: np.ndarray, *, vertex_colors: np.ndarray | None = None) -> None:
    """Binary PLY of a triangle mesh; ``vertices`` [V, 3] m, ``faces`` [F, 3], colours [V, 3] uint8."""
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    if vertex_colors is not None:
        mesh.visual.vertex_colors = np.asarray(vertex_colors)
    with atomic_path(path) as tmp:
        mesh.export(str(tmp), file_type="ply")


def write_video(path, frames: list[np.ndarray], *, fps: int = 8) -> None:
    """An mp4 ('mp4v') of RGB frames, written under a temporary name and renamed into place
    (:func:`atomic_path`, which also gives it the mode a plain file gets)."""
    import cv2

    H, W = frames[0].shape[:2]
    with atomic_path(path) as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
        if not writer.isOpened():
            raise OSError(f"{path}: could not open an mp4v video writer")
        for f in frames:
            writer.write(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR))
        writer.release()

