"""What a user sees while a job runs: one line per phase on stderr, and the progress.

:class:`StderrReporter` is the face's :class:`~rcmsnake.reporting.Reporter`. Every line
starts with the time since the command began (``[  1.2 s]``), so a log shows where the
time went. On a terminal a phase's progress is a bar redrawn in place; elsewhere (a pipe,
a log file, CI) it is a line every 10 %. The CLI's ``--quiet`` uses no reporter at all.
"""

from __future__ import annotations

import re
import sys
import time
from collections.abc import Callable
from typing import TextIO

__all__ = ["StderrReporter", "is_feedback_line", "without_feedback"]

_LINE = re.compile(r"^\[ *\d+\.\d s\] ")


def is_feedback_line(line: str) -> bool:
    """The line is a :class:`StderrReporter` line (a phase, a progress line or a bar)."""
    return bool(_LINE.match(line.lstrip("\r")))


def without_feedback(text: str) -> str:
    """``text`` (a command's stderr) without the reporter's lines: what is left is the
    command's own messages (an error is one line)."""
    kept = []
    for line in text.splitlines(keepends=True):
        last = line.split("\r")[-1]  # a bar redrawn in place: its last state
        if not is_feedback_line(last):
            kept.append(last)
    return "".join(kept)


class StderrReporter:
    """Phases and progress on ``stream`` (default: ``sys.stderr``).

    Args:
        stream: Where to write.
        tty: Draw a bar in place (default: ``stream.isatty()``).
        clock: Seconds, monotonic (for the time stamps).
    """

    def __init__(self, stream: TextIO | None = None, *, tty: bool | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.stream = sys.stderr if stream is None else stream
        if tty is None:
            isatty = getattr(self.stream, "isatty", None)
            tty = bool(isatty()) if callable(isatty) else False
        self.tty = tty
        self.clock = clock
        self.start = clock()
        self.name = ""
        self._tenth = 0
        self._bar_open = False

    def _stamp(self) -> str:
        return f"[{self.clock() - self.start:6.1f} s]"

    def phase(self, name: str, detail: str = "") -> None:
        self.end_line()
        self.name = name
        self._tenth = 0
        self._write(f"{self._stamp()} {name}{' ' + detail if detail else ''}\n")

    def progress(self, done: int, total: int, unit: str = "") -> None:
        pct = 100 * done // total if total > 0 else 100
        count = f"{done}/{total}{' ' + unit if unit else ''}"
        if self.tty:
            bar = "#" * (pct // 4)
            self._write(f"\r{self._stamp()} {self.name} [{bar:<25}] {pct:3d}% {count}")
            self._bar_open = done < total
            if not self._bar_open:
                self._write("\n")
        elif pct // 10 > self._tenth:  # a line per 10 % crossed
            self._tenth = pct // 10
            self._write(f"{self._stamp()} {self.name} {pct:3d}% {count}\n")

    def end_line(self) -> None:
        """End an unfinished bar's line (before an error message or another phase)."""
        if self._bar_open:
            self._bar_open = False
            self._write("\n")

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):  # a closed or broken stderr must not stop the job
            pass
