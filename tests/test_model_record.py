"""The user's FLAME / MANO files through the chain (warpavatar.models.loading): the record a
sequence keeps of its models, its refusals, and `warpavatar run VIDEO --flame ...` end to end.

Reference: the procedural head written as FLAME's three files (model_pickles.write_procedural_head_as_flame)
must pose exactly as the procedural head; a FLAME-path run on it is then the default run's twin.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import model_pickles as mp
from warpavatar.errors import UserError
from warpavatar.models.loading import MODELS_META_KEY, load_models, model_record


@pytest.fixture(scope="module")
def procedural_flame(tmp_path_factory):
    return mp.write_procedural_head_as_flame(tmp_path_factory.mktemp("flame"))


def _flame_args(files) -> dict:
    return {k: files[k] for k in ("flame", "flame_landmarks", "flame_masks")}


def test_a_flame_record_poses_as_the_procedural_head_it_was_written_from(procedural_flame):
    record = model_record(**_flame_args(procedural_flame))
    head_entry = record["head"]
    assert head_entry["kind"] == "flame" and len(head_entry["sha256"]) == 64 and record["hand"] == {"kind": "procedural"}
    assert head_entry["shape_components"] == 100 and head_entry["expression_components"] == 50
    json.dumps(record)  # it goes into sequence.json
    head, hand = load_models(record, hand_side="left", face_layout="mediapipe")
    ref = procedural_flame["head"]
    assert head.name == "flame" and hand.name.startswith("procedural") and head.shape_count == 100
    assert sorted(head.regions) == sorted(ref.regions)
    assert all(torch.equal(head.regions[k], ref.regions[k]) for k in ref.regions)
    rng = np.random.default_rng(3)
    B = 3
    shape = torch.tensor(rng.normal(size=(B, ref.shape_count)), dtype=torch.float32)
    expression = torch.tensor(rng.normal(size=(B, 50)), dtype=torch.float32)
    pose = torch.tensor(rng.normal(scale=0.2, size=(B, 15)), dtype=torch.float32)
    padded = torch.cat([shape, torch.zeros(B, 100 - ref.shape_count)], 1)
    with torch.no_grad():
        a = ref(shape=shape, expression=expression, pose=pose, skinning="torch")
        b = head(shape=padded, expression=expression, pose=pose, skinning="torch")
    assert torch.allclose(a.vertices, b.vertices, atol=1e-6) and torch.allclose(a.landmarks, b.landmarks, atol=1e-6)
    # no record (every sequence made before the record, and synth's): the procedural models
    default_head, default_hand = load_models(None, hand_side="left")
    assert default_head.name == "procedural_head" and default_hand.name.startswith("procedural")


def test_the_record_refuses_missing_partners_bad_files_and_changed_files(tmp_path):
    mp.write_fake_flame(tmp_path / "generic_model.pkl", n_vertices=642, n_expr=50)
    arrays = mp.fake_flame_arrays(n_vertices=642, n_expr=50)
    mp.write_fake_flame_masks(tmp_path / "FLAME_masks.pkl", arrays["v_template"])
    mp.write_fake_flame_landmarks(tmp_path / "lmk68.npy", n_faces=1280)
    mp.write_fake_flame_landmarks(tmp_path / "lmk51.pkl", n_faces=1280)
    flame = {"flame": tmp_path / "generic_model.pkl", "flame_landmarks": tmp_path / "lmk68.npy", "flame_masks": tmp_path / "FLAME_masks.pkl"}
    record = model_record(**flame)  # a sphere, but with every region the chain reads (derived from its masks)
    with pytest.raises(UserError, match="--flame-landmarks"):
        model_record(flame=flame["flame"], flame_masks=flame["flame_masks"])
    with pytest.raises(UserError, match="--flame-masks"):
        model_record(flame=flame["flame"], flame_landmarks=flame["flame_landmarks"])
    with pytest.raises(UserError, match="only with --flame"):
        model_record(flame_masks=flame["flame_masks"])
    with pytest.raises(UserError, match="51 landmarks.*68"):
        model_record(**{**flame, "flame_landmarks": tmp_path / "lmk51.pkl"})
    with pytest.raises(UserError, match="--flame: .*nothing.pkl: no such file"):
        model_record(**{**flame, "flame": tmp_path / "nothing.pkl"})
    # a file that changed or went after the sequence was made: named, in one line
    np.save(tmp_path / "lmk68.npy", np.load(tmp_path / "lmk68.npy", allow_pickle=True).item() | {"extra": np.zeros(1)}, allow_pickle=True)
    with pytest.raises(UserError, match="head landmarks: .*lmk68.npy is not the file the sequence was made with"):
        load_models(record)
    record = model_record(**flame)
    (tmp_path / "FLAME_masks.pkl").unlink()
    with pytest.raises(UserError, match="head masks: .*FLAME_masks.pkl is not there"):
        load_models(record)
    with pytest.raises(UserError, match="head model kind"):
        load_models({"head": {"kind": "smplx"}})
    # MANO: the side comes from the file's name and must be the filmed hand's
    mp.write_fake_mano(tmp_path / "MANO_RIGHT.pkl", n_vertices=778)
    hand_record = model_record(mano=tmp_path / "MANO_RIGHT.pkl")
    assert hand_record["hand"]["side"] == "right" and hand_record["head"] == {"kind": "procedural"}
    assert load_models(hand_record, hand_side="right")[1].name == "mano_right"
    with pytest.raises(UserError, match="right hand's model, but the sequence shows a left hand"):
        load_models(hand_record, hand_side="left")


def test_run_on_a_photograph_with_flame_files_fits_and_records_them(tmp_path, procedural_flame):
    # `warpavatar run VIDEO --flame ...`: preprocess fits the FLAME head, the sequence records it,
    # and track, fit and export pose it (a few iterations: the path, not the quality)
    import skimage.data

    from test_preprocess import _cli, _write_video

    from warpavatar.avatar.frames import FrameData
    from warpavatar.data.sequence import load_sequence
    from warpavatar.tracking.tracker import initial_params, pose_models

    video = _write_video(tmp_path / "astronaut.mp4", [skimage.data.astronaut()], fps=1)
    flame = procedural_flame
    options = ["--flame", flame["flame"], "--flame-landmarks", flame["flame_landmarks"], "--flame-masks", flame["flame_masks"]]
    proc = _cli("run", video, "--out", tmp_path / "run", *options, "--iterations", 2, "--track-iterations", 2,
                "--export-resolution", 24, cwd=tmp_path / "cwd")
    assert proc.returncode == 0, proc.stderr[-2000:]
    seq = load_sequence(tmp_path / "run" / "sequence")
    record = seq.meta[MODELS_META_KEY]
    assert record["head"]["kind"] == "flame" and record["head"]["file"] == str(flame["flame"].resolve())
    head, hand = load_models(record)
    with torch.no_grad():
        f, _ = pose_models(head, hand, initial_params(seq), dtype=torch.float64)
    cam = seq.cameras[0]
    X = f["landmarks"][0].numpy() @ cam.R.numpy().T + cam.t.numpy()
    uv = np.stack([cam.fx * X[:, 0] / X[:, 2] + cam.cx, cam.fy * X[:, 1] / X[:, 2] + cam.cy], 1)
    det = seq.landmarks_face[0]
    # as the procedural default's fit does (test_preprocess_a_photograph: 1.16 % of the face width)
    assert np.median(np.linalg.norm(uv - det, axis=1)) < 0.02 * np.ptp(det[:, 0])
    data = FrameData.load(tmp_path / "run" / "fit" / "frames.npz")
    assert data.models == record and data.shape.shape[1] == 100
    fit_config = json.loads((tmp_path / "run" / "fit" / "fit_config.json").read_text())
    assert fit_config["parametric_models"] == record
    assert any((tmp_path / "run" / "fit" / "export").rglob("*.ply"))
    # --flame is for a video: a sequence records its models already
    again = _cli("run", tmp_path / "run" / "sequence", "--out", tmp_path / "run2", *options, cwd=tmp_path / "cwd")
    assert again.returncode == 2 and "records its models" in again.stderr


def test_the_preprocess_example_takes_flame_files(tmp_path, procedural_flame, capsys):
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "example_preprocess.py"
    spec = importlib.util.spec_from_file_location("example_preprocess", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    example = module.Example(device="cpu", resolution=128, models=_flame_args(procedural_flame))
    example.step(tmp_path)
    example.render(tmp_path)
    assert example.sequence.meta[MODELS_META_KEY]["head"]["kind"] == "flame" and (tmp_path / "landmarks.png").is_file()
    line = capsys.readouterr().out
    share = float(line.split("(")[1].split(" %")[0])
    assert share < 2.0, line  # the fitted FLAME head's inner landmarks within 2 % of the face width
