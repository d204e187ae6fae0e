"""The avatar's neural fields (torch): positional encoding and the MLPs (the hash-grid encoding
they may add is :mod:`warpavatar.ops.hash_grid`).

Every network works in *normalised* coordinates (metres divided by the head's normalisation
radius, see :class:`~warpavatar.avatar.model.HeadAvatar`); the modules here know nothing about
metres, cameras or head models (:class:`TemplateResidualGeometry` holds a triangle mesh, in
normalised units, handed to it).
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = [
    "PositionalEncoding",
    "GeometryNetwork",
    "TemplateResidualGeometry",
    "DeformationNetwork",
    "RenderingNetwork",
    "HandTextureNetwork",
    "mlp",
]


class PositionalEncoding(nn.Module):
    """gamma(x) = [x, sin(2^k x), cos(2^k x) for k < frequencies], per coordinate.

    ``x`` [..., d] -> [..., d (1 + 2 frequencies)]; ``frequencies = 0`` is the identity.
    Frequencies 2^k without a factor pi (the NeRF/IDR implementation) suit inputs in [-1, 1].
    """

    def __init__(self, in_dim: int, frequencies: int):
        super().__init__()
        if frequencies < 0:
            raise ValueError(f"frequencies: expected >= 0, got {frequencies}")
        self.in_dim = int(in_dim)
        self.frequencies = int(frequencies)
        self.register_buffer("bands", 2.0 ** torch.arange(self.frequencies, dtype=torch.float32), persistent=False)

    @property
    def out_dim(self) -> int:
        return self.in_dim * (1 + 2 * self.frequencies)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"x: expected shape [..., {self.in_dim}], got {list(x.shape)}")
        if self.frequencies == 0:
            return x
        scaled = x[..., None, :] * self.bands.to(x)[:, None]  # [..., F, d]
        enc = torch.cat([torch.sin(scaled), torch.cos(scaled)], dim=-1).flatten(-2)  # [..., F*2d]
        return torch.cat([x, enc], dim=-1)


def mlp(in_dim: int, width: int, depth: int, out_dim: int, *, activation: type[nn.Module] = nn.Softplus, **act_kwargs) -> nn.Sequential:
    """``depth`` hidden layers of ``width`` units with ``activation``, then a linear output layer."""
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(depth):
        layers += [nn.Linear(d, width), activation(**act_kwargs)]
        d = width
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class GeometryNetwork(nn.Module):
    """Canonical SDF f(u) (normalised units, negative inside) and a feature vector.

    ``depth`` hidden softplus layers of ``width`` units; the encoded input is concatenated again
    before each layer in ``skip`` (the concatenation is divided by sqrt(2) to keep the variance).
    Geometric initialisation (Atzmon & Lipman's SAL, as in IDR) makes f(u) ≈ |u| − radius at
    start: hidden weights N(0, 2/width), the encoded (non-raw) inputs' weights zero, the output
    weight N(sqrt(pi / width), 1e-4²) with bias −radius.

    ``hash_grid``: a :class:`~warpavatar.ops.hash_grid.HashGridEncoding` whose features join the
    encoded input (and its re-injections), their weights starting at zero like the other
    non-raw inputs'; None: the positional encoding alone.

    ``forward(u [..., 3]) -> (sdf [...], feature [..., feature_dim])``.
    """

    def __init__(
        self,
        *,
        width: int,
        depth: int,
        skip: tuple[int, ...] = (),
        frequencies: int = 6,
        feature_dim: int = 256,
        radius: float = 0.5,
        beta: float = 100.0,
        hash_grid: nn.Module | None = None,
    ):
        super().__init__()
        self.encoding = PositionalEncoding(3, frequencies)
        self.hash_grid = hash_grid
        self.skip = tuple(int(s) for s in skip)
        self.feature_dim = int(feature_dim)
        enc = self.encoding.out_dim + (0 if hash_grid is None else hash_grid.out_dim)
        zero_extra = frequencies > 0 or hash_grid is not None  # inputs beyond the raw xyz start unused
        for s in self.skip:
            if not 0 < s < depth:
                raise ValueError(f"skip: expected layer indices in [1, {depth - 1}], got {skip}")
        self.layers = nn.ModuleList()
        d = enc
        for i in range(depth):
            d_in = d + enc if i in self.skip else d
            layer = nn.Linear(d_in, width)
            nn.init.normal_(layer.weight, 0.0, math.sqrt(2.0) / math.sqrt(width))
            nn.init.zeros_(layer.bias)
            if i == 0 and zero_extra:
                layer.weight.data[:, 3:] = 0.0  # start from the raw coordinates only
            if i in self.skip and zero_extra:
                layer.weight.data[:, d + 3 :] = 0.0  # the re-injected encoding, except raw xyz
            self.layers.append(layer)
            d = width
        self.output = nn.Linear(d, 1 + self.feature_dim)
        nn.init.normal_(self.output.weight, math.sqrt(math.pi) / math.sqrt(d), 1e-4)
        nn.init.constant_(self.output.bias, -float(radius))
        self.activation = nn.Softplus(beta=beta)
        self._calibrate(float(radius))

    @torch.no_grad()
    def _calibrate(self, radius: float, samples: int = 4096) -> None:
        """Fit a·|u| + b to the initial SDF on random points of the ball |u| < 2r and fold the
        fit into the output layer, so the initial f is |u| − r on average over directions.

        SAL's init is |u| − r only in expectation over infinitely wide layers; at small widths
        (and with softplus offsets at small pre-activations) its radial slope is off by 10–30 %.
        A fixed generator keeps the global random stream untouched.
        """
        gen = torch.Generator().manual_seed(1234)
        dirs = torch.nn.functional.normalize(torch.randn(samples, 3, generator=gen), dim=-1)
        r = 2.0 * radius * torch.rand(samples, 1, generator=gen) ** (1.0 / 3.0)
        u = dirs * r
        f = self.forward(u)[0] + radius  # remove the bias that is about to be replaced
        design = torch.cat([r, torch.ones_like(r)], dim=1)
        a, b = torch.linalg.lstsq(design, f[:, None]).solution[:, 0].tolist()
        if a > 1e-6:
            self.output.weight[0] /= a
            self.output.bias[0] = -radius - b / a

    def encode(self, u: torch.Tensor) -> torch.Tensor:
        """The network's input: [u, its octaves (, its hash-grid features)]."""
        x0 = self.encoding(u)
        if self.hash_grid is not None:
            x0 = torch.cat([x0, self.hash_grid(u)], dim=-1)
        return x0

    def forward(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x0 = self.encode(u)
        x = x0
        for i, layer in enumerate(self.layers):
            if i in self.skip:
                x = torch.cat([x, x0], dim=-1) / math.sqrt(2.0)
            x = self.activation(layer(x))
        out = self.output(x)
        return out[..., 0], out[..., 1:]

    def sdf(self, u: torch.Tensor) -> torch.Tensor:
        return self.forward(u)[0]


class TemplateResidualGeometry(nn.Module):
    """Canonical SDF f(u) = T(u) + r(u): the signed distance T of a fixed template mesh plus a
    learned residual r, and the residual network's feature vector.

    Why: a free MLP warm-started on the template's SDF does not hold the template's detail (the
    tiny preset's 4 × 64 network with 4 octaves missed it by 0.8 mm on average and 1-2 mm on the
    cheeks, nose and ears before the first step), so the fit starts off the template it was meant
    to refine. Here
    the fit starts exactly on the template (r's SDF output starts at zero) and learns only what
    the images and depth add to it.

    ``template_vertices`` [V, 3] (normalised units) and ``faces`` [F, 3] (counter-clockwise seen
    from outside) are buffers, saved with the weights. T is the Warp mesh SDF
    (:func:`warpavatar.ops.mesh_sdf.mesh_sdf`; its sign from the angle-weighted pseudo-normal when
    the template is closed and consistently wound, else from the winding number, which cost 4x
    as much per point near the surface on one CPU core) and enters autograd
    *linearised*: its value, and ∇T (the unit direction from the closest surface point) as a
    constant, so ∇f = ∇T + ∇r is differentiable again (the eikonal term, the rendering normals)
    without the curvature of T: the dropped term is d∇T/du = H_T, the template's curvature
    (|H_T| ~ 1/R of its surface), which moves no parameter (T has none) and is missing only
    where a normal is differentiated w.r.t. the point it sits at.
    The residual network is a :class:`GeometryNetwork` (same sizes and skip layout).

    ``forward(u [..., 3]) -> (sdf [...], feature [..., feature_dim])``.
    """

    def __init__(self, template_vertices: torch.Tensor, faces: torch.Tensor, *, width: int, depth: int,
                 skip: tuple[int, ...] = (), frequencies: int = 6, feature_dim: int = 256, beta: float = 100.0,
                 hash_grid: nn.Module | None = None):
        super().__init__()
        if template_vertices.ndim != 2 or template_vertices.shape[1] != 3:
            raise ValueError(f"template_vertices: expected shape [V, 3], got {list(template_vertices.shape)}")
        self.register_buffer("template_vertices", template_vertices.detach().float().clone())
        self.register_buffer("template_faces", faces.detach().long().clone())
        mean_radius = float(self.template_vertices.norm(dim=-1).mean())
        self.residual = GeometryNetwork(width=width, depth=depth, skip=skip, frequencies=frequencies,
                                        feature_dim=feature_dim, radius=mean_radius, beta=beta, hash_grid=hash_grid)
        with torch.no_grad():  # r ≡ 0 at the start: f is the template's SDF
            self.residual.output.weight[0].zero_()
            self.residual.output.bias[0].zero_()
        self.feature_dim = self.residual.feature_dim
        from ..ops.mesh_sdf import is_closed_surface

        self.sign = "normal" if is_closed_surface(self.template_faces) else "winding"
        self._meshes = None  # the template's BVH, built on first use on the buffers' device

    def template_sdf(self, u: torch.Tensor) -> torch.Tensor:
        """T(u) [...] (normalised units, negative inside), linearised for autograd (see the class)."""
        from ..ops.mesh_sdf import MeshSequence, mesh_sdf

        verts = self.template_vertices
        if self._meshes is None or self._meshes.device != verts.device:
            self._meshes = MeshSequence(verts, self.template_faces)
        flat = u.reshape(-1, 3)
        with torch.no_grad():
            res = mesh_sdf(flat.detach().float(), verts, self.template_faces, meshes=self._meshes, sign=self.sign)
        value = res.sdf.to(u.dtype)
        if flat.requires_grad:
            # value unchanged (the bracket is zero); gradient ∇T, constant under further differentiation
            value = value + ((flat - flat.detach()) * res.normal.to(u.dtype)).sum(-1)
        return value.reshape(u.shape[:-1])

    def forward(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r, feature = self.residual(u)
        return self.template_sdf(u) + r, feature

    def sdf(self, u: torch.Tensor) -> torch.Tensor:
        return self.forward(u)[0]


class DeformationNetwork(nn.Module):
    """Backward deformation fields at the deformed point, conditioned on (pose, expression).

    ``forward(u_d [B, N, 3], condition [B, C]) -> (E [B, N, n_e, 3], P [B, N, n_j*9, 3],
    W [B, N, J])``: expression blendshapes and pose correctives in normalised units per unit
    coefficient, skinning weights as a softmax over the J joints. The output layer starts at
    zero, so at initialisation E = P = 0 and W is uniform.
    """

    def __init__(self, *, condition_dim: int, expression_count: int, pose_feature_count: int, joint_count: int,
                 width: int, depth: int, frequencies: int = 0):
        super().__init__()
        self.encoding = PositionalEncoding(3, frequencies)
        self.expression_count = int(expression_count)
        self.pose_feature_count = int(pose_feature_count)
        self.joint_count = int(joint_count)
        out = 3 * self.expression_count + 3 * self.pose_feature_count + self.joint_count
        self.net = mlp(self.encoding.out_dim + condition_dim, width, depth, out, beta=100.0)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, u_d: torch.Tensor, condition: torch.Tensor):
        B, N = u_d.shape[:2]
        cond = condition[:, None, :].expand(B, N, condition.shape[-1])
        out = self.net(torch.cat([self.encoding(u_d), cond], dim=-1))
        ne, npf = 3 * self.expression_count, 3 * self.pose_feature_count
        E = out[..., :ne].reshape(B, N, self.expression_count, 3)
        P = out[..., ne : ne + npf].reshape(B, N, self.pose_feature_count, 3)
        W = torch.softmax(out[..., ne + npf :], dim=-1)
        return E, P, W


class RenderingNetwork(nn.Module):
    """Colour from (canonical point, deformed normal, condition, geometry feature) -> RGB in (0, 1).

    ``hash_grid``: a :class:`~warpavatar.ops.hash_grid.HashGridEncoding` of u_c added to the
    input (its own table: colour detail is not where the geometry's is), or None.

    ``forward(u_c [..., 3], normal [..., 3], condition [..., C], feature [..., F]) -> [..., 3]``.
    """

    def __init__(self, *, condition_dim: int, feature_dim: int, width: int, depth: int, frequencies: int = 0,
                 hash_grid: nn.Module | None = None):
        super().__init__()
        self.encoding = PositionalEncoding(3, frequencies)
        self.hash_grid = hash_grid
        extra = 0 if hash_grid is None else hash_grid.out_dim
        self.net = mlp(self.encoding.out_dim + extra + 3 + condition_dim + feature_dim, width, depth, 3, activation=nn.ReLU)

    def forward(self, u_c, normal, condition, feature):
        parts = [self.encoding(u_c)] + ([] if self.hash_grid is None else [self.hash_grid(u_c)])
        return torch.sigmoid(self.net(torch.cat([*parts, normal, condition, feature], dim=-1)))


class HandTextureNetwork(nn.Module):
    """Hand colour from (hand-canonical point in normalised units, normal) -> RGB in (0, 1)."""

    def __init__(self, *, width: int, depth: int, frequencies: int = 4):
        super().__init__()
        self.encoding = PositionalEncoding(3, frequencies)
        self.net = mlp(self.encoding.out_dim + 3, width, depth, 3, activation=nn.ReLU)

    def forward(self, u_h, normal):
        return torch.sigmoid(self.net(torch.cat([self.encoding(u_h), normal], dim=-1)))
