"""The interactive 3-D viewer: one self-contained, offline HTML page per results directory.

:func:`write_viewer` reads a results directory (``trajectory.csv``, ``metrics.json`` and,
for a sweep, ``path.csv``, ``coverage.json``, ``lesion.npz``), rebuilds the robot from the
scenario recorded in ``metrics.json`` with rcmsnake's own kinematics, and writes
``viewer.html``: the arm with its real meshes placed by the logged joint angles, the
actuation unit, the SDM body, every screw hole with its epsilon cylinder, the desired path
and the achieved tip trace, and for a sweep the lesion, its unreachable part and the
removed volume growing with time. With ``[collision] enabled`` in the recorded scenario,
the boundary of the free space F of hole 0 (bone and the cup around bore, channel, lesion
and mask; :mod:`rcmsnake.planning.freespace`) as a translucent surface, and, from
``body.csv``, every frame's shaft and body samples coloured by their clearance to bone.

The page embeds three.js (npm, MIT; see :mod:`.jsassets`) and all scene data as one
gzip-compressed, base64-encoded block; a Content-Security-Policy meta tag forbids every
request (``default-src 'none'``), so the page opens from disk and never touches the
network. It writes a self-check into the element ``#selfcheck``: ``ok`` once a frame was
rendered and an ID pass found pixels of the arm (whole-arm camera) and of the SDM (RCM
camera), else ``fail: <why>``.

URL fragment: ``#view=arm|rcm&frame=N&speed=X&play=1&inset=0`` opens at a view and frame;
``ids=1`` shows the ID pass itself (arm red, SDM green, actuation unit blue), for tests.

Needs the ``[viewer]`` extra (example-robot-data, trimesh, pycollada) and, once, npm.
"""

from __future__ import annotations

import base64
import csv
import gzip
import json
import math
import os
import sys
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataFileError, InputError, RcmSnakeError
from ..fileio import atomic_file
from ..kinematics.robot import CoupledRobot
from ..kinematics.sdm import SNAKE_LENGTH
from .figures import snake_curve
from .jsassets import CORE_IMPORT, THREE_IMPORT, AssetError, three_sources

__all__ = ["MAX_FRAMES", "MAX_TRACE_POINTS", "REQUIRED_COLUMNS", "ViewerData", "load_results",
           "read_viewer_data", "require_viewer", "write_viewer"]

MAX_FRAMES = 1000
"""At most this many animation frames (robot poses) are stored; longer runs are decimated."""
MAX_TRACE_POINTS = 20000
"""At most this many points of the tip and target traces are stored."""
SDM_SAMPLES = 24
"""Points along each drawn SDM body."""
MAX_LESION_VOXELS = 2_000_000
"""A lesion grid with more voxels in its mask than this is refused (the page would crawl)."""
MAX_BONE_FACES = 600_000
"""At most this many faces of the bone surface are drawn (more: the surface is left out, said so)."""
CLEARANCE_SCALE_MM = 3.0
"""Clearance [mm] at the top of the body's colour scale (a tube's radius: 0 is touching bone)."""

REQUIRED_COLUMNS = ("t_s", "q1_rad", "q2_rad", "q3_rad", "q4_rad", "q5_rad", "q6_rad", "cable_mm",
                    "tip_x_mm", "tip_y_mm", "tip_z_mm", "target_x_mm", "target_y_mm", "target_z_mm",
                    "tip_error_mm", "rcm_dist_mm", "status")
_NUMERIC = REQUIRED_COLUMNS[:-1]
_SCHEMATIC_LABEL = "schematic links (example-robot-data has no {arm} meshes)"
SDM_LABEL = ("SDM body: constant-curvature arc leaving the snake base along the shaft and "
             "ending at the logged tip (the fitted model gives the tip only)")


# --------------------------------------------------------------------------- reading
@dataclass
class ViewerData:
    """What a results directory holds, read and checked (world frame, SI units).

    Attributes:
        directory: The results directory.
        columns: trajectory.csv's numeric columns (as written, mm / rad / s).
        status: Each tick's status text.
        scenario: The scenario recorded in metrics.json, rebuilt (a ``Scenario``).
        metrics: The rest of metrics.json.
        path: Desired path (N, 3) [m]: path.csv if present, else the logged targets.
        path_source: Where ``path`` came from.
        coverage: coverage.json, if present.
        lesion: lesion.npz's arrays, if present.
        holes: Every screw hole of the cup (hole 0 first).
        body: body.csv (a run with collisions on), if present (see :func:`_read_body`):
            ``tick`` (T,), ``start`` (T + 1,), ``parts`` (N,), ``points`` (N, 3) [m, world],
            ``clearance`` (N,) [m].
    """

    directory: Path
    columns: dict[str, np.ndarray]
    status: list[str]
    scenario: Any
    metrics: dict[str, Any]
    path: np.ndarray
    path_source: str
    coverage: dict[str, Any] | None = None
    lesion: dict[str, np.ndarray] | None = None
    holes: list[dict[str, Any]] = field(default_factory=list)
    body: dict[str, np.ndarray] | None = None
    path_lines: list[int] | None = None


def _read_trajectory(path: Path) -> tuple[dict[str, np.ndarray], list[str]]:
    try:
        fh = open(path, newline="", encoding="utf-8")
    except OSError as err:
        raise DataFileError(f"{path}: cannot read trajectory: {err.strerror or err}") from None
    with fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise DataFileError(f"{path}: empty file, expected a trajectory CSV") from None
        except (UnicodeDecodeError, csv.Error) as err:
            raise DataFileError(f"{path}: line 1: not a CSV text file ({err})") from None
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise DataFileError(f"{path}: line 1: missing column(s) {', '.join(missing)}")
        pick = [header.index(c) for c in _NUMERIC]
        st = header.index("status")
        # A sweep's: each tick's phase (cut / transit) and the hole of its segment.
        ph = header.index("phase") if "phase" in header else None
        ho = header.index("hole") if "hole" in header else None
        rows: list[list[float]] = []
        status: list[str] = []
        phases: list[bool] = []
        holes: list[int] = []
        try:
            for row in reader:
                if not row:
                    continue
                line = reader.line_num
                try:
                    values = [float(row[i]) for i in pick]
                    status.append(row[st])
                except (ValueError, IndexError):
                    raise DataFileError(f"{path}: line {line}: expected {len(header)} cells with "
                                        f"numbers in {', '.join(_NUMERIC)}") from None
                if not all(map(math.isfinite, values[:8])):
                    raise DataFileError(f"{path}: line {line}: non-finite time, joint angle or cable")
                if ph is not None:
                    phase = row[ph].strip() if ph < len(row) else ""
                    if phase not in ("cut", "transit"):
                        raise DataFileError(f"{path}: line {line}: column phase must be cut or transit, "
                                            f"got {phase[:20]!r}")
                    phases.append(phase == "cut")
                if ho is not None:
                    cell = row[ho].strip() if ho < len(row) else ""
                    if not cell.isdigit() or len(cell) > 4:
                        raise DataFileError(f"{path}: line {line}: column hole must be a hole index "
                                            f"(0, 1, ...), got {cell[:20]!r}")
                    holes.append(int(cell))
                rows.append(values)
        except (UnicodeDecodeError, csv.Error) as err:
            raise DataFileError(f"{path}: line {reader.line_num}: unreadable ({err})") from None
    if not rows:
        raise DataFileError(f"{path}: no data rows")
    arr = np.array(rows)
    if np.any(np.diff(arr[:, 0]) < 0):
        bad = int(np.argmax(np.diff(arr[:, 0]) < 0)) + 3
        raise DataFileError(f"{path}: line {bad}: t_s goes backwards")
    columns = {c: arr[:, k] for k, c in enumerate(_NUMERIC)}
    if ph is not None:
        columns["cut"] = np.array(phases, dtype=bool)
    if ho is not None:
        columns["hole"] = np.array(holes, dtype=np.int64)
    return columns, status


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise DataFileError(f"{path}: cannot read {what}: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise DataFileError(f"{path}: not a UTF-8 text file") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise DataFileError(f"{path}: malformed JSON at line {err.lineno}: {err.msg}") from None
    if not isinstance(data, dict):
        raise DataFileError(f"{path}: expected a JSON object")
    return data


def _scenario(recorded: dict[str, Any], origin: Path) -> Any:
    """The recorded scenario, rebuilt and checked by rcmsnake's scenario code.

    Top-level sections this rcmsnake does not know (a file from a newer one) are left out:
    the viewer needs only the robot and the holes.
    """
    from ..scenario.schema import load_scenario

    base = load_scenario()
    known = {k: v for k, v in recorded.items() if k in base.data}
    try:
        return base.with_overrides(**known)
    except RcmSnakeError as err:
        raise DataFileError(f"{origin}: its scenario is not valid: {err}") from None


def _holes(scenario: Any) -> list[dict[str, Any]]:
    """Every screw hole of the cup, hole 0 (the one the run went through) first, in metres."""
    names = ["hole"] + [f"implant.holes[{k}]" for k in range(scenario.hole_count - 1)]
    return [{"rcm": frame.origin, "axis": frame.axis, "radius": radius, "name": name}
            for (frame, radius), name in zip(scenario.holes(), names)]


def _read_lesion(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except (OSError, ValueError, EOFError) as err:
        raise DataFileError(f"{path}: unreadable lesion file ({err})") from None
    for key in ("mask", "affine", "removed_at_s", "reachable"):
        if key not in arrays:
            raise DataFileError(f"{path}: has no array '{key}' "
                                "(expected mask, affine, removed_at_s, reachable)")
    mask = arrays["mask"]
    if mask.ndim != 3 or mask.dtype != bool:
        raise DataFileError(f"{path}: 'mask' must be a 3-D bool array, got {mask.dtype} {mask.shape}")
    if max(mask.shape) >= 65535:
        raise DataFileError(f"{path}: 'mask' grid {mask.shape} is too large (each side < 65535)")
    if int(mask.sum()) > MAX_LESION_VOXELS:
        raise DataFileError(f"{path}: the lesion has {int(mask.sum())} voxels, more than {MAX_LESION_VOXELS}")
    affine = arrays["affine"]
    if (affine.shape != (4, 4) or not np.all(np.isfinite(affine))
            or abs(np.linalg.det(affine[:3, :3])) < 1e-12):
        raise DataFileError(f"{path}: 'affine' must be a finite, invertible 4x4 matrix (voxel index -> mm)")
    removed = arrays["removed_at_s"]
    reachable = arrays["reachable"]
    if removed.shape != mask.shape or removed.dtype.kind != "f" or np.any(np.isnan(removed)):
        raise DataFileError(f"{path}: 'removed_at_s' must be floats of the mask's shape {mask.shape} "
                            "(inf where never removed, no NaN)")
    if reachable.shape != mask.shape or reachable.dtype != bool:
        raise DataFileError(f"{path}: 'reachable' must be a bool array of the mask's shape {mask.shape}")
    out = {"mask": mask, "affine": affine.astype(float), "removed_at_s": removed.astype(float),
           "reachable": reachable}
    if "cuttable" in arrays:
        cuttable = arrays["cuttable"]
        if cuttable.shape != mask.shape or cuttable.dtype != bool:
            raise DataFileError(f"{path}: 'cuttable' must be a bool array of the mask's shape {mask.shape}")
        out["cuttable"] = cuttable
    if "component" in arrays:  # each lesion voxel's part, 1.. as coverage.json's components
        part = arrays["component"]
        if (part.shape != mask.shape or part.dtype.kind not in "iu" or part.size and part.min() < 0
                or np.any(part[~mask]) or part.size and part.max() > 65535):
            raise DataFileError(f"{path}: 'component' must be integers of the mask's shape {mask.shape}, "
                                "each lesion voxel's part (1, 2, ...), 0 outside the lesion")
        out["component"] = part.astype(np.int64)
    if "segment" in arrays:  # the segment that cut each voxel first, 1.. as holes_used
        seg = arrays["segment"]
        if (seg.shape != mask.shape or seg.dtype.kind not in "iu" or seg.size and seg.min() < 0
                or np.any((seg > 0) != np.isfinite(removed))):
            raise DataFileError(f"{path}: 'segment' must be integers of the mask's shape {mask.shape}, "
                                "the segment that cut each voxel (1, 2, ...), 0 where never cut")
        out["segment"] = seg.astype(np.int64)
    return out


def _read_body(path: Path, ticks: int) -> dict[str, np.ndarray]:
    """body.csv (:data:`rcmsnake.simulation.freespace_run.BODY_COLUMNS`), checked: ticks
    of trajectory.csv's rows, finite numbers. Samples sorted by tick, part, sample; tick
    ``tick[i]``'s rows are ``start[i]:start[i + 1]`` (a tick's sample count varies with depth)."""
    from ..simulation.freespace_run import BODY_COLUMNS

    try:
        with open(path, encoding="utf-8") as fh:
            header = [h.strip() for h in fh.readline().split(",")]
            if header != list(BODY_COLUMNS):
                raise DataFileError(f"{path}: line 1: expected the columns {','.join(BODY_COLUMNS)}")
            rows = np.loadtxt(fh, delimiter=",", ndmin=2)
    except OSError as err:
        raise DataFileError(f"{path}: cannot read the body samples: {err.strerror or err}") from None
    except (ValueError, UnicodeDecodeError) as err:
        raise DataFileError(f"{path}: not a table of {len(BODY_COLUMNS)} numbers a row ({err})") from None
    if rows.shape[0] == 0 or rows.shape[1] != len(BODY_COLUMNS) or not np.all(np.isfinite(rows)):
        raise DataFileError(f"{path}: expected rows of {len(BODY_COLUMNS)} finite numbers")
    tick = rows[:, 0].astype(np.int64)
    if np.any(rows[:, 0] != tick) or tick.min() < 0 or tick.max() >= ticks:
        raise DataFileError(f"{path}: column tick must hold trajectory.csv's row numbers 0..{ticks - 1}")
    order = np.lexsort((rows[:, 1], rows[:, 2], tick))  # per tick: shaft, body, rim; by sample
    rows, tick = rows[order], tick[order]
    uniq, start = np.unique(tick, return_index=True)
    return {"tick": uniq, "start": np.append(start, len(tick)), "parts": rows[:, 2].astype(np.uint8),
            "points": rows[:, 3:6] * 1e-3, "clearance": rows[:, 7] * 1e-3}


def load_results(directory: str | Path) -> ViewerData:
    """Read and check the files of a results directory (see the module docstring)."""
    d = Path(directory)
    if not d.is_dir():
        raise DataFileError(f"{d}: not a results directory (no such directory)")
    for name in ("trajectory.csv", "metrics.json"):
        if not (d / name).is_file():
            raise DataFileError(f"{d}: not a results directory (no {name}); run 'rcmsnake simulate' first")
    columns, status = _read_trajectory(d / "trajectory.csv")
    metrics = _read_json(d / "metrics.json", "metrics")
    recorded = metrics.pop("scenario", None)
    if not isinstance(recorded, dict) or not isinstance(recorded.get("robot"), dict):
        raise DataFileError(f"{d / 'metrics.json'}: has no 'scenario' object with a 'robot' table "
                            "(written by an older rcmsnake: rerun the simulation)")
    scenario = _scenario(recorded, d / "metrics.json")
    holes = _holes(scenario)
    if (d / "path.csv").is_file():
        from ..planning.paths import read_path_csv_file

        parsed = read_path_csv_file(d / "path.csv", one_hole=False)  # a sweep: every hole's
        path, lines, source = parsed.points, list(parsed.lines), "path.csv"
        if len(lines) != path.shape[0]:  # a one-point file comes back doubled
            lines = (lines * path.shape[0])[:path.shape[0]]
    else:
        path = np.column_stack([columns[f"target_{a}_mm"] for a in "xyz"]) * 1e-3
        path = path[np.all(np.isfinite(path), axis=1)]
        source, lines = "logged targets", None
    coverage = _read_json(d / "coverage.json", "coverage") if (d / "coverage.json").is_file() else None
    lesion = _read_lesion(d / "lesion.npz") if (d / "lesion.npz").is_file() else None
    body = _read_body(d / "body.csv", len(status)) if (d / "body.csv").is_file() else None
    return ViewerData(d, columns, status, scenario, metrics, path, source, coverage, lesion, holes, body,
                      lines)


def _robot(data: ViewerData) -> CoupledRobot:
    """The robot of the recorded scenario, built by rcmsnake's scenario code."""
    try:
        return data.scenario.robot()
    except RcmSnakeError as err:
        raise DataFileError(f"{data.directory / 'metrics.json'}: its scenario does not build a robot: "
                            f"{err}") from None


# --------------------------------------------------------------------------- scene data
class _Blob:
    """Named typed arrays packed into one binary block (8-byte aligned), with a JSON index."""

    def __init__(self) -> None:
        self.index: dict[str, dict[str, Any]] = {}
        self.chunks: list[bytes] = []
        self.size = 0

    def add(self, name: str, array: np.ndarray | bytes) -> str:
        if isinstance(array, bytes):
            raw, dtype, shape = array, "utf8", [len(array)]
        else:
            arr = np.ascontiguousarray(array)
            dtype = {np.dtype(np.float32): "f32", np.dtype(np.uint32): "u32", np.dtype(np.uint16): "u16",
                     np.dtype(np.int8): "i8", np.dtype(np.uint8): "u8"}[arr.dtype]
            raw, shape = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes(), list(arr.shape)
        pad = (-self.size) % 8
        if pad:
            self.chunks.append(b"\0" * pad)
            self.size += pad
        self.index[name] = {"dtype": dtype, "shape": shape, "offset": self.size, "bytes": len(raw)}
        self.chunks.append(raw)
        self.size += len(raw)
        return name

    def pack(self, meta: dict[str, Any]) -> bytes:
        head = json.dumps({"arrays": self.index, "size": self.size, "meta": meta}, separators=(",", ":"),
                          allow_nan=False).encode("utf-8")
        head += b" " * ((-(len(head) + 8)) % 8)
        # "RCMV", header length, header; then the binary part, to which the offsets refer.
        return b"RCMV" + len(head).to_bytes(4, "little") + head + b"".join(self.chunks)


def _stride(n: int, limit: int) -> np.ndarray:
    """Indices 0..n-1 decimated to at most ``limit``, always keeping the last."""
    if n <= limit:
        return np.arange(n)
    idx = np.linspace(0, n - 1, limit).round().astype(int)
    return np.unique(idx)


def _quantised(blob: _Blob, key: str, positions: np.ndarray) -> dict[str, Any]:
    lo = positions.min(axis=0)
    span = np.maximum(positions.max(axis=0) - lo, 1e-9)
    q = np.round((positions - lo) / span * 65535.0).astype(np.uint16)
    blob.add(key, q)
    return {"array": key, "lo": lo.tolist(), "span": span.tolist()}


def _mesh_parts(blob: _Blob, arm: Any) -> tuple[list[list[dict[str, Any]]], list[list[float]], str]:
    from .meshes import arm_meshes

    meshes = arm_meshes(arm)
    if meshes is None:
        return [], [np.eye(4)[:3].ravel().tolist() for _ in range(7)], _SCHEMATIC_LABEL.format(arm=arm.name)
    links = []
    for i, parts in enumerate(meshes.links):
        out = []
        for j, part in enumerate(parts):
            key = f"mesh{i}_{j}"
            idx = part.indices.astype(np.uint16 if part.positions.shape[0] < 65536 else np.uint32)
            out.append({
                "positions": _quantised(blob, key + "_p", part.positions),
                "normals": blob.add(key + "_n", np.round(part.normals * 127.0).astype(np.int8)),
                "indices": blob.add(key + "_i", idx),
                "color": list(part.color),
            })
        links.append(out)
    offsets = [m[:3].ravel().tolist() for m in meshes.offsets]
    return links, offsets, meshes.source


def _voxel_surface(mask: np.ndarray, *, outside: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Outer faces of a voxel set as quads: corner grid coordinates (4F, 3) uint16 and
    triangle indices (2F, 3) uint32, wound counter-clockwise seen from outside. ``outside``:
    what lies beyond the grid (True: the set goes on, no faces on the grid's walls)."""
    padded_set = np.pad(mask, 1)
    padded = np.pad(mask, 1, constant_values=outside)  # the neighbours, beyond the grid too
    corners = []
    for axis in range(3):
        for sign in (1, -1):
            nb = np.roll(padded, -sign, axis=axis)
            face = padded_set & ~nb
            ijk = np.argwhere(face[1:-1, 1:-1, 1:-1])  # voxel indices of faces on this side
            if ijk.shape[0] == 0:
                continue
            u, v = (axis + 1) % 3, (axis + 2) % 3
            base = ijk.copy()
            if sign > 0:
                base[:, axis] += 1
            quad = np.repeat(base[:, None, :], 4, axis=1)
            order = ((0, 0), (1, 0), (1, 1), (0, 1)) if sign > 0 else ((0, 0), (0, 1), (1, 1), (1, 0))
            for k, (du, dv) in enumerate(order):
                quad[:, k, u] += du
                quad[:, k, v] += dv
            corners.append(quad)
    if not corners:
        return np.zeros((0, 3), np.uint16), np.zeros((0, 3), np.uint32)
    quads = np.concatenate(corners)
    n = quads.shape[0]
    start = np.arange(n, dtype=np.uint32)[:, None] * 4
    tris = np.concatenate([start + np.array([0, 1, 2], np.uint32), start + np.array([0, 2, 3], np.uint32)])
    return quads.reshape(-1, 3).astype(np.uint16), tris


MAX_PART_SURFACES = 24
"""At most this many parts (components) get a surface of what was left of them."""


def _lesion_meta(blob: _Blob, lesion: dict[str, np.ndarray], segment_ends: np.ndarray) -> dict[str, Any]:
    """The lesion's surfaces, its removed voxels in time order with the segment (by the end
    times ``segment_ends`` [s]: the first segment whose end is not before the voxel's removal)
    and the part of each, and per part the surface of what was left of it."""
    mask, removed, reachable = lesion["mask"], lesion["removed_at_s"], lesion["reachable"]
    out: dict[str, Any] = {"affine_mm": lesion["affine"][:3].ravel().tolist(),
                           "voxels": int(mask.sum()), "shape": list(mask.shape),
                           "voxel_ml": float(abs(np.linalg.det(lesion["affine"][:3, :3])) * 1e-3)}
    for name, sel in (("lesion", mask), ("unreachable", mask & ~reachable)):
        corners, tris = _voxel_surface(sel)
        out[name] = {"corners": blob.add(f"{name}_c", corners), "indices": blob.add(f"{name}_i", tris),
                     "voxels": int(sel.sum())}
    cut = mask & np.isfinite(removed)
    ijk = np.argwhere(cut)
    times = removed[cut]
    order = np.argsort(times, kind="stable")
    out["removed"] = {"voxels": blob.add("removed_ijk", ijk[order].astype(np.uint16)),
                      "times": blob.add("removed_t", times[order].astype(np.float32)),
                      "count": int(ijk.shape[0])}
    if "segment" in lesion:  # the job's own record of who cut it
        seg = np.clip(lesion["segment"][cut][order] - 1, 0, len(segment_ends) - 1)
    else:  # an older lesion.npz: by the segments' end times
        seg = np.minimum(np.searchsorted(segment_ends, times[order], side="left"), len(segment_ends) - 1)
    out["removed"]["segment"] = blob.add("removed_seg", seg.astype(np.uint8))
    out["removed"]["per_segment"] = np.bincount(seg, minlength=len(segment_ends)).tolist()
    out["unreachable_voxels"] = int((mask & ~reachable).sum())
    part = lesion.get("component")
    out["parts_left"] = []
    if part is not None:
        out["removed"]["part"] = blob.add("removed_part", part[cut][order].astype(np.uint16))
        left = mask & ~np.isfinite(removed)
        for k in range(1, min(int(part.max(initial=0)), MAX_PART_SURFACES) + 1):
            sel = left & (part == k)
            if not sel.any():
                continue
            corners, tris = _voxel_surface(sel)
            out["parts_left"].append({"part": k, "voxels": int(sel.sum()),
                                      "corners": blob.add(f"left{k}_c", corners),
                                      "indices": blob.add(f"left{k}_i", tris)})
    return out


def _segments(data: ViewerData) -> list[dict[str, Any]]:
    """The run's segments: the runs of ticks through one hole (trajectory.csv's ``hole``
    column; a run without it is one segment through hole 0), each with coverage.json's
    ``holes_used`` entry of its place when the two agree."""
    t = data.columns["t_s"]
    n = t.shape[0]
    hole = data.columns.get("hole", np.zeros(n, dtype=np.int64))
    cut = data.columns.get("cut", np.ones(n, dtype=bool))
    starts = np.flatnonzero(np.r_[True, hole[1:] != hole[:-1]])
    ends = np.r_[starts[1:], n] - 1
    used = (data.coverage or {}).get("holes_used")
    agree = (isinstance(used, list) and len(used) == len(starts)
             and all(isinstance(u, dict) and u.get("hole_index") == int(hole[a])
                     for u, a in zip(used, starts)))
    out = []
    for k, (a, b) in enumerate(zip(starts.tolist(), ends.tolist())):
        seg: dict[str, Any] = {"hole_index": int(hole[a]), "first_tick": a, "last_tick": b,
                               "t_start_s": float(t[a]), "t_end_s": float(t[b]), "ticks": b - a + 1,
                               "transit_ticks": int(np.count_nonzero(~cut[a:b + 1]))}
        if agree and isinstance(used, list):
            u = used[k]
            for key in ("achieved_ml", "tip_error_p95_mm", "rcm_dist_max_mm", "path_length_mm"):
                v = u.get(key)
                if isinstance(v, (int, float)) and math.isfinite(v):
                    seg[key] = float(v)
        out.append(seg)
    return out


def _path_segments(data: ViewerData, segments: list[dict[str, Any]]) -> np.ndarray:
    """The segment of each desired-path point: path.csv's ``hole`` column (a sweep's), its
    runs in order matched to the segments; all 0 when there is none or they disagree."""
    n = data.path.shape[0]
    zero = np.zeros(n, dtype=np.uint8)
    if data.path_source != "path.csv" or data.path_lines is None or len(segments) < 2:
        return zero
    try:
        with open(data.directory / "path.csv", encoding="utf-8") as fh:
            lines = fh.read().splitlines()
    except (OSError, UnicodeDecodeError):
        return zero
    header = next((i for i, x in enumerate(lines) if x.strip() and not x.lstrip().startswith("#")), None)
    if header is None:
        return zero
    names = [c.strip().lower() for c in next(csv.reader([lines[header]]))]
    if names.count("hole") != 1:
        return zero
    col = names.index("hole")
    holes = []
    for ln in data.path_lines:
        cells = next(csv.reader([lines[ln - 1]]))
        holes.append(cells[col].strip() if col < len(cells) else "")
    run = np.cumsum([0] + [int(holes[i] != holes[i - 1]) for i in range(1, n)])
    firsts = [holes[i] for i in range(n) if i == 0 or holes[i] != holes[i - 1]]
    if len(firsts) != len(segments) or any(h != str(sg["hole_index"]) for h, sg in zip(firsts, segments)):
        return zero
    return run.astype(np.uint8)


def _bone_meta(blob: _Blob, data: ViewerData,
               holes_used: list[int]) -> tuple[dict[str, Any] | None, str | None]:
    """With collisions on: the boundary of the free space F of every hole used (hole 0 for
    a run that names none), world vertices [m] and triangles, rebuilt from the recorded
    scenario's lesion and mask as the run's fixture was (a sweep's lesion: its
    ``lesion.npz``). Each hole's F is its bore, channel, lesion and mask; their union is
    drawn: a face of hole i's F is kept unless the bone side of it lies in another hole's F
    (a channel opening into the lesion), or its F side lies in an earlier hole's F (drawn
    already: the lesion's wall once). Returns (meta or None, why not shown or None)."""
    scenario = data.scenario
    if not scenario.settings.collision.enabled:
        return None, None
    from ..planning.freespace import CollisionSettings, FreeSpace
    from ..simulation.freespace_run import free_space_of

    frames = [frame for frame, _ in scenario.holes()]
    try:
        if scenario.settings.collision.lesion is None and data.lesion is not None:
            # A sweep: its lesion is the results' lesion.npz (mask, world mm affine).
            from ..planning.lesion import load_lesion

            lesion = load_lesion(data.directory / "lesion.npz", frame="world", hole=scenario.hole())
            c, opts = scenario.settings.collision, scenario.settings.lesion
            mask = (load_lesion(c.free_space, frame=opts.frame, hole=scenario.hole(), voxel=opts.voxel,
                                to_world=opts.to_world_mm) if c.free_space is not None else None)
        else:
            lesion, mask = free_space_of(scenario)
        settings = CollisionSettings.from_scenario(scenario)
        spaces = [FreeSpace(settings, i, frames[i], lesion, free_space=mask) for i in holes_used]
    except RcmSnakeError as err:  # e.g. the lesion moved since the run: the rest still shows
        return None, f"bone surface not shown: {err}"
    positions: list[np.ndarray] = []
    indices: list[np.ndarray] = []
    notes: list[dict[str, Any]] = []
    faces = offset = 0
    for n, space in enumerate(spaces):
        # Beyond the field's box lies bone too, but faces on the box's walls would hide the rest.
        corners, tris = _voxel_surface(space.free, outside=True)
        a = space.affine_hole
        # A corner sits half a cell before its cell's centre.
        grid = corners.astype(np.float64) - 0.5
        quads = space.hole.to_world(grid @ a[:3, :3].T + a[:3, 3]).reshape(-1, 4, 3)
        if len(spaces) > 1 and quads.shape[0]:
            normal = np.cross(quads[:, 1] - quads[:, 0], quads[:, 2] - quads[:, 0])
            normal /= np.linalg.norm(normal, axis=1)[:, None]
            centre = quads.mean(axis=1)
            step = 0.5 * float(space.cell.min())
            keep = np.ones(quads.shape[0], dtype=bool)
            for m, other in enumerate(spaces):
                if m == n:
                    continue
                keep &= ~other.contains(other.hole.to_hole(centre + step * normal))
                if m < n:
                    keep &= ~other.contains(other.hole.to_hole(centre - step * normal))
            quads = quads[keep]
        k = quads.shape[0]
        faces += 2 * k
        if faces > MAX_BONE_FACES:
            return None, f"bone surface not shown: more than {MAX_BONE_FACES} triangles"
        positions.append(quads.reshape(-1, 3))
        start = offset + np.arange(k, dtype=np.uint32)[:, None] * 4
        indices.append(np.concatenate([start + np.array([0, 1, 2], np.uint32),
                                       start + np.array([0, 2, 3], np.uint32)]))
        offset += 4 * k
        notes.append({"hole_index": int(space.index), "triangles": 2 * k,
                      "channel_depth_mm": None if space.channel_depth is None else space.channel_depth * 1e3,
                      "note": space.channel_message})
    world = np.concatenate(positions) if positions else np.zeros((0, 3))
    tri = np.concatenate(indices) if indices else np.zeros((0, 3), np.uint32)
    first = notes[0] if notes else {"channel_depth_mm": None, "note": None}
    meta = {"positions": blob.add("bone_p", world.astype(np.float32)),
            "indices": blob.add("bone_i", tri.astype(np.uint32)),
            "triangles": int(tri.shape[0]), "cell_mm": float(max(sp.cell.max() for sp in spaces) * 1e3),
            "channel_depth_mm": first["channel_depth_mm"],
            "note": "; ".join(h["note"] for h in notes if h["note"]) or None,
            "holes": notes, "body_in": scenario.settings.collision.body_in}
    return meta, None


def _body_meta(blob: _Blob, body: dict[str, np.ndarray], frames: np.ndarray) -> dict[str, Any]:
    """The logged shaft and body samples of each animation frame's tick, with clearances:
    frame f's samples are ``offsets[f]:offsets[f + 1]`` (shaft, body, then the tip's rim)."""
    where = np.minimum(np.searchsorted(body["tick"], frames), len(body["tick"]) - 1)
    missing = body["tick"][where] != frames
    if missing.any():
        raise DataFileError(f"body.csv: has no samples of tick {int(frames[missing][0])}")
    rows = [np.arange(body["start"][w], body["start"][w + 1]) for w in where.tolist()]
    take = np.concatenate(rows)
    offsets = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.uint32)
    return {"points": blob.add("body_points", body["points"][take].astype(np.float32)),
            "clearance_mm": blob.add("body_clearance", (body["clearance"][take] * 1e3).astype(np.float32)),
            "parts": blob.add("body_parts", body["parts"][take]),
            "offsets": blob.add("body_offsets", offsets),
            "max_samples": int(max(len(r) for r in rows)),
            "min_clearance_mm": float(body["clearance"].min() * 1e3),
            "scale_mm": CLEARANCE_SCALE_MM}


def _summary_numbers(doc: dict[str, Any], limit: int = 12) -> list[list[Any]]:
    """Top-level scalar entries of a JSON object, for the page's info panel."""
    out = []
    for key, value in doc.items():
        if isinstance(value, bool) or value is None:
            continue
        if isinstance(value, (int, float)) and math.isfinite(value):
            out.append([key, value])
        elif isinstance(value, str) and len(value) < 60:
            out.append([key, value])
        if len(out) >= limit:
            break
    return out


def _parts(coverage: dict[str, Any] | None) -> list[dict[str, Any]]:
    """coverage.json's ``components`` (the parts), as the page lists them."""
    out = []
    for p in (coverage or {}).get("components") or []:
        if not isinstance(p, dict):
            continue
        entry: dict[str, Any] = {}
        for key in ("volume_ml", "cuttable_ml", "achieved_ml", "collision_free_cuttable_ml"):
            v = p.get(key)  # collision_free_cuttable_ml: a collision-aware sweep's only
            entry[key] = float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None
        h = p.get("hole_index")
        entry["hole_index"] = h if isinstance(h, int) and not isinstance(h, bool) else None
        entry["reason"] = str(p["reason"])[:400] if p.get("reason") else None
        out.append(entry)
    return out


def _scene(data: ViewerData) -> tuple[bytes, dict[str, Any]]:
    cols = data.columns
    robot = _robot(data)
    n = cols["t_s"].shape[0]
    blob = _Blob()
    frames = _stride(n, MAX_FRAMES)
    q = np.column_stack([cols[f"q{i}_rad"] for i in range(1, 7)] + [cols["cable_mm"] * 1e-3])
    tip_logged = np.column_stack([cols[f"tip_{a}_mm"] for a in "xyz"]) * 1e-3
    dh = np.zeros((frames.shape[0], 7, 12), np.float32)
    sdm = np.zeros((frames.shape[0], SDM_SAMPLES, 3), np.float32)
    model_gap = 0.0
    for f, k in enumerate(frames.tolist()):
        try:
            st = robot.state(q[k], measured=True)
        except InputError as err:
            raise DataFileError(f"{data.directory / 'trajectory.csv'}: line {k + 2}: {err}") from None
        dh[f] = robot.arm.frames(q[k, :6])[:, :3, :].reshape(7, 12)
        tip = tip_logged[k] if np.all(np.isfinite(tip_logged[k])) else st.tip
        model_gap = max(model_gap, float(np.linalg.norm(st.tip - tip)))
        sdm[f] = snake_curve(st.snake_base, st.axis, tip, samples=SDM_SAMPLES)
    blob.add("frame_dh", dh)
    blob.add("frame_sdm", sdm)
    read = np.column_stack([cols["t_s"], cols["cable_mm"], cols["tip_error_mm"], cols["rcm_dist_mm"]])
    blob.add("frame_read", read[frames].astype(np.float32))
    names = sorted(set(data.status))
    code = {s: i for i, s in enumerate(names)}
    blob.add("frame_status", np.array([code[data.status[k]] for k in frames.tolist()], np.uint8)
             if len(names) < 256 else np.zeros(frames.shape[0], np.uint8))
    trace = _stride(n, MAX_TRACE_POINTS)
    ok = np.all(np.isfinite(tip_logged[trace]), axis=1)
    blob.add("trace_t", cols["t_s"][trace][ok].astype(np.float32))
    blob.add("trace_tip", tip_logged[trace][ok].astype(np.float32))
    segments = _segments(data)
    first_ticks = np.array([sg["first_tick"] for sg in segments])
    cut = cols.get("cut", np.ones(n, dtype=bool))
    # Each trace point's and frame's segment and phase (1: cutting, 0: transit, cutter off).
    blob.add("trace_seg", (np.searchsorted(first_ticks, trace[ok], side="right") - 1).astype(np.uint8))
    blob.add("trace_cut", cut[trace][ok].astype(np.uint8))
    blob.add("frame_seg", (np.searchsorted(first_ticks, frames, side="right") - 1).astype(np.uint8))
    blob.add("frame_cut", cut[frames].astype(np.uint8))
    keep = _stride(data.path.shape[0], MAX_TRACE_POINTS)
    path = data.path[keep]
    blob.add("path", path.astype(np.float32))
    blob.add("path_seg", _path_segments(data, segments)[keep])
    links, offsets, mesh_source = _mesh_parts(blob, robot.arm)
    ends = np.array([sg["t_end_s"] for sg in segments])
    lesion = _lesion_meta(blob, data.lesion, ends) if data.lesion is not None else None
    used_holes = list(dict.fromkeys(sg["hole_index"] for sg in segments))
    bone, bone_note = _bone_meta(blob, data, used_holes)
    body = _body_meta(blob, data.body, frames) if data.body is not None else None
    m = data.metrics
    meta = {
        "title": f"rcmsnake viewer: {data.directory.resolve().name}",
        "arm": robot.arm.name,
        "mesh_source": mesh_source,
        "links": links,
        "link_offsets": offsets,
        "dh_a": robot.arm.a.tolist(),
        "dh_d": robot.arm.d.tolist(),
        "tool_length": robot.tool_length,
        "roll": robot.roll,
        "snake_length": SNAKE_LENGTH,
        "sdm_label": SDM_LABEL,
        "model_tip_gap_mm": model_gap * 1e3,
        "holes": [{"rcm": h["rcm"].tolist(), "axis": h["axis"].tolist(), "radius": h["radius"],
                   "name": h["name"]} for h in data.holes],
        "frames": int(frames.shape[0]),
        "ticks": n,
        "duration_s": float(cols["t_s"][-1]),
        "status_names": names if len(names) < 256 else ["(too many kinds)"],
        "path_source": data.path_source,
        "summary": _summary_numbers({k: m[k] for k in (
            "path_kind", "plant", "tip_error_mean_mm", "tip_error_max_mm", "rcm_dist_max_mm",
            "rcm_radius_mm", "infeasible_ticks", "control_rate_hz") if k in m}),
        "coverage": _summary_numbers(data.coverage) if data.coverage is not None else None,
        "segments": segments,
        "phases": "cut" in cols,
        "parts": _parts(data.coverage),
        "lesion": lesion,
        "bone": bone,
        "bone_note": bone_note,
        "body": body,
    }
    return blob.pack(meta), meta


# --------------------------------------------------------------------------- page
def _template(name: str) -> str:
    return resources.files("rcmsnake").joinpath(f"viz/{name}").read_text("utf-8")


def _html(payload: bytes, meta: dict[str, Any], three_version: str, three_license: str) -> str:
    encoded = base64.b64encode(gzip.compress(payload, compresslevel=6, mtime=0)).decode("ascii")
    lines = [encoded[i:i + 16384] for i in range(0, len(encoded), 16384)]
    page = _template("viewer_page.html")
    app = _template("viewer_app.js")
    if "</script" in app.lower():
        raise RcmSnakeError("viewer_app.js must not contain '</script'")
    licence = three_license.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    replacements = {
        "{{TITLE}}": meta["title"].replace("&", "&amp;").replace("<", "&lt;"),
        "{{THREE_VERSION}}": three_version,
        "{{THREE_LICENSE}}": licence,
        "{{MESH_SOURCE}}": str(meta["mesh_source"]).replace("<", "&lt;"),
        "{{CORE_IMPORT}}": CORE_IMPORT,
        "{{THREE_IMPORT}}": THREE_IMPORT,
        "{{APP}}": app,
        "{{PAYLOAD}}": "\n".join(lines),
    }
    for key, value in replacements.items():
        if key not in page:
            raise RcmSnakeError(f"viewer_page.html has no {key}")
        page = page.replace(key, value)
    return page


def require_viewer() -> None:
    """Check, before a run, that the ``[viewer]`` extra is installed (every missing package
    in one message, :func:`rcmsnake.extras.require`). three.js is not checked: a run that
    cannot get it writes its other outputs (:func:`write_viewer_or_explain`)."""
    from ..extras import require
    from .meshes import ur_description

    require("viewer")
    try:
        ur_description()
    except RcmSnakeError as err:
        raise RcmSnakeError(f"{err}, or run with --no-viewer") from None


def write_viewer_or_explain(directory: Path, *, name: str | None = None) -> Path | None:
    """:func:`write_viewer`, except that when three.js can be neither found in the cache nor
    fetched, one line on stderr says how to get the viewer later, and None is returned: the
    run's other outputs stand."""
    try:
        return write_viewer(directory, name=name)
    except AssetError as err:
        print(f"rcmsnake: viewer.html not written: {err}; then build it with "
              f"'rcmsnake view {_final_directory(Path(directory), name)}'", file=sys.stderr)
        return None


def _final_directory(directory: Path, name: str | None) -> str:
    """Where a run's outputs end up, for the user: ``directory`` itself, or the folder
    ``name`` beside it when ``directory`` is a run's temporary ``.NAME.tmp-PID`` folder."""
    final = directory
    if name and directory.name.startswith(f".{name}.tmp-"):
        final = directory.parent / name
    try:
        shown = os.path.relpath(final)
    except ValueError:  # another drive (Windows)
        return str(final)
    return str(final.resolve()) if shown.startswith(os.pardir) else shown


def write_viewer(directory: Path, out: Path | None = None, *, name: str | None = None) -> Path:
    """Build the interactive viewer page of a results directory.

    Args:
        directory: A results directory of ``rcmsnake simulate`` (or ``sweep``).
        out: The HTML file to write (default ``directory/viewer.html``).
        name: The run's name in the page's title (default: the directory's name; a run that
            writes into a temporary directory passes its final one).

    Returns:
        The path of the page written (atomically: a failure leaves no partial file).
    """
    directory = Path(directory)
    target = Path(out) if out is not None else directory / "viewer.html"
    if target.suffix.lower() not in (".html", ".htm"):  # e.g. --out RUN/trajectory.csv replaced the run
        raise InputError(f"{target}: the viewer page must end in .html or .htm")
    data = load_results(directory)
    scene, meta = _scene(data)
    if name is not None:
        meta["title"] = f"rcmsnake viewer: {name}"
    three = three_sources()
    # A second block holds three.js; the page links its modules through blob URLs.
    js = _Blob()
    for name, text in (("core", three.core), ("module", three.module), ("orbit", three.orbit_controls)):
        js.add(name, text.encode("utf-8"))
    html = _html(scene + js.pack({"three": three.version}), meta, three.version, three.license)
    with atomic_file(target, what="viewer") as fh:
        fh.write(html)
    return target


_DTYPES = {"f32": np.float32, "u32": np.uint32, "u16": np.uint16, "i8": np.int8, "u8": np.uint8}
_PAYLOAD_OPEN = '<script type="application/octet-stream" id="payload">'


def read_viewer_data(page: str | Path) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """The data blocks embedded in a viewer page: [(meta, arrays)], scene first, then three.js.

    Arrays come back as numpy arrays of their stored shape (text as ``str``). For tests and
    for anyone who wants the numbers behind a page.
    """
    p = Path(page)
    try:
        html = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise DataFileError(f"{p}: cannot read viewer page: {err}") from None
    start = html.find(_PAYLOAD_OPEN)
    end = html.find("</script>", start)
    if start < 0 or end < 0:
        raise DataFileError(f"{p}: not an rcmsnake viewer page (no payload)")
    try:
        raw = gzip.decompress(base64.b64decode("".join(html[start + len(_PAYLOAD_OPEN):end].split())))
    except (ValueError, OSError, EOFError) as err:
        raise DataFileError(f"{p}: corrupt viewer payload ({err})") from None
    blocks = []
    at = 0
    while at < len(raw):
        if raw[at:at + 4] != b"RCMV":
            raise DataFileError(f"{p}: corrupt viewer payload at byte {at}")
        hlen = int.from_bytes(raw[at + 4:at + 8], "little")
        head = json.loads(raw[at + 8:at + 8 + hlen])
        base = at + 8 + hlen
        arrays: dict[str, Any] = {}
        for name, a in head["arrays"].items():
            chunk = raw[base + a["offset"]:base + a["offset"] + a["bytes"]]
            if a["dtype"] == "utf8":
                arrays[name] = chunk.decode("utf-8")
            else:
                arrays[name] = np.frombuffer(chunk, dtype=np.dtype(_DTYPES[a["dtype"]]).newbyteorder("<")
                                             ).reshape(a["shape"])
        blocks.append((head["meta"], arrays))
        at = base + head["size"]
    return blocks
