"""A signed distance field learned with the hash-grid encoding, beside the positional encoding.

    python examples/example_hash_grid.py --device cpu --steps 300

The target is an analytic SDF with detail (a sphere with a ridged surface); two small networks
learn it from random samples near the surface, one seeing a multi-resolution hash-grid encoding
(Warp kernels, warpavatar.ops.hash_grid) beside the raw point, one the positional encoding, for
the same number of steps. Prints both networks' mean |error| on held-out points and the time per
step, and writes a slice picture (target | hash grid | positional encoding).
"""

import argparse
import pathlib
import time

import numpy as np
import torch

from warpavatar.avatar.networks import PositionalEncoding, mlp
from warpavatar.fileio import write_png
from warpavatar.ops.hash_grid import HashGridEncoding


def target_sdf(x: torch.Tensor) -> torch.Tensor:
    """A sphere of radius 0.5 with ridges of 2 % of its radius (approximately a distance)."""
    r = x.norm(dim=-1)
    ridges = 0.01 * torch.sin(24 * x[..., 0]) * torch.sin(24 * x[..., 1]) * torch.sin(24 * x[..., 2])
    return r - 0.5 + ridges


class Field(torch.nn.Module):
    def __init__(self, encoding: str):
        super().__init__()
        if encoding == "hashgrid":
            self.encode = HashGridEncoding(levels=8, features=2, log2_table_size=14, base_resolution=8, max_resolution=128)
            width = 3 + self.encode.out_dim
        else:
            self.encode = PositionalEncoding(3, 6)
            width = self.encode.out_dim
        self.hashgrid = encoding == "hashgrid"
        self.net = mlp(width, 64, 2, 1, beta=100.0)

    def forward(self, x):
        features = torch.cat([x, self.encode(x)], dim=-1) if self.hashgrid else self.encode(x)
        return self.net(features)[..., 0]


class Example:
    def __init__(self, *, device: str, steps: int, batch: int = 4096):
        self.device = torch.device(device)
        self.steps, self.batch = steps, batch
        torch.manual_seed(0)
        self.fields = {name: Field(name).to(self.device) for name in ("hashgrid", "frequency")}
        self.seconds = {}
        gen = torch.Generator().manual_seed(1)
        self.test = self._near_surface(8192, gen)

    def _near_surface(self, n, gen):
        d = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1)
        return (d * (0.5 + 0.05 * torch.randn(n, 1, generator=gen))).to(self.device)

    def step(self):
        gen = torch.Generator().manual_seed(2)
        for name, field in self.fields.items():
            opt = torch.optim.Adam(field.parameters(), lr=1e-2)
            t0 = time.perf_counter()
            for _ in range(self.steps):
                x = self._near_surface(self.batch, gen)
                loss = (field(x) - target_sdf(x)).abs().mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            if self.device.type == "cuda":
                torch.cuda.synchronize()
            self.seconds[name] = (time.perf_counter() - t0) / self.steps
            with torch.no_grad():
                err = (field(self.test) - target_sdf(self.test)).abs().mean().item()
            print(f"{name:9s}: mean |f - target| on held-out points {err:.2e}, {1000 * self.seconds[name]:.1f} ms per step")

    def render(self, out: pathlib.Path, size: int = 160):
        s = torch.linspace(-0.7, 0.7, size, device=self.device)
        yy, xx = torch.meshgrid(-s, s, indexing="ij")
        grid = torch.stack([xx, yy, torch.full_like(xx, 0.1)], dim=-1).reshape(-1, 3)
        with torch.no_grad():
            panels = [target_sdf(grid)] + [self.fields[n](grid) for n in ("hashgrid", "frequency")]
        img = np.concatenate([np.clip(0.5 + 4.0 * p.reshape(size, size).cpu().numpy(), 0, 1) for p in panels], axis=1)
        out.mkdir(parents=True, exist_ok=True)
        write_png(out / "sdf_slices.png", np.stack([img] * 3, axis=-1))
        print(f"wrote {out / 'sdf_slices.png'}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--out", default="runs/examples/hash_grid")
    parser.add_argument("--steps", type=int, default=300, help="optimisation steps per network")
    args = parser.parse_args()
    example = Example(device=args.device, steps=args.steps)
    example.step()
    example.render(pathlib.Path(args.out))
