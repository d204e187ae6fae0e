"""The one interface behind every head and hand model (FLAME, MANO and the procedural ones).

A :class:`ParametricModel` is a ``torch.nn.Module`` whose buffers are the model's arrays, laid
out as in FLAME / MANO / smplx. Its :meth:`forward` is batched and differentiable:

1. shape and expression blend shapes:   v_s = T + S·β + E·ψ
2. joints from the rest mesh:           J = R · v_s
3. pose correctives:                    v_p = v_s + P · vec(R_j(θ) − I), j ≥ 1
4. forward kinematics along the tree:   T_j(θ, J)
5. linear blend skinning (Warp op):     v = Σ_j w_j T_j v_p, then global scale and translation
6. landmarks from the posed mesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .lbs import axis_angle_to_matrix, pose_features, rigid_joint_transforms, skin_points_reference

__all__ = ["ParametricModel", "ModelOutput"]


@dataclass
class ModelOutput:
    """Posed geometry. ``vertices`` [B, V, 3], ``joints`` [B, J, 3], ``landmarks`` [B, L, 3] (metres);
    ``transforms`` [B, J, 4, 4] are the skinning transforms (before global scale/translation)."""

    vertices: torch.Tensor
    joints: torch.Tensor
    landmarks: torch.Tensor
    transforms: torch.Tensor


class ParametricModel(torch.nn.Module):
    """A linear blend-skinned mesh model with shape, expression and pose parameters.

    Buffers (V vertices, F faces, J joints, L landmarks):
        v_template [V, 3] (m); faces [F, 3] long; parents [J] long (−1 at the root);
        j_regressor [J, V]; shapedirs [V, 3, n_shape]; exprdirs [V, 3, n_expr] (n_expr may be 0);
        posedirs [(J − 1)·9, V·3] (smplx layout); lbs_weights [V, J] (rows sum to 1);
        landmark_faces [L] long and landmark_bary [L, 3]: landmarks embedded in triangles.
    Plain attributes:
        name; kind ("head" or "hand"); joint_names [J]; regions {name: LongTensor of vertex ids};
        pose_lower / pose_upper [J·3] joint limits of the axis-angle pose in radians (or None).
    """

    def __init__(
        self,
        *,
        name: str,
        kind: str,
        v_template: torch.Tensor,
        faces: torch.Tensor,
        parents: torch.Tensor,
        j_regressor: torch.Tensor,
        shapedirs: torch.Tensor,
        exprdirs: torch.Tensor,
        posedirs: torch.Tensor,
        lbs_weights: torch.Tensor,
        landmark_faces: torch.Tensor,
        landmark_bary: torch.Tensor,
        joint_names: list[str],
        regions: dict[str, torch.Tensor] | None = None,
        pose_lower: torch.Tensor | None = None,
        pose_upper: torch.Tensor | None = None,
    ):
        super().__init__()
        V = v_template.shape[0]
        J = parents.shape[0]
        _check(v_template, (V, 3), "v_template")
        _check(faces, (None, 3), "faces")
        _check(j_regressor, (J, V), "j_regressor")
        _check(shapedirs, (V, 3, None), "shapedirs")
        _check(exprdirs, (V, 3, None), "exprdirs")
        _check(posedirs, ((J - 1) * 9, V * 3), "posedirs")
        _check(lbs_weights, (V, J), "lbs_weights")
        _check(landmark_bary, (landmark_faces.shape[0], 3), "landmark_bary")
        if len(joint_names) != J:
            raise ValueError(f"joint_names: expected {J} names, got {len(joint_names)}")
        self.name = name
        self.kind = kind
        self.joint_names = list(joint_names)
        f32 = torch.float32
        self.register_buffer("v_template", v_template.to(f32))
        self.register_buffer("faces", faces.to(torch.long))
        self.register_buffer("parents", parents.to(torch.long))
        self.register_buffer("j_regressor", j_regressor.to(f32))
        self.register_buffer("shapedirs", shapedirs.to(f32))
        self.register_buffer("exprdirs", exprdirs.to(f32))
        self.register_buffer("posedirs", posedirs.to(f32))
        self.register_buffer("lbs_weights", lbs_weights.to(f32))
        self.register_buffer("landmark_faces", landmark_faces.to(torch.long))
        self.register_buffer("landmark_bary", landmark_bary.to(f32))
        self.regions = {k: torch.as_tensor(v, dtype=torch.long) for k, v in (regions or {}).items()}
        self.pose_lower = None if pose_lower is None else torch.as_tensor(pose_lower, dtype=f32)
        self.pose_upper = None if pose_upper is None else torch.as_tensor(pose_upper, dtype=f32)

    # sizes -----------------------------------------------------------------------------------
    @property
    def vertex_count(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def joint_count(self) -> int:
        return int(self.parents.shape[0])

    @property
    def shape_count(self) -> int:
        return int(self.shapedirs.shape[2])

    @property
    def expression_count(self) -> int:
        return int(self.exprdirs.shape[2])

    @property
    def pose_size(self) -> int:
        return 3 * self.joint_count

    def region(self, name: str) -> torch.Tensor:
        """Vertex ids of a named region; a clear error lists the known names."""
        if name not in self.regions:
            raise KeyError(f"{self.name}: no region {name!r}; known: {sorted(self.regions)}")
        return self.regions[name].to(self.v_template.device)

    # forward ---------------------------------------------------------------------------------
    def forward(
        self,
        *,
        shape: torch.Tensor | None = None,
        expression: torch.Tensor | None = None,
        pose: torch.Tensor | None = None,
        translation: torch.Tensor | None = None,
        scale: torch.Tensor | None = None,
        batch_size: int | None = None,
        skinning: str = "warp",
    ) -> ModelOutput:
        """Pose the model.

        Args (all optional, zeros by default; B inferred from the first one given):
            shape: [B, n_shape] or fewer leading components.
            expression: [B, n_expr] or fewer leading components.
            pose: [B, J·3] axis-angle per joint (root first), radians.
            translation: [B, 3] metres, applied last.
            scale: [B] or [B, 1] uniform scale about the origin, applied before translation.
            skinning: "warp" (the Warp kernel op) or "torch" (the pure-torch reference).
        """
        B = _batch_size(batch_size, shape, expression, pose, translation, scale)
        dev, dt = self.v_template.device, self.v_template.dtype
        for t in (shape, expression, pose, translation, scale):
            if t is not None:
                dt = t.dtype if t.is_floating_point() else dt
        v = self.v_template.to(dt).expand(B, -1, -1)
        if shape is not None:
            v = v + _blend(self.shapedirs.to(dt), _check_params(shape, B, self.shape_count, "shape"))
        if expression is not None:
            v = v + _blend(self.exprdirs.to(dt), _check_params(expression, B, self.expression_count, "expression"))
        joints_rest = torch.einsum("jv,bvk->bjk", self.j_regressor.to(dt), v)
        if pose is None:
            pose = torch.zeros(B, self.pose_size, dtype=dt, device=dev)
        if tuple(pose.shape) != (B, self.pose_size):
            raise ValueError(f"pose: expected shape [{B}, {self.pose_size}], got {list(pose.shape)}")
        rot = axis_angle_to_matrix(pose.reshape(B, self.joint_count, 3))
        v = v + (pose_features(rot) @ self.posedirs.to(dt)).reshape(B, -1, 3)
        joints, transforms = rigid_joint_transforms(rot, joints_rest, self.parents)
        weights = self.lbs_weights.to(dt)
        if skinning == "warp":
            from ..ops.lbs import skin_points

            v = skin_points(v, weights, transforms)
        elif skinning == "torch":
            v = skin_points_reference(v, weights, transforms)
        else:
            raise ValueError(f"skinning: expected 'warp' or 'torch', got {skinning!r}")
        if scale is not None:
            s = scale.reshape(B, 1, 1).to(dt)
            v, joints = v * s, joints * s
        if translation is not None:
            if tuple(translation.shape) != (B, 3):
                raise ValueError(f"translation: expected shape [{B}, 3], got {list(translation.shape)}")
            v = v + translation[:, None]
            joints = joints + translation[:, None]
        landmarks = self.landmarks(v, joints)
        return ModelOutput(vertices=v, joints=joints, landmarks=landmarks, transforms=transforms)

    def landmarks(self, vertices: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
        """Landmarks [B, L, 3] from posed vertices (barycentric embedding); hands override this."""
        tri = self.faces[self.landmark_faces]  # [L, 3]
        corners = vertices[:, tri]  # [B, L, 3, 3]
        return (corners * self.landmark_bary.to(vertices.dtype)[None, :, :, None]).sum(2)

    def clamp_pose(self, pose: torch.Tensor) -> torch.Tensor:
        """Clamp an axis-angle pose [B, J·3] to the joint limits (identity when there are none)."""
        if self.pose_lower is None:
            return pose
        lo = self.pose_lower.to(pose)
        hi = self.pose_upper.to(pose)
        return torch.maximum(torch.minimum(pose, hi), lo)


def _blend(dirs: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
    return torch.einsum("vkc,bc->bvk", dirs[:, :, : coeffs.shape[1]], coeffs)


def _check_params(t: torch.Tensor, B: int, n: int, name: str) -> torch.Tensor:
    if t.ndim != 2 or t.shape[0] != B or t.shape[1] > n:
        raise ValueError(f"{name}: expected shape [{B}, <= {n}], got {list(t.shape)}")
    return t


def _batch_size(batch_size, *tensors) -> int:
    for t in tensors:
        if t is not None:
            return int(t.shape[0])
    return int(batch_size or 1)


def _check(t: torch.Tensor, shape: tuple, name: str) -> None:
    ok = t.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, t.shape))
    if not ok:
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name}: expected shape {want}, got {list(t.shape)}")
