"""Parametric head and hand models behind one interface (:class:`ParametricModel`)."""

from .base import ModelOutput, ParametricModel

__all__ = ["ModelOutput", "ParametricModel"]
