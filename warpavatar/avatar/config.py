"""Configuration of the head avatar (networks, ray marching, losses), as one dataclass.

Two presets: :meth:`AvatarConfig.tiny` (CPU, tests and smoke runs in minutes) and
:meth:`AvatarConfig.full` (GPU, the released sizes of the paper's code). Lengths are in metres
unless a field says "normalised": the networks see coordinates divided by the head's
normalisation radius (see :class:`warpavatar.avatar.model.HeadAvatar`), so that the positional
encoding's frequencies and the geometric initialisation do not depend on the head's size.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from ..errors import UserError

__all__ = ["AvatarConfig"]

# field-name checks of AvatarConfig.__post_init__ (a bad value would otherwise fail deep inside a
# network's constructor or, for a weight or margin, only at the first training step)
_POSITIVE_INTS = (
    "geometry_width", "geometry_depth", "geometry_feature", "deformer_width", "deformer_depth", "render_width",
    "render_depth", "hand_width", "hand_depth", "contact_latent", "contact_components", "contact_width",
    "contact_depth", "coefficient_width", "rays_per_frame", "march_steps", "chunk_size", "lbs_samples",
    "contact_samples", "contact_candidates", "eikonal_samples", "latent_count", "hash_levels", "hash_features",
    "hash_log2_table", "hash_base_resolution", "hash_max_resolution",
)
_NON_NEGATIVE_INTS = ("geometry_frequencies", "deformer_frequencies", "render_frequencies", "hand_frequencies",
                      "contact_frequencies", "secant_steps", "march_refine")
_POSITIVE_FLOATS = ("softplus_beta", "bound_margin", "bound_scale", "mask_alpha", "learning_rate", "depth_scale", "hash_bound")
ENCODINGS = ("frequency", "hashgrid")
_NON_NEGATIVE_FLOATS = (
    "rgb_weight", "mask_weight", "lbs_weight", "lambda_expression", "lambda_pose", "lambda_skinning",
    "lambda_contact_basis", "lbs_jitter", "contact_weight", "contact_margin", "reg_weight", "reg_margin",
    "attach_weight", "coefficient_prior_weight", "eikonal_weight", "depth_weight",
)
DEPTH_MODES = ("none", "sensor", "estimate")


@dataclass
class AvatarConfig:
    # ---- canonical geometry network (SDF, negative inside; its zero level set is the surface)
    geometry_width: int = 512  # hidden units per layer
    geometry_depth: int = 8  # hidden layers
    geometry_skip: tuple[int, ...] = (4,)  # layers whose input is re-concatenated with the encoded point
    geometry_frequencies: int = 6  # positional-encoding octaves of the canonical point
    geometry_feature: int = 256  # length of the feature vector handed to the rendering network
    softplus_beta: float = 100.0  # sharpness of the softplus activations (IDR)
    init_radius: float | None = None  # radius [m] of the initial sphere; None: mean template radius
    bound_margin: float = 1.25  # normalisation radius = margin x the template's bounding radius
    # the canonical SDF is the head-model template's signed distance plus a learned residual
    # (networks.TemplateResidualGeometry), not a free MLP. Why: docs/fit.md, "Template residual"
    geometry_template_residual: bool = False
    # "frequency": the positional encoding alone; "hashgrid": also a multi-resolution hash-grid
    # encoding of the canonical point (warpavatar.ops.hash_grid; issue 24), its first-layer
    # weights starting at zero so the geometric initialisation holds
    geometry_encoding: str = "frequency"

    # ---- deformation network at the deformed point x_d, conditioned on (pose, expression)
    deformer_width: int = 128
    deformer_depth: int = 4
    deformer_frequencies: int = 0  # positional-encoding octaves of x_d (0: raw coordinates)
    expression_count: int | None = None  # n_e expression blendshapes E; None: the head model's count

    # ---- rendering network (x_c, deformed normal, pose, expression, geometry feature) -> RGB
    render_width: int = 512
    render_depth: int = 4
    render_frequencies: int = 0  # positional-encoding octaves of x_c for the colour network
    render_encoding: str = "frequency"  # "hashgrid": also the hash-grid encoding of x_c (its own table)

    # ---- the hash-grid encodings (geometry_encoding / render_encoding "hashgrid"): levels of
    # hash_features features, 2^hash_log2_table rows per level, hash_base_resolution to
    # hash_max_resolution cells per side over the cube of half side hash_bound (normalised units)
    hash_levels: int = 16
    hash_features: int = 2
    hash_log2_table: int = 19
    hash_base_resolution: int = 16
    hash_max_resolution: int = 2048
    hash_bound: float = 1.0

    # ---- hand texture network (hand-canonical point, normal) -> RGB
    hand_width: int = 128
    hand_depth: int = 3
    hand_frequencies: int = 4

    # ---- contact deformation: per-frame latent l -> coefficients phi, (x_c, l) -> blendshapes N
    contact_latent: int = 30  # length of the per-frame latent l
    contact_components: int = 20  # n_k contact blendshapes (truncates the PCA prior to this many)
    contact_width: int = 128  # hidden units of the blendshape network N(x_c, l)
    contact_depth: int = 3  # hidden layers of N(x_c, l)
    contact_frequencies: int = 4  # positional-encoding octaves of x_c for N
    coefficient_width: int = 64  # hidden units of the latent -> phi MLP (one hidden layer)

    # ---- ray marching
    rays_per_frame: int = 2048  # rays drawn per frame and training step
    march_steps: int = 100  # uniform samples per ray between near and far
    secant_steps: int = 8  # secant (regula falsi) refinements of the first sign change
    # the first sign change's bracket cut into this many equal parts, all evaluated in one pass,
    # before the secant steps (0: off). Why: on a GPU the step is launch-bound and every secant
    # step is one small evaluation of the networks (docs/fit.md, "Speed on a GPU")
    march_refine: int = 0
    bound_scale: float = 1.15  # bounding sphere = scale x the posed head mesh's bounding sphere
    chunk_size: int = 65536  # points per network evaluation while marching (memory bound)

    # ---- losses (weights as in the paper / released code)
    rgb_weight: float = 1.0  # L1 colour loss on pixels whose predicted and true labels agree
    mask_weight: float = 2.0  # face-mask BCE (hand pixels skipped)
    mask_alpha: float = 50.0  # sharpness of the soft mask sigmoid(-alpha * sdf_normalised) (IDR)
    # L_depth: the camera z of the rendered face points against the frame's metric depth map
    # (docs/fit.md, "Depth"): "sensor" (depth as measured) or "estimate" (a monocular estimate
    # calibrated once per frame against the posed template: avatar.frames), "none" off
    depth_mode: str = "none"
    depth_weight: float = 1.0  # weight of L_depth = mean Huber(Δz / depth_scale)
    depth_scale: float = 0.005  # [m] where L_depth's Huber turns from quadratic to linear
    lbs_weight: float = 1.0  # weight of the whole head-model supervision term L_lbs
    lambda_expression: float = 1000.0  # L_lbs: expression blendshapes E vs exprdirs
    lambda_pose: float = 1000.0  # L_lbs: pose correctives P vs posedirs
    lambda_skinning: float = 0.1  # L_lbs: skinning weights W vs lbs_weights
    lambda_contact_basis: float = 10000.0  # L_lbs: contact blendshapes N vs the PCA prior basis
    lbs_samples: int = 1024  # head-mesh surface samples per frame for L_lbs (and L_reg)
    lbs_jitter: float = 0.002  # std [m] of the normal jitter of those samples (points near the mesh)
    contact_weight: float = 1000.0  # L_contact = mean relu(contact_margin - sdf) at hand-surface samples
    # [m] clearance L_contact asks of the face from the hand (0: the paper's relu(-sdf)). Why:
    # with 0 the loss stops at the hand's surface, where a dent of the prior's few components
    # that matches the finger only on average leaves parts of it a few tenths of a mm inside
    contact_margin: float = 0.0
    contact_samples: int = 1024  # hand-surface samples per frame for L_contact
    # candidates per kept L_contact sample: the hand surface is drawn contact_candidates x
    # contact_samples times, the face SDF evaluated there without gradients, and the
    # contact_samples most penetrating candidates kept. Why: the penetrated part of the hand is
    # ~0.5 % of its area, so uniform samples mostly miss it (L_contact = 0 on most steps) while
    # L_reg shrinks B_N on every step; 1 = plain uniform samples
    contact_candidates: int = 8
    reg_weight: float = 10.0  # L_reg = mean |B_N| on face samples outside the hand
    reg_margin: float = 0.0  # [m] face samples with hand SDF > margin count as "outside"
    # L_attach = mean |sdf| at hand samples inside the untouched face (not the paper's): L_contact is
    # one-sided, so a dent deeper than the hand costs nothing where the finger hides it. Off: its
    # penetration cost was not stable across priors (docs/fit.md, "attach_weight")
    attach_weight: float = 0.0
    # L_coef = mean_k (ρ φ_k / σ_k)² over the frames (σ_k² the prior's variance along component k;
    # gated frames count zero): the PCA prior read as a Gaussian over the coefficients, through
    # the contact deformer only; 0: off (the paper has no such term). Why: L_contact only asks
    # the dent to clear the hand and L_reg's sparse samples rarely see the dent's rim, so φ mixed
    # in the low-variance components at up to 8 σ: dents of 67-145 vertices above 1 mm against the
    # ground truth's 16 on the demo (docs/fit.md, "Coefficient prior")
    coefficient_prior_weight: float = 0.0
    # whether the rendering terms (RGB, mask) also train the contact deformer (latents, φ, N)
    render_trains_contact: bool = True
    eikonal_weight: float = 0.1  # |grad sdf| = 1 on canonical samples (released code's SDF variant)
    eikonal_samples: int = 1024  # uniform canonical samples per step for the eikonal term

    # ---- optimisation
    learning_rate: float = 1e-4  # Adam, all groups
    contact_learning_rate: float | None = None  # Adam of the contact group (latents, φ, N); None: learning_rate
    latent_count: int = 1  # frames of the sequence (rows of the contact latent table)

    extra: dict = field(default_factory=dict)  # free-form notes kept with checkpoints

    def __post_init__(self):
        def bad(name, expected):
            raise UserError(f"AvatarConfig.{name}: expected {expected}, got {getattr(self, name)!r}")

        def is_int(v):
            return isinstance(v, int) and not isinstance(v, bool)

        for name in _POSITIVE_INTS:
            if not is_int(getattr(self, name)) or getattr(self, name) < 1:
                bad(name, "an integer >= 1")
        for name in _NON_NEGATIVE_INTS:
            if not is_int(getattr(self, name)) or getattr(self, name) < 0:
                bad(name, "an integer >= 0")
        for name in _POSITIVE_FLOATS:
            if not getattr(self, name) > 0:  # also refuses NaN
                bad(name, "a number > 0")
        for name in _NON_NEGATIVE_FLOATS:
            if not getattr(self, name) >= 0:
                bad(name, "a number >= 0")
        if self.depth_mode not in DEPTH_MODES:
            bad("depth_mode", f"one of {', '.join(DEPTH_MODES)}")
        for name in ("geometry_encoding", "render_encoding"):
            if getattr(self, name) not in ENCODINGS:
                bad(name, f"one of {', '.join(ENCODINGS)}")
        if self.hash_log2_table > 26:
            bad("hash_log2_table", "at most 26 (2^26 rows per level)")
        if self.hash_max_resolution < self.hash_base_resolution:
            bad("hash_max_resolution", f"at least hash_base_resolution ({self.hash_base_resolution})")
        for name in ("init_radius", "contact_learning_rate"):
            if getattr(self, name) is not None and not getattr(self, name) > 0:
                bad(name, "None or a number > 0")
        if self.expression_count is not None and (not is_int(self.expression_count) or self.expression_count < 0):
            bad("expression_count", "None or an integer >= 0")

    @classmethod
    def full(cls, **overrides) -> "AvatarConfig":
        """The released sizes (GPU): geometry 8x512, rendering 4x512, deformer 4x128, 2048 rays."""
        return replace(cls(), **overrides)

    @classmethod
    def tiny(cls, **overrides) -> "AvatarConfig":
        """CPU sizes for tests and smoke runs: 4x64 geometry, 256 rays, 24 march steps."""
        base = cls(
            geometry_width=64,
            geometry_depth=4,
            geometry_skip=(2,),
            geometry_frequencies=4,
            geometry_feature=16,
            deformer_width=32,
            deformer_depth=2,
            expression_count=10,
            render_width=32,
            render_depth=2,
            hand_width=32,
            hand_depth=2,
            hand_frequencies=2,
            contact_latent=8,
            # 4 could not form the demo's fingertip dent; 8 reached 6.4 mm of its 8.2 (36 % error) and
            # left 0.2-0.6 mm of the finger inside the face; 16: docs/fit.md, "Fit ablation"
            contact_components=16,
            # N at 32 wide with 4 octaves kept 76 % error against the placed basis after its warm
            # start (64 wide, 6 octaves: 26 %), so B_N could not form a fingertip dent (docs/avatar.md)
            contact_width=64,
            contact_depth=2,
            contact_frequencies=6,
            coefficient_width=16,
            rays_per_frame=256,
            march_steps=24,
            secant_steps=6,
            chunk_size=16384,
            lbs_samples=128,
            contact_samples=128,
            eikonal_samples=128,
            learning_rate=5e-3,
            # the contact group at 5e-3 overshot: phi moves ~lr per step while the contact loss
            # fires (its ideal size on the demo is ~0.02-0.06 rho), and the sparse L_reg pull
            # never undid it (dent 15 mm vs the gt's 8 mm; docs/fit.md)
            contact_learning_rate=1e-3,
            coefficient_prior_weight=0.1,  # measured on the tiny preset only (docs/fit.md, "Coefficient prior")
            # 0 left 0.17-0.63 mm of the finger inside the exported face (0.25 mm inside the learned
            # surface at one of three seeds); 1 mm left none inside the learned surface (0.16 mm on
            # the mesh at one seed) and lowered the contact CD (docs/fit.md, "Contact margin")
            contact_margin=0.001,
            # the free 4x64 network warm-started on the template missed it by 0.8 mm (mean at its
            # vertices, 1-2 mm at cheeks, nose and ears) before the first step; with the template
            # residual the fitted face CD is 0.11-0.33 x the posed template's on 15 hard sequences
            # (free: 0.19-0.39 x; docs/fit.md, "Template residual")
            geometry_template_residual=True,
        )
        return replace(base, **overrides)
