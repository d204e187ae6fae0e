"""Empty-space skipping (warpavatar/avatar/occupancy.py): the march with an occupancy grid's
proxy finds the same surface as the full march, with fewer SDF evaluations; a stale grid's
margin grows with the change it saw; the avatar renders the same with and without it."""

import pytest
import torch

from warpavatar.avatar import AvatarConfig, FrameBatch, HeadAvatar, march_rays, ray_sphere_interval, sample_rays
from warpavatar.avatar.occupancy import OccupancyGrid
from warpavatar.camera import PinholeCamera
from warpavatar.models.procedural_head import build_procedural_head


def _two_balls(points, centre):
    """Union of two balls (1-Lipschitz) about each frame's centre [B, 3]; points [B, M, 3] m."""
    a = torch.linalg.norm(points - centre[:, None], dim=-1) - 0.06
    b = torch.linalg.norm(points - (centre[:, None] + torch.tensor([0.05, 0.03, 0.02], device=points.device)), dim=-1) - 0.03
    return torch.minimum(a, b)


def _rays(centre, count=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    B = centre.shape[0]
    origins = centre[:, None] + torch.tensor([0.0, 0.0, 0.5], device=centre.device)
    targets = centre[:, None] + (torch.rand(B, count, 3, generator=g).to(centre.device) - 0.5) * 0.25
    directions = torch.nn.functional.normalize(targets - origins, dim=-1)
    return origins.expand(B, count, 3).contiguous(), directions


def test_march_with_the_grid_finds_the_same_surface_with_fewer_evaluations(device):
    centre = torch.tensor([[0.0, 0.0, 0.0], [0.02, -0.01, 0.01]], device=device)
    radius = torch.tensor([0.15, 0.15], device=device)
    index = torch.tensor([3, 7], device=device)
    o, d = _rays(centre)
    near, far = ray_sphere_interval(o, d, centre, radius)
    calls = []

    def sdf(p):
        calls.append(p.shape[0] * p.shape[1])
        return _two_balls(p, centre)

    full = march_rays(sdf, o, d, near, far, steps=64, secant_steps=6)
    evaluated_full = sum(calls)
    grid = OccupancyGrid(24, refresh_every=4)
    grid.update(index, centre, radius, lambda p: _two_balls(p, centre))
    calls.clear()
    skipped = march_rays(sdf, o, d, near, far, steps=64, secant_steps=6, proxy=lambda p: grid.proxy(index, p))
    assert full.hit.sum() > 100 and (~full.hit).sum() > 50
    assert torch.equal(skipped.hit, full.hit)
    torch.testing.assert_close(skipped.t[full.hit], full.t[full.hit], atol=1e-6, rtol=0)
    assert sum(calls) < 0.5 * evaluated_full
    # proxies are bounds with the SDF's sign, never above its magnitude
    pts = o[:, :50, None] + torch.linspace(0, 0.8, 40, device=device)[None, None, :, None] * d[:, :50, None]
    pts = pts.reshape(2, -1, 3)
    value, skip = grid.proxy(index, pts)
    true = _two_balls(pts, centre)
    assert skip.any()
    assert (torch.sign(value[skip]) == torch.sign(true[skip])).all()
    assert (value[skip].abs() <= true[skip].abs() + 1e-7).all()


def test_a_grid_is_rebuilt_when_stale_and_its_margin_covers_the_change_seen():
    centre, radius, index = torch.zeros(1, 3), torch.tensor([0.15]), torch.tensor([0])
    grid = OccupancyGrid(16, refresh_every=3, lipschitz=1.0)
    calls = []

    def shrinking(p):
        calls.append(1)
        return torch.linalg.norm(p, dim=-1) - (0.06 - 0.004 * len(calls))

    grid.update(index, centre, radius, shrinking)
    base = grid.margin(0)
    assert base == pytest.approx(0.3 / 16 * 3**0.5 / 2)
    for _ in range(2):
        grid.tick()
        grid.update(index, centre, radius, shrinking)
    assert len(calls) == 1  # not yet stale
    grid.tick()
    grid.update(index, centre, radius, shrinking)
    assert len(calls) == 2
    assert grid.margin(0) == pytest.approx(base + 2 * 0.004, abs=1e-6)  # the radius moved 4 mm
    # a moved bounding sphere is a new grid at once
    grid.update(index, centre + 0.01, radius, shrinking)
    assert len(calls) == 3
    with pytest.raises(ValueError, match="resolution"):
        OccupancyGrid(1)


def test_the_avatar_renders_the_same_with_the_grid(device):
    torch.manual_seed(0)
    head = build_procedural_head()
    cfg = AvatarConfig.tiny(march_steps=32, latent_count=8)
    av = HeadAvatar(head, cfg).to(device)
    cam = PinholeCamera.look_at((0.0, 0.0, 0.6), (0.0, -0.02, 0.0), (0.0, 1.0, 0.0), width=24, height=24, fx=45.0)
    frame = FrameBatch(frame_index=torch.tensor([5]), cameras=[cam], pose=torch.zeros(1, 15), expression=torch.zeros(1, 10)).to(device)
    rays = sample_rays(frame)
    grid = OccupancyGrid(20)
    skipped = []
    proxy = grid.proxy
    grid.proxy = lambda index, p: skipped.append(proxy(index, p)[1].float().mean()) or proxy(index, p)
    with torch.no_grad():
        ref = av.render_rays(frame, rays)
        out = av.render_rays(frame, rays, occupancy=grid)
    assert sum(skipped) / len(skipped) > 0.5  # most march samples need no network
    assert ref["face_hit"].sum() > 50
    assert torch.equal(out["face_hit"], ref["face_hit"])
    hit = ref["face_hit"]
    torch.testing.assert_close(out["face_points"][hit], ref["face_points"][hit], atol=1e-6, rtol=0)
    torch.testing.assert_close(out["rgb"][hit], ref["rgb"][hit], atol=1e-5, rtol=0)
    assert 5 in grid._grids
