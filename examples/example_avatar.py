"""The whole method on a tiny synthetic sequence: synth -> track -> fit -> export -> eval.

    python examples/example_avatar.py --device cpu --iterations 100

This is `warpavatar run --synthetic-demo` with its sizes exposed; `make demo` runs it with the
tiny preset's defaults. Prints each step's wall time and the face metrics against ground truth.
"""

import argparse

from warpavatar.pipeline import synthetic_demo


class Example:
    def __init__(self, *, device: str, out: str, iterations: int, frames: int, resolution: int, track_iterations: int, export_resolution: int):
        self.kwargs = dict(preset="tiny", iterations=iterations, device=device, frames=frames, resolution=resolution,
                           track_iterations=track_iterations, export_resolution=export_resolution)
        self.out = out
        self.info = None

    def step(self):
        self.info = synthetic_demo(self.out, **self.kwargs)

    def render(self):
        timings = ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in self.info["timings"].items())
        print(f"timings: {timings}")
        for key, value in (self.info.get("mean") or {}).items():
            if isinstance(value, float):
                print(f"  {key}: {value:.3f}")
        print(f"report: {self.out}/fit/report.md")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--out", default="runs/examples/avatar")
    parser.add_argument("--iterations", type=int, default=100, help="fit iterations")
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--resolution", type=int, default=48)
    parser.add_argument("--track-iterations", type=int, default=30)
    parser.add_argument("--export-resolution", type=int, default=48, help="marching-cubes grid per axis")
    args = parser.parse_args()
    example = Example(device=args.device, out=args.out, iterations=args.iterations, frames=args.frames, resolution=args.resolution,
                      track_iterations=args.track_iterations, export_resolution=args.export_resolution)
    example.step()
    example.render()
