"""Fit / export / eval of the head avatar on a tiny synthetic sequence (CPU, small sizes).

References: an uninterrupted fit for resume determinism; the ground-truth head bounding box for
the exported meshes; mesh_metrics called directly for the evaluation's numbers.
"""

from __future__ import annotations

import math
import dataclasses
import json
import pathlib
import re
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from warpavatar.data.sequence import load_sequence, save_sequence

SMALL = {"rays_per_frame": 64, "lbs_samples": 64, "contact_samples": 64, "eikonal_samples": 64, "march_steps": 16}
FREE = {**SMALL, "geometry_template_residual": False}  # the free geometry network: the one the geometry warm start fits


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    from warpavatar.data.subject import make_subject
    from warpavatar.data.synth import generate_sequence

    root = tmp_path_factory.mktemp("fit")
    seq = generate_sequence(make_subject(0), "index_cheek", frames=3, resolution=32, seed=0)
    save_sequence(seq, root / "seq")
    return root / "seq"


_CHART = {}  # the module's tiny chart prior file (fixture chart_prior_file): no test depends on the shipped asset


@pytest.fixture(scope="module", autouse=True)
def chart_prior_file(tmp_path_factory):
    """A small chart prior built from analytic cheek dents on the procedural head (16 components,
    the tiny preset's count; 3 cm, 15 x 15 grid); every fit of this module uses it unless told otherwise."""
    from warpavatar.prior.chart import ChartSurface, build_chart_prior
    from warpavatar.avatar.frames import build_models

    head = build_models("right")[0]
    surface = ChartSurface(head.v_template.numpy(), head.faces.numpy())
    events, centres = _dent_events(head, 20, seed=3)
    path = tmp_path_factory.mktemp("chart") / "chart.npz"
    build_chart_prior(events, centres, surface, n_components=16, radius=0.03, resolution=15, source="test dents").save(path)
    _CHART["path"] = str(path)
    yield path
    _CHART.clear()


def _config(**kw):
    from warpavatar.avatar.fit_config import FitConfig

    base = dict(iterations=6, checkpoint_every=3, image_every=3, validation_size=24, progress=False, avatar_overrides=SMALL,
                prior_kind="chart", prior_path=_CHART.get("path"), prior_warmup=0, geometry_warmup=0)
    base.update(kw)
    return FitConfig.tiny(**base)


@pytest.fixture(scope="module")
def fitted(seq_dir, tmp_path_factory):
    """An uninterrupted 6-iteration fit (on the sequence's initial estimates)."""
    from warpavatar.pipeline import fit_sequence

    out = tmp_path_factory.mktemp("run") / "full"
    trainer = fit_sequence(seq_dir, out, _config())
    return out, trainer


def test_resume_continues_with_identical_losses(seq_dir, fitted, tmp_path):
    from warpavatar.pipeline import fit_sequence
    from warpavatar.avatar.trainer import Trainer, latest_checkpoint
    from warpavatar.avatar.frames import frame_data_from_params, resolve_params, build_models

    full_dir, full = fitted
    seq = load_sequence(seq_dir)
    head, hand = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "estimate"), head, hand)
    part = tmp_path / "part"
    first = Trainer(data, _config(), part, head=head)
    first.fit(stop_after=3)  # "interrupted" after the checkpoint at iteration 3
    assert first.iteration == 3
    assert latest_checkpoint(part).name == "ckpt_000003.pt"
    assert not (part / "model.pt").exists()
    # a fresh process-like start: new trainer, state only from disk
    second = fit_sequence(seq_dir, part, _config(), resume=True)
    assert second.iteration == 6
    its = [h["iteration"] for h in second.history]
    assert its == list(range(1, 7))
    a = [h["total"] for h in full.history[3:]]
    b = [h["total"] for h in second.history[3:]]
    # equal up to float rounding: a resumed run builds its BVHs afresh where the uninterrupted
    # one refits them, which can flip exact edge ties of a few ray / SDF queries (seen: 1e-6)
    assert np.allclose(a, b, rtol=1e-4, atol=0.0), (a, b)
    # and the parameters end equal
    sa = torch.load(full_dir / "model.pt", weights_only=True)["model"]
    sb = torch.load(part / "model.pt", weights_only=True)["model"]
    for k in sa:
        assert torch.allclose(sa[k], sb[k], rtol=1e-4, atol=1e-6), k
    # refusing to overwrite a run that holds checkpoints without --resume
    from warpavatar.errors import UserError

    with pytest.raises(UserError, match="--resume"):
        fit_sequence(seq_dir, part, _config())


def test_fit_writes_checkpoints_plot_and_images(fitted):
    out, trainer = fitted
    ckpts = sorted((out / "checkpoints").glob("ckpt_*.pt"))
    assert [c.name for c in ckpts] == ["ckpt_000003.pt", "ckpt_000006.pt"]
    assert not list((out / "checkpoints").glob(".*tmp*"))  # no temporary left behind
    state = torch.load(ckpts[-1], weights_only=True)
    assert state["iteration"] == 6 and len(state["optimizers"]) == 2 and len(state["history"]) == 6
    import cv2

    curve = cv2.imread(str(out / "loss_curve.png"))
    assert curve is not None and curve.shape[0] > 100
    vals = sorted((out / "val").glob("iter_*.png"))
    assert [v.name for v in vals] == ["iter_000003.png", "iter_000006.png"]
    img = cv2.imread(str(vals[-1]))
    assert img.shape[0] == 24 and img.shape[1] == 4 * 24  # render | gt | normals | difference
    assert json.loads((out / "fit_config.json").read_text())["fit"]["params_source"] == "estimate"


def test_ablation_switches_change_the_model(seq_dir):
    from warpavatar.avatar.trainer import build_avatar
    from warpavatar.avatar.frames import build_models

    head, hand = build_models("right")
    cfg = _config(contact_net=False, use_prior=False, contact_loss=False)
    av = build_avatar(cfg, 3, head, hand.faces, hand.v_template)
    assert av.prior_basis is None and av.config.contact_weight == 0.0
    pts = torch.randn(1, 50, 3) * 0.05
    from warpavatar.avatar.deformer import FrameBatch  # noqa: F401

    offs = av.contact.offsets(pts, torch.zeros(1, dtype=torch.long))
    assert torch.count_nonzero(offs) == 0
    assert not any(p.requires_grad for p in av.contact.parameters())
    frozen = build_avatar(_config(contact_net=False), 3, head, hand.faces, hand.v_template)
    assert frozen.prior_basis is not None and frozen.config.lambda_contact_basis == 0.0 and frozen.config.reg_weight == 0.0
    full = build_avatar(_config(), 3, head, hand.faces, hand.v_template)
    assert full.config.lambda_contact_basis > 0
    assert full.prior_basis is not None and torch.count_nonzero(full.contact.offsets(pts, torch.zeros(1, dtype=torch.long))) > 0


def _site_mask_reference(head, data, radius):
    """Brute force (numpy, float64): head vertices within ``radius`` of a hand vertex in some frame."""
    with torch.no_grad():
        out = head(shape=data.shape, expression=data.expression[:, : head.expression_count], pose=data.pose,
                   translation=data.translation, scale=data.scale, skinning="torch")
    hv = data.hand_vertices.double().numpy()
    mask = np.zeros(head.vertex_count, dtype=bool)
    for t in range(data.frame_count):
        v = out.vertices[t].double().numpy()
        d = np.sqrt(((v[:, None, :] - hv[t][None, :, :]) ** 2).sum(-1)).min(1)
        mask |= d < radius
    return mask


def test_prior_is_localised_to_the_contact_site(seq_dir, tmp_path):
    from warpavatar.prior.pca import load_default_prior
    from warpavatar.avatar.trainer import Trainer, load_run
    from warpavatar.avatar.frames import build_models, frame_data_from_params, resolve_params

    seq = load_sequence(seq_dir)
    head, hand = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "ground_truth"), head, hand)
    radius = 0.03
    ref = _site_mask_reference(head, data, radius)
    assert 20 < ref.sum() < 0.2 * head.vertex_count  # a finger on a cheek: a small patch
    tr = Trainer(data, _config(prior_kind="localized", prior_path=None, prior_radius=radius), tmp_path / "run", head=head)
    basis = tr.avatar.prior_basis  # [n_k, V, 3]
    k = tr.avatar.config.contact_components
    assert basis.shape == (k, head.vertex_count, 3)
    moved = basis.norm(dim=-1).amax(0) > 0
    assert torch.equal(moved, torch.from_numpy(ref))  # zero exactly off the site, non-zero on it
    expected = load_default_prior().localized(ref).basis[:k]
    assert np.allclose(basis.numpy(), expected, atol=1e-6)
    # orthonormal as k vectors of length 3V
    flat = basis.reshape(k, -1).double()
    assert torch.allclose(flat @ flat.T, torch.eye(k, dtype=torch.float64), atol=1e-4)
    tr.write_setup()
    info = json.loads((tmp_path / "run" / "fit_config.json").read_text())
    from warpavatar.prior.pca import DEFAULT_PRIOR_PATH

    assert info["prior"] == {"kind": "localized", "used": "localized", "source": str(DEFAULT_PRIOR_PATH), "localized": True,
                             "radius_m": radius, "vertex_count": int(ref.sum()), "components": info["prior"]["components"]}
    assert info["fit"]["prior_radius"] == radius and info["prior"]["components"] >= k
    # a run folder rebuilds the same localised basis from its frames.npz
    tr.iteration = 1
    tr.save_final()
    av, _, _ = load_run(tmp_path / "run")
    assert torch.equal(av.prior_basis, basis)

    # no vertex within the radius (hand moved 1 m away) or radius None: the global prior
    far = dataclasses.replace(data, hand_vertices=data.hand_vertices + torch.tensor([0.0, 0.0, 1.0]))
    tr_far = Trainer(far, _config(prior_kind="localized", prior_path=None, prior_radius=radius), tmp_path / "far", head=head)
    assert tr_far.avatar.prior_info["localized"] is False and tr_far.avatar.prior_info["vertex_count"] == 0
    glob = load_default_prior().basis[:k]
    assert np.allclose(tr_far.avatar.prior_basis.numpy(), glob)
    tr_none = Trainer(data, _config(prior_kind="localized", prior_path=None, prior_radius=None), tmp_path / "none", head=head)
    assert not tr_none.avatar.prior_info["localized"] and np.allclose(tr_none.avatar.prior_basis.numpy(), glob)
    tr_glob = Trainer(data, _config(prior_kind="global", prior_path=None), tmp_path / "glob", head=head)
    assert tr_glob.avatar.prior_info["used"] == "global" and np.allclose(tr_glob.avatar.prior_basis.numpy(), glob)


def _dent_events(head, count, seed):
    """Analytic fingertip dents (numpy): Gaussian pushes (σ 6-10 mm, 2-8 mm deep) along the
    inward template normal at random cheek vertices. Returns (events [N, V, 3] m, centres [N])."""
    from warpavatar.sims.head_tissue import smoothed_vertex_normals

    rng = np.random.default_rng(seed)
    v = head.v_template.double().numpy()
    n = smoothed_vertex_normals(v, head.faces.numpy())
    centres = rng.choice(head.regions["cheeks"].numpy(), size=count, replace=False)
    events = np.zeros((count, len(v), 3))
    for i, c in enumerate(centres):
        sigma, depth = rng.uniform(0.006, 0.010), rng.uniform(0.002, 0.008)
        w = np.exp(-((v - v[c]) ** 2).sum(1) / (2 * sigma**2))
        events[i] = -depth * w[:, None] * n[c]
    return events, centres


def _contact_reference(head, data):
    """Brute force with trimesh (float64): per frame the deepest tracked-hand vertex inside the
    posed head (trimesh's signed distance is positive inside), the head vertex nearest to its
    closest surface point among that triangle's corners; the deepest frame wins."""
    import trimesh

    with torch.no_grad():
        out = head(shape=data.shape, expression=data.expression[:, : head.expression_count], pose=data.pose,
                   translation=data.translation, scale=data.scale, skinning="torch")
    faces = head.faces.numpy()
    best = None
    for t in range(data.frame_count):
        mesh = trimesh.Trimesh(out.vertices[t].double().numpy(), faces, process=False)
        hv = data.hand_vertices[t].double().numpy()
        depth = trimesh.proximity.signed_distance(mesh, hv)
        i = int(np.argmax(depth))
        if best is None or depth[i] > best[0]:
            closest, _, tri = trimesh.proximity.closest_point(mesh, hv[i : i + 1])
            corners = faces[tri[0]]
            vid = int(corners[np.argmin(np.linalg.norm(mesh.vertices[corners] - closest[0], axis=1))])
            best = (float(depth[i]), t, vid)
    return best


def test_chart_prior_is_placed_at_the_contact_vertex(seq_dir, tmp_path, monkeypatch):
    from warpavatar.prior import chart as chart_prior
    from warpavatar.prior.chart import ChartPrior, ChartSurface
    from warpavatar.errors import UserError
    from warpavatar.prior.pca import load_default_prior
    from warpavatar.avatar.frames import FrameData, build_models, contact_centre, frame_data_from_params, resolve_params
    from warpavatar.avatar.fit_config import FitConfig
    from warpavatar.avatar.trainer import Trainer, build_avatar, load_run

    seq = load_sequence(seq_dir)
    head, hand = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "ground_truth"), head, hand)
    surface = ChartSurface(head.v_template.numpy(), head.faces.numpy())
    path = pathlib.Path(_CHART["path"])

    depth, frame, vertex = _contact_reference(head, data)
    assert depth > 0.0  # the synthetic finger presses into the (untouched) head model
    got = contact_centre(head, data)
    assert got["vertex"] == vertex and got["frame"] == frame
    assert got["depth_m"] == pytest.approx(depth, abs=1e-5)

    cfg = _config(prior_kind="chart", prior_path=str(path))
    tr = Trainer(data, cfg, tmp_path / "run", head=head)
    k = tr.avatar.config.contact_components
    expected = ChartPrior.load(path).at_vertex(surface, vertex)
    assert np.allclose(tr.avatar.prior_basis.numpy(), expected.basis[:k], atol=1e-6)
    # zero off the chart around the contact vertex: every moving vertex within the chart's square
    moved = tr.avatar.prior_basis.norm(dim=-1).amax(0) > 0
    v = head.v_template.double()
    assert moved[vertex] and 0 < int(moved.sum()) < head.vertex_count // 4
    # the chart is a square of half-width 3 cm in geodesic coordinates: its corners are 3·√2 cm
    # along the skin, and the straight-line distance is never longer than that
    dist = (v[moved] - v[vertex]).norm(dim=1)
    assert float(dist.max()) <= 0.03 * math.sqrt(2.0) + 1e-6
    assert float(dist.max()) > 0.03  # the support reaches toward the corners, not just a disc of radius R
    tr.write_setup()
    info = json.loads((tmp_path / "run" / "fit_config.json").read_text())
    p = info["prior"]
    assert (p["kind"], p["used"], p["source"], p["centre_vertex"], p["centre_frame"], p["fallback"]) == ("chart", "chart", str(path), vertex, frame, None)
    assert p["components"] == expected.n_components and p["depth_mm"] == pytest.approx(1000 * depth, abs=1e-2)
    assert info["fit"]["prior_kind"] == "chart" and info["fit"]["prior_path"] == str(path)
    # the run folder alone (fit_config.json + frames.npz) rebuilds the same placed prior
    again = build_avatar(FitConfig.from_dict(info["fit"]), 3, head, hand.faces, hand.v_template, data=FrameData.load(tmp_path / "run" / "frames.npz"))
    assert torch.equal(again.prior_basis, tr.avatar.prior_basis) and again.prior_info == tr.avatar.prior_info
    tr.iteration = 1
    tr.save_final()
    av, _, _ = load_run(tmp_path / "run")
    assert torch.equal(av.prior_basis, tr.avatar.prior_basis)

    # the hand never within 1 cm of the head: the global per-vertex prior, recorded
    far = dataclasses.replace(data, hand_vertices=data.hand_vertices + torch.tensor([0.0, 0.0, 1.0]))
    assert contact_centre(head, far) is None
    tr_far = Trainer(far, cfg, tmp_path / "far", head=head)
    assert tr_far.avatar.prior_info["used"] == "global" and "1 cm" in tr_far.avatar.prior_info["fallback"]
    assert np.allclose(tr_far.avatar.prior_basis.numpy(), load_default_prior().basis[:k])
    # the shipped chart asset missing: one clear error naming the file
    monkeypatch.setattr(chart_prior, "DEFAULT_CHART_PRIOR_PATH", tmp_path / "no_chart_asset.npz")
    with pytest.raises(UserError, match="no_chart_asset.npz"):
        Trainer(data, _config(prior_kind="chart", prior_path=None), tmp_path / "missing", head=head)
    with pytest.raises(UserError, match="--prior-kind"):
        Trainer(data, _config(prior_kind="pca"), tmp_path / "bad", head=head)
    # a per-vertex prior given as a chart prior (and the other way round) is refused
    from warpavatar.prior.pca import DEFAULT_PRIOR_PATH

    with pytest.raises(UserError, match="not a chart prior"):
        Trainer(data, _config(prior_kind="chart", prior_path=str(DEFAULT_PRIOR_PATH)), tmp_path / "x", head=head)
    with pytest.raises(UserError, match="not a per-vertex PCA prior|expected mean"):
        Trainer(data, _config(prior_kind="global", prior_path=str(path)), tmp_path / "y", head=head)


@pytest.fixture(scope="module")
def exported(fitted):
    from warpavatar.avatar.export import export_run

    out, _ = fitted
    summary = export_run(out, resolution=28, progress=False)
    return out, summary


def test_export_meshes_near_the_head_and_pictures(seq_dir, exported):
    import trimesh

    out, summary = exported
    seq = load_sequence(seq_dir)
    ex = out / "export"
    for t, name in enumerate(seq.frame_names):
        m = trimesh.load(ex / "meshes" / f"face_{name}.ply", process=False)
        assert len(m.faces) > 100
        # closed surface from marching cubes of a field bounded by a sphere: (nearly) no boundary edges
        edges = np.sort(m.edges, axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert (counts == 1).mean() < 0.01
        assert m.volume > 0  # faces wound outward (SDF negative inside)
        gt = seq.ground_truth.face_vertices[t]
        lo, hi = gt.min(0), gt.max(0)
        size = (hi - lo).max()
        assert np.all(m.bounds[0] > lo - 0.35 * size) and np.all(m.bounds[1] < hi + 0.35 * size)
        centre = 0.5 * (m.bounds[0] + m.bounds[1])
        assert np.linalg.norm(centre - 0.5 * (lo + hi)) < 0.25 * size
        h = trimesh.load(ex / "meshes" / f"hand_{name}.ply", process=False)
        assert len(h.vertices) == seq.ground_truth.hand_vertices.shape[1]
        for sub in ("renders", "normals", "contact"):
            import cv2

            img = cv2.imread(str(ex / sub / f"{name}.png"))
            assert img is not None and img.shape[:2] == (32, 32)
    assert (ex / "video.mp4").stat().st_size > 1000
    import cv2

    cap = cv2.VideoCapture(str(ex / "video.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    cap.release()


def test_eval_matches_mesh_metrics_and_report_pictures(seq_dir, exported):
    import trimesh

    from warpavatar.avatar.evaluate import EVAL_SEED, contact_region_mask, evaluate_run, face_region_mask, pressed_region_mask
    from warpavatar.models.procedural_head import build_procedural_head
    from warpavatar.ops.metrics import mesh_metrics

    out, _ = exported
    seq = load_sequence(seq_dir)
    m = evaluate_run(out, seq, samples=3000, sequence_path=seq_dir)
    head = build_procedural_head()
    gt = seq.ground_truth
    fmask = face_region_mask(head, gt.face_vertices.shape[1])
    assert 0 < int(fmask.sum()) < gt.face_vertices.shape[1]
    assert not fmask[head.regions["scalp"]].any() and not fmask[head.regions["neck"]].any()
    t = 1
    name = seq.frame_names[t]
    pm = trimesh.load(out / "export" / "meshes" / f"face_{name}.ply", process=False)
    gen = torch.Generator().manual_seed(EVAL_SEED + t)
    gv = torch.as_tensor(gt.face_vertices[t], dtype=torch.float32)
    ref = mesh_metrics(torch.as_tensor(pm.vertices, dtype=torch.float32), torch.as_tensor(pm.faces, dtype=torch.long), gv,
                       torch.as_tensor(gt.face_faces, dtype=torch.long), samples=3000, region_gt=fmask, generator=gen)
    got = m["frames"][t]["face"]
    for k in ("chamfer_mm", "fscore@5", "fscore@10", "normal_consistency"):
        assert got[k] == pytest.approx(ref[k], rel=1e-9, abs=1e-9), k
    mean_cd = np.mean([f["face"]["chamfer_mm"] for f in m["frames"]])
    assert m["mean"]["chamfer_mm"] == pytest.approx(mean_cd)
    # contact region: gt vertices of any region within 2 cm of the gt hand, brute force
    gh = torch.as_tensor(gt.hand_vertices[t], dtype=torch.float32)
    brute = torch.cdist(gv.double(), gh.double()).min(1).values < 0.02
    assert torch.equal(contact_region_mask(gv, gh), brute)
    assert m["frames"][t]["contact_region_vertices"] == int(brute.sum())
    # pressed region: gt vertices within 1 cm of one the gt contact field moves by > 1 mm, brute force
    moved = torch.as_tensor(gt.contact[t], dtype=torch.float64).norm(dim=-1) > 1e-3
    assert 0 < int(moved.sum()) < int(brute.sum())  # the synthetic press moves a few of the contact region's vertices
    brute_p = torch.cdist(gv.double(), gv.double()[moved]).min(1).values <= 0.01
    assert torch.equal(pressed_region_mask(gv, torch.as_tensor(gt.contact[t], dtype=torch.float32)), brute_p)
    assert m["frames"][t]["pressed_region_vertices"] == int(brute_p.sum())
    assert m["frames"][0]["pressed_region"] is None  # the hovering frame presses nothing
    assert "moves no vertex" in m["frames"][0]["unmeasured"]["pressed_region"] and "moves no vertex" in (out / "report.md").read_text()
    # rigid alignment: the recorded motion applied to the exported mesh gives the aligned metrics
    from scipy.spatial.transform import Rotation

    al = m["frames"][t]["aligned"]
    R = Rotation.from_rotvec(np.radians(al["alignment"]["axis_angle_deg"])).as_matrix()
    va = (np.asarray(pm.vertices, dtype=np.float64) @ R.T + np.array(al["alignment"]["translation_mm"]) / 1000.0).astype(np.float32)
    ref_a = mesh_metrics(torch.as_tensor(va), torch.as_tensor(pm.faces, dtype=torch.long), gv, torch.as_tensor(gt.face_faces, dtype=torch.long),
                         samples=3000, region_gt=fmask, generator=torch.Generator().manual_seed(EVAL_SEED + t))
    assert al["face"]["chamfer_mm"] == pytest.approx(ref_a["chamfer_mm"], rel=1e-3)
    assert al["face"]["chamfer_mm"] <= got["chamfer_mm"] + 0.05 and al["alignment"]["icp"]["pairs"] > 100
    assert m["mean"]["aligned_chamfer_mm"] == pytest.approx(np.mean([f["aligned"]["face"]["chamfer_mm"] for f in m["frames"]]))
    assert m["mean"]["template_aligned_chamfer_mm"] is not None
    assert m["mean"]["pressed_chamfer_mm"] == pytest.approx(np.mean([f["pressed_region"]["chamfer_mm"] for f in m["frames"][1:]]))
    assert m["frames"][t]["penetration"]["max_depth_mm"] >= 0.0
    # surface penetration (the implicit surface at the hand vertices) against the exported mesh of
    # that surface, by trimesh: the counts of hand vertices inside differ by at most those within
    # one grid cell of the mesh, the deepest penetrations by at most a cell
    cell = json.loads((out / "export" / "export.json").read_text())["frames"][t]["spacing_mm"] / 1000.0
    hv = trimesh.load(out / "export" / "meshes" / f"hand_{name}.ply", process=False).vertices
    inside_mesh = trimesh.proximity.signed_distance(pm, hv)  # + inside
    sp = m["frames"][t]["surface_penetration"]
    far = np.abs(inside_mesh) > cell
    assert far.mean() > 0.5
    assert abs(sp["hand_vertices_inside"] - int((inside_mesh > 0).sum())) <= int((~far).sum())
    assert abs(sp["max_depth_mm"] - max(0.0, 1000.0 * inside_mesh.max())) <= 1000.0 * cell
    assert m["mean"]["surface_penetration_max_mm"] == pytest.approx(np.mean([f["surface_penetration"]["max_depth_mm"] for f in m["frames"]]))
    # template baseline: the head model posed at the run's parameters (torch skinning, the reference
    # path) against the same gt, by mesh_metrics directly
    from warpavatar.avatar.frames import FrameData

    data = FrameData.load(out / "frames.npz")
    sl = slice(t, t + 1)
    posed = head(shape=data.shape[sl, : head.shape_count].float(), expression=data.expression[sl, : head.expression_count].float(),
                 pose=data.pose[sl].float(), translation=data.translation[sl].float(), scale=data.scale[sl].float(), skinning="torch")
    gen = torch.Generator().manual_seed(EVAL_SEED + t)
    ref_t = mesh_metrics(posed.vertices[0].float(), head.faces.long(), gv, torch.as_tensor(gt.face_faces, dtype=torch.long), samples=3000,
                         region_gt=fmask, generator=gen)
    assert m["frames"][t]["template"]["face"]["chamfer_mm"] == pytest.approx(ref_t["chamfer_mm"], rel=1e-4)
    assert m["frames"][0]["template"]["pressed_region"] is None
    assert m["mean"]["template_chamfer_mm"] == pytest.approx(np.mean([f["template"]["face"]["chamfer_mm"] for f in m["frames"]]))
    assert 0.0 < m["mean"]["template_pressed_chamfer_mm"] < float("inf")
    ref_tv = 1000.0 * trimesh.proximity.signed_distance(trimesh.Trimesh(posed.vertices[0].detach().double().numpy(), head.faces.numpy(), process=False),
                                                       gv.double().numpy()[brute.numpy()])
    assert m["frames"][t]["template"]["vertex_error"]["contact_region"]["rms_mm"] == pytest.approx(np.sqrt((ref_tv ** 2).mean()), abs=0.03)
    # vertex error: the signed distance of the gt vertices to the exported mesh, against trimesh's
    # (positive inside the mesh). trimesh's nearest point lies on the mesh, so its distance bounds
    # ours from above; where the two differ most, every triangle is tried (trimesh's candidate
    # search misses the nearest one by up to ~0.02 mm). Signs: winding number here, trimesh's
    # own inside test there, wherever the vertex is not on the surface
    from warpavatar.avatar.evaluate import vertex_error_mm

    ref_e = 1000.0 * trimesh.proximity.signed_distance(pm, gv.double().numpy())
    got_e = vertex_error_mm(gv, torch.as_tensor(pm.vertices), torch.as_tensor(pm.faces))
    assert (np.abs(got_e) <= np.abs(ref_e) + 2e-3).all() and np.abs(np.abs(got_e) - np.abs(ref_e)).max() < 0.05
    for k in np.argsort(np.abs(np.abs(got_e) - np.abs(ref_e)))[-5:]:
        p = np.repeat(gv.double().numpy()[k][None], len(pm.faces), axis=0)
        brute_d = 1000.0 * np.linalg.norm(trimesh.triangles.closest_point(pm.triangles, p) - p, axis=1).min()
        assert abs(abs(got_e[k]) - brute_d) < 2e-3
    off_surface = np.abs(ref_e) > 0.05
    assert off_surface.mean() > 0.9 and np.array_equal(np.sign(got_e[off_surface]), np.sign(ref_e[off_surface]))
    ve = m["frames"][t]["vertex_error"]
    assert ve["face"]["mean_mm"] == pytest.approx(ref_e[fmask.numpy()].mean(), abs=2e-3)
    assert ve["contact_region"]["rms_mm"] == pytest.approx(np.sqrt((ref_e[brute.numpy()] ** 2).mean()), abs=2e-3)
    assert ve["contact_region"]["vertices"] == int(brute.sum())
    assert m["mean"]["contact_vertex_rms_mm"] == pytest.approx(np.mean([f["vertex_error"]["contact_region"]["rms_mm"] for f in m["frames"]]))
    import cv2

    picture = cv2.imread(str(out / "error" / f"{name}.png"))
    assert max(picture.shape[:2]) == 256 and picture.std() > 0
    d = m["deformation"]
    assert d["vs_gt"]["near"]["sim_rms_mm"] > 0.0  # the synthetic hand does dent the cheek
    assert np.isfinite(d["vs_sim"]["all"]["rms_mm"])
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["mean"]["chamfer_mm"] == pytest.approx(m["mean"]["chamfer_mm"])
    report = (out / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert len(links) >= 2 + 4 * seq.frame_count
    for link in links:
        assert (out / link).exists(), link


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "warpavatar.cli", *args], capture_output=True, text=True, timeout=120)


def test_cli_malformed_inputs_are_one_line_errors(seq_dir, fitted, tmp_path):
    r = _cli("export", str(tmp_path / "missing_run"))
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "RUN" in r.stderr
    # a sequence folder without ground truth
    seq = load_sequence(seq_dir)
    nogt = tmp_path / "nogt"
    save_sequence(dataclasses.replace(seq, ground_truth=None), nogt)
    out, _ = fitted
    r = _cli("eval", str(out), "--gt", str(nogt))
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if "Warp CUDA warning" not in ln]
    assert len(lines) == 1 and "ground truth" in lines[0]
    r = _cli("fit", str(tmp_path / "no_such_seq"), "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "SEQ" in r.stderr
    r = _cli("fit", str(seq_dir), "--out", str(tmp_path / "z"), "--geometry-warmup", "-1")
    lines = [ln for ln in r.stderr.strip().splitlines() if "Warp CUDA warning" not in ln]
    assert r.returncode == 2 and len(lines) == 1 and "--geometry-warmup" in lines[0] and not (tmp_path / "z").exists(), r.stderr
    r = _cli("fit", str(seq_dir), "--out", str(tmp_path / "y"), "--prior-path", str(tmp_path / "no_prior.npz"))
    lines = [ln for ln in r.stderr.strip().splitlines() if "Warp CUDA warning" not in ln]
    assert r.returncode == 2 and len(lines) == 1 and "--prior-path" in lines[0] and "no_prior.npz" in lines[0], r.stderr
    for flag, value in (("--occupancy-grid", "1"), ("--frames-per-step", "0")):
        r = _cli("fit", str(seq_dir), "--out", str(tmp_path / "w"), flag, value)
        lines = [ln for ln in r.stderr.strip().splitlines() if "Warp CUDA warning" not in ln]
        assert r.returncode == 2 and len(lines) == 1 and flag in lines[0] and not (tmp_path / "w").exists(), r.stderr


def test_speed_options_reach_the_step_and_the_run_record(seq_dir, tmp_path, monkeypatch):
    # fit --matmul-precision / --occupancy-grid / --frames-per-step: the step runs under the
    # chosen precision (and torch's own setting is back afterwards), draws that many frames,
    # keeps an occupancy grid, and fit_config.json records all three
    from warpavatar.avatar.fit_config import FitConfig
    from warpavatar.avatar.frames import build_models, frame_data_from_params, resolve_params
    from warpavatar.avatar.model import HeadAvatar
    from warpavatar.avatar.trainer import Trainer
    from warpavatar.errors import UserError
    from warpavatar.interop import matmul_precision

    seq = load_sequence(seq_dir)
    head, hand = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "ground_truth"), head, hand)
    cfg = FitConfig.tiny(iterations=2, geometry_warmup=0, prior_warmup=0, checkpoint_every=0, image_every=0, progress=False,
                         matmul_precision="high", occupancy_grid=8, frames_per_step=2, avatar_overrides=SMALL)
    seen = []
    step = HeadAvatar.losses

    def recording(self, frame, *args, **kwargs):
        seen.append((torch.get_float32_matmul_precision(), getattr(frame, "frame", frame).frame_index.numel()))
        return step(self, frame, *args, **kwargs)

    monkeypatch.setattr(HeadAvatar, "losses", recording)
    before = torch.get_float32_matmul_precision()
    trainer = Trainer(data, cfg, tmp_path / "run", head=head)
    history = trainer.fit()
    assert seen == [("high", 2), ("high", 2)] and torch.get_float32_matmul_precision() == before
    assert trainer.occupancy is not None and len(trainer.occupancy._grids) > 0
    assert all(isinstance(v, float) for k, v in history[-1].items() if k != "iteration") and "anchor" in history[-1]
    record = json.loads((tmp_path / "run" / "fit_config.json").read_text())["fit"]
    assert (record["matmul_precision"], record["occupancy_grid"], record["frames_per_step"]) == ("high", 8, 2)
    with pytest.raises(UserError, match="--matmul-precision"):
        Trainer(data, dataclasses.replace(cfg, matmul_precision="medium"), tmp_path / "bad", head=head)
    with pytest.raises(ValueError, match="matmul precision"), matmul_precision("bf16"):
        pass
    with matmul_precision("high"):
        assert torch.get_float32_matmul_precision() == "high"
    assert torch.get_float32_matmul_precision() == before



def test_loss_terms_read_back_in_one_transfer_equal_one_float_each(device):
    # interop.terms_to_floats (the fit's and the tracker's logs): the values float() gives per
    # term, float32 and float64 alike, plain numbers passed through, in the terms' order
    from warpavatar.interop import terms_to_floats

    terms = {"b": torch.tensor(1 / 3, device=device), "a": torch.tensor(1 / 3, dtype=torch.float64, device=device),
             "n": 2, "z": torch.tensor([[0.1]], device=device)}
    out = terms_to_floats(terms)
    assert list(out) == ["b", "a", "n", "z"]
    assert out == {"b": float(terms["b"]), "a": 1 / 3, "n": 2.0, "z": float(terms["z"].reshape(()))}


def test_geometry_warm_start_fits_the_template_sdf(seq_dir, tmp_path):
    """The geometry warm start moves the canonical SDF from the initial sphere onto the canonical
    template: the reported mean |f| at the template's vertices is recomputed here and far below the
    sphere's; near the surface its sign agrees with trimesh's signed distance to the template; only
    the geometry network moves."""
    import trimesh

    from warpavatar.avatar.trainer import Trainer
    from warpavatar.avatar.frames import build_models, canonical_template, frame_data_from_params, resolve_params

    seq = load_sequence(seq_dir)
    head, hand = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "ground_truth"), head, hand)
    canon = canonical_template(head, data, "cpu")
    ref = head.v_template + torch.einsum("vkc,c->vk", head.shapedirs[:, :, : data.shape.shape[1]], data.shape[0])
    assert torch.allclose(canon, ref.float())

    def abs_sdf_mm(avatar):
        with torch.no_grad():
            return 1000.0 * float(avatar.geometry.sdf(avatar.normalise(canon)).abs().mean()) * float(avatar.norm_radius)

    cold = Trainer(data, _config(avatar_overrides=FREE), tmp_path / "cold", head=head)
    assert cold.geometry_warmup_info is None
    warm = Trainer(data, _config(geometry_warmup=300, avatar_overrides=FREE), tmp_path / "warm", head=head)
    info = warm.geometry_warmup_info
    assert info["steps"] == 300 and info["template_abs_sdf_mm"] == pytest.approx(abs_sdf_mm(warm.avatar), rel=1e-5)
    assert info["template_abs_sdf_mm"] < 0.25 * abs_sdf_mm(cold.avatar)
    # sign near the surface against trimesh (points 3-10 mm from the template, where the sign is clear)
    mesh = trimesh.Trimesh(canon.numpy(), head.faces.numpy(), process=False)
    g = np.random.default_rng(0)
    pts = mesh.sample(4000, seed=0) + g.normal(scale=0.008, size=(4000, 3))
    sd = trimesh.proximity.signed_distance(mesh, pts)  # + inside
    keep = (np.abs(sd) > 0.003) & (np.abs(sd) < 0.01)
    with torch.no_grad():
        f = warm.avatar.geometry.sdf(warm.avatar.normalise(torch.as_tensor(pts[keep], dtype=torch.float32))).numpy()
    assert keep.sum() > 1000 and np.mean(np.sign(f) == -np.sign(sd[keep])) > 0.95
    # only the geometry network moved
    for (name, a), (_, b) in zip(cold.avatar.state_dict().items(), warm.avatar.state_dict().items()):
        if not name.startswith("geometry."):
            assert torch.equal(a, b), name


def test_template_residual_fit_starts_on_the_template_and_reloads(seq_dir, tmp_path):
    """fit --geometry template-residual: no geometry warm start (nothing to warm), f = 0 on the
    canonical template before the first step, the template travels with the run; a run saved
    before the option (no key in fit_config.json's avatar) still loads as the free network."""
    from warpavatar.avatar import TemplateResidualGeometry
    from warpavatar.avatar.trainer import Trainer, load_run
    from warpavatar.avatar.frames import build_models, canonical_template, frame_data_from_params, resolve_params
    from warpavatar.pipeline import fit_sequence

    config = _config(geometry_warmup=300, iterations=3, checkpoint_every=3, image_every=3,
                     avatar_overrides={**SMALL, "geometry_template_residual": True})
    seq = load_sequence(seq_dir)
    head, hand = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "estimate"), head, hand)
    canon = canonical_template(head, data, "cpu")
    start = Trainer(data, config, tmp_path / "start", head=head)
    assert start.geometry_warmup_info is None and isinstance(start.avatar.geometry, TemplateResidualGeometry)
    with torch.no_grad():
        assert float(start.avatar.canonical_sdf(canon).abs().max()) < 1e-7

    trainer = fit_sequence(seq_dir, tmp_path / "run", config)
    avatar, _, info = load_run(tmp_path / "run")
    assert info["avatar"]["geometry_template_residual"] is True
    assert torch.allclose(avatar.geometry.template_vertices, avatar.normalise(canon), atol=1e-6)
    probe = canon[::40] + 0.004 * torch.randn(canon[::40].shape, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        assert torch.allclose(avatar.canonical_sdf(probe), trainer.avatar.canonical_sdf(probe), atol=1e-6)

    old = tmp_path / "old"
    fit_sequence(seq_dir, old, _config(iterations=1, checkpoint_every=1, image_every=1, avatar_overrides=FREE))
    record = json.loads((old / "fit_config.json").read_text())
    record["avatar"].pop("geometry_template_residual", None)
    (old / "fit_config.json").write_text(json.dumps(record))
    avatar, _, _ = load_run(old)
    assert not isinstance(avatar.geometry, TemplateResidualGeometry)


def test_resume_skips_the_warm_starts_and_keeps_their_records(seq_dir, tmp_path, monkeypatch):
    import json

    import warpavatar.avatar.trainer as trainer_module
    from warpavatar.avatar.frames import build_models, frame_data_from_params, resolve_params
    from warpavatar.pipeline import fit_sequence

    cfg = _config(geometry_warmup=20, prior_warmup=10, prior_warmup_samples=64, avatar_overrides=FREE)
    seq = load_sequence(seq_dir)
    head, hand = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "estimate"), head, hand)
    run = tmp_path / "run"
    first = trainer_module.Trainer(data, cfg, run, head=head)
    first.fit(stop_after=3)
    recorded = json.loads((run / "fit_config.json").read_text())
    assert recorded["geometry_warmup"]["steps"] == 20 and recorded["prior"]["warmup"]["steps"] == 10

    def must_not_run(*args, **kwargs):
        raise AssertionError("a warm start ran again on resume")

    monkeypatch.setattr(trainer_module, "warm_start_geometry", must_not_run)
    monkeypatch.setattr(trainer_module, "warm_start_blendshapes", must_not_run)
    second = fit_sequence(seq_dir, run, cfg, resume=True)
    assert second.iteration == 6
    again = json.loads((run / "fit_config.json").read_text())
    assert again["geometry_warmup"] == recorded["geometry_warmup"]
    assert again["prior"]["warmup"] == recorded["prior"]["warmup"]
    # a fresh folder with resume=True has nothing to resume: the warm starts run
    with pytest.raises(AssertionError, match="warm start ran"):
        trainer_module.Trainer(data, cfg, tmp_path / "fresh", head=head, resume=True)


def test_warm_start_fits_the_blend_shapes_to_the_prior(seq_dir, tmp_path):
    from warpavatar.avatar.trainer import Trainer
    from warpavatar.avatar.frames import build_models, frame_data_from_params, resolve_params
    from warpavatar.avatar.warm_start import warm_start_blendshapes

    seq = load_sequence(seq_dir)
    head, hand = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "ground_truth"), head, hand)
    cold = Trainer(data, _config(), tmp_path / "cold", head=head)
    before = {k: v.clone() for k, v in cold.avatar.state_dict().items()}
    r0 = warm_start_blendshapes(cold.avatar, data, steps=0)
    assert r0["relative_error"] > 0.9  # N starts near zero: ~100 % of the basis left
    warm = Trainer(data, _config(prior_warmup=150, prior_warmup_samples=128), tmp_path / "warm", head=head)
    info = warm.avatar.prior_info["warmup"]
    assert info["steps"] == 150 and info["relative_error"] < 0.8 * r0["relative_error"]
    # the reported error is the RMS of N - basis over the canonical vertices, recomputed here
    canon = head.v_template + torch.einsum("vkc,c->vk", head.shapedirs[:, :, : data.shape.shape[1]], data.shape[0])
    with torch.no_grad():
        N = warm.avatar.contact.blendshapes(warm.avatar.normalise(canon.float())[None], torch.zeros(1, dtype=torch.long))[0]
    B = warm.avatar.prior_basis.permute(1, 0, 2)
    rel0 = float(((N - B) ** 2).sum((-1, -2)).mean().sqrt() / (B**2).sum((-1, -2)).mean().sqrt())
    assert rel0 == pytest.approx(info["relative_error"], rel=0.05)  # frame 0 alone vs the mean over frames (latents ~equal)
    # only N's network moved in the contact deformer (latents and φ untouched; the geometry's
    # initial rescaling is not bit-reproducible between two builds, so it is not compared), and
    # the fit's own random draws are untouched
    after = warm.avatar.state_dict()
    for k, v in before.items():
        if k.startswith("contact.") and not k.startswith("contact.blendshape_net"):
            assert torch.equal(v, after[k]), k
    assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith("contact.blendshape_net"))
    assert torch.equal(cold.generator.get_state(), warm.generator.get_state())
    assert warm.optimizers[1].param_groups[0]["lr"] == warm.avatar.config.contact_learning_rate


def test_contact_delay_holds_the_contact_deformer(seq_dir, tmp_path):
    from warpavatar.avatar.trainer import Trainer
    from warpavatar.avatar.frames import build_models, frame_data_from_params, resolve_params

    seq = load_sequence(seq_dir)
    head, hand = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "ground_truth"), head, hand)
    tr = Trainer(data, _config(iterations=4, contact_delay=0.5, checkpoint_every=0, image_every=0), tmp_path / "run", head=head)
    init = {k: v.clone() for k, v in tr.avatar.state_dict().items()}
    tr.fit(stop_after=2)  # iterations 1-2: held
    mid = {k: v.clone() for k, v in tr.avatar.state_dict().items()}
    contact = [k for k in init if k.startswith("contact.")]
    assert contact and all(torch.equal(init[k], mid[k]) for k in contact)
    assert any(not torch.equal(init[k], mid[k]) for k in init if k.startswith("geometry."))
    assert tr.history[0]["contact"] >= 0.0 and "reg" in tr.history[0]  # still computed and logged
    tr.fit()  # iterations 3-4: the contact deformer trains
    end = tr.avatar.state_dict()
    assert any(not torch.equal(mid[k], end[k]) for k in contact)


def test_main_learning_rate_follows_the_cosine_schedule(seq_dir, tmp_path):
    """The main group's rate at each step is lr · (f + (1 − f)(1 + cos(π i / n)) / 2) (written
    out here, i the iterations done before the step): lr at the first step, falling towards
    f · lr (reached at i = n, after the last step); the contact group keeps its own rate; a run
    saved before the schedule reloads with f = 1 (the constant rate it was trained with)."""
    from warpavatar.avatar.fit_config import FitConfig
    from warpavatar.avatar.trainer import Trainer
    from warpavatar.avatar.frames import build_models, frame_data_from_params, resolve_params

    seq = load_sequence(seq_dir)
    head, hand = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "ground_truth"), head, hand)
    n, f = 4, 0.1
    tr = Trainer(data, _config(iterations=n, main_lr_final=f, checkpoint_every=0, image_every=0), tmp_path / "run", head=head)
    lr = tr.avatar.config.learning_rate
    contact_lr = tr.optimizers[1].param_groups[0]["lr"]
    used = []
    for i in range(n):
        tr.step()
        used.append(tr.optimizers[0].param_groups[0]["lr"])
        assert tr.optimizers[1].param_groups[0]["lr"] == contact_lr
    expected = [lr * (f + (1 - f) * 0.5 * (1 + np.cos(np.pi * i / n))) for i in range(n)]
    assert np.allclose(used, expected, rtol=1e-12), (used, expected)
    assert used[0] == lr and all(a > b for a, b in zip(used, used[1:])) and used[-1] < 0.25 * lr  # 0.23 lr at i = 3 of 4
    old = {k: v for k, v in _config().to_dict().items() if k != "main_lr_final"}
    assert FitConfig.from_dict(old).main_lr_final == 1.0
    assert FitConfig.from_dict(_config(main_lr_final=0.3).to_dict()).main_lr_final == 0.3


def test_contact_gate_and_the_prior_of_the_contact_kind(seq_dir, tmp_path):
    import shutil

    import trimesh

    from warpavatar.prior.chart import ChartPrior, ChartSurface, build_chart_prior
    from warpavatar.errors import UserError
    from warpavatar.avatar.trainer import Trainer
    from warpavatar.avatar.frames import build_models, contact_gate, frame_data_from_params, resolve_params

    seq = load_sequence(seq_dir)
    head, hand = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "ground_truth"), head, hand)
    # reference: trimesh's signed distance (positive inside) of the hand to each posed head
    with torch.no_grad():
        posed = head(shape=data.shape, expression=data.expression[:, : head.expression_count], pose=data.pose,
                     translation=data.translation, scale=data.scale, skinning="torch").vertices
    depth = np.array([trimesh.proximity.signed_distance(trimesh.Trimesh(posed[t].double().numpy(), head.faces.numpy(), process=False),
                                                        data.hand_vertices[t].double().numpy()).max() for t in range(data.frame_count)])
    expected = (depth > -0.002).astype(np.float32)
    assert expected.min() == 0 and expected.max() == 1  # the sequence hovers, then presses
    assert np.array_equal(contact_gate(head, data, 0.002).numpy(), expected)
    assert np.array_equal(contact_gate(head, data, None).numpy(), np.ones(data.frame_count))
    tr = Trainer(data, _config(), tmp_path / "gated", head=head)
    assert np.array_equal(tr.avatar.contact.frame_gate.numpy(), expected)
    # a gated frame carries no contact deformation whatever its latent; a pressing one does
    canon = head.v_template[None].expand(data.frame_count, -1, -1).contiguous()
    with torch.no_grad():
        tr.avatar.contact.latents.weight.normal_(0.0, 1.0)
        offsets = tr.avatar.contact_offsets(canon, data.batch(list(range(data.frame_count)), "cpu", images=False))
    norm = offsets.norm(dim=-1).amax(dim=1).numpy()
    assert np.all(norm[expected == 0] == 0.0) and np.all(norm[expected == 1] > 0.0)
    tr.write_setup()
    assert json.loads((tmp_path / "gated" / "fit_config.json").read_text())["contact_gate"] == expected.astype(int).tolist()

    # the prior of the contact's kind: a companion FILE_<kind>.npz beside the chart file
    pooled = tmp_path / "c.npz"
    shutil.copy(_CHART["path"], pooled)
    surface = ChartSurface(head.v_template.numpy(), head.faces.numpy())
    events, centres = _dent_events(head, 20, seed=5)
    build_chart_prior(events, centres, surface, n_components=16, radius=0.03, resolution=15, source="index dents").save(tmp_path / "c_index_poke.npz")
    tr = Trainer(data, _config(prior_path=str(pooled)), tmp_path / "auto", head=head)
    info = tr.avatar.prior_info
    assert info["contact_kind_used"] == "index_poke" and info["source"] == str(tmp_path / "c_index_poke.npz")
    assert info["contact_kind_evidence"]["extended"] == ["index"]  # the synthetic sequence pokes the cheek with the index
    k = tr.avatar.config.contact_components
    vertex = info["centre_vertex"]
    companion = ChartPrior.load(tmp_path / "c_index_poke.npz").at_vertex(surface, vertex)
    assert np.allclose(tr.avatar.prior_basis.numpy(), companion.basis[:k], atol=1e-6)
    tr = Trainer(data, _config(prior_path=str(pooled), prior_contact_kind="pooled"), tmp_path / "pooled", head=head)
    assert tr.avatar.prior_info["source"] == str(pooled) and tr.avatar.prior_info["contact_kind_used"] == "pooled"
    assert np.allclose(tr.avatar.prior_basis.numpy(), ChartPrior.load(pooled).at_vertex(surface, vertex).basis[:k], atol=1e-6)
    with pytest.raises(UserError, match=r"--prior-contact-kind palm_cheek: .*c_palm_cheek\.npz"):
        Trainer(data, _config(prior_path=str(pooled), prior_contact_kind="palm_cheek"), tmp_path / "x", head=head)
    with pytest.raises(UserError, match="--prior-contact-kind: expected auto, pooled or one of"):
        Trainer(data, _config(prior_path=str(pooled), prior_contact_kind="elbow"), tmp_path / "y", head=head)


def test_the_prior_mixture_component_nearest_the_contact(seq_dir, tmp_path):
    # a kind's mixture beside its chart prior: the fit places the component whose centroid is
    # nearest the tracked contact's vertex position and depth, and records which; without the
    # mixture (or with prior_mixture off) the kind's prior itself
    import shutil

    from warpavatar.avatar.frames import build_models, contact_centre, frame_data_from_params, resolve_params
    from warpavatar.avatar.trainer import Trainer
    from warpavatar.prior.chart import ChartPrior, ChartSurface, build_chart_prior
    from warpavatar.prior.mixture import ChartMixture, contact_conditions

    seq = load_sequence(seq_dir)
    head, _ = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "ground_truth"), head, build_models("right")[1])
    pooled = tmp_path / "c.npz"
    shutil.copy(_CHART["path"], pooled)
    surface = ChartSurface(head.v_template.numpy(), head.faces.numpy())
    kw = dict(n_components=16, radius=0.03, resolution=15)
    events, centres = _dent_events(head, 40, seed=5)
    build_chart_prior(events, centres, surface, source="index dents", **kw).save(tmp_path / "c_index_poke.npz")
    near = build_chart_prior(events[:20], centres[:20], surface, source="near", **kw)
    far = build_chart_prior(events[20:], centres[20:], surface, source="far", **kw)
    centre = contact_centre(head, data)
    condition = contact_conditions(head.v_template.numpy(), [centre["vertex"]], [centre["depth_m"]])[0]
    ChartMixture([far, near], np.stack([condition + [0.05, 0, 0, 0], condition + [0.001, 0, 0, 0]]), np.ones(4),
                 "index_poke").save(tmp_path / "c_index_poke_mixture.npz")
    tr = Trainer(data, _config(prior_path=str(pooled)), tmp_path / "mixed", head=head)
    info = tr.avatar.prior_info
    assert info["contact_kind_used"] == "index_poke" and info["mixture"]["component"] == 1 and info["mixture"]["components"] == 2
    assert abs(info["mixture"]["distance"] - 0.001) < 1e-9
    k = tr.avatar.config.contact_components
    assert np.allclose(tr.avatar.prior_basis.numpy(), near.at_vertex(surface, centre["vertex"]).basis[:k], atol=1e-6)
    tr = Trainer(data, _config(prior_path=str(pooled), prior_mixture=False), tmp_path / "single", head=head)
    assert tr.avatar.prior_info["mixture"] is None
    single = ChartPrior.load(tmp_path / "c_index_poke.npz").at_vertex(surface, centre["vertex"])
    assert np.allclose(tr.avatar.prior_basis.numpy(), single.basis[:k], atol=1e-6)


def test_fit_ablation_averages_seeds(seq_dir, tmp_path):
    """fit-ablation with two seeds: every (variant, seed) fitted into its own folder with that
    seed, the table's numbers the mean and sample standard deviation of the per-seed evaluations
    (recomputed here from each run's metrics.json)."""
    from warpavatar.avatar.evaluate import headline
    from warpavatar.errors import UserError
    from warpavatar.pipeline import run_fit_ablation

    with pytest.raises(UserError, match="--seeds: expected distinct seeds"):
        run_fit_ablation(seq_dir, tmp_path / "dup", gt_params=True, seeds=[1, 1])
    out = tmp_path / "abl"
    r = run_fit_ablation(seq_dir, out, iterations=3, gt_params=True, variants=["full", "no_contact_net"], seeds=[0, 1],
                         export_resolution=24, simulate=False, prior_path=_CHART["path"])
    assert [row["variant"] for row in r["rows"]] == ["full", "no_contact_net"] and r["seeds"] == [0, 1]
    for row in r["rows"]:
        per = []
        for seed in (0, 1):
            run = out / f"{row['variant']}_seed{seed}"
            assert json.loads((run / "fit_config.json").read_text())["fit"]["seed"] == seed
            per.append(headline(json.loads((run / "metrics.json").read_text())))
        assert row["per_seed"] == per
        for key in ("chamfer_mm", "contact_chamfer_mm"):
            vals = [p[key] for p in per]
            assert row["metrics"][key] == pytest.approx(np.mean(vals)) and row["spread"][key] == pytest.approx(np.std(vals, ddof=1))
        assert f"{row['metrics']['chamfer_mm']:.2f} ± {row['spread']['chamfer_mm']:.2f}" in r["table"]
    # different seeds fit differently (else the spread would say nothing)
    full = r["rows"][0]["per_seed"]
    assert full[0]["chamfer_mm"] != full[1]["chamfer_mm"]
    md = (out / "ablation.md").read_text()
    assert "mean ± standard deviation over seeds 0, 1" in md and "(full_seed0/report.md)" in md
    # the paired rows: no_contact_net − full at each seed, recomputed from the per-seed metrics
    pair = next(p for p in r["paired"] if p["variant"] == "no_contact_net" and p["metric"] == "contact_chamfer_mm")
    d = [b["contact_chamfer_mm"] - a["contact_chamfer_mm"] for a, b in zip(r["rows"][0]["per_seed"], r["rows"][1]["per_seed"])]
    assert pair["mean_difference"] == pytest.approx(np.mean(d)) and pair["wins"] + pair["ties"] + pair["losses"] == 2
    assert "Seed by seed against full" in md


def test_paired_comparison_counts_and_differences():
    """paired_comparison on hand-made per-seed metrics: differences variant − full, their mean and
    sample deviation, wins / ties / losses with the 0.005 mm tie band, missing values skipped."""
    from warpavatar.pipeline import format_paired_comparison, paired_comparison

    full = {"variant": "full", "seeds": [0, 1, 2], "per_seed": [{"contact_chamfer_mm": 1.0, "penetration_max_mm": 0.0},
                                                                {"contact_chamfer_mm": 0.8, "penetration_max_mm": 0.1},
                                                                {"contact_chamfer_mm": 0.9, "penetration_max_mm": None}]}
    other = {"variant": "no_prior", "seeds": [0, 1, 2], "per_seed": [{"contact_chamfer_mm": 1.5, "penetration_max_mm": 0.0},
                                                                     {"contact_chamfer_mm": 0.7, "penetration_max_mm": 0.0},
                                                                     {"contact_chamfer_mm": 0.903, "penetration_max_mm": 2.0}]}
    pairs = {p["metric"]: p for p in paired_comparison([full, other])}
    c = pairs["contact_chamfer_mm"]
    assert c["mean_difference"] == pytest.approx((0.5 - 0.1 + 0.003) / 3)
    assert c["std_difference"] == pytest.approx(np.std([0.5, -0.1, 0.003], ddof=1))
    assert (c["wins"], c["ties"], c["losses"]) == (1, 1, 1)
    d = [0.5, -0.1, 0.003]  # paired t = mean / (sd / sqrt(n)), sd with n - 1
    assert c["t"] == pytest.approx((sum(d) / 3) / (math.sqrt(sum((x - sum(d) / 3) ** 2 for x in d) / 2) / math.sqrt(3)))
    p = pairs["penetration_max_mm"]  # seed 2 lacks the full variant's value
    assert p["seeds"] == 2 and (p["wins"], p["ties"], p["losses"]) == (0, 1, 1)
    assert "| no_prior | contact CD | +0.13 ± 0.32 | 0.7 | 1 / 1 / 1 of 3 |" in format_paired_comparison(list(pairs.values()))
    same = dict(other, per_seed=[dict(x) for x in full["per_seed"]])  # the full variant's own values again
    assert {q["metric"]: q for q in paired_comparison([full, same])}["contact_chamfer_mm"]["t"] is None  # no spread: no t
    assert paired_comparison([other]) == []  # no reference row
    with pytest.raises(ValueError, match="seeds"):
        paired_comparison([full, dict(other, seeds=[0, 1, 3])])


def test_resume_and_eval_on_each_device(seq_dir, tmp_path, device):
    """A checkpoint written on the device resumes there (its RNG states are host tensors even
    when torch.load maps the rest to the GPU), and an exported run evaluates there (the host-side
    metrics must not meet the avatar's device tensors)."""
    from warpavatar.avatar.evaluate import evaluate_run
    from warpavatar.avatar.export import export_run
    from warpavatar.pipeline import fit_sequence

    out = tmp_path / "run"
    fit_sequence(seq_dir, out, _config(device=device, iterations=2, checkpoint_every=1), gt_params=True)
    again = fit_sequence(seq_dir, out, _config(device=device, iterations=3, checkpoint_every=1), gt_params=True, resume=True)
    assert again.iteration == 3 and [h["iteration"] for h in again.history] == [1, 2, 3]
    export_run(out, resolution=20, progress=False, device=device, video=False)
    m = evaluate_run(out, load_sequence(seq_dir), samples=2000, device=device, simulate=False)
    assert math.isfinite(m["mean"]["chamfer_mm"]) and m["deformation"]["learned_max_mm"] >= 0.0


def test_resume_from_model_pt_alone_trains_no_further(fitted, tmp_path):
    # a finished run whose checkpoints were dropped (what `run` leaves) resumes from model.pt
    import shutil

    from warpavatar.avatar.trainer import Trainer

    full_dir, full = fitted
    run = tmp_path / "finished"
    shutil.copytree(full_dir, run, ignore=shutil.ignore_patterns("checkpoints"))
    again = Trainer(full.data, _config(), run, head=full.head)
    assert again.resume()
    assert again.iteration == full.iteration == 6
    assert again.fit(resume=True) == again.history and again.timings["iterations_this_call"] == 0
    assert not (run / "checkpoints").exists()


def test_run_chain_keeps_only_the_final_model(seq_dir, tmp_path):
    from warpavatar.pipeline import run_chain

    out = tmp_path / "chain"
    info = run_chain(seq_dir, out, iterations=2, skip_track=True, export_resolution=24)
    assert (out / "fit" / "model.pt").exists() and not (out / "fit" / "checkpoints").exists()
    assert info["mean"]["template_chamfer_mm"] is not None and pathlib.Path(info["report"]).exists()
    # a rerun resumes from model.pt: no fit steps, the same model
    before = torch.load(out / "fit" / "model.pt", weights_only=True)
    run_chain(seq_dir, out, iterations=2, skip_track=True, export_resolution=24)
    after = torch.load(out / "fit" / "model.pt", weights_only=True)
    assert after["iteration"] == before["iteration"] == 2 and len(after["history"]) == 2
    assert all(torch.equal(before["model"][k], after["model"][k]) for k in before["model"])
    # a fit of other settings is refused, or (the demo's folder) fitted afresh
    from warpavatar.errors import ProvenanceMismatch

    with pytest.raises(ProvenanceMismatch, match="other settings"):
        run_chain(seq_dir, out, iterations=2, skip_track=True, export_resolution=24, depth="sensor")
    run_chain(seq_dir, out, iterations=2, skip_track=True, export_resolution=24, depth="sensor", refit_changed=True)
    assert json.loads((out / "fit" / "fit_config.json").read_text())["fit"]["depth"] == "sensor"
    assert torch.load(out / "fit" / "model.pt", weights_only=True)["iteration"] == 2


def test_run_chain_passes_the_depth_choice_to_track_and_fit(seq_dir, tmp_path):
    from warpavatar.pipeline import run_chain

    out = tmp_path / "chain_depth"
    info = run_chain(seq_dir, out, iterations=2, track_iterations=3, export_resolution=24, depth="sensor")
    fit = json.loads((out / "fit" / "fit_config.json").read_text())
    assert info["depth"] == "sensor" and fit["fit"]["depth"] == "sensor" and fit["avatar"]["depth_mode"] == "sensor"
    assert len(fit["depth_shift_mm"]) == 3
    tracked = json.loads((out / "track" / "tracked_params.json").read_text())
    assert tracked["config"]["depth_source"] == "sensor"


def test_against_template_table_names_the_lower():
    from warpavatar.avatar.evaluate import format_against_template

    mean = {"chamfer_mm": 1.0, "template_chamfer_mm": 2.0, "contact_chamfer_mm": 3.0, "template_contact_chamfer_mm": 2.5,
            "pressed_chamfer_mm": None, "template_pressed_chamfer_mm": 1.0, "contact_vertex_rms_mm": 0.5, "template_contact_vertex_rms_mm": 0.5}
    lines = format_against_template(mean).splitlines()
    assert lines[0].split() == ["fit", "posed", "template"]
    assert lines[1].split() == ["CD", "[mm]", "1.00", "2.00", "fit", "lower"]
    assert lines[2].split()[-2:] == ["template", "lower"]
    assert lines[3].split() == ["pressed", "CD", "[mm]", "–", "1.00"]
    assert lines[4].split()[-1] == "equal"
    assert format_against_template({"chamfer_mm": 1.0}) == ""
    # equal at the printed precision reads "equal", not a lead the numbers do not show
    assert format_against_template({"chamfer_mm": 6.851, "template_chamfer_mm": 6.849}).splitlines()[1].split()[-1] == "equal"


def test_depth_maps_of_the_fit_estimate_calibrated_and_sensor_placing_head_and_hand(seq_dir):
    """--depth estimate: an estimate that is any affine map of the posed template's own depth
    comes back as that depth on the face-mask pixels (and 0 elsewhere); --depth sensor keeps the
    metric maps and moves head and hand together along the rays until the template meets them;
    a sequence without the maps is one line."""
    from warpavatar.avatar.frames import build_models, calibrated_depth_estimate, frame_data_from_params, resolve_params
    from warpavatar.errors import UserError
    from warpavatar.ops.raycast import render
    from warpavatar.tracking.tracker import pose_models

    seq = load_sequence(seq_dir)
    head, hand = build_models("right")
    params = resolve_params(seq, "estimate")
    with torch.no_grad():
        face, _ = pose_models(head, hand, params)
        z = render([(face["vertices"].float(), head.faces)], list(seq.cameras)).depth
    estimate = torch.where(z > 0, 2.5 * z + 0.3, torch.full_like(z, 5.0))  # a background value off the line
    got = calibrated_depth_estimate(head, hand, seq, params, estimate)
    mask = torch.from_numpy(np.asarray(seq.face_masks, dtype=bool))
    face_px = mask & (z > 0)
    assert int(face_px.sum()) > 30 and torch.all(got[~mask] == 0)
    # the mask's pixels beyond the template's silhouette pull the fit a little off; on the template's own pixels within 1 mm
    assert float((got[face_px] - z[face_px]).abs().median()) < 1e-3
    data = frame_data_from_params(seq, params, head, hand, depth="sensor")
    assert torch.equal(data.depth, torch.from_numpy(np.asarray(seq.depth, dtype=np.float32)))
    # sensor depth places head and hand together: the moved template meets the maps on the face pixels
    from warpavatar.avatar.frames import placed_by_sensor_depth

    # the estimates of this sequence are noise-free: move head and hand 2 cm back, as tracking might
    off = {part: {k: (np.array(v, dtype=np.float64) if np.ndim(v) else v) for k, v in params[part].items()} for part in ("face", "hand")}
    for part in ("face", "hand"):
        off[part]["translation"][:, 2] += 0.02
    moved, shift = placed_by_sensor_depth(head, hand, seq, off, data.depth)
    assert np.all(np.abs(np.abs(shift) - 0.02) < 0.004), shift  # camera z: the synthetic camera looks along world -z
    with torch.no_grad():
        face, hand1 = pose_models(head, hand, off)
        face2, hand2 = pose_models(head, hand, moved)
        z2 = render([(face2["vertices"].float(), head.faces)], list(seq.cameras)).depth
    both = mask & (z2 > 0) & (data.depth > 0)
    for t in range(seq.frame_count):
        assert float((data.depth[t][both[t]] - z2[t][both[t]]).median().abs()) < 1e-3, t
    # the hand moved with the head: the same displacement for every vertex of both
    d_face = (face2["vertices"] - face["vertices"]).double()
    d_hand = (hand2["vertices"] - hand1["vertices"]).double()
    assert torch.allclose(d_face, d_face[:, :1].expand_as(d_face), atol=1e-5) and torch.allclose(d_hand, d_face[:, :1].expand_as(d_hand), atol=1e-5)
    bare = dataclasses.replace(seq, depth=None)
    with pytest.raises(UserError, match="no depth/ maps"):
        frame_data_from_params(bare, params, head, hand, depth="sensor")


def test_time_to_quality_reads_the_first_time_every_target_is_met():
    # the time-to-quality bench's bookkeeping (warpavatar.bench.time_to_quality): the first point
    # at which both CDs reach the reference's final values, and the table's ratio of those times
    from warpavatar.bench.time_to_quality import format_table, psnr, score_frames, time_to

    assert score_frames(24, 7, 4) == [0, 7, 15, 23] and score_frames(3, 2, 4) == [0, 1, 2] and score_frames(24, 5, 1) == [5]

    def point(t, cd, contact):
        return {"train_s": t, "steps": 10 * t, "chamfer_mm": cd, "contact_chamfer_mm": contact, "aligned_chamfer_mm": cd,
                "aligned_contact_chamfer_mm": contact, "psnr_db": 20.0}

    ref = {"variant": "full", "minutes": 4, "steps_per_s": 10.0,
           "curve": [point(60, 3.0, 2.0), point(120, 2.0, 1.5), point(240, 1.5, 1.0)]}
    new = {"variant": "full-hashgrid", "minutes": 1, "steps_per_s": 8.0,
           "curve": [point(20, 1.4, 1.2), point(40, 1.5, 0.9), point(60, 1.2, 0.8)]}
    assert time_to(ref["curve"], {"chamfer_mm": 1.5, "contact_chamfer_mm": 1.0}) == 240
    assert time_to(new["curve"], {"chamfer_mm": 1.5, "contact_chamfer_mm": 1.0}) == 40  # 20 s: contact not yet
    assert time_to(new["curve"], {"chamfer_mm": 1.0}) is None
    assert time_to([{"train_s": 5, "chamfer_mm": None}], {"chamfer_mm": 9.0}) is None
    table = format_table([ref, new])
    assert "| full | 4 | 10.00 | 1.50 | 1.00 |" in table and "| 40 s | 6.00× |" in table
    assert psnr(np.zeros((2, 2, 3)), np.full((2, 2, 3), 0.1)) == pytest.approx(20.0)
    wrong_corner = np.zeros((2, 2, 3))
    wrong_corner[0, 0] = 1.0
    mask = np.array([[False, True], [True, True]])
    assert psnr(wrong_corner, np.zeros((2, 2, 3)), mask) == float("inf") and psnr(wrong_corner, np.zeros((2, 2, 3))) < 10


def test_time_to_quality_continues_a_stopped_variant_where_it_stopped(tmp_path, monkeypatch, seq_dir):
    # the bench's state across calls (GPU calls are shorter than the reference's run): a variant
    # interrupted after its first scoring keeps that scoring, and the next call continues its
    # clock and its steps from the checkpoint; a finished variant is read back, not retrained
    from warpavatar.bench import time_to_quality as ttq
    from warpavatar.errors import UserError

    monkeypatch.setitem(ttq.VARIANTS, "tiny-cold", ("tiny", {}, {"geometry_warmup": 0, "prior_warmup": 0}))
    seq_path = seq_dir
    seq = load_sequence(seq_path)
    run = dict(minutes=0.05, evals=2, device="cpu", export_resolution=20, score_count=1)

    class Interrupted(Exception):
        pass

    def stop_after_first(line):
        raise Interrupted(line)

    with pytest.raises(Interrupted):
        ttq.run_variant("tiny-cold", seq, seq_path, tmp_path / "runs", log=stop_after_first, **run)
    state_file = tmp_path / "runs" / "tiny-cold" / "ttq_state.json"
    first = json.loads(state_file.read_text())
    assert len(first["curve"]) == 1 and not first["done"] and first["trained"] >= 1.5
    # a scoring that would outlast the call's deadline (judged by the last one's length) is left
    # to the next call, which scores at once
    slow = {**first, "curve": [{**first["curve"][0], "score_s": 1e9}]}
    state_file.write_text(json.dumps(slow))
    lines = []
    with pytest.raises(ttq.TimeLimitReached):
        ttq.run_variant("tiny-cold", seq, seq_path, tmp_path / "runs", log=lines.append, deadline=time.perf_counter() + 1e6, **run)
    held = json.loads(state_file.read_text())
    assert "continuing at" in lines[0] and len(held["curve"]) == 1 and held["trained"] >= 3.0
    state_file.write_text(json.dumps({**held, "curve": first["curve"]}))
    result = ttq.run_variant("tiny-cold", seq, seq_path, tmp_path / "runs", log=lines.append, **run)
    assert result["curve"][0] == first["curve"][0] and len(result["curve"]) == 2
    assert result["curve"][1]["train_s"] == round(held["trained"], 2) and result["curve"][1]["steps"] > first["curve"][0]["steps"]
    assert not list((tmp_path / "runs" / "tiny-cold" / "checkpoints").glob("ckpt_*.pt"))

    def no_training(*args, **kwargs):
        raise AssertionError("a finished variant was trained again")

    monkeypatch.setattr("warpavatar.avatar.trainer.Trainer.__init__", no_training)
    assert ttq.run_variant("tiny-cold", seq, seq_path, tmp_path / "runs", log=lines.append, **run) == result
    with pytest.raises(UserError, match="started for 0.05 min"):
        ttq.run_variant("tiny-cold", seq, seq_path, tmp_path / "runs", **{**run, "minutes": 0.1})


def test_fit_bench_reference_step_takes_every_march_option():
    # bench fit times the step against a copy of the march before its speed-ups, called with the
    # library's keyword arguments: it must accept each (march_refine once crashed `bench fit`)
    from warpavatar.bench.fit_step import _step_before, _trainer

    trainer = _trainer("cpu", None, 32, preset="tiny", overrides={"march_refine": 4, "secant_steps": 2})
    with _step_before():
        logs = trainer.step()
    assert math.isfinite(logs["total"]) and trainer.iteration == 1
