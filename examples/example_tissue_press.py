"""A fingertip presses the XPBD soft-tissue layer of a head-sized sphere, then lets go.

    python examples/example_tissue_press.py --device cpu --depth-mm 8

The skin is a 1 cm tissue shell over a rigid skull; a finger (a small sphere mesh) pushes in
along the surface normal by ``--depth-mm``. Prints the peak dent, the penetration left after the
solve, the volume change and the residual after the finger withdraws; writes a picture of the
dent's magnitude on the skin.
"""

import argparse
import pathlib

import numpy as np
import torch
import trimesh

from warpavatar.fileio import write_png
from warpavatar.ops.raycast import render
from warpavatar.sims.solver import simulate_press
from warpavatar.sims.tissue import build_tissue_model
from warpavatar.viz import orbit_cameras


class Example:
    def __init__(self, *, device: str, depth_mm: float, subdivisions: int = 3):
        import warp as wp

        from warpavatar.interop import init_warp

        init_warp()
        self.skin = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.09)
        self.model = build_tissue_model(self.skin.vertices, self.skin.faces, thickness=0.01, layers=2, device=wp.get_device(device))
        self.finger = trimesh.creation.icosphere(subdivisions=2, radius=0.008)
        contact = np.array([0.0, 0.0, 0.09])  # a point of the skin; the normal there is +z
        self.hover = self.finger.vertices + contact + np.array([0.0, 0.0, 0.008 + 0.003])
        self.pressed = self.hover - np.array([0.0, 0.0, 0.003 + depth_mm * 1e-3])
        self.state = self.model.state()
        self.displacement = None

    def step(self):
        rest_volume = self.model.copy_volumes(self.state)[0]
        disp = simulate_press(self.model, [self.hover, self.pressed], self.finger.faces, state=self.state)[-1]
        pressed_volume = self.model.copy_volumes(self.state)[0]
        skin = self.skin.vertices + disp
        inside = trimesh.Trimesh(self.pressed, self.finger.faces).nearest.signed_distance(skin)  # > 0 inside
        far = np.linalg.norm(self.skin.vertices - np.array([0.0, 0.0, 0.09]), axis=1) > 0.04
        back = simulate_press(self.model, [self.pressed, self.hover + np.array([0, 0, 0.03])], self.finger.faces, state=self.state)[-1]
        print(
            f"peak dent {np.linalg.norm(disp, axis=1).max() * 1e3:.2f} mm, penetration left {max(inside.max(), 0) * 1e3:.3f} mm, "
            f"max beyond 4 cm {np.linalg.norm(disp[far], axis=1).max() * 1e3:.3f} mm, "
            f"volume change {abs(pressed_volume / rest_volume - 1) * 100:.3f} %, "
            f"after release {np.linalg.norm(back, axis=1).max() * 1e3:.3f} mm"
        )
        self.displacement = disp

    def render(self, out: pathlib.Path, size: int = 160):
        v = torch.tensor(self.skin.vertices + self.displacement, dtype=torch.float32)
        f = torch.tensor(self.skin.faces, dtype=torch.long)
        magnitude = np.linalg.norm(self.displacement, axis=1)
        heat = magnitude / max(magnitude.max(), 1e-9)
        colours = torch.tensor(np.stack([0.3 + 0.7 * heat, 0.3 + 0.2 * heat, 0.8 - 0.6 * heat], -1), dtype=torch.float32)
        camera = orbit_cameras(v, yaws_deg=(20.0,), width=size, height=size)[0]
        result = render([(v, f)], [camera], attributes=[colours])
        write_png(out / "dent.png", result.attributes[0].numpy() + (~result.mask[0, ..., None]).float().numpy())
        print(f"wrote {out / 'dent.png'}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--out", default="runs/examples/tissue_press")
    parser.add_argument("--depth-mm", type=float, default=8.0)
    parser.add_argument("--subdivisions", type=int, default=3, help="icosphere level of the skin (3: 642 vertices)")
    args = parser.parse_args()
    example = Example(device=args.device, depth_mm=args.depth_mm, subdivisions=args.subdivisions)
    example.step()
    example.render(pathlib.Path(args.out))
