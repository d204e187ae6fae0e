import math

import pytest
import torch

from warpavatar.ops.depth_order import depth_order_loss, sample_depth_pairs


def test_hand_in_front_rendered_behind_is_penalised(device):
    # estimate: hand nearer (0.5 < 0.6); rendering: hand behind (0.7 > 0.6)
    hr = torch.tensor([0.7], device=device, requires_grad=True)
    fr = torch.tensor([0.6], device=device, requires_grad=True)
    loss = depth_order_loss(hr, fr, torch.tensor([0.5], device=device), torch.tensor([0.6], device=device))
    assert math.isclose(loss.item(), 0.1, rel_tol=1e-5)
    loss.backward()
    # descent moves the rendered hand forward (smaller depth) and the face back
    assert hr.grad.item() == pytest.approx(1.0) and fr.grad.item() == pytest.approx(-1.0)


def test_hand_computed_pairs_with_margin_and_valid():
    hr = torch.tensor([1.0, 2.0, 1.0, 3.0, 1.0], requires_grad=True)
    fr = torch.tensor([2.0, 1.0, 1.5, 2.0, 0.0])
    he = torch.tensor([0.1, 0.1, 0.9, 0.2, 0.3])
    fe = torch.tensor([0.2, 0.2, 0.1, 0.2, 0.1])
    # signs of he - fe: -1, -1, +1, 0 (dropped), +1
    # terms  relu(-s (hr - fr) + m), m = 0:   relu(-1)=0, relu(1)=1, relu(0.5)=0.5, -, relu(-1)=0
    loss = depth_order_loss(hr, fr, he, fe)
    assert math.isclose(loss.item(), (0 + 1 + 0.5 + 0) / 4, rel_tol=1e-6)
    # m = 0.25: 0, 1.25, 0.75, -, 0
    loss_m = depth_order_loss(hr, fr, he, fe, margin=0.25)
    assert math.isclose(loss_m.item(), (1.25 + 0.75) / 4, rel_tol=1e-6)
    loss_m.backward()
    torch.testing.assert_close(hr.grad, torch.tensor([0.0, 0.25, -0.25, 0.0, 0.0]))
    valid = torch.tensor([True, False, True, True, True])
    assert math.isclose(depth_order_loss(hr, fr, he, fe, valid=valid).item(), 0.5 / 3, rel_tol=1e-6)


def test_estimated_depths_get_no_gradient_and_empty_is_zero():
    hr = torch.rand(8, requires_grad=True)
    fr = torch.rand(8)
    he = torch.rand(8, requires_grad=True)
    fe = torch.rand(8, requires_grad=True)
    depth_order_loss(hr, fr, he, fe, margin=0.1).backward()
    assert he.grad is None and fe.grad is None and hr.grad is not None
    none = depth_order_loss(hr, fr, he, fe, valid=torch.zeros(8, dtype=torch.bool))
    assert none.item() == 0.0


def test_depth_order_shape_errors():
    x = torch.zeros(4)
    with pytest.raises(ValueError, match="face_rendered"):
        depth_order_loss(x, torch.zeros(3), x, x)
    with pytest.raises(ValueError, match="hand_rendered"):
        depth_order_loss(torch.zeros(2, 2), x, x, x)
    with pytest.raises(ValueError, match="valid"):
        depth_order_loss(x, x, x, x, valid=torch.ones(4))


def _masks(device, H=40, W=50):
    rows, cols = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    face = ((rows - 20) ** 2 + (cols - 20) ** 2) < 15**2
    hand = (cols >= 30) & (rows >= 10) & (rows < 30) & ~face
    return hand.to(device), face.to(device)


def test_sampler_respects_masks(device):
    hand, face = _masks(device)
    g = torch.Generator(device=device).manual_seed(1)
    hp, fp = sample_depth_pairs(hand, face, 500, generator=g)
    assert hp.shape == (500, 2) and fp.shape == (500, 2) and hp.dtype == torch.long
    assert hand[hp[:, 0], hp[:, 1]].all() and face[fp[:, 0], fp[:, 1]].all()
    # without a band the pairs cover the masks, not only the boundary
    assert torch.unique(hp[:, 1]).numel() > 10
    g2 = torch.Generator(device=device).manual_seed(1)
    hp2, fp2 = sample_depth_pairs(hand, face, 500, generator=g2)
    assert torch.equal(hp, hp2) and torch.equal(fp, fp2)


def test_sampler_band(device):
    hand, face = _masks(device)
    band = 3.0
    hp, fp = sample_depth_pairs(hand, face, 400, band=band)
    assert hand[hp[:, 0], hp[:, 1]].all() and face[fp[:, 0], fp[:, 1]].all()
    assert ((hp - fp).double().norm(dim=1) <= band + 1e-9).all()
    # brute force: the hand pixels with any face pixel within the band, all of them reachable
    hand_px, face_px = hand.nonzero().double(), face.nonzero().double()
    near = (torch.cdist(hand_px, face_px) <= band).any(1)
    eligible = {tuple(p) for p in hand.nonzero()[near].tolist()}
    drawn = {tuple(p) for p in hp.tolist()}
    assert drawn <= eligible
    assert len(drawn) > 0.8 * len(eligible)
    # a band smaller than the gap gives no pairs
    gap_hand = torch.zeros_like(hand)
    gap_hand[:, 45:] = True
    hp, fp = sample_depth_pairs(gap_hand & ~face, face, 10, band=2.0)
    assert hp.shape == (0, 2) and fp.shape == (0, 2)


def test_sampler_batched(device):
    hand, face = _masks(device)
    hands = torch.stack([hand, torch.zeros_like(hand), hand])
    faces = torch.stack([face, face, face])
    hp, fp = sample_depth_pairs(hands, faces, 30, band=4.0)
    assert hp.shape == (60, 3) and fp.shape == (60, 3)
    assert torch.equal(hp[:, 0], fp[:, 0])
    assert set(hp[:, 0].tolist()) == {0, 2}
    assert hands[hp[:, 0], hp[:, 1], hp[:, 2]].all() and faces[fp[:, 0], fp[:, 1], fp[:, 2]].all()


def test_sampler_errors():
    hand, face = _masks("cpu")
    with pytest.raises(ValueError, match="hand_mask"):
        sample_depth_pairs(hand.float(), face, 3)
    with pytest.raises(ValueError, match="face_mask"):
        sample_depth_pairs(hand, face[:-1], 3)
