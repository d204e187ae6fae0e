"""Loss terms of the head avatar (pure torch functions on network outputs).

Weights live in :class:`~warpavatar.avatar.config.AvatarConfig`; the combination
L = L_RGB + 2·L_mask + 1·L_lbs + 1000·L_contact + 10·L_reg (+ 0.1·L_eikonal) is assembled in
:meth:`warpavatar.avatar.model.HeadAvatar.losses`. Geometric quantities are compared in the
networks' normalised units (metres / normalisation radius, about 0.2 m for a head).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..ops.contact import contact_violation_loss

__all__ = ["rgb_loss", "mask_loss", "lbs_loss", "contact_loss", "contact_regulariser", "eikonal_loss"]


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` where ``mask``; 0 (with a graph) when the mask is empty."""
    m = mask.to(values.dtype)
    return (values * m).sum() / m.sum().clamp(min=1.0)


def rgb_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean L1 colour error over ``valid`` rays. pred, target [..., 3] in [0, 1]; valid [...] bool."""
    return _masked_mean((pred - target).abs().sum(-1) / 3.0, valid)


def mask_loss(sdf_normalised: torch.Tensor, target_face: torch.Tensor, hit: torch.Tensor, skip: torch.Tensor, alpha: float) -> torch.Tensor:
    """IDR's soft-silhouette loss: BCE(sigmoid(−α f), face mask) / α on the rays where the
    face was not both hit and wanted (a hit inside the mask is the RGB loss's business), skipping
    ``skip`` rays (the true hand pixels: the face there is hidden, its mask unknown).

    sdf_normalised [...] the SDF at the ray's surface / min-SDF point; target_face, hit, skip [...] bool.
    """
    use = ~(hit & target_face) & ~skip
    bce = F.binary_cross_entropy_with_logits(-alpha * sdf_normalised, target_face.to(sdf_normalised.dtype), reduction="none")
    return _masked_mean(bce, use) / alpha


def lbs_loss(pred: dict, target: dict, *, lambda_expression: float, lambda_pose: float, lambda_skinning: float,
             lambda_contact_basis: float) -> dict:
    """Head-model supervision of the deformation fields at points near the head mesh.

    ``pred`` / ``target`` hold "E" [.., n_e, 3], "P" [.., F, 3], "W" [.., J] and optionally "N"
    [.., n_k, 3] (missing in either: the term is 0). Returns the weighted terms and their sum
    under "lbs" (each a mean squared error times its λ).
    """
    out = {}
    out["lbs_expression"] = lambda_expression * F.mse_loss(pred["E"], target["E"])
    out["lbs_pose"] = lambda_pose * F.mse_loss(pred["P"], target["P"])
    out["lbs_skinning"] = lambda_skinning * F.mse_loss(pred["W"], target["W"])
    if pred.get("N") is not None and target.get("N") is not None:
        out["lbs_contact_basis"] = lambda_contact_basis * F.mse_loss(pred["N"], target["N"])
    else:
        out["lbs_contact_basis"] = pred["E"].new_zeros(())
    out["lbs"] = out["lbs_expression"] + out["lbs_pose"] + out["lbs_skinning"] + out["lbs_contact_basis"]
    return out


def contact_loss(face_sdf_at_hand: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """mean relu(margin − f) of the face SDF at hand-surface samples: the face must not occupy
    the hand (and, with a margin, keep that clearance from it)."""
    return contact_violation_loss(face_sdf_at_hand, margin)


def contact_regulariser(contact_offsets: torch.Tensor, outside: torch.Tensor) -> torch.Tensor:
    """Mean length of B_N [.., 3] over face samples ``outside`` [..] bool the hand."""
    return _masked_mean(contact_offsets.norm(dim=-1), outside)


def eikonal_loss(gradients: torch.Tensor) -> torch.Tensor:
    """mean (|∇f| − 1)² over gradients [.., 3]."""
    return ((gradients.norm(dim=-1) - 1.0) ** 2).mean()
