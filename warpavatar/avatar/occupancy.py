"""Empty-space skipping for the training march: a per-frame grid of the deformed SDF.

The march (:func:`~warpavatar.avatar.marching.march_rays`) samples every ray uniformly through
the frame's bounding sphere, and on the full preset that is where most of a step goes
(docs/fit.md, "Speed on a GPU"): almost all of those samples lie far from the surface. This grid
keeps, per training frame, the deformed SDF [m] at the centres of G³ cells over the cube around
the frame's bounding sphere. A sample in a cell whose centre value exceeds the cell's margin
cannot be near the surface, and its sign is the centre's:

    |f(x) − f(c)| <= L |x − c| <= L h √3 / 2   (L: the SDF's Lipschitz bound, h: the cell edge)

so the march takes the proxy f(c) − sign(f(c)) · margin there (a bound of the true value, with
its sign) instead of evaluating the networks, and finds the same first crossing. The margin is
``lipschitz`` × the half-diagonal plus twice the largest change of the grid's values seen at the
frame's last refresh (the weights move between refreshes); a frame's grid is rebuilt when it is
``refresh_every`` training steps old (:meth:`tick` counts them).

It is keyed by the training sequence's frame index and belongs to the trainer: a render of other
poses under the same index (``animate``) must not use it.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

__all__ = ["OccupancyGrid"]


class OccupancyGrid:
    """Per-frame grids of the deformed SDF, for :func:`~warpavatar.avatar.marching.march_rays`'s
    ``proxy``.

    Args:
        resolution: cells per side G (>= 2).
        refresh_every: rebuild a frame's grid when it is this many :meth:`tick` calls old (>= 1).
        lipschitz: the bound L assumed for the SDF's gradient norm (an eikonal-trained SDF is
            close to 1; the default leaves room for more).
    """

    def __init__(self, resolution: int = 48, *, refresh_every: int = 16, lipschitz: float = 2.0):
        if resolution < 2 or refresh_every < 1 or not lipschitz > 0:
            raise ValueError(f"resolution >= 2, refresh_every >= 1, lipschitz > 0: got {resolution}, {refresh_every}, {lipschitz}")
        self.resolution = int(resolution)
        self.refresh_every = int(refresh_every)
        self.lipschitz = float(lipschitz)
        self.clock = 0
        self._grids: dict[int, dict] = {}  # frame index -> values [G, G, G], lo [3], edge, drift, built

    def tick(self) -> None:
        """One training step has passed (the networks moved)."""
        self.clock += 1

    def _cell_centres(self, lo: torch.Tensor, edge: torch.Tensor) -> torch.Tensor:
        G = self.resolution
        i = torch.arange(G, dtype=lo.dtype, device=lo.device) + 0.5
        grid = torch.stack(torch.meshgrid(i, i, i, indexing="ij"), -1).reshape(-1, 3)  # [G³, 3]
        return lo[:, None, :] + grid[None] * edge[:, None, None]

    def update(self, frame_index: torch.Tensor, center: torch.Tensor, radius: torch.Tensor, sdf_fn: Callable) -> None:
        """Rebuild the grids of the frames (``frame_index`` [B], bounding spheres ``center``
        [B, 3], ``radius`` [B]) that are missing, stale or whose sphere moved; ``sdf_fn(points
        [B, M, 3]) -> [B, M]`` [m] the frames' deformed SDF (called on all B frames at once)."""
        keys = [int(k) for k in frame_index.tolist()]
        lo = (center - radius[:, None]).detach()
        edge = (2.0 * radius / self.resolution).detach()
        stale = []
        for b, k in enumerate(keys):
            g = self._grids.get(k)
            if (g is None or self.clock - g["built"] >= self.refresh_every or not torch.equal(g["lo"], lo[b])
                    or not torch.equal(g["edge"], edge[b])):
                stale.append(b)
        if not stale:
            return
        with torch.no_grad():
            values = sdf_fn(self._cell_centres(lo, edge)).detach()  # [B, G³]
        G = self.resolution
        for b in stale:
            k = keys[b]
            old = self._grids.get(k)
            v = values[b].reshape(G, G, G).to(torch.float32)
            drift = 0.0
            if old is not None and torch.equal(old["lo"], lo[b]) and torch.equal(old["edge"], edge[b]):
                drift = float((v - old["values"]).abs().max())
            self._grids[k] = dict(values=v, lo=lo[b].clone(), edge=edge[b].clone(), drift=drift, built=self.clock)

    def margin(self, frame_index: int) -> float:
        """[m] how far a cell's centre value must exceed zero for its samples to be skipped."""
        g = self._grids[int(frame_index)]
        return self.lipschitz * float(g["edge"]) * math.sqrt(3.0) / 2.0 + 2.0 * g["drift"]

    def proxy(self, frame_index: torch.Tensor, points: torch.Tensor):
        """For points [B, M, 3] of the frames: (proxy values [B, M] m, skip [B, M] bool). Where
        ``skip``, the point's cell is clear of the surface and the value bounds the SDF there
        with its sign; points outside the grid's cube, or of a frame without a grid, are not
        skipped."""
        B, M, _ = points.shape
        values = torch.empty(B, M, dtype=points.dtype, device=points.device)
        skip = torch.zeros(B, M, dtype=torch.bool, device=points.device)
        G = self.resolution
        for b, k in enumerate(frame_index.tolist()):
            g = self._grids.get(int(k))
            if g is None:
                values[b] = 0.0
                continue
            cell = torch.floor((points[b] - g["lo"]) / g["edge"]).long()  # [M, 3]
            inside = ((cell >= 0) & (cell < G)).all(-1)
            cell = cell.clamp_(0, G - 1)
            f = g["values"][cell[:, 0], cell[:, 1], cell[:, 2]].to(points.dtype)
            m = self.margin(int(k))
            skip[b] = (f.abs() > m) & inside
            values[b] = f - torch.sign(f) * m
        return values, skip
