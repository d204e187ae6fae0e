"""Head avatar core: networks, ray marching + implicit differentiation, deformation, losses."""

import copy
import dataclasses
import math

import pytest
import torch
import trimesh

from warpavatar.avatar import LABEL_FACE, LABEL_HAND, AvatarConfig, FrameBatch, GeometryNetwork, HandAvatar, HeadAvatar, PositionalEncoding, RayBatch, TemplateResidualGeometry, implicit_surface_points, inverse_deform, march_rays, ray_sphere_interval, sample_rays
from warpavatar.camera import PinholeCamera
from warpavatar.errors import UserError
from warpavatar.models.procedural_head import build_procedural_head
from warpavatar.ops.lbs import skin_points
from warpavatar.ops.raycast import render


@pytest.fixture(autouse=True)
def _one_thread():
    # tiny networks: thread start-up and contention on a shared machine cost more than they save
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def head():
    return build_procedural_head()


def _camera(size=32, fx=60.0):
    return PinholeCamera.look_at((0.0, 0.0, 0.6), (0.0, -0.02, 0.0), (0.0, 1.0, 0.0), width=size, height=size, fx=fx * size / 32)


def _sphere_hand(center, radius):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    verts = torch.tensor(mesh.vertices, dtype=torch.float32) + torch.tensor(center, dtype=torch.float32)
    return verts, torch.tensor(mesh.faces, dtype=torch.long)


def _frame(head, cam, *, expression=10, hand_vertices=None, image=True):
    kw = {}
    if image:
        with torch.no_grad():
            out = head(pose=torch.zeros(1, 15))
            r = render([(out.vertices, head.faces)], cam)
        kw = dict(image=(0.5 + 0.5 * r.normal).clamp(0, 1) * r.mask[..., None], face_mask=r.mask, hand_mask=torch.zeros_like(r.mask))
    return FrameBatch(
        frame_index=torch.zeros(1, dtype=torch.long), cameras=[cam], pose=torch.zeros(1, 15),
        expression=torch.zeros(1, expression), hand_vertices=None if hand_vertices is None else hand_vertices[None], **kw,
    )  # fmt: skip


# ---------------------------------------------------------------------------------------- networks


def test_positional_encoding_shapes_and_values():
    pe = PositionalEncoding(3, 4)
    x = torch.randn(2, 5, 3)
    y = pe(x)
    assert pe.out_dim == 27 and y.shape == (2, 5, 27)
    assert torch.equal(y[..., :3], x)
    # band k, coordinate c: sin at 3 + 6k + c, cos at 3 + 6k + 3 + c
    for k in range(4):
        assert torch.allclose(y[..., 3 + 6 * k : 6 + 6 * k], torch.sin(2.0**k * x), atol=1e-6)
        assert torch.allclose(y[..., 6 + 6 * k : 9 + 6 * k], torch.cos(2.0**k * x), atol=1e-6)
    assert torch.equal(PositionalEncoding(3, 0)(x), x)
    with pytest.raises(ValueError, match="x: expected shape"):
        pe(torch.zeros(4, 2))


@pytest.mark.parametrize("seed", [0, 1])
def test_geometry_init_is_a_sphere(seed):
    torch.manual_seed(seed)
    r = 0.5
    net = GeometryNetwork(width=512, depth=8, skip=(4,), frequencies=6, feature_dim=8, radius=r)
    dirs = torch.nn.functional.normalize(torch.randn(200, 3), dim=-1)
    radii = torch.linspace(0.05, 2.0, 60) * r
    with torch.no_grad():
        sdf, feat = net(dirs[:, None] * radii[None, :, None])
    assert sdf.shape == (200, 60) and feat.shape == (200, 60, 8)
    band = (radii > 0.5 * r) & (radii < 1.5 * r)
    err = (sdf - (radii - r))[:, band]
    assert err.mean().abs() < 0.03 * r  # no radial bias
    assert err.abs().mean() < 0.15 * r  # sphere up to finite-width fluctuations
    assert (sdf[:, 0] < 0).all() and (sdf[:, -1] > 0).all()  # inside at the centre, outside at 2r
    crossing = radii[(sdf > 0).float().argmax(1)]
    assert (crossing - r).abs().max() < 0.4 * r


def _residual_geometry(head, seed=0):
    torch.manual_seed(seed)
    verts = head.v_template.float()
    center = 0.5 * (verts.min(0).values + verts.max(0).values)
    rho = 1.25 * float((verts - center).norm(dim=-1).max())
    return TemplateResidualGeometry((verts - center) / rho, head.faces, width=32, depth=3, skip=(1,), frequencies=3, feature_dim=4)


def test_template_residual_geometry_starts_on_the_template_sdf(head):
    net = _residual_geometry(head)
    mesh = trimesh.Trimesh(net.template_vertices.numpy(), net.template_faces.numpy(), process=False)
    gen = torch.Generator().manual_seed(3)
    near = torch.as_tensor(mesh.sample(300, seed=4), dtype=torch.float32) + 0.03 * torch.randn(300, 3, generator=gen)
    far = torch.rand(200, 3, generator=gen) * 2.0 - 1.0
    u = torch.cat([near, far]).requires_grad_(True)
    f, feature = net(u)
    assert feature.shape == (500, 4)
    # trimesh: positive inside, an independent closest-point and containment test
    reference = -trimesh.proximity.signed_distance(mesh, u.detach().numpy())
    assert float((f.detach() - torch.as_tensor(reference, dtype=torch.float32)).abs().max()) < 1e-5
    # ∇f = the unit direction from the closest point (outside; into the point inside)
    closest, distance, _ = trimesh.proximity.closest_point(mesh, u.detach().numpy())
    (grad,) = torch.autograd.grad(f.sum(), u, create_graph=True)
    direction = torch.as_tensor((u.detach().numpy() - closest) / distance[:, None], dtype=torch.float32) * torch.sign(f.detach())[:, None]
    keep = torch.as_tensor(distance > 1e-3)
    assert float((grad.detach() - direction)[keep].norm(dim=-1).max()) < 1e-3
    # the eikonal term is satisfied at the start and differentiable again
    assert float((grad.detach().norm(dim=-1) - 1.0).abs().max()) < 1e-5
    with torch.no_grad():
        assert float(net.sdf(net.template_vertices).abs().max()) < 1e-6


def test_template_residual_uses_the_pseudo_normal_sign_on_a_closed_template(head):
    from warpavatar.ops.mesh_sdf import is_closed_surface

    assert is_closed_surface(head.faces) and _residual_geometry(head).sign == "normal"


def test_template_residual_eikonal_gradient_matches_finite_differences(head):
    net = _residual_geometry(head, seed=1)
    with torch.no_grad():  # move r off zero, so the eikonal term has something to pull
        net.residual.output.weight[0].normal_(0.0, 0.05)
    u = torch.rand(64, 3, generator=torch.Generator().manual_seed(5)) * 1.6 - 0.8
    weight = net.residual.layers[1].weight
    direction = torch.randn(weight.shape, generator=torch.Generator().manual_seed(6))

    def eikonal():
        x = u.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(net.sdf(x).sum(), x, create_graph=True)
        return ((g.norm(dim=-1) - 1.0) ** 2).mean()

    loss = eikonal()
    (analytic,) = torch.autograd.grad(loss, weight)
    h = 1e-3
    with torch.no_grad():
        weight += h * direction
    plus = float(eikonal().detach())
    with torch.no_grad():
        weight -= 2 * h * direction
    minus = float(eikonal().detach())
    with torch.no_grad():
        weight += h * direction
    fd = (plus - minus) / (2 * h)
    exact = float((analytic * direction).sum())
    assert abs(exact) > 1e-4
    assert abs(fd - exact) < 2e-2 * abs(exact)


def test_template_residual_avatar_round_trips_its_template(head):
    config = AvatarConfig.tiny(geometry_template_residual=True)
    shifted = head.v_template.float() * 1.03
    trained = HeadAvatar(head, config, canonical_template=shifted)
    probe = trained.center + torch.randn(200, 3, generator=torch.Generator().manual_seed(2)) * 0.05
    before = trained.canonical_sdf(probe).detach()
    loaded = HeadAvatar(head, config)  # built on the plain template, as before a checkpoint is read
    assert float((loaded.canonical_sdf(probe).detach() - before).abs().max()) > 1e-3
    loaded.load_state_dict(copy.deepcopy(trained.state_dict()))
    assert torch.allclose(loaded.canonical_sdf(probe).detach(), before, atol=1e-6)
    with pytest.raises(ValueError, match="canonical_template: expected shape"):
        HeadAvatar(head, config, canonical_template=shifted[:10])


# ---------------------------------------------------------------------------------------- marching


def test_march_secant_and_implicit_gradient_on_analytic_sphere():
    dt = torch.float64
    c = torch.tensor([0.01, -0.02, 0.0], dtype=dt)
    radius = torch.tensor(0.1, dtype=dt, requires_grad=True)
    o = torch.tensor([0.0, 0.0, 0.6], dtype=dt).expand(1, 64, 3).contiguous()
    target = c + 0.08 * (torch.rand(64, 3, dtype=dt) - 0.5)
    d = torch.nn.functional.normalize(target - o[0], dim=-1)[None]
    near, far = ray_sphere_interval(o, d, c[None], torch.tensor([0.2], dtype=dt))

    def sdf_fn(p):
        return (p - c).norm(dim=-1) - radius.detach()

    res = march_rays(sdf_fn, o, d, near, far, steps=24, secant_steps=8)
    assert res.hit.all()
    # analytic first intersection
    oc = c - o
    b = (oc * d).sum(-1)
    root = torch.sqrt(b * b - (oc * oc).sum(-1) + radius.detach() ** 2)
    t_true = b - root
    assert (res.t - t_true).abs().max() < 1e-4
    # implicit differentiation of the hit point w.r.t. the radius
    x0 = res.points(o, d)
    f = (x0 - c).norm(dim=-1) - radius
    grad = (x0 - c) / (x0 - c).norm(dim=-1, keepdim=True)
    x = implicit_surface_points(x0, d, f, grad)
    assert torch.allclose(x, x0, atol=1e-6)
    t_of_x = ((x - o) * d).sum(-1)
    (dt_dr,) = torch.autograd.grad(t_of_x.sum(), radius, retain_graph=True)
    # per ray dt/dr = -r / root; check the sum and one ray on its own
    assert torch.allclose(dt_dr, (-radius.detach() / root).sum(), rtol=1e-5)
    (one,) = torch.autograd.grad(((x[0, 3] - o[0, 3]) * d[0, 3]).sum(), radius)
    assert torch.allclose(one, -radius.detach() / root[0, 3], rtol=1e-5)


def test_march_bracket_refinement_finds_the_same_hits_in_fewer_evaluations():
    # AvatarConfig.march_refine: the first bracket cut into K parts in one pass, then the secant
    # steps; on the analytic sphere 8 parts and 2 steps (3 SDF calls after the samples, not 8)
    # land within 1e-8 m of the first intersection (measured 2.6e-9; 8 secant steps 7e-16)
    dt = torch.float64
    c = torch.tensor([0.01, -0.02, 0.0], dtype=dt)
    r = 0.1
    o = torch.tensor([0.0, 0.0, 0.6], dtype=dt).expand(1, 64, 3).contiguous()
    d = torch.nn.functional.normalize(c + 0.08 * (torch.rand(64, 3, dtype=dt) - 0.5) - o[0], dim=-1)[None]
    near, far = ray_sphere_interval(o, d, c[None], torch.tensor([0.2], dtype=dt))
    calls = []

    def sdf_fn(p):
        calls.append(p.shape[1])
        return (p - c).norm(dim=-1) - r

    oc = c - o
    b = (oc * d).sum(-1)
    t_true = b - torch.sqrt(b * b - (oc * oc).sum(-1) + r * r)
    plain = march_rays(sdf_fn, o, d, near, far, steps=24, secant_steps=8)
    plain_calls, calls[:] = len(calls), []
    refined = march_rays(sdf_fn, o, d, near, far, steps=24, secant_steps=2, refine=8)
    assert refined.hit.all() and plain.hit.all()
    assert (refined.t - t_true).abs().max() < 1e-8 and (plain.t - t_true).abs().max() < 1e-9
    assert len(calls) == plain_calls - 5
    # a bracket that holds two surfaces (a 8 mm plate 2.6 cm in front of a ball, samples 5 cm
    # apart): the refined march stops at the plate's front, the first crossing along the ray
    o1 = torch.tensor([[[0.0, 0.0, 0.3]]], dtype=dt)
    d1 = torch.tensor([[[0.0, 0.0, -1.0]]], dtype=dt)

    def plate_and_ball(p):
        return torch.minimum((p[..., 2] - 0.12).abs() - 0.004, p.norm(dim=-1) - 0.1)

    near1, far1 = torch.tensor([[0.15]], dtype=dt), torch.tensor([[0.2015]], dtype=dt)  # z from 0.15 down to 0.0985
    res = march_rays(plate_and_ball, o1, d1, near1, far1, steps=2, secant_steps=4, refine=8)
    assert res.hit.all() and abs(float(res.t[0, 0]) - (0.3 - 0.124)) < 1e-9


def test_march_misses_and_min_sdf():
    o = torch.zeros(1, 2, 3)
    d = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]])
    c = torch.tensor([0.0, 0.0, 1.0])
    near, far = ray_sphere_interval(o, d, c[None], torch.tensor([0.5]))
    res = march_rays(lambda p: (p - c).norm(dim=-1) - 0.2, o, d, near, far, steps=16, secant_steps=4)
    assert res.hit.tolist() == [[True, False]]
    assert abs(float(res.t[0, 0]) - 0.8) < 1e-4


# ---------------------------------------------------------------------------------------- deformation


def test_inverse_deform_recovers_skinned_points(head):
    torch.manual_seed(0)
    ids = torch.randperm(head.vertex_count)[:300]
    x = head.v_template[ids][None]
    w = head.lbs_weights[ids][None]
    pose = 0.2 * torch.randn(1, 15)
    transforms = head(pose=pose).transforms
    x_d = skin_points(x, w, transforms)
    assert (x_d - x).abs().max() > 1e-3  # the pose does move the points
    offsets = 0.003 * torch.randn(1, 300, 3)
    x_back = inverse_deform(skin_points(x + offsets, w, transforms), w, transforms, offsets)
    assert torch.allclose(inverse_deform(x_d, w, transforms, None), x, atol=2e-6)
    assert torch.allclose(x_back, x, atol=2e-6)


class _ModelFieldsDeformer(torch.nn.Module):
    """Stands in for the deformation network: returns the head model's own fields at given vertices."""

    def __init__(self, avatar, ids):
        super().__init__()
        m = avatar.head_model
        rho = avatar.norm_radius
        self.E = m.exprdirs[ids][:, :, : avatar.expression_count].permute(0, 2, 1)[None] / rho
        self.P = m.posedirs.reshape(-1, m.vertex_count, 3).permute(1, 0, 2)[ids][None] / rho
        self.W = m.lbs_weights[ids][None]

    def forward(self, u, cond):
        return self.E, self.P, self.W


def test_canonicalize_inverts_the_head_model(head):
    """With the model's own E, P, W and B_N = 0, x_c of the posed (scaled, translated) vertices
    is the template: the whole chain (scale/translation, blendshapes, inverse LBS) is consistent."""
    torch.manual_seed(0)
    av = HeadAvatar(head, AvatarConfig.tiny())
    torch.nn.init.zeros_(av.contact.coefficient_net[-1].weight)  # B_N = 0
    ids = torch.randperm(head.vertex_count)[:200]
    av.deformer = _ModelFieldsDeformer(av, ids)
    pose = 0.15 * torch.randn(1, 15)
    expr = torch.randn(1, 10)
    trans, scale = torch.tensor([[0.01, -0.02, 0.03]]), torch.tensor([1.1])
    posed = head(pose=pose, expression=expr, translation=trans, scale=scale).vertices[:, ids]
    frame = FrameBatch(frame_index=torch.zeros(1, dtype=torch.long), cameras=[_camera()], pose=pose, expression=expr,
                       translation=trans, scale=scale)  # fmt: skip
    with torch.no_grad():
        c = av.canonicalize(posed, av.prepare(frame))
    assert (posed - head.v_template[ids]).abs().max() > 5e-3
    assert torch.allclose(c["x_c"][0], head.v_template[ids], atol=1e-5)


# ---------------------------------------------------------------------------------------- losses


def test_contact_terms_reach_only_the_contact_deformer(head):
    torch.manual_seed(0)
    # a ball straddling the initial surface in front of the face: part of it is "inside"
    av = HeadAvatar(head, AvatarConfig.tiny())
    surface_z = _front_surface_z(av, _frame(head, _camera(), image=False))
    verts, faces = _sphere_hand([0.0, float(av.center[1]), surface_z], 0.03)
    av.hand = HandAvatar(faces, verts, AvatarConfig.tiny())
    frame = _frame(head, _camera(), hand_vertices=verts, image=False)
    contact, reg = av.contact_terms(frame, generator=torch.Generator().manual_seed(0))
    assert float(contact.detach()) > 0 and float(reg.detach()) > 0
    (1000 * contact + 10 * reg).backward()
    groups = av.parameter_groups()
    for p in groups["main"]:
        assert p.grad is None or float(p.grad.abs().max()) == 0.0
    assert any(p.grad is not None and float(p.grad.abs().max()) > 0 for p in av.contact.coefficient_net.parameters())
    assert any(p.grad is not None and float(p.grad.abs().max()) > 0 for p in av.contact.blendshape_net.parameters())
    assert float(av.contact.latents.weight.grad.abs().max()) > 0
    # one step of the contact optimiser lowers the contact loss and changes B_N
    pts = torch.randn(1, 50, 3) * 0.05
    before = av.contact_offsets(pts, frame).detach()
    opt = torch.optim.Adam(groups["contact"], lr=1e-3)
    for _ in range(3):
        opt.zero_grad()
        contact, reg = av.contact_terms(frame, generator=torch.Generator().manual_seed(0))
        (1000 * contact + 10 * reg).backward()
        opt.step()
    assert (av.contact_offsets(pts, frame) - before).abs().max() > 0
    contact_after, _ = av.contact_terms(frame, generator=torch.Generator().manual_seed(0))
    assert float(contact_after.detach()) < float(contact.detach())


def test_coefficient_prior_is_the_standardised_coefficients_and_trains_only_the_contact_deformer(head):
    """L_coef = mean (ρ g_f φ_k / σ_k)² with σ_k² the prior's variances; a gated frame adds 0;
    gradients reach only the contact deformer; a prior without variances leaves the term out."""
    from types import SimpleNamespace

    torch.manual_seed(0)
    K, V = 8, head.vertex_count
    q, _ = torch.linalg.qr(torch.randn(3 * V, K, dtype=torch.float64))
    variance = torch.linspace(0.013, 0.003, K, dtype=torch.float64) ** 2  # m²: σ from 13 to 3 mm
    prior = SimpleNamespace(basis=q.T.reshape(K, V, 3).float(), explained_variance=variance.numpy())
    cfg = AvatarConfig.tiny(contact_components=K, coefficient_prior_weight=1.0)
    av = HeadAvatar(head, cfg, prior=prior)
    torch.nn.init.normal_(av.contact.coefficient_net[-1].weight, std=0.05)
    frame = _frame(head, _camera(), image=False)
    got = av.coefficient_prior(frame)
    phi = av.contact.coefficients(torch.tensor([0])).double()
    expected = ((phi * av.norm_radius / variance.sqrt()) ** 2).mean()
    assert float(got.detach()) == pytest.approx(float(expected.detach()), rel=1e-5)
    with torch.no_grad():
        av.contact.frame_gate[0] = 0.0
    assert float(av.coefficient_prior(frame).detach()) == 0.0
    with torch.no_grad():
        av.contact.frame_gate[0] = 1.0
    av.coefficient_prior(frame).backward()
    for p in av.parameter_groups()["main"]:
        assert p.grad is None or float(p.grad.abs().max()) == 0.0
    assert float(av.contact.latents.weight.grad.abs().max()) > 0
    plain = HeadAvatar(head, cfg, prior=SimpleNamespace(basis=prior.basis))
    assert plain.prior_sigma is None
    plain.hand = None
    assert "coef" not in plain.losses(_frame(head, _camera()), generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="explained_variance"):
        HeadAvatar(head, cfg, prior=SimpleNamespace(basis=prior.basis, explained_variance=variance.numpy()[:3]))
    zero = variance.clone()
    zero[-1] = 0.0  # a component without variance is floored (pinned hard), not divided by
    floored = HeadAvatar(head, cfg, prior=SimpleNamespace(basis=prior.basis, explained_variance=zero.numpy()))
    assert 0.0 < float(floored.prior_sigma[-1]) <= 1e-6 * float(floored.prior_sigma.max()) * 1.0001


def _total_loss_before_and_after(av, frame, steps=30):
    """The total loss on every pixel of ``frame`` (a fixed evaluation batch) before and after
    ``steps`` training steps, each step's loss checked finite."""
    rays = sample_rays(frame)

    def total():
        return float(av.losses(frame, rays, generator=torch.Generator().manual_seed(0))["total"].detach())

    start = total()
    opts = av.make_optimizers()
    gen = torch.Generator().manual_seed(0)
    for _ in range(steps):
        assert math.isfinite(av.training_step(frame, opts, generator=gen)["total"])
    return start, total()


def test_training_steps_lower_the_loss(head):
    torch.manual_seed(0)
    av = HeadAvatar(head, AvatarConfig.tiny())
    start, end = _total_loss_before_and_after(av, _frame(head, _camera()))
    assert end < 0.8 * start, (start, end)
    print(f"total loss {start:.4f} -> {end:.4f} after 30 steps")


def test_hash_grid_encoding_starts_on_the_same_field_and_trains_its_tables(head):
    # geometry_encoding / render_encoding "hashgrid" (small tables): at the start the hash features'
    # weights are zero, so the SDF is the frequency-only network's with the same weights; training
    # (eikonal term included: second derivatives through the Warp kernels) moves the tables and
    # lowers the loss as the frequency-only network does
    from warpavatar.avatar.networks import GeometryNetwork
    from warpavatar.ops.hash_grid import HashGridEncoding

    torch.manual_seed(0)
    plain = GeometryNetwork(width=32, depth=3, skip=(2,), frequencies=2, feature_dim=4)
    torch.manual_seed(0)
    grid = HashGridEncoding(levels=4, features=2, log2_table_size=10, base_resolution=4, max_resolution=32)
    hashed = GeometryNetwork(width=32, depth=3, skip=(2,), frequencies=2, feature_dim=4, hash_grid=grid)
    pe = plain.encoding.out_dim
    assert torch.all(hashed.layers[0].weight[:, pe:] == 0) and torch.all(hashed.layers[2].weight[:, 32 + pe:] == 0)
    with torch.no_grad():  # the same weights on the inputs both networks have
        for a, b in zip(plain.layers, hashed.layers):
            b.weight[:, : a.weight.shape[1]] = a.weight
            b.bias.copy_(a.bias)
        hashed.output.load_state_dict(plain.output.state_dict())
        u = torch.rand(64, 3) - 0.5
        f_plain, f_hashed = plain(u), hashed(u)
    assert torch.allclose(f_plain[0], f_hashed[0], atol=1e-6) and torch.allclose(f_plain[1], f_hashed[1], atol=1e-6)
    assert hashed.encode(u).shape == (64, pe + grid.out_dim)

    cfg = dict(geometry_encoding="hashgrid", render_encoding="hashgrid", hash_levels=4, hash_log2_table=10,
               hash_base_resolution=4, hash_max_resolution=64)
    torch.manual_seed(0)
    av = HeadAvatar(head, AvatarConfig.tiny(**cfg))
    tables = [av.geometry.residual.hash_grid.table, av.rendering.hash_grid.table]
    start_tables = [t.detach().clone() for t in tables]
    start, end = _total_loss_before_and_after(av, _frame(head, _camera()))
    assert end < 0.8 * start, (start, end)
    assert all(not torch.equal(t.detach(), s) for t, s in zip(tables, start_tables))
    with pytest.raises(UserError, match="geometry_encoding: expected one of frequency, hashgrid"):
        AvatarConfig.tiny(geometry_encoding="hash")


def test_hand_in_front_takes_the_pixel(head):
    torch.manual_seed(0)
    cfg = AvatarConfig.tiny()
    cam = _camera(size=16)
    verts, faces = _sphere_hand([0.0, -0.02, 0.35], 0.02)  # between camera (z = 0.6) and head
    av = HeadAvatar(head, cfg, hand=HandAvatar(faces, verts, cfg))
    frame = _frame(head, cam, hand_vertices=verts, image=False)
    rays = sample_rays(frame)
    with torch.no_grad():
        hand_only = render([(verts, faces)], cam).mask.reshape(-1)
    out = av.render_rays(frame, rays)
    label = out["label"][0]
    assert hand_only.any() and out["face_hit"][0][hand_only].all()  # the face is behind the hand there
    assert (label[hand_only] == LABEL_HAND).all()
    face_only = out["face_hit"][0] & ~hand_only
    assert face_only.any() and (label[face_only] == LABEL_FACE).all()
    assert torch.allclose(out["rgb"][0][hand_only], out["hand_rgb"][0][hand_only])
    # the face points are on the deformed zero level set
    with torch.no_grad():
        sdf = av.deformed_sdf(out["face_points"][:, out["face_hit"][0]], frame)
    assert sdf.abs().max() < 1e-4
    # the same ball behind the head is hidden
    behind, _ = _sphere_hand([0.0, -0.02, -0.35], 0.02)
    out2 = av.render_rays(_frame(head, cam, hand_vertices=behind, image=False), rays)
    assert (out2["label"][0][out2["face_hit"][0]] == LABEL_FACE).all()


def test_two_frames_render_as_each_alone(head):
    """Regression (FitConfig.frames_per_step > 1 crashed): a batch of two frames (different
    scales, so per-frame factors must broadcast per frame) renders each frame as it renders alone."""
    torch.manual_seed(0)
    cfg = AvatarConfig.tiny(march_steps=12)
    cam = _camera(size=12)
    verts, faces = _sphere_hand([0.0, -0.02, 0.35], 0.02)
    av = HeadAvatar(head, cfg, hand=HandAvatar(faces, verts, cfg))
    one = _frame(head, cam, hand_vertices=verts, image=False)
    scales = torch.tensor([1.0, 1.08])
    both = FrameBatch(frame_index=torch.zeros(2, dtype=torch.long), cameras=[cam, cam], pose=torch.zeros(2, 15),
                      expression=torch.zeros(2, 10), hand_vertices=verts[None].expand(2, -1, -1), scale=scales)
    rays = sample_rays(both)
    out = av.render_rays(both, rays)
    for b in range(2):
        single = dataclasses.replace(one, scale=scales[b : b + 1])
        ref = av.render_rays(single, RayBatch(rays.pixels[b : b + 1], rays.origins[b : b + 1], rays.directions[b : b + 1]))
        assert torch.equal(out["label"][b], ref["label"][0])
        assert out["face_hit"][b].any()
        torch.testing.assert_close(out["face_points"][b], ref["face_points"][0], atol=1e-5, rtol=0)
        torch.testing.assert_close(out["rgb"][b], ref["rgb"][0], atol=1e-5, rtol=0)


def test_losses_and_backward_on_device(head, device):
    """The whole step (Warp ops, ray-cast hand, networks) runs on the device with finite gradients."""
    torch.manual_seed(0)
    cfg = AvatarConfig.tiny(rays_per_frame=64, march_steps=12, lbs_samples=32, contact_samples=32, eikonal_samples=32)
    verts, faces = _sphere_hand([0.0, -0.02, 0.12], 0.03)
    # .to(device) moves the head model in place: give the avatar a copy of the shared fixture
    av = HeadAvatar(copy.deepcopy(head), cfg, hand=HandAvatar(faces, verts, cfg)).to(device)
    frame = _frame(head, _camera(size=16), hand_vertices=verts).to(device)
    frame.hand_mask = render([(verts.to(device), faces.to(device))], frame.cameras).mask
    terms = av.training_step(frame, av.make_optimizers(), generator=torch.Generator().manual_seed(0))
    assert all(math.isfinite(v) for v in terms.values()), terms
    assert terms["contact"] >= 0 and terms["total"] > 0


def _front_surface_z(av, frame) -> float:
    """z [m] where the avatar's initial surface crosses the line x = 0, y = centre, in front of
    the centre (the initial sphere's radius fluctuates by ~1 cm with the random initialisation)."""
    y, z0 = float(av.center[1]), float(av.center[2])
    zs = torch.linspace(z0, z0 + 2.0 * av.init_radius, 2001)
    line = torch.stack([torch.zeros_like(zs), torch.full_like(zs, y), zs], dim=-1)[None]
    with torch.no_grad():
        f = av.deformed_sdf(line, frame, with_contact=False)[0]
    outside = torch.nonzero(f > 0)
    assert len(outside), "the initial surface does not cross the line"
    return float(zs[int(outside[0])])


def _fingertip_hand(av, frame):
    """A 'hand' whose small 'fingertip' ball dips ~4 mm into the avatar's initial surface in
    front of the face, its big 'palm' ball 6 cm in front, clear of the face: the penetrated area
    is ~1 % of the hand's, like a finger pressing a cheek (the surface found on the avatar itself)."""
    y = float(av.center[1])
    surface_z = _front_surface_z(av, frame)
    tip, tip_f = _sphere_hand([0.0, y, surface_z + 0.006], 0.01)
    palm, palm_f = _sphere_hand([0.0, y, surface_z + 0.08], 0.05)
    return torch.cat([tip, palm]), torch.cat([tip_f, palm_f + tip.shape[0]])


def test_contact_samples_find_a_small_penetration(head):
    """Regression: uniform hand samples mostly missed a fingertip-sized penetration, so L_contact
    was 0 on most steps while L_reg shrank B_N on every step (B_N stayed ~0 in fits)."""
    torch.manual_seed(0)
    # the paper's loss (no clearance): the regression is about which samples see the penetration
    # the free geometry's initial sphere: _fingertip_hand's scene is built around it
    cfg = AvatarConfig.tiny(contact_samples=64, contact_margin=0.0, geometry_template_residual=False)
    av = HeadAvatar(head, cfg)
    verts, faces = _fingertip_hand(av, _frame(head, _camera(), image=False))
    av.hand = HandAvatar(faces, verts, cfg)
    frame = _frame(head, _camera(), hand_vertices=verts, image=False)
    state = av.prepare(frame)
    with torch.no_grad():
        dense = av.hand.sample_surface(verts[None], 20000, torch.Generator().manual_seed(1))
        inside_fraction = float((av.deformed_sdf(dense, state) < 0).float().mean())
        kept = av.contact_samples(state, generator=torch.Generator().manual_seed(0))
        kept_fraction = float((av.deformed_sdf(kept, state) < 0).float().mean())
    assert kept.shape == (1, 64, 3)
    assert 0.002 < inside_fraction < 0.08  # a small part of the hand is inside (init sphere ± ~1 cm)
    # 8 candidates per kept sample: the kept set is (nearly) 8x richer in penetrating points
    assert kept_fraction > 5 * inside_fraction
    # kept samples lie on the hand mesh
    assert float(av.hand.sdf(kept, verts[None]).abs().max()) < 1e-5

    # a few contact-optimiser steps: gradients reach φ and N from the first step, B_N at the
    # fingertip grows and L_contact drops
    tip_canonical = state.canonical_vertices.new_tensor([[[0.0, float(av.center[1]), float(av.center[2]) + av.init_radius]]])
    bn0 = float(av.contact_offsets(tip_canonical, state).detach().norm())
    opt = torch.optim.Adam(av.parameter_groups()["contact"], lr=5e-3)
    first = None
    for step in range(8):
        opt.zero_grad()
        contact, reg = av.contact_terms(state, generator=torch.Generator().manual_seed(step))
        (cfg.contact_weight * contact + cfg.reg_weight * reg).backward()
        if first is None:
            first = float(contact.detach())
            assert max(float(p.grad.abs().max()) for p in av.contact.coefficient_net.parameters()) > 0
            assert max(float(p.grad.abs().max()) for p in av.contact.blendshape_net.parameters()) > 0
        opt.step()
    last, _ = av.contact_terms(state, generator=torch.Generator().manual_seed(0))
    assert first > 0 and float(last.detach()) < 0.5 * first
    assert float(av.contact_offsets(tip_canonical, state).detach().norm()) > 3 * bn0


def test_contact_margin_adds_at_most_the_clearance(head):
    """L_contact with a clearance m: the kept samples do not depend on m, and per sample
    relu(m - f) - relu(-f) lies in [0, m], so L(m) - L(0) does too (normalised units); it is
    strictly positive where the hand's surface comes within m of the face."""
    torch.manual_seed(0)
    # the free geometry's initial sphere: _fingertip_hand's scene is built around it
    cfg = AvatarConfig.tiny(contact_samples=64, contact_margin=0.0, geometry_template_residual=False)
    av = HeadAvatar(head, cfg)
    verts, faces = _fingertip_hand(av, _frame(head, _camera(), image=False))
    av.hand = HandAvatar(faces, verts, cfg)
    state = av.prepare(_frame(head, _camera(), hand_vertices=verts, image=False))
    losses = {}
    for margin in (0.0, 0.001):
        av.config = dataclasses.replace(cfg, contact_margin=margin)
        with torch.no_grad():
            losses[margin] = float(av.contact_terms(state, generator=torch.Generator().manual_seed(3))[0])
    gap = 0.001 / float(av.norm_radius)
    assert losses[0.0] > 0
    assert 0 < losses[0.001] - losses[0.0] <= gap * (1 + 1e-5)


@pytest.mark.parametrize(
    "field, value, expected",
    [("contact_margin", -0.001, "a number >= 0"), ("rays_per_frame", 0, "an integer >= 1"), ("march_steps", 2.5, "an integer >= 1"),
     ("learning_rate", float("nan"), "a number > 0"), ("contact_learning_rate", 0.0, "None or a number > 0"),
     ("secant_steps", -1, "an integer >= 0")],
)
def test_avatar_config_names_the_bad_field(field, value, expected):
    with pytest.raises(UserError, match=rf"^AvatarConfig\.{field}: expected {expected}, got "):
        AvatarConfig.tiny(**{field: value})
    with pytest.raises(UserError, match=rf"^AvatarConfig\.{field}: "):
        AvatarConfig.full(**{field: value})


def test_contact_attachment_is_the_depth_of_the_pressed_patch(head):
    """L_attach = mean |f_d| at hand samples inside the untouched face. With B_N = 0 that is the
    mean depth of the hand's penetrating surface (a dense-sample estimate is the reference); 0
    for a hand off the face; only the contact deformer gets gradients, and a few contact steps
    on L_contact + L_attach lower both."""
    torch.manual_seed(0)
    cfg = AvatarConfig.tiny(contact_samples=64, attach_weight=100.0, geometry_template_residual=False)  # the initial sphere, as above
    av = HeadAvatar(head, cfg)
    torch.nn.init.zeros_(av.contact.coefficient_net[-1].weight)  # B_N = 0
    torch.nn.init.zeros_(av.contact.coefficient_net[-1].bias)
    verts, faces = _fingertip_hand(av, _frame(head, _camera(), image=False))
    av.hand = HandAvatar(faces, verts, cfg)
    frame = _frame(head, _camera(), hand_vertices=verts, image=False)
    state = av.prepare(frame)
    world = float(state.scale[0] * av.norm_radius)
    with torch.no_grad():
        dense = av.hand.sample_surface(verts[None], 40000, torch.Generator().manual_seed(1))
        f = av.deformed_sdf(dense, state)
        reference = float(-f[f < 0].mean()) / world  # normalised units, as the loss
        estimates = [float(av.contact_attachment(state, generator=torch.Generator().manual_seed(s))) for s in range(12)]
        away = _frame(head, _camera(), hand_vertices=verts + verts.new_tensor([0.0, 0.0, 0.2]), image=False)
        assert float(av.contact_attachment(away, generator=torch.Generator().manual_seed(0))) == 0.0
    assert reference > 0
    assert abs(sum(estimates) / len(estimates) / reference - 1.0) < 0.25

    torch.nn.init.normal_(av.contact.coefficient_net[-1].weight, std=1e-3)  # let φ move
    loss = av.contact_attachment(state, generator=torch.Generator().manual_seed(0))
    loss.backward()
    groups = av.parameter_groups()
    for p in groups["main"]:
        assert p.grad is None or float(p.grad.abs().max()) == 0.0
    assert any(p.grad is not None and float(p.grad.abs().max()) > 0 for p in av.contact.coefficient_net.parameters())
    opt = torch.optim.Adam(groups["contact"], lr=5e-3)
    first = None
    for step in range(16):
        opt.zero_grad()
        contact, _ = av.contact_terms(state, generator=torch.Generator().manual_seed(step))
        attach = av.contact_attachment(state, generator=torch.Generator().manual_seed(step))
        (cfg.contact_weight * contact + cfg.attach_weight * attach).backward()
        first = first or (float(contact.detach()), float(attach.detach()))
        opt.step()
    with torch.no_grad():
        contact, _ = av.contact_terms(state, generator=torch.Generator().manual_seed(0))
        attach = av.contact_attachment(state, generator=torch.Generator().manual_seed(0))
    assert float(contact) < 0.5 * first[0] and float(attach) < first[1]


def test_deformed_sdf_without_contact_ignores_the_contact_deformer(head):
    """The fit's template anchor uses with_contact=False: it must neither see B_N nor push on it
    (on the full surface it pulled the face back into the hand and drove B_N to ~0)."""
    torch.manual_seed(0)
    av = HeadAvatar(head, AvatarConfig.tiny())
    with torch.no_grad():  # a clearly non-zero B_N
        av.contact.coefficient_net[-1].bias.fill_(0.5)
    frame = _frame(head, _camera(), image=False)
    pts = head.v_template[None, ::97].float() * 1.02
    full = av.deformed_sdf(pts, frame)
    plain = av.deformed_sdf(pts, frame, with_contact=False)
    plain.sum().backward()
    assert all(p.grad is None or float(p.grad.abs().max()) == 0.0 for p in av.contact.parameters())
    assert any(p.grad is not None and float(p.grad.abs().max()) > 0 for p in av.geometry.parameters())
    with torch.no_grad():
        av.contact.coefficient_net[-1].weight.zero_()
        av.contact.coefficient_net[-1].bias.zero_()
        zeroed = av.deformed_sdf(pts, frame)
    assert torch.allclose(plain.detach(), zeroed, atol=1e-6)
    assert float((full.detach() - plain.detach()).abs().max()) > 1e-4


def test_tiny_contact_network_can_form_a_fingertip_dent(head):
    """The tiny preset's blendshape network N(x_c, l) must be able to express a ~1 cm dent (a
    finger pressing a cheek). Regression: with 2 positional-encoding octaves (frequencies 2^k
    rad per normalised unit, ρ ≈ 0.2 m) the field was too smooth: a direct least-squares fit of
    B_N to such a dent left ~20 % relative error at the dent, and in fits B_N became a ~3 cm
    bowl. Reference: a Gaussian dent, 7 mm deep, σ = 5 mm, along -z at the most frontal vertex."""
    from warpavatar.avatar.deformer import ContactDeformer

    cfg = AvatarConfig.tiny()
    v = head.v_template.float()
    lo, hi = v.min(0).values, v.max(0).values
    centre = 0.5 * (lo + hi)
    rho = float((v - centre).norm(dim=-1).max()) * cfg.bound_margin
    tip = v[v[:, 2].argmax()]
    d = (v - tip).norm(dim=-1)
    pts = torch.cat([v[d < 0.03], v[d >= 0.03][::8]])  # the dent's surroundings, and the rest thinned
    dist = (pts - tip).norm(dim=-1)
    target = torch.zeros_like(pts)
    target[:, 2] = -0.007 * torch.exp(-0.5 * (dist / 0.005) ** 2)
    torch.manual_seed(0)
    net = ContactDeformer(frame_count=1, latent_dim=cfg.contact_latent, components=cfg.contact_components,
                          width=cfg.contact_width, depth=cfg.contact_depth, frequencies=cfg.contact_frequencies,
                          coefficient_width=cfg.coefficient_width)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate)
    u = ((pts - centre) / rho)[None]
    index = torch.zeros(1, dtype=torch.long)
    for _ in range(900):
        opt.zero_grad()
        loss = ((net.offsets(u, index)[0] * rho - target) ** 2).sum(-1).mean() / 1e-6  # mm²
        loss.backward()
        opt.step()
    fitted = net.offsets(u, index)[0].detach() * rho
    near = dist < 0.01
    rel = float((fitted - target)[near].norm(dim=-1).pow(2).mean().sqrt() / target[near].norm(dim=-1).pow(2).mean().sqrt())
    # measured after 300 steps with 4 components: 0.04 with 4 octaves, 0.21 with 2; the 8 components of
    # the preset now fit more slowly (300 steps: 0.16, 900: 0.06; 4 components at 900: 0.002)
    assert rel < 0.1, rel
    # and it stays local: < 1 mm anywhere beyond 2 cm of the dent
    assert float(fitted[dist > 0.02].norm(dim=-1).max()) < 1e-3


def test_frozen_contact_offsets_pass_gradients_to_points_only():
    # the rendering terms with render_trains_contact off: same B_N, no gradient to the deformer
    from warpavatar.avatar.deformer import ContactDeformer

    torch.manual_seed(0)
    net = ContactDeformer(frame_count=2, latent_dim=4, components=3, width=8, depth=1, frequencies=2, coefficient_width=8)
    torch.nn.init.normal_(net.coefficient_net[-1].weight, 0.0, 0.5)  # B_N clearly non-zero
    u = torch.rand(2, 5, 3, dtype=torch.float32, requires_grad=True)
    index = torch.tensor([0, 1])
    free = net.offsets(u, index)
    frozen = net.offsets(u, index, frozen=True)
    assert torch.equal(free, frozen) and float(free.detach().abs().max()) > 0
    frozen.square().sum().backward()
    assert u.grad is not None and float(u.grad.abs().max()) > 0
    assert all(p.grad is None for p in net.parameters())
    free.square().sum().backward()
    assert any(p.grad is not None and float(p.grad.abs().max()) > 0 for p in net.parameters())


def test_depth_term_is_zero_on_its_own_render_and_reaches_the_geometry(head):
    """L_depth against a depth map made of the avatar's own rendered face (zero) and the same map
    moved 5 cm back (large); its gradient reaches the geometry."""
    from warpavatar.camera import stack_cameras

    cam = _camera()
    frame = _frame(head, cam)
    rays = sample_rays(frame)
    torch.manual_seed(0)
    av = HeadAvatar(head, AvatarConfig.tiny(depth_mode="sensor", march_steps=32))
    with torch.no_grad():
        out = av.render_rays(frame, rays)
        _, R, t = stack_cameras(frame.cameras)
        z = torch.einsum("bj,brj->br", R[:, 2], out["face_points"]) + t[:, 2:3]
        own = torch.zeros(1, cam.height * cam.width)
        own[0, rays.pixels[0][out["face_hit"][0]]] = z[0][out["face_hit"][0]]
        own = own.reshape(1, cam.height, cam.width)
    assert int((own > 0).sum()) > 50

    def term(depth_map):
        frame.depth = depth_map
        return av.losses(frame, rays, generator=torch.Generator().manual_seed(0))["depth"]

    assert float(term(own).detach()) < 1e-8
    far = term(torch.where(own > 0, own + 0.05, own))
    assert float(far.detach()) > 1.0  # 5 cm at a 5 mm Huber scale: ~9.5
    far.backward()
    assert sum(float(p.grad.abs().sum()) for p in av.geometry.parameters() if p.grad is not None) > 0
    frame.depth = None
