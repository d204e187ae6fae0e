"""Pose the default head and hand models and write the meshes.

    python examples/example_models.py --device cpu --out runs/examples/models

Builds the procedural FLAME-layout head and MANO-layout hand, draws a random expression, jaw
and hand pose within the joint limits, skins both with the Warp LBS op and writes .ply files.
"""

import argparse
import pathlib

import torch

from warpavatar.fileio import write_mesh_ply
from warpavatar.models.procedural_hand import build_procedural_hand, sample_hand_pose
from warpavatar.models.procedural_head import build_procedural_head


class Example:
    def __init__(self, *, device: str, seed: int = 0):
        self.device = torch.device(device)
        self.generator = torch.Generator().manual_seed(seed)
        self.head = build_procedural_head().to(self.device)
        self.hand = build_procedural_hand().to(self.device)
        self.head_vertices = None
        self.hand_vertices = None

    def step(self):
        g = self.generator
        expression = 0.7 * torch.randn(1, self.head.expression_count, generator=g)
        pose = torch.zeros(1, self.head.pose_size)
        pose[0, 6] = 0.2 * torch.rand(1, generator=g).item()  # jaw opening about x
        hand_pose = sample_hand_pose(self.hand, 1, generator=g)
        with torch.no_grad():
            self.head_vertices = self.head(expression=expression.to(self.device), pose=pose.to(self.device)).vertices[0]
            self.hand_vertices = self.hand(pose=hand_pose.to(self.device)).vertices[0]

    def render(self, out: pathlib.Path):
        write_mesh_ply(out / "head.ply", self.head_vertices.cpu().numpy(), self.head.faces.cpu().numpy())
        write_mesh_ply(out / "hand.ply", self.hand_vertices.cpu().numpy(), self.hand.faces.cpu().numpy())
        print(f"head: {self.head.vertex_count} vertices, hand: {self.hand.vertex_count} vertices -> {out}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--out", default="runs/examples/models")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    example = Example(device=args.device, seed=args.seed)
    example.step()
    example.render(pathlib.Path(args.out))
