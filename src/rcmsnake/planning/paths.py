"""Lesion geometry and the paths the SDM tip follows (paper section IV, Fig. 6).

This module's one job is the *desired motion*: where the tip should be, and when.

* :class:`HoleFrame` places paths relative to the screw hole: origin at the RCM point, +z
  along the hole axis into the body.
* Built-in generators return dense polylines in the hole frame [m]:
  :func:`lesion_boundary` (an irregular D-shaped lesion contour with two 90-degree corners,
  the paper's hard case), :func:`smooth_loop` (no corners) and :func:`raster_sweep` (the
  surgeon sweeping through the lesion). :data:`BUILTIN_PATHS` maps their names.
* :func:`read_path_csv` / :func:`write_path_csv`: user paths as CSV with columns in mm; a
  file may record the frame of its points in a comment line before the header
  (``# frame = world``), which :func:`read_path_csv_file` returns.
* :class:`Reference`: a polyline traversed at constant speed, ``at(t)`` in O(log N).

Units: metres and seconds in the API; CSV files name their units in the header (``x_mm``).
"""

from __future__ import annotations

import csv
import math
import os
from array import array
from bisect import bisect_right
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ..errors import DataFileError, InputError
from ..fileio import atomic_file
from ..validation import METRES_LOOK_MM, as_vector, finite_scalar

__all__ = [
    "BUILTIN_PATHS",
    "DEFAULT_STEP",
    "PATH_FRAMES",
    "HoleFrame",
    "PathCsv",
    "Reference",
    "corner_indices",
    "lesion_boundary",
    "raster_sweep",
    "read_path_csv",
    "read_path_csv_file",
    "read_path_csv_lines",
    "smooth_loop",
    "write_path_csv",
]

DEFAULT_STEP = 0.0005
"""Largest distance between consecutive points of a built-in path [m]."""

CSV_COLUMNS = ("x_mm", "y_mm", "z_mm")
PATH_FRAMES = ("hole", "world")
"""The frames a path CSV can record in its ``# frame = ...`` line."""
MAX_CSV_ROWS = 1_000_000
"""A path file with more data rows than this is refused (a 1 kHz path of 16 min)."""
_MAX_LINE_BYTES = 1 << 20
_IMPLAUSIBLE_MM = 2000.0  # [mm]: farther than the arm reaches
_MM_LOOK_M = 10.0  # [m]: a hole origin this far from the base was given in mm (the API takes metres)
# Below this angle [deg] to world x, the hole frame takes its x axis from world y.
_X_REF_MIN_ANGLE = 10.0


# --------------------------------------------------------------------------- hole frame
@dataclass(frozen=True, eq=False)
class HoleFrame:
    """The frame of a screw hole: origin at the RCM point, +z along the hole axis into the body.

    The x axis is world x projected onto the plane normal to the hole axis (world y when the
    axis is within 10 degrees of world x); ``y = z x x``.

    Attributes:
        origin: The RCM point in the world [m], shape (3,).
        axis: Unit direction of the hole axis in the world, into the body (normalised on
            construction), shape (3,).
    """

    origin: np.ndarray
    axis: np.ndarray
    _rotation: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        origin = as_vector(self.origin, 3, "hole origin").copy()
        if np.abs(origin).max() > _MM_LOOK_M:
            raise InputError(
                f"hole origin {origin.tolist()} m lies beyond {_MM_LOOK_M:g} m of the arm's base: "
                f"did you mean {(origin * 1e-3).tolist()} m? (the API takes metres)"
            )
        axis = as_vector(self.axis, 3, "hole axis").copy()
        norm = float(np.linalg.norm(axis))
        if norm < 1e-12:
            raise InputError(f"hole axis must be a non-zero vector, got {axis.tolist()}")
        z = axis / norm
        ref = np.array([1.0, 0.0, 0.0])
        if abs(float(z @ ref)) > math.cos(math.radians(_X_REF_MIN_ANGLE)):
            ref = np.array([0.0, 1.0, 0.0])
        x = ref - float(ref @ z) * z
        x /= float(np.linalg.norm(x))
        y = np.cross(z, x)
        rot = np.column_stack([x, y, z])
        for arr in (origin, z, rot):
            arr.setflags(write=False)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "axis", z)
        object.__setattr__(self, "_rotation", rot)

    @property
    def rotation(self) -> np.ndarray:
        """Rotation (3, 3) hole -> world; its columns are the hole x, y, z axes in the world."""
        return self._rotation

    @property
    def matrix(self) -> np.ndarray:
        """Homogeneous transform (4, 4) hole -> world."""
        out = np.eye(4)
        out[:3, :3] = self._rotation
        out[:3, 3] = self.origin
        return out

    def to_world(self, points: object) -> np.ndarray:
        """Hole-frame points (N, 3) or (3,) [m] -> world coordinates, same shape."""
        pts = _points(points, "hole-frame points")
        return pts @ self._rotation.T + self.origin

    def to_hole(self, points: object) -> np.ndarray:
        """World points (N, 3) or (3,) [m] -> hole-frame coordinates, same shape."""
        pts = _points(points, "world points")
        return (pts - self.origin) @ self._rotation


def _points(points: object, name: str) -> np.ndarray:
    try:
        arr = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as err:
        raise InputError(f"{name} must be a numeric (N, 3) array: {err}") from None
    if arr.ndim not in (1, 2) or arr.shape[-1] != 3:
        raise InputError(f"{name} must have shape (N, 3) or (3,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite")
    return arr


def _polyline(points: object, name: str, min_points: int = 2) -> np.ndarray:
    arr = _points(points, name)
    if arr.ndim != 2 or arr.shape[0] < min_points:
        raise InputError(f"{name} must have shape (N, 3) with N >= {min_points}, got {arr.shape}")
    return arr


# --------------------------------------------------------------------------- generators
def _resample(piece: np.ndarray, step: float) -> np.ndarray:
    """Resample a dense smooth polyline at equal arc-length spacing <= ``step``, ends kept."""
    seg = np.linalg.norm(np.diff(piece, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(1, math.ceil(s[-1] / step))
    s_new = np.linspace(0.0, s[-1], n + 1)
    return np.column_stack([np.interp(s_new, s, piece[:, k]) for k in range(3)])


def _join(pieces: list[np.ndarray], step: float) -> np.ndarray:
    """Resample each smooth piece on its own (so corners stay exact vertices) and chain them."""
    out = [_resample(pieces[0], step)]
    for piece in pieces[1:]:
        out.append(_resample(piece, step)[1:])
    return np.ascontiguousarray(np.vstack(out))


def _check_step(step: object) -> float:
    return finite_scalar(step, "step", lo=0.0, lo_open=True, hi=0.01, unit="m")


def lesion_boundary(depth: float = 0.065, size: float = 0.030, *, tilt: float = 0.15,
                    relief: float = 0.003, step: float = DEFAULT_STEP) -> np.ndarray:
    """The boundary of a simulated osteolytic lesion (paper Fig. 6), in the hole frame [m].

    An irregular D: a lumpy arc closed by a straight chord (the lesion's edge along the
    implant), meeting at two sharp 90-degree corners at ``x = -size/2`` and ``x = +size/2``.
    The contour lies on a tilted, gently undulating surface, so its z varies by several mm.
    The loop starts and ends at the middle of the chord, so both corners are interior points.

    Args:
        depth: Mean depth of the contour along the hole axis [m].
        size: Width of the lesion (corner to corner, along hole x) [m]; its y extent is
            about 0.8 of it.
        tilt: Slope dz/dx of the lesion surface [m/m].
        relief: Amplitude of the surface undulation [m].
        step: Largest distance between consecutive points [m].

    Returns:
        (N, 3) closed polyline (last point equals the first).
    """
    depth = finite_scalar(depth, "depth", lo=0.0, lo_open=True, unit="m")
    size = finite_scalar(size, "size", lo=0.0, lo_open=True, unit="m")
    tilt = finite_scalar(tilt, "tilt", unit="m/m")
    relief = finite_scalar(relief, "relief", lo=0.0, unit="m")
    step = _check_step(step)
    a = 0.5 * size
    b = 0.8 * size
    y0 = -0.42 * size  # chord position: centres the blob on the hole axis

    def surface(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return depth + tilt * x + relief * np.sin(2.1 * x / a + 0.6) * np.cos(1.7 * y / b)

    # Arc from the right corner (theta = 0) over the top to the left corner (theta = pi).
    # The lumps are scaled by sin^2(theta): r = 1 with zero slope at both ends, so the arc
    # meets the chord at exactly x = +-a and leaves it at 90 degrees.
    theta = np.linspace(0.0, math.pi, 4001)
    lumps = 0.22 * np.sin(3.0 * theta + 0.5) - 0.10 * np.cos(5.0 * theta) + 0.08
    r = 1.0 + np.sin(theta) ** 2 * lumps
    xa = a * r * np.cos(theta)
    ya = y0 + b * r * np.sin(theta)
    arc = np.column_stack([xa, ya, surface(xa, ya)])

    def chord(x_from: float, x_to: float) -> np.ndarray:
        x = np.linspace(x_from, x_to, 2001)
        y = np.full_like(x, y0)
        return np.column_stack([x, y, surface(x, y)])

    pieces = [chord(0.0, a), arc, chord(-a, 0.0)]
    pts = _join(pieces, step)
    pts[-1] = pts[0]
    return pts


def smooth_loop(depth: float = 0.065, size: float = 0.030, *, relief: float = 0.004,
                step: float = DEFAULT_STEP) -> np.ndarray:
    """A smooth closed 3-D loop of lesion size, no corners (curvature continuous), hole frame [m].

    A bean-shaped trigonometric curve: every derivative is continuous, the smallest radius of
    curvature is several mm, so a 0.5 mm step turns by a few degrees at most.

    Args:
        depth: Mean depth along the hole axis [m].
        size: Width of the loop along hole x [m]; its y extent is about 0.75 of it.
        relief: Amplitude of the depth variation along the loop [m].
        step: Largest distance between consecutive points [m].

    Returns:
        (N, 3) closed polyline (last point equals the first).
    """
    depth = finite_scalar(depth, "depth", lo=0.0, lo_open=True, unit="m")
    size = finite_scalar(size, "size", lo=0.0, lo_open=True, unit="m")
    relief = finite_scalar(relief, "relief", lo=0.0, unit="m")
    step = _check_step(step)
    t = np.linspace(0.0, 2.0 * math.pi, 8001)
    a = 0.5 * size
    x = a * (np.cos(t) + 0.12 * np.cos(2 * t) - 0.12)  # spans [-a, a]
    y = 0.75 * a * (np.sin(t) - 0.15 * np.sin(2 * t) + 0.05 * np.sin(3 * t))
    z = depth + relief * np.sin(2 * t + 0.4) + 0.1 * x
    pts = _resample(np.column_stack([x, y, z]), step)
    pts[-1] = pts[0]
    return pts


def raster_sweep(depth: float = 0.065, width: float = 0.030, height: float = 0.020,
                 spacing: float = 0.004, *, step: float = DEFAULT_STEP) -> np.ndarray:
    """A boustrophedon sweep of a ``width`` x ``height`` rectangle at ``depth``, hole frame [m].

    Lanes run along hole x and are at most ``spacing`` apart in y (the lane count is rounded
    up so the first and last lanes lie on the rectangle's edges). The path turns 90 degrees
    at every lane end; it starts at (-width/2, -height/2) and is open.

    Args:
        depth: Depth of the swept plane along the hole axis [m].
        width: Rectangle extent along hole x [m].
        height: Rectangle extent along hole y [m].
        spacing: Largest distance between neighbouring lanes [m].
        step: Largest distance between consecutive points [m].
    """
    depth = finite_scalar(depth, "depth", lo=0.0, lo_open=True, unit="m")
    width = finite_scalar(width, "width", lo=0.0, lo_open=True, unit="m")
    height = finite_scalar(height, "height", lo=0.0, lo_open=True, unit="m")
    spacing = finite_scalar(spacing, "spacing", lo=0.0, lo_open=True, unit="m")
    step = _check_step(step)
    lanes = math.ceil(height / spacing - 1e-9) + 1
    if lanes > 10_000:
        raise InputError(f"raster_sweep: {lanes} lanes is too many; increase spacing ({spacing} m)")
    ys = np.linspace(-0.5 * height, 0.5 * height, lanes)
    corners = []
    for k, y in enumerate(ys):
        xs = (-0.5 * width, 0.5 * width) if k % 2 == 0 else (0.5 * width, -0.5 * width)
        corners += [(xs[0], y, depth), (xs[1], y, depth)]
    vertices = np.array(corners)
    pieces = [vertices[i:i + 2] for i in range(len(vertices) - 1)]
    return _join(pieces, step)


BUILTIN_PATHS: dict[str, Callable[..., np.ndarray]] = {
    "lesion": lesion_boundary,
    "smooth": smooth_loop,
    "raster": raster_sweep,
}
"""Name -> generator of a hole-frame path [m]; each takes ``depth`` as its first argument."""


def corner_indices(points: object, angle_deg: float = 60.0) -> np.ndarray:
    """Indices of the vertices where the polyline turns by more than ``angle_deg``.

    The turn at vertex i is the angle between the segments (i-1, i) and (i, i+1); repeated
    points are skipped. For a closed polyline (last point equal to the first) the closing
    vertex is tested too and reported as index 0.
    """
    pts = _polyline(points, "path points")
    angle = finite_scalar(angle_deg, "angle_deg", lo=0.0, hi=180.0, unit="deg")
    seg = np.diff(pts, axis=0)
    length = np.linalg.norm(seg, axis=1)
    keep = length > 1e-12
    idx = np.nonzero(keep)[0]  # segment k runs from vertex idx[k] to idx[k] + 1
    if idx.size < 2:
        return np.zeros(0, dtype=np.intp)
    unit = seg[keep] / length[keep][:, None]
    cos_turn = np.einsum("ij,ij->i", unit[:-1], unit[1:])
    vertex = idx[1:]  # the vertex where segment k ends and k+1 starts (repeats skipped)
    limit = math.cos(math.radians(angle))
    found = list(vertex[cos_turn < limit])
    closed = bool(np.all(pts[0] == pts[-1]))
    if closed and float(unit[-1] @ unit[0]) < limit:
        found.insert(0, 0)
    return np.asarray(found, dtype=np.intp)


# --------------------------------------------------------------------------- CSV files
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
    pts = _polyline(points_m, "path points", min_points=1)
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


# --------------------------------------------------------------------------- reference
class Reference:
    """A polyline traversed at constant speed: the target position at every time.

    Args:
        points_world: Path vertices (N, 3) in the world [m], N >= 2. Repeated points are
            allowed (they take no time); an all-equal path has length and duration 0.
        speed: Tip speed along the path [m/s].

    ``at(t)`` costs one bisection of the cumulative arc length (O(log N)) and allocates only
    the returned 3-vector, so it suits a control loop of 1e5+ ticks.
    """

    __slots__ = ("_points", "_cum", "_cum_list", "_rows", "_speed", "_length")

    def __init__(self, points_world: object, speed: float) -> None:
        pts = _polyline(points_world, "reference points").copy()
        self._speed = finite_scalar(speed, "speed", lo=0.0, lo_open=True, unit="m/s")
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        pts.setflags(write=False)
        cum.setflags(write=False)
        self._points = pts
        self._cum = cum
        self._cum_list = cum.tolist()
        self._rows = pts.tolist()
        self._length = float(cum[-1])

    @property
    def points(self) -> np.ndarray:
        """The path vertices (N, 3) [m] (read-only)."""
        return self._points

    @property
    def cumulative_length(self) -> np.ndarray:
        """Arc length [m] from the first vertex to each vertex, shape (N,) (read-only)."""
        return self._cum

    @property
    def speed(self) -> float:
        """Traversal speed [m/s]."""
        return self._speed

    @property
    def length(self) -> float:
        """Path length [m]."""
        return self._length

    @property
    def duration(self) -> float:
        """Time to traverse the path [s]."""
        return self._length / self._speed

    def _locate(self, t: float) -> tuple[int, float]:
        """(segment index i, fraction along segment i) at time t; i = N-1 at the end."""
        if not math.isfinite(t):
            raise InputError(f"time must be finite, got {t}")
        s = self._speed * t
        cum = self._cum_list
        if s >= self._length:
            return len(cum) - 1, 0.0
        if s <= 0.0:
            s = 0.0
        # cum[i] <= s < cum[i + 1], so segment i has non-zero length.
        i = bisect_right(cum, s) - 1
        return i, (s - cum[i]) / (cum[i + 1] - cum[i])

    def at(self, t: float) -> np.ndarray:
        """Target position (3,) [m] at time ``t`` [s]; clamped to the ends outside [0, duration]."""
        i, f = self._locate(float(t))
        a = self._rows[i]
        if f == 0.0:
            return np.array(a)
        b = self._rows[i + 1]
        return np.array([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]),
                         a[2] + f * (b[2] - a[2])])

    def index_at(self, t: float) -> int:
        """Index of the last vertex at or before the position at time ``t`` (N-1 at the end)."""
        return self._locate(float(t))[0]

    def sample(self, times: object) -> np.ndarray:
        """Target positions (K, 3) [m] at many times (K,) [s] at once (vectorised ``at``)."""
        ts = np.asarray(times, dtype=float)
        if ts.ndim != 1 or not np.all(np.isfinite(ts)):
            raise InputError(f"times must be a finite 1-D array, got shape {ts.shape}")
        s = np.clip(self._speed * ts, 0.0, self._length)
        if self._length == 0.0:
            return np.repeat(self._points[:1], ts.shape[0], axis=0)
        return np.column_stack([np.interp(s, self._cum, self._points[:, k]) for k in range(3)])
