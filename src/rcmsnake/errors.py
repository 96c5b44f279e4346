"""The package's exception types: one root, specific subclasses with actionable messages.

Every error that rcmsnake raises for bad input or an impossible request derives from
:class:`RcmSnakeError`, so a caller (and the CLI) can catch one type.
"""

from __future__ import annotations


class RcmSnakeError(Exception):
    """Root of every error raised by rcmsnake."""


class InputError(RcmSnakeError, ValueError):
    """An argument has the wrong shape, type, or a non-finite value."""


class CableRangeError(InputError):
    """A cable length lies outside the calibrated range of the SDM model."""


class DataFileError(RcmSnakeError):
    """A data file (CSV, JSON, TOML) is missing, malformed, or holds implausible values.

    The message names the file and, where known, the line or key.
    """


class CalibrationError(RcmSnakeError):
    """The SDM model could not be fitted to the data given."""


class ScenarioError(RcmSnakeError):
    """A scenario is inconsistent: unknown key, wrong type, unreachable set-up."""


class UnreachableError(ScenarioError):
    """A requested target (or path point) cannot be reached under the constraints."""


class SolverError(RcmSnakeError):
    """A QP backend is missing or failed in a way that is not a plain infeasibility."""



class ImmutableError(RcmSnakeError, AttributeError):
    """A parameter of a fixture, task, robot or controller was assigned after construction.

    They are immutable values: ``replace(...)`` makes a changed copy, and
    ``Controller.update(...)`` hands new ones to a controller (see the message).
    """
