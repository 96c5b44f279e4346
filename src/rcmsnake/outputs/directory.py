"""A run's output directory, written atomically: complete or not there at all.

:class:`OutputDirectory` is a context manager: the run writes into a temporary directory
beside the requested one; on success it is moved into place (replacing an earlier run's
outputs, which it announces on stderr), on any failure -- an error, Ctrl-C or SIGTERM -- it
is removed, with every parent directory the run created. A directory holding files that
rcmsnake did not write is never replaced, nor one holding an input file of the run.
:func:`write_json` stamps every JSON document with its :mod:`~rcmsnake.provenance`.
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

import numpy as np

from ..errors import ScenarioError
from ..provenance import PROVENANCE_KEY, provenance

__all__ = ["OutputDirectory", "Terminated", "write_json"]


class OutputDirectory:
    """``with OutputDirectory(path, known=names) as tmp:`` write the run's files into ``tmp``.

    Args:
        path: The output directory to create or replace.
        known: The file names this kind of run writes; an existing ``path`` holding any other
            file is refused (a run replaces the whole directory).
        inputs: The files the run reads; one inside ``path`` is refused (the run would
            replace its own input).
        announce: When the run succeeded, say on stderr which earlier run's outputs it
            replaces (``rcmsnake: replacing results/ from a run at ...``); a failed run
            replaces nothing and says only its error.

    Raises:
        ScenarioError: ``path`` is the working directory or one of its parents, exists and is
            not a directory, holds files rcmsnake did not write, or holds an input file
            (checked on construction, before any work).

    While the ``with`` block runs in the main thread, SIGTERM raises :class:`Terminated`, a
    ``SystemExit(143)`` (unless the program installed its own handler), so a terminated run
    is cleaned up like an interrupted one: no temporary directory is left behind.
    """

    def __init__(self, path: str | os.PathLike[str], *, known: Iterable[str],
                 inputs: Iterable[str | os.PathLike[str]] = (), announce: bool = True) -> None:
        self.path = Path(path)
        self.known = frozenset(known)
        self.announce = announce
        _check_inputs_outside(self.path, inputs)  # first: the more specific slip
        _check_replaceable(self.path, self.known)
        self._tmp: Path | None = None
        self._created: Path | None = None
        self._sigterm: Any = None

    def __enter__(self) -> Path:
        self._sigterm = _terminate_as_exit()
        try:
            self._created = _first_missing(self.path.parent)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.parent / f".{self.path.name}.tmp-{os.getpid()}"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
        except BaseException:
            _restore_sigterm(self._sigterm)
            raise
        self._tmp = tmp
        return tmp

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        try:
            self._finish(exc_type)
        finally:
            _restore_sigterm(self._sigterm)
            self._sigterm = None

    def _finish(self, exc_type: type[BaseException] | None) -> None:
        tmp, self._tmp = self._tmp, None
        if tmp is None:
            return
        if exc_type is None:
            try:
                if self.announce and self.path.is_dir():  # said only once the run succeeded
                    print(f"rcmsnake: replacing {self.path}/ from a run at {_written_at(self.path)}",
                          file=sys.stderr)
                _move_into_place(tmp, self.path)
                return
            except BaseException:
                _discard(tmp, self._created)
                raise
        _discard(tmp, self._created)


def write_json(path: Path, data: object, *,
               inputs: Iterable[tuple[str, str | os.PathLike[str]]] = ()) -> None:
    """``data`` as indented JSON (numpy scalars and arrays as numbers and lists); a dict gets
    a ``provenance`` object (version, commit, date, dependencies, the ``inputs`` (role, path)
    with their SHA-256) unless it has one."""
    if isinstance(data, dict) and PROVENANCE_KEY not in data:
        data = {**data, PROVENANCE_KEY: provenance(inputs)}
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(data, fh, indent=2, default=_json_default)
        fh.write("\n")


def _json_default(value: object) -> object:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def _check_replaceable(out_dir: Path, known: frozenset[str]) -> None:
    """A run replaces its output directory whole: refuse one holding anything else, and
    the working directory or one of its parents."""
    resolved = out_dir.resolve()
    cwd = Path.cwd().resolve()
    if resolved == cwd or resolved in cwd.parents:
        raise ScenarioError(
            f"output directory {out_dir} is the working directory or holds it; a run replaces "
            "its output directory whole: choose a new one, e.g. --out results"
        )
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise ScenarioError(f"output path {out_dir} exists and is not a directory")
    foreign = sorted(p.name for p in out_dir.iterdir() if p.name not in known)
    if foreign:
        raise ScenarioError(
            f"output directory {out_dir} holds files rcmsnake did not write "
            f"({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''}); "
            "choose another --out, a run replaces the whole directory"
        )


def _check_inputs_outside(out_dir: Path, inputs: Iterable[str | os.PathLike[str]]) -> None:
    """A run replaces its output directory: refuse one that holds a file the run reads."""
    resolved = out_dir.resolve()
    for name in inputs:
        if not name:
            continue
        p = Path(name).resolve()
        if p == resolved or resolved in p.parents:
            raise ScenarioError(
                f"input file {name} lies inside the output directory {out_dir}/, which this run "
                "replaces: move the file out of it or choose another --out"
            )


def _written_at(directory: Path) -> str:
    """When the files of ``directory`` were last written (UTC), for the replacement notice."""
    try:
        stamps = [p.stat().st_mtime for p in directory.iterdir()] or [directory.stat().st_mtime]
    except OSError:
        return "an unknown time"
    return datetime.datetime.fromtimestamp(max(stamps), datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


class Terminated(SystemExit):
    """SIGTERM arrived while an output directory was being written (exit status 143)."""


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise Terminated(128 + signum)


def _terminate_as_exit() -> Any:
    """Make SIGTERM raise SystemExit (so ``with`` blocks clean up); return what to restore, or
    None when left alone (not the main thread, or the program has its own handler)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    try:
        if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
            return None
        signal.signal(signal.SIGTERM, _on_sigterm)
    except (ValueError, OSError, AttributeError):  # no SIGTERM here, or not allowed
        return None
    return signal.SIG_DFL


def _restore_sigterm(previous: Any) -> None:
    if previous is None:
        return
    try:
        signal.signal(signal.SIGTERM, previous)
    except (ValueError, OSError):
        pass


def _first_missing(directory: Path) -> Path | None:
    """The topmost ancestor of ``directory`` (or itself) that does not exist yet."""
    missing = None
    for p in (directory, *directory.parents):
        if p.exists():
            break
        missing = p
    return missing


def _discard(tmp_dir: Path | None, created: Path | None) -> None:
    if tmp_dir is not None:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    if created is not None:
        shutil.rmtree(created, ignore_errors=True)


def _move_into_place(tmp_dir: Path, out_dir: Path) -> None:
    old = None
    if out_dir.exists():
        old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}-{time.monotonic_ns()}"
        os.replace(out_dir, old)
    os.replace(tmp_dir, out_dir)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
