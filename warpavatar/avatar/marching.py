"""Ray marching of an implicit surface and the implicit-differentiation trick.

1. :func:`ray_sphere_interval` gives each ray its [near, far] range inside a bounding sphere.
2. :func:`march_rays` (no gradient) samples the SDF uniformly along every ray, finds the first
   outside-to-inside sign change and refines it with secant (regula falsi) steps.
3. :func:`implicit_surface_points` turns the found points into points that are differentiable
   w.r.t. whatever the SDF depends on (network weights, a radius, ...): for f(x0) = 0 along the
   ray x0 + t d, the implicit function theorem gives dt = −df / (∇f · d), so
   x = x0 − d · f(x0) / (∇f(x0) · d) with the denominator detached has the right value (x0, as
   f(x0) = 0) and the right first derivative (IDR, Yariv et al. 2020; IMavatar).

The SDF is any callable ``sdf_fn(points [B, M, 3]) -> [B, M]`` (negative inside), in the
points' units; rays are batched as [B, R].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

__all__ = ["MarchResult", "ray_sphere_interval", "march_rays", "implicit_surface_points"]


@dataclass
class MarchResult:
    """Per ray, shapes [B, R]: ``t`` ray parameter of the surface point (hit rays) or of the
    sample with the smallest SDF (missed rays); ``hit`` bool; ``sdf_min`` the smallest sampled SDF
    (of a hit ray: up to its first crossing). All detached."""

    t: torch.Tensor
    hit: torch.Tensor
    sdf_min: torch.Tensor

    def points(self, origins: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """Points o + t d [B, R, 3]."""
        return origins + self.t[..., None] * directions


def ray_sphere_interval(origins: torch.Tensor, directions: torch.Tensor, center: torch.Tensor, radius: torch.Tensor):
    """[near, far] of rays o + t d (d unit) inside spheres, shapes [B, R].

    origins, directions [B, R, 3]; center [B, 3]; radius [B]. Rays that miss get
    near = far = the parameter of their closest approach to the centre; near is clamped at 0.
    """
    oc = center[:, None, :] - origins
    b = (oc * directions).sum(-1)
    disc = b * b - (oc * oc).sum(-1) + radius[:, None] ** 2
    half = torch.sqrt(torch.clamp(disc, min=0.0))
    near = torch.clamp(b - half, min=0.0)
    far = torch.clamp(b + half, min=0.0)
    return near, far


# Samples per ray evaluated in one network pass while marching. Rays whose first crossing is
# found stop taking samples at the next block boundary, so a hit ray costs about its crossing
# index (rounded up to a block) instead of all ``steps`` samples; rays that never cross are
# sampled in full, as their min-SDF sample is needed. Each block costs one host sync (the
# count of rays still marching); 16 keeps those few while saving ~1/3 of the samples on the
# CPU. On a GPU the passes' launches and syncs cost more than the samples they skip (one H100,
# full preset: the march took 84 ms in blocks of 16, 62 ms in one pass), so there the march
# takes all samples in one pass.
_MARCH_BLOCK = 16


def _march_block(device: torch.device, steps: int) -> int:
    return steps if device.type == "cuda" else _MARCH_BLOCK


class _RaySubset:
    """The rays selected by ``rays`` [B, R] bool, for evaluating ``sdf_fn`` on them only.

    The selected rays are moved to the front of each frame (a stable sort keeps their order) and
    the frames padded to the largest count with unselected rays, whose values are discarded:
    ``sdf_fn`` keeps its [B, M, 3] per-frame batching. Building one costs a host sync (the count).
    """

    def __init__(self, rays: torch.Tensor):
        B, R = rays.shape
        self.rays = rays
        counts = rays.sum(1)
        self.count = int(counts.max()) if B > 0 and R > 0 else 0
        self.every = self.count == R
        if 0 < self.count < R:
            self.order = torch.argsort((~rays).to(torch.uint8), dim=1, stable=True)[:, : self.count]  # [B, M]
            self.valid = torch.arange(self.count, device=rays.device)[None, :] < counts[:, None]

    def sdf(self, sdf_fn, origins: torch.Tensor, directions: torch.Tensor, t: torch.Tensor, fill: float) -> torch.Tensor:
        """``sdf_fn`` at o + t d (t [B, R, k]) of the selected rays; ``fill`` on the others."""
        B, R, k = t.shape
        if self.count == 0:
            return torch.full((B, R, k), fill, dtype=origins.dtype, device=origins.device)
        if self.every:
            pts = origins[:, :, None, :] + t[..., None] * directions[:, :, None, :]
            f = sdf_fn(pts.reshape(B, R * k, 3)).reshape(B, R, k).to(origins.dtype)
            return f.masked_fill(~self.rays[..., None], fill)
        M = self.count
        o = torch.gather(origins, 1, self.order[..., None].expand(-1, -1, 3))
        d = torch.gather(directions, 1, self.order[..., None].expand(-1, -1, 3))
        ts = torch.gather(t, 1, self.order[..., None].expand(-1, -1, k))
        pts = o[:, :, None, :] + ts[..., None] * d[:, :, None, :]
        f = sdf_fn(pts.reshape(B, M * k, 3)).reshape(B, M, k).to(origins.dtype)
        f = torch.where(self.valid[..., None], f, torch.full_like(f, fill))
        out = torch.full((B, R, k), fill, dtype=origins.dtype, device=origins.device)
        return out.scatter_(1, self.order[..., None].expand(-1, -1, k), f)


@torch.no_grad()
def march_rays(
    sdf_fn: Callable[[torch.Tensor], torch.Tensor],
    origins: torch.Tensor,
    directions: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    *,
    steps: int,
    secant_steps: int,
    proxy: Callable[[torch.Tensor], tuple] | None = None,
    refine: int = 0,
) -> MarchResult:
    """First outside-to-inside crossing of ``sdf_fn`` along each ray.

    Args:
        sdf_fn: points [B, M, 3] -> signed distance [B, M] (negative inside). Its value at a
            point must not depend on the other points of the call (it is called on subsets).
        origins, directions: rays [B, R, 3] (directions need not be unit; t is in their units).
        near, far: sampling range per ray [B, R].
        steps: uniform samples per ray (>= 2), endpoints included.
        secant_steps: regula-falsi refinements inside the first bracket.
        proxy: empty-space skipping (:class:`~warpavatar.avatar.occupancy.OccupancyGrid`):
            ``proxy(points [B, M, 3]) -> (values [B, M], skip [B, M] bool)``; where ``skip``, the
            value stands for the SDF (it must have the SDF's sign and not exceed its magnitude)
            and ``sdf_fn`` is not called. The crossing found is the same; the ends of its bracket
            are evaluated by ``sdf_fn`` before the secant steps.
        refine: with K >= 2, the first bracket is cut into K equal parts, their K − 1 inner
            points evaluated in one pass, and the secant steps start from the first sign change
            among them (a K-fold narrower bracket for one evaluation); 0 or 1: off.

    Returns:
        :class:`MarchResult`. A ray counts as a hit when some sample pair goes from f > 0 to
        f <= 0; a ray starting inside (f(near) <= 0) is a miss (the camera is never inside).

    The samples are taken in blocks of ``_MARCH_BLOCK`` per ray (on CUDA: all in one block) and
    a ray stops once its first crossing is bracketed (samples beyond it cannot change the result); a ray with an empty
    range (near = far: all its samples are one point) is evaluated once. ``sdf_min`` of a hit
    ray is therefore the smallest SDF of the samples up to its first crossing.
    """
    if steps < 2:
        raise ValueError(f"steps: expected >= 2, got {steps}")
    B, R = origins.shape[:2]
    frac = torch.linspace(0.0, 1.0, steps, dtype=origins.dtype, device=origins.device)
    t = near[..., None] + (far - near)[..., None] * frac  # [B, R, S]
    ranged = far > near
    # an empty range: every sample is the same point, so one value fills the row (same min,
    # same arg-min 0 as sampling it `steps` times)
    f0 = _RaySubset(~ranged).sdf(sdf_fn, origins, directions, t[..., :1], float("inf"))
    f = f0.expand(B, R, steps).clone()
    marching = ranged.clone()
    # samples whose value is the proxy's bound (with a proxy only)
    proxied = None if proxy is None else torch.zeros(B, R, steps, dtype=torch.bool, device=origins.device)
    block_size = _march_block(origins.device, steps)
    for s0 in range(0, steps, block_size):
        s1 = min(steps, s0 + block_size)
        if proxy is None:
            block = _RaySubset(marching).sdf(sdf_fn, origins, directions, t[..., s0:s1], float("inf"))
        else:
            k = s1 - s0
            pts = (origins[:, :, None, :] + t[..., s0:s1, None] * directions[:, :, None, :]).reshape(B, R * k, 3)
            value, skip = proxy(pts)
            active = marching[..., None].expand(B, R, k).reshape(B, R * k)
            skip = skip & active
            block = torch.where(skip, value.to(origins.dtype), _evaluate_points(sdf_fn, pts, active & ~skip, float("inf"))).reshape(B, R, k)
            proxied[..., s0:s1] = skip.reshape(B, R, k)
        f[..., s0:s1] = torch.where(marching[..., None], block, f[..., s0:s1])
        if s1 < steps:
            lo = max(0, s0 - 1)  # the pair across the block boundary counts too
            found = ((f[..., lo : s1 - 1] > 0) & (f[..., lo + 1 : s1] <= 0)).any(-1)
            marching = marching & ~found
    return _first_crossing(sdf_fn, origins, directions, t, f, ranged, secant_steps, proxied, refine)


def _evaluate_points(sdf_fn, points: torch.Tensor, mask: torch.Tensor, fill: float) -> torch.Tensor:
    """``sdf_fn`` at the points [B, N, 3] where ``mask`` [B, N]; ``fill`` elsewhere. The selected
    points go to the front of each frame, padded to the largest count (one host sync)."""
    B, N, _ = points.shape
    counts = mask.sum(1)
    M = int(counts.max()) if B > 0 and N > 0 else 0
    out = torch.full((B, N), fill, dtype=points.dtype, device=points.device)
    if M == 0:
        return out
    order = torch.argsort((~mask).to(torch.uint8), dim=1, stable=True)[:, :M]  # [B, M]
    valid = torch.arange(M, device=points.device)[None, :] < counts[:, None]
    f = sdf_fn(torch.gather(points, 1, order[..., None].expand(-1, -1, 3))).to(points.dtype)
    return out.scatter_(1, order, torch.where(valid, f, torch.full_like(f, fill)))


def _first_crossing(sdf_fn, origins, directions, t, f, ranged, secant_steps, proxied=None, refine=0) -> MarchResult:
    """The result of sampled rays: samples t and values f [B, R, S], ``ranged`` [B, R] (rays with
    a non-empty range); the first f > 0 → f <= 0 pair of each ranged ray is refined by
    :func:`_secant`, the others keep their min-SDF sample. ``proxied`` [B, R, S]: samples whose
    value is a bound, not the SDF; a bracket end among them is evaluated first."""
    crossing = (f[..., :-1] > 0) & (f[..., 1:] <= 0)  # [B, R, S-1]
    hit = crossing.any(-1) & ranged
    # index of the first crossing: argmax of a bool picks the first True
    first = torch.argmax(crossing.to(torch.uint8), dim=-1)  # [B, R]
    t_lo = torch.gather(t, -1, first[..., None])[..., 0]
    t_hi = torch.gather(t, -1, first[..., None] + 1)[..., 0]
    f_lo = torch.gather(f, -1, first[..., None])[..., 0]
    f_hi = torch.gather(f, -1, first[..., None] + 1)[..., 0]
    if proxied is not None:
        for tt, ff, idx in ((t_lo, f_lo, first), (t_hi, f_hi, first + 1)):
            redo = hit & torch.gather(proxied, -1, idx[..., None])[..., 0]
            exact = _RaySubset(redo).sdf(sdf_fn, origins, directions, tt[..., None], 1.0)[..., 0].to(ff.dtype)
            ff.copy_(torch.where(redo, exact, ff))
    if refine >= 2:
        t_lo, t_hi, f_lo, f_hi = _refine_bracket(sdf_fn, origins, directions, t_lo, t_hi, f_lo, f_hi, int(refine), hit)
    sdf_min, arg_min = f.min(-1)
    t_min = torch.gather(t, -1, arg_min[..., None])[..., 0]
    t_hit = _secant(sdf_fn, origins, directions, t_lo, t_hi, f_lo, f_hi, secant_steps, hit)
    return MarchResult(t=torch.where(hit, t_hit, t_min), hit=hit, sdf_min=sdf_min)


def _refine_bracket(sdf_fn, origins, directions, t_lo, t_hi, f_lo, f_hi, parts: int, active):
    """The bracket [t_lo, t_hi] of each ``active`` ray cut into ``parts`` equal parts, the inner
    points evaluated in one pass; returns the first part whose ends go from f > 0 to f <= 0
    (one exists: f_lo > 0 >= f_hi). Inactive rays keep their bracket."""
    frac = torch.arange(1, parts, dtype=t_lo.dtype, device=t_lo.device) / parts
    t_in = t_lo[..., None] + (t_hi - t_lo)[..., None] * frac  # [B, R, parts - 1]
    f_in = _RaySubset(active).sdf(sdf_fn, origins, directions, t_in, 1.0).to(f_lo.dtype)
    ts = torch.cat([t_lo[..., None], t_in, t_hi[..., None]], -1)
    fs = torch.cat([f_lo[..., None], f_in, f_hi[..., None]], -1)
    first = torch.argmax(((fs[..., :-1] > 0) & (fs[..., 1:] <= 0)).to(torch.uint8), dim=-1)[..., None]
    lo, hi = first, first + 1
    return (torch.where(active, torch.gather(ts, -1, lo)[..., 0], t_lo), torch.where(active, torch.gather(ts, -1, hi)[..., 0], t_hi),
            torch.where(active, torch.gather(fs, -1, lo)[..., 0], f_lo), torch.where(active, torch.gather(fs, -1, hi)[..., 0], f_hi))


def _secant(sdf_fn, origins, directions, t_lo, t_hi, f_lo, f_hi, iterations, active):
    """Regula falsi with the Illinois modification (halve the stale end's value), so that a
    convex or concave f along the ray still shrinks the bracket from both sides."""
    B, R = t_lo.shape
    side = torch.zeros_like(t_lo)  # +1 last moved lo, -1 last moved hi
    t_mid = t_lo
    # only the active rays' values are used (the others return t_lo, which the caller drops):
    # evaluate those alone; the others get f = 1, a finite placeholder
    subset = _RaySubset(active) if iterations > 0 else None
    for _ in range(iterations):
        denom = f_hi - f_lo
        safe = torch.where(denom.abs() > 0, denom, torch.ones_like(denom))
        t_mid = torch.where(denom.abs() > 0, t_lo - f_lo * (t_hi - t_lo) / safe, 0.5 * (t_lo + t_hi))
        f_mid = subset.sdf(sdf_fn, origins, directions, t_mid[..., None], 1.0)[..., 0].to(t_lo.dtype)
        outside = f_mid > 0
        # move the end with the same sign; halve the other end's value when it is kept twice
        f_hi = torch.where(outside & (side > 0), 0.5 * f_hi, f_hi)
        f_lo = torch.where(~outside & (side < 0), 0.5 * f_lo, f_lo)
        t_lo = torch.where(outside, t_mid, t_lo)
        f_lo = torch.where(outside, f_mid, f_lo)
        t_hi = torch.where(outside, t_hi, t_mid)
        f_hi = torch.where(outside, f_hi, f_mid)
        side = torch.where(outside, torch.ones_like(side), -torch.ones_like(side))
        # an exact zero ends the search for that ray
        done = f_mid == 0
        t_lo = torch.where(done, t_mid, t_lo)
        t_hi = torch.where(done, t_mid, t_hi)
    if iterations == 0:
        denom = f_hi - f_lo
        safe = torch.where(denom.abs() > 0, denom, torch.ones_like(denom))
        t_mid = t_lo - f_lo * (t_hi - t_lo) / safe
    return torch.where(active, t_mid, t_lo)


def implicit_surface_points(points: torch.Tensor, directions: torch.Tensor, sdf: torch.Tensor, sdf_gradient: torch.Tensor) -> torch.Tensor:
    """Differentiable surface points x = x0 − d · f(x0) / (∇f(x0) · d), denominator detached.

    Args:
        points: x0 on the surface found by marching [..., 3] (treated as a constant).
        directions: ray directions d [..., 3].
        sdf: f(x0) [...] carrying the graph to the parameters (≈ 0 in value).
        sdf_gradient: ∇_x f(x0) [..., 3] (used detached).

    Returns:
        [..., 3] points equal to x0 up to f(x0) whose derivative w.r.t. the SDF's parameters is
        the surface's implicit derivative along the ray.
    """
    denom = (sdf_gradient.detach() * directions).sum(-1)
    # grazing rays: keep the sign, bound the magnitude, so the step stays finite
    eps = 1e-6
    denom = torch.where(denom.abs() < eps, torch.where(denom < 0, -eps, eps) * torch.ones_like(denom), denom)
    return points.detach() - directions * (sdf / denom)[..., None]
