"""How a job tells its caller where it is: a :class:`Reporter` passed in, never a print.

Jobs (``run_simulation``, ``reach``, ``run_sweep``) call ``reporter.phase(name, detail)``
when a phase begins and ``reporter.progress(done, total, unit)`` within a long one; the
face decides what to show (:class:`rcmsnake.outputs.feedback.StderrReporter` draws a line
per phase and a bar; a study runner may count or forward them). :data:`SILENT` is the
default: a job run without a reporter shows nothing and pays nothing.

Phase names are short words a user reads: ``reading``, ``settling``, ``reach``,
``planning``, ``simulating``, ``coverage``, ``writing``, ``figures``, ``viewer``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

__all__ = ["SILENT", "Reporter", "SilentReporter"]


@runtime_checkable
class Reporter(Protocol):
    """Receives a job's phases and progress (it must not raise)."""

    def phase(self, name: str, detail: str = "") -> None:
        """A phase ``name`` begins (``detail``: what it works on, one line)."""

    def progress(self, done: int, total: int, unit: str = "") -> None:
        """``done`` of ``total`` ``unit`` of the current phase are done."""


class SilentReporter:
    """A reporter that shows nothing."""

    def phase(self, name: str, detail: str = "") -> None:
        pass

    def progress(self, done: int, total: int, unit: str = "") -> None:
        pass


SILENT = SilentReporter()
