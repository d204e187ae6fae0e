"""A fitted avatar as a rigged, animated file: fit a tiny synthetic sequence, export it as glTF
and USD (skinning, expression / pose / contact blend shapes, the fit as an animation), then pose
the glTF with an expression and a jaw that no frame had, numpy only.

    python examples/example_rig.py --device cpu

Prints how closely the rig, posed with each frame's own parameters, lies on that frame's
marching-cubes mesh of the learned deformed SDF, and writes the newly posed mesh.
"""

import argparse
import pathlib

import numpy as np


class Example:
    def __init__(self, *, device: str, out: str, iterations: int, resolution: int, export_resolution: int):
        self.device, self.out = device, pathlib.Path(out)
        self.iterations, self.resolution, self.export_resolution = iterations, resolution, export_resolution
        self.summary = None

    def step(self):
        from warpavatar.avatar.export import export_run
        from warpavatar.avatar.fit_config import FitConfig
        from warpavatar.avatar.rig import pose_rig
        from warpavatar.avatar.rig_files import read_glb
        from warpavatar.data.sequence import save_sequence
        from warpavatar.data.subject import make_subject
        from warpavatar.data.synth import generate_sequence
        from warpavatar.fileio import write_mesh_ply
        from warpavatar.pipeline import fit_sequence

        seq = generate_sequence(make_subject(0), "index_cheek", frames=3, resolution=self.resolution, seed=0, device=self.device)
        save_sequence(seq, self.out / "sequence", overwrite=True)
        config = FitConfig.tiny(iterations=self.iterations, device=self.device, progress=False)
        fit_sequence(self.out / "sequence", self.out / "fit", config)
        self.summary = export_run(self.out / "fit", resolution=self.export_resolution, device=self.device, video=False,
                                  progress=False, formats=("glb", "usdz"))
        rig = read_glb(self.out / "fit" / "export" / "avatar.glb")
        params = rig.frame(0)
        params["expression"] = np.array(params["expression"])
        params["expression"][:2] += [2.0, -1.5]
        params["pose"] = np.array(params["pose"])
        params["pose"][6] += 0.3  # open the jaw
        write_mesh_ply(self.out / "posed.ply", pose_rig(rig, **params), rig.faces,
                       vertex_colors=(np.clip(rig.colors, 0, 1) * 255 + 0.5).astype(np.uint8))

    def render(self):
        r = self.summary["rig"]
        print(f"rig: {r['vertices']} vertices, morph targets {r['morph_targets']}, joints {', '.join(r['joints'])}")
        for trip in r["round_trip"]:
            print(f"  frame {trip['frame']}: rig vs marching cubes on the face {trip['mean_mm']:.3f} mm mean, {trip['max_mm']:.2f} mm max")
        print(f"files: {self.out}/fit/export/avatar.glb, avatar.usdz, rig/posed.png; a new pose: {self.out}/posed.ply")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--out", default="runs/examples/rig")
    parser.add_argument("--iterations", type=int, default=100, help="fit iterations")
    parser.add_argument("--resolution", type=int, default=48, help="synthetic frames' side [px]")
    parser.add_argument("--export-resolution", type=int, default=64, help="marching-cubes cells along the head box's longest side")
    args = parser.parse_args()
    example = Example(device=args.device, out=args.out, iterations=args.iterations, resolution=args.resolution,
                      export_resolution=args.export_resolution)
    example.step()
    example.render()
