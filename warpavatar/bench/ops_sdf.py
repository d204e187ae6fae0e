"""Benchmark: Warp mesh signed distance against trimesh.proximity.signed_distance.

Both sides answer the SAME query points against the SAME mesh: a 10k-face torus (0.1 m / 0.04 m
radii) whose vertices are jittered by up to 0.5 mm, queried at points spread through its
bounding box grown by 20%. trimesh is slow, so it is timed once, and for more than 20k points on
the first 20k only, its time scaled per point to the full count (the size column then says
"trimesh on 20k, scaled"). trimesh runs on the CPU whatever ``device`` is. The two are checked to
agree on the points trimesh answered (trimesh's sign is positive inside).

Rows: the forward query with a prebuilt :class:`MeshSequence` (both sign modes), the forward
including the BVH build, forward + backward (w.r.t. points and vertices), and the BVH refit of
:meth:`MeshSequence.update` against a full rebuild.
"""

from __future__ import annotations

import numpy as np
import torch

from .common import BenchRow, time_call

__all__ = ["cases", "benchmark_mesh"]


def benchmark_mesh(seed: int = 0):
    """The benchmark's torus as a trimesh.Trimesh: V=5000, F=10000, jittered by ≤ 0.5 mm."""
    import trimesh

    mesh = trimesh.creation.torus(0.1, 0.04, major_sections=100, minor_sections=50)
    rng = np.random.default_rng(seed)
    jitter = rng.uniform(-5e-4, 5e-4, size=(len(mesh.vertices), 1)) * mesh.vertex_normals
    return trimesh.Trimesh(mesh.vertices + jitter, mesh.faces, process=False)


def _points(mesh, count: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    low, high = mesh.bounds
    pad = 0.2 * (high - low)
    return rng.uniform(low - pad, high + pad, size=(count, 3))


def cases(device: str, quick: bool) -> list[BenchRow]:
    """Rows for mesh_sdf on F=10k at N=20k (quick) or N=100k (cpu) / 1M (cuda)."""
    import trimesh

    from ..ops.mesh_sdf import MeshSequence, mesh_sdf

    mesh = benchmark_mesh()
    if quick:
        count, repeats = 20_000, 3
    else:
        count, repeats = (1_000_000 if torch.device(device).type == "cuda" else 100_000), 10
    # trimesh has a per-call overhead (~30% of the time at 2k points): subsets much smaller than
    # 20k would overstate its per-point cost, so quick mode times it on all 20k points, once
    ref_count = min(count, 20_000)
    points_np = _points(mesh, count)
    vertices = torch.tensor(mesh.vertices, dtype=torch.float32, device=device)
    faces = torch.tensor(mesh.faces, dtype=torch.int64, device=device)
    points = torch.tensor(points_np, dtype=torch.float32, device=device)
    seq = MeshSequence(vertices, faces)
    mesh_size = f"F={len(mesh.faces) // 1000}k"
    size = f"{mesh_size} N={count // 1000}k"
    rows: list[BenchRow] = []

    # trimesh's spatial index (rtree) is an optional dependency of trimesh
    try:
        import rtree  # noqa: F401

        has_rtree = True
    except ImportError:
        has_rtree = False
    reference = "trimesh.proximity.signed_distance"
    ref_time = None
    ref_size = size
    if has_rtree:
        import time

        subset = points_np[:ref_count]
        trimesh.proximity.signed_distance(mesh, subset[:100])  # builds and caches its rtree
        start = time.perf_counter()
        theirs = -trimesh.proximity.signed_distance(mesh, subset)  # trimesh: positive inside
        subset_time = time.perf_counter() - start  # one run: seconds of pure-numpy CPU work
        ours = mesh_sdf(points[:ref_count], vertices, faces, meshes=seq).sdf.cpu().double().numpy()
        worst = float(np.abs(ours - theirs).max())
        if worst > 1e-4:
            raise RuntimeError(f"mesh_sdf disagrees with trimesh by {worst:.3g} m on the benchmark points")
        ref_time = subset_time * count / ref_count
        if ref_count < count:
            ref_size = f"{size} (trimesh on {ref_count // 1000}k, scaled)"
    else:
        reference += " (not run: needs rtree)"

    def forward(sign, meshes):
        def run():
            with torch.no_grad():
                mesh_sdf(points, vertices, faces, meshes=meshes, sign=sign)

        return run

    for label, sign, meshes in (
        ("mesh_sdf winding", "winding", seq),
        ("mesh_sdf normal-sign", "normal", seq),
        ("mesh_sdf winding +BVH build", "winding", None),
    ):
        t = time_call(forward(sign, meshes), device, repeats=repeats)
        rows.append(BenchRow(op=label, size=ref_size, items=count, time_s=t, reference=reference, reference_time_s=ref_time))

    points_g = points.clone().requires_grad_(True)
    vertices_g = vertices.clone().requires_grad_(True)
    seq_g = MeshSequence(vertices_g, faces)

    def forward_backward():
        sdf = mesh_sdf(points_g, vertices_g, faces, meshes=seq_g).sdf
        torch.autograd.grad(sdf.sum(), (points_g, vertices_g))

    t = time_call(forward_backward, device, repeats=repeats)
    rows.append(
        BenchRow(
            op="mesh_sdf fwd+bwd (pts, verts)",
            size=ref_size,
            items=count,
            time_s=t,
            reference=f"{reference} (fwd only)" if has_rtree else reference,
            reference_time_s=ref_time,
        )
    )

    # refit after a deformation versus building the BVH (and winding-number data) from scratch
    moved = [vertices * 1.01, vertices * 0.99]
    state = {"i": 0}

    def refit():
        state["i"] ^= 1
        seq.update(moved[state["i"]])

    t_refit = time_call(refit, device, repeats=repeats)
    t_build = time_call(lambda: MeshSequence(moved[0], faces), device, repeats=repeats)
    rows.append(
        BenchRow(
            op="MeshSequence.update (refit)",
            size=f"{mesh_size} V={len(mesh.vertices) // 1000}k B=1",
            items=len(mesh.faces),
            time_s=t_refit,
            reference="MeshSequence(...) rebuild",
            reference_time_s=t_build,
        )
    )
    return rows
