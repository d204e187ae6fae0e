"""Benchmark: one training step of the ``full`` avatar preset (Trainer.step), now and as before.

The avatar has the full preset's networks (geometry 8x512, rendering 4x512, deformer 4x128),
march / secant steps and sample counts; only the rays per frame are lowered on CPU (and with
``--quick``) so that a step takes about a second. The sequence is a tiny synthetic one
(3 frames, index finger on the cheek).

Rows:

* ``fit_step``: median wall time of ``Trainer.step`` after warm-up; the reference is the step
  as it was before the speed-ups, measured in the same run on the same trainer (the old code
  paths are copies kept in this module, swapped in by :func:`_step_before`: the full-length
  march and the uncached hand BVHs; the secant refinement on hit rays only is shared by both).
* ``fit_step:<phase>``: one step split into phases (march, hand first hits, the rest of
  render_rays, L_lbs, contact terms, eikonal, backward, everything else), each timed with a
  device synchronisation on both sides (so their sum is a little above the plain step). The
  reference column is the same phase of the old step.

* ``fit_step:hashgrid`` and ``fit_step:hashgrid:<phase>``: the same step with hash-grid
  encodings in the geometry and colour networks (``fit --encoding hashgrid``, 16 levels × 2
  features, 2^19 rows); the reference is the step (or phase) with the positional encoding alone.

* ``fit_step:occupancy`` and ``fit_step:occupancy:march``: the same step with empty-space
  skipping (``FitConfig.occupancy_grid`` 32) once the grids are built, and its march phase; the
  reference is the step (phase) without. ``fit_step:occupancy:rebuild``: a step that rebuilds
  its frame's grid (paid once per ``occupancy_refresh`` steps and frame).

* ``fit_step:refine`` and ``fit_step:refine:march``: the same step (and its march) with the
  first bracket cut into 8 parts in one pass and 2 secant steps (``AvatarConfig.march_refine``
  8, ``secant_steps`` 2) against the preset's 8 secant steps.

* ``fit_step:tf32`` and ``fit_step:tf32+occupancy`` (GPU only: TF32 changes nothing on a CPU):
  the same step with TF32 matrix products (``FitConfig.matmul_precision`` "high"), alone and
  with the occupancy grid, against the float32 step, then split in phases (``fit_step:tf32:*``);
  before them the loss of one state and the deformed SDF at 4096 points near the head under both
  precisions are printed to stderr.

* ``tiny_step:template_residual``: median wall time of a step of the tiny preset (its 256
  rays, the CPU fit's size) with the template-residual geometry (the preset's default); the
  reference is the same step with the free geometry network (``--geometry free``), two trainers
  on the same frames, timed alternately.

Also printed to stderr: the loss of one old and one new step from the same trainer state
(they must agree to float rounding).
"""

from __future__ import annotations

import contextlib
import io
import sys
import tempfile
import time

import torch

from .common import BenchRow, synchronize

__all__ = ["cases"]

PHASES = ("march", "hand_hits", "render_rest", "lbs", "contact", "eikonal", "backward", "other")


# ---- the step as it was before (copies of the replaced code) -------------------------------------


@torch.no_grad()
def _march_rays_before(sdf_fn, origins, directions, near, far, *, steps, secant_steps, proxy=None, refine=0):
    """march_rays before the block-wise early stop: every ray takes all ``steps`` samples in one
    pass (the bracket and its refinement are the library's, secant on hit rays included); the
    trainers this path times have no occupancy grid (``proxy`` is None)."""
    assert proxy is None
    from ..avatar.marching import _first_crossing

    B, R = origins.shape[:2]
    frac = torch.linspace(0.0, 1.0, steps, dtype=origins.dtype, device=origins.device)
    t = near[..., None] + (far - near)[..., None] * frac
    pts = origins[:, :, None, :] + t[..., None] * directions[:, :, None, :]
    f = sdf_fn(pts.reshape(B, R * steps, 3)).reshape(B, R, steps).to(origins.dtype)
    return _first_crossing(sdf_fn, origins, directions, t, f, far > near, secant_steps, None, refine)


def _hand_sdf_before(self, points, hand_vertices):
    """HandAvatar.sdf before the BVH cache: the hand meshes' BVHs built for every call."""
    from ..ops.mesh_sdf import mesh_sdf

    return mesh_sdf(points, hand_vertices, self.faces).sdf


@contextlib.contextmanager
def _patched(obj, name, value):
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield old
    finally:
        setattr(obj, name, old)


@contextlib.contextmanager
def _step_before():
    from ..avatar import model

    with _patched(model, "march_rays", _march_rays_before), _patched(model.HandAvatar, "sdf", _hand_sdf_before):
        yield


# ---- phase timing ------------------------------------------------------------------------------


@contextlib.contextmanager
def _phase_timer(device: str, totals: dict):
    """Wrap the step's phases with synchronised timers that add seconds into ``totals``."""
    from ..avatar import model

    def timed(key, fn):
        def run(*args, **kwargs):
            synchronize(device)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                synchronize(device)
                totals[key] = totals.get(key, 0.0) + time.perf_counter() - t0

        return run

    with contextlib.ExitStack() as stack:
        for obj, name, key in (
            (model, "march_rays", "march"),
            (model.HandAvatar, "first_hits", "hand_hits"),
            (model.HeadAvatar, "render_rays", "render"),
            (model.HeadAvatar, "_lbs_terms", "lbs"),
            (model.HeadAvatar, "contact_terms", "contact"),
            (model.HeadAvatar, "_eikonal_term", "eikonal"),
            (torch.Tensor, "backward", "backward"),
        ):
            stack.enter_context(_patched(obj, name, timed(key, getattr(obj, name))))
        yield


def _phases(trainer, device: str) -> dict:
    totals: dict = {}
    with _phase_timer(device, totals):
        synchronize(device)
        t0 = time.perf_counter()
        trainer.step()
        synchronize(device)
        step = time.perf_counter() - t0
    out = {k: totals.get(k, 0.0) for k in ("march", "hand_hits", "lbs", "contact", "eikonal", "backward")}
    out["render_rest"] = totals.get("render", 0.0) - out["march"] - out["hand_hits"]
    out["other"] = step - sum(out.values())
    return out


# ---- the cases ---------------------------------------------------------------------------------


def _trainer(device: str, rays: int | None, resolution: int, *, preset: str = "full", overrides: dict | None = None,
             fit_overrides: dict | None = None):
    from ..data.subject import make_subject
    from ..data.synth import generate_sequence
    from ..avatar.fit_config import FitConfig
    from ..avatar.trainer import Trainer
    from ..avatar.frames import build_models, frame_data_from_params, resolve_params

    torch.manual_seed(0)
    seq = generate_sequence(make_subject(0), "index_cheek", frames=3, resolution=resolution, seed=0)
    head, hand = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "ground_truth"), head, hand)
    avatar = dict(overrides or {})
    if rays is not None:
        avatar["rays_per_frame"] = int(rays)
    # no warm starts: they only set weights, and a step costs the same from any weights
    cfg = FitConfig.preset_named(preset, device=device, cpu_threads=None, progress=False, checkpoint_every=0, image_every=0,
                                 geometry_warmup=0, prior_warmup=0, avatar_overrides=avatar, **(fit_overrides or {}))  # fmt: skip
    return Trainer(data, cfg, tempfile.mkdtemp(prefix="warpavatar_bench_fit_"), head=head)


def _timed_step(trainer, device: str) -> float:
    synchronize(device)
    t0 = time.perf_counter()
    trainer.step()
    synchronize(device)
    return time.perf_counter() - t0


def _alternated_medians(device: str, repeats: int, *trainers) -> list[float]:
    """Median step time of each trainer, their steps timed in turn ``repeats`` times (so that
    drifts of a shared machine hit all alike)."""
    times = [[] for _ in trainers]
    for _ in range(repeats):
        for t, trainer in zip(times, trainers):
            t.append(_timed_step(trainer, device))
    return [sorted(t)[len(t) // 2] for t in times]


def _snapshot(trainer) -> bytes:
    buf = io.BytesIO()
    torch.save(trainer.state_dict(), buf)
    return buf.getvalue()


def _restore(trainer, blob: bytes) -> None:
    trainer.load_state_dict(torch.load(io.BytesIO(blob), map_location=trainer.config.device, weights_only=True))


def cases(device: str, quick: bool) -> list[BenchRow]:
    cuda = torch.device(device).type == "cuda"
    if cuda:
        return _cases(device, quick, cuda)
    # one torch thread, as the fit runs on CPU (FitConfig.cpu_threads): more oversubscribe a
    # shared machine and make every small op of the step several times slower
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _cases(device, quick, cuda)
    finally:
        torch.set_num_threads(threads)


def _cases(device: str, quick: bool, cuda: bool) -> list[BenchRow]:
    rays = 2048 if cuda and not quick else (256 if cuda else (32 if quick else 128))
    resolution = 64 if quick else 128
    repeats = 3 if quick else 5
    trainer = _trainer(device, rays, resolution)
    size = f"R={rays} S={trainer.avatar.config.march_steps} {resolution}px"

    # warm-up both paths (Warp module loads, allocator, BVHs)
    with _step_before():
        trainer.step()
    trainer.step()

    # the same state through both paths: the losses must agree to float rounding
    blob = _snapshot(trainer)
    with _step_before():
        before = trainer.step()["total"]
    _restore(trainer, blob)
    after = trainer.step()["total"]
    print(f"[fit_step] total loss from one state: before {before:.7g}, after {after:.7g}, "
          f"relative difference {abs(after - before) / max(abs(before), 1e-30):.2e}", file=sys.stderr)  # fmt: skip

    # alternate the two so that drifts of a shared machine hit both alike
    t_before, t_after = [], []
    for _ in range(repeats):
        with _step_before():
            t_before.append(_timed_step(trainer, device))
        t_after.append(_timed_step(trainer, device))
    t_before.sort()
    t_after.sort()
    rows = [BenchRow("fit_step", size, rays, t_after[len(t_after) // 2], "step before (all samples, BVH builds)",
                     t_before[len(t_before) // 2])]  # fmt: skip

    with _step_before():
        old = _phases(trainer, device)
    new = _phases(trainer, device)
    for phase in PHASES:
        rows.append(BenchRow(f"fit_step:{phase}", size, rays, max(new[phase], 1e-9), "same phase before", max(old[phase], 1e-9)))
    rows.extend(_hash_grid_rows(device, rays, resolution, repeats, trainer))
    rows.extend(_occupancy_rows(device, rays, resolution, repeats, trainer))
    rows.extend(_refine_rows(device, rays, resolution, repeats, trainer))
    if cuda:
        rows.extend(_tf32_rows(device, rays, resolution, repeats, trainer))
    else:
        print("[fit_step] TF32 rows (matmul_precision high): GPU only, not run on this CPU", file=sys.stderr)
    rows.append(_tiny_geometry_row(device, resolution, repeats))
    return rows


REFINE = {"march_refine": 8, "secant_steps": 2}


def _refine_rows(device: str, rays: int, resolution: int, repeats: int, plain) -> list[BenchRow]:
    """The full preset's step with the first bracket cut into 8 parts in one pass and 2 secant
    steps (``AvatarConfig.march_refine``) against its 8 secant steps (``plain``), timed
    alternately; then the march phase of both."""
    refined = _trainer(device, rays, resolution, overrides=dict(REFINE))
    refined.step()
    t_new, t_old = _alternated_medians(device, repeats, refined, plain)
    size = f"R={rays} S={refined.avatar.config.march_steps} {resolution}px K=8+2"
    rows = [BenchRow("fit_step:refine", size, rays, t_new, "8 secant steps", t_old)]
    new, old = _phases(refined, device), _phases(plain, device)
    rows.append(BenchRow("fit_step:refine:march", size, rays, max(new["march"], 1e-9), "march with 8 secant steps", max(old["march"], 1e-9)))
    return rows


def _tf32_rows(device: str, rays: int, resolution: int, repeats: int, plain) -> list[BenchRow]:
    """The full preset's step with TF32 matrix products (``FitConfig.matmul_precision`` "high")
    against full float32 (``plain``), and with TF32 and empty-space skipping together; first the
    deviation TF32 makes: the loss of one state, and the deformed SDF at points around the head
    (on a GPU without tensor cores both rows measure nothing)."""
    from ..interop import matmul_precision

    fast = _trainer(device, rays, resolution, fit_overrides={"matmul_precision": "high"})
    blob = _snapshot(plain)
    losses = {}
    for name, trainer in (("highest", plain), ("high", fast)):
        _restore(trainer, blob)
        losses[name] = trainer.step()["total"]
    _restore(plain, blob)
    frame = plain.data.batch(torch.tensor([0]), device)
    state = plain.avatar.prepare(frame)
    gen = torch.Generator(device="cpu").manual_seed(0)
    pts = state.head_vertices[:, torch.randint(state.head_vertices.shape[1], (4096,), generator=gen).to(state.head_vertices.device)]
    pts = pts + 0.01 * torch.randn(pts.shape, generator=gen).to(pts.device)
    with torch.no_grad():
        with matmul_precision("highest"):
            f32 = plain.avatar.deformed_sdf(pts, state)
        with matmul_precision("high"):
            tf32 = plain.avatar.deformed_sdf(pts, state)
    dev = (tf32 - f32).abs()
    print(f"[fit_step] TF32 against float32 from one state: loss {losses['high']:.7g} vs {losses['highest']:.7g} "
          f"(relative {abs(losses['high'] - losses['highest']) / max(abs(losses['highest']), 1e-30):.2e}); deformed SDF at 4096 "
          f"points within 1 cm of the head: |difference| median {float(dev.median()) * 1e6:.2f} µm, max {float(dev.max()) * 1e6:.2f} µm",
          file=sys.stderr)
    both = _trainer(device, rays, resolution, fit_overrides={"matmul_precision": "high", "occupancy_grid": OCCUPANCY_GRID})
    for trainer in (fast, both):
        for _ in range(3 * trainer.data.frame_count):  # warm-up (and every frame's grid)
            trainer.step()
    t_fast, t_both, step_plain = _alternated_medians(device, repeats, fast, both, plain)
    size = f"R={rays} S={fast.avatar.config.march_steps} {resolution}px"
    rows = [BenchRow("fit_step:tf32", size, rays, t_fast, "float32 matrix products", step_plain),
            BenchRow("fit_step:tf32+occupancy", f"{size} G={OCCUPANCY_GRID}", rays, t_both,
                     "float32, no grid", step_plain)]
    new, old = _phases(fast, device), _phases(plain, device)
    for phase in PHASES:
        rows.append(BenchRow(f"fit_step:tf32:{phase}", size, rays, max(new[phase], 1e-9), "same phase, float32", max(old[phase], 1e-9)))
    return rows


OCCUPANCY_GRID = 32


def _occupancy_rows(device: str, rays: int, resolution: int, repeats: int, plain) -> list[BenchRow]:
    """The full preset's step with empty-space skipping (``FitConfig.occupancy_grid``) against the
    step without (``plain``), timed alternately once every frame's grid is built (a step that
    rebuilds one is the ``rebuild`` row: the grid's cost per refresh and frame, to amortise over
    ``occupancy_refresh`` steps); then the march phase of both."""
    skipping = _trainer(device, rays, resolution, fit_overrides={"occupancy_grid": OCCUPANCY_GRID})
    frames = skipping.data.frame_count
    for _ in range(3 * frames):  # warm-up until the frames drawn have their grids
        skipping.step()
    t_skip, step_plain = _alternated_medians(device, repeats, skipping, plain)
    size = f"R={rays} S={skipping.avatar.config.march_steps} {resolution}px G={OCCUPANCY_GRID}"
    rows = [BenchRow("fit_step:occupancy", size, rays, t_skip, "step without the grid", step_plain)]
    new, old = _phases(skipping, device), _phases(plain, device)
    rows.append(BenchRow("fit_step:occupancy:march", size, rays, max(new["march"], 1e-9), "march without the grid", max(old["march"], 1e-9)))
    skipping.occupancy.clock += skipping.occupancy.refresh_every  # every grid stale: the next step rebuilds its frame's
    rebuild = _timed_step(skipping, device)
    rows.append(BenchRow("fit_step:occupancy:rebuild", size, rays, rebuild, "step without the grid", step_plain))
    return rows


def _hash_grid_rows(device: str, rays: int, resolution: int, repeats: int, frequency) -> list[BenchRow]:
    """The full preset's step with hash-grid encodings in the geometry and colour networks
    (``--encoding hashgrid``) against the same step with the positional encoding alone
    (``frequency``, the trainer of the rows above), timed alternately; then both split in phases."""
    hashed = _trainer(device, rays, resolution, overrides={"geometry_encoding": "hashgrid", "render_encoding": "hashgrid"})
    hashed.step()  # warm-up: the hash-grid kernels' module load
    t_hash, t_freq = _alternated_medians(device, repeats, hashed, frequency)
    size = f"R={rays} S={hashed.avatar.config.march_steps} {resolution}px"
    rows = [BenchRow("fit_step:hashgrid", size, rays, t_hash, "positional encoding alone (frequency)", t_freq)]
    new, old = _phases(hashed, device), _phases(frequency, device)
    for phase in PHASES:
        rows.append(BenchRow(f"fit_step:hashgrid:{phase}", size, rays, max(new[phase], 1e-9), "same phase, frequency", max(old[phase], 1e-9)))
    return rows


def _tiny_geometry_row(device: str, resolution: int, repeats: int) -> BenchRow:
    """The tiny preset's step with the template-residual geometry against the free network."""
    residual = _trainer(device, None, resolution, preset="tiny", overrides={"geometry_template_residual": True})
    free = _trainer(device, None, resolution, preset="tiny", overrides={"geometry_template_residual": False})
    for trainer in (residual, free):  # warm-up: Warp module loads, BVHs
        trainer.step()
    # the tiny step is short: more samples for a stable median
    t_residual, t_free = _alternated_medians(device, 3 * repeats, residual, free)
    rays = residual.avatar.config.rays_per_frame
    size = f"R={rays} S={residual.avatar.config.march_steps} {resolution}px tiny"
    return BenchRow("tiny_step:template_residual", size, rays, t_residual, "free geometry network (--geometry free)", t_free)
