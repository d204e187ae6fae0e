"""Depth-order (ranking) loss between hand and face pixels, and the pixel-pair sampler.

The tracking stage compares the *order* of hand and face depths: an estimated depth map (a
monocular depth network) says which of a hand pixel and a face pixel is nearer, and the loss
pushes the rendered depths into the same order without trusting the estimate's scale.

Both functions are plain torch on purpose: the loss is an elementwise hinge on a few thousand
gathered pixels, and the sampler is index bookkeeping (nonzero, randint, multinomial) on masks
that are already torch tensors; a Warp kernel would add copies and a custom backward for no
speed-up.
"""

from __future__ import annotations

import torch

__all__ = ["depth_order_loss", "sample_depth_pairs"]


def depth_order_loss(
    hand_rendered: torch.Tensor,
    face_rendered: torch.Tensor,
    hand_estimated: torch.Tensor,
    face_estimated: torch.Tensor,
    *,
    margin: float = 0.0,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """``mean max(0, −sign(p_h − p_f) · (p̂_h − p̂_f) + margin)`` over pixel pairs.

    Args:
        hand_rendered, face_rendered: rendered depths p̂ [m] at the hand / face pixel of each
            pair, shape [P] (gradient flows to these only).
        hand_estimated, face_estimated: estimated depths p (any monotone depth scale, only their
            order is used), shape [P]; detached.
        margin: hinge margin in the rendered depth's unit [m]: the rendered depths must differ by
            at least this much in the estimated order.
        valid: optional bool mask [P] of the pairs to use.

    Depth is distance along the camera's z (OpenCV: z forward), so smaller is nearer. A pair
    whose estimated depths are equal (sign 0) carries no order and is left out, as are invalid
    pairs. Returns the mean over the remaining pairs; 0 (attached to the graph) when none remain.

    Example: estimate says the hand is in front (p_h < p_f, sign −1) but the rendering has it
    behind (p̂_h > p̂_f): the loss is p̂_h − p̂_f + margin > 0 and its gradient is +1/P on p̂_h,
    so gradient descent moves the rendered hand forward.
    """
    shape = hand_rendered.shape
    if hand_rendered.ndim != 1:
        raise ValueError(f"hand_rendered: expected shape [P], got {list(shape)}")
    for name, t in (("face_rendered", face_rendered), ("hand_estimated", hand_estimated), ("face_estimated", face_estimated)):
        if t.shape != shape:
            raise ValueError(f"{name}: expected shape {list(shape)} (as hand_rendered), got {list(t.shape)}")
    if valid is not None and (valid.shape != shape or valid.dtype != torch.bool):
        raise ValueError(f"valid: expected a bool tensor of shape {list(shape)}, got {valid.dtype} {list(valid.shape)}")

    order = torch.sign(hand_estimated.detach() - face_estimated.detach()).to(hand_rendered.dtype)
    hinge = torch.relu(-order * (hand_rendered - face_rendered) + margin)
    use = order != 0
    if valid is not None:
        use = use & valid.to(use.device)
    count = use.sum().to(hinge.dtype)
    # no host sync: with no pair left the numerator is 0 and the denominator is made 1
    return (hinge * use.to(hinge.dtype)).sum() / torch.where(count > 0, count, torch.ones_like(count))


def sample_depth_pairs(
    hand_mask: torch.Tensor,
    face_mask: torch.Tensor,
    count: int,
    *,
    band: float | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random (hand pixel, face pixel) pairs for :func:`depth_order_loss`.

    Args:
        hand_mask, face_mask: bool masks [H, W], or [B, H, W] for a batch of frames.
        count: pairs per frame.
        band: if given [pixels], only pairs whose two pixels are at most ``band`` apart
            (Euclidean), i.e. pairs straddling the hand-face boundary where the order matters.
            The hand pixel is drawn uniformly among hand pixels that have a face pixel within the
            band, then the face pixel uniformly among those within the band of it. Memory grows
            as count · (2·band + 1)².
        generator: a torch.Generator on the masks' device, for reproducible draws.

    Returns:
        For [H, W] masks: hand_pixels, face_pixels, each [count, 2] long (row, col); [0, 2] when
        either mask (within the band) is empty.
        For [B, H, W] masks: each [N, 3] long (frame, row, col), ``count`` pairs for each frame
        that has a valid pair (frames without one contribute none), frames in order.
        Pairs are drawn with replacement.
    """
    if hand_mask.ndim not in (2, 3) or hand_mask.dtype != torch.bool:
        raise ValueError(f"hand_mask: expected a bool tensor [H, W] or [B, H, W], got {hand_mask.dtype} {list(hand_mask.shape)}")
    if face_mask.shape != hand_mask.shape or face_mask.dtype != torch.bool:
        raise ValueError(f"face_mask: expected a bool tensor of shape {list(hand_mask.shape)}, got {face_mask.dtype} {list(face_mask.shape)}")
    if count < 0:
        raise ValueError(f"count: expected >= 0, got {count}")
    if band is not None and not band >= 0:
        raise ValueError(f"band: expected a distance >= 0 in pixels or None, got {band}")

    if hand_mask.ndim == 2:
        return _sample_frame(hand_mask, face_mask, count, band, generator)
    hands, faces = [], []
    for b in range(hand_mask.shape[0]):
        h, f = _sample_frame(hand_mask[b], face_mask[b], count, band, generator)
        frame = torch.full((h.shape[0], 1), b, dtype=torch.long, device=h.device)
        hands.append(torch.cat([frame, h], 1))
        faces.append(torch.cat([frame, f], 1))
    return torch.cat(hands), torch.cat(faces)


def _sample_frame(hand_mask, face_mask, count, band, generator):
    device = hand_mask.device
    empty = torch.zeros((0, 2), dtype=torch.long, device=device)
    if band is None:
        hand_px = hand_mask.nonzero()
        face_px = face_mask.nonzero()
        if hand_px.shape[0] == 0 or face_px.shape[0] == 0 or count == 0:
            return empty, empty.clone()
        hi = torch.randint(hand_px.shape[0], (count,), device=device, generator=generator)
        fi = torch.randint(face_px.shape[0], (count,), device=device, generator=generator)
        return hand_px[hi], face_px[fi]

    # offsets of the disk of radius `band`
    reach = int(band)
    span = torch.arange(-reach, reach + 1, device=device)
    offsets = torch.stack(torch.meshgrid(span, span, indexing="ij"), -1).reshape(-1, 2)
    offsets = offsets[(offsets.square().sum(-1)) <= band * band]

    # hand pixels with a face pixel in the disk: dilate the face mask by the disk
    H, W = face_mask.shape
    padded = torch.nn.functional.pad(face_mask, (reach, reach, reach, reach))
    near_face = torch.zeros_like(face_mask)
    for dr, dc in offsets.tolist():
        near_face |= padded[reach + dr : reach + dr + H, reach + dc : reach + dc + W]
    hand_px = (hand_mask & near_face).nonzero()
    if hand_px.shape[0] == 0 or count == 0:
        return empty, empty.clone()
    hi = torch.randint(hand_px.shape[0], (count,), device=device, generator=generator)
    hand_sel = hand_px[hi]  # [count, 2]

    # face candidates around each selected hand pixel, then one drawn uniformly among them
    cand = hand_sel[:, None, :] + offsets[None, :, :]  # [count, O, 2]
    inside = (cand[..., 0] >= 0) & (cand[..., 0] < H) & (cand[..., 1] >= 0) & (cand[..., 1] < W)
    rows = cand[..., 0].clamp(0, H - 1)
    cols = cand[..., 1].clamp(0, W - 1)
    ok = inside & face_mask[rows, cols]
    pick = torch.multinomial(ok.to(torch.float32), 1, generator=generator)[:, 0]
    face_sel = cand[torch.arange(count, device=device), pick]
    return hand_sel, face_sel
