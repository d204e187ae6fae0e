"""Signed distance and occupancy of a deforming head mesh, with refit between frames.

    python examples/example_mesh_sdf.py --device cpu --frames 3 --points 20000

Each frame opens the jaw a little more; the BVHs are refitted, not rebuilt, and the signed
distance of random points near the head is compared with trimesh's on a subset. Writes a
slice picture of the occupancy field (a vertical cut through the head) for the last frame.
"""

import argparse
import pathlib

import numpy as np
import torch
import trimesh

from warpavatar.fileio import write_png
from warpavatar.models.procedural_head import build_procedural_head
from warpavatar.ops.mesh_sdf import MeshSequence, mesh_occupancy, mesh_sdf


class Example:
    def __init__(self, *, device: str, points: int, frames: int):
        self.device = torch.device(device)
        self.head = build_procedural_head().to(self.device)
        self.frames = frames
        self.frame = 0
        self.points = (torch.rand(points, 3, generator=torch.Generator().manual_seed(0)) - 0.5).to(self.device) * 0.3
        self.meshes = None
        self.vertices = None

    def step(self):
        pose = torch.zeros(1, self.head.pose_size, device=self.device)
        pose[0, 6] = 0.3 * self.frame / max(self.frames - 1, 1)
        with torch.no_grad():
            self.vertices = self.head(pose=pose).vertices[0]
        if self.meshes is None:
            self.meshes = MeshSequence(self.vertices, self.head.faces)
        else:
            self.meshes.update(self.vertices)  # refit, same mesh ids
        result = mesh_sdf(self.points, self.vertices, self.head.faces, meshes=self.meshes)
        subset = 500
        mesh = trimesh.Trimesh(self.vertices.cpu().numpy(), self.head.faces.cpu().numpy(), process=False)
        _, distance, _ = trimesh.proximity.closest_point(mesh, self.points[:subset].cpu().numpy())
        err = np.abs(np.abs(result.sdf[:subset].cpu().numpy()) - distance).max()
        inside = (result.sdf < 0).float().mean().item()
        print(f"frame {self.frame}: {inside:.1%} of points inside, max |distance - trimesh| on {subset} points = {err:.2e} m")
        self.frame += 1

    def render(self, out: pathlib.Path, size: int = 192):
        # a vertical (y, z) slice through the head's midline, x = 0
        s = torch.linspace(-0.15, 0.15, size, device=self.device)
        yy, zz = torch.meshgrid(-s, s, indexing="ij")
        grid = torch.stack([torch.zeros_like(yy), yy, zz], dim=-1).reshape(-1, 3)
        occ = mesh_occupancy(grid, self.vertices, self.head.faces, tau=2e-3, meshes=self.meshes).reshape(size, size)
        image = np.stack([occ.cpu().numpy()] * 3, axis=-1)
        write_png(out / "occupancy_slice.png", image)
        print(f"wrote {out / 'occupancy_slice.png'}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--out", default="runs/examples/mesh_sdf")
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--points", type=int, default=20000)
    args = parser.parse_args()
    example = Example(device=args.device, points=args.points, frames=args.frames)
    for _ in range(args.frames):
        example.step()
    example.render(pathlib.Path(args.out))
