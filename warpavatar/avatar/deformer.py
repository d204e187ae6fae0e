"""Frames, their per-frame head-model state, the backward deformation x_d -> x_c, and contact.

x_c = LBS⁻¹(x_p; J(β, ψ), θ, W) − B_E − B_P − B_N, with x_p = (x_d − t) / s the deformed point
with the tracked global scale s and translation t undone, and

* B_E = Σ_i ψ_i E_i (expression blendshapes E predicted at x_d),
* B_P = Σ_f pf_f(θ) P_f with pf = vec(R_j(θ) − I) of the non-root joints (pose correctives),
* B_N = Σ_k φ_k(l) N_k(x_c', l) (contact blendshapes, :class:`ContactDeformer`), evaluated at
  x_c' = LBS⁻¹(x_p) − B_E − B_P: N depends on x_c, which depends on B_N, and one fixed-point step
  is what a backward deformation can afford (B_N is a few millimetres, N varies over centimetres).

The inverse skinning is the Warp op :func:`warpavatar.ops.lbs.inverse_skin_points`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import nn

from ..camera import PinholeCamera
from ..models.lbs import axis_angle_to_matrix, pose_features
from ..ops.lbs import inverse_skin_points
from .networks import PositionalEncoding, mlp

__all__ = ["FrameBatch", "FrameState", "ContactDeformer", "inverse_deform", "blend_offsets"]


@dataclass
class FrameBatch:
    """What the avatar needs of B frames (all tensors on one device).

    frame_index [B] long: row of the frame in the contact-latent table.
    cameras: B :class:`~warpavatar.camera.PinholeCamera` of one image size H x W.
    pose [B, 15] head axis-angle (FLAME layout, radians); expression [B, n] (n may be fewer than
    the model's); shape [B, n_s] or None; translation [B, 3] m or None; scale [B] or None.
    hand_vertices [B, V_h, 3] tracked hand mesh in world space [m], or None (no hand).
    image [B, H, W, 3] float RGB in [0, 1]; face_mask, hand_mask [B, H, W] bool: needed for
    the losses only (None for plain rendering); depth [B, H, W] float, 0 where unknown: the
    depth map L_depth compares with (metric z [m], or a monocular estimate), or None.
    """

    frame_index: torch.Tensor
    cameras: list
    pose: torch.Tensor
    expression: torch.Tensor
    shape: torch.Tensor | None = None
    translation: torch.Tensor | None = None
    scale: torch.Tensor | None = None
    hand_vertices: torch.Tensor | None = None
    image: torch.Tensor | None = None
    face_mask: torch.Tensor | None = None
    hand_mask: torch.Tensor | None = None
    depth: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.pose.shape[0])

    @property
    def device(self) -> torch.device:
        return self.pose.device

    def to(self, device) -> "FrameBatch":
        moved = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                moved[f.name] = v.to(device)
            elif f.name == "cameras":
                moved[f.name] = [c.to(device=device) for c in v]
            else:
                moved[f.name] = v
        return replace(self, **moved)

    def validate(self) -> None:
        B = self.batch_size
        if self.pose.ndim != 2:
            raise ValueError(f"pose: expected shape [B, 15], got {list(self.pose.shape)}")
        if self.frame_index.shape != (B,):
            raise ValueError(f"frame_index: expected shape [{B}], got {list(self.frame_index.shape)}")
        if len(self.cameras) != B or not all(isinstance(c, PinholeCamera) for c in self.cameras):
            raise ValueError(f"cameras: expected a list of {B} PinholeCamera")
        if self.expression.ndim != 2 or self.expression.shape[0] != B:
            raise ValueError(f"expression: expected shape [{B}, n], got {list(self.expression.shape)}")
        if self.translation is not None and tuple(self.translation.shape) != (B, 3):
            raise ValueError(f"translation: expected shape [{B}, 3], got {list(self.translation.shape)}")
        if self.scale is not None and self.scale.numel() != B:
            raise ValueError(f"scale: expected shape [{B}], got {list(self.scale.shape)}")
        if self.hand_vertices is not None and (self.hand_vertices.ndim != 3 or self.hand_vertices.shape[0] != B):
            raise ValueError(f"hand_vertices: expected shape [{B}, V_h, 3], got {list(self.hand_vertices.shape)}")
        H, W = self.cameras[0].height, self.cameras[0].width
        for name in ("face_mask", "hand_mask", "depth"):
            m = getattr(self, name)
            if m is not None and tuple(m.shape) != (B, H, W):
                raise ValueError(f"{name}: expected shape [{B}, {H}, {W}], got {list(m.shape)}")
        if self.image is not None and tuple(self.image.shape) != (B, H, W, 3):
            raise ValueError(f"image: expected shape [{B}, {H}, {W}, 3], got {list(self.image.shape)}")


@dataclass
class FrameState:
    """Per-frame quantities derived once from a :class:`FrameBatch` and the head model (detached).

    transforms [B, J, 4, 4]: the model's skinning transforms (no global scale / translation);
    scale [B]; translation [B, 3] m; pose_features [B, (J−1)·9]; expression [B, n_e] (padded or
    cut to the avatar's n_e); condition [B, 15 + n_e] = (θ, ψ) for the networks;
    head_vertices [B, V, 3] posed head-model mesh in world space [m];
    canonical_vertices [B, V, 3] the model's template + shape blend (canonical space, m);
    center [B, 3], radius [B] bounding sphere of the posed head in world space [m];
    frame_index [B]; frame: the batch itself.
    """

    transforms: torch.Tensor
    scale: torch.Tensor
    translation: torch.Tensor
    pose_features: torch.Tensor
    expression: torch.Tensor
    condition: torch.Tensor
    head_vertices: torch.Tensor
    canonical_vertices: torch.Tensor
    center: torch.Tensor
    radius: torch.Tensor
    frame_index: torch.Tensor
    frame: FrameBatch


@torch.no_grad()
def prepare_frame_state(head_model, frame: FrameBatch, expression_count: int, bound_scale: float) -> FrameState:
    """Run the head model once for the frames and keep what the deformation needs."""
    frame.validate()
    B = frame.batch_size
    dev = frame.device
    pose = frame.pose.float()
    expr = frame.expression.float()[:, : head_model.expression_count]
    shape = None if frame.shape is None else frame.shape.float()[:, : head_model.shape_count]
    out = head_model(shape=shape, expression=expr, pose=pose, translation=frame.translation, scale=frame.scale)
    scale = torch.ones(B, device=dev) if frame.scale is None else frame.scale.reshape(B).float()
    trans = torch.zeros(B, 3, device=dev) if frame.translation is None else frame.translation.float()
    rot = axis_angle_to_matrix(pose.reshape(B, head_model.joint_count, 3))
    pf = pose_features(rot)
    e = torch.zeros(B, expression_count, device=dev)
    n = min(expression_count, expr.shape[1])
    e[:, :n] = expr[:, :n]
    canon = head_model.v_template.float().expand(B, -1, -1)
    if shape is not None:
        canon = canon + torch.einsum("vkc,bc->bvk", head_model.shapedirs[:, :, : shape.shape[1]], shape)
    verts = out.vertices.float()
    lo, hi = verts.min(1).values, verts.max(1).values
    center = 0.5 * (lo + hi)
    radius = (verts - center[:, None]).norm(dim=-1).max(1).values * bound_scale
    return FrameState(
        transforms=out.transforms.float(),
        scale=scale,
        translation=trans,
        pose_features=pf,
        expression=e,
        condition=torch.cat([pose, e], dim=-1),
        head_vertices=verts,
        canonical_vertices=canon.contiguous(),
        center=center,
        radius=radius,
        frame_index=frame.frame_index.long(),
        frame=frame,
    )


def blend_offsets(expression: torch.Tensor, E: torch.Tensor, pose_feats: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """B_E + B_P = Σ_i ψ_i E_i + Σ_f pf_f P_f.

    expression [B, n_e]; E [B, N, n_e, 3]; pose_feats [B, F]; P [B, N, F, 3] -> [B, N, 3].
    """
    return torch.einsum("be,bnec->bnc", expression, E) + torch.einsum("bf,bnfc->bnc", pose_feats, P)


def inverse_deform(points_posed: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor, offsets: torch.Tensor | None) -> torch.Tensor:
    """x_c = (Σ_j w_j T_j)⁻¹ x_p − offsets (Warp inverse-LBS op).

    points_posed [B, N, 3] m (global scale / translation already undone); weights [B, N, J];
    transforms [B, J, 4, 4]; offsets [B, N, 3] m (B_E + B_P (+ B_N)) or None. Returns [B, N, 3].
    """
    return inverse_skin_points(points_posed, weights, transforms, offsets)


def blended_rotation(weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """The 3x3 part A of Σ_j w_j T_j, [B, N, 3, 3] (torch: used for normals, where its
    gradient w.r.t. the weights matters and the op's backward is first order only)."""
    return torch.einsum("bnj,bjik->bnik", weights, transforms[:, :, :3, :3])


class ContactDeformer(nn.Module):
    """Hand-contact deformation: latent l_f per frame -> φ ∈ R^{n_k}; (x_c, l) -> N (n_k x 3).

    ``offsets(u_c [B, N, 3], frame_index [B]) -> B_N [B, N, 3]`` in normalised units,
    ``B_N = g_f Σ_k φ_k N_k``. Latents start at N(0, 0.01²) and the φ head at small weights so
    B_N starts near (but not exactly at) zero, and every part receives gradients from step one.
    ``frame_gate`` [frame_count] (buffer, 1 by default, not saved: the fit sets it from its frames)
    is g_f: 0 for a frame where the hand does not touch, so that frame carries no contact
    deformation whatever its latent (a per-frame latent alone let a hovering frame share the
    pressing frames' dent: docs/fit_prior.md, "Contact gate").
    """

    def __init__(self, *, frame_count: int, latent_dim: int, components: int, width: int, depth: int,
                 frequencies: int, coefficient_width: int):
        super().__init__()
        self.components = int(components)
        self.latents = nn.Embedding(int(frame_count), int(latent_dim))
        nn.init.normal_(self.latents.weight, 0.0, 0.01)
        self.coefficient_net = mlp(latent_dim, coefficient_width, 1, self.components, activation=nn.ReLU)
        nn.init.normal_(self.coefficient_net[-1].weight, 0.0, 1e-2)
        nn.init.zeros_(self.coefficient_net[-1].bias)
        self.encoding = PositionalEncoding(3, frequencies)
        self.blendshape_net = mlp(self.encoding.out_dim + latent_dim, width, depth, 3 * self.components, beta=100.0)
        self.register_buffer("frame_gate", torch.ones(int(frame_count)), persistent=False)

    def latent(self, frame_index: torch.Tensor) -> torch.Tensor:
        return self.latents(frame_index.long())

    def coefficients(self, frame_index: torch.Tensor) -> torch.Tensor:
        """φ [B, n_k] (normalised length units)."""
        return self.coefficient_net(self.latent(frame_index))

    def blendshapes(self, u_c: torch.Tensor, frame_index: torch.Tensor) -> torch.Tensor:
        """N [B, N, n_k, 3] (unitless, comparable with an orthonormal PCA basis)."""
        B, N = u_c.shape[:2]
        lat = self.latent(frame_index)[:, None, :].expand(B, N, -1)
        out = self.blendshape_net(torch.cat([self.encoding(u_c), lat], dim=-1))
        return out.reshape(B, N, self.components, 3)

    def forward(self, u_c: torch.Tensor, frame_index: torch.Tensor) -> torch.Tensor:
        """B_N (see :meth:`offsets`)."""
        return self.offsets(u_c, frame_index)

    def offsets(self, u_c: torch.Tensor, frame_index: torch.Tensor, *, frozen: bool = False) -> torch.Tensor:
        """B_N [B, N, 3] = g_f Σ_k φ_k N_k (normalised units). ``frozen``: the parameters as
        constants (gradients reach ``u_c`` only), for loss terms that must not train the contact
        deformer."""
        if frozen:
            from torch.func import functional_call

            params = {k: v.detach() for k, v in self.named_parameters()}
            return functional_call(self, params, (u_c, frame_index))
        phi = self.coefficients(frame_index) * self.frame_gate[frame_index.long()][:, None]
        return torch.einsum("bk,bnkc->bnc", phi, self.blendshapes(u_c, frame_index))
