"""Ray-cast the head with a hand in front: depth, normals, labels and a depth gradient.

    python examples/example_render.py --device cpu --resolution 128

Renders both meshes through an OpenCV pinhole camera, writes shaded RGB, depth and label
pictures, and back-propagates the mean face depth to the head vertices (the renderer's depth is
differentiable through the barycentrics of the hit triangles).
"""

import argparse
import pathlib

import numpy as np
import torch

from warpavatar.demo import place_hand_on_cheek
from warpavatar.fileio import write_png
from warpavatar.models.procedural_hand import build_procedural_hand
from warpavatar.models.procedural_head import build_procedural_head
from warpavatar.ops.raycast import render
from warpavatar.viz import orbit_cameras, shade


class Example:
    def __init__(self, *, device: str, resolution: int):
        self.device = torch.device(device)
        head = build_procedural_head()
        hand = build_procedural_hand()
        with torch.no_grad():
            head_vertices = head().vertices[0]
        _, _, hand_vertices = place_hand_on_cheek(head, hand, head_vertices)
        self.head_vertices = head_vertices.to(self.device).requires_grad_(True)
        self.meshes = [(self.head_vertices, head.faces.to(self.device)), (hand_vertices.to(self.device), hand.faces.to(self.device))]
        self.camera = orbit_cameras(torch.cat([head_vertices, hand_vertices]), yaws_deg=(-25.0,), width=resolution, height=resolution)[0]
        self.result = None

    def step(self):
        self.result = render(self.meshes, [self.camera])
        face = self.result.label == 0
        loss = self.result.depth[face].mean()
        loss.backward()
        moved = (self.head_vertices.grad.norm(dim=-1) > 0).sum().item()
        print(f"hit pixels: face {int(face.sum())}, hand {int((self.result.label == 1).sum())}; "
              f"mean face depth {loss.item():.4f} m; {moved} head vertices receive a depth gradient")

    def render(self, out: pathlib.Path):
        dirs = self.camera.rays(device=self.device)[1].reshape(1, self.camera.height, self.camera.width, 3)
        rgb = shade(self.result, dirs, [(0.87, 0.68, 0.58), (0.80, 0.60, 0.50)])[0]
        depth = self.result.depth[0].detach().cpu().numpy()
        valid = depth > 0
        norm = np.zeros_like(depth)
        norm[valid] = 1.0 - (depth[valid] - depth[valid].min()) / max(np.ptp(depth[valid]), 1e-9)
        label = self.result.label[0].cpu().numpy()
        colours = np.array([[1, 1, 1], [0.9, 0.5, 0.3], [0.3, 0.5, 0.9]], dtype=np.float32)
        write_png(out / "rgb.png", rgb)
        write_png(out / "depth.png", np.stack([norm] * 3, -1))
        write_png(out / "labels.png", colours[label + 1])
        print(f"wrote rgb.png, depth.png, labels.png in {out}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--out", default="runs/examples/render")
    parser.add_argument("--resolution", type=int, default=128)
    args = parser.parse_args()
    example = Example(device=args.device, resolution=args.resolution)
    example.step()
    example.render(pathlib.Path(args.out))
