"""Every script in examples/ runs at a small size (and every script is listed here)."""

import pathlib
import subprocess
import sys

import pytest

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"

# small-size arguments per example; a new example must be added here
SMALL_ARGS = {
    "example_models.py": [],
    "example_chart_prior.py": ["--components", "10"],
    "example_mesh_sdf.py": ["--frames", "2", "--points", "2000"],
    "example_render.py": ["--resolution", "48"],
    "example_tissue_press.py": ["--subdivisions", "2"],
    "example_tissue_indentation.py": ["--depth-mm", "1.5"],
    "example_synth_track.py": ["--frames", "3", "--resolution", "40", "--iterations", "12"],
    "example_avatar.py": ["--iterations", "10", "--track-iterations", "6", "--export-resolution", "24", "--resolution", "40"],
    "example_preprocess.py": ["--resolution", "128"],
    "example_rig.py": ["--iterations", "10", "--resolution", "32", "--export-resolution", "32"],
    "example_hash_grid.py": ["--steps", "20"],
}


def test_every_example_is_listed():
    scripts = sorted(p.name for p in EXAMPLES.glob("*.py"))
    assert scripts == sorted(SMALL_ARGS), f"examples without a small-size entry: {sorted(set(scripts) - set(SMALL_ARGS))}"


@pytest.mark.parametrize("script", sorted(SMALL_ARGS))
def test_example_runs(script, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, str(EXAMPLES / script), "--device", "cpu", "--out", str(out), *SMALL_ARGS[script]]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"{script} failed:\n{proc.stderr[-3000:]}"
    written = [p for p in out.rglob("*") if p.is_file()]
    assert written, f"{script} wrote nothing under --out"
    assert not [p for p in written if ".tmp" in p.name], "temporary files left behind"
