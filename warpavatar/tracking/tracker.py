"""Hand-face joint tracking: refine per-frame face and hand parameters of a whole sequence at once.

:class:`HandFaceTracker` starts from a sequence's INITIAL estimates (DECA / HaMeR-like fits) and
optimises, batched over all frames with torch Adam:

* face: global rotation [T, 3], translation [T, 3] (m), one scale per sequence (about the root
  joint), optionally expression [T, E] and jaw pose [T, 3];
* hand: global rotation [T, 3], translation [T, 3] (m), articulation [T, 45] (projected onto the
  joint limits after every step), one scale per sequence (about the wrist).

Shapes are kept at their estimates. Losses (see ``docs/tracking.md`` for the formulas and units):

1. landmarks: squared 2D distance between projected model landmarks (68 face, 21 hand) and the
   detected ones, in pixels of a 256-px reference image, over detected points only;
2. depth order: ``max(0, −sign(p_h − p_f)(p̂_h − p̂_f))`` on hand/face pixel pairs sampled within a
   band around the mask boundary; p the monocular estimate, p̂ the ray-cast depth of the hand mesh
   alone / face mesh alone (so an occluded mesh still has a depth); pairs where a render misses
   its mesh are dropped;
3. contact: mean squared distance of fingertip vertices to their K nearest face vertices in the
   contact-prone regions, only for (frame, fingertip) pairs the image evidence gates on
   (:func:`contact_evidence`);
4. interpenetration: Σ_v relu(−sdf_face(v))² over hand vertices (mean over frames), sdf by the
   Warp mesh-SDF op;
5. smoothness: mean squared second differences over frames of the rotations, translations and
   articulation;
6. a weak prior keeping the log-scales near 0;
7. depth fit (an extension, not in the paper): the hand-alone render depth at the hand-mask pixels
   against the monocular depth, calibrated per frame to the tracked face by an affine
   least-squares fit on the face pixels (:func:`calibrate_depth_estimate`), Huber.

The hand translation is optimised as the root's image-plane direction and camera depth
(``hand_translation="ray"``), so the landmarks pin the image position and the other terms move
the hand along its viewing ray.

Stage 1 runs landmarks + smoothness; stage 2 everything that the config switches on.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import UserError
from ..interop import terms_to_floats
from ..progress import ProgressBar

__all__ = ["TrackingConfig", "TrackingResult", "HandFaceTracker", "PRESETS", "config_preset", "pose_models", "contact_evidence", "calibrate_depth_estimate", "landmark_loss", "smoothness_loss", "penetration_loss", "evaluate_tracking", "evaluate_params", "initial_params", "hand_side_of", "ABLATION"]

TIP_LANDMARKS = (4, 8, 12, 16, 20)  # OpenPose fingertips: thumb, index, middle, ring, pinky


@dataclass
class TrackingConfig:
    """Weights and optimiser settings of :class:`HandFaceTracker` (defaults: the full method).

    Loss weights follow the released HandHeadAvatar config (landmark 1, smoothness 100, contact
    500, depth ranking 0.1 with 1000 pairs); the depth-order term is ON here (the shipped config
    had it off; preset ``released`` reproduces that).
    """

    landmark_weight: float = 1.0  # 2D landmarks, mean squared pixels of a landmark_reference_px image
    landmark_reference_px: float = 256.0  # landmark residuals are rescaled to an image of this side [px]
    smoothness_weight: float = 100.0  # second differences over frames (m², rad²)
    contact_weight: float = 500.0  # fingertip-to-face squared distance (m²), gated by evidence
    depth_order_weight: float = 0.1  # depth ranking hinge (m)
    interpenetration_weight: float = 1.0e4  # Σ relu(−sdf)² over hand vertices (m²)
    depth_fit_weight: float = 1.0e5  # extension: hand render depth vs the face-calibrated monocular depth, Huber (m²)
    depth_fit_huber: float = 0.01  # Huber transition of the depth-fit term (m)
    # which depth the depth terms read: "estimate" (depth_estimate/, monocular, calibrated to the
    # tracked face) or "sensor" (depth/, metric: no calibration, and the face's own rendered depth
    # is fitted to it too, depth_fit_weight, so that the head's distance along the rays is measured
    # instead of guessed from landmarks; docs/tracking.md)
    depth_source: str = "estimate"
    hand_translation: str = "ray"  # "ray": (image-plane direction, camera depth) of the hand root; "world": a world translation
    scale_prior_weight: float = 10.0  # (log scale)², keeps the unobservable global scales near 1
    depth_pairs: int = 1000  # hand/face pixel pairs per frame for the depth-order term
    depth_band: float = 0.04  # pair band: the face pixel lies within this fraction of the image size of the hand pixel
    depth_margin: float = 0.0  # hinge margin of the depth-order term (m)
    contact_k: int = 4  # face neighbours per fingertip
    contact_regions: tuple = ("cheeks", "chin", "nose", "jaw")  # contact-prone face regions
    contact_window: float = 0.04  # evidence window half-size around a fingertip, fraction of the image size
    contact_depth_threshold: float = 0.02  # |calibrated depth(fingertip) − depth(face around)| below this (m) = touch
    penetration_max_distance: float = 0.05  # SDF search radius (m): farther hand vertices are outside
    hand_face_terms_move_face: bool = False  # False: contact/depth/penetration move only the hand (face is anchored by 68 landmarks)
    optimise_scale: bool = True  # per-sequence face and hand scale
    optimise_expression: bool = False  # per-frame expression coefficients
    optimise_jaw: bool = False  # per-frame jaw axis-angle
    iterations_stage1: int = 100  # landmarks + smoothness
    iterations_stage2: int = 200  # all enabled terms
    lr_rotation: float = 1.0e-2  # Adam step size for axis-angle parameters (rad)
    lr_translation: float = 1.0e-3  # Adam step size for translations (m)
    lr_articulation: float = 1.0e-2  # hand articulation (rad)
    lr_scale: float = 1.0e-3  # log-scales
    lr_expression: float = 1.0e-2  # expression coefficients
    skinning: str = "warp"  # "warp" (Warp LBS op) or "torch" (reference) skinning in the model forward
    seed: int = 0  # pair sampling

    @classmethod
    def from_dict(cls, data: dict) -> "TrackingConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise UserError(f"tracking config: unknown field(s) {unknown}")
        data = dict(data)
        if "contact_regions" in data:
            data["contact_regions"] = tuple(data["contact_regions"])
        return cls(**data)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["contact_regions"] = list(self.contact_regions)
        return d


# the ablation ladder (each adds one term) plus the shipped configuration
PRESETS = {
    "landmarks": dict(smoothness_weight=0.0, contact_weight=0.0, depth_order_weight=0.0, interpenetration_weight=0.0),
    "smooth": dict(contact_weight=0.0, depth_order_weight=0.0, interpenetration_weight=0.0),
    "contact": dict(depth_order_weight=0.0, interpenetration_weight=0.0),
    "depth": dict(interpenetration_weight=0.0),
    "paper": dict(depth_fit_weight=0.0),
    "full": dict(),
    "released": dict(depth_order_weight=0.0, interpenetration_weight=0.0, depth_fit_weight=0.0),
}
# every preset below "full" also leaves the depth-fit extension off
for _name in ("landmarks", "smooth", "contact", "depth"):
    PRESETS[_name]["depth_fit_weight"] = 0.0
ABLATION = [("landmarks only", "landmarks"), ("+ smoothness", "smooth"), ("+ contact", "contact"), ("+ depth order", "depth"),
            ("+ interpenetration (paper)", "paper"), ("full (+ depth fit)", "full")]


def config_preset(name: str, **overrides) -> TrackingConfig:
    """A :class:`TrackingConfig` of a named preset (see :data:`PRESETS`) with field overrides."""
    if name not in PRESETS:
        raise UserError(f"config preset: unknown {name!r}; known: {', '.join(PRESETS)}")
    values = dict(PRESETS[name])
    values.update(overrides)
    return TrackingConfig(**values)


@dataclass
class TrackingResult:
    """Refined parameters and meshes of T frames.

    params: {"face": {"shape" [S], "expression" [T, E], "pose" [T, 15], "translation" [T, 3] m,
        "scale" float}, "hand": {"shape", "rotation" [T, 3], "pose" [T, 45], "translation" [T, 3],
        "scale", "side"}} (numpy; scale is about the root joint, see docs/tracking.md).
    face_vertices [T, V, 3], hand_vertices [T, Vh, 3]: posed meshes [m] (numpy float32).
    contact_gate [T, 5] bool: fingertips the evidence gated as touching (thumb..pinky).
    history: {loss name: [value per iteration]} (weighted terms and "total").
    """

    params: dict
    face_vertices: np.ndarray
    hand_vertices: np.ndarray
    face_faces: np.ndarray
    hand_faces: np.ndarray
    contact_gate: np.ndarray
    history: dict
    config: TrackingConfig
    timings: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------
# small helpers


def _axis_angle_matrix(aa: torch.Tensor) -> torch.Tensor:
    from ..models.lbs import axis_angle_to_matrix

    return axis_angle_to_matrix(aa)


def initial_params(sequence) -> dict:
    """The sequence's initial estimates as a params dict (scale 1); UserError when missing."""
    est = sequence.estimate
    if not est or "face" not in est or "hand" not in est:
        raise UserError("sequence: tracking needs initial estimates of both face and hand (sequence.json 'estimate')")
    face = {k: np.asarray(v, dtype=np.float64) for k, v in est["face"].items()}
    hand = {k: np.asarray(v, dtype=np.float64) for k, v in est["hand"].items()}
    face["scale"], hand["scale"] = 1.0, 1.0
    return {"face": face, "hand": hand}


def hand_side_of(sequence, default: str = "right") -> str:
    if sequence.ground_truth is not None:
        return sequence.ground_truth.hand_side
    return str(sequence.meta.get("hand_side", default))


def pose_models(head, hand, params: dict, *, skinning: str = "torch", dtype=torch.float32, device="cpu"):
    """Posed meshes of a params dict (numpy or tensors). Returns (face ModelOutput-like dict, hand dict)
    with ``vertices``, ``landmarks``, ``joints``, ``root`` [T, 3] (root joint, world) — scale about
    the root — and ``rotations`` [T, J, 3, 3] (each joint's world rotation)."""

    def t(x):
        return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x, dtype=dtype, device=device)

    f, h = params["face"], params["hand"]
    T = int(np.asarray(f["translation"]).shape[0])
    face = _pose_one(head, shape=t(f["shape"])[None].expand(T, -1), expression=t(f["expression"]), pose=t(f["pose"]),
                     translation=t(f["translation"]), scale=t(f.get("scale", 1.0)), skinning=skinning)
    hpose = torch.cat([t(h["rotation"]), t(h["pose"])], dim=1)
    handout = _pose_one(hand, shape=t(h["shape"])[None].expand(T, -1), expression=None, pose=hpose,
                        translation=t(h["translation"]), scale=t(h.get("scale", 1.0)), skinning=skinning)
    return face, handout


def _pose_one(model, *, shape, expression, pose, translation, scale, skinning):
    """LBS without the model's own scale/translation, then scale about the root joint and translate:
    v = s (v_lbs − J_0) + J_0 + t (identical to the sequence format's convention for s = 1)."""
    n_shape = min(shape.shape[1], model.shape_count)
    kwargs = dict(shape=shape[:, :n_shape], pose=pose, skinning=skinning)
    if expression is not None and model.expression_count:
        kwargs["expression"] = expression[:, : model.expression_count]
    out = model(**kwargs)
    root = out.joints[:, :1]
    s = scale.reshape(-1, 1, 1) if scale.ndim else scale
    tr = translation[:, None]
    verts = s * (out.vertices - root) + root + tr
    lmk = s * (out.landmarks - root) + root + tr
    return {"vertices": verts, "landmarks": lmk, "root": (root + tr)[:, 0], "joints": s * (out.joints - root) + root + tr,
            "rotations": out.transforms[:, :, :3, :3]}


def _project(cameras, points: torch.Tensor) -> torch.Tensor:
    """World points [T, N, 3] → pixels [T, N, 2] with each frame's camera."""
    return torch.stack([cam.to(points.device, points.dtype).project(points[i])[0] for i, cam in enumerate(cameras)])


# ------------------------------------------------------------------------------------------
# loss terms (public so the tests can check them one by one)


def landmark_loss(projected: torch.Tensor, detected: torch.Tensor, image_size: float, *, reference: float = 1.0) -> torch.Tensor:
    """Mean over detected points of |(projected − detected) · reference / image_size|².

    projected [T, L, 2] pixels (differentiable); detected [T, L, 2] pixels with NaN where not
    detected; image_size: max(H, W) [pixels]; reference: the image side [px] the residuals are
    expressed in (1: fractions of the image; 256: pixels of a 256-px image, the tracker's unit).
    0 (attached) when nothing is detected.
    """
    valid = torch.isfinite(detected).all(-1)
    det = torch.where(valid[..., None], detected, torch.zeros_like(detected))
    r2 = ((projected - det) * (reference / image_size)).square().sum(-1)
    n = valid.sum()
    return (r2 * valid.to(r2.dtype)).sum() / n.clamp_min(1).to(r2.dtype)


def smoothness_loss(*series: torch.Tensor) -> torch.Tensor:
    """Σ over the given per-frame series [T, D] of mean_t |x_{t+1} − 2 x_t + x_{t−1}|² (0 for T < 3)."""
    total = series[0].new_zeros(())
    for x in series:
        if x.shape[0] >= 3:
            total = total + (x[2:] - 2.0 * x[1:-1] + x[:-2]).square().sum(-1).mean()
    return total


def penetration_loss(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor, *, meshes=None, max_distance: float = 0.05) -> torch.Tensor:
    """mean over frames of Σ_points relu(−sdf)² [m²]: hand points [T, N, 3] against face meshes [T, V, 3]."""
    from ..ops.mesh_sdf import mesh_sdf

    sdf = mesh_sdf(points, vertices, faces, meshes=meshes, max_distance=max_distance).sdf
    return torch.relu(-sdf).square().sum(-1).mean()


def contact_evidence(sequence, tip_pixels: np.ndarray, face_depth_render: np.ndarray, face_render_mask: np.ndarray, config: TrackingConfig):
    """Which fingertips touch the face according to the image evidence: bool [T, 5].

    A fingertip at pixel q (the detected tip landmark, else the current model's projection)
    touches when, in the square window of half-size ``contact_window·max(H, W)`` around q,
    (a) the hand mask and the face mask both have pixels (the hand silhouette borders the face),
    and (b) the monocular depth estimate, calibrated per frame to metres by a least-squares
    affine fit against the rendered depth of the current face mesh on the face-mask pixels,
    differs between the hand pixels and the face pixels of the window (medians) by less than
    ``contact_depth_threshold``. Without a hand mask or a depth estimate nothing is gated on.

    tip_pixels [T, 5, 2] (u, v); face_depth_render [T, H, W] m (0 where the face render misses);
    face_render_mask [T, H, W] bool.
    """
    T, H, W = sequence.face_masks.shape
    gate = np.zeros((T, 5), dtype=bool)
    if sequence.hand_masks is None or sequence.depth_estimate is None:
        return gate
    r = max(2, int(round(config.contact_window * max(H, W))))
    for t in range(T):
        est = sequence.depth_estimate[t].astype(np.float64)
        sel = sequence.face_masks[t] & face_render_mask[t]
        if sel.sum() < 10:
            continue
        A = np.stack([est[sel], np.ones(int(sel.sum()))], 1)
        coef, *_ = np.linalg.lstsq(A, face_depth_render[t][sel].astype(np.float64), rcond=None)
        metric = coef[0] * est + coef[1]
        for i in range(5):
            u, v = tip_pixels[t, i]
            if not (np.isfinite(u) and np.isfinite(v)):
                continue
            c, rr = int(math.floor(u)), int(math.floor(v))
            r0, r1, c0, c1 = max(0, rr - r), min(H, rr + r + 1), max(0, c - r), min(W, c + r + 1)
            if r0 >= r1 or c0 >= c1:
                continue
            hm = sequence.hand_masks[t, r0:r1, c0:c1]
            fm = sequence.face_masks[t, r0:r1, c0:c1]
            if not hm.any() or not fm.any():
                continue
            win = metric[r0:r1, c0:c1]
            gate[t, i] = abs(float(np.median(win[fm])) - float(np.median(win[hm]))) < config.contact_depth_threshold
    return gate


def calibrate_depth_estimate(face_render, estimate: torch.Tensor, face_pixels: torch.Tensor) -> torch.Tensor | None:
    """Per-frame affine map (a_t, b_t) with a_t·p + b_t ≈ rendered face z-depth [m], least squares
    over the face pixels where the face render hits: [T, 2], or None when a frame has < 10 such pixels.

    face_render: a RenderResult of the face mesh alone (depth [T, H, W] m, mask [T, H, W]);
    estimate [T, H, W] the monocular depth (any affine scale); face_pixels [T, H, W] bool.
    """
    out = []
    for t in range(estimate.shape[0]):
        sel = face_pixels[t] & face_render.mask[t]
        if int(sel.sum()) < 10:
            return None
        p = estimate[t][sel].double()
        z = face_render.depth[t][sel].double()
        A = torch.stack([p, torch.ones_like(p)], 1)
        out.append(torch.linalg.lstsq(A, z[:, None]).solution[:, 0])
    return torch.stack(out).to(estimate.dtype)


# ------------------------------------------------------------------------------------------


class HandFaceTracker:
    """Joint hand-face tracker over all frames of a sequence.

    Args:
        head_model: FLAME-layout head (e.g. ``build_procedural_head()``), with ``regions``.
        hand_model: MANO-layout :class:`~warpavatar.models.procedural_hand.HandModel` with
            ``fingertip_vertices`` and pose limits.
        config: :class:`TrackingConfig` (default: the full method).
        device: torch device of the optimisation ("cpu" or "cuda").
    """

    def __init__(self, head_model, hand_model, config: TrackingConfig | None = None, device="cpu", *, progress: bool = False):
        self.config = config or TrackingConfig()
        self.device = torch.device(device)
        self.head = head_model.to(self.device)
        self.hand = hand_model.to(self.device)
        self.progress = progress
        missing = [r for r in self.config.contact_regions if r not in self.head.regions]
        if missing:
            raise UserError(f"contact_regions: the head model has no region(s) {missing}; known: {sorted(self.head.regions)}")
        self.contact_region = torch.unique(torch.cat([self.head.region(r) for r in self.config.contact_regions]))

    # --------------------------------------------------------------------------------------
    def track(self, sequence) -> TrackingResult:
        """Optimise all frames of ``sequence`` from its initial estimates; see the module docstring."""
        from ..ops.mesh_sdf import MeshSequence
        from ..ops.raycast import BVHCache, render

        cfg, dev = self.config, self.device
        f32 = torch.float32
        init = initial_params(sequence)
        T, H, W = sequence.frame_count, sequence.height, sequence.width
        size = float(max(H, W))
        cameras = [c.to(dev, f32) for c in sequence.cameras]
        t0 = time.perf_counter()

        def tens(x):
            return torch.as_tensor(np.asarray(x), dtype=f32, device=dev)

        fe, he = init["face"], init["hand"]
        face_pose0 = tens(fe["pose"])
        face_shape = tens(fe["shape"])[None].expand(T, -1)
        hand_shape = tens(he["shape"])[None].expand(T, -1)
        var = {
            "face_rot": tens(fe["pose"])[:, :3].clone(),
            "face_trans": tens(fe["translation"]).clone(),
            "face_logscale": torch.zeros((), device=dev),
            "hand_rot": tens(he["rotation"]).clone(),
            "hand_trans": tens(he["translation"]).clone(),
            "hand_art": tens(he["pose"]).clone(),
            "hand_logscale": torch.zeros((), device=dev),
        }
        expr0 = tens(fe["expression"])
        if cfg.optimise_expression:
            var["face_expr"] = expr0.clone()
        if cfg.optimise_jaw:
            var["face_jaw"] = face_pose0[:, 6:9].clone()
        lrs = {"face_rot": cfg.lr_rotation, "face_trans": cfg.lr_translation, "face_logscale": cfg.lr_scale,
               "hand_rot": cfg.lr_rotation, "hand_trans": cfg.lr_translation, "hand_art": cfg.lr_articulation,
               "hand_logscale": cfg.lr_scale, "face_expr": cfg.lr_expression, "face_jaw": cfg.lr_rotation}
        if not cfg.optimise_scale:
            del var["face_logscale"], var["hand_logscale"]
        if cfg.hand_translation not in ("ray", "world"):
            raise UserError(f"hand_translation: expected 'ray' or 'world', got {cfg.hand_translation!r}")
        cam_R = torch.stack([c.R for c in cameras])  # [T, 3, 3] world → camera
        cam_t = torch.stack([c.t for c in cameras])  # [T, 3]
        if cfg.hand_translation == "ray":
            # the hand root as (x/z, y/z) in the camera and its camera depth z: the landmarks pin the
            # image position, while contact / depth terms move the hand along its viewing ray
            with torch.no_grad():
                h0 = _pose_one(self.hand, shape=hand_shape, expression=None, pose=torch.cat([var["hand_rot"], var["hand_art"]], 1),
                               translation=var["hand_trans"], scale=torch.ones((), device=dev), skinning=cfg.skinning)
                hand_rest_root = h0["root"] - var["hand_trans"]  # J_0 (shape only: rotations act about it)
                xc = torch.einsum("tij,tj->ti", cam_R, h0["root"]) + cam_t
            lrs["hand_dir"] = cfg.lr_translation / float(xc[:, 2].mean())
            lrs["hand_depth"] = cfg.lr_translation
            del var["hand_trans"]
            var["hand_dir"] = (xc[:, :2] / xc[:, 2:3]).clone()
            var["hand_depth"] = xc[:, 2].clone()

        def hand_translation():
            if cfg.hand_translation == "world":
                return var["hand_trans"]
            xc = torch.cat([var["hand_dir"], torch.ones_like(var["hand_depth"])[:, None]], 1) * var["hand_depth"][:, None]
            return torch.einsum("tji,tj->ti", cam_R, xc - cam_t) - hand_rest_root
        for v in var.values():
            v.requires_grad_(True)
        lo = self.hand.pose_lower.to(dev, f32)[3:] if self.hand.pose_lower is not None else None
        hi = self.hand.pose_upper.to(dev, f32)[3:] if self.hand.pose_upper is not None else None
        if lo is not None:
            with torch.no_grad():
                var["hand_art"].copy_(torch.maximum(torch.minimum(var["hand_art"], hi), lo))

        det_face = tens(sequence.landmarks_face) if sequence.landmarks_face is not None else None
        det_hand = tens(sequence.landmarks_hand) if sequence.landmarks_hand is not None else None
        face_faces = self.head.faces
        hand_faces = self.hand.faces
        tips = self.hand.fingertip_vertices.to(dev)
        cache = BVHCache(max_entries=4 * T + 4)
        sdf_meshes = None
        gen = torch.Generator(device=dev).manual_seed(int(cfg.seed))
        if cfg.depth_source not in ("estimate", "sensor"):
            raise UserError(f"depth_source: expected 'estimate' or 'sensor', got {cfg.depth_source!r}")
        sensor = cfg.depth_source == "sensor"
        depth_map = sequence.depth if sensor else sequence.depth_estimate
        if sensor and sequence.depth is None:
            raise UserError("--depth sensor: the sequence has no depth/ maps (sequence.json files.depth)")
        have_depth = depth_map is not None and sequence.hand_masks is not None
        if have_depth:
            est_depth = tens(depth_map)
            hand_masks_t = torch.as_tensor(sequence.hand_masks, device=dev)
            face_masks_t = torch.as_tensor(sequence.face_masks, device=dev)
        band = max(1.0, cfg.depth_band * size)

        rigid_face = not (cfg.optimise_expression or cfg.optimise_jaw)
        if rigid_face:
            # only the global rotation / translation / scale of the face move: every skinning
            # transform of FLAME's tree is the root's transform times a local one, and the pose
            # correctives depend on the non-root joints only, so the posed mesh with a zero root
            # rotation is computed once and then moved rigidly about the root joint
            with torch.no_grad():
                local_pose = face_pose0.clone()
                local_pose[:, :3] = 0.0
                local = _pose_one(self.head, shape=face_shape, expression=expr0, pose=local_pose,
                                  translation=torch.zeros(T, 3, device=dev), scale=torch.ones((), device=dev), skinning=cfg.skinning)
                local_root = local["root"][:, None]
                local_v = local["vertices"] - local_root
                local_l = local["landmarks"] - local_root

        def forward():
            fs = var["face_logscale"].exp() if "face_logscale" in var else torch.ones((), device=dev)
            hs = var["hand_logscale"].exp() if "hand_logscale" in var else torch.ones((), device=dev)
            if rigid_face:
                R0 = _axis_angle_matrix(var["face_rot"])
                origin = local_root + var["face_trans"][:, None]
                face = {"vertices": fs * torch.einsum("tij,tvj->tvi", R0, local_v) + origin,
                        "landmarks": fs * torch.einsum("tij,tvj->tvi", R0, local_l) + origin, "root": origin[:, 0]}
            else:
                pose = face_pose0.clone()
                pose = torch.cat([var["face_rot"], pose[:, 3:6], var.get("face_jaw", pose[:, 6:9]), pose[:, 9:]], dim=1)
                face = _pose_one(self.head, shape=face_shape, expression=var.get("face_expr", expr0), pose=pose,
                                 translation=var["face_trans"], scale=fs, skinning=cfg.skinning)
            hpose = torch.cat([var["hand_rot"], var["hand_art"]], dim=1)
            hand = _pose_one(self.hand, shape=hand_shape, expression=None, pose=hpose,
                             translation=hand_translation(), scale=hs, skinning=cfg.skinning)
            return face, hand

        def losses(stage: int, gate_w):
            nonlocal sdf_meshes
            face, hand = forward()
            terms = {}
            lm = face["vertices"].new_zeros(())
            if det_face is not None:
                lm = lm + landmark_loss(_project(cameras, face["landmarks"]), det_face, size, reference=cfg.landmark_reference_px)
            if det_hand is not None:
                lm = lm + landmark_loss(_project(cameras, hand["landmarks"]), det_hand, size, reference=cfg.landmark_reference_px)
            terms["landmark"] = cfg.landmark_weight * lm
            if cfg.smoothness_weight > 0:
                series = [var["face_rot"], var["face_trans"], var["hand_rot"], hand_translation(), var["hand_art"]]
                terms["smoothness"] = cfg.smoothness_weight * smoothness_loss(*series)
            if "face_logscale" in var and cfg.scale_prior_weight > 0:
                terms["scale_prior"] = cfg.scale_prior_weight * (var["face_logscale"].square() + var["hand_logscale"].square())
            if stage == 2:
                fv = face["vertices"] if cfg.hand_face_terms_move_face else face["vertices"].detach()
                hv = hand["vertices"]
                if cfg.contact_weight > 0 and gate_w is not None and bool(gate_w.any()):
                    from ..ops.contact import fingertip_contact_loss

                    terms["contact"] = cfg.contact_weight * fingertip_contact_loss(
                        hv[:, tips], fv, region=self.contact_region.to(dev), k=cfg.contact_k, weights=gate_w)
                if cfg.depth_order_weight > 0 and have_depth and cfg.depth_pairs > 0:
                    from ..ops.depth_order import depth_order_loss, sample_depth_pairs

                    hp, fp = sample_depth_pairs(hand_masks_t, face_masks_t, cfg.depth_pairs, band=band, generator=gen)
                    if hp.shape[0]:
                        rf = render([(fv, face_faces)], cameras, cache=cache)
                        rh = render([(hv, hand_faces)], cameras, cache=cache)
                        ph = rh.depth[hp[:, 0], hp[:, 1], hp[:, 2]]
                        pf = rf.depth[fp[:, 0], fp[:, 1], fp[:, 2]]
                        ok = rh.mask[hp[:, 0], hp[:, 1], hp[:, 2]] & rf.mask[fp[:, 0], fp[:, 1], fp[:, 2]]
                        terms["depth_order"] = cfg.depth_order_weight * depth_order_loss(
                            ph, pf, est_depth[hp[:, 0], hp[:, 1], hp[:, 2]], est_depth[fp[:, 0], fp[:, 1], fp[:, 2]],
                            margin=cfg.depth_margin, valid=ok)
                if cfg.depth_fit_weight > 0 and have_depth and calib is not None:
                    rh = render([(hv, hand_faces)], cameras, cache=cache)
                    sel = hand_masks_t & rh.mask
                    if bool(sel.any()):
                        target = calib[:, 0, None, None] * est_depth + calib[:, 1, None, None]
                        terms["depth_fit"] = cfg.depth_fit_weight * torch.nn.functional.huber_loss(
                            rh.depth[sel], target[sel], delta=cfg.depth_fit_huber)
                if cfg.depth_fit_weight > 0 and have_depth and sensor:
                    # metric depth also places the face (its own vertices, not the detached copy)
                    rf_own = render([(face["vertices"], face_faces)], cameras, cache=cache)
                    sel = face_masks_t & ~hand_masks_t & rf_own.mask & (est_depth > 0)
                    if bool(sel.any()):
                        terms["depth_fit_face"] = cfg.depth_fit_weight * torch.nn.functional.huber_loss(
                            rf_own.depth[sel], est_depth[sel], delta=cfg.depth_fit_huber)
                if cfg.interpenetration_weight > 0:
                    if sdf_meshes is None:
                        sdf_meshes = MeshSequence(fv.detach(), face_faces)
                    terms["interpenetration"] = cfg.interpenetration_weight * penetration_loss(
                        hv, fv, face_faces, meshes=sdf_meshes, max_distance=cfg.penetration_max_distance)
            terms["total"] = sum(v for k, v in terms.items())
            return terms, face, hand

        history: dict[str, list] = {}
        n1, n2 = int(cfg.iterations_stage1), int(cfg.iterations_stage2)
        bar = ProgressBar(n1 + n2, label="track") if self.progress else None
        gate = np.zeros((T, 5), dtype=bool)
        gate_w = None
        calib = None
        it = 0
        for stage, n in ((1, n1), (2, n2)):
            if n <= 0:
                continue
            if stage == 2:
                gate = self._gate(sequence, forward, cameras, cache, tips)
                gate_w = torch.as_tensor(gate, dtype=f32, device=dev)
                if cfg.depth_fit_weight > 0 and have_depth and sensor:
                    calib = torch.tensor([[1.0, 0.0]], dtype=est_depth.dtype, device=dev).expand(T, 2)  # metric already
                elif cfg.depth_fit_weight > 0 and have_depth:
                    with torch.no_grad():
                        calib = calibrate_depth_estimate(render([(forward()[0]["vertices"], face_faces)], cameras, cache=cache),
                                                         est_depth, face_masks_t & ~hand_masks_t)
            opt = torch.optim.Adam([{"params": [v], "lr": lrs[k]} for k, v in var.items()])
            for _ in range(n):
                opt.zero_grad(set_to_none=True)
                terms, _, _ = losses(stage, gate_w)
                terms["total"].backward()
                opt.step()
                if lo is not None:
                    with torch.no_grad():
                        var["hand_art"].copy_(torch.maximum(torch.minimum(var["hand_art"], hi), lo))
                # in a fixed order (a set's order changes with PYTHONHASHSEED): the key order reaches
                # tracked_params.json, whose hash a later fit's resume compares
                values = terms_to_floats(terms)  # one transfer, not a host sync per term
                for k in list(history) + [k for k in terms if k not in history]:
                    history.setdefault(k, [float("nan")] * it)
                    history[k].append(values.get(k, float("nan")))
                it += 1
                if bar:
                    bar.update(it, values["total"], text=f"stage {stage}")
        if bar:
            bar.close()

        with torch.no_grad():
            face, hand = forward()
            fs = float(var["face_logscale"].exp()) if "face_logscale" in var else 1.0
            hs = float(var["hand_logscale"].exp()) if "hand_logscale" in var else 1.0
            pose = face_pose0.clone()
            pose[:, :3] = var["face_rot"]
            if "face_jaw" in var:
                pose[:, 6:9] = var["face_jaw"]
            params = {
                "face": {"shape": fe["shape"].copy(), "expression": var.get("face_expr", expr0).detach().double().cpu().numpy(),
                         "pose": pose.double().cpu().numpy(), "translation": var["face_trans"].detach().double().cpu().numpy(), "scale": fs},
                "hand": {"shape": he["shape"].copy(), "rotation": var["hand_rot"].detach().double().cpu().numpy(),
                         "pose": var["hand_art"].detach().double().cpu().numpy(), "translation": hand_translation().detach().double().cpu().numpy(),
                         "scale": hs, "side": getattr(self.hand, "side", "right")},
            }
        return TrackingResult(
            params=params,
            face_vertices=face["vertices"].detach().float().cpu().numpy(),
            hand_vertices=hand["vertices"].detach().float().cpu().numpy(),
            face_faces=face_faces.cpu().numpy(),
            hand_faces=hand_faces.cpu().numpy(),
            contact_gate=gate,
            history=history,
            config=cfg,
            timings={"track_s": time.perf_counter() - t0, "iterations": it},
        )

    def _gate(self, sequence, forward, cameras, cache, tips) -> np.ndarray:
        from ..ops.raycast import render

        if self.config.contact_weight <= 0:
            return np.zeros((sequence.frame_count, 5), dtype=bool)
        with torch.no_grad():
            face, hand = forward()
            rf = render([(face["vertices"], self.head.faces)], cameras, cache=cache)
            tip_px = _project(cameras, hand["vertices"][:, tips]).cpu().numpy()
        if sequence.landmarks_hand is not None:
            det = sequence.landmarks_hand[:, list(TIP_LANDMARKS)]
            tip_px = np.where(np.isfinite(det), det, tip_px)
        return contact_evidence(sequence, tip_px, rf.depth.cpu().numpy(), rf.mask.cpu().numpy(), self.config)


# ------------------------------------------------------------------------------------------
# evaluation


def _head_frame_position(face: dict, face_params: dict, points: torch.Tensor) -> torch.Tensor:
    """Points [T, N, 3] (world) in the head's canonical frame: R_0ᵀ (x − root) / s."""
    R0 = _axis_angle_matrix(torch.as_tensor(np.asarray(face_params["pose"])[:, :3], dtype=points.dtype))
    s = float(face_params.get("scale", 1.0))
    return torch.einsum("tji,tnj->tni", R0, points - face["root"][:, None]) / s


def evaluate_params(params: dict, sequence, head, hand, *, contact_mm: float = 3.0) -> dict:
    """Metrics of a params dict against the sequence's ground truth (see :func:`evaluate_tracking`)."""
    from ..ops.contact import interpenetration
    from ..ops.mesh_sdf import mesh_sdf

    gt = sequence.ground_truth
    if gt is None:
        raise UserError("sequence: evaluation needs ground truth (a synthetic sequence)")
    head, hand = head.cpu(), hand.cpu()
    T = sequence.frame_count
    gt_params = {"face": dict(gt.face), "hand": dict(gt.hand)}
    with torch.no_grad():
        face, handout = pose_models(head, hand, params)
        gface, ghand = pose_models(head, hand, gt_params)
        rel = _head_frame_position(face, params["face"], handout["root"][:, None])[:, 0]
        grel = _head_frame_position(gface, gt_params["face"], ghand["root"][:, None])[:, 0]
        rel_err = (rel - grel).norm(dim=-1).double().numpy() * 1000.0
        tips = hand.fingertip_vertices
        fv = face["vertices"]
        ff = head.faces
        d_tr = mesh_sdf(handout["vertices"][:, tips].contiguous(), fv, ff).sdf.double().numpy()
        gfv = torch.as_tensor(gt.face_vertices, dtype=torch.float32)
        gff = torch.as_tensor(gt.face_faces, dtype=torch.long)
        ghv = torch.as_tensor(gt.hand_vertices, dtype=torch.float32)
        d_gt = mesh_sdf(ghv[:, tips].contiguous(), gfv, gff).sdf.double().numpy()
    tip_err = np.abs(d_tr - d_gt).mean(1) * 1000.0
    pen = np.array([interpenetration(handout["vertices"][t], hand.faces, fv[t], ff, volume_samples=0).max_depth_mm for t in range(T)])
    pred = d_tr < contact_mm / 1000.0
    true = d_gt < contact_mm / 1000.0
    tp = (pred & true).sum(1)
    prec = np.where(pred.sum(1) > 0, tp / np.maximum(pred.sum(1), 1), np.nan)
    rec = np.where(true.sum(1) > 0, tp / np.maximum(true.sum(1), 1), np.nan)
    pf = _project([c.to("cpu", torch.float64) for c in sequence.cameras], face["landmarks"].double()).numpy()
    ph = _project([c.to("cpu", torch.float64) for c in sequence.cameras], handout["landmarks"].double()).numpy()
    lm_err = np.concatenate([np.linalg.norm(pf - gt.landmarks_face_2d, axis=-1), np.linalg.norm(ph - gt.landmarks_hand_2d, axis=-1)], 1).mean(1)
    total_pred, total_true, total_tp = int(pred.sum()), int(true.sum()), int(tp.sum())
    return {
        "frames": T,
        "relative_translation_mm": rel_err.tolist(),
        "fingertip_distance_error_mm": tip_err.tolist(),
        "max_penetration_mm": pen.tolist(),
        "contact_precision": [None if math.isnan(x) else float(x) for x in prec],
        "contact_recall": [None if math.isnan(x) else float(x) for x in rec],
        "landmark_px": lm_err.tolist(),
        "summary": {
            "median_relative_translation_mm": float(np.median(rel_err)),
            "median_fingertip_distance_error_mm": float(np.median(tip_err)),
            "median_max_penetration_mm": float(np.median(pen)),
            "contact_precision": total_tp / total_pred if total_pred else None,
            "contact_recall": total_tp / total_true if total_true else None,
            "contact_counts": {"predicted": total_pred, "true": total_true, "both": total_tp},
            "mean_landmark_px": float(lm_err.mean()),
        },
    }


def evaluate_tracking(result: TrackingResult, sequence, head=None, hand=None, *, contact_mm: float = 3.0) -> dict:
    """Tracking quality against a synthetic sequence's ground truth.

    Per frame: ``relative_translation_mm`` (hand root joint in the head's canonical frame, tracked
    vs ground truth), ``fingertip_distance_error_mm`` (mean over the 5 tips of |signed distance to
    the tracked face − signed distance to the ground-truth face|), ``max_penetration_mm`` (deepest
    tracked hand vertex inside the tracked face, winding-number test), ``contact_precision`` /
    ``contact_recall`` (a tip is in contact when its signed distance is < ``contact_mm``; None
    where undefined), ``landmark_px`` (mean 2D error of the 89 projected landmarks against the
    exact ground-truth projections). ``summary`` holds medians and pooled P/R; ``initial`` the same
    metrics for the initial estimate.
    """
    from ..models.procedural_hand import build_procedural_hand
    from ..models.procedural_head import build_procedural_head

    head = head if head is not None else build_procedural_head()
    hand = hand if hand is not None else build_procedural_hand(side=result.params["hand"].get("side", "right"))
    out = evaluate_params(result.params, sequence, head, hand, contact_mm=contact_mm)
    out["initial"] = evaluate_params(initial_params(sequence), sequence, head, hand, contact_mm=contact_mm)["summary"]
    return out
