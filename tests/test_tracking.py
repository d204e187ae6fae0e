"""Hand-face tracking: each loss term against brute force, the evidence gate, the tracker on a tiny
synthetic sequence, and the CLI."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from warpavatar.tracking.tracker import HandFaceTracker, config_preset, calibrate_depth_estimate, contact_evidence, evaluate_tracking, landmark_loss, penetration_loss, smoothness_loss, TrackingConfig


# ------------------------------------------------------------------------------------------
# loss terms


def test_landmark_loss_matches_brute_force_and_descends():
    torch.manual_seed(0)
    proj = torch.rand(3, 5, 2, dtype=torch.float64) * 64
    det = torch.rand(3, 5, 2, dtype=torch.float64) * 64
    det[0, 1] = float("nan")
    det[2, 4, 0] = float("nan")
    proj.requires_grad_(True)
    loss = landmark_loss(proj, det, 64.0)
    total, n = 0.0, 0
    for t in range(3):
        for i in range(5):
            if np.isfinite(det[t, i].numpy()).all():
                total += (((proj[t, i] - det[t, i]) / 64.0) ** 2).sum().item()
                n += 1
    assert loss.item() == pytest.approx(total / n, rel=1e-12)
    loss.backward()
    assert proj.grad[0, 1].abs().sum() == 0 and proj.grad[2, 4].abs().sum() == 0  # undetected: no pull
    # the tracker's unit: pixels of a 256-px image, i.e. the same loss times (256)²
    assert landmark_loss(proj, det, 64.0, reference=256.0).item() == pytest.approx(total / n * 256.0**2, rel=1e-12)
    with torch.no_grad():  # a small step against the gradient lowers the loss
        assert landmark_loss(proj - 100.0 * proj.grad, det, 64.0) < loss


def test_smoothness_loss_matches_brute_force_and_gradient_straightens():
    x = torch.tensor([[0.0, 1.0], [1.0, 0.5], [3.0, 0.0], [2.0, 2.0]], dtype=torch.float64, requires_grad=True)
    y = torch.tensor([[0.0], [2.0], [1.0]], dtype=torch.float64)
    xs = x.detach().numpy()
    ref = np.mean([((xs[t + 1] - 2 * xs[t] + xs[t - 1]) ** 2).sum() for t in (1, 2)])
    ys = y.numpy()
    ref += ((ys[2] - 2 * ys[1] + ys[0]) ** 2).sum()
    loss = smoothness_loss(x, y)
    assert loss.item() == pytest.approx(ref, rel=1e-12)
    loss.backward()
    # frame 2 sticks out above the line through frames 1 and 3 in dim 0: the descent moves it down
    assert x.grad[2, 0] > 0
    assert smoothness_loss(torch.zeros(2, 3)).item() == 0.0  # T < 3: nothing to smooth


def _box(half=0.05):
    import trimesh

    m = trimesh.creation.box(extents=(2 * half,) * 3)
    return torch.as_tensor(m.vertices, dtype=torch.float32), torch.as_tensor(m.faces, dtype=torch.long)


def test_penetration_loss_against_analytic_box(device):
    v, f = _box(0.05)
    v, f = v.to(device), f.to(device)
    # points inside at depths 1 cm and 2 cm below the +x face, and one outside
    pts = torch.tensor([[[0.04, 0.0, 0.0], [0.03, 0.01, -0.005], [0.08, 0.0, 0.0]]], device=device, requires_grad=True)
    loss = penetration_loss(pts, v[None], f)
    assert loss.item() == pytest.approx(0.01**2 + 0.02**2, rel=1e-3)
    loss.backward()
    g = pts.grad[0].cpu()
    assert g[0, 0] < 0 and g[1, 0] < 0  # descent pushes the buried points out through +x
    assert g[2].abs().sum() == 0
    assert g[1, 0].item() == pytest.approx(-2 * 0.02, rel=1e-3)


class _Seq:  # the few fields contact_evidence reads
    def __init__(self, face, hand, est):
        self.face_masks, self.hand_masks, self.depth_estimate = face, hand, est


def test_contact_evidence_gates_on_adjacency_and_depth():
    T, H, W = 2, 32, 32
    face = np.zeros((T, H, W), bool)
    face[:, 4:28, 4:28] = True
    hand = np.zeros((T, H, W), bool)
    hand[:, 10:16, 10:16] = True
    face &= ~hand
    render_depth = np.where(face, 0.60, 0.0).astype(np.float32)
    # estimate = 2·depth + 1 (unknown affine); frame 0 hand 5 mm in front, frame 1 8 cm in front
    metric = np.where(face, 0.60, 0.0)
    metric[0][hand[0]] = 0.595
    metric[1][hand[1]] = 0.52
    est = (2.0 * metric + 1.0).astype(np.float32)
    tips = np.full((T, 5, 2), np.nan)
    tips[:, 0] = (12.5, 12.5)  # on the hand, next to the face
    tips[:, 1] = (1.0, 1.0)  # far from both masks
    gate = contact_evidence(_Seq(face, hand, est), tips, render_depth, face, TrackingConfig(contact_window=0.15))
    assert gate[0].tolist() == [True, False, False, False, False]
    assert gate[1].tolist() == [False] * 5


def test_calibrate_depth_estimate_recovers_the_affine_map():
    from types import SimpleNamespace

    rng = np.random.default_rng(0)
    T, H, W = 2, 16, 16
    z = torch.as_tensor(0.5 + 0.1 * rng.random((T, H, W)), dtype=torch.float32)
    mask = torch.zeros(T, H, W, dtype=torch.bool)
    mask[:, 2:14, 3:12] = True
    a, b = np.array([0.7, 1.6]), np.array([-0.2, 0.05])
    est = (torch.as_tensor((z.numpy() - b[:, None, None]) / a[:, None, None], dtype=torch.float32))
    est_bad = est.clone()
    est_bad[:, 0, 0] = 100.0  # outside the selected pixels: ignored
    coef = calibrate_depth_estimate(SimpleNamespace(depth=z, mask=mask), est_bad, torch.ones_like(mask))
    np.testing.assert_allclose(coef.numpy(), np.stack([a, b], 1), rtol=1e-3, atol=1e-4)
    assert calibrate_depth_estimate(SimpleNamespace(depth=z, mask=mask), est, torch.zeros_like(mask)) is None


# ------------------------------------------------------------------------------------------
# the tracker on a tiny synthetic sequence


@pytest.fixture(scope="module")
def tiny_sequence():
    from warpavatar.data.subject import make_subject
    from warpavatar.data.synth import generate_sequence

    return generate_sequence(make_subject(3), "index_cheek", frames=4, resolution=64, seed=1)


@pytest.fixture(scope="module")
def models(tiny_sequence):
    from warpavatar.models.procedural_hand import build_procedural_hand
    from warpavatar.models.procedural_head import build_procedural_head

    return build_procedural_head(), build_procedural_hand(side=tiny_sequence.ground_truth.hand_side)


@pytest.fixture(scope="module")
def tiny_runs(tiny_sequence, models):
    head, hand = models
    runs = {}
    for preset in ("landmarks", "full"):
        cfg = config_preset(preset, iterations_stage1=15, iterations_stage2=30)
        res = HandFaceTracker(head, hand, cfg).track(tiny_sequence)
        runs[preset] = (res, evaluate_tracking(res, tiny_sequence, head, hand))
    return runs


@pytest.mark.parametrize("parametrisation", ["ray", "world"])
def test_tracker_without_iterations_returns_the_initial_estimate(tiny_sequence, models, parametrisation):
    head, hand = models
    cfg = config_preset("full", iterations_stage1=0, iterations_stage2=0, hand_translation=parametrisation)
    res = HandFaceTracker(head, hand, cfg).track(tiny_sequence)
    est = tiny_sequence.estimate["hand"]
    np.testing.assert_allclose(res.params["hand"]["translation"], est["translation"], atol=1e-5)
    np.testing.assert_allclose(res.params["face"]["translation"], tiny_sequence.estimate["face"]["translation"], atol=1e-6)


def test_tracker_improves_on_initial(tiny_runs, models):
    _, hand = models
    lo, hi = hand.pose_lower[3:].numpy(), hand.pose_upper[3:].numpy()
    for res, _ in tiny_runs.values():
        assert res.face_vertices.shape[0] == 4 and np.isfinite(res.hand_vertices).all()
        assert (res.params["hand"]["pose"] >= lo - 1e-6).all() and (res.params["hand"]["pose"] <= hi + 1e-6).all()
    res, ev = tiny_runs["landmarks"]
    assert ev["summary"]["mean_landmark_px"] < ev["initial"]["mean_landmark_px"]
    assert ev["summary"]["median_relative_translation_mm"] < ev["initial"]["median_relative_translation_mm"]
    assert res.history["total"][-1] < res.history["total"][0]


def test_full_method_removes_penetration(tiny_runs):
    # no deeper than landmarks alone where those cut into the face, and below a millimetre where
    # they do not (the contact term pulls the hand onto the skin): measured on this sequence with
    # the hand's back turned toward the camera, full 0.65 mm / landmarks 0.0 mm; with the back
    # up (before 2026-12-22) full 0.83 / landmarks 1.72
    full, lmk = tiny_runs["full"][1]["summary"], tiny_runs["landmarks"][1]["summary"]
    assert full["median_max_penetration_mm"] <= min(2.0, max(1.0, lmk["median_max_penetration_mm"] + 1e-9))


def test_full_method_beats_landmarks_only(tiny_runs):
    full, lmk = tiny_runs["full"][1]["summary"], tiny_runs["landmarks"][1]["summary"]
    init = tiny_runs["full"][1]["initial"]
    assert full["mean_landmark_px"] < init["mean_landmark_px"]
    # the depth-fit extension places the hand along its viewing ray, which landmarks alone cannot
    assert full["median_relative_translation_mm"] < lmk["median_relative_translation_mm"]


# ------------------------------------------------------------------------------------------
# CLI


def _save(seq, path):
    from warpavatar.data.sequence import save_sequence

    save_sequence(seq, path, contact_sheet=False)


def test_sequence_round_trip_keeps_hidden_landmarks(tiny_sequence, tmp_path):
    from warpavatar.data.sequence import load_sequence

    seq = tiny_sequence
    hidden_face = ~np.isfinite(seq.landmarks_face).all(-1)
    hidden_hand = ~np.isfinite(seq.landmarks_hand).all(-1)
    seq_dir = tmp_path / "seq"
    _save(seq, seq_dir)
    data = json.loads((seq_dir / "sequence.json").read_text())
    if not hidden_hand.any():  # make sure the file has an undetected point in both spellings
        data["frames"][0]["landmarks"]["hand"][3] = None
        hidden_hand[0, 3] = True
    data["frames"][0]["landmarks"]["face"][5] = [None, None]  # the older writer's spelling
    hidden_face[0, 5] = True
    (seq_dir / "sequence.json").write_text(json.dumps(data))
    back = load_sequence(seq_dir)
    assert (~np.isfinite(back.landmarks_face).all(-1) == hidden_face).all()
    assert (~np.isfinite(back.landmarks_hand).all(-1) == hidden_hand).all()
    keep = ~hidden_face
    np.testing.assert_allclose(back.landmarks_face[keep], seq.landmarks_face[keep], atol=1e-4)


def test_saved_sequence_writes_null_for_an_undetected_point(tiny_sequence, tmp_path):
    seq = tiny_sequence
    seq.landmarks_hand = seq.landmarks_hand.copy()
    saved = seq.landmarks_hand[1, 7].copy()
    seq.landmarks_hand[1, 7] = np.nan
    try:
        _save(seq, tmp_path / "seq")
    finally:
        seq.landmarks_hand[1, 7] = saved
    data = json.loads((tmp_path / "seq" / "sequence.json").read_text())
    assert data["frames"][1]["landmarks"]["hand"][7] is None


def test_cli_track_writes_documented_files(tiny_sequence, tmp_path, capsys):
    from warpavatar.cli import main

    seq_dir = tmp_path / "seq"
    _save(tiny_sequence, seq_dir)
    out = tmp_path / "out"
    assert main(["track", str(seq_dir), "--out", str(out), "--iterations", "6"]) == 0
    for name in ("tracked_params.json", "loss_curve.png", "overlay.mp4", "metrics.json"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert sorted(p.name for p in (out / "overlays").iterdir()) == [f"{n}.png" for n in tiny_sequence.frame_names]
    from warpavatar.tracking.outputs import load_tracked_params

    tp = load_tracked_params(out / "tracked_params.json")
    assert tp["face"]["pose"].shape == (4, 15) and tp["hand"]["pose"].shape == (4, 45)
    assert "track [" in capsys.readouterr().err  # the progress bar


def test_tracked_params_file_is_the_same_bytes_under_any_hash_seed(tiny_sequence, tmp_path):
    # a fit's resume compares the tracked file's sha256, so two trackings of one sequence must
    # write the same bytes; the loss history's key order once followed a set's, which changes
    # with PYTHONHASHSEED (every `make demo` rerun then refused to resume its fit)
    import hashlib
    import os
    import subprocess
    import sys

    seq_dir = tmp_path / "seq"
    _save(tiny_sequence, seq_dir)
    digests = []
    for seed in ("1", "2"):
        out = tmp_path / f"out{seed}"
        env = {**os.environ, "PYTHONHASHSEED": seed}
        r = subprocess.run([sys.executable, "-m", "warpavatar.cli", "track", str(seq_dir), "--out", str(out), "--iterations", "6",
                            "--no-video"], capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr
        digests.append(hashlib.sha256((out / "tracked_params.json").read_bytes()).hexdigest())
    assert digests[0] == digests[1]


def test_cli_track_malformed_sequence_one_line_exit_2(tmp_path, capsys):
    from warpavatar.cli import main

    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "sequence.json").write_text("{not json")
    assert main(["track", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("warpavatar track: error:") and "\n" not in err
    assert main(["track", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2


def test_sensor_depth_places_the_face_along_its_rays(tiny_sequence, models, tiny_runs):
    """--depth sensor: the metric depth/ maps fix the head's distance, which landmarks and a
    monocular estimate leave to the initial guess (the emulated estimates carry a depth bias)."""
    head, hand = models
    cfg = config_preset("full", iterations_stage1=15, iterations_stage2=30, depth_source="sensor")
    res = HandFaceTracker(head, hand, cfg).track(tiny_sequence)
    truth = np.asarray(tiny_sequence.ground_truth.face["translation"])
    R = np.stack([np.asarray(c.R) for c in tiny_sequence.cameras])

    def depth_error_mm(params):
        d = np.asarray(params["face"]["translation"]) - truth  # the same head shape and scale about the root: compare translations
        return 1000.0 * np.median(np.abs(np.einsum("tj,tj->t", R[:, 2], d)))

    with_sensor, with_estimate = depth_error_mm(res.params), depth_error_mm(tiny_runs["full"][0].params)
    assert with_sensor < 0.5 * with_estimate and with_sensor < 3.0, (with_sensor, with_estimate)
    assert "depth_fit_face" in res.history
    from warpavatar.errors import UserError

    bare = dataclasses.replace(tiny_sequence, depth=None)
    with pytest.raises(UserError, match="no depth/ maps"):
        HandFaceTracker(head, hand, cfg).track(bare)
