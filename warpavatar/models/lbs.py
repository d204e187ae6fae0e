"""Linear blend skinning as a few pure torch functions (the reference for the Warp op).

Shapes use B = batch, V = vertices, J = joints. Rotations are axis-angle vectors [.., 3].
"""

from __future__ import annotations

import torch

__all__ = [
    "axis_angle_to_matrix",
    "pose_features",
    "rigid_joint_transforms",
    "skin_points_reference",
    "inverse_skin_points_reference",
]


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula. ``axis_angle`` [..., 3] → rotation matrices [..., 3, 3].

    Uses the series expansion of sin(θ)/θ and (1 − cos θ)/θ² near θ = 0, so the gradient at the
    identity is exact (a float64 gradcheck passes there).
    """
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True)[..., None]  # [..., 1, 1]
    small = theta2 < 1e-8
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe2.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / safe2)
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*axis_angle.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def pose_features(rot_mats: torch.Tensor) -> torch.Tensor:
    """Pose-corrective features: (R_j − I) of the non-root joints, flattened.

    ``rot_mats`` [B, J, 3, 3] → [B, (J − 1) · 9].
    """
    B, J = rot_mats.shape[:2]
    eye = torch.eye(3, dtype=rot_mats.dtype, device=rot_mats.device)
    return (rot_mats[:, 1:] - eye).reshape(B, (J - 1) * 9)


def rigid_joint_transforms(rot_mats: torch.Tensor, joints: torch.Tensor, parents: torch.Tensor):
    """Forward kinematics along the tree.

    Args:
        rot_mats: local joint rotations [B, J, 3, 3].
        joints: rest joint locations [B, J, 3] (metres).
        parents: parent index per joint [J], −1 for the root; parents precede children.

    Returns:
        posed_joints [B, J, 3] and the skinning transforms [B, J, 4, 4] that map a rest-pose
        point to its posed location (world transform times the inverse rest transform).
    """
    B, J = joints.shape[:2]
    # 1. joint offsets relative to the parent
    rel = joints.clone()
    rel[:, 1:] = joints[:, 1:] - joints[:, parents[1:]]
    # 2. local 4x4 transforms
    local = torch.zeros(B, J, 4, 4, dtype=joints.dtype, device=joints.device)
    local[:, :, :3, :3] = rot_mats
    local[:, :, :3, 3] = rel
    local[:, :, 3, 3] = 1.0
    # 3. chain them (J is small; a Python loop is the clearest form)
    chain = [local[:, 0]]
    parent = parents.tolist() if torch.is_tensor(parents) else list(parents)  # one host copy, not one sync per joint
    for j in range(1, J):
        chain.append(chain[int(parent[j])] @ local[:, j])
    world = torch.stack(chain, dim=1)
    posed_joints = world[:, :, :3, 3]
    # 4. remove the rest pose: T_j = W_j · [I | −j_rest]
    rest_correction = torch.einsum("bjik,bjk->bji", world[:, :, :3, :3], joints)
    skin = world.clone()
    skin[:, :, :3, 3] = world[:, :, :3, 3] - rest_correction
    return posed_joints, skin


def skin_points_reference(points: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """x' = (Σ_j w_j T_j) x for every point.

    Args:
        points: [B, N, 3] or [N, 3] (broadcast over the batch).
        weights: [B, N, J] or [N, J].
        transforms: [B, J, 4, 4].

    Returns:
        skinned points [B, N, 3].
    """
    B = transforms.shape[0]
    if points.ndim == 2:
        points = points.expand(B, -1, -1)
    if weights.ndim == 2:
        weights = weights.expand(B, -1, -1)
    blended = torch.einsum("bnj,bjik->bnik", weights, transforms)  # [B, N, 4, 4]
    return torch.einsum("bnik,bnk->bni", blended[:, :, :3, :3], points) + blended[:, :, :3, 3]


def inverse_skin_points_reference(points: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor, offsets=None) -> torch.Tensor:
    """x_c = A⁻¹ (x_d − t) − offsets with [A | t] = Σ_j w_j T_j, by ``torch.linalg.inv``.

    Shapes as :func:`skin_points_reference`; ``offsets`` [B, N, 3], [N, 3] or None. Returns [B, N, 3].
    """
    B = transforms.shape[0]
    if points.ndim == 2:
        points = points.expand(B, -1, -1)
    if weights.ndim == 2:
        weights = weights.expand(B, -1, -1)
    blended = torch.einsum("bnj,bjik->bnik", weights, transforms)
    A_inv = torch.linalg.inv(blended[:, :, :3, :3])
    x = torch.einsum("bnik,bnk->bni", A_inv, points - blended[:, :, :3, 3])
    return x if offsets is None else x - offsets
