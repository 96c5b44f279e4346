"""A run's output directory, written atomically: complete or not there at all.

:class:`OutputDirectory` is a context manager: the run writes into a temporary directory
beside the requested one; on success it is moved into place (replacing an earlier run's
outputs), on any failure it is removed, with every parent directory the run created. A
directory holding files that rcmsnake did not write is never replaced.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType

import numpy as np

from ..errors import ScenarioError

__all__ = ["OutputDirectory", "write_json"]


class OutputDirectory:
    """``with OutputDirectory(path, known=names) as tmp:`` write the run's files into ``tmp``.

    Args:
        path: The output directory to create or replace.
        known: The file names this kind of run writes; an existing ``path`` holding any other
            file is refused (a run replaces the whole directory).

    Raises:
        ScenarioError: ``path`` is the working directory or one of its parents, exists and is
            not a directory, or holds files rcmsnake did not write (checked on construction,
            before any work).
    """

    def __init__(self, path: str | os.PathLike[str], *, known: Iterable[str]) -> None:
        self.path = Path(path)
        self.known = frozenset(known)
        _check_replaceable(self.path, self.known)
        self._tmp: Path | None = None
        self._created: Path | None = None

    def __enter__(self) -> Path:
        self._created = _first_missing(self.path.parent)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.parent / f".{self.path.name}.tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        self._tmp = tmp
        return tmp

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        tmp, self._tmp = self._tmp, None
        if tmp is None:
            return
        if exc_type is None:
            try:
                _move_into_place(tmp, self.path)
                return
            except BaseException:
                _discard(tmp, self._created)
                raise
        _discard(tmp, self._created)


def write_json(path: Path, data: object) -> None:
    """``data`` as indented JSON (numpy scalars and arrays as numbers and lists)."""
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
