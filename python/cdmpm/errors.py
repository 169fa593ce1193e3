"""Exceptions raised by cdmpm. Each subclasses a built-in so ``except ValueError`` keeps working."""

from __future__ import annotations

__all__ = ["CdmpmError", "DimensionError", "ParameterError", "DataError", "NotIdentifiableError"]


class CdmpmError(Exception):
    """Base class of every cdmpm exception."""


class DimensionError(CdmpmError, ValueError):
    """An array has the wrong shape, or lengths that must agree do not."""


class ParameterError(CdmpmError, ValueError):
    """A parameter is out of range or of the wrong kind."""


class DataError(CdmpmError, ValueError):
    """The data cannot be used as given (non-finite values where none are allowed, too few usable samples)."""


class NotIdentifiableError(DataError):
    """The data hold too little usable excitation to identify the model."""
