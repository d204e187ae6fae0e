"""Benchmarks for the contact and metric ops against the references they replace.

Rows: exact nearest neighbour (hash grid) vs chunked ``torch.cdist`` + argmin; point-to-surface
distance vs ``trimesh.proximity.closest_point``; interpenetration vs ``trimesh`` ``contains`` +
``closest_point``; the fingertip K-nearest search vs ``torch.cdist`` + ``topk``.
"""

from __future__ import annotations

import numpy as np
import torch

from .common import BenchRow, time_call

__all__ = ["cases"]


def _surface_points(n: int, device: str, seed: int) -> torch.Tensor:
    # points near a head-sized sphere: the distribution metric queries see
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 3, generator=g)
    x = 0.1 * x / x.norm(dim=1, keepdim=True) + 0.001 * torch.randn(n, 3, generator=g)
    return x.to(device)


def _cdist_nearest(q: torch.Tensor, p: torch.Tensor, chunk: int = 4096):
    out_i, out_d = [], []
    for s in range(0, q.shape[0], chunk):
        d = torch.cdist(q[s : s + chunk], p)
        v, i = d.min(1)
        out_i.append(i)
        out_d.append(v)
    return torch.cat(out_i), torch.cat(out_d)


def cases(device: str, quick: bool) -> list[BenchRow]:
    import trimesh

    from ..ops.contact import fingertip_contact_loss, interpenetration, region_nearest_vertices
    from ..ops.metrics import closest_points_on_mesh, nearest_points

    rows: list[BenchRow] = []
    repeats = 3 if quick else 5

    # 1. exact nearest neighbour, N queries × N points
    n = 10_000 if quick else 50_000
    q, p = _surface_points(n, device, 0), _surface_points(n, device, 1)
    t = time_call(lambda: nearest_points(q, p), device, repeats=repeats)
    tr = time_call(lambda: _cdist_nearest(q, p), device, repeats=repeats)
    rows.append(BenchRow("nearest_points (hash grid)", f"N={n // 1000}k M={n // 1000}k", n, t, "torch.cdist chunked + argmin", tr))

    # 2. point-to-surface distance (metrics' default matching)
    sphere = trimesh.creation.icosphere(subdivisions=4 if quick else 5, radius=0.1)
    verts = torch.tensor(sphere.vertices, dtype=torch.float32, device=device)
    faces = torch.tensor(sphere.faces, device=device)
    m = 2_000 if quick else 10_000
    qs = _surface_points(m, device, 2)
    t = time_call(lambda: closest_points_on_mesh(qs, verts, faces), device, repeats=repeats)
    qs_np = qs.cpu().numpy()
    tr = time_call(lambda: trimesh.proximity.closest_point(sphere, qs_np), "cpu", repeats=1, warmup=0)
    rows.append(BenchRow("closest_points_on_mesh", f"F={len(sphere.faces)} N={m}", m, t, "trimesh.proximity.closest_point", tr))

    # 3. interpenetration of two overlapping spheres (vertex counts and depths; no volume)
    a = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    b = trimesh.creation.icosphere(subdivisions=3, radius=0.08)
    b.apply_translation([0.12, 0.0, 0.0])
    ta = (torch.tensor(a.vertices, dtype=torch.float32, device=device), torch.tensor(a.faces, device=device))
    tb = (torch.tensor(b.vertices, dtype=torch.float32, device=device), torch.tensor(b.faces, device=device))

    def reference():
        inside_ab = b.contains(a.vertices)
        inside_ba = a.contains(b.vertices)
        _, depth_ab, _ = trimesh.proximity.closest_point(b, a.vertices[inside_ab])
        _, depth_ba, _ = trimesh.proximity.closest_point(a, b.vertices[inside_ba])
        return inside_ab.sum(), inside_ba.sum(), depth_ab.max(), depth_ba.max()

    t = time_call(lambda: interpenetration(*ta, *tb, volume_samples=0), device, repeats=repeats)
    tr = time_call(reference, "cpu", repeats=1, warmup=0)
    items = len(a.vertices) + len(b.vertices)
    rows.append(BenchRow("interpenetration (counts+depth)", f"V={len(a.vertices)}+{len(b.vertices)}", items, t, "trimesh contains + closest_point", tr))
    samples = 32_768 if quick else 262_144
    t = time_call(lambda: interpenetration(*ta, *tb, volume_samples=samples), device, repeats=repeats)
    rows.append(BenchRow("interpenetration (+volume)", f"V={items} samples={samples}", samples, t, "-", None))

    # 4. fingertip K nearest: B frames × 5 fingertips × R region vertices
    B, P, V, R, k = (16, 5, 5023, 1500, 4) if quick else (256, 5, 5023, 1500, 4)
    g = torch.Generator().manual_seed(3)
    hand = (0.1 * torch.rand(B, P, 3, generator=g)).to(device)
    face = (0.1 * torch.rand(B, V, 3, generator=g)).to(device)
    region = torch.randperm(V, generator=g)[:R].to(device)
    t = time_call(lambda: region_nearest_vertices(hand, face, region, k=k), device, repeats=repeats)
    tr = time_call(lambda: torch.cdist(hand, face[:, region]).topk(k, dim=-1, largest=False), device, repeats=repeats)
    rows.append(BenchRow("region_knn (fingertip contact)", f"B={B} P={P} R={R} k={k}", B * P, t, "torch.cdist + topk", tr))
    t = time_call(lambda: fingertip_contact_loss(hand, face, region=region, k=k), device, repeats=repeats)
    rows.append(BenchRow("fingertip_contact_loss (fwd)", f"B={B} P={P} R={R} k={k}", B * P, t, "-", None))
    return rows


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    np.set_printoptions(precision=3)
    for row in cases(args.device, args.quick):
        ratio = "-" if row.ratio is None else f"{row.ratio:.1f}x"
        ref = "-" if row.reference_time_s is None else f"{row.reference_time_s * 1e3:.2f} ms"
        print(f"{row.op:36s} {row.size:28s} {row.time_s * 1e3:9.2f} ms  {row.items / row.time_s:12.0f}/s  ref {row.reference:34s} {ref:>12s}  {ratio}")
