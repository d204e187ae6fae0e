"""The head avatar (canonical SDF + deformation + colour) and the hand avatar (tracked mesh).

Coordinates: world metres outside; the networks see normalised points u = (x − c) / ρ with c
the centre and ρ = ``bound_margin`` x the bounding radius of the head model's template, so
their SDF is in units of ρ (converted back to metres by every public method).

Rendering a batch of rays (:meth:`HeadAvatar.render_rays`):

1. [near, far] per ray from a bounding sphere of the posed head-model mesh.
2. Without gradients, march the deformed SDF f_d(x_d) = s·ρ·f(u_c(x_d)) (``march_steps``
   uniform samples, first + to − crossing, ``secant_steps`` Illinois secant refinements).
3. At the found point x0 (or the min-SDF sample of a missed ray), evaluate f_d with the graph,
   get ∇f_d by autograd (detached) and form the implicit-differentiation surface point
   x = x0 − d f_d(x0) / (∇f_d · d). Its canonical point, feature and the deformed normal
   n_d ∝ A⁻ᵀ ∇_u f (A the blended skinning rotation) feed the rendering network.
4. The hand: the tracked mesh is ray-cast with :func:`warpavatar.ops.raycast.render`; where its
   hit is closer than the face's, the pixel is the hand's (label 2) and takes the hand texture
   network's colour at the hand-canonical point.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.func import functional_call

from ..interop import terms_to_floats
from ..ops.mesh_sdf import MeshSequence, mesh_sdf
from ..ops.raycast import render
from ..ops.sampling import interpolate_surface, sample_surface
from . import losses as L
from .config import AvatarConfig
from .deformer import ContactDeformer, FrameBatch, FrameState, blend_offsets, blended_rotation, inverse_deform, prepare_frame_state
from .marching import implicit_surface_points, march_rays, ray_sphere_interval
from .networks import DeformationNetwork, GeometryNetwork, HandTextureNetwork, RenderingNetwork, TemplateResidualGeometry

__all__ = ["HeadAvatar", "HandAvatar", "RayBatch", "sample_rays", "LABEL_BACKGROUND", "LABEL_FACE", "LABEL_HAND"]

LABEL_BACKGROUND, LABEL_FACE, LABEL_HAND = 0, 1, 2


@dataclass
class RayBatch:
    """Camera rays of B frames through pixel centres: ``pixels`` [B, R] long row-major pixel
    index (row·W + col); ``origins`` [B, R, 3] m and unit ``directions`` [B, R, 3] (world)."""

    pixels: torch.Tensor
    origins: torch.Tensor
    directions: torch.Tensor


def sample_rays(frame: FrameBatch, count: int | None = None, *, generator: torch.Generator | None = None) -> RayBatch:
    """``count`` random pixels per frame (without replacement), or every pixel when None."""
    dev = frame.device
    H, W = frame.cameras[0].height, frame.cameras[0].width
    pix, ori, dirs = [], [], []
    for b, cam in enumerate(frame.cameras):
        o, d = cam.rays(normalize=True, dtype=torch.float32, device=dev)
        if count is None:
            idx = torch.arange(H * W, device=dev)
        else:
            idx = torch.randperm(H * W, generator=generator, device="cpu")[: int(count)].to(dev)
        pix.append(idx)
        ori.append(o[idx])
        dirs.append(d[idx])
    return RayBatch(pixels=torch.stack(pix), origins=torch.stack(ori), directions=torch.stack(dirs))


def gather_pixels(values: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
    """values [B, H, W, ...] at pixels [B, R] -> [B, R, ...]."""
    B, H, W = values.shape[:3]
    flat = values.reshape(B, H * W, *values.shape[3:])
    index = pixels.reshape(B, -1, *([1] * (flat.ndim - 2))).expand(-1, -1, *flat.shape[2:])
    return torch.gather(flat, 1, index)


def _device_generator(generator, device):
    """``generator`` when it lives on ``device`` (the ops draw on the vertices' device), else None."""
    if generator is None or torch.device(generator.device).type != torch.device(device).type:
        return None
    return generator


def _hash_grid(config: AvatarConfig, network: str):
    """The hash-grid encoding of ``network`` ("geometry" or "render") when its config asks for
    one (``geometry_encoding`` / ``render_encoding``), else None. Each network gets its own."""
    if getattr(config, f"{network}_encoding") != "hashgrid":
        return None
    from ..ops.hash_grid import HashGridEncoding

    return HashGridEncoding(levels=config.hash_levels, features=config.hash_features, log2_table_size=config.hash_log2_table,
                            base_resolution=config.hash_base_resolution, max_resolution=config.hash_max_resolution,
                            bound=config.hash_bound)


def _normaliser(vertices: torch.Tensor, margin: float):
    lo, hi = vertices.min(0).values, vertices.max(0).values
    center = 0.5 * (lo + hi)
    radius = float((vertices - center).norm(dim=-1).max()) * margin
    return center, radius


class HandAvatar(nn.Module):
    """The hand: occupancy of the tracked mesh (Warp mesh SDF op) and a texture network.

    ``faces`` [F, 3]; ``canonical_vertices`` [V_h, 3] the hand model's rest mesh [m] (the texture
    is a function of the hand-canonical point, so it follows the hand), or None to texture by
    world position.
    """

    def __init__(self, faces: torch.Tensor, canonical_vertices: torch.Tensor | None, config: AvatarConfig):
        super().__init__()
        self.register_buffer("faces", faces.long().clone())
        if canonical_vertices is None:
            self.canonical_vertices = None
        else:
            self.register_buffer("canonical_vertices", canonical_vertices.float().clone())
        src = canonical_vertices.float() if canonical_vertices is not None else torch.zeros(1, 3)
        center, radius = _normaliser(src, 1.25) if canonical_vertices is not None else (torch.zeros(3), 0.25)
        self.register_buffer("center", center)
        self.norm_radius = radius
        self.texture = HandTextureNetwork(width=config.hand_width, depth=config.hand_depth, frequencies=config.hand_frequencies)
        # the hand meshes' BVHs, kept between calls and refitted to each call's vertices: a
        # build per training step cost a device->host copy, two host syncs and a BVH build
        self._sdf_meshes: MeshSequence | None = None

    def sdf(self, points: torch.Tensor, hand_vertices: torch.Tensor) -> torch.Tensor:
        """Signed distance [m] (negative inside) of points [B, N, 3] to the hand mesh [B, V_h, 3]."""
        meshes = self._sdf_meshes
        frames = hand_vertices if hand_vertices.ndim == 3 else hand_vertices[None]
        if (
            meshes is None
            or meshes.device != frames.device
            or meshes.frame_count != frames.shape[0]
            or meshes.vertex_count != frames.shape[1]
            or meshes.face_count != self.faces.shape[0]
        ):
            meshes = self._sdf_meshes = MeshSequence(hand_vertices.detach(), self.faces)
        return mesh_sdf(points, hand_vertices, self.faces, meshes=meshes).sdf

    def occupancy(self, points: torch.Tensor, hand_vertices: torch.Tensor, *, tau: float = 1e-3) -> torch.Tensor:
        """Soft occupancy sigmoid(−sdf / tau) [B, N] of the hand mesh (1 inside, 0.5 on the surface)."""
        return torch.sigmoid(-self.sdf(points, hand_vertices) / tau)

    def sample_surface(self, hand_vertices: torch.Tensor, count: int, generator=None) -> torch.Tensor:
        """``count`` area-uniform points on each frame's hand mesh, [B, count, 3] m."""
        out = []
        for b in range(hand_vertices.shape[0]):
            fid, bary = sample_surface(hand_vertices[b], self.faces, count, generator=_device_generator(generator, hand_vertices.device))
            out.append(interpolate_surface(hand_vertices[b], self.faces, fid, bary))
        return torch.stack(out)

    def color(self, canonical_points: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        """RGB [..., 3] at hand-canonical points [..., 3] m with normals [..., 3]."""
        return self.texture((canonical_points - self.center) / self.norm_radius, normals)

    def first_hits(self, frame: FrameBatch, rays: RayBatch) -> dict:
        """Ray-cast the tracked hand meshes and read the rays' pixels.

        Returns "hit" [B, R] bool, "t" [B, R] ray length [m] (inf where missed), "points" and
        "normals" (camera-facing) [B, R, 3] world, "canonical" [B, R, 3] hand-canonical point.
        """
        verts = frame.hand_vertices.float()
        attrs = None if self.canonical_vertices is None else [self.canonical_vertices]
        with torch.no_grad():
            res = render([(verts.detach(), self.faces)], frame.cameras, attributes=attrs)
        hit = gather_pixels(res.mask, rays.pixels)
        depth = gather_pixels(res.depth, rays.pixels)
        # z-depth -> distance along the unit ray: z = t (d · camera z-axis)
        zaxis = torch.stack([c.R[2].to(rays.directions) for c in frame.cameras])  # [B, 3]
        cos = (rays.directions * zaxis[:, None]).sum(-1).clamp(min=1e-6)
        t = torch.where(hit, depth / cos, torch.full_like(depth, float("inf")))
        points = gather_pixels(res.points, rays.pixels)
        normals = gather_pixels(res.normal, rays.pixels)
        canonical = points if attrs is None else gather_pixels(res.attributes, rays.pixels)
        return {"hit": hit, "t": t, "points": points, "normals": normals, "canonical": canonical}


class HeadAvatar(nn.Module):
    """Canonical SDF + deformation + colour of a head, with hand-contact deformation.

    Args:
        head_model: a :class:`~warpavatar.models.base.ParametricModel` of kind "head" (its
            template defines the canonical space; it supervises E, P, W).
        config: :class:`AvatarConfig`.
        prior: contact-deformation PCA prior (anything with ``basis`` [K, V, 3], e.g.
            :class:`warpavatar.prior.pca.PcaPrior`) with V the head model's vertex count, or None
            (then the N-vs-basis term is off). Its first ``config.contact_components`` vectors
            are used.
        hand: a :class:`HandAvatar`, or None for sequences without a hand.
        canonical_template: [V, 3] m, the canonical head the template-residual geometry starts
            from (``config.geometry_template_residual``; e.g. the template with the fit's shape
            blend, :func:`~warpavatar.avatar.frames.canonical_template`); None: the head model's
            template. Unused otherwise.
    """

    def __init__(self, head_model, config: AvatarConfig, *, prior=None, hand: HandAvatar | None = None,
                 canonical_template: torch.Tensor | None = None):
        super().__init__()
        self.config = config
        self.head_model = head_model
        template = head_model.v_template.float()
        center, radius = _normaliser(template, config.bound_margin)
        self.register_buffer("center", center)
        self.norm_radius = radius
        init_radius = config.init_radius
        if init_radius is None:
            init_radius = float((template - center).norm(dim=-1).mean())
        self.init_radius = float(init_radius)
        n_e = config.expression_count or head_model.expression_count
        self.expression_count = int(n_e)
        J = head_model.joint_count
        cond = 3 * J + n_e
        if config.geometry_template_residual:
            canonical = template if canonical_template is None else canonical_template.float()
            if canonical.shape != template.shape:
                raise ValueError(f"canonical_template: expected shape {list(template.shape)}, got {list(canonical.shape)}")
            self.geometry = TemplateResidualGeometry(
                (canonical.to(center) - center) / radius, head_model.faces, width=config.geometry_width,
                depth=config.geometry_depth, skip=config.geometry_skip, frequencies=config.geometry_frequencies,
                feature_dim=config.geometry_feature, beta=config.softplus_beta, hash_grid=_hash_grid(config, "geometry"),
            )  # fmt: skip
        else:
            self.geometry = GeometryNetwork(
                width=config.geometry_width, depth=config.geometry_depth, skip=config.geometry_skip,
                frequencies=config.geometry_frequencies, feature_dim=config.geometry_feature,
                radius=self.init_radius / radius, beta=config.softplus_beta, hash_grid=_hash_grid(config, "geometry"),
            )  # fmt: skip
        self.deformer = DeformationNetwork(
            condition_dim=cond, expression_count=n_e, pose_feature_count=(J - 1) * 9, joint_count=J,
            width=config.deformer_width, depth=config.deformer_depth, frequencies=config.deformer_frequencies,
        )  # fmt: skip
        self.rendering = RenderingNetwork(
            condition_dim=cond, feature_dim=config.geometry_feature, width=config.render_width,
            depth=config.render_depth, frequencies=config.render_frequencies, hash_grid=_hash_grid(config, "render"),
        )  # fmt: skip
        self.contact = ContactDeformer(
            frame_count=config.latent_count, latent_dim=config.contact_latent, components=config.contact_components,
            width=config.contact_width, depth=config.contact_depth, frequencies=config.contact_frequencies,
            coefficient_width=config.coefficient_width,
        )  # fmt: skip
        self.hand = hand
        if prior is not None:
            basis = torch.as_tensor(prior.basis, dtype=torch.float32)
            if basis.ndim != 3 or basis.shape[1] != head_model.vertex_count or basis.shape[2] != 3:
                raise ValueError(
                    f"prior.basis: expected shape [K, {head_model.vertex_count}, 3] (the head model's vertices), "
                    f"got {list(basis.shape)}"
                )
            if basis.shape[0] < config.contact_components:
                raise ValueError(f"prior.basis: expected at least {config.contact_components} components, got {basis.shape[0]}")
            self.register_buffer("prior_basis", basis[: config.contact_components].clone())
            variance = getattr(prior, "explained_variance", None)
            sigma = None
            if variance is not None:
                sigma = torch.as_tensor(variance, dtype=torch.float32)[: config.contact_components].sqrt()
                if len(sigma) < config.contact_components or not bool(torch.isfinite(sigma).all()):
                    raise ValueError(f"prior.explained_variance: expected {config.contact_components} finite values >= 0, got {variance}")
                # a component without variance is pinned hard, not divided by zero
                sigma = sigma.clamp_min(1e-6 * float(sigma.max().clamp_min(1e-12)))
            # not persistent: rebuilt from the prior when a run is loaded (checkpoints without it load)
            self.register_buffer("prior_sigma", sigma, persistent=False)
        else:
            self.prior_basis = None
            self.prior_sigma = None

    # ---- parameters and optimisers ---------------------------------------------------------
    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """{"main": geometry, deformer, rendering, hand texture; "contact": latents, φ and N nets}."""
        contact = list(self.contact.parameters())
        ids = {id(p) for p in contact}
        main = [p for p in self.parameters() if id(p) not in ids]
        return {"main": main, "contact": contact}

    def make_optimizers(self, lr: float | None = None) -> list[torch.optim.Optimizer]:
        """One Adam per parameter group: main at ``config.learning_rate``, contact at
        ``config.contact_learning_rate`` (None: the same); ``lr`` sets both."""
        groups = self.parameter_groups()
        main_lr = self.config.learning_rate if lr is None else lr
        contact_lr = main_lr if lr is not None or self.config.contact_learning_rate is None else self.config.contact_learning_rate
        return [torch.optim.Adam(groups["main"], lr=main_lr), torch.optim.Adam(groups["contact"], lr=contact_lr)]

    # ---- coordinates -------------------------------------------------------------------------
    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.center) / self.norm_radius

    def prepare(self, frame: FrameBatch | FrameState) -> FrameState:
        """The per-frame head-model state (transforms, bounding sphere, ...) of a batch."""
        if isinstance(frame, FrameState):
            return frame
        return prepare_frame_state(self.head_model, frame, self.expression_count, self.config.bound_scale)

    # ---- the deformation -----------------------------------------------------------------------
    def _geometry(self, u: torch.Tensor, *, frozen: bool = False):
        if not frozen:
            return self.geometry(u)
        # parameters as constants: gradients reach the input only (contact-only loss terms)
        params = {k: v.detach() for k, v in self.geometry.named_parameters()}
        return functional_call(self.geometry, params, (u,))

    def canonicalize(self, points_d: torch.Tensor, state: FrameState, *, contact_only: bool = False,
                     with_contact: bool = True, contact_frozen: bool = False) -> dict:
        """x_d [B, N, 3] world m -> x_c and the fields used on the way.

        With ``contact_only`` the deformation network runs without gradients, so the result
        depends on the trainable parameters only through B_N (the contact-only loss terms).
        With ``with_contact`` False, B_N is left out (zero): the head without hand contact.
        With ``contact_frozen`` B_N is applied but the contact deformer's parameters get no
        gradient (the rendering terms, unless ``config.render_trains_contact``).
        Returns "x_c" [B, N, 3] m, "u_c" normalised, "E", "P", "W" (network outputs at x_d),
        "B_N" [B, N, 3] normalised and "A" [B, N, 3, 3] the blended skinning rotation.
        """
        x_p = (points_d - state.translation[:, None]) / state.scale[:, None, None]
        u_p = self.normalise(x_p)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not contact_only):
            E, P, W = self.deformer(u_p, state.condition)
            offsets = blend_offsets(state.expression, E, state.pose_features, P) * self.norm_radius
        x_c0 = inverse_deform(x_p, W, state.transforms, offsets)
        if with_contact:
            B_N = self.contact.offsets(self.normalise(x_c0), state.frame_index, frozen=contact_frozen)
        else:
            B_N = torch.zeros_like(x_c0)
        x_c = x_c0 - B_N * self.norm_radius
        return {"x_c": x_c, "u_c": self.normalise(x_c), "E": E, "P": P, "W": W, "B_N": B_N,
                "A": blended_rotation(W, state.transforms)}

    def _deformed_sdf_normalised(self, points_d, state, *, contact_only=False, with_contact=True, contact_frozen=False):
        c = self.canonicalize(points_d, state, contact_only=contact_only, with_contact=with_contact, contact_frozen=contact_frozen)
        f, feat = self._geometry(c["u_c"], frozen=contact_only)
        return f, feat, c

    def _chunked(self, fn, points_d: torch.Tensor) -> torch.Tensor:
        size = max(1, self.config.chunk_size // max(1, points_d.shape[0]))
        return torch.cat([fn(points_d[:, i : i + size]) for i in range(0, points_d.shape[1], size)], dim=1)

    def deformed_sdf(self, points_d: torch.Tensor, frame: FrameBatch | FrameState, *, with_contact: bool = True) -> torch.Tensor:
        """Signed distance [m] (negative inside) of the deformed face at world points [B, N, 3]
        (chunked; differentiable when grad mode is on). For marching-cubes export per frame.
        ``with_contact`` False: without the contact deformation B_N (the head as if untouched)."""
        state = self.prepare(frame)
        world = self._metres_per_unit(state)
        return self._chunked(lambda p: self._deformed_sdf_normalised(p, state, with_contact=with_contact)[0] * world, points_d)

    def _metres_per_unit(self, state: FrameState) -> torch.Tensor:
        """[B, 1]: metres per normalised SDF unit in each frame's world (the frame's scale times
        the normalisation radius); multiplies SDF values [B, N]."""
        return (state.scale * self.norm_radius)[:, None]

    def canonical_sdf(self, points_c: torch.Tensor) -> torch.Tensor:
        """Signed distance [m] of the canonical surface at canonical points [..., 3]."""
        return self.geometry.sdf(self.normalise(points_c)) * self.norm_radius

    def contact_offsets(self, points_c: torch.Tensor, frame: FrameBatch | FrameState) -> torch.Tensor:
        """B_N [B, N, 3] m at canonical points [B, N, 3] or [N, 3] for the frames' latents."""
        index = frame.frame_index.long()
        B = index.shape[0]
        if points_c.ndim == 2:
            points_c = points_c.expand(B, -1, -1)
        return self.contact.offsets(self.normalise(points_c), index) * self.norm_radius

    # ---- rendering -------------------------------------------------------------------------------
    def render_rays(self, frame: FrameBatch | FrameState, rays: RayBatch, *, occupancy=None) -> dict:
        """Render rays of the frames (differentiable w.r.t. all networks).

        ``occupancy``: an :class:`~warpavatar.avatar.occupancy.OccupancyGrid` of these frames
        (the trainer's, keyed by frame index): the march skips the networks in cells clear of
        the surface and finds the same surface points.

        Returns (shapes [B, R, ...]): "rgb" [.., 3] composited colour (0 on background),
        "label" long (0 background, 1 face, 2 hand), "face_hit" bool, "face_t" ray length [m] of
        the face point (or min-SDF sample), "face_points" [.., 3] world, "face_rgb", "normals"
        deformed face normals, "sdf" the deformed SDF (normalised units) at the face point /
        min-SDF sample (for the soft mask), "soft_mask" sigmoid(−α sdf), "canonical" u_c of the
        face points, "hand_hit", "hand_t" and "state" (the :class:`FrameState`).
        """
        state = self.prepare(frame)
        cfg = self.config
        o, d = rays.origins.float(), rays.directions.float()
        near, far = ray_sphere_interval(o, d, state.center, state.radius)
        world = self._metres_per_unit(state)
        sdf_world = lambda p: self._chunked(lambda q: self._deformed_sdf_normalised(q, state)[0] * world, p)  # noqa: E731
        proxy = None
        if occupancy is not None:
            index = state.frame.frame_index
            occupancy.update(index, state.center, state.radius, sdf_world)
            proxy = lambda p: occupancy.proxy(index, p)  # noqa: E731
        march = march_rays(sdf_world, o, d, near, far, steps=cfg.march_steps, secant_steps=cfg.secant_steps, proxy=proxy,
                           refine=cfg.march_refine)
        frozen = not cfg.render_trains_contact
        x0 = march.points(o, d).detach().requires_grad_(True)
        with torch.enable_grad():
            f0, _, _ = self._deformed_sdf_normalised(x0, state, contact_frozen=frozen)
            (g0,) = torch.autograd.grad(f0.sum(), x0, retain_graph=True)
        hit = march.hit
        # world [B, 1] scales f [B, R]; the gradients [B, R, 3] need it as [B, 1, 1]
        x = implicit_surface_points(x0, d, f0 * world, g0 * world[..., None])
        x = torch.where(hit[..., None], x, x0.detach())
        with torch.enable_grad():
            c = self.canonicalize(x, state, contact_frozen=frozen)
            f, feat = self.geometry(c["u_c"])
            (grad_u,) = torch.autograd.grad(f.sum(), c["u_c"], create_graph=True)
        # ∇_{x_d} f ≈ A⁻ᵀ ∇_{x_c} f (spatial change of W and of the blendshapes neglected)
        normal = torch.linalg.solve(c["A"].transpose(-1, -2), grad_u[..., None])[..., 0]
        normal = torch.nn.functional.normalize(normal, dim=-1)
        cond = state.condition[:, None, :].expand(*normal.shape[:2], -1)
        face_rgb = self.rendering(c["u_c"], normal, cond, feat)
        face_t = march.t
        label = torch.where(hit, LABEL_FACE, LABEL_BACKGROUND)
        rgb = torch.where(hit[..., None], face_rgb, torch.zeros_like(face_rgb))
        out = {}
        if self.hand is not None and state.frame.hand_vertices is not None:
            hh = self.hand.first_hits(state.frame, rays)
            hand_wins = hh["hit"] & (~hit | (hh["t"] < face_t))
            hand_rgb = self.hand.color(hh["canonical"], hh["normals"])
            rgb = torch.where(hand_wins[..., None], hand_rgb, rgb)
            label = torch.where(hand_wins, LABEL_HAND, label)
            out.update(hand_hit=hh["hit"], hand_t=hh["t"], hand_rgb=hand_rgb)
        else:
            out.update(hand_hit=torch.zeros_like(hit), hand_t=torch.full_like(face_t, float("inf")))
        out.update(
            rgb=rgb, label=label, face_hit=hit, face_t=face_t, face_points=x, face_rgb=face_rgb, normals=normal,
            sdf=f0, soft_mask=torch.sigmoid(-cfg.mask_alpha * f0), canonical=c["u_c"], state=state,
        )  # fmt: skip
        return out

    # ---- losses ----------------------------------------------------------------------------------
    def _head_samples(self, state: FrameState, count: int, generator=None):
        """Points near the posed head mesh [B, count, 3] m and their nearest vertex of the sampled
        triangle [B, count] (the head-model supervision targets are read there)."""
        faces = self.head_model.faces
        pts, vids = [], []
        for b in range(state.head_vertices.shape[0]):
            verts = state.head_vertices[b]
            fid, bary = sample_surface(verts, faces, count, generator=_device_generator(generator, verts.device))
            p = interpolate_surface(verts, faces, fid, bary)
            if self.config.lbs_jitter > 0:
                noise = torch.randn(p.shape, generator=generator, device="cpu").to(p)
                p = p + noise * self.config.lbs_jitter * state.scale[b]
            corners = faces[fid]  # [count, 3]
            dist = (verts[corners] - p[:, None]).norm(dim=-1)
            vids.append(torch.gather(corners, 1, dist.argmin(1, keepdim=True))[:, 0])
            pts.append(p)
        return torch.stack(pts), torch.stack(vids)

    def _lbs_targets(self, vids: torch.Tensor) -> dict:
        m = self.head_model
        n_e = self.expression_count
        rho = self.norm_radius
        E = m.exprdirs[:, :, :n_e].permute(0, 2, 1)  # [V, n_e, 3]
        if E.shape[1] < n_e:
            E = torch.cat([E, E.new_zeros(E.shape[0], n_e - E.shape[1], 3)], dim=1)
        P = m.posedirs.reshape(m.posedirs.shape[0], m.vertex_count, 3).permute(1, 0, 2)  # [V, F, 3]
        out = {"E": E[vids] / rho, "P": P[vids] / rho, "W": m.lbs_weights[vids]}
        if self.prior_basis is not None:
            out["N"] = self.prior_basis.permute(1, 0, 2)[vids]  # [B, S, n_k, 3]
        return out

    def losses(self, frame: FrameBatch | FrameState, rays: RayBatch | None = None, *, generator=None, occupancy=None) -> dict:
        """All loss terms (tensors) and their weighted sum "total"; the frame needs image and masks.

        L = w_rgb·L_RGB + w_mask·L_mask + w_lbs·L_lbs + w_c·L_contact + w_r·L_reg + w_eik·L_eikonal.
        L_contact and L_reg reach only the contact deformer (latents, φ and N networks): they are
        computed through :meth:`canonicalize` with ``contact_only`` (deformation network without
        gradients, geometry parameters as constants).
        """
        cfg = self.config
        state = self.prepare(frame)
        fr = state.frame
        if fr.image is None or fr.face_mask is None:
            raise ValueError("frame: expected image and face_mask for the losses")
        if rays is None:
            rays = sample_rays(fr, cfg.rays_per_frame, generator=generator)
        out = self.render_rays(state, rays, occupancy=occupancy)
        gt_rgb = gather_pixels(fr.image.float(), rays.pixels)
        gt_face = gather_pixels(fr.face_mask.bool(), rays.pixels)
        gt_hand = gather_pixels(fr.hand_mask.bool(), rays.pixels) if fr.hand_mask is not None else torch.zeros_like(gt_face)
        terms = {}
        valid = ((out["label"] == LABEL_FACE) & gt_face) | ((out["label"] == LABEL_HAND) & gt_hand)
        terms["rgb"] = L.rgb_loss(out["rgb"], gt_rgb, valid)
        terms["mask"] = L.mask_loss(out["sdf"], gt_face, out["face_hit"], gt_hand, cfg.mask_alpha)

        # head-model supervision at points near the posed head mesh
        lbs, pts = self._lbs_terms(state, generator=generator)
        terms.update(lbs)

        # contact terms: gradients reach the contact deformer only
        terms["contact"], terms["reg"] = self.contact_terms(state, face_points=pts, generator=generator)
        if cfg.attach_weight > 0:
            terms["attach"] = self.contact_attachment(state, generator=generator)
        if cfg.coefficient_prior_weight > 0 and self.prior_sigma is not None:
            terms["coef"] = self.coefficient_prior(state)

        if cfg.depth_mode != "none" and fr.depth is not None:
            terms["depth"] = self._depth_term(out, state, rays, gt_face)

        # eikonal on uniform canonical samples and the canonical face points
        terms["eikonal"] = self._eikonal_term(out["canonical"], generator=generator)

        terms["total"] = (
            cfg.rgb_weight * terms["rgb"] + cfg.mask_weight * terms["mask"] + cfg.lbs_weight * terms["lbs"]
            + cfg.contact_weight * terms["contact"] + cfg.reg_weight * terms["reg"] + cfg.eikonal_weight * terms["eikonal"]
            + cfg.attach_weight * terms.get("attach", 0.0) + cfg.coefficient_prior_weight * terms.get("coef", 0.0)
            + cfg.depth_weight * terms.get("depth", 0.0)
        )  # fmt: skip
        return terms

    def _depth_term(self, out: dict, state: FrameState, rays: RayBatch, gt_face: torch.Tensor) -> torch.Tensor:
        """L_depth: mean Huber((z − d) / depth_scale) over rays that hit the face where the image
        says face and the map has a depth; z the camera z of the rendered face point
        (differentiable through the implicit surface point), d the frame's metric depth map
        (sensor depth, or a monocular estimate calibrated once per frame by
        :func:`~warpavatar.avatar.frames.calibrated_depth_estimate`)."""
        from ..camera import stack_cameras

        cfg = self.config
        fr = state.frame
        target = gather_pixels(fr.depth.float(), rays.pixels)
        ok = out["face_hit"] & (out["label"] == LABEL_FACE) & gt_face & (target > 0) & torch.isfinite(target)
        _, R, t = stack_cameras(fr.cameras, dtype=out["face_points"].dtype, device=out["face_points"].device)
        z = torch.einsum("bj,brj->br", R[:, 2], out["face_points"]) + t[:, 2:3]
        if not bool(ok.any()):
            return z.sum() * 0.0
        r = (z - target)[ok] / cfg.depth_scale
        return torch.nn.functional.huber_loss(r, torch.zeros_like(r), delta=1.0)

    def _lbs_terms(self, state: FrameState, *, generator=None):
        """L_lbs terms (dict of :func:`losses.lbs_loss`) at ``lbs_samples`` points near the posed
        head mesh per frame, and those points [B, lbs_samples, 3] m (L_reg reuses them)."""
        cfg = self.config
        pts, vids = self._head_samples(state, cfg.lbs_samples, generator)
        x_p = (pts - state.translation[:, None]) / state.scale[:, None, None]
        E, P, W = self.deformer(self.normalise(x_p), state.condition)
        pred = {"E": E, "P": P, "W": W}
        target = self._lbs_targets(vids)
        if self.prior_basis is not None:
            canon = torch.gather(state.canonical_vertices, 1, vids[..., None].expand(-1, -1, 3))
            pred["N"] = self.contact.blendshapes(self.normalise(canon), state.frame_index)
        terms = L.lbs_loss(pred, target, lambda_expression=cfg.lambda_expression, lambda_pose=cfg.lambda_pose,
                           lambda_skinning=cfg.lambda_skinning, lambda_contact_basis=cfg.lambda_contact_basis)
        return terms, pts

    def _eikonal_term(self, face_canonical: torch.Tensor, *, generator=None) -> torch.Tensor:
        """L_eikonal on ``eikonal_samples`` uniform canonical samples (shared by the frames) and
        the rendered face points' canonical u_c [B, R, 3] (normalised; used detached)."""
        u = torch.rand(1, self.config.eikonal_samples, 3, generator=generator).to(face_canonical) * 2.0 - 1.0
        u = torch.cat([u.expand(face_canonical.shape[0], -1, -1), face_canonical.detach()], dim=1).requires_grad_(True)
        f_u = self.geometry.sdf(u)
        (g_u,) = torch.autograd.grad(f_u.sum(), u, create_graph=True)
        return L.eikonal_loss(g_u)

    def contact_terms(self, frame: FrameBatch | FrameState, *, face_points: torch.Tensor | None = None, generator=None):
        """(L_contact, L_reg), both depending on the trainable parameters only through the
        contact deformer. L_contact = mean relu(m − f_d) (normalised units; m = ``contact_margin``,
        0 in the paper) at hand-surface samples;
        L_reg = mean |B_N| (normalised) at ``face_points`` [B, N, 3] (default: head-mesh samples)
        outside the hand (hand SDF > ``reg_margin``). Both 0 without a hand in the frame
        (L_reg then covers all face samples)."""
        cfg = self.config
        state = self.prepare(frame)
        if face_points is None:
            face_points, _ = self._head_samples(state, cfg.lbs_samples, generator)
        face_points = face_points.detach()
        hand_verts = state.frame.hand_vertices
        c = self.canonicalize(face_points, state, contact_only=True)
        if self.hand is None or hand_verts is None:
            outside = torch.ones(face_points.shape[:2], dtype=torch.bool, device=face_points.device)
            contact = face_points.new_zeros(())
        else:
            with torch.no_grad():
                outside = self.hand.sdf(face_points, hand_verts.float()) > cfg.reg_margin
            hand_pts = self.contact_samples(state, generator=generator)
            f_hand, _, _ = self._deformed_sdf_normalised(hand_pts, state, contact_only=True)
            contact = L.contact_loss(f_hand, cfg.contact_margin / float(self.norm_radius))
        reg = L.contact_regulariser(c["B_N"], outside)
        return contact, reg

    def coefficient_prior(self, frame: FrameBatch | FrameState) -> torch.Tensor:
        """L_coef = mean over the batch's frames and the components of (ρ g_f φ_k / σ_k)²: the
        contact coefficients in metres along the prior's directions (N ≈ its orthonormal basis),
        standardised by the prior's standard deviations σ_k [m]; g_f the frame's contact gate."""
        state = self.prepare(frame)
        idx = state.frame_index.long()
        phi = self.contact.coefficients(idx) * self.contact.frame_gate[idx][:, None]
        return ((phi * self.norm_radius / self.prior_sigma) ** 2).mean()

    def contact_attachment(self, frame: FrameBatch | FrameState, *, generator=None) -> torch.Tensor:
        """L_attach = mean |f_d| (normalised units) at hand-surface samples that lie inside the
        face WITHOUT its contact deformation (the patch the hand presses in), through the contact
        deformer only. 0 without a hand or without such samples."""
        cfg = self.config
        state = self.prepare(frame)
        hand_verts = state.frame.hand_vertices
        if self.hand is None or hand_verts is None:
            return state.scale.new_zeros(())
        pts = self.hand.sample_surface(hand_verts.float().detach(), cfg.contact_samples * max(1, int(cfg.contact_candidates)), generator)
        with torch.no_grad():
            f0 = self._chunked(lambda p: self._deformed_sdf_normalised(p, state, contact_only=True, with_contact=False)[0], pts)
        patch = f0 < 0
        if not patch.any():
            return state.scale.new_zeros(())
        # at most contact_samples patch points per frame: the deepest in the untouched face
        k = min(int(cfg.contact_samples), int(patch.sum(1).max()))
        keep = torch.where(patch, f0, torch.full_like(f0, float("inf"))).topk(k, dim=1, largest=False).indices
        sel = torch.gather(pts, 1, keep[..., None].expand(-1, -1, 3))
        valid = torch.gather(patch, 1, keep)
        f, _, _ = self._deformed_sdf_normalised(sel, state, contact_only=True)
        return (f.abs() * valid).sum() / valid.sum()

    def contact_samples(self, frame: FrameBatch | FrameState, *, generator=None) -> torch.Tensor:
        """Hand-surface points [B, contact_samples, 3] m for L_contact, biased to the contact.

        ``contact_candidates`` x ``contact_samples`` area-uniform candidates per frame; the
        deformed face SDF is evaluated at them without gradients and the ``contact_samples``
        with the lowest SDF (deepest inside the face, else nearest to it) are kept. Uniform
        samples would mostly miss the penetrated part of the hand (a fingertip: ~0.5 % of its
        area), leaving L_contact zero on most steps while L_reg shrinks B_N on every step."""
        cfg = self.config
        state = self.prepare(frame)
        hand_verts = state.frame.hand_vertices.float().detach()
        factor = max(1, int(cfg.contact_candidates))
        pts = self.hand.sample_surface(hand_verts, cfg.contact_samples * factor, generator)
        if factor == 1:
            return pts
        with torch.no_grad():
            f = self._chunked(lambda p: self._deformed_sdf_normalised(p, state, contact_only=True)[0], pts)
            keep = f.topk(cfg.contact_samples, dim=1, largest=False).indices
        return torch.gather(pts, 1, keep[..., None].expand(-1, -1, 3))

    # ---- training ------------------------------------------------------------------------------
    def training_step(self, frame: FrameBatch, optimizers, *, generator=None, occupancy=None) -> dict[str, float]:
        """One optimisation step on a batch of frames: zero grads, losses, backward, step.

        ``optimizers``: an iterable of torch optimisers covering the parameters (e.g.
        :meth:`make_optimizers`); ``occupancy``: see :meth:`render_rays`. Returns the loss terms
        as floats.
        """
        optimizers = list(optimizers)
        for opt in optimizers:
            opt.zero_grad(set_to_none=True)
        terms = self.losses(frame, generator=generator, occupancy=occupancy)
        terms["total"].backward()
        for opt in optimizers:
            opt.step()
        return terms_to_floats(terms)
