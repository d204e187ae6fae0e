"""The per-frame inputs of a fit (:class:`FrameData`): which parameters (tracked, estimated or
ground truth) pose the head and hand models in each frame, and the contact geometry derived
from them (contact gate, contact centre, hand in the head's frame, canonical template).

The tracker's scale is about the root joint (``v = s (v_lbs − J_0) + J_0 + t``); the avatar's
head model scales about the origin, so the translation handed to the avatar is
``t + (1 − s) J_0``."""

from __future__ import annotations

import json
import pathlib
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import UserError
from .fit_config import CONTACT_GAP, PARAM_SOURCES

__all__ = ["FrameData", "resolve_params", "build_models", "frame_data_from_params", "contact_site_mask", "hand_in_head_frame", "contact_gate", "contact_centre", "canonical_template"]


@dataclass
class FrameData:
    """Everything per frame the avatar needs, as host tensors (T frames, H x W images).

    pose [T, 15] rad, expression [T, E], shape [T, S], translation [T, 3] m and scale [T] in the
    head model's convention (scale about the origin, then translation); hand_vertices [T, Vh, 3]
    world m (or None), hand_faces [Fh, 3], hand_canonical [Vh, 3] (the hand model's rest mesh);
    cameras: T PinholeCameras; images [T, H, W, 3] float in [0, 1]; face_masks / hand_masks
    [T, H, W] bool (or None when loaded from a run without images); names: T frame stems;
    depth [T, H, W] float32 (0: unknown) the map L_depth compares with, or None (taken from the
    sequence for each fit, not kept in frames.npz); depth_shift [T] m: how far sensor depth moved
    each frame's head and hand along the rays (:func:`placed_by_sensor_depth`), or None;
    models: the sequence's ``meta["parametric_models"]`` record (None: the procedural models),
    which :func:`build_models` turns back into the head and hand.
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
    depth: torch.Tensor | None = None
    depth_shift: torch.Tensor | None = None
    models: dict | None = None

    @property
    def frame_count(self) -> int:
        return int(self.pose.shape[0])

    def batch(self, indices, device, *, images: bool = True, cameras=None):
        """A FrameBatch of the frames ``indices`` on ``device`` (images and masks when asked)."""
        from .deformer import FrameBatch

        idx = torch.as_tensor(indices, dtype=torch.long).reshape(-1)
        cams = cameras if cameras is not None else [self.cameras[int(i)] for i in idx]
        kw = {}
        if images and self.images is not None:
            kw["image"] = self.images[idx].to(device)
            kw["face_mask"] = self.face_masks[idx].to(device)
            kw["hand_mask"] = None if self.hand_masks is None else self.hand_masks[idx].to(device)
            kw["depth"] = None if self.depth is None else self.depth[idx].to(device)
        return FrameBatch(
            frame_index=idx.to(device), cameras=[c.to(device=device) for c in cams], pose=self.pose[idx].to(device),
            expression=self.expression[idx].to(device), shape=self.shape[idx].to(device),
            translation=self.translation[idx].to(device), scale=self.scale[idx].to(device),
            hand_vertices=None if self.hand_vertices is None else self.hand_vertices[idx].to(device), **kw,
        )  # fmt: skip

    def save(self, path) -> None:
        """frames.npz (arrays) with the cameras as JSON inside."""
        from ..fileio import atomic_path

        arrays = {k: getattr(self, k).numpy() for k in ("pose", "expression", "shape", "translation", "scale")}
        if self.hand_vertices is not None:
            arrays.update(hand_vertices=self.hand_vertices.numpy(), hand_faces=self.hand_faces.numpy(),
                          hand_canonical=self.hand_canonical.numpy())
        arrays["meta_json"] = np.array(json.dumps({"cameras": [c.to_dict() for c in self.cameras], "names": list(self.names),
                                                   "hand_side": self.hand_side, "models": self.models}))
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)

    @classmethod
    def load(cls, path) -> "FrameData":
        from ..camera import PinholeCamera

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
            hand_side=meta.get("hand_side", "right"), models=meta.get("models"),
        )  # fmt: skip


def resolve_params(sequence, source: str, tracked=None) -> dict:
    """The per-frame parameter dict (tracking layout, scales about the root) of ``source``.

    source: "tracked" (``tracked``: a tracked_params.json or a folder holding one), "estimate"
    (the sequence's initial estimates) or "ground_truth" (synthetic data only; an upper bound).
    """
    if source == "tracked":
        from ..tracking.outputs import load_tracked_params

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
        from ..tracking.tracker import initial_params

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


def build_models(hand_side: str = "right", models: dict | None = None):
    """The head and hand the parameters belong to: those of a sequence's ``meta["parametric_models"]``
    record (:func:`~warpavatar.models.loading.load_models`), the procedural ones without it."""
    from ..models.loading import load_models

    return load_models(models, hand_side=hand_side)


def select_frames(frames, names: list, *, option: str = "--frames") -> list[int]:
    """Indices (ascending, unique) of ``frames`` given as indices (negative from the end) or
    frame names; None or empty: every frame. ``option`` names the flag in the one-line error."""
    if frames is None or len(frames) == 0:
        return list(range(len(names)))
    out = []
    for f in frames:
        s = str(f)
        if s in names:
            out.append(names.index(s))
        elif s.lstrip("-").isdigit() and -len(names) <= int(s) < len(names):
            out.append(int(s) % len(names))
        else:
            raise UserError(f"{option}: unknown frame {s!r} (indices 0..{len(names) - 1} or names like {names[0]!r})")
    return sorted(set(out))


def _posed_template(head, hand, sequence, params: dict):
    """(posed head vertices [T, V, 3], their ray-cast RenderResult through the sequence's cameras)
    of the head model at ``params``, alone."""
    from ..ops.raycast import render
    from ..tracking.tracker import pose_models

    with torch.no_grad():
        face, _ = pose_models(head, hand, params, skinning="torch")
        return face["vertices"], render([(face["vertices"].float(), head.faces)], list(sequence.cameras))


def placed_by_sensor_depth(head, hand, sequence, params: dict, depth: torch.Tensor, *, min_pixels: int = 10,
                           passes: int = 3) -> tuple[dict, np.ndarray]:
    """``params`` with the head and the hand of each frame moved together along the viewing ray
    of the head's centre so that the posed head model's depth matches the metric ``depth`` maps
    [T, H, W] on the face-mask pixels (the median of their difference), and the move of each frame
    [T] (m, + away from the camera; 0 where fewer than ``min_pixels`` pixels have both).

    Why: tracking places the head from 2-D evidence, and its depth along the rays is off by
    centimetres (8-16 mm on the demo); L_depth then moves the learned face to the measured depth
    but not the tracked hand, which, left where tracking put it relative to the old head, cuts
    into the moved face (measured on the demo: aligned contact CD 1.18 -> 2.33 mm). Moving both
    keeps the tracked hand-face relation, which is what tracking measures well. The pixels the
    head covers change as it moves, so the move is measured again up to ``passes`` times."""
    masks = torch.from_numpy(np.asarray(sequence.face_masks, dtype=bool))
    out = {part: {k: np.array(v, dtype=np.float64, copy=True) if np.ndim(v) else v for k, v in params[part].items()} for part in ("face", "hand")}
    shift = np.zeros(sequence.frame_count)
    for _ in range(int(passes)):
        face_vertices, rendered = _posed_template(head, hand, sequence, out)
        for t, cam in enumerate(sequence.cameras):
            both = masks[t] & rendered.mask[t] & (depth[t] > 0)
            if int(both.sum()) < min_pixels:
                continue
            dz = float((depth[t][both] - rendered.depth[t][both]).median())
            R, tc = cam.R.double().numpy(), cam.t.double().numpy()
            ray = R @ face_vertices[t].double().mean(0).numpy() + tc  # the head's centre in the camera frame
            move = R.T @ (dz * ray / ray[2])  # world displacement whose camera z is dz, along that ray
            out["face"]["translation"][t] += move
            out["hand"]["translation"][t] += move
            shift[t] += dz
    return out, shift


def calibrated_depth_estimate(head, hand, sequence, params: dict, estimate: torch.Tensor) -> torch.Tensor:
    """A monocular depth estimate [T, H, W] (affine in depth, any scale and shift) made metric per
    frame: (a_t, b_t) fitted once, by least squares over the face-mask pixels, so that
    a_t·e + b_t matches the z-depth of the head model posed at the fit's parameters
    (:func:`warpavatar.tracking.tracker.calibrate_depth_estimate`, as tracking calibrates it).
    Pixels outside the face mask and frames with fewer than 10 usable pixels get 0 (no depth).

    Why once, against the posed template, and not per step against the avatar's own render: a
    fit of the estimate to the current surface follows that surface (a surface that does not yet
    correlate with the estimate is pulled flat: the demo's face CD went to 25 mm), and the
    inverse fit amplifies (its slope tends to 0); the template correlates with the true depth
    from the start. What the estimate cannot give, the absolute depth, stays the tracker's."""
    from types import SimpleNamespace

    from ..tracking.tracker import calibrate_depth_estimate

    _, rendered = _posed_template(head, hand, sequence, params)
    masks = torch.from_numpy(np.asarray(sequence.face_masks, dtype=bool))
    out = torch.zeros_like(estimate)
    for t in range(estimate.shape[0]):
        usable = masks[t] & (estimate[t] > 0)
        one_frame = SimpleNamespace(depth=rendered.depth[t : t + 1], mask=rendered.mask[t : t + 1])
        ab = calibrate_depth_estimate(one_frame, estimate[t : t + 1], usable[None])
        if ab is not None:
            out[t] = torch.where(usable, ab[0, 0] * estimate[t] + ab[0, 1], torch.zeros_like(estimate[t]))
    return out


def frame_data_from_params(sequence, params: dict, head, hand, *, depth: str = "none") -> FrameData:
    """Convert a params dict (scales about the root joint) into the avatar's per-frame inputs.
    ``depth``: which of the sequence's depth maps L_depth reads: "sensor" (``depth/``, metric),
    "estimate" (``depth_estimate/``) or "none"."""
    from ..tracking.tracker import pose_models

    maps, depth_shift = None, None
    if depth != "none":
        source = {"sensor": sequence.depth, "estimate": sequence.depth_estimate}.get(depth, "unknown")
        if isinstance(source, str):
            raise UserError(f"--depth: expected sensor, estimate or none, got {depth!r}")
        if source is None:
            folder = "depth/" if depth == "sensor" else "depth_estimate/"
            raise UserError(f"--depth {depth}: the sequence has no {folder} maps (sequence.json files.{folder[:-1]})")
        maps = torch.from_numpy(np.nan_to_num(np.asarray(source, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0))
        if depth == "estimate":
            maps = calibrated_depth_estimate(head, hand, sequence, params, maps)
        else:
            params, depth_shift = placed_by_sensor_depth(head, hand, sequence, params, maps)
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
    from ..models.loading import MODELS_META_KEY
    from ..tracking.tracker import hand_side_of

    return FrameData(
        pose=torch.as_tensor(np.asarray(f["pose"]), dtype=torch.float32),
        expression=torch.as_tensor(np.asarray(f["expression"]), dtype=torch.float32),
        shape=shape_t, translation=translation.contiguous(), scale=torch.full((T,), s, dtype=torch.float32),
        hand_vertices=hand_v, hand_faces=hand.faces.long().clone(), hand_canonical=hand_rest,
        cameras=list(sequence.cameras), names=list(sequence.frame_names), hand_side=hand_side_of(sequence),
        models=sequence.meta.get(MODELS_META_KEY), images=imgs, face_masks=torch.from_numpy(np.asarray(sequence.face_masks, dtype=bool)),
        hand_masks=None if sequence.hand_masks is None else torch.from_numpy(np.asarray(sequence.hand_masks, dtype=bool)),
        depth=maps, depth_shift=None if depth_shift is None else torch.as_tensor(depth_shift, dtype=torch.float32),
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
    posed head model (:func:`warpavatar.prior.chart.contact_points`, one query for all frames)."""
    from ..prior.chart import contact_points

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

    Per frame, :func:`warpavatar.prior.chart.contact_points` of the tracked hand on the posed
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


def canonical_template(head, data: "FrameData", device) -> torch.Tensor:
    """[V, 3] m: the head model's template plus the shape blend of the fit's (first frame's) shape:
    the canonical head the warm starts fit to."""
    with torch.no_grad():
        shape = data.shape[0, : head.shape_count].to(device).float()
        return (head.v_template.to(device).float() + torch.einsum("vkc,c->vk", head.shapedirs[:, :, : shape.shape[0]].to(device).float(), shape))
