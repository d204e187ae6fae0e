"""Detector landmark embeddings (warpavatar.models.landmark_embedding) and their calibration
(warpavatar.data.landmark_calibration).

References: known surface points of a posed head projected through a camera (the ray cast must
return their triangles and barycentrics; pooling noisy hits must return the points), trimesh's
closest-point query for "on the surface", and the sequence layouts the tracker reads.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from warpavatar.camera import PinholeCamera
from warpavatar.data.landmark_calibration import embedding_from_hits, surface_hits
from warpavatar.errors import UserError
from warpavatar.models.landmark_embedding import MEDIAPIPE_LAYOUT, for_face_landmarks, load_embedding, save_embedding
from warpavatar.models.procedural_head import build_procedural_head


def _posed_head(rotation, translation):
    """The template turned by axis-angle ``rotation`` and moved by ``translation`` (world), and the map."""
    import cv2

    head = build_procedural_head()
    R = cv2.Rodrigues(np.asarray(rotation, dtype=np.float64))[0]
    V = head.v_template.double().numpy() @ R.T + translation
    return head, V


def _camera():
    # OpenCV camera 0.5 m in front of the face (+z of the head), looking back at it: y down, z forward
    R = np.diag([1.0, -1.0, -1.0])
    return PinholeCamera(fx=500.0, fy=500.0, cx=128.0, cy=128.0, width=256, height=256, R=R, t=np.array([0.0, 0.0, 0.5]))


def test_surface_hits_return_the_projected_surface_points():
    head, V = _posed_head([0.1, -0.2, 0.05], np.array([0.003, -0.01, 0.0]))
    F = head.faces.numpy()
    cam = _camera()
    lf, lb = head.landmark_faces.numpy(), head.landmark_bary.double().numpy()
    inner = np.arange(17, 68)  # frontal points: visible from the camera
    X = (V[F[lf[inner]]] * lb[inner][:, :, None]).sum(1)
    uv = cam.project(torch.as_tensor(X))[0].numpy()
    uv = np.concatenate([uv, [[np.nan, np.nan], [5.0, 5.0]]])  # no point; a ray that misses the head
    tri, bary = surface_hits(uv, cam, V, F)
    hit = (V[F[tri[: len(inner)]]] * bary[: len(inner), :, None]).sum(1)
    assert np.abs(hit - X).max() < 1e-6
    assert tri[-2] == -1 and tri[-1] == -1


def test_pooled_hits_recover_known_points_and_keep_rare_ones():
    head = build_procedural_head()
    V, F = head.v_template.double().numpy(), head.faces.numpy()
    lf, lb = head.landmark_faces.numpy(), head.landmark_bary.double().numpy()
    rng = np.random.default_rng(0)
    # the "detector" sees each landmark on a neighbouring triangle of the default one (a known
    # shift), with per-frame jitter of a triangle or so, and landmark 5 in 2 frames only
    target_tri = np.array([F.shape[0] - 1 - k * 7 if k % 3 == 0 else lf[k] for k in range(68)])
    target_bary = np.full((68, 3), 1.0 / 3.0)
    target = (V[F[target_tri]] * target_bary[:, :, None]).sum(1)
    N = 40
    tris = np.repeat(target_tri[None], N, 0)
    barys = np.clip(target_bary[None] + rng.normal(0, 0.05, (N, 68, 3)), 0.01, None)
    barys /= barys.sum(-1, keepdims=True)
    tris[2:, 5] = -1
    res = embedding_from_hits(tris, barys, V, F, lf, lb, min_hits=5)
    got = (V[F[res["faces"]]] * res["bary"][:, :, None]).sum(1)
    keep = np.arange(68) != 5
    assert np.linalg.norm(got - target, axis=1)[keep].max() < 5e-4  # 0.5 mm: the pooled median of the jittered hits
    assert res["faces"][5] == lf[5] and np.allclose(res["bary"][5], lb[5]) and res["count"][5] == 2
    assert np.allclose(res["bary"].sum(1), 1.0) and (res["bary"] >= 0).all()
    default = (V[F[lf]] * lb[:, :, None]).sum(1)
    assert np.allclose(res["shift_m"], got - default)


def test_the_shipped_mediapipe_embedding_lies_on_the_head_near_its_features():
    import trimesh

    head = build_procedural_head()
    mp = for_face_landmarks(head, MEDIAPIPE_LAYOUT)
    assert mp is not head and mp.landmark_faces.shape == head.landmark_faces.shape
    V, F = head.v_template.double().numpy(), head.faces.numpy()

    def points(model):
        return (V[F[model.landmark_faces.numpy()]] * model.landmark_bary.double().numpy()[:, :, None]).sum(1)

    old, new = points(head), points(mp)
    _, dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh(V, F, process=False), new)
    assert dist.max() < 1e-6
    shift = np.linalg.norm(new - old, axis=1)
    # the detector's points are not the model's (the embedding is calibrated, not a copy) but sit on
    # the same features: the inner face's within a centimetre and a half
    assert np.median(shift[17:]) > 5e-4 and shift[17:].max() < 0.015, np.round(shift * 1000, 1)
    # the head itself is untouched, and other layouts and models keep their embedding
    assert torch.equal(head.landmark_faces, build_procedural_head().landmark_faces)
    assert for_face_landmarks(head, "ibug68") is head and for_face_landmarks(head, None) is head
    head.name = "flame"
    assert for_face_landmarks(head, MEDIAPIPE_LAYOUT) is head


def test_embedding_files_round_trip_and_bad_ones_are_refused(tmp_path):
    faces, bary = np.arange(68), np.full((68, 3), 1.0 / 3.0)
    save_embedding(tmp_path / "e.npz", faces, bary, {"command": "test"})
    f2, b2, info = load_embedding(tmp_path / "e.npz", face_count=100, landmark_count=68)
    assert np.array_equal(f2, faces) and np.allclose(b2, bary) and info == {"command": "test"}
    with pytest.raises(UserError, match=r"expected landmark_faces \[51\].*got \[68\]"):
        load_embedding(tmp_path / "e.npz", face_count=100, landmark_count=51)
    with pytest.raises(UserError, match="triangle ids in 0..49"):
        load_embedding(tmp_path / "e.npz", face_count=50, landmark_count=68)
    save_embedding(tmp_path / "b.npz", faces, bary * 2.0, {})
    with pytest.raises(UserError, match="barycentric rows"):
        load_embedding(tmp_path / "b.npz", face_count=100, landmark_count=68)


def test_tracking_fits_a_preprocessed_sequence_with_the_detector_embedding():
    from warpavatar.data.sequence import Sequence
    from warpavatar.tracking.outputs import models_for_sequence

    def sequence(**meta):
        return Sequence(images=np.zeros((1, 8, 8, 3), np.uint8), face_masks=np.zeros((1, 8, 8), bool), cameras=[_camera()],
                        frame_names=["0"], meta=meta)

    default = build_procedural_head()
    assert not torch.equal(models_for_sequence(sequence(landmarks={"face": MEDIAPIPE_LAYOUT}), "cpu")[0].landmark_faces, default.landmark_faces)
    assert torch.equal(models_for_sequence(sequence(landmarks={"face": "ibug68"}), "cpu")[0].landmark_faces, default.landmark_faces)
    assert torch.equal(models_for_sequence(sequence(), "cpu")[0].landmark_faces, default.landmark_faces)


def test_calibration_command_writes_an_embedding_and_a_report(tmp_path):
    # the whole command at its smallest: one sequence of 3 frames (MediaPipe on synthetic frames);
    # with min hits of 5, every landmark keeps the model's point, and the files say so
    from warpavatar.data.landmark_calibration import main

    out, report = tmp_path / "e.npz", tmp_path / "report"
    assert main(["--seeds", "1", "--kinds", "two_finger_press", "--frames", "3", "--out", str(out), "--report", str(report)]) == 0
    head = build_procedural_head()
    faces, bary, info = load_embedding(out, face_count=head.faces.shape[0], landmark_count=68)
    assert info["frames"] == 3 and info["seeds"] == [1] and len(info["hits"]) == 68 and max(info["hits"]) <= 3
    assert np.array_equal(faces, head.landmark_faces.numpy())
    text = (report / "report.md").read_text()
    assert text.count("\n| ") == 69 and (report / "embedding.png").is_file()
    assert main(["--seeds", "1", "--frames", "0", "--out", str(tmp_path / "x.npz")]) == 2
    assert not (tmp_path / "x.npz").exists()
