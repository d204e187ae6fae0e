"""Benchmark: ray-cast rendering (and surface sampling) against trimesh.

Run: ``python -c "from warpavatar.bench.ops_raycast import cases; [print(r) for r in cases('cuda', False)]"``.

The mesh is a 10k-face torus (non-convex: self-occlusion and a hole), seen by B cameras on a
circle. trimesh's pure-python ``RayMeshIntersector`` (no embree) is far slower than the Warp
BVH, so it is timed on a subset of the rays and its time scaled linearly to the full ray count;
the size string says so.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..camera import PinholeCamera
from ..ops.raycast import BVHCache, render
from ..ops.sampling import interpolate_surface, sample_surface
from .common import BenchRow, time_call

__all__ = ["cases"]


def _scene(device: str, frames: int, resolution: int):
    import trimesh

    torus = trimesh.creation.torus(major_radius=0.3, minor_radius=0.1, major_sections=100, minor_sections=50)
    torus.apply_transform(trimesh.transformations.rotation_matrix(0.8, [1.0, 0.0, 0.0]))
    vertices = torch.tensor(torus.vertices, dtype=torch.float32, device=device)
    faces = torch.tensor(torus.faces, dtype=torch.long, device=device)
    cameras = []
    for b in range(frames):
        angle = 0.4 * b
        eye = (1.2 * math.sin(angle), 0.1, 1.2 * math.cos(angle))
        cameras.append(PinholeCamera.look_at(eye, (0.0, 0.0, 0.0), width=resolution, height=resolution, fx=resolution * 1.1).to(device))
    return torus, vertices, faces, cameras


def cases(device: str, quick: bool) -> list[BenchRow]:
    import trimesh

    frames = 2 if quick else 4
    resolution = 64 if quick else 256
    torus, vertices, faces, cameras = _scene(device, frames, resolution)
    rays_total = frames * resolution * resolution
    size = f"F={faces.shape[0] / 1000:.0f}k B={frames} {resolution}x{resolution}"
    cache = BVHCache()
    # every call moves the vertices a little, as a training step would: the BVHs are refitted
    offsets = [torch.tensor([0.0, 0.0, 1e-4 * k], device=device) for k in range(2)]
    state = {"k": 0}

    def next_vertices():
        state["k"] += 1
        return (vertices + offsets[state["k"] % 2]).expand(frames, -1, -1)

    def forward():
        return render([(next_vertices(), faces)], cameras, cache=cache)

    colours = torch.rand(vertices.shape[0], 3, device=device)

    def forward_backward():
        x = next_vertices().detach().requires_grad_(True)
        out = render([(x, faces)], cameras, attributes=[colours], cache=cache)
        (out.depth.sum() + out.attributes.sum()).backward()
        return x.grad

    # trimesh reference on a subset of frame 0's rays, scaled to all rays
    ref_rays = 1024 if quick else 4096
    origins, directions = cameras[0].to("cpu").rays()
    pick = np.linspace(0, origins.shape[0] - 1, ref_rays).astype(np.int64)
    o_np, d_np = origins.numpy()[pick].astype(np.float64), directions.numpy()[pick].astype(np.float64)

    def reference():
        # a fresh intersector per call, like the renderer's per-call refit (its r-tree is built lazily)
        intersector = trimesh.ray.ray_triangle.RayMeshIntersector(torus.copy())
        return intersector.intersects_id(o_np, d_np, multiple_hits=False)

    ours = time_call(forward, device)
    ours_bwd = time_call(forward_backward, device)
    ref = time_call(reference, "cpu", repeats=3, max_seconds=30.0) * rays_total / ref_rays
    ref_note = "trimesh.ray.ray_triangle.RayMeshIntersector (pure python + rtree, no embree)"
    rows = [
        BenchRow("raycast.render", f"{size} (reference timed on {ref_rays} rays, scaled x{rays_total / ref_rays:.0f})", rays_total, ours, ref_note, ref),
        BenchRow("raycast.render fwd+bwd (depth, attr)", size, rays_total, ours_bwd, "none (trimesh has no gradient)", None),
    ]

    count = 20000 if quick else 200000
    gen = torch.Generator(device=device).manual_seed(0)

    def sample():
        face_ids, bary = sample_surface(vertices, faces, count, generator=gen)
        return interpolate_surface(vertices, faces, face_ids, bary)

    ref_sample = time_call(lambda: trimesh.sample.sample_surface(torus, count), "cpu")
    rows.append(
        BenchRow("sampling.sample_surface+interpolate", f"F={faces.shape[0] / 1000:.0f}k N={count}", count, time_call(sample, device), "trimesh.sample.sample_surface", ref_sample)
    )
    return rows
