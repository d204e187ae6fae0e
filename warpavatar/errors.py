"""The one error type for user mistakes (bad file, wrong shape, unknown option).

The CLI turns a :class:`UserError` into a one-line message and a non-zero exit; everything
else is a bug and keeps its traceback.
"""

__all__ = ["UserError"]


class UserError(ValueError):
    """A problem with what the user supplied: a file, a field, a shape or an option."""
