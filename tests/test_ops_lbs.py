"""Forward / inverse linear blend skinning (warpavatar.ops.lbs) against torch references."""

import pytest
import torch

from warpavatar.models.lbs import axis_angle_to_matrix, inverse_skin_points_reference, skin_points_reference
from warpavatar.ops.lbs import inverse_skin_points, skin_points


def random_transforms(B, J, *, dtype=torch.float32, device="cpu"):
    """Affine [B, J, 4, 4]: rotation · (scale + shear), plus a translation of a few cm.

    Rotations of up to about a radian per axis, like joints of a posed body: blending wildly
    different rotations makes the blended 3x3 nearly singular, which would measure float32
    conditioning rather than the op.
    """
    rot = axis_angle_to_matrix(0.5 * torch.randn(B, J, 3, dtype=torch.float64))
    stretch = torch.diag_embed(0.8 + 0.4 * torch.rand(B, J, 3, dtype=torch.float64))
    shear = 0.1 * torch.randn(B, J, 3, 3, dtype=torch.float64)
    T = torch.zeros(B, J, 4, 4, dtype=torch.float64)
    T[:, :, :3, :3] = rot @ (stretch + shear)
    T[:, :, :3, 3] = 0.05 * torch.randn(B, J, 3, dtype=torch.float64)
    T[:, :, 3, 3] = 1.0
    return T.to(dtype=dtype, device=device)


def random_weights(shape, *, dtype=torch.float32, device="cpu", normalise=True):
    w = torch.rand(*shape, dtype=torch.float64) + 0.05
    if normalise:
        w = w / w.sum(-1, keepdim=True)
    return w.to(dtype=dtype, device=device)


# (points batched?, weights batched?): the four layouts the ops accept
LAYOUTS = [(False, False), (False, True), (True, False), (True, True)]


@pytest.mark.parametrize("points_batched,weights_batched", LAYOUTS)
def test_forward_matches_reference(device, points_batched, weights_batched):
    B, N, J = 3, 257, 5
    points = 0.2 * torch.randn(*((B, N, 3) if points_batched else (N, 3)), device=device)
    weights = random_weights((B, N, J) if weights_batched else (N, J), device=device)
    transforms = random_transforms(B, J, device=device)
    out = skin_points(points, weights, transforms)
    assert out.shape == (B, N, 3) and out.dtype == torch.float32
    expected = skin_points_reference(points, weights, transforms)
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)


def test_forward_ignores_last_row_and_unnormalised_weights(device):
    # the reference reads only the top three rows; weights need not sum to 1
    B, N, J = 2, 31, 4
    points = torch.randn(N, 3, device=device)
    weights = random_weights((B, N, J), device=device, normalise=False)
    transforms = random_transforms(B, J, device=device)
    transforms[:, :, 3, :] = torch.randn(B, J, 4, device=device)
    torch.testing.assert_close(
        skin_points(points, weights, transforms), skin_points_reference(points, weights, transforms), atol=1e-5, rtol=1e-5
    )


@pytest.mark.parametrize("points_batched,weights_batched", LAYOUTS)
def test_inverse_undoes_forward(device, points_batched, weights_batched):
    B, N, J = 2, 200, 5
    rest = 0.2 * torch.randn(*((B, N, 3) if points_batched else (N, 3)), device=device)
    weights = random_weights((B, N, J) if weights_batched else (N, J), device=device)
    transforms = random_transforms(B, J, device=device)
    deformed = skin_points(rest, weights, transforms)
    back = inverse_skin_points(deformed, weights, transforms)
    torch.testing.assert_close(back, rest.expand(B, N, 3), atol=1e-5, rtol=1e-5)
    # offsets are subtracted in canonical space
    offsets = 0.01 * torch.randn(N, 3, device=device)
    back = inverse_skin_points(deformed, weights, transforms, offsets)
    torch.testing.assert_close(back, rest.expand(B, N, 3) - offsets, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("offsets_kind", [None, "shared", "batched"])
def test_inverse_matches_linalg_inv(device, offsets_kind):
    B, N, J = 2, 150, 5
    points = 0.2 * torch.randn(B, N, 3, device=device)
    # unnormalised weights: a full 4x4 inverse would differ from the affine one here
    weights = random_weights((B, N, J), device=device, normalise=False)
    transforms = random_transforms(B, J, device=device)
    offsets = {
        None: None,
        "shared": 0.01 * torch.randn(N, 3, device=device),
        "batched": 0.01 * torch.randn(B, N, 3, device=device),
    }[offsets_kind]
    out = inverse_skin_points(points, weights, transforms, offsets)
    expected = inverse_skin_points_reference(points.double(), weights.double(), transforms.double(), None if offsets is None else offsets.double())
    torch.testing.assert_close(out, expected.float(), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("points_batched,weights_batched", [(False, False), (True, True)])
def test_gradcheck_float64(device, points_batched, weights_batched):
    B, N, J = 2, 5, 3
    kw = dict(dtype=torch.float64, device=device)
    points = (0.3 * torch.randn(*((B, N, 3) if points_batched else (N, 3)), **kw)).requires_grad_()
    weights = random_weights((B, N, J) if weights_batched else (N, J), **kw).requires_grad_()
    transforms = random_transforms(B, J, **kw).requires_grad_()
    offsets = (0.01 * torch.randn(*((B, N, 3) if points_batched else (N, 3)), **kw)).requires_grad_()
    assert torch.autograd.gradcheck(skin_points, (points, weights, transforms))
    assert torch.autograd.gradcheck(inverse_skin_points, (points, weights, transforms, offsets))
    assert torch.autograd.gradcheck(lambda p, w, t: inverse_skin_points(p, w, t), (points, weights, transforms))


def test_gradients_subset_and_fresh_each_call(device):
    # float32 backward equals the reference's autograd; repeated calls do not accumulate
    B, N, J = 3, 64, 5
    points = torch.randn(N, 3, device=device)
    weights = random_weights((N, J), device=device).requires_grad_()
    transforms = random_transforms(B, J, device=device).requires_grad_()
    upstream = torch.randn(B, N, 3, device=device)

    expected = torch.autograd.grad((skin_points_reference(points, weights, transforms) * upstream).sum(), (weights, transforms))
    for _ in range(2):
        got = torch.autograd.grad((skin_points(points, weights, transforms) * upstream).sum(), (weights, transforms))
        for g, e in zip(got, expected):
            torch.testing.assert_close(g, e, atol=1e-4, rtol=1e-4)

    points.requires_grad_()
    expected = torch.autograd.grad((inverse_skin_points_reference(points, weights, transforms) * upstream).sum(), (points, transforms))
    got = torch.autograd.grad((inverse_skin_points(points, weights, transforms) * upstream).sum(), (points, transforms))
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e, atol=1e-4, rtol=1e-4)


def test_mixed_dtypes_promote(device):
    B, N, J = 2, 10, 3
    points = torch.randn(N, 3, device=device)
    weights = random_weights((N, J), device=device, dtype=torch.float64)
    transforms = random_transforms(B, J, device=device)
    out = skin_points(points, weights, transforms)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, skin_points_reference(points.double(), weights, transforms.double()))


def test_empty_points(device):
    transforms = random_transforms(2, 3, device=device)
    out = skin_points(torch.zeros(0, 3, device=device), torch.zeros(0, 3, device=device), transforms)
    assert out.shape == (2, 0, 3)
    out = inverse_skin_points(torch.zeros(2, 0, 3, device=device), torch.zeros(0, 3, device=device), transforms)
    assert out.shape == (2, 0, 3)


def test_bad_shapes_raise(device):
    B, N, J = 2, 100, 5
    points = torch.randn(N, 3, device=device)
    weights = random_weights((N, J), device=device)
    transforms = random_transforms(B, J, device=device)
    with pytest.raises(ValueError, match=r"weights: expected shape \[N, J\] or \[B, N, J\] with B=2, N=100, J=5, got \[100, 4\]"):
        skin_points(points, weights[:, :4], transforms)
    with pytest.raises(ValueError, match=r"weights: .*got \[3, 100, 5\]"):
        skin_points(points, weights.expand(3, N, J), transforms)
    with pytest.raises(ValueError, match=r"points: expected shape \[N, 3\] or \[B, N, 3\] with B=2, got \[100, 4\]"):
        skin_points(torch.randn(N, 4, device=device), weights, transforms)
    with pytest.raises(ValueError, match=r"transforms: expected shape \[B, J, 4, 4\].*got \[2, 5, 3, 4\]"):
        skin_points(points, weights, transforms[:, :, :3])
    with pytest.raises(ValueError, match=r"offsets: expected shape \[N, 3\] or \[B, N, 3\] with B=2, N=100, got \[99, 3\]"):
        inverse_skin_points(points, weights, transforms, torch.zeros(99, 3, device=device))
    with pytest.raises(ValueError, match=r"points: expected dtype float32 or float64, got torch.int64"):
        skin_points(points.long(), weights, transforms)
