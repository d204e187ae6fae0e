"""Fitting a head avatar to a sequence: the :class:`Trainer` (warm starts, training loop,
checkpoints, validation renders) and reading a finished run back (:func:`load_run`).

A run folder (``RUN``) holds everything later steps need, so export and evaluation read the
run alone (plus the ground-truth sequence for evaluation)::

    RUN/fit_config.json        FitConfig, the AvatarConfig used, sequence path, parameter source, head / hand models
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
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import sys
import time
import uuid

import numpy as np
import torch

from ..errors import UserError
from ..data.sequence import sequence_fingerprint
from ..fileio import read_json, remove_stale_temporaries
from ..interop import MATMUL_PRECISIONS, cpu_threads, matmul_precision, terms_to_floats
from ..progress import ProgressBar
from ..viz import plot_loss_curve
from .fit_config import FitConfig
from .frames import FrameData, build_models, canonical_template, contact_gate
from .prior_choice import fit_prior
from ..fileio import file_sha256
from .provenance import check_model_belongs, check_resume
from .render import normal_image, render_frame
from .warm_start import warm_start_blendshapes, warm_start_geometry

__all__ = ["build_avatar", "make_optimizers", "latest_checkpoint", "read_checkpoint", "CHECKPOINT_FORMAT", "Trainer", "load_run"]


CHECKPOINT_FORMAT = "warpavatar.fit_checkpoint"


def _numpy_rng_to_plain(state: tuple) -> dict:
    """numpy's legacy RNG state as plain data (its key as a tensor), which torch's
    ``weights_only`` loader accepts, unlike a numpy array."""
    name, key, pos, has_gauss, cached = state
    return {"bit_generator": str(name), "key": torch.from_numpy(np.asarray(key, dtype=np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def _numpy_rng_from_plain(state: dict) -> tuple:
    return (state["bit_generator"], state["key"].cpu().numpy().astype(np.uint32), state["pos"], state["has_gauss"],
            state["cached_gaussian"])


def read_checkpoint(path, *, device="cpu") -> dict:
    """A fit checkpoint (``ckpt_NNNNNN.pt`` or ``model.pt``) read with torch's ``weights_only``
    loader: tensors and plain containers only, so a planted file cannot run code. Raises a
    one-line :class:`UserError` naming the file when it is unreadable, truncated, of another
    format, or from a version that stored numpy objects."""
    path = pathlib.Path(path)
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise UserError(f"{path}: missing") from None
    except Exception as exc:  # truncated zip, foreign pickle, forbidden global: all the file's fault
        reason = " ".join(str(exc).split())[:160]
        raise UserError(f"{path}: not a readable warpavatar checkpoint ({type(exc).__name__}: {reason})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise UserError(f"{path}: not a warpavatar fit checkpoint (format: expected {CHECKPOINT_FORMAT!r})")
    return state


def build_avatar(config: FitConfig, frame_count: int, head, hand_faces, hand_canonical, *, data: "FrameData | None" = None):
    """The HeadAvatar of a fit (seeded; prior / contact network per the ablation switches).

    ``data``: the fit's frames, to place the prior at the contact site (:func:`fit_prior`);
    None: the global prior. The avatar's ``prior_info`` records which prior supervises N."""
    from .model import HandAvatar, HeadAvatar

    cfg = config.avatar_config(frame_count)
    prior, prior_info = fit_prior(config, head, data)
    torch.manual_seed(int(config.seed))
    hand = None if hand_faces is None else HandAvatar(hand_faces, hand_canonical, cfg)
    canonical = None if data is None or not cfg.geometry_template_residual else canonical_template(head, data, "cpu")
    avatar = HeadAvatar(head, cfg, prior=prior, hand=hand, canonical_template=canonical)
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


def make_optimizers(avatar, config: FitConfig):
    groups = avatar.parameter_groups()
    lr = avatar.config.learning_rate
    # on a GPU the fused kernel: the same update, in a few launches instead of several per tensor
    fused = str(config.device).startswith("cuda") or None
    opts = [torch.optim.Adam(groups["main"], lr=lr, fused=fused)]
    if config.contact_net:
        c_lr = avatar.config.contact_learning_rate
        opts.append(torch.optim.Adam(groups["contact"], lr=lr if c_lr is None else c_lr, fused=fused))
    return opts


def latest_checkpoint(run) -> pathlib.Path | None:
    """The newest ``checkpoints/ckpt_NNNNNN.pt`` of a run folder (None: none)."""
    files = sorted(pathlib.Path(run, "checkpoints").glob("ckpt_[0-9][0-9][0-9][0-9][0-9][0-9].pt"))
    return files[-1] if files else None


def _pick_validation_frame(data: FrameData) -> int:
    if data.hand_masks is None:
        return data.frame_count // 2
    return int(data.hand_masks.flatten(1).sum(1).argmax())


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

    def __init__(self, data: FrameData, config: FitConfig, out, *, sequence_path=None, head=None, resume: bool = False,
                 tracked_path=None, force: bool = False):
        if config.device.startswith("cuda") and not torch.cuda.is_available():
            raise UserError("--device: cuda requested but no CUDA device is available")
        if config.iterations < 1:
            raise UserError(f"--iterations: expected >= 1, got {config.iterations}")
        if config.matmul_precision not in MATMUL_PRECISIONS:
            raise UserError(f"--matmul-precision: expected one of {', '.join(MATMUL_PRECISIONS)}, got {config.matmul_precision!r}")
        self.data = data
        self.config = config
        self.out = pathlib.Path(out)
        self.sequence_path = None if sequence_path is None else str(sequence_path)
        # provenance (avatar.provenance): what this run is made from, compared on resume, export, eval
        self.force = bool(force)
        self.sequence_fingerprint = (sequence_fingerprint(sequence_path)
                                     if sequence_path is not None and pathlib.Path(sequence_path).is_dir() else None)
        self.tracked = None if tracked_path is None else {"path": str(pathlib.Path(tracked_path).resolve()),
                                                          "sha256": file_sha256(tracked_path)}
        saved_setup = self._saved_setup() if resume else None
        self.run_id = (saved_setup or {}).get("run_id") or uuid.uuid4().hex
        self.head = head if head is not None else build_models(data.hand_side, data.models)[0]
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
            with cpu_threads(config.cpu_threads, config.device), matmul_precision(config.matmul_precision):
                # a template-residual geometry starts on the template already: nothing to warm
                if config.geometry_warmup > 0 and not self.avatar.config.geometry_template_residual:
                    self.geometry_warmup_info = warm_start_geometry(self.avatar, data, steps=config.geometry_warmup,
                                                                    samples=config.geometry_warmup_samples,
                                                                    jitter=config.geometry_warmup_jitter, seed=config.seed)
                if config.prior_warmup > 0 and config.contact_net and self.avatar.prior_basis is not None:
                    self.avatar.prior_info["warmup"] = warm_start_blendshapes(self.avatar, data, steps=config.prior_warmup,
                                                                             samples=config.prior_warmup_samples, seed=config.seed)
        self.optimizers = make_optimizers(self.avatar, config)
        self.occupancy = None
        if int(config.occupancy_grid) != 0:
            from .occupancy import OccupancyGrid

            if int(config.occupancy_grid) < 2 or int(config.occupancy_refresh) < 1:
                raise UserError(f"occupancy_grid: expected 0 (off) or >= 2 cells per side and occupancy_refresh >= 1, "
                                f"got {config.occupancy_grid}, {config.occupancy_refresh}")
            self.occupancy = OccupancyGrid(int(config.occupancy_grid), refresh_every=int(config.occupancy_refresh))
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
            "format": CHECKPOINT_FORMAT,
            "run_id": self.run_id,
            "iteration": self.iteration,
            "model": self.avatar.state_dict(),
            "optimizers": [o.state_dict() for o in self.optimizers],
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "numpy_rng": _numpy_rng_to_plain(np.random.get_state()),
            "history": self.history,
            "fit_config": self.config.to_dict(),
            "avatar_config": dataclasses.asdict(self.avatar.config),
        }

    def load_state_dict(self, state: dict) -> None:
        if state.get("format") != CHECKPOINT_FORMAT:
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
        np.random.set_state(_numpy_rng_from_plain(state["numpy_rng"]))
        self.iteration = int(state["iteration"])
        self.history = list(state["history"])

    def save_checkpoint(self) -> pathlib.Path:
        from ..fileio import atomic_path

        path = self.out / "checkpoints" / f"ckpt_{self.iteration:06d}.pt"
        with atomic_path(path) as tmp:
            torch.save(self.state_dict(), tmp)
        files = sorted((self.out / "checkpoints").glob("ckpt_[0-9][0-9][0-9][0-9][0-9][0-9].pt"))
        for old in files[: max(0, len(files) - max(1, self.config.keep_checkpoints))]:
            old.unlink(missing_ok=True)
        return path

    def resume(self) -> bool:
        """Load the newest readable checkpoint of the run folder, else its final ``model.pt`` (a
        finished run whose checkpoints were dropped); False when there is neither. An unreadable
        (truncated, garbage) checkpoint is reported and the previous one is tried."""
        candidates = sorted((self.out / "checkpoints").glob("ckpt_[0-9][0-9][0-9][0-9][0-9][0-9].pt"), reverse=True)
        if (self.out / "model.pt").exists():
            candidates.append(self.out / "model.pt")
        if not candidates:
            return False
        problems = []
        for ckpt in candidates:
            try:
                state = read_checkpoint(ckpt, device=self.config.device)
            except UserError as exc:
                problems.append(str(exc))
                print(f"fit: skipping {exc}", file=sys.stderr)
                continue
            self.load_state_dict(state)
            return True
        raise UserError(f"--resume: no readable checkpoint in {self.out} ({len(problems)} tried; newest: {problems[0]})")

    def _saved_setup(self) -> dict | None:
        """The run folder's fit_config.json from an earlier call (None: none, or unreadable)."""
        path = self.out / "fit_config.json"
        if not path.is_file():
            return None
        try:
            saved = read_json(path)
        except UserError:
            return None
        return saved if isinstance(saved, dict) else None

    # ---- outputs ------------------------------------------------------------------------------
    def write_setup(self) -> None:
        from ..fileio import write_json

        self.out.mkdir(parents=True, exist_ok=True)
        self.data.save(self.out / "frames.npz")
        write_json(self.out / "fit_config.json", {
            "format": "warpavatar.fit_run", "version": 1, "run_id": self.run_id, "sequence": self.sequence_path,
            "sequence_fingerprint": self.sequence_fingerprint, "tracked": self.tracked,
            "fit": self.config.to_dict(), "avatar": dataclasses.asdict(self.avatar.config),
            "frame_count": self.data.frame_count, "frame_names": list(self.data.names),
            # the head and hand the parameters belong to (None: the procedural ones; models.loading)
            "parametric_models": self.data.models,
            "validation_frame": self.validation_frame, "prior": self.avatar.prior_info, "geometry_warmup": self.geometry_warmup_info,
            "contact_gate": [int(g) for g in self.avatar.contact.frame_gate.tolist()],
            # how far sensor depth moved each frame's head and hand along the rays before the fit (None: not moved)
            "depth_shift_mm": None if self.data.depth_shift is None else [round(float(x) * 1000.0, 3) for x in self.data.depth_shift],
        })  # fmt: skip

    def write_validation_image(self) -> pathlib.Path:
        """render | ground truth | |difference| of the validation frame, at ``validation_size``."""
        import cv2

        from ..fileio import write_png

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
        from ..fileio import write_json

        write_json(self.out / "history.json", self.history)
        keys = [k for k in self.history[0] if k != "iteration"] if self.history else []
        plot_loss_curve(self.out / "loss_curve.png", {k: [abs(h.get(k, np.nan)) for h in self.history] for k in keys},
                        iterations=[h["iteration"] for h in self.history], title="avatar fit", smooth=True)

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
        with matmul_precision(self.config.matmul_precision):
            if self.config.anchor_weight > 0:
                logs = self._anchored_step(frame, optimizers)
            else:
                logs = self.avatar.training_step(frame, optimizers, generator=self.generator, occupancy=self.occupancy)
        if self.occupancy is not None:
            self.occupancy.tick()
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
        terms = av.losses(state, generator=self.generator, occupancy=self.occupancy)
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
        terms = {k: v for k, v in terms.items() if k != "total"}
        terms["anchor"] = anchor * cfg.anchor_weight
        terms["total"] = total
        return terms_to_floats(terms)

    def fit(self, *, resume: bool = False, stop_after: int | None = None) -> list[dict]:
        """Train up to ``config.iterations`` (continuing a checkpoint with ``resume``).

        ``stop_after``: stop after that many iterations of this call (used to test resume).
        Returns the history (one dict of loss terms per iteration).
        """
        cfg = self.config
        with cpu_threads(cfg.cpu_threads, cfg.device):
            for folder in (self.out, self.out / "checkpoints"):  # left by a fit that was killed mid-write
                remove_stale_temporaries(folder)
            saved = self._saved_setup() if resume else None
            if saved is not None:
                check_resume(saved, self.out, fit=self.config.to_dict(), sequence_fingerprint=self.sequence_fingerprint,
                             tracked=self.tracked, force=self.force)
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
        from ..fileio import atomic_path

        with atomic_path(self.out / "model.pt") as tmp:
            torch.save(self.state_dict(), tmp)
        self.write_history()


# ------------------------------------------------------------------------------------------
# reading a run back


def load_run(run, *, device: str = "cpu", checkpoint=None, force: bool = False):
    """(avatar in eval mode, FrameData, run info dict) of a finished (or checkpointed) run folder."""
    run = pathlib.Path(run)
    if not run.is_dir():
        raise UserError(f"RUN: {run} is not a folder")
    info_path = run / "fit_config.json"
    if not info_path.exists():
        raise UserError(f"RUN: {run} has no fit_config.json (not a fit run folder)")
    info = read_json(info_path)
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
        from .config import AvatarConfig

        known = {f.name for f in dataclasses.fields(AvatarConfig)} - {"latent_count"}
        fields = {k: (tuple(v) if isinstance(v, list) else v) for k, v in saved.items() if k in known}
        fields.setdefault("geometry_template_residual", False)  # a run from before the template residual
        config = dataclasses.replace(config, avatar_overrides=fields)
    head = build_models(data.hand_side, data.models)[0]
    avatar = build_avatar(config, data.frame_count, head, data.hand_faces, data.hand_canonical, data=data)
    state = read_checkpoint(ckpt, device=device)
    check_model_belongs(state, info, ckpt, run, force=force)
    avatar.load_state_dict(state["model"])
    avatar.eval()
    info["checkpoint"] = str(ckpt)
    info["iteration"] = int(state["iteration"])
    return avatar, data, info
