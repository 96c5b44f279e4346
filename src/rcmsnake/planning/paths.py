"""Lesion geometry and the paths the SDM tip follows (paper section IV, Fig. 6).

This module's one job is the *desired motion*: where the tip should be, and when.

* :class:`HoleFrame` places paths relative to the screw hole: origin at the RCM point, +z
  along the hole axis into the body.
* Built-in generators return dense polylines in the hole frame [m]:
  :func:`lesion_boundary` (an irregular D-shaped lesion contour with two 90-degree corners,
  the paper's hard case), :func:`smooth_loop` (no corners) and :func:`raster_sweep` (the
  surgeon sweeping through the lesion). :data:`BUILTIN_PATHS` maps their names.
* :func:`read_path_csv` / :func:`write_path_csv`: user paths as CSV with columns in mm
  (:mod:`~rcmsnake.planning.path_csv`, importable from here); a file may record the frame
  of its points in a comment line before the header (``# frame = world``), which
  :func:`read_path_csv_file` returns.
* :class:`Reference`: a polyline traversed at constant speed, ``at(t)`` in O(log N).

Units: metres and seconds in the API; CSV files name their units in the header (``x_mm``).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..validation import as_vector, finite_scalar, points_array, polyline_array
from .path_csv import (  # the path files; their names stay importable from here
    PATH_FRAMES,
    PathCsv,
    read_path_csv,
    read_path_csv_file,
    read_path_csv_lines,
    write_path_csv,
)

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

_MM_LOOK_M = 10.0  # [m]: a hole origin this far from the base was given in mm (the API takes metres)
# Below this angle [deg] to world x, the hole frame takes its x axis from world y.
_X_REF_MIN_ANGLE = 10.0


# --------------------------------------------------------------------------- hole frame
def rotate_points(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """``points @ matrix.T`` for points (N, 3) or (3,) and a 3x3 ``matrix``, in blocks of
    2048 rows: BLAS runs a larger product of a tall (N, 3) by a 3x3 matrix on two threads,
    which on a loaded 2-core machine wait for each other (several times slower, and a second
    core's time spent); a block stays on one thread, at the product's own speed."""
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[0] <= _BLOCK:
        return p @ matrix.T
    out = np.empty((p.shape[0], matrix.shape[0]))
    mt = np.asarray(matrix, dtype=float).T
    for i in range(0, p.shape[0], _BLOCK):
        np.matmul(p[i:i + _BLOCK], mt, out=out[i:i + _BLOCK])
    return out


_BLOCK = 2048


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
        pts = points_array(points, "hole-frame points")
        return rotate_points(pts, self._rotation) + self.origin

    def to_hole(self, points: object) -> np.ndarray:
        """World points (N, 3) or (3,) [m] -> hole-frame coordinates, same shape."""
        pts = points_array(points, "world points")
        return rotate_points(pts - self.origin, self._rotation.T)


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
    pts = polyline_array(points, "path points")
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
        pts = polyline_array(points_world, "reference points").copy()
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

    def tick_targets(self, first: int, n: int, dt: float) -> tuple[np.ndarray, None]:
        """Targets (n, 3) at the ticks ``first .. first + n - 1`` (times ``(k + 1) * dt``),
        as :meth:`at` gives them one at a time (the same operations on each element), and
        no posture (None): for the compiled tick loop."""
        t = (np.arange(first, first + n) + 1) * dt
        if not np.all(np.isfinite(t)):
            raise InputError("time must be finite")
        s = self._speed * t
        cum = self._cum
        end = s >= self._length
        s = np.where(s <= 0.0, 0.0, s)
        last = len(cum) - 1
        i = np.where(end, last, np.clip(np.searchsorted(cum, s, side="right") - 1, 0, max(last - 1, 0)))
        nxt = np.minimum(i + 1, last)
        span = cum[nxt] - cum[i]
        f = np.where(end, 0.0, (s - cum[i]) / np.where(span > 0, span, 1.0))
        a, b = self._points[i], self._points[nxt]
        moving = (f != 0.0)[:, None]
        return np.where(moving, a + f[:, None] * (b - a), a), None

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
