"""The wheel must contain every module under kernels/ and sims/ (an editable install hides a
missing package-dir entry, a wheel silently drops it)."""

import pathlib
import subprocess
import sys
import zipfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _expected_modules() -> set[str]:
    found = set()
    for folder, package in (("warpavatar", "warpavatar"), ("kernels", "warpavatar/kernels"), ("sims", "warpavatar/sims")):
        for path in (ROOT / folder).rglob("*.py"):
            rel = path.relative_to(ROOT / folder)
            if "__pycache__" in rel.parts:
                continue
            found.add(f"{package}/{rel.as_posix()}")
    return found


def test_wheel_contains_every_module(tmp_path):
    try:
        import setuptools  # noqa: F401
    except ImportError:  # pragma: no cover - the Makefile installs it
        pytest.fail("setuptools is needed to build the wheel (pip install setuptools)")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), str(ROOT)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    wheels = list(tmp_path.glob("warpavatar-*.whl"))
    assert len(wheels) == 1
    names = set(zipfile.ZipFile(wheels[0]).namelist())
    missing = sorted(_expected_modules() - names)
    assert not missing, f"modules missing from the wheel: {missing}"
    assets = {f"warpavatar/assets/{p.name}" for p in (ROOT / "warpavatar" / "assets").glob("*.npz")}
    assert assets and assets <= names, f"assets missing from the wheel: {sorted(assets - names)}"
    # a clean build: no setuptools warning about folders missing from the packages list
    assert "absent from the `packages` configuration" not in proc.stderr, proc.stderr[-2000:]


def test_import_is_light():
    # `import warpavatar` must not initialise Warp or import heavy modules
    code = "import sys, warpavatar, warpavatar.cli; print('warp' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
