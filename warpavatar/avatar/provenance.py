"""Where a run came from, and the refusal to mix runs with inputs they were not made from.

A fit run records in ``fit_config.json`` its ``run_id`` (also stored in every checkpoint and in
``model.pt``), the content fingerprint of its sequence folder
(:func:`warpavatar.data.sequence.sequence_fingerprint`) and, for tracked parameters, the path and
SHA-256 of ``tracked_params.json``; ``tracked_params.json`` records the fingerprint of the
sequence it was tracked on. ``fit --tracked``, ``fit --resume``, ``run``, ``export`` and
``eval`` compare what they are handed with those records and stop with one line naming both
sides; ``--force`` goes on anyway. Runs and tracked files written before these records existed
carry none, and are not checked.
"""

from __future__ import annotations

import pathlib

from ..errors import ProvenanceMismatch

__all__ = ["check_sequence", "check_tracked_sequence", "check_resume", "check_model_belongs", "RESUME_FREE_FIELDS"]

# FitConfig fields a resumed fit may change: how long and where it runs and what it writes on
# the way, not what it computes
RESUME_FREE_FIELDS = frozenset({"iterations", "checkpoint_every", "image_every", "keep_checkpoints", "progress", "device",
                                "cpu_threads", "validation_size"})


def _refuse(message: str, force: bool) -> None:
    if not force:
        raise ProvenanceMismatch(message + "; pass --force to go on anyway")


def check_sequence(recorded: str | None, sequence_path, *, subject: str, force: bool = False) -> None:
    """``subject`` (e.g. "RUN runs/a") was made from the sequence whose fingerprint is
    ``recorded``: refuse ``sequence_path`` when its content differs."""
    if recorded is None or sequence_path is None:
        return
    from ..data.sequence import sequence_fingerprint

    actual = sequence_fingerprint(sequence_path)
    if actual != recorded:
        _refuse(f"{subject} was made from another sequence than {sequence_path} "
                f"(content sha256 {recorded[:12]}… recorded, {actual[:12]}… found)", force)


def check_tracked_sequence(tracked_file, tracked: dict, sequence_path, *, force: bool = False) -> None:
    """Tracked parameters (``tracked``, as read from ``tracked_file``) belong to ``sequence_path``."""
    check_sequence(tracked.get("sequence_fingerprint"), sequence_path, subject=f"--tracked: {tracked_file}", force=force)


def check_resume(saved: dict, run, *, fit: dict, sequence_fingerprint: str | None, tracked: dict | None, force: bool = False) -> None:
    """A run folder's saved ``fit_config.json`` (``saved``) against the fit about to continue it:
    the same sequence, the same tracked parameters and the same FitConfig apart from
    :data:`RESUME_FREE_FIELDS`."""
    old_seq = saved.get("sequence_fingerprint")
    if old_seq is not None and sequence_fingerprint is not None and old_seq != sequence_fingerprint:
        _refuse(f"--resume: {run} was fitted to another sequence ({saved.get('sequence')}, content sha256 {old_seq[:12]}…; "
                f"this one {sequence_fingerprint[:12]}…)", force)
    old_tracked = (saved.get("tracked") or {}).get("sha256")
    new_tracked = (tracked or {}).get("sha256")
    if old_tracked != new_tracked and (old_tracked or new_tracked):
        _refuse(f"--resume: {run} was fitted with other tracked parameters ({(saved.get('tracked') or {}).get('path')} "
                f"vs {(tracked or {}).get('path')})", force)
    old_fit = saved.get("fit") or {}
    changed = sorted(k for k, v in fit.items() if k not in RESUME_FREE_FIELDS and k in old_fit and old_fit[k] != v)
    if changed:
        detail = ", ".join(f"{k} {_short(old_fit[k])} -> {_short(fit[k])}" for k in changed)
        _refuse(f"--resume: {run} was fitted with other settings ({detail})", force)


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def check_model_belongs(state: dict, info: dict, ckpt: pathlib.Path, run, *, force: bool = False) -> None:
    """The checkpoint ``state`` read from ``ckpt`` was written by the run of ``info``
    (``fit_config.json``): a model file dropped into another run folder is refused."""
    a, b = state.get("run_id"), info.get("run_id")
    if a is not None and b is not None and a != b:
        _refuse(f"{ckpt}: written by another fit run (run id {a[:8]}…) than {run}/fit_config.json ({b[:8]}…)", force)
