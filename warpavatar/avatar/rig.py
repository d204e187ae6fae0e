"""The fitted avatar as a rigged mesh that other tools can drive: :class:`Rig`.

A rig is the canonical surface of the learned SDF with, per vertex, everything the networks
would apply to it, sampled once, so that posing needs numpy alone (:func:`pose_rig`):

    v = s · Σ_j w_j T_j(θ, J(ψ)) · (x + Σ_i ψ_i E_i + Σ_f pf_f(θ) P_f + Σ_k φ_k N_k) + t

with x the canonical vertex, w the skinning weights over the head model's joints, E the
expression blend shapes, P the pose correctives (pf = vec(R_j − I) of the non-root joints, as the
avatar and FLAME use), N the contact blend shapes with per-frame coefficients φ, T_j the head
model's forward kinematics about its rest joints J(ψ) = J_0 + Σ_i ψ_i ∂J/∂ψ_i (the joints move
with the expression, as FLAME's regressor makes them), s, t the frame's global scale and
translation. This is the avatar's own deformation read forward.

The avatar learns a *backward* field: W, E and P are predicted at the deformed point and
conditioned on the frame's pose and expression, N on the frame's latent. :func:`rig_from_run`
therefore finds, in every fitted frame, where each canonical vertex lands (a fixed-point
iteration of the backward map, ``x_p ← x_p + A (x − x_c(x_p))`` with A the blended skinning
rotation), reads the fields there, and keeps the mean over frames of W, E, P and of the rendered
colour. The contact fields of the frames (B_N per vertex, one [V, 3] field per frame) become a
linear basis by SVD: the components (as many as the fields need, at most
:data:`MAX_CONTACT_SHAPES`) are the morph targets N, and each frame's φ are its coordinates, so
every fitted frame's contact is reproduced and new ones are blends of the learned dents. How
closely the rig reproduces each frame (its vertices against that frame's marching-cubes surface
of the deformed SDF) is measured by :func:`rig_round_trip` and written beside the files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Rig", "pose_rig", "rig_from_run", "rig_round_trip", "rig_face_mask", "joint_transforms", "MAX_CONTACT_SHAPES", "CONTACT_ENERGY"]

MAX_CONTACT_SHAPES = 32  # morph targets for the contact; a short video's frames need far fewer
CONTACT_ENERGY = 1.0 - 1e-6  # the fraction of the frames' contact fields' energy the basis keeps


@dataclass
class Rig:
    """A rigged avatar, numpy arrays in metres (V vertices, J joints, E expressions, F = 9 (J − 1)
    pose features, K contact shapes, T animation frames).

    vertices [V, 3] canonical; faces [F_t, 3]; colors [V, 3] in [0, 1]; joint_names [J];
    parents [J] (−1 at the root); rest_joints [J, 3] = J_0 (neutral expression);
    joint_expression [E, J, 3] = ∂J/∂ψ; weights [V, J] (rows sum to 1); expression_shapes
    [E, V, 3]; pose_shapes [F, V, 3]; contact_shapes [K, V, 3]; and the fitted sequence as an
    animation: frame_names [T], fps, expression [T, E], pose [T, 3 J] (axis-angle, the head
    model's layout), translation [T, 3], scale [T], contact [T, K] (φ).
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    joint_names: list
    parents: np.ndarray
    rest_joints: np.ndarray
    joint_expression: np.ndarray
    weights: np.ndarray
    expression_shapes: np.ndarray
    pose_shapes: np.ndarray
    contact_shapes: np.ndarray
    frame_names: list
    fps: float
    expression: np.ndarray
    pose: np.ndarray
    translation: np.ndarray
    scale: np.ndarray
    contact: np.ndarray

    @property
    def joint_count(self) -> int:
        return len(self.joint_names)

    def frame(self, t: int) -> dict:
        """The animation's parameters of frame ``t`` as :func:`pose_rig` keywords."""
        return {"expression": self.expression[t], "pose": self.pose[t], "translation": self.translation[t],
                "scale": float(self.scale[t]), "contact": self.contact[t]}

    def validate(self) -> None:
        """Shapes agree with each other (a file read back, or a rig built by hand)."""
        V, J = len(self.vertices), self.joint_count
        E, K, T = len(self.expression_shapes), len(self.contact_shapes), len(self.frame_names)
        expected = {"vertices": (V, 3), "colors": (V, 3), "parents": (J,), "rest_joints": (J, 3), "joint_expression": (E, J, 3),
                    "weights": (V, J), "expression_shapes": (E, V, 3), "pose_shapes": (9 * (J - 1), V, 3),
                    "contact_shapes": (K, V, 3), "expression": (T, E), "pose": (T, 3 * J), "translation": (T, 3), "scale": (T,),
                    "contact": (T, K)}
        for name, shape in expected.items():
            got = tuple(np.shape(getattr(self, name)))
            if got != shape:
                raise ValueError(f"rig: {name}: expected shape {list(shape)}, got {list(got)}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or (self.faces.size and (self.faces.min() < 0 or self.faces.max() >= V)):
            raise ValueError(f"rig: faces: expected [F, 3] indices into {V} vertices")
        for name in (*expected, "fps"):
            if not np.all(np.isfinite(np.asarray(getattr(self, name), dtype=np.float64))):
                raise ValueError(f"rig: {name}: expected finite numbers")
        if not self.fps > 0:
            raise ValueError(f"rig: fps: expected a positive frame rate, got {self.fps}")


def _rodrigues(axis_angle: np.ndarray) -> np.ndarray:
    """[..., 3] axis-angle -> [..., 3, 3] rotation matrices."""
    aa = np.asarray(axis_angle, dtype=np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    k = np.where(angle > 1e-12, aa / np.maximum(angle, 1e-300), 0.0)
    theta = angle[..., None]
    x, y, z = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(x)
    K = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(aa.shape[:-1] + (3, 3))
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def joint_transforms(pose: np.ndarray, joints: np.ndarray, parents) -> tuple[np.ndarray, np.ndarray]:
    """(local rotations [J, 3, 3], skinning transforms [J, 4, 4]) of axis-angle ``pose`` [3 J]
    about rest ``joints`` [J, 3]: world transform of each joint times its inverse rest transform."""
    J = len(joints)
    R = _rodrigues(np.asarray(pose, dtype=np.float64).reshape(J, 3))
    world = np.zeros((J, 4, 4))
    for j in range(J):
        local = np.eye(4)
        local[:3, :3] = R[j]
        p = int(parents[j])
        local[:3, 3] = joints[j] - (joints[p] if p >= 0 else 0.0)
        world[j] = local if p < 0 else world[p] @ local
    skin = world.copy()
    skin[:, :3, 3] -= np.einsum("jik,jk->ji", world[:, :3, :3], joints)
    return R, skin


def pose_rig(rig: Rig, *, expression=None, pose=None, translation=None, scale: float = 1.0, contact=None) -> np.ndarray:
    """World vertices [V, 3] of the rig posed with ``expression`` [E] (ψ), ``pose`` [3 J]
    (axis-angle, the head model's layout), ``translation`` [3], ``scale`` and ``contact`` [K]
    (φ); any left out is zero (scale 1): the neutral avatar. Numpy only."""
    E, J, K = len(rig.expression_shapes), rig.joint_count, len(rig.contact_shapes)

    def vector(value, n, name):
        v = np.zeros(n) if value is None else np.asarray(value, dtype=np.float64).reshape(-1)
        if v.shape != (n,) or not np.all(np.isfinite(v)):
            raise ValueError(f"{name}: expected {n} finite numbers, got {v.size}")
        return v

    psi, theta = vector(expression, E, "expression"), vector(pose, 3 * J, "pose")
    phi, t = vector(contact, K, "contact"), vector(translation, 3, "translation")
    joints = rig.rest_joints + np.einsum("e,ejc->jc", psi, rig.joint_expression)
    R, skin = joint_transforms(theta, joints, rig.parents)
    features = (R[1:] - np.eye(3)).reshape(-1)
    x = rig.vertices + np.einsum("e,evc->vc", psi, rig.expression_shapes) + np.einsum("f,fvc->vc", features, rig.pose_shapes) \
        + np.einsum("k,kvc->vc", phi, rig.contact_shapes)
    blended = np.einsum("vj,jik->vik", rig.weights, skin)
    posed = np.einsum("vik,vk->vi", blended[:, :3, :3], x) + blended[:, :3, 3]
    return float(scale) * posed + t


# ---- from a fitted run ------------------------------------------------------------------------------
def _land(avatar, state, x_c, start_weights, *, iterations: int, tolerance: float):
    """Where canonical points ``x_c`` [1, N, 3] land in the frame of ``state``: the deformed
    points [1, N, 3] whose backward map returns them (fixed-point iteration from ``start_weights``
    [N, J], the head model's skinning of the nearest template vertex), the fields there
    (:meth:`HeadAvatar.canonicalize`'s dict) and the largest canonical residual [m]."""
    import torch

    from ..ops.lbs import skin_points

    s, t = state.scale[:, None, None], state.translation[:, None]
    x_p = skin_points(x_c, start_weights[None].expand(x_c.shape[0], -1, -1).contiguous(), state.transforms)
    for _ in range(iterations):
        c = avatar.canonicalize(s * x_p + t, state)
        r = x_c - c["x_c"]
        x_p = x_p + torch.einsum("bnik,bnk->bni", c["A"], r)
        if float(r.norm(dim=-1).max()) < tolerance:
            break
    x_d = s * x_p + t
    c = avatar.canonicalize(x_d, state)
    return x_d, c, float((x_c - c["x_c"]).norm(dim=-1).max())


def _frame_colors(avatar, state, c) -> "np.ndarray":
    """The rendering network's colour [N, 3] at the deformed points of ``c`` (as render_rays shades them)."""
    import torch

    u_c = c["u_c"].detach().requires_grad_(True)
    with torch.enable_grad():
        f, feat = avatar.geometry(u_c)
        (grad_u,) = torch.autograd.grad(f.sum(), u_c)
    with torch.no_grad():
        normal = torch.linalg.solve(c["A"].transpose(-1, -2), grad_u[..., None])[..., 0]
        normal = torch.nn.functional.normalize(normal, dim=-1)
        cond = state.condition[:, None, :].expand(*normal.shape[:2], -1)
        return avatar.rendering(u_c.detach(), normal, cond, feat.detach())[0].clamp(0, 1).cpu().numpy()


def rig_from_run(avatar, data, *, resolution: int = 96, fps: float = 25.0, frames=None, iterations: int = 30,
                 tolerance: float = 1e-6, chunk: int = 8192, progress=None) -> tuple[Rig, dict]:
    """Sample ``avatar`` (a fitted HeadAvatar, eval mode) into a :class:`Rig` over the frames
    ``frames`` (indices; None: all) of its FrameData ``data``. ``resolution``: marching-cubes
    cells of the canonical surface along its longest side. Returns (rig, info) with info the
    landing residual and the contact basis's singular values."""
    import torch

    from .frames import canonical_template
    from .surface import canonical_surface_mesh

    head = avatar.head_model
    dev = next(avatar.parameters()).device
    indices = list(range(data.frame_count)) if frames is None else [int(i) for i in frames]
    template = canonical_template(head, data, dev)
    verts, faces, mesh_info = canonical_surface_mesh(avatar, template, resolution)
    V, J = len(verts), head.joint_count
    E_count = int(data.expression.shape[1])
    x_c = torch.as_tensor(verts, dtype=torch.float32, device=dev)[None]
    # the skinning the landing iteration starts from: the head model's, at the nearest template vertex
    from ..ops.metrics import nearest_points

    nearest, _ = nearest_points(x_c[0], template)
    start_w = head.lbs_weights.float().to(dev)[nearest]

    n_e, n_f = avatar.expression_count, 9 * (J - 1)
    W_sum, E_sum, P_sum = np.zeros((V, J)), np.zeros((E_count, V, 3)), np.zeros((n_f, V, 3))
    color_sum, contact_fields, residual = np.zeros((V, 3)), [], 0.0
    metres = float(avatar.norm_radius)
    for k, i in enumerate(indices):
        state = avatar.prepare(data.batch([i], dev, images=False))
        Wf, Ef, Pf, Nf, Cf = [], [], [], [], []
        for a in range(0, V, chunk):
            with torch.no_grad():
                x_d, c, r = _land(avatar, state, x_c[:, a : a + chunk], start_w[a : a + chunk], iterations=iterations, tolerance=tolerance)
            residual = max(residual, r)
            Wf.append(c["W"][0].double().cpu().numpy())
            Ef.append(c["E"][0].double().cpu().numpy() * metres)
            Pf.append(c["P"][0].double().cpu().numpy() * metres)
            Nf.append(c["B_N"][0].double().cpu().numpy() * metres)
            Cf.append(_frame_colors(avatar, state, c))
        W_sum += np.concatenate(Wf)
        m = min(n_e, E_count)  # the avatar's blend shapes cover its first n_e of the frames' coefficients
        E_sum[:m] += np.concatenate(Ef).transpose(1, 0, 2)[:m]
        P_sum += np.concatenate(Pf).transpose(1, 0, 2)
        color_sum += np.concatenate(Cf)
        contact_fields.append(np.concatenate(Nf).reshape(-1))
        if progress is not None:
            progress(k + 1, len(indices))
    n = len(indices)
    weights = W_sum / n
    weights /= weights.sum(1, keepdims=True)
    # the frames' contact fields as a linear basis: the components that hold their energy
    fields = np.stack(contact_fields)  # [T, 3 V]
    U, sv, Vt = np.linalg.svd(fields, full_matrices=False)
    energy = np.cumsum(sv**2) / max(float((sv**2).sum()), 1e-300)
    K = 0 if sv.size == 0 or sv[0] <= 1e-9 else min(MAX_CONTACT_SHAPES, int(np.searchsorted(energy, CONTACT_ENERGY)) + 1)
    contact_shapes = Vt[:K].reshape(K, V, 3)
    contact = U[:, :K] * sv[:K]

    jreg = head.j_regressor.double().cpu()
    shaped = template.double().cpu()
    rest_joints = (jreg @ shaped).numpy()
    exprdirs = head.exprdirs.double().cpu()
    joint_expression = np.zeros((E_count, J, 3))
    m = min(E_count, exprdirs.shape[2])
    joint_expression[:m] = torch.einsum("jv,vce->ejc", jreg, exprdirs[:, :, :m]).numpy()
    names = [data.names[i] for i in indices]
    rig = Rig(
        vertices=verts.astype(np.float64), faces=faces.astype(np.int64), colors=color_sum / n, joint_names=list(head.joint_names),
        parents=head.parents.cpu().numpy().astype(np.int64), rest_joints=rest_joints, joint_expression=joint_expression,
        weights=weights, expression_shapes=E_sum / n, pose_shapes=P_sum / n, contact_shapes=contact_shapes, frame_names=names,
        fps=float(fps), expression=data.expression[indices].double().numpy(), pose=data.pose[indices].double().numpy(),
        translation=data.translation[indices].double().numpy(), scale=data.scale[indices].double().numpy().reshape(-1),
        contact=contact,
    )  # fmt: skip
    rig.validate()
    info = {"canonical_mesh": mesh_info, "landing_residual_mm": residual * 1000.0, "contact_shapes": int(K),
            "contact_singular_values_mm": [float(x) * 1000.0 for x in sv[: max(K, 1)]]}
    return rig, info


def rig_face_mask(rig: Rig, head_model, template_vertices, *, radius: float = 0.01) -> np.ndarray:
    """bool [V]: the rig's vertices within ``radius`` m of a face-region vertex of the canonical
    head-model template [V_m, 3] (the regions eval scores, :func:`~warpavatar.avatar.evaluate.face_region_mask`)."""
    import torch

    from ..ops.metrics import nearest_points
    from .evaluate import face_region_mask

    template = torch.as_tensor(np.asarray(template_vertices), dtype=torch.float32)
    face = face_region_mask(head_model, head_model.vertex_count)
    idx, dist = nearest_points(torch.as_tensor(rig.vertices, dtype=torch.float32), template)
    return (face[idx] & (dist < radius)).numpy()


def rig_round_trip(rig: Rig, t: int, mesh_vertices: np.ndarray, mesh_faces: np.ndarray, *, mask=None) -> dict:
    """How closely the rig posed with animation row ``t`` lies on ``mesh`` (that frame's
    marching-cubes surface of the deformed SDF): distances [mm] of the rig's vertices (those of
    ``mask`` [V] bool, default all) to the surface, mean and max."""
    import torch

    from ..ops.metrics import closest_points_on_mesh

    posed = pose_rig(rig, **rig.frame(t))
    if mask is not None:
        posed = posed[np.asarray(mask, dtype=bool)]
    dist, _, _ = closest_points_on_mesh(torch.as_tensor(posed, dtype=torch.float32), torch.as_tensor(mesh_vertices, dtype=torch.float32),
                                        torch.as_tensor(mesh_faces))
    d = dist.double().numpy() * 1000.0
    return {"frame": rig.frame_names[t], "mean_mm": float(d.mean()), "max_mm": float(d.max()), "vertices": int(d.size)}
