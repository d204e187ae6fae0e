"""The CLI: --help everywhere, one-line errors with exit 2 for user mistakes, demo outputs."""

import subprocess
import sys

import pytest

from warpavatar.cli import build_parser, error_line, main


def _subcommands():
    parser = build_parser()
    action = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return sorted(action.choices)


def test_help_on_every_subcommand(capsys):
    names = _subcommands()
    assert {"demo", "model"} <= set(names)
    for name in names:
        with pytest.raises(SystemExit) as exc:
            main([name, "--help"])
        assert exc.value.code == 0
        assert "usage:" in capsys.readouterr().out


def _run(*args):
    return subprocess.run([sys.executable, "-m", "warpavatar.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["model", "head", "--no-such-option"], "unrecognized arguments"),
        (["model", "hand", "--file", "/no/such/MANO_RIGHT.pkl"], "/no/such/MANO_RIGHT.pkl"),
        (["model", "body"], "invalid choice"),
        (["model", "hand", "--landmarks", "x.npy"], "--landmarks"),
    ],
)
def test_user_mistakes_are_one_line(args, needle):
    proc = _run(*args)
    assert proc.returncode == 2
    # exactly one line: also no "could not find the CUDA driver" from Warp's native library
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert len(lines) == 1, proc.stderr
    assert needle in lines[0] and "Traceback" not in proc.stderr


def test_error_prefix_is_not_doubled(tmp_path):
    proc = _run("run", "--out", str(tmp_path / "out"))
    assert proc.returncode == 2
    assert proc.stderr.strip() == "warpavatar run: error: SEQ is required (or pass --synthetic-demo)"
    assert not (tmp_path / "out").exists()


def test_error_line_strips_a_repeated_command_and_folds_lines():
    from warpavatar.errors import UserError

    assert error_line(UserError("fit: --iterations: expected > 0"), "fit") == "--iterations: expected > 0"
    assert error_line(UserError("fitting: x"), "fit") == "fitting: x"
    assert error_line(UserError("a\n  b"), "eval") == "a b"
    assert error_line(KeyboardInterrupt(), "eval") == "interrupted"


def test_malformed_model_file_is_one_line(tmp_path):
    bad = tmp_path / "generic_model.pkl"
    bad.write_bytes(b"not a pickle at all")
    proc = _run("model", "head", "--file", str(bad))
    assert proc.returncode == 2
    assert "generic_model.pkl" in proc.stderr and "Traceback" not in proc.stderr


def test_model_export(tmp_path):
    import trimesh

    out = tmp_path / "hand.ply"
    assert main(["model", "hand", "--out", str(out)]) == 0
    mesh = trimesh.load(out, process=False)
    assert mesh.is_watertight and len(mesh.vertices) > 700


def test_demo_writes_meshes_and_picture(tmp_path):
    import json

    import cv2
    import trimesh

    assert main(["demo", "--out", str(tmp_path)]) == 0
    head = trimesh.load(tmp_path / "head.ply", process=False)
    hand = trimesh.load(tmp_path / "hand.ply", process=False)
    assert head.is_watertight and hand.is_watertight
    image = cv2.imread(str(tmp_path / "scene.png"))
    assert image is not None and image.shape[1] == 2 * image.shape[0]
    # both meshes are in the picture: skin-coloured (non-white) pixels cover a good part of it
    assert (image.min(axis=2) < 240).mean() > 0.05
    summary = json.loads((tmp_path / "summary.json").read_text())
    # the hand touches the cheek without sinking in: at most the 1 mm placement depth
    assert summary["hand_vertices_inside_head"] >= 1
    assert summary["max_penetration_mm"] <= 1.05


def test_run_passes_depth_dir_to_preprocess_and_refuses_it_for_a_sequence(tmp_path, monkeypatch):
    import importlib

    import warpavatar.pipeline as pipeline
    from warpavatar.errors import UserError

    pre = importlib.import_module("warpavatar.data.preprocess")  # the module, not the function of that name

    video = tmp_path / "clip.mp4"
    video.write_bytes(b"not really a video")
    seen = {}

    def fake_preprocess(src, out, **kw):
        seen.update(kw, src=src)
        raise UserError("stop here")

    monkeypatch.setattr(pre, "preprocess", fake_preprocess)
    monkeypatch.setattr(pipeline, "run_chain", lambda *a, **k: pytest.fail("run_chain reached"))
    args = build_parser().parse_args(["run", str(video), "--out", str(tmp_path / "out"), "--depth-dir", str(tmp_path / "d"), "--depth", "sensor"])
    with pytest.raises(UserError, match="stop here"):
        args.func(args)
    assert seen["depth_dir"] == str(tmp_path / "d") and seen["src"] == video
    seq = tmp_path / "seq"
    seq.mkdir()
    (seq / "sequence.json").write_text("{}")
    proc = _run("run", str(seq), "--out", str(tmp_path / "out2"), "--depth-dir", str(tmp_path / "d"))
    assert proc.returncode == 2 and proc.stderr.strip().startswith("warpavatar run: error: --depth-dir: only for a video")
