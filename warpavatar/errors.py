"""The one error type for user mistakes (bad file, wrong shape, unknown option).

The CLI turns a :class:`UserError` into a one-line message and a non-zero exit; everything
else is a bug and keeps its traceback.
"""

__all__ = ["UserError", "ProvenanceMismatch"]


class UserError(ValueError):
    """A problem with what the user supplied: a file, a field, a shape or an option."""


class ProvenanceMismatch(UserError):
    """An output folder (a fit run, its export) was made from other inputs or settings than the
    ones it is asked to continue with (``warpavatar.avatar.provenance``)."""
