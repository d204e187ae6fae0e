"""Sequence folder format (warpavatar.data.sequence) and the IMavatar importer (warpavatar.data.importers).

Small hand-made sequences (random arrays, trimesh icospheres as meshes), saved, loaded and
compared field by field; malformed folders must fail with a UserError naming the file or field.
The importer is checked against the IMavatar camera model written out by hand (camera looking
along −z, negated fx, normalised intrinsics).
"""

import json
import os
import shutil

import cv2
import numpy as np
import pytest
import torch
import trimesh

from warpavatar.camera import PinholeCamera
from warpavatar.errors import UserError
from warpavatar.data.importers import import_imavatar
from warpavatar.data.sequence import GroundTruth, Sequence, load_sequence, save_sequence

T, H, W = 2, 8, 10


def _sequence(rng, with_gt=True):
    face = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    hand = trimesh.creation.icosphere(subdivisions=0, radius=0.03)
    V, Vh = len(face.vertices), len(hand.vertices)
    lf = rng.uniform(0, W, (T, 68, 2))
    lf[0, 3] = np.nan
    lh = rng.uniform(0, W, (T, 21, 2))
    lh[1, :5] = np.nan
    cams = [PinholeCamera.look_at((0.0, 0.0, 0.5 + 0.1 * t), (0, 0, 0), width=W, height=H, fx=12.0) for t in range(T)]
    gt = None
    if with_gt:
        gt = GroundTruth(
            face={"shape": rng.normal(size=5), "expression": rng.normal(size=(T, 4)), "pose": rng.normal(size=(T, 15)), "translation": rng.normal(size=(T, 3))},
            hand={"shape": rng.normal(size=3), "rotation": rng.normal(size=(T, 3)), "pose": rng.normal(size=(T, 45)), "translation": rng.normal(size=(T, 3))},
            hand_side="left",
            face_vertices=(face.vertices[None] + rng.normal(scale=1e-3, size=(T, V, 3))).astype(np.float32),
            face_faces=np.asarray(face.faces, dtype=np.int64),
            hand_vertices=(hand.vertices[None] + rng.normal(scale=1e-3, size=(T, Vh, 3))).astype(np.float32),
            hand_faces=np.asarray(hand.faces, dtype=np.int64),
            contact=rng.normal(scale=1e-3, size=(T, V, 3)).astype(np.float32),
            landmarks_face_3d=rng.normal(size=(T, 68, 3)),
            landmarks_face_2d=rng.normal(size=(T, 68, 2)),
            visibility_face=rng.random((T, 68)) > 0.3,
            landmarks_hand_3d=rng.normal(size=(T, 21, 3)),
            landmarks_hand_2d=rng.normal(size=(T, 21, 2)),
            visibility_hand=rng.random((T, 21)) > 0.3,
            depth_estimate_model={"scale": [1.5, 1.4], "shift_m": [0.1, 0.2]},
            models={"face": "f", "hand": "h"},
        )
    depth = rng.uniform(0.4, 0.8, (T, H, W)).astype(np.float32)
    face_masks = rng.random((T, H, W)) > 0.5
    hand_masks = ~face_masks & (rng.random((T, H, W)) > 0.5)
    depth[~(face_masks | hand_masks)] = 0.0
    return Sequence(
        images=rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
        face_masks=face_masks,
        cameras=cams,
        frame_names=[f"{t:05d}" for t in range(T)],
        hand_masks=hand_masks,
        depth=depth,
        depth_estimate=rng.normal(size=(T, H, W)).astype(np.float32),
        normals=rng.normal(size=(T, H, W, 3)).astype(np.float32),
        landmarks_face=lf,
        landmarks_hand=lh,
        estimate={
            "face": {"shape": rng.normal(size=5), "expression": rng.normal(size=(T, 4)), "pose": rng.normal(size=(T, 15)), "translation": rng.normal(size=(T, 3))},
            "hand": {"shape": rng.normal(size=3), "rotation": rng.normal(size=(T, 3)), "pose": rng.normal(size=(T, 45)), "translation": rng.normal(size=(T, 3))},
        },
        ground_truth=gt,
        meta={"name": "tiny", "kind": "test"},
    )


@pytest.fixture()
def saved(tmp_path):
    seq = _sequence(np.random.default_rng(0))
    path = save_sequence(seq, tmp_path / "seq")
    return seq, path


def _same_params(a: dict, b: dict):
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_allclose(np.asarray(b[k]), np.asarray(a[k]), rtol=0, atol=1e-12, err_msg=k)


def test_round_trip_every_field(saved):
    seq, path = saved
    back = load_sequence(path)
    np.testing.assert_array_equal(back.images, seq.images)
    np.testing.assert_array_equal(back.face_masks, seq.face_masks)
    np.testing.assert_array_equal(back.hand_masks, seq.hand_masks)
    for name in ("depth", "depth_estimate", "normals"):
        np.testing.assert_array_equal(getattr(back, name), getattr(seq, name))
    np.testing.assert_array_equal(back.landmarks_face, seq.landmarks_face)  # NaN where not detected
    np.testing.assert_array_equal(back.landmarks_hand, seq.landmarks_hand)
    assert back.frame_names == seq.frame_names and back.meta == seq.meta
    for a, b in zip(seq.cameras, back.cameras):
        assert a.to_dict() == b.to_dict()
    for part in ("face", "hand"):
        _same_params(seq.estimate[part], back.estimate[part])
    g, h = seq.ground_truth, back.ground_truth
    _same_params(g.face, h.face)
    _same_params(g.hand, h.hand)
    assert h.hand_side == g.hand_side and h.models == g.models and h.depth_estimate_model == g.depth_estimate_model
    for name in ("face_vertices", "hand_vertices", "contact"):
        np.testing.assert_allclose(getattr(h, name), getattr(g, name), atol=1e-7, rtol=0)
    for name in ("face_faces", "hand_faces", "visibility_face", "visibility_hand"):
        np.testing.assert_array_equal(getattr(h, name), getattr(g, name))
    for name in ("landmarks_face_3d", "landmarks_face_2d", "landmarks_hand_3d", "landmarks_hand_2d"):
        np.testing.assert_allclose(getattr(h, name), getattr(g, name), atol=1e-12, rtol=0)
    assert (path / "contact_sheet.png").is_file()


def test_round_trip_without_optional_parts(tmp_path):
    seq = _sequence(np.random.default_rng(1), with_gt=False)
    seq.hand_masks = seq.depth = seq.normals = seq.landmarks_hand = None
    seq.estimate = {"face": seq.estimate["face"]}
    back = load_sequence(save_sequence(seq, tmp_path / "s"))
    assert back.ground_truth is None and back.hand_masks is None and back.depth is None and back.landmarks_hand is None
    assert set(back.estimate) == {"face"}
    assert not (tmp_path / "s" / "meshes").exists()


def _expect(path, *fragments):
    with pytest.raises(UserError) as info:
        load_sequence(path)
    msg = str(info.value)
    for f in fragments:
        assert f in msg, msg


def test_missing_frame_file(saved):
    _, path = saved
    os.remove(path / "images" / "00001.png")
    _expect(path, str(path / "images" / "00001.png"), "missing")


def test_missing_mesh_and_contact_files(saved):
    _, path = saved
    os.remove(path / "contact" / "00000.npy")
    _expect(path, "contact/00000.npy")
    shutil.rmtree(path / "meshes")
    _expect(path, "meshes/face_00000.ply")


def test_wrong_image_size(saved):
    _, path = saved
    cv2.imwrite(str(path / "masks" / "hand" / "00000.png"), np.zeros((5, 5), np.uint8))
    _expect(path, "masks/hand/00000.png", f"expected a {W}x{H}", "got 5x5")


def test_wrong_array_shapes(saved):
    _, path = saved
    np.save(path / "depth" / "00001.npy", np.zeros((3, 3), np.float32))
    _expect(path, "depth/00001.npy", f"[{H}, {W}]", "[3, 3]")
    np.save(path / "depth" / "00001.npy", np.zeros((H, W), np.float32))
    np.save(path / "contact" / "00001.npy", np.zeros((7, 3), np.float32))
    _expect(path, "contact/00001.npy", "[42, 3]")


def _edit_json(path, edit):
    j = path / "sequence.json"
    data = json.loads(j.read_text())
    edit(data)
    j.write_text(json.dumps(data))


def test_missing_json_fields(saved):
    _, path = saved
    original = (path / "sequence.json").read_text()
    cases = [
        (lambda d: d["frames"][1].pop("camera"), ["frames[1]", "'camera'"]),
        (lambda d: d["ground_truth"]["hand"].pop("shape"), ["ground_truth.hand", "'shape'"]),
        (lambda d: d["frames"][0]["ground_truth"]["face"].pop("pose"), ["frames[0].ground_truth.face", "'pose'"]),
        (lambda d: d["frames"][0]["estimate"]["hand"].__setitem__("pose", [0.0] * 44), ["frames[0].estimate.hand.pose", "[45]"]),
        (lambda d: d["frames"][1]["landmarks"].__setitem__("face", [[1.0, 2.0]] * 67), ["frames[1].landmarks.face", "68"]),
        (lambda d: d.pop("frame_count"), ["'frame_count'"]),
        (lambda d: d["frames"].pop(), ["frames", "frame_count=2"]),
        (lambda d: d["frames"][0]["camera"].__setitem__("width", 11), ["frames[0].camera", f"{W}x{H}"]),
    ]
    for edit, fragments in cases:
        (path / "sequence.json").write_text(original)
        _edit_json(path, edit)
        _expect(path, "sequence.json", *fragments)


def test_save_is_atomic(tmp_path, monkeypatch):
    seq = _sequence(np.random.default_rng(2))
    target = tmp_path / "seq"
    save_sequence(seq, target)
    with pytest.raises(UserError, match="already exists"):
        save_sequence(seq, target)
    # overwrite replaces it in one rename and leaves no temporary folders behind
    seq.meta = {"name": "second"}
    save_sequence(seq, target, overwrite=True)
    assert load_sequence(target).meta == {"name": "second"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]
    # a failure half-way leaves neither the target nor a temporary folder
    import warpavatar.fileio as fileio

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(fileio, "write_mesh_ply", boom)
    with pytest.raises(RuntimeError):
        save_sequence(seq, tmp_path / "other")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]


# ---- IMavatar / HandHeadAvatar importer --------------------------------------------------


def _imavatar_folder(root, *, old_intrinsics=False, hand_masks=False, size=(24, 32)):
    Hh, Ww = size
    (root / "image").mkdir(parents=True)
    (root / "mask").mkdir()
    rng = np.random.default_rng(3)
    frames = []
    for i in (1, 2):
        cv2.imwrite(str(root / "image" / f"{i}.png"), rng.integers(0, 255, (Hh, Ww, 3), dtype=np.uint8))
        cv2.imwrite(str(root / "mask" / f"{i}.png"), (rng.random((Hh, Ww)) > 0.5).astype(np.uint8) * 255)
        if hand_masks:
            (root / "hand_mask").mkdir(exist_ok=True)
            cv2.imwrite(str(root / "hand_mask" / f"{i - 1:07d}.png"), np.full((Hh, Ww), 255 * (i - 1), np.uint8))
        a = 0.2 * i
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        t = np.array([0.05 * i, -0.02, -4.0])  # IMavatar: camera looks along −z, world scaled x4
        frames.append({"file_path": f"./image/{i}", "world_mat": np.concatenate([R, t[:, None]], 1).tolist(),
                       "expression": list(rng.normal(size=50)), "pose": list(rng.normal(size=15)), "bbox": [-1, -1, 1, 1],
                       **({"global_orient": [0.1, 0.2, 0.3], "hand_pose": [0.0] * 45, "betas": [0.0] * 10, "hand_transl": [0.4, 0.0, 0.0]} if hand_masks else {})})
    intr = [-1.5, 1.6, 0.52, 0.47] if not old_intrinsics else [-700.0, 720.0, 260.0, 250.0]
    (root / "flame_params.json").write_text(json.dumps({"frames": frames, "intrinsics": intr, "shape_params": [0.0] * 100}))
    return frames, intr


def _imavatar_pixel(frame, intr, X, size, old):
    """The IMavatar camera model, written out: camera coords c = R X + t with z < 0 in front;
    a pixel (u, v) lifts to ((u − cx)/fx · z, (v − cy)/fy · z, z) at z = −1 (fx stored negated)."""
    Hh, Ww = size
    s = np.array([Ww, Hh, Ww, Hh]) / (512.0 if old else 1.0)
    fx, fy, cx, cy = np.asarray(intr) * s
    wm = np.asarray(frame["world_mat"])
    c = wm[:, :3] @ X + wm[:, 3]
    z = c[2]
    return np.array([cx + fx * c[0] / z, cy + fy * c[1] / z]), -z


@pytest.mark.parametrize("old", [False, True])
def test_import_imavatar_cameras_and_params(tmp_path, old):
    size = (24, 32)
    frames, intr = _imavatar_folder(tmp_path / "cap", old_intrinsics=old, size=size)
    seq = import_imavatar(tmp_path / "cap")
    assert seq.images.shape == (2, 24, 32, 3) and seq.face_masks.shape == (2, 24, 32)
    assert seq.hand_masks is None and seq.ground_truth is None and "hand" not in seq.estimate
    np.testing.assert_allclose(seq.estimate["face"]["expression"][1], frames[1]["expression"])
    np.testing.assert_allclose(seq.estimate["face"]["pose"][0], frames[0]["pose"])
    assert seq.estimate["face"]["shape"].shape == (100,)
    X = np.array([[0.03, 0.05, 0.1], [-0.1, 0.02, -0.05], [0.0, -0.12, 0.08]])  # IMavatar world (x4)
    for k in range(2):
        for x in X:
            want, depth = _imavatar_pixel(frames[k], intr, x, size, old)
            got, z = seq.cameras[k].project(torch.as_tensor(x / 4.0))  # our world is metric
            np.testing.assert_allclose(got.numpy(), want, atol=1e-6)
            assert abs(float(z) - depth / 4.0) < 1e-9  # in front of the camera, metres
    ref = cv2.cvtColor(cv2.imread(str(tmp_path / "cap" / "image" / "2.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(seq.images[1], ref)
    # the imported sequence saves and loads like any other
    back = load_sequence(save_sequence(seq, tmp_path / "out"))
    np.testing.assert_array_equal(back.images, seq.images)


def test_import_handheadavatar_hand_masks_and_mano(tmp_path):
    _imavatar_folder(tmp_path / "cap", hand_masks=True)
    seq = import_imavatar(tmp_path / "cap")
    assert seq.hand_masks is not None
    assert not seq.hand_masks[0].any() and seq.hand_masks[1].all()  # hand_mask/%07d.png of index − 1
    np.testing.assert_allclose(seq.estimate["hand"]["rotation"][0], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(seq.estimate["hand"]["translation"][0], [0.1, 0.0, 0.0])  # / world_scale


def test_import_errors_name_the_file(tmp_path):
    with pytest.raises(UserError, match="flame_params.json"):
        import_imavatar(tmp_path)
    _imavatar_folder(tmp_path / "cap")
    os.remove(tmp_path / "cap" / "mask" / "2.png")
    with pytest.raises(UserError, match="mask"):
        import_imavatar(tmp_path / "cap")
    cv2.imwrite(str(tmp_path / "cap" / "mask" / "2.png"), np.zeros((5, 5), np.uint8))
    with pytest.raises(UserError, match="2.png.*expected a 32x24"):
        import_imavatar(tmp_path / "cap")
    data = json.loads((tmp_path / "cap" / "flame_params.json").read_text())
    del data["frames"][0]["world_mat"]
    (tmp_path / "cap" / "flame_params.json").write_text(json.dumps(data))
    with pytest.raises(UserError, match=r"frames\[0\].*world_mat"):
        import_imavatar(tmp_path / "cap")
