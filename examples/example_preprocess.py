"""Preprocess a real photograph into a sequence and draw what was found.

    python examples/example_preprocess.py --device cpu --out runs/examples/preprocess
    python examples/example_preprocess.py --flame generic_model.pkl --flame-landmarks landmark_embedding.npy \
        --flame-masks FLAME_masks.pkl      # your own FLAME head instead of the procedural one

Writes skimage's astronaut photograph as a one-frame video, runs the video front end on it
(MediaPipe face and hand landmarks, square crop, masks, cameras, the head model placed by PnP)
and draws the detected iBUG-68 landmarks (green) beside the fitted head model's (red).
``--device`` is accepted for symmetry with the other examples: the front end runs on the CPU.
"""

import argparse
import pathlib

import cv2
import numpy as np
import torch

from warpavatar.data.preprocess import preprocess
from warpavatar.data.sequence import load_sequence
from warpavatar.fileio import write_png
from warpavatar.tracking.outputs import models_for_sequence
from warpavatar.tracking.tracker import initial_params, pose_models


class Example:
    def __init__(self, *, device: str, resolution: int = 256, models: dict | None = None):
        self.device = device
        self.resolution = resolution
        self.models = models or {}  # preprocess's flame / flame_landmarks / flame_masks / mano files
        self.sequence = None

    def step(self, out: pathlib.Path):
        import skimage.data

        out.mkdir(parents=True, exist_ok=True)
        image = skimage.data.astronaut()
        video = out / "astronaut.mp4"
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 1, (image.shape[1], image.shape[0]))
        writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        writer.release()
        self.sequence = load_sequence(preprocess(video, out / "sequence", resolution=self.resolution, overwrite=True, progress=False,
                                                 **self.models))

    def render(self, out: pathlib.Path):
        seq = self.sequence
        head, hand = models_for_sequence(seq)  # the models the sequence records, its landmarks as the detector's
        with torch.no_grad():
            face, _ = pose_models(head, hand, initial_params(seq), dtype=torch.float64)
        cam = seq.cameras[0]
        X = face["landmarks"][0].numpy() @ cam.R.numpy().T + cam.t.numpy()
        placed = np.stack([cam.fx * X[:, 0] / X[:, 2] + cam.cx, cam.fy * X[:, 1] / X[:, 2] + cam.cy], 1)
        detected = seq.landmarks_face[0]
        picture = seq.images[0].copy()
        for points, colour in ((detected, (0, 255, 0)), (placed, (255, 0, 0))):
            for u, v in points[np.isfinite(points).all(1)]:
                cv2.circle(picture, (int(u), int(v)), 2, colour, -1)
        write_png(out / "landmarks.png", picture)
        error = np.linalg.norm(placed - detected, axis=1)[17:]
        width = float(np.ptp(detected[:, 0]))
        print(f"face found: {seq.meta['detected']['face_frames']}/1; placed head vs detected inner landmarks: median "
              f"{np.median(error):.1f} px ({100 * np.median(error) / width:.1f} % of the face width) -> {out}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--out", default="runs/examples/preprocess")
    parser.add_argument("--resolution", type=int, default=256)
    for option in ("--flame", "--flame-landmarks", "--flame-masks", "--mano"):
        parser.add_argument(option, default=None, metavar="FILE", help=f"preprocess {option}")
    args = parser.parse_args()
    models = {k: getattr(args, k) for k in ("flame", "flame_landmarks", "flame_masks", "mano") if getattr(args, k) is not None}
    example = Example(device=args.device, resolution=args.resolution, models=models)
    example.step(pathlib.Path(args.out))
    example.render(pathlib.Path(args.out))
