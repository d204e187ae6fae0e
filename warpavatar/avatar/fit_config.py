"""Options of an avatar fit: :class:`FitConfig` (the tiny and full presets, every switch of the
method and its ablations) and the names of the parameter sources and prior kinds."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..errors import UserError

__all__ = ["PARAM_SOURCES", "PRIOR_KINDS", "CONTACT_GAP", "FitConfig"]


PARAM_SOURCES = ("tracked", "estimate", "ground_truth")
PRIOR_KINDS = ("chart", "localized", "global")
# a hand whose deepest point stays farther than this [m] outside the head in every frame does
# not touch it: the chart prior has no contact vertex to sit at and the fit uses the global prior
CONTACT_GAP = 0.01


@dataclass
class FitConfig:
    """How to fit the avatar (one field per knob; the avatar's own sizes live in AvatarConfig)."""

    preset: str = "tiny"  # "tiny" (CPU, minutes) or "full" (GPU, the released sizes) AvatarConfig
    iterations: int = 1000  # optimisation steps in total (a resume continues up to this count)
    frames_per_step: int = 1  # frames drawn per step (each with config.rays_per_frame rays)
    # empty-space skipping of the march (avatar/occupancy.py): cells per side of each frame's grid
    # of the deformed SDF (0: off), rebuilt when this many steps old
    occupancy_grid: int = 0
    occupancy_refresh: int = 64
    # float32 matrix products of the networks (interop.matmul_precision): "highest" (full float32)
    # or "high" (TF32 tensor cores on a GPU; no effect on a CPU). Why: the full preset's MLPs are
    # matrix products over 512-wide layers, which TF32 runs several times faster (docs/fit.md,
    # "Speed on a GPU", measures the speed and the loss's deviation)
    matmul_precision: str = "highest"
    checkpoint_every: int = 100  # write checkpoints/ckpt_NNNNNN.pt every K iterations (and at the end)
    keep_checkpoints: int = 2  # how many of the newest checkpoints to keep on disk
    image_every: int = 100  # render the validation frame every K iterations (0: only at the end)
    validation_frame: int | None = None  # frame index of the validation picture; None: the frame with most hand pixels
    validation_size: int = 64  # longest side [px] of the validation render (the camera is rescaled)
    seed: int = 0  # seeds the networks' initialisation and every random draw of the fit
    device: str = "cpu"  # torch / Warp device: "cpu" or "cuda"
    cpu_threads: int | None = 1  # torch threads on CPU while fitting (1 is ~20x faster on 2 cores); None: leave as is
    use_prior: bool = True  # supervise the contact blendshapes N with the PCA prior (ablation: free offsets)
    contact_loss: bool = True  # the L_contact term (ablation: off)
    contact_net: bool = True  # the contact deformer B_N (ablation: off, B_N = 0 and frozen)
    anchor_weight: float = 1.0  # weight of the template anchor mean|f_d| (normalised) at posed head-model vertices (0: off; see docs/fit.md)
    anchor_samples: int = 256  # head-model vertices per frame and step for the anchor
    # which prior supervises N (docs/fit_prior.md): "chart" (the contact-centred chart
    # prior placed at the contact vertex found from the fit's own inputs), "localized" (the
    # per-vertex PCA prior cut to the contact site, prior_radius) or "global" (the per-vertex
    # PCA prior as shipped). Why: the per-vertex prior cannot represent one fingertip dent
    prior_kind: str = "chart"
    prior_path: str | None = None  # the prior file of that kind; None: the shipped asset
    # "localized": head-model vertices within this distance [m] of the tracked hand in some
    # frame (posed meshes, matched by vertex id); None: the global prior
    prior_radius: float | None = 0.03
    # "chart": components placed at the contact vertex (None: all of the file's); the avatar
    # uses its contact_components leading ones
    prior_components: int | None = None
    # "chart": which events' chart prior (docs/fit_prior.md, "Prior per contact kind"): "auto" (the kind
    # the tracked contact resembles, scenarios.classify_contact, from the chart file's
    # per-kind companions FILE_<kind>.npz; the file itself where that companion is missing),
    # "pooled" (the chart file itself: all kinds) or a kind of scenarios.SCENARIO_KINDS. Why: the
    # pooled prior's leading components are the wide fields of palms and jaw slides (most of the
    # variance), which cannot form a fingertip dent (a 4-component fit made it 20 mm wide vs 4 mm)
    prior_contact_kind: str = "auto"
    # "chart", with a kind's prior chosen: where a mixture of that kind lies beside it
    # (FILE_<kind>_mixture.npz, prior-build --kind-mixtures), the cluster nearest the tracked
    # contact's vertex and depth supervises instead (prior.mixture.ChartMixture.choose). Why: one
    # basis per kind does not span kinds whose dents change with where and how deep they press
    prior_mixture: bool = True
    # frames whose tracked hand stays farther than this [m] outside the head model get no contact
    # deformation (ContactDeformer.frame_gate; None: every frame may deform). Why: without it a
    # hovering frame carried the pressing frames' dent (6-14 mm deep on the demo; docs/fit.md)
    contact_gate: float | None = 0.002
    # steps of a warm start fitting the contact blend shapes N to the prior's basis before the fit
    # (0: off). Why: the prior's basis is sharp at the contact (a fingertip dent) and N, an MLP,
    # approached it there only slowly from the L_lbs samples; see docs/fit.md
    prior_warmup: int = 0
    prior_warmup_samples: int = 256  # head-model vertices per warm-start step (half on the basis's support)
    # steps of a warm start fitting the canonical SDF to the signed distance of the head model's
    # canonical template (0: off; the geometry then starts as the IDR sphere). Why: from the sphere
    # the tiny fit filled the eye sockets at some seeds (gt eye vertices 6-9 mm inside the fitted
    # surface, CD 1.9-3.0 mm where other seeds reach 1.1; docs/fit.md, "Geometry warm start")
    geometry_warmup: int = 0
    geometry_warmup_samples: int = 1024  # points per warm-start step: half near the template surface, half in the unit ball
    geometry_warmup_jitter: float = 0.01  # [m] std of the near-surface points' offsets from the template surface
    # the contact deformer (latents, φ, N) is frozen for this fraction of the iterations (0: off).
    # Why: L_contact fires from step 1 against the initial sphere-like geometry, so B_N dug a
    # 13 mm dent in the first 250 steps that only the slow L_reg pull undid later (docs/fit.md)
    contact_delay: float = 0.0
    # the main group's learning rate falls along a cosine from AvatarConfig.learning_rate to this
    # fraction of it at the last iteration (1: constant). Why: at the tiny preset's constant rate
    # the surface next to the hand moved by millimetres from step to step, so the one-sided
    # L_contact still fired on ~11 % of the late steps while the final face stood 5-7 mm clear
    # of the hand: the dent ratcheted deeper than the hand (docs/fit.md, "Learning-rate decay").
    # The contact group keeps its rate, so the regulariser can still pull a dent back late.
    main_lr_final: float = 0.05
    params_source: str = "estimate"  # where the per-frame parameters came from: tracked / estimate / ground_truth
    # L_depth's depth maps (docs/fit.md, "Depth"): "sensor" (the sequence's metric depth/: a depth
    # camera, or the ground truth of a synthetic sequence), "estimate" (depth_estimate/, calibrated
    # once per frame against the posed template) or "none". Why: the rays leave the head's depth free; the raw
    # metrics of a monocular fit are dominated by a rigid offset along them (docs/eval.md)
    depth: str = "none"
    progress: bool = True  # draw a progress bar on stderr
    avatar_overrides: dict = field(default_factory=dict)  # AvatarConfig fields to override (e.g. rays_per_frame)

    @classmethod
    def tiny(cls, **overrides) -> "FitConfig":
        """CPU preset: the tiny avatar, 1000 steps of one frame (~2-4 min on a 2-core CPU at 64 px)."""
        # anchor 5 (not 1) and the geometry warm start: either alone mended the seeds whose fit filled
        # the eye sockets; together they gave the lowest CD and contact CD (docs/fit.md, "Geometry warm start")
        base = cls(preset="tiny", iterations=1000, checkpoint_every=250, image_every=250, prior_warmup=1000, geometry_warmup=1000,
                   anchor_weight=5.0)
        return dataclasses.replace(base, **overrides)

    @classmethod
    def full(cls, **overrides) -> "FitConfig":
        """GPU preset: the released network sizes, 2048 rays, 50k steps, pictures every 2500."""
        base = cls(preset="full", iterations=50_000, checkpoint_every=2500, image_every=2500, validation_size=256,
                   device="cuda", cpu_threads=None)
        return dataclasses.replace(base, **overrides)

    @classmethod
    def preset_named(cls, name: str, **overrides) -> "FitConfig":
        if name == "tiny":
            return cls.tiny(**overrides)
        if name == "full":
            return cls.full(**overrides)
        raise UserError(f"--preset: expected 'tiny' or 'full', got {name!r}")

    def avatar_config(self, latent_count: int):
        """The AvatarConfig of this fit (preset sizes, ablation switches, overrides)."""
        from .config import AvatarConfig

        base = AvatarConfig.tiny if self.preset == "tiny" else AvatarConfig.full
        overrides = dict(self.avatar_overrides)
        if self.depth not in ("none", "sensor", "estimate"):
            raise UserError(f"--depth: expected sensor, estimate or none, got {self.depth!r}")
        overrides.setdefault("depth_mode", self.depth)
        if not self.contact_loss:
            overrides["contact_weight"] = 0.0
        if not self.contact_net:
            # B_N is identically zero: the contact and regulariser terms have nothing to move, and
            # the frozen N's distance to the prior basis (L_lbs's N term, ~180) is a constant
            # that only swamped the logged total and the loss plot
            overrides["contact_weight"] = 0.0
            overrides["reg_weight"] = 0.0
            overrides["lambda_contact_basis"] = 0.0
        return base(latent_count=int(latent_count), **overrides)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "FitConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        data = {"main_lr_final": 1.0, **data}  # runs saved before the schedule trained at a constant rate
        return cls(**{k: v for k, v in data.items() if k in known})
