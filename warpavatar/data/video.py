"""Frames in: a video file (mp4, mov, avi, gif, ... through OpenCV) or a folder of images.

:func:`read_frames` returns RGB uint8 frames of one size, with a frame range, stride and cap,
and raises a one-line :class:`~warpavatar.errors.UserError` naming the input for what a user can
hand in by mistake: a missing or unreadable file, a video with no frames in the range, images of
changing size, a folder without images.
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass

import numpy as np

from ..errors import UserError

__all__ = ["Frames", "read_frames", "IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "is_video_input"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".gif")
MAX_FRAMES_DEFAULT = 10_000  # a guard against reading a whole film into memory by mistake


@dataclass
class Frames:
    """``images`` [T] RGB uint8 [H, W, 3]; ``indices`` [T]: each frame's index in the input;
    ``names`` [T] file stems for the sequence; ``fps``: the video's rate (None for images)."""

    images: list
    indices: list
    names: list
    fps: float | None
    source: str


def is_video_input(path) -> bool:
    """Whether ``path`` is a video file (by suffix) rather than a sequence or image folder."""
    p = pathlib.Path(path)
    return p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES


def _selected(count_or_none, start: int, stop: int | None, stride: int, max_frames: int | None):
    if start < 0 or (stop is not None and stop <= start) or stride < 1 or (max_frames is not None and max_frames < 1):
        raise UserError(f"frame range: expected 0 <= start < stop, stride >= 1, max frames >= 1; got start {start}, "
                        f"stop {stop}, stride {stride}, max frames {max_frames}")
    return lambda i: i >= start and (stop is None or i < stop) and (i - start) % stride == 0


def read_frames(path, *, start: int = 0, stop: int | None = None, stride: int = 1, max_frames: int | None = None) -> Frames:
    """Frames ``start, start + stride, ...`` before ``stop`` of a video file or an image folder
    (images in name order), at most ``max_frames`` (default 10,000)."""
    import cv2

    p = pathlib.Path(path)
    cap = MAX_FRAMES_DEFAULT if max_frames is None else int(max_frames)
    keep = _selected(None, int(start), stop, int(stride), cap)
    images, indices, names = [], [], []
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise UserError(f"{p}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
        for i, f in enumerate(files):
            if len(images) >= cap:
                break
            if not keep(i):
                continue
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                raise UserError(f"{f}: not a readable image")
            images.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
            indices.append(i)
            names.append(f"{i:05d}")
        fps = None
    elif p.is_file():
        video = cv2.VideoCapture(str(p))
        if not video.isOpened():
            raise UserError(f"{p}: not a readable video (OpenCV could not open it)")
        fps = float(video.get(cv2.CAP_PROP_FPS)) or None
        i = 0
        try:
            while len(images) < cap and (stop is None or i < stop):
                ok, img = video.read()
                if not ok or img is None:
                    break
                if keep(i):
                    images.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
                    indices.append(i)
                    names.append(f"{i:05d}")
                i += 1
        finally:
            video.release()
        if not images:
            raise UserError(f"{p}: no frames read" + (f" in the range from frame {start}" if start or stop else " (empty or unreadable video)"))
    else:
        raise UserError(f"{p}: no such video file or image folder")
    if not images:
        raise UserError(f"{p}: no frames in the range from {start} to {stop} (stride {stride})")
    shape = images[0].shape
    for img, i in zip(images, indices):
        if img.shape != shape:
            raise UserError(f"{p}: frame {i} is {img.shape[1]}x{img.shape[0]}, frame {indices[0]} {shape[1]}x{shape[0]}: "
                            "every frame must have the same size")
    if fps is not None and not np.isfinite(fps):
        fps = None
    return Frames(images=images, indices=indices, names=names, fps=fps, source=str(p))
