"""Hostile and careless inputs, as a user hands them to the CLI: planted run files, runs mixed
with other sequences, non-finite numbers, broken files and folders, destructive overwrites.

Every case asserts exit status 2, exactly one line on stderr, no traceback, nothing executed (a
payload that would create a marker file) and nothing written into the working directory. The
hostile model pickles themselves are in tests/test_pickle_hostile.py.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from warpavatar.data.sequence import load_sequence, save_sequence

from cli_helpers import cli_in_process as _cli_in_process

SMALL = {"rays_per_frame": 32, "lbs_samples": 32, "contact_samples": 32, "eikonal_samples": 32, "march_steps": 8}


class CodeOnLoad:
    """Pickles as a call of os.system: whoever unpickles it runs a shell command."""

    def __init__(self, marker: pathlib.Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


# bounds the cost of a regression: a fit that should have been refused trains one step, not 1000
QUICK = ("--iterations", 1, "--geometry-warmup", 0)


def _cli(*args, cwd, process: bool = False):
    """Run the CLI on ``args`` in ``cwd``: in this process (as ``warpavatar.cli.main``, with stderr
    captured: seconds saved per call), or with ``process`` in a fresh interpreter (exit status and
    everything a real process prints)."""
    cwd.mkdir(parents=True, exist_ok=True)
    if process:
        return subprocess.run([sys.executable, "-m", "warpavatar.cli", *map(str, args)], capture_output=True, text=True,
                              timeout=600, cwd=cwd)
    return _cli_in_process([str(a) for a in args], cwd)


def _assert_refused(proc, *needles, cwd=None):
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])
    if cwd is not None:  # nothing written where the command ran
        assert not any(cwd.iterdir()), sorted(p.name for p in cwd.iterdir())
    return lines[0]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Two small synthetic sequences, and a finished 2-step fit on the first."""
    from warpavatar.avatar.fit_config import FitConfig
    from warpavatar.data.subject import make_subject
    from warpavatar.data.synth import generate_sequence
    from warpavatar.pipeline import fit_sequence

    root = tmp_path_factory.mktemp("hostile")
    seqs = []
    for seed in (0, 1):
        seq = generate_sequence(make_subject(seed), "index_cheek", frames=3, resolution=24, seed=seed)
        seqs.append(save_sequence(seq, root / f"seq{seed}"))
    config = FitConfig.tiny(iterations=2, checkpoint_every=1, keep_checkpoints=2, image_every=0, progress=False, avatar_overrides=SMALL,
                            prior_kind="global", prior_warmup=0, geometry_warmup=0)
    fit_sequence(seqs[0], root / "run", config)
    return {"root": root, "seq": seqs[0], "other": seqs[1], "run": root / "run", "config": config}


def _copy_run(world, tmp_path, name="run"):
    run = tmp_path / name
    shutil.copytree(world["run"], run)
    return run


# ---- run folders: nothing from a file runs code ------------------------------------------------
def test_a_planted_model_file_runs_no_code(world, tmp_path):
    run = _copy_run(world, tmp_path)
    marker = tmp_path / "executed"
    torch.save({"format": "warpavatar.fit_checkpoint", "model": CodeOnLoad(marker)}, run / "model.pt")
    cwd = tmp_path / "cwd"
    for command in (["export", run, "--resolution", 16], ["eval", run, "--gt", world["seq"]]):
        # in a real process: its exit status and everything it prints, native output included
        _assert_refused(_cli(*command, cwd=cwd, process=True), "model.pt", cwd=cwd)
    assert not marker.exists()


def test_a_garbage_or_truncated_model_file_is_one_line(world, tmp_path):
    run = _copy_run(world, tmp_path)
    cwd = tmp_path / "cwd"
    blob = (run / "model.pt").read_bytes()
    for content in (b"\x00garbage" * 100, blob[: len(blob) // 2]):
        (run / "model.pt").write_bytes(content)
        _assert_refused(_cli("export", run, "--resolution", 16, cwd=cwd), "model.pt", "not a readable warpavatar checkpoint", cwd=cwd)


def test_resume_skips_a_planted_or_truncated_checkpoint_for_the_previous_good_one(world, tmp_path):
    from warpavatar.avatar.trainer import Trainer, read_checkpoint

    run = _copy_run(world, tmp_path)
    (run / "model.pt").unlink()
    ckpts = sorted((run / "checkpoints").glob("ckpt_*.pt"))
    assert [c.name for c in ckpts] == ["ckpt_000001.pt", "ckpt_000002.pt"]
    marker = tmp_path / "executed"
    torch.save({"format": "warpavatar.fit_checkpoint", "model": CodeOnLoad(marker)}, ckpts[-1])
    seq = load_sequence(world["seq"])
    from warpavatar.avatar.frames import build_models, frame_data_from_params, resolve_params

    head, hand = build_models("right")
    data = frame_data_from_params(seq, resolve_params(seq, "estimate"), head, hand)
    trainer = Trainer(data, world["config"], run, head=head, resume=True)
    assert trainer.resume() and trainer.iteration == 1 and not marker.exists()
    # a truncated newest checkpoint: the same fall-back
    good = ckpts[0].read_bytes()
    ckpts[-1].write_bytes(good[: len(good) // 3])
    trainer = Trainer(data, world["config"], run, head=head, resume=True)
    assert trainer.resume() and trainer.iteration == 1
    assert read_checkpoint(ckpts[0])["iteration"] == 1


def test_a_model_file_of_another_run_is_refused_unless_forced(world, tmp_path):
    from warpavatar.pipeline import fit_sequence

    other = tmp_path / "other_run"
    fit_sequence(world["other"], other, world["config"])
    run = _copy_run(world, tmp_path)
    shutil.copy(other / "model.pt", run / "model.pt")
    cwd = tmp_path / "cwd"
    _assert_refused(_cli("export", run, "--resolution", 16, "--frames", 0, "--no-video", cwd=cwd), "written by another fit run", cwd=cwd)
    proc = _cli("export", run, "--resolution", 16, "--frames", 0, "--no-video", "--force", cwd=cwd)
    assert proc.returncode == 0, proc.stderr[-2000:]


# ---- provenance: runs are checked against what they were made from -----------------------------
def test_eval_against_another_sequence_is_refused(world, tmp_path):
    cwd = tmp_path / "cwd"
    line = _assert_refused(_cli("eval", world["run"], "--gt", world["other"], cwd=cwd), "another sequence", world["other"], cwd=cwd)
    assert "--force" in line


def test_tracked_parameters_of_another_sequence_are_refused(world, tmp_path):
    from warpavatar.data.sequence import sequence_fingerprint
    from warpavatar.tracking.tracker import initial_params

    seq = load_sequence(world["seq"])
    p = initial_params(seq)
    tracked = {"format": "warpavatar.tracked_params", "version": 1, "source_sequence": str(world["other"]),
               "sequence_fingerprint": sequence_fingerprint(world["other"]), "frame_count": seq.frame_count,
               "frame_names": list(seq.frame_names), "contact_gate": [True] * seq.frame_count,
               "face": {k: np.asarray(v).tolist() for k, v in p["face"].items()},
               "hand": {k: (np.asarray(v).tolist() if k != "side" else v) for k, v in p["hand"].items()}}
    path = tmp_path / "tracked_params.json"
    path.write_text(json.dumps(tracked))
    cwd = tmp_path / "cwd"
    _assert_refused(_cli("fit", world["seq"], "--out", tmp_path / "fit", "--tracked", path, *QUICK, cwd=cwd), "--tracked", "another sequence", cwd=cwd)
    assert not (tmp_path / "fit").exists()
    # and NaN in tracked parameters is named
    tracked["sequence_fingerprint"] = None
    tracked["hand"]["translation"][1][2] = float("nan")
    path.write_text(json.dumps(tracked))  # json writes the NaN as the bare token NaN, which readers accept
    _assert_refused(_cli("fit", world["seq"], "--out", tmp_path / "fit", "--tracked", path, *QUICK, cwd=cwd), "hand.translation", "finite", cwd=cwd)


def test_resume_with_another_sequence_or_settings_is_refused(world, tmp_path):
    run = _copy_run(world, tmp_path)
    before = (run / "fit_config.json").read_text()
    cwd = tmp_path / "cwd"
    _assert_refused(_cli("fit", world["other"], "--out", run, "--resume", cwd=cwd), "--resume", "another sequence", cwd=cwd)
    _assert_refused(_cli("fit", world["seq"], "--out", run, "--resume", "--seed", 7, cwd=cwd), "--resume", "seed 0 -> 7", cwd=cwd)
    _assert_refused(_cli("fit", world["seq"], "--out", run, "--resume", "--no-prior", cwd=cwd), "use_prior True -> False", cwd=cwd)
    assert (run / "fit_config.json").read_text() == before  # the refused resumes rewrote nothing


def test_run_into_a_folder_holding_another_sequences_fit_is_refused(world, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(world["run"], out / "fit")
    cwd = tmp_path / "cwd"
    _assert_refused(_cli("run", world["other"], "--out", out, "--no-track", cwd=cwd), "another sequence", cwd=cwd)


def test_fit_never_overwrites_an_existing_run(world, tmp_path):
    run = _copy_run(world, tmp_path)
    model = (run / "model.pt").read_bytes()
    cwd = tmp_path / "cwd"
    _assert_refused(_cli("fit", world["seq"], "--out", run, cwd=cwd), "already holds a fit run", cwd=cwd)
    assert (run / "model.pt").read_bytes() == model


# ---- numbers: finite, in range, named ----------------------------------------------------------
@pytest.mark.parametrize("option, value", [("--anchor-weight", "nan"), ("--main-lr-final", "inf"), ("--anchor-weight", "-inf"),
                                           ("--main-lr-final", "x")])
def test_non_finite_cli_floats_are_refused(world, tmp_path, option, value):
    cwd = tmp_path / "cwd"
    _assert_refused(_cli("fit", world["seq"], "--out", tmp_path / "fit", option, value, *QUICK, cwd=cwd), option, cwd=cwd)


def _edited_sequence(world, tmp_path, edit):
    seq = tmp_path / "seq"
    shutil.copytree(world["seq"], seq)
    data = json.loads((seq / "sequence.json").read_text())
    edit(data)
    (seq / "sequence.json").write_text(json.dumps(data))
    return seq


def _first_number_list(tree):
    """Path to the first list of numbers in ``tree`` (to plant a NaN in)."""
    if isinstance(tree, list) and tree and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in tree):
        return tree
    items = tree.values() if isinstance(tree, dict) else (tree if isinstance(tree, list) else [])
    for v in items:
        found = _first_number_list(v)
        if found is not None:
            return found
    return None


@pytest.mark.parametrize("where", ["estimate", "camera_focal", "camera_pose", "landmarks"])
def test_non_finite_numbers_in_a_sequence_are_named(world, tmp_path, where):
    def edit(data):
        frame = data["frames"][1]
        if where == "camera_focal":
            frame["camera"]["fx"] = float("nan")
        elif where == "camera_pose":
            frame["camera"]["t"][2] = float("inf")
        else:
            key = next(k for k in frame if where in k)
            _first_number_list(frame[key])[0] = float("nan")

    seq = _edited_sequence(world, tmp_path, edit)
    cwd = tmp_path / "cwd"
    _assert_refused(_cli("fit", seq, "--out", tmp_path / "fit", *QUICK, cwd=cwd), "sequence.json", "frames[1]", cwd=cwd)
    assert not (tmp_path / "fit").exists()


# ---- broken files and folders: one line, not a traceback --------------------------------------
@pytest.mark.parametrize("case", ["not_utf8", "meta_list", "long_name", "name_type"])
def test_broken_sequence_json_is_one_line(world, tmp_path, case):
    seq = tmp_path / "seq"
    shutil.copytree(world["seq"], seq)
    path = seq / "sequence.json"
    data = json.loads(path.read_text())
    if case == "not_utf8":
        path.write_bytes(b'{"format": "\xff\xfe warpavatar"}')
    else:
        if case == "meta_list":
            data["meta"] = [1, 2]
        elif case == "long_name":
            data["frames"][0]["name"] = "x" * 5000
        else:
            data["frames"][0]["name"] = {"a": 1}
        path.write_text(json.dumps(data))
    cwd = tmp_path / "cwd"
    _assert_refused(_cli("fit", seq, "--out", tmp_path / "fit", *QUICK, cwd=cwd), "sequence.json", cwd=cwd)


def test_out_that_is_a_file_or_cannot_be_made_is_one_line(world, tmp_path):
    cwd = tmp_path / "cwd"
    a_file = tmp_path / "a_file"
    a_file.write_text("keep me")
    _assert_refused(_cli("fit", world["seq"], "--out", a_file, *QUICK, cwd=cwd), "a_file", cwd=cwd)
    _assert_refused(_cli("fit", world["seq"], "--out", a_file / "run", *QUICK, cwd=cwd), "a_file", cwd=cwd)
    _assert_refused(_cli("fit", world["seq"], "--out", "/proc/warpavatar-test/run", *QUICK, cwd=cwd), "/proc", cwd=cwd)
    assert a_file.read_text() == "keep me"


# ---- nothing of the user's is destroyed --------------------------------------------------------
def test_overwrite_replaces_only_a_sequence_folder(tmp_path):
    folder = tmp_path / "my_photos"
    folder.mkdir()
    (folder / "holiday.jpg").write_bytes(b"precious")
    cwd = tmp_path / "cwd"
    proc = _cli("synth", "--out", folder, "--overwrite", "--frames", 3, "--resolution", 16, cwd=cwd)
    assert proc.returncode == 2 and "not a warpavatar sequence folder" in proc.stderr and "Traceback" not in proc.stderr
    assert (folder / "holiday.jpg").read_bytes() == b"precious" and sorted(p.name for p in folder.iterdir()) == ["holiday.jpg"]
    assert not any(cwd.iterdir())


def test_stale_temporaries_of_a_killed_fit_are_cleaned_on_start(world, tmp_path):
    from warpavatar.fileio import remove_stale_temporaries

    run = _copy_run(world, tmp_path)
    stale = [run / "checkpoints" / ".ckpt_000003.a1b2c3d4.tmp.pt", run / ".model.zz99yy88.tmp.pt"]
    keep = [run / "checkpoints" / "notes.tmp.pt", run / ".hidden"]
    for f in stale + keep:
        f.write_bytes(b"x" * 1000)
    removed = remove_stale_temporaries(run) + remove_stale_temporaries(run / "checkpoints")
    assert sorted(removed) == sorted(stale)
    assert all(f.exists() for f in keep)


def test_a_hand_far_from_the_head_is_no_contact_not_an_error():
    import trimesh

    from warpavatar.prior.chart import contact_points

    head = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    finger = trimesh.creation.icosphere(subdivisions=1, radius=0.01).vertices
    near = finger + np.array([0.0, 0.0, 0.115])  # its lowest point 5 mm off the surface at +z
    far = finger + np.array([3.0, 0.0, 0.0])  # beyond the 1 m reach of the query
    vertex, depth = contact_points(head.vertices, head.faces, np.stack([near, far]))
    assert vertex[1] == -1 and depth[1] == -np.inf
    assert head.vertices[vertex[0]][2] > 0.09 and np.isclose(depth[0], -0.005, atol=1e-3)
