"""Forward and inverse linear blend skinning (Warp kernels behind torch autograd functions).

Shapes use B = batch, N = points, J = joints. Positions are in metres. Transforms are affine
4x4 matrices (last row 0 0 0 1; only the top three rows are read). ``float32`` and ``float64``
are supported; mixed inputs are promoted to the wider type. One Warp launch covers all B·N points.

The pure-torch reference of the forward map is
:func:`warpavatar.models.lbs.skin_points_reference`.
"""

from __future__ import annotations

import torch

from ..interop import init_warp, to_warp, torch_stream, warp_device

__all__ = ["skin_points", "inverse_skin_points"]


# ----------------------------------------------------------------------------- shape checks


def _shape(t: torch.Tensor) -> list[int]:
    return list(t.shape)


def _check_transforms(transforms) -> tuple[int, int]:
    if not isinstance(transforms, torch.Tensor):
        raise ValueError(f"transforms: expected a torch.Tensor of shape [B, J, 4, 4], got {type(transforms).__name__}")
    if transforms.ndim != 4 or tuple(transforms.shape[2:]) != (4, 4) or transforms.shape[1] < 1:
        raise ValueError(f"transforms: expected shape [B, J, 4, 4] with J >= 1, got {_shape(transforms)}")
    return int(transforms.shape[0]), int(transforms.shape[1])


def _check_rows(name: str, t, B: int, N: int | None, width: int, width_name: str) -> tuple[int, bool]:
    """Check a [N, width] or [B, N, width] tensor; return (N, batched)."""
    expected = f"[N, {width_name}] or [B, N, {width_name}]"
    known = ([f"B={B}"] + ([f"N={N}"] if N is not None else []) + ([f"{width_name}={width}"] if width_name != str(width) else []))
    where = f" with {', '.join(known)}"
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor of shape {expected}{where}, got {type(t).__name__}")
    ok = t.ndim in (2, 3) and t.shape[-1] == width
    if ok and t.ndim == 3:
        ok = t.shape[0] == B
    if ok and N is not None:
        ok = t.shape[-2] == N
    if not ok:
        raise ValueError(f"{name}: expected shape {expected}{where}, got {_shape(t)}")
    return int(t.shape[-2]), t.ndim == 3


def _common_dtype_device(tensors: dict[str, torch.Tensor]) -> tuple[torch.dtype, torch.device]:
    dtype = None
    device = None
    for name, t in tensors.items():
        if t.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"{name}: expected dtype float32 or float64, got {t.dtype}")
        dtype = t.dtype if dtype is None else torch.promote_types(dtype, t.dtype)
        if device is None:
            device = t.device
        elif t.device != device:
            first = next(iter(tensors))
            raise ValueError(f"{name}: expected device {device} (the device of {first}), got {t.device}")
    return dtype, device


def _warp_types(dtype: torch.dtype):
    wp = init_warp()
    if dtype == torch.float64:
        return wp.vec3d, wp.mat44d
    return wp.vec3f, wp.mat44f


def _flat_rows(t: torch.Tensor) -> torch.Tensor:
    """[N, k] or [B, N, k] → contiguous [rows, k]."""
    return t.reshape(-1, t.shape[-1]).contiguous()


# ----------------------------------------------------------------------------- autograd functions


class _SkinPoints(torch.autograd.Function):
    """x' = (Σ_j w_j T_j) x. Inputs already checked, same dtype and device, contiguous."""

    @staticmethod
    def forward(ctx, points, weights, transforms, point_count: int):
        wp = init_warp()
        from warpavatar.kernels.lbs import skin_points_kernel

        B = transforms.shape[0]
        vec3, mat44 = _warp_types(points.dtype)
        out = torch.empty(B * point_count, 3, dtype=points.dtype, device=points.device)
        batched = (int(points.shape[0] != point_count), int(weights.shape[0] != point_count))
        with torch_stream(points.device):
            wp.launch(
                skin_points_kernel,
                dim=B * point_count,
                inputs=[to_warp(points, vec3), to_warp(weights), to_warp(transforms, mat44), point_count, *batched],
                outputs=[to_warp(out, vec3)],
                device=warp_device(points.device),
            )
        ctx.save_for_backward(points, weights, transforms)
        ctx.point_count = point_count
        ctx.batched = batched
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        wp = init_warp()
        from warpavatar.kernels.lbs import skin_points_kernel

        points, weights, transforms = ctx.saved_tensors
        N = ctx.point_count
        B = transforms.shape[0]
        vec3, mat44 = _warp_types(points.dtype)
        need_p, need_w, need_t = ctx.needs_input_grad[:3]
        # fresh zeroed buffers every call: the adjoint accumulates into them with atomic adds
        # (which is also what sums the gradients of batch-broadcast points and weights)
        grad_p = torch.zeros_like(points) if need_p else None
        grad_w = torch.zeros_like(weights) if need_w else None
        grad_t = torch.zeros_like(transforms) if need_t else None
        scratch = torch.empty(B * N, 3, dtype=points.dtype, device=points.device)
        with torch_stream(points.device):
            wp.launch(
                skin_points_kernel,
                dim=B * N,
                inputs=[to_warp(points, vec3), to_warp(weights), to_warp(transforms, mat44), N, *ctx.batched],
                outputs=[to_warp(scratch, vec3)],
                adj_inputs=[
                    None if grad_p is None else to_warp(grad_p, vec3),
                    None if grad_w is None else to_warp(grad_w),
                    None if grad_t is None else to_warp(grad_t, mat44),
                    0, 0, 0,
                ],  # fmt: skip
                adj_outputs=[to_warp(grad_out.contiguous(), vec3)],
                adjoint=True,
                device=warp_device(points.device),
            )
        return grad_p, grad_w, grad_t, None


class _InverseSkinPoints(torch.autograd.Function):
    """x_c = (Σ_j w_j T_j)⁻¹ x_d − offsets. ``offsets`` is None or a checked [rows, 3] tensor."""

    @staticmethod
    def forward(ctx, points, weights, transforms, offsets, point_count: int):
        wp = init_warp()
        from warpavatar.kernels.lbs import inverse_skin_points_kernel

        B = transforms.shape[0]
        vec3, mat44 = _warp_types(points.dtype)
        out = torch.empty(B * point_count, 3, dtype=points.dtype, device=points.device)
        batched = (int(points.shape[0] != point_count), int(weights.shape[0] != point_count))
        if offsets is None:
            offsets_mode = 0
            offsets_arg = torch.zeros(0, 3, dtype=points.dtype, device=points.device)
        else:
            offsets_mode = 1 if offsets.shape[0] == point_count else 2
            offsets_arg = offsets
        with torch_stream(points.device):
            wp.launch(
                inverse_skin_points_kernel,
                dim=B * point_count,
                inputs=[
                    to_warp(points, vec3), to_warp(weights), to_warp(transforms, mat44), to_warp(offsets_arg, vec3),
                    point_count, *batched, offsets_mode,
                ],  # fmt: skip
                outputs=[to_warp(out, vec3)],
                device=warp_device(points.device),
            )
        ctx.save_for_backward(points, weights, transforms, offsets_arg)
        ctx.point_count = point_count
        ctx.batched = batched
        ctx.offsets_mode = offsets_mode
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        wp = init_warp()
        from warpavatar.kernels.lbs import inverse_skin_points_kernel

        points, weights, transforms, offsets_arg = ctx.saved_tensors
        N = ctx.point_count
        B = transforms.shape[0]
        vec3, mat44 = _warp_types(points.dtype)
        need_p, need_w, need_t, need_o = ctx.needs_input_grad[:4]
        need_o = need_o and ctx.offsets_mode != 0
        # fresh zeroed buffers every call (the adjoint accumulates with atomic adds)
        grad_p = torch.zeros_like(points) if need_p else None
        grad_w = torch.zeros_like(weights) if need_w else None
        grad_t = torch.zeros_like(transforms) if need_t else None
        grad_o = torch.zeros_like(offsets_arg) if need_o else None
        scratch = torch.empty(B * N, 3, dtype=points.dtype, device=points.device)
        with torch_stream(points.device):
            wp.launch(
                inverse_skin_points_kernel,
                dim=B * N,
                inputs=[
                    to_warp(points, vec3), to_warp(weights), to_warp(transforms, mat44), to_warp(offsets_arg, vec3),
                    N, *ctx.batched, ctx.offsets_mode,
                ],  # fmt: skip
                outputs=[to_warp(scratch, vec3)],
                adj_inputs=[
                    None if grad_p is None else to_warp(grad_p, vec3),
                    None if grad_w is None else to_warp(grad_w),
                    None if grad_t is None else to_warp(grad_t, mat44),
                    None if grad_o is None else to_warp(grad_o, vec3),
                    0, 0, 0, 0,
                ],  # fmt: skip
                adj_outputs=[to_warp(grad_out.contiguous(), vec3)],
                adjoint=True,
                device=warp_device(points.device),
            )
        return grad_p, grad_w, grad_t, grad_o, None


# ----------------------------------------------------------------------------- public ops


def skin_points(points: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning: x' = (Σ_j w_j T_j) x for every point of every batch element.

    Args:
        points: rest positions [m], shape [B, N, 3] or [N, 3] (shared by the batch).
        weights: skinning weights, shape [B, N, J] or [N, J] (not required to sum to 1).
        transforms: affine skinning transforms, shape [B, J, 4, 4] (last row 0 0 0 1, not read).

    Returns:
        skinned positions [m], shape [B, N, 3]. Differentiable w.r.t. all three inputs;
        gradients of batch-shared points / weights are summed over the batch.
    """
    B, J = _check_transforms(transforms)
    N, _ = _check_rows("points", points, B, None, 3, "3")
    _check_rows("weights", weights, B, N, J, "J")
    dtype, _ = _common_dtype_device({"points": points, "weights": weights, "transforms": transforms})
    out = _SkinPoints.apply(
        _flat_rows(points.to(dtype)), _flat_rows(weights.to(dtype)), transforms.to(dtype).contiguous(), N
    )
    return out.reshape(B, N, 3)


def inverse_skin_points(
    points: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    offsets: torch.Tensor | None = None,
) -> torch.Tensor:
    """Inverse linear blend skinning: x_c = (Σ_j w_j T_j)⁻¹ x_d − offsets.

    The blended affine map [A | t] is inverted through its 3x3 part, A⁻¹ (x_d − t), so the
    result is well defined whenever the blended A is invertible (weights need not sum to 1).

    Args:
        points: deformed positions x_d [m], shape [B, N, 3] or [N, 3] (shared by the batch).
        weights: per-point skinning weights, shape [B, N, J] or [N, J].
        transforms: affine skinning transforms, shape [B, J, 4, 4] (last row 0 0 0 1, not read).
        offsets: canonical-space offsets subtracted at the end [m] (e.g. blendshape
            displacements), shape [B, N, 3] or [N, 3], or None.

    Returns:
        canonical positions x_c [m], shape [B, N, 3]. Differentiable w.r.t. every input.
    """
    B, J = _check_transforms(transforms)
    N, _ = _check_rows("points", points, B, None, 3, "3")
    _check_rows("weights", weights, B, N, J, "J")
    tensors = {"points": points, "weights": weights, "transforms": transforms}
    if offsets is not None:
        _check_rows("offsets", offsets, B, N, 3, "3")
        tensors["offsets"] = offsets
    dtype, _ = _common_dtype_device(tensors)
    out = _InverseSkinPoints.apply(
        _flat_rows(points.to(dtype)),
        _flat_rows(weights.to(dtype)),
        transforms.to(dtype).contiguous(),
        None if offsets is None else _flat_rows(offsets.to(dtype)),
        N,
    )
    return out.reshape(B, N, 3)
