"""Fitting a head avatar to a sequence: :class:`FitConfig` and :class:`Trainer`.

A run folder (``RUN``) holds everything later steps need, so export and evaluation read the
run alone (plus the ground-truth sequence for evaluation)::

    RUN/fit_config.json        FitConfig, the AvatarConfig used, sequence path, parameter source
    RUN/frames.npz             per-frame inputs the avatar was trained with (pose, expression,
                               shape, translation, scale, hand vertices / faces) and cameras
    RUN/checkpoints/ckpt_NNNNNN.pt   model + optimiser states + RNG states + iteration + history
    RUN/model.pt               the final checkpoint (same content)
    RUN/history.json           loss terms per iteration
    RUN/loss_curve.png         the loss terms (log scale)
    RUN/val/iter_NNNNNN.png    a validation frame: render | ground-truth image | |difference|

Every file is written atomically (temporary name + rename), so an interrupted fit leaves only
complete checkpoints and resume continues from the newest one with the saved RNG states:
the losses after a resume equal those of an uninterrupted run (CPU, one thread).

Parameters: the per-frame face / hand parameters come from the tracker
(``tracked_params.json``), the sequence's initial estimates, or — clearly labelled, for
upper-bound experiments only — the synthetic ground truth. The tracker's scale is about the
root joint (``v = s (v_lbs − J_0) + J_0 + t``); the avatar's head model scales about the
origin, so the translation handed to the avatar is ``t + (1 − s) J_0``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import pathlib
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .errors import UserError

__all__ = [
    "FitConfig",
    "Trainer",
    "FrameData",
    "frame_data_from_params",
    "resolve_params",
    "load_run",
    "latest_checkpoint",
    "ProgressBar",
    "cpu_threads",
    "PARAM_SOURCES",
    "PRIOR_KINDS",
    "CONTACT_GAP",
    "contact_site_mask",
    "contact_centre",
    "fit_prior",
    "build_avatar",
]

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
    # which prior supervises N (docs/fit.md, "The prior"): "chart" (the contact-centred chart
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
    # "chart": which events' chart prior (docs/fit.md, "Prior per contact kind"): "auto" (the kind
    # the tracked contact resembles, scenarios.classify_contact, from the chart file's
    # per-kind companions FILE_<kind>.npz; the file itself where that companion is missing),
    # "pooled" (the chart file itself: all kinds) or a kind of scenarios.SCENARIO_KINDS. Why: the
    # pooled prior's leading components are the wide fields of palms and jaw slides (most of the
    # variance), which cannot form a fingertip dent (a 4-component fit made it 20 mm wide vs 4 mm)
    prior_contact_kind: str = "auto"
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
        from .avatar.config import AvatarConfig

        base = AvatarConfig.tiny if self.preset == "tiny" else AvatarConfig.full
        overrides = dict(self.avatar_overrides)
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


@contextlib.contextmanager
def cpu_threads(count: int | None, device: str):
    """Temporarily set torch's intra-op thread count (CPU only); restored afterwards."""
    if count is None or not str(device).startswith("cpu"):
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(int(count))
    try:
        yield
    finally:
        torch.set_num_threads(old)


class ProgressBar:
    """One-line progress on stderr: iteration, loss, it/s and ETA."""

    def __init__(self, total: int, *, start: int = 0, label: str = "fit", stream=None, width: int = 24, enabled: bool = True):
        self.total, self.start, self.label, self.width = int(total), int(start), label, width
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.t0 = time.perf_counter()
        self._last = 0.0

    def update(self, i: int, loss: float, *, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self._last < 0.25 and i < self.total:
            return
        self._last = now
        done = max(i - self.start, 0)
        rate = done / max(now - self.t0, 1e-9)
        eta = (self.total - i) / rate if rate > 0 else float("inf")
        fill = int(self.width * i / max(self.total, 1))
        eta_s = "--:--" if not math.isfinite(eta) else f"{int(eta) // 60:d}:{int(eta) % 60:02d}"
        self.stream.write(f"\r{self.label} [{'#' * fill}{'.' * (self.width - fill)}] {i}/{self.total} "
                          f"loss {loss:.4g} {rate:.2f} it/s ETA {eta_s}  ")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


# ------------------------------------------------------------------------------------------
# per-frame inputs


@dataclass
class FrameData:
    """Everything per frame the avatar needs, as host tensors (T frames, H x W images).

    pose [T, 15] rad, expression [T, E], shape [T, S], translation [T, 3] m and scale [T] in the
    head model's convention (scale about the origin, then translation); hand_vertices [T, Vh, 3]
    world m (or None), hand_faces [Fh, 3], hand_canonical [Vh, 3] (the hand model's rest mesh);
    cameras: T PinholeCameras; images [T, H, W, 3] float in [0, 1]; face_masks / hand_masks
    [T, H, W] bool (or None when loaded from a run without images); names: T frame stems.
    """

    pose: torch.Tensor
    expression: torch.Tensor
    shape: torch.Tensor
    translation: torch.Tensor
    scale: torch.Tensor
    hand_vertices: torch.Tensor | None
    hand_faces: torch.Tensor | None
    hand_canonical: torch.Tensor | None
    cameras: list
    names: list
    hand_side: str = "right"
    images: torch.Tensor | None = None
    face_masks: torch.Tensor | None = None
    hand_masks: torch.Tensor | None = None

    @property
    def frame_count(self) -> int:
        return int(self.pose.shape[0])

    def batch(self, indices, device, *, images: bool = True, cameras=None):
        """A FrameBatch of the frames ``indices`` on ``device`` (images and masks when asked)."""
        from .avatar.deformer import FrameBatch

        idx = torch.as_tensor(indices, dtype=torch.long).reshape(-1)
        cams = cameras if cameras is not None else [self.cameras[int(i)] for i in idx]
        kw = {}
        if images and self.images is not None:
            kw["image"] = self.images[idx].to(device)
            kw["face_mask"] = self.face_masks[idx].to(device)
            kw["hand_mask"] = None if self.hand_masks is None else self.hand_masks[idx].to(device)
        return FrameBatch(
            frame_index=idx.to(device), cameras=[c.to(device=device) for c in cams], pose=self.pose[idx].to(device),
            expression=self.expression[idx].to(device), shape=self.shape[idx].to(device),
            translation=self.translation[idx].to(device), scale=self.scale[idx].to(device),
            hand_vertices=None if self.hand_vertices is None else self.hand_vertices[idx].to(device), **kw,
        )  # fmt: skip

    def save(self, path) -> None:
        """frames.npz (arrays) with the cameras as JSON inside."""
        from .fileio import atomic_path

        arrays = {k: getattr(self, k).numpy() for k in ("pose", "expression", "shape", "translation", "scale")}
        if self.hand_vertices is not None:
            arrays.update(hand_vertices=self.hand_vertices.numpy(), hand_faces=self.hand_faces.numpy(),
                          hand_canonical=self.hand_canonical.numpy())
        arrays["meta_json"] = np.array(json.dumps({"cameras": [c.to_dict() for c in self.cameras], "names": list(self.names),
                                                   "hand_side": self.hand_side}))
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)

    @classmethod
    def load(cls, path) -> "FrameData":
        from .camera import PinholeCamera

        path = pathlib.Path(path)
        if not path.exists():
            raise UserError(f"{path}: missing (not a fit run folder?)")
        with np.load(path) as z:
            meta = json.loads(str(z["meta_json"]))
            t = {k: torch.from_numpy(z[k].copy()) for k in z.files if k != "meta_json"}
        return cls(
            pose=t["pose"], expression=t["expression"], shape=t["shape"], translation=t["translation"], scale=t["scale"],
            hand_vertices=t.get("hand_vertices"), hand_faces=t.get("hand_faces"), hand_canonical=t.get("hand_canonical"),
            cameras=[PinholeCamera.from_dict(c) for c in meta["cameras"]], names=list(meta["names"]),
            hand_side=meta.get("hand_side", "right"),
        )  # fmt: skip


def resolve_params(sequence, source: str, tracked=None) -> dict:
    """The per-frame parameter dict (tracking layout, scales about the root) of ``source``.

    source: "tracked" (``tracked``: a tracked_params.json or a folder holding one), "estimate"
    (the sequence's initial estimates) or "ground_truth" (synthetic data only; an upper bound).
    """
    if source == "tracked":
        from .tracking_eval import load_tracked_params

        if tracked is None:
            raise UserError("--tracked: needed for parameter source 'tracked'")
        p = pathlib.Path(tracked)
        if p.is_dir():
            p = p / "tracked_params.json"
        params = load_tracked_params(p)
        if params["face"]["pose"].shape[0] != sequence.frame_count:
            raise UserError(f"{p}: {params['face']['pose'].shape[0]} frames, the sequence has {sequence.frame_count}")
        return params
    if source == "estimate":
        from .tracking import initial_params

        return initial_params(sequence)
    if source == "ground_truth":
        gt = sequence.ground_truth
        if gt is None:
            raise UserError("--gt-params: the sequence has no ground truth")
        face = {k: np.asarray(v, dtype=np.float64) for k, v in gt.face.items()}
        hand = {k: np.asarray(v, dtype=np.float64) for k, v in gt.hand.items()}
        face["scale"], hand["scale"] = 1.0, 1.0
        return {"face": face, "hand": hand}
    raise UserError(f"parameter source: expected one of {', '.join(PARAM_SOURCES)}, got {source!r}")


def build_models(hand_side: str = "right"):
    """The procedural head and hand (the models the tracker's parameters belong to)."""
    from .models.procedural_hand import build_procedural_hand
    from .models.procedural_head import build_procedural_head

    return build_procedural_head(), build_procedural_hand(side=hand_side)


def frame_data_from_params(sequence, params: dict, head, hand) -> FrameData:
    """Convert a params dict (scales about the root joint) into the avatar's per-frame inputs."""
    from .tracking import pose_models

    T = sequence.frame_count
    f = params["face"]
    shape = torch.as_tensor(np.asarray(f["shape"]), dtype=torch.float32)[: head.shape_count]
    shape_t = shape[None].expand(T, -1).contiguous()
    with torch.no_grad():
        rest = head(shape=shape[None], skinning="torch")
        j0 = rest.joints[0, 0].float()  # the root joint does not move with the pose
        s = float(f.get("scale", 1.0))
        translation = torch.as_tensor(np.asarray(f["translation"]), dtype=torch.float32) + (1.0 - s) * j0
        _, hand_out = pose_models(head, hand, params, skinning="torch")
        hand_v = hand_out["vertices"].float().contiguous()
        hshape = torch.as_tensor(np.asarray(params["hand"]["shape"]), dtype=torch.float32)[: hand.shape_count]
        hand_rest = hand(shape=hshape[None], skinning="torch").vertices[0].float()
    imgs = torch.from_numpy(np.ascontiguousarray(sequence.images)).float() / 255.0
    from .tracking import hand_side_of

    return FrameData(
        pose=torch.as_tensor(np.asarray(f["pose"]), dtype=torch.float32),
        expression=torch.as_tensor(np.asarray(f["expression"]), dtype=torch.float32),
        shape=shape_t, translation=translation.contiguous(), scale=torch.full((T,), s, dtype=torch.float32),
        hand_vertices=hand_v, hand_faces=hand.faces.long().clone(), hand_canonical=hand_rest,
        cameras=list(sequence.cameras), names=list(sequence.frame_names), hand_side=hand_side_of(sequence),
        images=imgs, face_masks=torch.from_numpy(np.asarray(sequence.face_masks, dtype=bool)),
        hand_masks=None if sequence.hand_masks is None else torch.from_numpy(np.asarray(sequence.hand_masks, dtype=bool)),
    )  # fmt: skip


# ------------------------------------------------------------------------------------------
# the avatar of a fit


def contact_site_mask(head, data: "FrameData", radius: float) -> torch.Tensor:
    """bool [V]: head-model vertices within ``radius`` m of a hand vertex in some frame.

    Distances between the posed head-model mesh and the tracked hand mesh of each frame (the
    fit's own inputs, world space); a vertex id marks the same canonical vertex in every frame,
    so the union over frames is the contact site in canonical space. All False without a hand."""
    V = head.vertex_count
    if data.hand_vertices is None:
        return torch.zeros(V, dtype=torch.bool)
    posed = _posed_head_vertices(head, data)
    near = torch.zeros(V, dtype=torch.bool)
    for t in range(data.frame_count):
        d = torch.cdist(posed[t].float(), data.hand_vertices[t].float()).min(dim=1).values
        near |= d < float(radius)
    return near


def _posed_head_vertices(head, data: "FrameData") -> torch.Tensor:
    """The head model posed with the fit's parameters of every frame, vertices [T, V, 3] m (no grad)."""
    with torch.no_grad():
        return head(shape=data.shape[:, : head.shape_count], expression=data.expression[:, : head.expression_count],
                    pose=data.pose, translation=data.translation, scale=data.scale, skinning="torch").vertices


def hand_in_head_frame(head, data: "FrameData") -> np.ndarray:
    """The fit's world hand vertices [T, Vh, 3] carried into the head model's rest frame (undoing
    the scale, translation and the neck joint's rigid transform of each frame)."""
    with torch.no_grad():
        out = head(shape=data.shape[:, : head.shape_count], expression=data.expression[:, : head.expression_count],
                   pose=data.pose, skinning="torch")
        A = out.transforms[:, 1, :3, :3].double()
        c = out.transforms[:, 1, :3, 3].double()
        x = (data.hand_vertices.double() - data.translation.double()[:, None]) / data.scale.double()[:, None, None]
        return torch.einsum("tji,tvj->tvi", A, x - c[:, None]).numpy()


def _frame_contacts(head, data: "FrameData") -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the contact vertex and the depth [m] of the tracked hand's deepest point in the
    posed head model (:func:`warpavatar.chart_prior.contact_points`, one query for all frames)."""
    from .chart_prior import contact_points

    return contact_points(_posed_head_vertices(head, data).float().numpy(), head.faces.cpu().numpy(), data.hand_vertices.float().numpy())


def contact_gate(head, data: "FrameData", gap: float | None) -> torch.Tensor:
    """Per-frame gate [T] of the contact deformation (``ContactDeformer.frame_gate``): 1 where the
    hand's deepest point comes within ``gap`` [m] of the posed head model (or inside it), else 0.
    All ones with ``gap`` None or without a hand."""
    T = data.frame_count
    if gap is None or data.hand_vertices is None:
        return torch.ones(T)
    _, depth = _frame_contacts(head, data)
    return torch.as_tensor(depth > -float(gap), dtype=torch.float32)


def contact_centre(head, data: "FrameData", *, max_gap: float = CONTACT_GAP) -> dict | None:
    """Where the tracked hand presses the head, from the fit's own inputs (never ground truth).

    Per frame, :func:`warpavatar.chart_prior.contact_points` of the tracked hand on the posed
    head-model mesh (one signed-distance query for all frames); the frame whose deepest hand
    point is deepest wins, with its contact vertex. Vertex ids are shared by the posed and the canonical head (one topology),
    so the id indexes the canonical template.

    Returns {"vertex": id, "frame": index, "depth_m": depth of the deepest hand point (> 0
    inside the head, < 0 a gap), "frame_depths_m": per frame}, or None without a hand or when
    every frame's deepest hand point is more than ``max_gap`` [m] outside the head."""
    if data.hand_vertices is None:
        return None
    vertices, depth = _frame_contacts(head, data)
    t = int(np.argmax(depth))
    if not float(depth[t]) > -float(max_gap):
        return None
    return {"vertex": int(vertices[t]), "frame": t, "depth_m": float(depth[t]), "frame_depths_m": [float(d) for d in depth]}


def _prior_file(kind: str, path) -> pathlib.Path:
    """The prior file of a fit: ``path``, or the shipped asset of ``kind``; one-line UserError
    when it is missing."""
    from . import chart_prior, prior

    if path is not None:
        f = pathlib.Path(path)
        if not f.exists():
            raise UserError(f"--prior-path: {f} does not exist")
        return f
    f = pathlib.Path(chart_prior.DEFAULT_CHART_PRIOR_PATH if kind == "chart" else prior.DEFAULT_PRIOR_PATH)
    if not f.exists():
        raise UserError(f"prior: the shipped {kind} prior {f} is missing (pass --prior-path FILE, or --prior-kind localized/global)")
    return f


def _load_pca_prior(path):
    from .prior import PcaPrior

    try:
        return PcaPrior.load(path)
    except (ValueError, KeyError) as exc:
        raise UserError(f"{path}: not a per-vertex PCA prior ({exc})") from None


def _chart_prior_of_kind(path: pathlib.Path, choice: str, head, data: "FrameData | None") -> tuple[pathlib.Path, dict]:
    """The chart prior file for ``choice`` (FitConfig.prior_contact_kind) beside the pooled chart
    file ``path``: its companion ``<stem>_<kind>.npz``, or ``path`` itself ("pooled", no contact,
    or, with "auto", no companion of that kind). Returns (file, info: contact_kind asked / found,
    contact_kind_used, and the classifier's evidence)."""
    from .scenarios import SCENARIO_KINDS, classify_contact

    if choice not in ("auto", "pooled", *SCENARIO_KINDS):
        raise UserError(f"--prior-contact-kind: expected auto, pooled or one of {', '.join(SCENARIO_KINDS)}, got {choice!r}")
    info = {"contact_kind": choice, "contact_kind_used": "pooled", "contact_kind_evidence": None}
    if choice == "pooled" or data is None:
        return path, info
    kind = choice
    if choice == "auto":
        found = classify_contact(head, build_models(data.hand_side)[1], hand_in_head_frame(head, data), max_gap=CONTACT_GAP)
        if found is None:
            return path, info
        kind = found["kind"]
        info["contact_kind_evidence"] = {"kind": kind, "shares": found["shares"], "extended": found["extended"],
                                         "normal_y": found["normal_y"], "slide_m": found["slide_m"]}
    companion = path.with_name(f"{path.stem}_{kind}.npz")
    if not companion.exists():
        if choice != "auto":
            raise UserError(f"--prior-contact-kind {kind}: no chart prior of that kind beside {path} (expected {companion.name})")
        return path, info
    info["contact_kind_used"] = kind
    return companion, info


def fit_prior(config: FitConfig, head, data: "FrameData | None"):
    """(prior or None, info dict) of a fit, per ``config.prior_kind`` (docs/fit.md):

    * "global": the per-vertex PCA prior (``config.prior_path`` or the shipped asset);
    * "localized": that prior cut to the contact site (:func:`contact_site_mask`,
      ``config.prior_radius``); no site vertex, no frames, or radius None: the global prior;
    * "chart": the chart prior (``config.prior_path`` or the shipped chart asset, or its
      companion of the contact's kind, ``config.prior_contact_kind``) placed at the contact
      vertex of :func:`contact_centre` on the head model's template
      (:meth:`~warpavatar.chart_prior.ChartPrior.at_vertex`); no contact (hand > 1 cm off the
      head in every frame) or no frames: the shipped global per-vertex prior (``fallback``).

    info (fit_config.json "prior"): kind (asked), used ("chart" / "localized" / "global": what
    supervises N), source (file), components, and per kind: localized, radius_m, vertex_count
    (localised); centre_vertex, centre_frame, depth_mm, chart_vertex_count, contact_kind (asked),
    contact_kind_used (the companion's kind, or "pooled"), contact_kind_evidence (chart); fallback
    (a reason, or None)."""
    if not config.use_prior:
        return None, {"kind": None, "used": None, "localized": False, "radius_m": None, "vertex_count": None, "components": None}
    kind = config.prior_kind
    if kind not in PRIOR_KINDS:
        raise UserError(f"--prior-kind: expected one of {', '.join(PRIOR_KINDS)}, got {kind!r}")
    if kind == "chart":
        from .chart_prior import ChartPrior, ChartSurface

        path = _prior_file("chart", config.prior_path)
        centre = None if data is None else contact_centre(head, data)
        path, kind_info = _chart_prior_of_kind(path, config.prior_contact_kind, head, data if centre is not None else None)
        try:
            chart = ChartPrior.load(path)
        except (ValueError, KeyError) as exc:
            raise UserError(f"{path}: not a chart prior ({exc})") from None
        info = {"kind": "chart", "used": "chart", "source": str(path), "components": None, "centre_vertex": None,
                "centre_frame": None, "depth_mm": None, "chart_vertex_count": None, "chart_radius_m": chart.radius,
                "fallback": None, **kind_info}
        if centre is None:
            shipped = _prior_file("global", None)
            prior = _load_pca_prior(shipped)
            reason = "no fit frames" if data is None else f"no frame has the hand within {CONTACT_GAP * 100:.0f} cm of the head"
            info.update(used="global", source=str(shipped), components=prior.n_components, fallback=reason)
            return prior, info
        surface = ChartSurface(head.v_template.detach().cpu().numpy(), head.faces.cpu().numpy())
        prior = chart.at_vertex(surface, centre["vertex"], config.prior_components)
        info.update(components=prior.n_components, centre_vertex=centre["vertex"], centre_frame=centre["frame"],
                    depth_mm=1000.0 * centre["depth_m"],
                    chart_vertex_count=int(len(surface.chart(centre["vertex"], chart.radius, chart.resolution).vertex_ids)))
        return prior, info
    path = _prior_file("global", config.prior_path)
    prior = _load_pca_prior(path)
    info = {"kind": kind, "used": "global", "source": str(path), "localized": False, "radius_m": None, "vertex_count": None,
            "components": prior.n_components}
    if kind == "localized":
        info["radius_m"] = config.prior_radius
        if config.prior_radius is not None and data is not None:
            mask = contact_site_mask(head, data, config.prior_radius)
            info["vertex_count"] = int(mask.sum())
            if int(mask.sum()) > 0:
                prior = prior.localized(mask.numpy())
                info.update(localized=True, used="localized", components=prior.n_components)
    return prior, info


def build_avatar(config: FitConfig, frame_count: int, head, hand_faces, hand_canonical, *, data: "FrameData | None" = None):
    """The HeadAvatar of a fit (seeded; prior / contact network per the ablation switches).

    ``data``: the fit's frames, to place the prior at the contact site (:func:`fit_prior`);
    None: the global prior. The avatar's ``prior_info`` records which prior supervises N."""
    from .avatar.model import HandAvatar, HeadAvatar

    cfg = config.avatar_config(frame_count)
    prior, prior_info = fit_prior(config, head, data)
    torch.manual_seed(int(config.seed))
    hand = None if hand_faces is None else HandAvatar(hand_faces, hand_canonical, cfg)
    avatar = HeadAvatar(head, cfg, prior=prior, hand=hand)
    avatar.prior_info = prior_info
    if data is not None:
        gate = contact_gate(head, data, config.contact_gate)
        avatar.contact.frame_gate.copy_(gate)
    if not config.contact_net:
        # φ's output layer at zero and frozen: B_N = Σ φ_k N_k ≡ 0 and nothing in the contact deformer trains
        with torch.no_grad():
            last = avatar.contact.coefficient_net[-1]
            last.weight.zero_()
            last.bias.zero_()
        for p in avatar.contact.parameters():
            p.requires_grad_(False)
    return avatar.to(config.device)


def canonical_template(head, data: "FrameData", device) -> torch.Tensor:
    """[V, 3] m: the head model's template plus the shape blend of the fit's (first frame's) shape:
    the canonical head the warm starts fit to."""
    with torch.no_grad():
        shape = data.shape[0, : head.shape_count].to(device).float()
        return (head.v_template.to(device).float() + torch.einsum("vkc,c->vk", head.shapedirs[:, :, : shape.shape[0]].to(device).float(), shape))


def warm_start_geometry(avatar, data: "FrameData", *, steps: int, samples: int = 1024, jitter: float = 0.01, seed: int = 0) -> dict:
    """Fit the canonical geometry network's SDF to the signed distance of the canonical template
    (:func:`canonical_template`; Warp mesh SDF, winding-number sign) before the fit: ``steps``
    Adam steps (the avatar's learning rate) of mean |f(u) − sdf(x)/ρ| over ``samples`` points per
    step, half on the template's surface offset by N(0, ``jitter``²) per axis, half uniform in the
    normalisation ball. Only the geometry network moves. Seeded by ``seed`` with its own
    generator, so the fit's random draws are unchanged.

    Returns {"steps", "template_abs_sdf_mm" (mean |f| [mm] at the template's vertices after the
    warm start: 0 where its zero level set passes through them), "seconds"}."""
    from .ops.mesh_sdf import MeshSequence, mesh_sdf
    from .ops.sampling import interpolate_surface, sample_surface

    head = avatar.head_model
    dev = avatar.center.device
    canon = canonical_template(head, data, dev)
    faces = head.faces.to(dev).long()
    meshes = MeshSequence(canon, faces)
    rho = float(avatar.norm_radius)
    net = avatar.geometry
    opt = torch.optim.Adam(net.parameters(), lr=avatar.config.learning_rate)
    gen = torch.Generator(device="cpu")
    gen.manual_seed(int(seed) + 104729)
    near = samples // 2
    canon_host, faces_host = canon.cpu(), faces.cpu()  # the draws use the host generator
    t0 = time.perf_counter()
    for _ in range(int(steps)):
        with torch.no_grad():
            face_ids, bary = sample_surface(canon_host, faces_host, near, generator=gen)
            p = interpolate_surface(canon, faces, face_ids.to(dev), bary.to(dev))
            p = p + (torch.randn((near, 3), generator=gen) * jitter).to(dev)
            # uniform in the unit ball: a direction times radius r = U^(1/3)
            d = torch.nn.functional.normalize(torch.randn((samples - near, 3), generator=gen), dim=-1)
            u = d * torch.rand((samples - near, 1), generator=gen) ** (1.0 / 3.0)
            pts = torch.cat([p, avatar.center + u.to(dev) * rho])
            target = mesh_sdf(pts, canon, faces, meshes=meshes).sdf / rho
        loss = (net.sdf(avatar.normalise(pts)) - target).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        at_template = float(net.sdf(avatar.normalise(canon)).abs().mean()) * rho
    return {"steps": int(steps), "template_abs_sdf_mm": 1000.0 * at_template, "seconds": time.perf_counter() - t0}


def warm_start_blendshapes(avatar, data: "FrameData", *, steps: int, samples: int = 256, seed: int = 0) -> dict:
    """Fit the contact blend-shape network N to the avatar's prior basis (the λ_n target of
    L_lbs) before the fit: ``steps`` Adam steps (the avatar's learning rate) of mean squared
    N − basis at the canonical head vertices (template + the fit's shape blend), ``samples``
    vertices per step, half drawn from the basis's support (the chart / site vertices), half
    from all vertices, each step with one random frame's latent. Only N's network moves (latents and
    φ stay at their initialisation). Seeded by ``seed`` with its own generator, so the fit's
    random draws are unchanged.

    Returns {"steps", "relative_error" (RMS of N − basis over all vertices / RMS of the basis),
    "relative_error_peak" (the same on the vertices where |basis| exceeds half its maximum),
    "seconds"}."""
    head = avatar.head_model
    dev = avatar.prior_basis.device
    T = data.frame_count
    with torch.no_grad():
        u = avatar.normalise(canonical_template(head, data, dev))
    target = avatar.prior_basis.permute(1, 0, 2)  # [V, k, 3]
    norm = target.norm(dim=-1).amax(-1)  # [V]
    support = torch.nonzero(norm > 0).reshape(-1).cpu()
    V = u.shape[0]
    net = avatar.contact.blendshape_net
    opt = torch.optim.Adam(net.parameters(), lr=avatar.config.learning_rate)
    gen = torch.Generator(device="cpu")
    gen.manual_seed(int(seed) + 7919)
    frames = torch.arange(T, device=dev)
    t0 = time.perf_counter()
    half = samples // 2 if len(support) else 0
    for _ in range(int(steps)):
        ids = torch.cat([support[torch.randint(len(support), (half,), generator=gen)] if half else torch.zeros(0, dtype=torch.long),
                         torch.randint(V, (samples - half,), generator=gen)]).to(dev)
        f = torch.randint(T, (1,), generator=gen).to(dev)
        pred = avatar.contact.blendshapes(u[ids][None], f)
        loss = ((pred - target[ids][None]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        err = torch.zeros(V, device=dev)
        for t in range(T):
            err += ((avatar.contact.blendshapes(u[None], frames[t : t + 1])[0] - target) ** 2).sum((-1, -2)) / T
        ref = (target**2).sum((-1, -2))
        peak = norm > 0.5 * norm.max()
        rel = float(err.mean().sqrt() / ref.mean().sqrt().clamp_min(1e-20))
        rel_peak = float(err[peak].mean().sqrt() / ref[peak].mean().sqrt().clamp_min(1e-20))
    return {"steps": int(steps), "relative_error": rel, "relative_error_peak": rel_peak, "seconds": time.perf_counter() - t0}


def make_optimizers(avatar, config: FitConfig):
    groups = avatar.parameter_groups()
    lr = avatar.config.learning_rate
    opts = [torch.optim.Adam(groups["main"], lr=lr)]
    if config.contact_net:
        c_lr = avatar.config.contact_learning_rate
        opts.append(torch.optim.Adam(groups["contact"], lr=lr if c_lr is None else c_lr))
    return opts


def latest_checkpoint(run) -> pathlib.Path | None:
    """The newest ``checkpoints/ckpt_NNNNNN.pt`` of a run folder (None: none)."""
    files = sorted(pathlib.Path(run, "checkpoints").glob("ckpt_[0-9][0-9][0-9][0-9][0-9][0-9].pt"))
    return files[-1] if files else None


def _pick_validation_frame(data: FrameData) -> int:
    if data.hand_masks is None:
        return data.frame_count // 2
    return int(data.hand_masks.flatten(1).sum(1).argmax())


def render_frame(avatar, data: FrameData, index: int, *, device, camera=None, chunk: int = 4096) -> dict:
    """Render every pixel of frame ``index`` (optionally through another camera of the same pose).

    Returns numpy {"rgb" [H, W, 3] in [0, 1], "normal" [H, W, 3] world unit normals (0 off the
    face), "label" [H, W] (0 background, 1 face, 2 hand), "depth" [H, W] ray length m (0 off)}.
    """
    from .avatar.model import RayBatch, sample_rays

    frame = data.batch([index], device, images=False, cameras=None if camera is None else [camera])
    cam = frame.cameras[0]
    H, W = cam.height, cam.width
    rays = sample_rays(frame)
    state = avatar.prepare(frame)
    rgb, nrm, lab, dep = [], [], [], []
    for s in range(0, H * W, chunk):
        sub = RayBatch(pixels=rays.pixels[:, s : s + chunk], origins=rays.origins[:, s : s + chunk],
                       directions=rays.directions[:, s : s + chunk])
        out = avatar.render_rays(state, sub)
        face = out["label"] == 1
        rgb.append(out["rgb"].detach())
        nrm.append(torch.where(face[..., None], out["normals"].detach(), torch.zeros_like(out["normals"])))
        lab.append(out["label"].detach())
        dep.append(torch.where(face, out["face_t"].detach(), torch.zeros_like(out["face_t"])))
    cat = lambda xs: torch.cat(xs, dim=1)[0].cpu().numpy()  # noqa: E731
    return {"rgb": cat(rgb).reshape(H, W, 3).clip(0, 1), "normal": cat(nrm).reshape(H, W, 3),
            "label": cat(lab).reshape(H, W), "depth": cat(dep).reshape(H, W)}


def normal_image(normal: np.ndarray, camera) -> np.ndarray:
    """World unit normals [H, W, 3] → a picture in the camera frame ((n + 1) / 2, white off-surface)."""
    R = camera.R.detach().cpu().numpy().astype(np.float64) if hasattr(camera.R, "detach") else np.asarray(camera.R)
    n_cam = normal @ R.T
    # OpenCV camera (y down, z forward) → the usual normal-map colours (x right, y up, z toward the viewer)
    n_vis = n_cam * np.array([1.0, -1.0, -1.0])
    img = 0.5 * (n_vis + 1.0)
    off = np.linalg.norm(normal, axis=-1) < 0.5
    img[off] = 1.0
    return img.clip(0, 1)


# ------------------------------------------------------------------------------------------
# the trainer


def _saved_warmups(run: pathlib.Path) -> tuple[dict | None, dict | None] | None:
    """(geometry warm-start info, blend-shape warm-start info) recorded in ``run``/fit_config.json,
    None when the file is missing or unreadable (the warm starts then run again)."""
    try:
        info = json.loads((run / "fit_config.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    prior = info.get("prior")
    return info.get("geometry_warmup"), prior.get("warmup") if isinstance(prior, dict) else None


class Trainer:
    """Fit a HeadAvatar to the frames of a sequence, with checkpoints and resume.

    Args:
        data: :class:`FrameData` (with images and masks).
        config: :class:`FitConfig`.
        out: the run folder.
        sequence_path: recorded in fit_config.json (export / evaluation read it from there).
        resume: the caller will ``fit(resume=True)``: when ``out`` holds a checkpoint the warm
            starts are skipped (the checkpoint's weights replace theirs).
    """

    def __init__(self, data: FrameData, config: FitConfig, out, *, sequence_path=None, head=None, resume: bool = False):
        if config.device.startswith("cuda") and not torch.cuda.is_available():
            raise UserError("--device: cuda requested but no CUDA device is available")
        if config.iterations < 1:
            raise UserError(f"--iterations: expected >= 1, got {config.iterations}")
        self.data = data
        self.config = config
        self.out = pathlib.Path(out)
        self.sequence_path = None if sequence_path is None else str(sequence_path)
        self.head = head if head is not None else build_models(data.hand_side)[0]
        self.avatar = build_avatar(config, data.frame_count, self.head, data.hand_faces, data.hand_canonical, data=data)
        self.geometry_warmup_info = None
        saved = _saved_warmups(self.out) if resume and latest_checkpoint(self.out) is not None else None
        if saved is not None:
            # resuming: the checkpoint overwrites every weight the warm starts would set, so they
            # are not run again; their records come from the run's fit_config.json
            self.geometry_warmup_info, prior_warmup = saved
            if prior_warmup is not None:
                self.avatar.prior_info["warmup"] = prior_warmup
        else:
            # the warm starts are fits too: at torch's default thread count two fits sharing a 2-core
            # CPU took 322 s for 1000 geometry steps instead of 21 s
            with cpu_threads(config.cpu_threads, config.device):
                if config.geometry_warmup > 0:
                    self.geometry_warmup_info = warm_start_geometry(self.avatar, data, steps=config.geometry_warmup,
                                                                    samples=config.geometry_warmup_samples,
                                                                    jitter=config.geometry_warmup_jitter, seed=config.seed)
                if config.prior_warmup > 0 and config.contact_net and self.avatar.prior_basis is not None:
                    self.avatar.prior_info["warmup"] = warm_start_blendshapes(self.avatar, data, steps=config.prior_warmup,
                                                                             samples=config.prior_warmup_samples, seed=config.seed)
        self.optimizers = make_optimizers(self.avatar, config)
        self.generator = torch.Generator(device="cpu")
        self.generator.manual_seed(int(config.seed) + 1)
        self.iteration = 0
        self.history: list[dict] = []
        self.validation_frame = config.validation_frame if config.validation_frame is not None else _pick_validation_frame(data)
        if not 0 <= self.validation_frame < data.frame_count:
            raise UserError(f"validation_frame: expected 0..{data.frame_count - 1}, got {self.validation_frame}")
        self.timings = {}

    # ---- state --------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "format": "warpavatar.fit_checkpoint",
            "iteration": self.iteration,
            "model": self.avatar.state_dict(),
            "optimizers": [o.state_dict() for o in self.optimizers],
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "numpy_rng": np.random.get_state(),
            "history": self.history,
            "fit_config": self.config.to_dict(),
            "avatar_config": dataclasses.asdict(self.avatar.config),
        }

    def load_state_dict(self, state: dict) -> None:
        if state.get("format") != "warpavatar.fit_checkpoint":
            raise UserError("checkpoint: not a warpavatar fit checkpoint")
        self.avatar.load_state_dict(state["model"])
        if len(state["optimizers"]) != len(self.optimizers):
            raise UserError("checkpoint: optimiser count differs (was it made with other ablation switches?)")
        for o, s in zip(self.optimizers, state["optimizers"]):
            o.load_state_dict(s)
        # RNG states are host byte tensors; torch.load(map_location="cuda") moves them to the GPU
        self.generator.set_state(state["generator"].cpu())
        torch.set_rng_state(state["torch_rng"].cpu())
        if state.get("cuda_rng") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda_rng"]])
        np.random.set_state(state["numpy_rng"])
        self.iteration = int(state["iteration"])
        self.history = list(state["history"])

    def save_checkpoint(self) -> pathlib.Path:
        from .fileio import atomic_path

        path = self.out / "checkpoints" / f"ckpt_{self.iteration:06d}.pt"
        with atomic_path(path) as tmp:
            torch.save(self.state_dict(), tmp)
        files = sorted((self.out / "checkpoints").glob("ckpt_[0-9][0-9][0-9][0-9][0-9][0-9].pt"))
        for old in files[: max(0, len(files) - max(1, self.config.keep_checkpoints))]:
            old.unlink(missing_ok=True)
        return path

    def resume(self) -> bool:
        """Load the newest checkpoint of the run folder, else its final ``model.pt`` (a finished
        run whose checkpoints were dropped); False when there is neither."""
        ckpt = latest_checkpoint(self.out)
        if ckpt is None and (self.out / "model.pt").exists():
            ckpt = self.out / "model.pt"
        if ckpt is None:
            return False
        self.load_state_dict(torch.load(ckpt, map_location=self.config.device, weights_only=False))
        return True

    # ---- outputs ------------------------------------------------------------------------------
    def write_setup(self) -> None:
        from .fileio import write_json

        self.out.mkdir(parents=True, exist_ok=True)
        self.data.save(self.out / "frames.npz")
        write_json(self.out / "fit_config.json", {
            "format": "warpavatar.fit_run", "version": 1, "sequence": self.sequence_path,
            "fit": self.config.to_dict(), "avatar": dataclasses.asdict(self.avatar.config),
            "frame_count": self.data.frame_count, "frame_names": list(self.data.names),
            "validation_frame": self.validation_frame, "prior": self.avatar.prior_info, "geometry_warmup": self.geometry_warmup_info,
            "contact_gate": [int(g) for g in self.avatar.contact.frame_gate.tolist()],
        })  # fmt: skip

    def write_validation_image(self) -> pathlib.Path:
        """render | ground truth | |difference| of the validation frame, at ``validation_size``."""
        import cv2

        from .fileio import write_png

        i = self.validation_frame
        cam = self.data.cameras[i].resized(self.config.validation_size)
        was_training = self.avatar.training
        self.avatar.eval()
        try:
            r = render_frame(self.avatar, self.data, i, device=self.config.device, camera=cam)
        finally:
            self.avatar.train(was_training)
        gt = self.data.images[i].numpy()
        gt = cv2.resize(gt, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        diff = np.abs(r["rgb"] - gt).mean(-1, keepdims=True).repeat(3, -1)
        normals = normal_image(r["normal"], cam)
        panel = np.concatenate([r["rgb"], gt, normals, diff.clip(0, 1)], axis=1)
        path = self.out / "val" / f"iter_{self.iteration:06d}.png"
        write_png(path, panel)
        return path

    def write_history(self) -> None:
        from .fileio import write_json

        write_json(self.out / "history.json", self.history)
        write_loss_curve(self.out / "loss_curve.png", self.history)

    # ---- the loop -----------------------------------------------------------------------------
    def step(self) -> dict:
        idx = torch.randint(self.data.frame_count, (self.config.frames_per_step,), generator=self.generator)
        frame = self.data.batch(idx, self.config.device)
        # while the contact deformer is held (contact_delay) its optimiser does not step: the
        # contact terms reach only it, so they are computed (and logged) but move nothing
        optimizers = self.optimizers[:1] if self.contact_held() else self.optimizers
        for group in self.optimizers[0].param_groups:
            group["lr"] = self.main_learning_rate()
        for opt in self.optimizers:  # a held optimiser's gradients must not pile up
            opt.zero_grad(set_to_none=True)
        if self.config.anchor_weight > 0:
            logs = self._anchored_step(frame, optimizers)
        else:
            logs = self.avatar.training_step(frame, optimizers, generator=self.generator)
        self.iteration += 1
        logs = {"iteration": self.iteration, **logs}
        self.history.append(logs)
        return logs

    def main_learning_rate(self) -> float:
        """The main group's rate for the next step: cosine from AvatarConfig.learning_rate at
        iteration 0 to ``main_lr_final`` times it at ``iterations`` (a function of the iteration
        only, so a resumed fit follows the same schedule)."""
        base = float(self.avatar.config.learning_rate)
        frac = min(1.0, self.iteration / max(1, int(self.config.iterations)))
        final = float(self.config.main_lr_final)
        return base * (final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * frac)))

    def contact_held(self) -> bool:
        """Whether the next step keeps the contact deformer frozen (``config.contact_delay``)."""
        return self.iteration < int(round(float(self.config.contact_delay) * self.config.iterations))

    def _anchored_step(self, frame, optimizers=None) -> dict:
        """HeadAvatar.training_step plus the template anchor: mean |f_d| (units of the
        normalisation radius) at random vertices of the posed head-model mesh of the frame.

        Why: silhouettes and colour of a near-frontal video leave the depth of the surface free
        along the camera rays; on the synthetic sequences the tiny avatar's surface drifts
        ~10 cm behind the true face within ~25 steps (mask + eikonal alone already do it), and
        never returns. The tracked head model pins the surface to the right depth; its weight is
        small against the photometric terms, which shape the details."""
        av, cfg = self.avatar, self.config
        optimizers = self.optimizers if optimizers is None else optimizers
        for opt in self.optimizers:
            opt.zero_grad(set_to_none=True)
        state = av.prepare(frame)  # once: the losses and the anchor share the frame's head-model state
        terms = av.losses(state, generator=self.generator)
        V = state.head_vertices.shape[1]
        ids = torch.randint(V, (int(cfg.anchor_samples),), generator=self.generator).to(state.head_vertices.device)
        pts = state.head_vertices[:, ids].detach()
        # without B_N: the template is the untouched head; where the hand presses in, the
        # anchor on the full surface pulled the face back into the hand (up to 5 mm deep on
        # index_cheek) and its gradient drove the contact offsets B_N to ~0
        f = av.deformed_sdf(pts, state, with_contact=False) / (state.scale * av.norm_radius)[:, None]
        anchor = f.abs().mean()
        total = terms["total"] + cfg.anchor_weight * anchor
        total.backward()
        for opt in optimizers:
            opt.step()
        logs = {k: float(v.detach()) for k, v in terms.items() if k != "total"}
        logs["anchor"] = float(anchor.detach()) * cfg.anchor_weight
        logs["total"] = float(total.detach())
        return logs

    def fit(self, *, resume: bool = False, stop_after: int | None = None) -> list[dict]:
        """Train up to ``config.iterations`` (continuing a checkpoint with ``resume``).

        ``stop_after``: stop after that many iterations of this call (used to test resume).
        Returns the history (one dict of loss terms per iteration).
        """
        cfg = self.config
        with cpu_threads(cfg.cpu_threads, cfg.device):
            self.write_setup()
            if resume and not self.resume():
                print(f"fit: no checkpoint in {self.out / 'checkpoints'}; starting from iteration 0", file=sys.stderr)
            bar = ProgressBar(cfg.iterations, start=self.iteration, enabled=cfg.progress)
            t0 = time.perf_counter()
            ran = 0
            while self.iteration < cfg.iterations and (stop_after is None or ran < stop_after):
                logs = self.step()
                ran += 1
                if not math.isfinite(logs["total"]):
                    raise RuntimeError(f"fit: the loss became {logs['total']} at iteration {self.iteration}")
                bar.update(self.iteration, logs["total"])
                last = self.iteration == cfg.iterations
                if cfg.checkpoint_every and (self.iteration % cfg.checkpoint_every == 0 or last):
                    self.save_checkpoint()
                    self.write_history()
                if (cfg.image_every and self.iteration % cfg.image_every == 0) or last:
                    self.write_validation_image()
            bar.update(self.iteration, self.history[-1]["total"] if self.history else float("nan"), force=True)
            bar.close()
            self.timings["fit_s"] = time.perf_counter() - t0
            self.timings["iterations_this_call"] = ran
            if self.iteration >= cfg.iterations:
                self.save_final()
        return self.history

    def save_final(self) -> None:
        from .fileio import atomic_path

        with atomic_path(self.out / "model.pt") as tmp:
            torch.save(self.state_dict(), tmp)
        self.write_history()


def write_loss_curve(path, history: list[dict]) -> None:
    """A PNG of every loss term per iteration (log scale, light smoothing)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .fileio import atomic_path

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    if history:
        keys = [k for k in history[0] if k != "iteration"]
        its = np.array([h["iteration"] for h in history])
        for k in keys:
            y = np.array([abs(h.get(k, np.nan)) for h in history], dtype=np.float64)
            if not np.any(y > 0):
                continue
            w = max(1, len(y) // 50)
            ys = np.convolve(np.nan_to_num(y), np.ones(w) / w, mode="same") if w > 1 else y
            ax.plot(its, np.maximum(ys, 1e-12), label=k, lw=2.0 if k == "total" else 1.0)
        ax.set_yscale("log")
        ax.legend(fontsize=7, ncol=2)
    ax.set_xlabel("iteration")
    ax.set_ylabel("weighted loss")
    ax.set_title("avatar fit")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


# ------------------------------------------------------------------------------------------
# reading a run back


def load_run(run, *, device: str = "cpu", checkpoint=None):
    """(avatar in eval mode, FrameData, run info dict) of a finished (or checkpointed) run folder."""
    run = pathlib.Path(run)
    if not run.is_dir():
        raise UserError(f"RUN: {run} is not a folder")
    info_path = run / "fit_config.json"
    if not info_path.exists():
        raise UserError(f"RUN: {run} has no fit_config.json (not a fit run folder)")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{info_path}: not valid JSON ({exc})") from None
    if info.get("format") != "warpavatar.fit_run":
        raise UserError(f"{info_path}: format: expected 'warpavatar.fit_run'")
    ckpt = pathlib.Path(checkpoint) if checkpoint else (run / "model.pt" if (run / "model.pt").exists() else latest_checkpoint(run))
    if ckpt is None or not ckpt.exists():
        raise UserError(f"RUN: {run} has no model.pt or checkpoint (did the fit run?)")
    data = FrameData.load(run / "frames.npz")
    config = FitConfig.from_dict(info["fit"])
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError("--device: cuda requested but no CUDA device is available")
    config = dataclasses.replace(config, device=device)
    if "contact_gate" not in info["fit"]:  # a run from before the contact gate: every frame deforms
        config = dataclasses.replace(config, contact_gate=None)
    if "prior_kind" not in info["fit"]:  # a run from before the prior choice
        old = "localized" if "prior_radius" in info["fit"] else "global"  # ... or before the localised prior
        config = dataclasses.replace(config, prior_kind=old, prior_radius=config.prior_radius if old == "localized" else None)
    saved = info.get("avatar")
    if isinstance(saved, dict):
        # the AvatarConfig the run was trained with, not the preset's current sizes
        from .avatar.config import AvatarConfig

        known = {f.name for f in dataclasses.fields(AvatarConfig)} - {"latent_count"}
        fields = {k: (tuple(v) if isinstance(v, list) else v) for k, v in saved.items() if k in known}
        config = dataclasses.replace(config, avatar_overrides=fields)
    head = build_models(data.hand_side)[0]
    avatar = build_avatar(config, data.frame_count, head, data.hand_faces, data.hand_canonical, data=data)
    state = torch.load(ckpt, map_location=device, weights_only=False)
    avatar.load_state_dict(state["model"])
    avatar.eval()
    info["checkpoint"] = str(ckpt)
    info["iteration"] = int(state["iteration"])
    return avatar, data, info
