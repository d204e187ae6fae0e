"""The hash-grid encoding (warpavatar.ops.hash_grid, kernels/hash_grid.py) against its pure-torch
reference: values, first derivatives (table and points, also against finite differences) and the
second derivatives an SDF network's eikonal term takes (through the table and the upstream
gradient), on dense and hashed levels, points on cell faces and outside the box."""

from __future__ import annotations

import math

import pytest
import torch

from warpavatar.ops.hash_grid import HashGridEncoding, hash_grid_encode, hash_grid_reference, level_resolutions

# levels 0-1 fit their 2^9-row table densely ((R + 1)^3 <= 512), levels 2-3 are hashed
RES, T, F = (3, 5, 11, 23), 512, 2


def _points(n, device, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(n, 3, generator=g, dtype=dtype)
    p[0] = torch.tensor([0.0, 1.0, 0.5])  # on the box's faces
    p[1] = torch.tensor([1.0 / 3.0, 0.4, 2.0 / 3.0])  # on cell faces of level 0
    p[2] = torch.tensor([-0.2, 0.5, 1.3])  # outside: clamped
    return p.to(device)


def _table(device, dtype=torch.float64, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(len(RES) * T, F, generator=g, dtype=dtype).to(device)


def test_level_resolutions_grow_geometrically():
    r = level_resolutions(16, 16, 2048)
    assert r[0] == 16 and r[-1] == 2048 and len(r) == 16
    b = math.exp(math.log(2048 / 16) / 15)
    assert all(abs(r[k] - math.floor(16 * b**k)) <= 1 for k in range(16)) and all(x < y for x, y in zip(r, r[1:]))
    with pytest.raises(ValueError, match="R_min <= R_max"):
        level_resolutions(4, 32, 16)


def test_encoding_matches_the_reference(device):
    p, table = _points(200, device), _table(device)
    got, ref = hash_grid_encode(p, table, RES, T), hash_grid_reference(p, table, RES, T)
    assert got.shape == (200, len(RES) * F)
    assert torch.allclose(got, ref, atol=1e-12, rtol=0)
    # float32 through the same kernels
    got32 = hash_grid_encode(p.float(), table.float(), RES, T)
    assert torch.allclose(got32.double(), ref, atol=1e-5)
    # a trilinear blend reproduces a linear field stored on a dense level's corners exactly
    R = RES[1]
    idx = torch.arange((R + 1) ** 3, device=device)
    corner = torch.stack([idx % (R + 1), (idx // (R + 1)) % (R + 1), idx // (R + 1) ** 2], 1).double() / R
    linear = torch.zeros_like(table)
    linear[T : T + len(idx), 0] = corner @ torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64, device=device) + 0.5
    inside = p[3:]
    expected = inside @ torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64, device=device) + 0.5
    assert torch.allclose(hash_grid_encode(inside, linear, RES, T)[:, F], expected, atol=1e-12)


def test_first_derivatives_match_the_reference_and_finite_differences(device):
    p, table = _points(64, device), _table(device)
    upstream = torch.randn(64, len(RES) * F, dtype=torch.float64, device=device)
    grads = []
    for fn in (hash_grid_encode, hash_grid_reference):
        pp, tt = p.clone().requires_grad_(True), table.clone().requires_grad_(True)
        (fn(pp, tt, RES, T) * upstream).sum().backward()
        grads.append((pp.grad, tt.grad))
    assert torch.allclose(grads[0][0], grads[1][0], atol=1e-9) and torch.allclose(grads[0][1], grads[1][1], atol=1e-12)
    assert torch.all(grads[0][0][2, [0, 2]] == 0)  # the clamped coordinates pass no derivative
    # finite differences, points away from cell faces (the encoding is only C0 across them)
    q = (torch.tensor([[0.31, 0.62, 0.27], [0.74, 0.18, 0.55]], dtype=torch.float64, device=device)).requires_grad_(True)
    small = torch.randn(len(RES) * T, F, dtype=torch.float64, device=device).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: hash_grid_encode(a, b, RES, T), (q, small), eps=1e-7, atol=1e-6)


def test_second_derivatives_of_an_eikonal_style_loss_match_the_reference(device):
    # g = ∂(enc · a)/∂p, then loss = Σ (|g|² + g · b): its gradients for the table and for the
    # upstream weights a are exact; the points' own second derivative is the documented omission
    p, table = _points(48, device), _table(device)
    a = torch.randn(len(RES) * F, dtype=torch.float64, device=device)
    b = torch.randn(48, 3, dtype=torch.float64, device=device)
    out = []
    for fn in (hash_grid_encode, hash_grid_reference):
        pp, tt, aa = p.clone().requires_grad_(True), table.clone().requires_grad_(True), a.clone().requires_grad_(True)
        (g,) = torch.autograd.grad((fn(pp, tt, RES, T) * aa).sum(), pp, create_graph=True)
        loss = (g**2).sum() + (g * b).sum()
        gt, ga = torch.autograd.grad(loss, (tt, aa))
        out.append((g.detach(), gt, ga))
    assert torch.allclose(out[0][0], out[1][0], atol=1e-9)
    assert torch.allclose(out[0][1], out[1][1], atol=1e-8) and torch.allclose(out[0][2], out[1][2], atol=1e-8)
    assert out[0][1].abs().sum() > 0  # the check can fail: the table does move the loss
    # the table gradient's own derivative (⟨u, ∂enc/∂θᵀ g⟩ differentiated for p and g)
    pp, tt = p.clone().requires_grad_(True), table.clone().requires_grad_(True)
    gout = torch.randn(48, len(RES) * F, dtype=torch.float64, device=device).requires_grad_(True)
    u = torch.randn_like(table)
    grads = []
    for fn in (hash_grid_encode, hash_grid_reference):
        (gt,) = torch.autograd.grad((fn(pp, tt, RES, T) * gout).sum(), tt, create_graph=True)
        grads.append(torch.autograd.grad((gt * u).sum(), (pp, gout)))
    assert torch.allclose(grads[0][0], grads[1][0], atol=1e-9) and torch.allclose(grads[0][1], grads[1][1], atol=1e-12)


def test_module_maps_its_box_and_refuses_bad_shapes(device):
    enc = HashGridEncoding(levels=4, features=2, log2_table_size=9, base_resolution=3, max_resolution=23, bound=0.5).to(device)
    assert enc.resolutions == tuple(level_resolutions(4, 3, 23)) and enc.out_dim == 8
    x = (torch.rand(5, 7, 3, device=device) - 0.5)
    y = enc(x)
    assert y.shape == (5, 7, 8)
    ref = hash_grid_reference((x.reshape(-1, 3) + 0.5).float(), enc.table, enc.resolutions, enc.table_size)
    assert torch.allclose(y.reshape(-1, 8), ref, atol=1e-6)
    with pytest.raises(ValueError, match=r"expected shape \[\.\.\., 3\]"):
        enc(torch.zeros(4, 2, device=device))
    with pytest.raises(ValueError, match="power of two"):
        hash_grid_encode(torch.zeros(1, 3), torch.zeros(4 * 6, 2), (2, 3, 4, 5), 6)
    with pytest.raises(ValueError, match=r"table: expected shape \[4 \* 8, F\]"):
        hash_grid_encode(torch.zeros(1, 3), torch.zeros(8, 2), (2, 3, 4, 5), 8)
