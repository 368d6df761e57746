"""Exception and warning types of the package.

Every error a user can cause by bad input is one of these, so that the CLI can turn it into a one-line
message and a non-zero exit code, and API users can catch a precise type. Each subclasses a built-in
so that ``except ValueError`` keeps working (and each warning ``UserWarning``, so that the usual
warning filters apply).
"""

from __future__ import annotations

__all__ = [
    "PimlError",
    "FieldError",
    "FieldFileError",
    "RecordingError",
    "ModelFileError",
    "ConfigError",
    "DataError",
    "ConvergenceWarning",
]


class PimlError(Exception):
    """Base class of all errors raised by piml_casadi on bad input or state."""


class FieldError(PimlError, ValueError):
    """A deflection field's arrays or metadata are inconsistent."""


class FieldFileError(PimlError, ValueError):
    """A deflection-field file is missing, damaged, or of an unknown schema version."""


class RecordingError(PimlError, ValueError):
    """A tracked-points recording cannot be read or does not have the expected layout."""


class ModelFileError(PimlError, ValueError):
    """A model file is missing, damaged, or of another version."""


class ConfigError(PimlError, ValueError):
    """A configuration value or option is outside its valid range or inconsistent with another."""


class DataError(PimlError, ValueError):
    """The data given cannot support the requested computation (too few frames, all masked, ...)."""


class ConvergenceWarning(UserWarning):
    """An optimiser stopped without converging; the result is its last iterate, not its optimum.

    A warning rather than an error: the last iterate is often usable, and a small iteration limit set
    on purpose for speed ends this way too. The message names the fit and what to change.
    """
