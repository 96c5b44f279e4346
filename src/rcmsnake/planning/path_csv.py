"""Path files: CSV with columns ``x_mm, y_mm, z_mm`` (and a sweep's ``hole``), read into
metres and written from them.

A file may record the frame of its points in a comment line before the header
(``# frame = world``), which :func:`read_path_csv_file` returns. A reader refuses binary
content, overlong lines, metres-looking or implausibly large values, naming the file and
the line.
"""

from __future__ import annotations

import csv
import math
import os
from array import array
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ..errors import DataFileError, InputError
from ..fileio import atomic_file
from ..validation import METRES_LOOK_MM, polyline_array

__all__ = ["CSV_COLUMNS", "MAX_CSV_ROWS", "PATH_FRAMES", "PathCsv", "read_path_csv", "read_path_csv_file",
           "read_path_csv_lines", "write_path_csv"]

CSV_COLUMNS = ("x_mm", "y_mm", "z_mm")
PATH_FRAMES = ("hole", "world")
"""The frames a path CSV can record in its ``# frame = ...`` line."""
MAX_CSV_ROWS = 1_000_000
"""A path file with more data rows than this is refused (a 1 kHz path of 16 min)."""
_MAX_LINE_BYTES = 1 << 20
_IMPLAUSIBLE_MM = 2000.0  # [mm]: farther than the arm reaches


def _fail(path: Path, line: int | str | None, problem: str) -> DataFileError:
    """The error for ``problem`` at ``line`` (a number, a range text, or None: whole file)."""
    if line is None:
        return DataFileError(f"{path}: {problem}")
    where = f"line {line}" if isinstance(line, int) else line
    return DataFileError(f"{path}: {where}: {problem}")


def _text_lines(path: Path, fh: BinaryIO) -> Iterator[str]:
    """Yield the decoded lines of a binary file handle, refusing binary content per line."""
    lineno = 0
    while True:
        raw = fh.readline(_MAX_LINE_BYTES + 1)
        if not raw:
            return
        lineno += 1
        if len(raw) > _MAX_LINE_BYTES:
            raise _fail(path, lineno, f"line longer than {_MAX_LINE_BYTES} bytes; not a path CSV")
        if b"\x00" in raw:
            raise _fail(path, lineno, "binary data (NUL byte); expected a UTF-8 text CSV")
        try:
            text = raw.decode("utf-8-sig" if lineno == 1 else "utf-8")
        except UnicodeDecodeError as err:
            raise _fail(path, lineno, f"not UTF-8 text ({err.reason} at byte {err.start}); "
                                      "expected a text CSV") from None
        yield text


def read_path_csv(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a path CSV with columns ``x_mm, y_mm, z_mm`` and return it in metres, shape (N, 3).

    See :func:`read_path_csv_lines`, which also returns each point's line in the file.
    """
    return read_path_csv_lines(path)[0]


def read_path_csv_lines(path: str | os.PathLike[str]) -> tuple[np.ndarray, list[int]]:
    """Read a path CSV: the points in metres (N, 3) and the file line of each point.

    See :func:`read_path_csv_file`, which also returns the frame the file records.
    """
    csv_file = read_path_csv_file(path)
    return csv_file.points, csv_file.lines


@dataclass(frozen=True, eq=False)
class PathCsv:
    """A path CSV as read: points [m] (N, 3), each point's line, and the recorded frame.

    Attributes:
        points: (N, 3) path points [m], in the file's frame.
        lines: The file line of each point.
        frame: "hole" or "world" when the file records it (``# frame = world`` before the
            header), else None (files written before the record: the reader's default).
    """

    points: np.ndarray
    lines: list[int]
    frame: str | None


def read_path_csv_file(path: str | os.PathLike[str], *, one_hole: bool = True) -> PathCsv:
    """Read a path CSV: its points in metres (N, 3), the file line of each point and its frame.

    Lines starting with ``#`` are comments; one before the header of the form
    ``# frame = hole`` or ``# frame = world`` (or ``# frame: world``) records the frame of
    the points. The header is
    required; columns may come in any order, names are case-insensitive,
    extra columns are ignored (but a ``hole`` column, a sweep's, must hold one value: a path
    is one hole's, unless ``one_hole`` is False: the viewer draws a sweep's every hole) and
    blank lines skipped. Consecutive duplicate points are
    dropped. Every problem raises :class:`DataFileError` naming the file and the line:
    unreadable or binary file, missing column, empty or non-numeric or non-finite cell,
    no points, more than 1e6 rows, values that look like metres (every |coordinate| <
    0.5 mm) or lie beyond 2000 mm, an unknown or repeated frame record. A file whose rows
    all hold one point is a zero-length path (that point, twice).
    """
    p = Path(path)
    if p.is_dir():
        raise _fail(p, None, "is a directory, expected a path CSV file")
    try:
        fh = open(p, "rb")
    except OSError as err:
        raise _fail(p, None, f"cannot read path file: {err.strerror or err}") from None
    with fh:
        try:
            head = fh.read(8192)
            fh.seek(0)
        except OSError as err:
            raise _fail(p, None, f"cannot read path file: {err.strerror or err}") from None
        if b"\x00" in head:
            line = head[: head.index(b"\x00")].count(b"\n") + 1
            raise _fail(p, line, "binary data (NUL byte); expected a UTF-8 text CSV")
        try:
            coords, rows, last_line, frame = _parse(p, fh, one_hole)
        except OSError as err:
            raise _fail(p, None, f"cannot read path file: {err.strerror or err}") from None
    pts = np.frombuffer(coords, dtype=float).reshape(-1, 3)
    if pts.shape[0] == 0:
        raise _fail(p, last_line, "no path points")
    if pts.shape[0] == 1:  # every row the same point: a zero-length path (hold there)
        pts = np.vstack((pts, pts))
        rows = rows * 2
    big = np.abs(pts)
    worst = int(np.argmax(big.max(axis=1)))
    if big[worst].max() > _IMPLAUSIBLE_MM:
        raise _fail(p, rows[worst], f"implausible coordinate {pts[worst].tolist()} mm "
                                    f"(beyond {_IMPLAUSIBLE_MM:g} mm); columns must be in mm")
    if big.max() < METRES_LOOK_MM:
        raise _fail(p, f"lines {rows[0]}-{rows[-1]}",
                    f"every |coordinate| is below {METRES_LOOK_MM} mm: values look like metres; "
                    "this file's columns are in mm (x_mm, y_mm, z_mm)")
    return PathCsv(pts / 1000.0, rows, frame)


def _frame_record(p: Path, line: int, comment: str) -> str | None:
    """The frame of a ``# frame = X`` comment line (None for any other comment)."""
    body = comment.lstrip("#")
    key, sep, value = body.partition("=")
    if not sep:  # "# frame: world" reads the same
        key, sep, value = body.partition(":")
    if not sep or key.strip().lower() != "frame":
        return None
    frame = value.strip().strip("'\"").lower()
    if frame not in PATH_FRAMES:
        raise _fail(p, line, f"unknown frame {value.strip()!r} in the frame record; expected "
                             f"'# frame = hole' or '# frame = world'")
    return frame


def _parse(p: Path, fh: BinaryIO, one_hole: bool = True) -> tuple[array, list[int], int, str | None]:
    """Parse the CSV body: (flat xyz in mm, source line of each point, last line number,
    recorded frame or None)."""
    reader = csv.reader(_text_lines(p, fh))
    header: list[str] | None = None
    frame: str | None = None
    cols: list[int] = []
    coords = array("d")
    rows: list[int] = []
    n_data = 0
    prev: tuple[float, float, float] | None = None
    hole_col: int | None = None  # a sweep's path.csv: the hole of each point (one polyline a hole)
    hole: str | None = None
    try:
        for cells in reader:
            line = reader.line_num
            if not cells or all(not c.strip() for c in cells):
                continue
            if cells[0].lstrip().startswith("#"):
                record = _frame_record(p, line, ",".join(cells).strip()) if header is None else None
                if record is not None:
                    if frame is not None:
                        raise _fail(p, line, "a second frame record; a file has one frame")
                    frame = record
                continue
            if header is None:
                header = [c.strip().lower() for c in cells]
                cols = _columns(p, line, header)
                hole_col = header.index("hole") if one_hole and header.count("hole") == 1 else None
                continue
            n_data += 1
            if n_data > MAX_CSV_ROWS:
                raise _fail(p, line, f"more than {MAX_CSV_ROWS} data rows; refusing a path this "
                                     "large (resample it)")
            xyz = []
            for name, col in zip(CSV_COLUMNS, cols):
                if col >= len(cells):
                    raise _fail(p, line, f"column {name!r} is missing: the row has only "
                                         f"{len(cells)} cells, the header has {len(header)}")
                cell = cells[col].strip()
                if not cell:
                    raise _fail(p, line, f"column {name!r} is empty")
                try:
                    value = float(cell)
                except ValueError:
                    problem = f"column {name!r}: {cell[:40]!r} is not a number"
                    raise _fail(p, line, problem) from None
                if not math.isfinite(value):
                    raise _fail(p, line, f"column {name!r}: non-finite value {cell[:40]!r}")
                xyz.append(value)
            if hole_col is not None and hole_col < len(cells):
                cell = cells[hole_col].strip()
                if hole is None:
                    hole = cell
                elif cell != hole:
                    raise _fail(p, line, f"the path changes from hole {hole} to hole {cell} (column 'hole'): "
                                         "a sweep through several holes is one path a hole, with the "
                                         "tool withdrawn between them; keep one hole's rows")
            point = (xyz[0], xyz[1], xyz[2])
            if point == prev:
                continue
            prev = point
            coords.extend(point)
            rows.append(line)
    except csv.Error as err:
        raise _fail(p, reader.line_num, f"malformed CSV: {err}") from None
    if header is None:
        raise _fail(p, 1, "file is empty; expected a header line 'x_mm,y_mm,z_mm' and points")
    return coords, rows, max(reader.line_num, 1), frame


def _columns(p: Path, line: int, header: list[str]) -> list[int]:
    for name in set(header):
        if name and header.count(name) > 1 and name in CSV_COLUMNS:
            raise _fail(p, line,
                        f"column {name!r} appears {header.count(name)} times in the header")
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        hint = ""
        if _all_numbers(header):
            hint = "; the first line must be the header x_mm,y_mm,z_mm"
        elif any(h in header for h in ("x_m", "y_m", "z_m", "x", "y", "z")):
            hint = "; columns must be named with their unit in mm (x_mm, y_mm, z_mm)"
        found = ",".join(header)[:120]
        raise _fail(p, line, f"missing column(s) {', '.join(missing)} in the header "
                             f"(found {found!r}){hint}")
    return [header.index(c) for c in CSV_COLUMNS]


def _all_numbers(cells: list[str]) -> bool:
    try:
        [float(c) for c in cells]
    except ValueError:
        return False
    return True


def write_path_csv(path: str | os.PathLike[str], points_m: object, *, frame: str | None = None,
                   holes: object = None) -> Path:
    """Write a path [m] to a CSV with columns ``x_mm,y_mm,z_mm``, atomically; return the path.

    ``frame`` ("hole" or "world"), when given, is recorded in a first line ``# frame = ...``,
    which ``rcmsnake simulate --path`` reads. ``holes`` (N,) ints, when given, adds a column
    ``hole``: the hole each point is reached through (a sweep's segments; a reader refuses
    a file of more than one hole). The file is written to a temporary file in the
    same directory and moved into place, so a reader never sees a partial file.
    """
    if frame is not None and frame not in PATH_FRAMES:
        raise InputError(f"path frame must be one of {', '.join(PATH_FRAMES)} or None, got {frame!r}")
    pts = polyline_array(points_m, "path points", min_points=1)
    if np.abs(pts).max() * 1000.0 > _IMPLAUSIBLE_MM:
        raise InputError(f"path points reach {np.abs(pts).max():g} m; pass metres, not mm")
    p = Path(path)
    lines = [f"# frame = {frame}\n"] if frame is not None else []
    if holes is None:
        lines.append("x_mm,y_mm,z_mm\n")
        lines += [f"{x:.6f},{y:.6f},{z:.6f}\n" for x, y, z in (pts * 1000.0).tolist()]
    else:
        h = np.asarray(holes)
        if h.shape != (pts.shape[0],) or not np.issubdtype(h.dtype, np.integer) or (h < 0).any():
            raise InputError(f"holes must be {pts.shape[0]} non-negative integers (one a point), "
                             f"got {h.dtype} {h.shape}")
        lines.append("x_mm,y_mm,z_mm,hole\n")
        mm = (pts * 1000.0).tolist()
        lines += [f"{x:.6f},{y:.6f},{z:.6f},{k}\n" for (x, y, z), k in zip(mm, h.tolist())]
    with atomic_file(p, what="path file") as fh:
        fh.writelines(lines)
    return p
