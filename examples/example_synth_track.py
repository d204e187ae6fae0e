"""Synthesise a short hand-on-cheek sequence, then track hand and face jointly.

    python examples/example_synth_track.py --device cpu --frames 3 --resolution 64

Writes the sequence folder (images, masks, depth, ground truth, noisy estimates, contact sheet)
and the tracking output (refined parameters, overlays, loss curve), and prints the relative
hand-to-face translation error before and after tracking.
"""

import argparse
import pathlib

from warpavatar.data.sequence import load_sequence, save_sequence
from warpavatar.data.subject import make_subject
from warpavatar.data.synth import generate_sequence
from warpavatar.tracking.tracker import config_preset
from warpavatar.tracking.outputs import track_sequence_to_folder


class Example:
    def __init__(self, *, device: str, frames: int, resolution: int, iterations: int, out: pathlib.Path):
        self.device = device
        self.out = out
        self.frames, self.resolution = frames, resolution
        self.config = config_preset("full", iterations_stage1=iterations // 3, iterations_stage2=iterations - iterations // 3)
        self.metrics = None

    def step(self):
        sequence = generate_sequence(make_subject(1), "index_cheek", frames=self.frames, resolution=self.resolution, seed=0, device=self.device)
        save_sequence(sequence, self.out / "sequence", overwrite=True)
        info = track_sequence_to_folder(load_sequence(self.out / "sequence"), self.out / "track", config=self.config, device=self.device, progress=False)
        self.metrics = info["metrics"]

    def render(self):
        before = self.metrics["initial"]["median_relative_translation_mm"]
        after = self.metrics["summary"]["median_relative_translation_mm"]
        print(f"relative hand-face translation error: {before:.1f} mm -> {after:.1f} mm; outputs in {self.out}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--out", default="runs/examples/synth_track")
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--iterations", type=int, default=60)
    args = parser.parse_args()
    example = Example(device=args.device, frames=args.frames, resolution=args.resolution, iterations=args.iterations, out=pathlib.Path(args.out))
    example.step()
    example.render()
