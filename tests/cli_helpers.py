"""Running the ``warpavatar`` CLI inside the test process (tests/ is on sys.path under pytest)."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess


def cli_in_process(args: list[str], cwd) -> subprocess.CompletedProcess:
    """``warpavatar.cli.main(args)`` with ``cwd`` as the working directory and stdout / stderr
    captured, as a CompletedProcess (argparse's SystemExit becomes the return code). Why not a
    subprocess: each new interpreter spends 2-4 s importing torch and starting Warp, and the
    refusal tests make dozens of calls."""
    from warpavatar.cli import main

    out, err = io.StringIO(), io.StringIO()
    here = os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(args)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 2
    finally:
        os.chdir(here)
    return subprocess.CompletedProcess(["warpavatar", *args], code, out.getvalue(), err.getvalue())
