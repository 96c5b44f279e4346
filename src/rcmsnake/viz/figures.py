"""The simulation figures (paper Fig. 7 and 8, plus tip-error and RCM-distance traces).

This module's one job is drawing. matplotlib is an optional dependency
(``pip install 'rcmsnake[plot]'``), imported inside each function; figures are built on
matplotlib's object API with the Agg canvas, so no pyplot state or GUI backend is touched.
Every figure has a builder that validates its data and returns the matplotlib ``Figure``
(``tracking_figure``, ``configurations_figure``, ``tip_error_figure``: inspect or restyle it,
save it yourself) and a ``plot_*`` function that builds it and saves it atomically
(temporary file in the target directory, then ``os.replace``): a failure leaves no partial
PNG, and an existing file is either fully replaced or untouched.

Inputs: a ``trajectory`` is a mapping of equal-length 1-D arrays named like the simulation
CSV columns (``t_s``, ``tip_x_mm`` ..., ``tip_error_mm``, ``rcm_dist_mm``, optional
``status``), world frame, mm. Geometry passed to :func:`plot_configurations` is in metres
(SI, like the rest of the API); every axis is labelled in mm.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataFileError, InputError, RcmSnakeError
from ..fileio import atomic_file
from ..planning.paths import HoleFrame
from ..validation import as_vector, finite_scalar

__all__ = ["configurations_figure", "plot_configurations", "plot_tip_error", "plot_tracking",
           "snake_curve", "tip_error_figure", "tracking_figure"]

_DPI = 130
_DESIRED = dict(color="tab:blue", lw=3.5, alpha=0.45, solid_capstyle="round")
_ACHIEVED = dict(color="tab:red", lw=1.0, ls=(0, (4, 2)))
_MAX_MARK = dict(marker="o", ms=16, mfc="none", mec="black", mew=1.8, ls="none")


# --------------------------------------------------------------------------- plumbing
def matplotlib_figure() -> tuple[Any, Any]:
    """(Figure class, FigureCanvasAgg class), with the 3-D projection registered; an
    RcmSnakeError naming the missing extra when matplotlib is not installed."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from mpl_toolkits import mplot3d  # noqa: F401  (registers projection="3d")
    except ImportError as err:
        raise RcmSnakeError(
            f"plotting needs matplotlib ({err}); install it with: pip install 'rcmsnake[plot]', "
            "or leave the figures out (simulate --no-plots)"
        ) from err
    return Figure, FigureCanvasAgg


def _new_figure(figsize: tuple[float, float]) -> Any:
    Figure, Canvas = matplotlib_figure()
    fig = Figure(figsize=figsize, dpi=_DPI, layout="constrained")
    Canvas(fig)
    return fig


def _out_path(out_png: str | os.PathLike[str]) -> Path:
    p = Path(out_png)
    if p.suffix.lower() != ".png":
        raise InputError(f"output file must end in .png, got {str(p)!r}")
    if not p.parent.is_dir():
        raise DataFileError(f"{p}: cannot write figure: directory {str(p.parent)!r} does not exist")
    return p


def _save(fig: Any, out: Path) -> Path:
    """Render ``fig`` to ``out`` through a temporary file + os.replace."""
    with atomic_file(out, what="figure", binary=True) as fh:
        fig.savefig(fh, format="png", dpi=_DPI)
    return out


def _column(traj: Mapping[str, Any], key: str, n: int | None = None) -> np.ndarray:
    try:
        raw = traj[key]
    except (KeyError, IndexError, ValueError, TypeError):
        raise InputError(f"trajectory has no column {key!r} (expected a mapping of column "
                         "name -> array)") from None
    try:
        arr = np.asarray(raw, dtype=float)
    except (TypeError, ValueError) as err:
        raise InputError(f"trajectory column {key!r} must be numeric: {err}") from None
    if arr.ndim != 1 or arr.shape[0] == 0:
        raise InputError(f"trajectory column {key!r} must be a non-empty 1-D array, "
                         f"got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise InputError(f"trajectory column {key!r} has {arr.shape[0]} values, 't_s' has {n}")
    return arr


def _has(traj: Mapping[str, Any], key: str) -> bool:
    try:
        return key in traj
    except TypeError:
        return False


def _xyz(traj: Mapping[str, Any], prefix: str, n: int) -> np.ndarray:
    return np.column_stack([_column(traj, f"{prefix}_{a}_mm", n) for a in "xyz"])


def _times(traj: Mapping[str, Any]) -> np.ndarray:
    if not hasattr(traj, "__getitem__"):  # a mapping, an npz file or a record array
        raise InputError("trajectory must be a mapping of column name -> array, "
                         f"got {type(traj).__name__}")
    t = _column(traj, "t_s")
    if not np.all(np.isfinite(t)):
        raise InputError("trajectory column 't_s' must be finite")
    return t


def _tip_error(traj: Mapping[str, Any], tip: np.ndarray, n: int) -> np.ndarray:
    if _has(traj, "tip_error_mm"):
        return _column(traj, "tip_error_mm", n)
    if all(_has(traj, f"target_{a}_mm") for a in "xyz"):
        return np.linalg.norm(tip - _xyz(traj, "target", n), axis=1)
    raise InputError("trajectory needs 'tip_error_mm' or the target_x/y/z_mm columns")


def _statuses(traj: Mapping[str, Any], n: int) -> np.ndarray | None:
    if not _has(traj, "status"):
        return None
    status = np.asarray([str(s) for s in np.asarray(traj["status"]).tolist()], dtype=object)
    if status.shape != (n,):
        raise InputError(f"trajectory column 'status' has shape {status.shape}, "
                         f"'t_s' has {n} values")
    return status


def _finite_any(values: np.ndarray, name: str) -> None:
    if not np.any(np.isfinite(values)):
        raise InputError(f"{name} has no finite value to plot")


def _path3(points: object, name: str, min_points: int = 1) -> np.ndarray:
    try:
        arr = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as err:
        raise InputError(f"{name} must be a numeric (N, 3) array: {err}") from None
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < min_points:
        raise InputError(f"{name} must have shape (N, 3) with N >= {min_points}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite")
    return arr


def _equal_3d(ax: Any, points: np.ndarray, pad: float = 0.08) -> None:
    """Cube limits around ``points`` and a cubic box: equal scale on x, y and z."""
    lo, hi = np.nanmin(points, axis=0), np.nanmax(points, axis=0)
    centre = 0.5 * (lo + hi)
    half = 0.5 * float(np.max(hi - lo)) * (1.0 + pad) or 1.0
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0))


def _label_3d(ax: Any) -> None:
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")


def _markevery(n: int, target: int = 60) -> int:
    return max(1, n // target)


# --------------------------------------------------------------------------- Fig. 7
_TRACKING_TITLE = "SDM tip tracking: desired path and achieved tip positions"


def plot_tracking(trajectory: Mapping[str, Any], path_mm: object,
                  out_png: str | os.PathLike[str], *, rcm_mm: object = None,
                  title: str = _TRACKING_TITLE) -> Path:
    """Paper Fig. 7 (:func:`tracking_figure`) saved to ``out_png``; returns the path written."""
    out = _out_path(out_png)
    return _save(tracking_figure(trajectory, path_mm, rcm_mm=rcm_mm, title=title), out)


def tracking_figure(trajectory: Mapping[str, Any], path_mm: object, *, rcm_mm: object = None,
                    title: str = _TRACKING_TITLE) -> Any:
    """Paper Fig. 7: 3-D, X-Z and Y-Z views of the desired path and the achieved tip positions.

    The tick of largest tip error is circled and annotated. The achieved tip is a thin
    dashed line over the thick, translucent desired path, so a sub-0.1 mm deviation stays
    visible; when the largest error is below 2 % of the path's extent, an inset in the X-Z
    view magnifies the neighbourhood of the worst tick.

    Args:
        trajectory: Columns ``t_s``, ``tip_x_mm``, ``tip_y_mm``, ``tip_z_mm`` and
            ``tip_error_mm`` (or ``target_x_mm``... to compute it), world frame, mm.
        path_mm: The desired path (N, 3) in the world [mm].
        rcm_mm: RCM point (3,) [mm], drawn in the 3-D view if given.
        title: Figure title.

    Returns:
        The matplotlib Figure (Agg canvas): axes 0 the 3-D view, 1 X-Z, 2 Y-Z (and the
        zoom inset, when drawn).
    """
    t = _times(trajectory)
    n = t.shape[0]
    tip = _xyz(trajectory, "tip", n)
    err = _tip_error(trajectory, tip, n)
    target = _xyz(trajectory, "target", n) if all(
        _has(trajectory, f"target_{a}_mm") for a in "xyz") else None
    path = _path3(path_mm, "path_mm", min_points=2)
    rcm = None if rcm_mm is None else as_vector(rcm_mm, 3, "rcm_mm")
    ok = np.all(np.isfinite(tip), axis=1) & np.isfinite(err)
    if not np.any(ok):
        raise InputError("trajectory has no tick with a finite tip position and error")
    imax = int(np.flatnonzero(ok)[np.argmax(err[ok])])
    e_max, e_mean, e_std = float(err[imax]), float(np.mean(err[ok])), float(np.std(err[ok]))
    p_max = tip[imax]
    target_at_max = None
    if target is not None and np.all(np.isfinite(target[imax])):
        target_at_max = target[imax]

    fig = _new_figure((7.5, 15.0))
    grid = fig.add_gridspec(3, 1, height_ratios=(1.35, 1.0, 1.0))
    fig.suptitle(title, fontsize=12, fontweight="bold")
    stats = (f"tip error over {int(ok.sum())} ticks: mean {e_mean:.3g} ± {e_std:.2g} mm, "
             f"max {e_max:.3g} mm at t = {t[imax]:.2f} s")
    every = _markevery(n)

    ax3 = fig.add_subplot(grid[0], projection="3d")
    ax3.plot(*path.T, label="desired path", **_DESIRED)
    ax3.plot(*tip[ok].T, label="achieved tip", marker=".", ms=3, markevery=every, **_ACHIEVED)
    ax3.plot(*p_max[:, None], **_MAX_MARK, label=f"max deviation {e_max:.3g} mm")
    ax3.text(*p_max, f"  {e_max:.3g} mm", fontsize=9)
    ax3.plot(*path[0][:, None], marker="^", color="tab:green", ls="none", ms=7, label="path start")
    cloud = [path, tip[ok]]
    if rcm is not None:
        ax3.plot(*rcm[:, None], marker="*", color="black", ms=12, ls="none",
                 label="RCM (screw hole)")
        cloud.append(rcm[None])
    _equal_3d(ax3, np.vstack(cloud))
    _label_3d(ax3)
    ax3.set_title(f"3-D view\n{stats}", fontsize=9)
    ax3.legend(loc="upper left", fontsize=8)

    extent = float(np.max(np.ptp(np.vstack([path, tip[ok]]), axis=0))) or 1.0
    for k, (i, j, name) in enumerate(((0, 2, "X-Z"), (1, 2, "Y-Z"))):
        ax = fig.add_subplot(grid[k + 1])
        axis_names = "xyz"
        ax.plot(path[:, i], path[:, j], label="desired path", **_DESIRED)
        ax.plot(tip[ok, i], tip[ok, j], label="achieved tip", marker=".", ms=3, markevery=every,
                **_ACHIEVED)
        ax.plot(p_max[i], p_max[j], **_MAX_MARK, label=f"max deviation {e_max:.3g} mm")
        if target_at_max is not None:
            ax.plot(target_at_max[i], target_at_max[j], marker="+", color="black", ms=9, ls="none",
                    label="target at that tick")
        # Point the label towards the middle of the panel so it stays inside.
        mid = 0.5 * (np.min(path[:, [i, j]], axis=0) + np.max(path[:, [i, j]], axis=0))
        off = np.where(p_max[[i, j]] > mid, -1.0, 1.0) * (40.0, 34.0)
        ax.annotate(f"max {e_max:.3g} mm\nt = {t[imax]:.2f} s", (p_max[i], p_max[j]),
                    xytext=tuple(off), textcoords="offset points", fontsize=9,
                    ha="right" if off[0] < 0 else "left", va="center",
                    arrowprops=dict(arrowstyle="->", lw=0.8),
                    bbox=dict(boxstyle="round", fc="white", ec="0.6", alpha=0.9))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(f"{axis_names[i]} [mm]")
        ax.set_ylabel(f"{axis_names[j]} [mm]")
        ax.set_title(f"{name} view")
        ax.grid(True, lw=0.4, alpha=0.6)
        ax.legend(loc="upper left", fontsize=8)
        if k == 0 and e_max < 0.02 * extent:
            _zoom_inset(ax, path[:, [i, j]], tip[ok][:, [i, j]], p_max[[i, j]], e_max,
                        None if target_at_max is None else target_at_max[[i, j]])
    return fig


def _zoom_inset(ax: Any, path2: np.ndarray, tip2: np.ndarray, centre: np.ndarray, e_max: float,
                target2: np.ndarray | None) -> None:
    """Magnify the neighbourhood of the worst tick, where the lines overlap at full scale."""
    half = max(6.0 * e_max, 1e-3)
    ax.margins(0.05, 0.45)
    ins = ax.inset_axes((0.64, 0.56, 0.34, 0.42))
    ins.plot(path2[:, 0], path2[:, 1], color="tab:blue", lw=1.2, alpha=0.8)
    ins.plot(tip2[:, 0], tip2[:, 1], color="tab:red", lw=1.0, ls=(0, (4, 2)), marker=".", ms=3)
    ins.plot(*centre, **{**_MAX_MARK, "ms": 9})
    if target2 is not None:
        ins.plot(*np.column_stack([centre, target2]), color="black", lw=0.8)
        ins.plot(*target2, marker="+", color="black", ms=9)
    ins.set_xlim(centre[0] - half, centre[0] + half)
    ins.set_ylim(centre[1] - half, centre[1] + half)
    ins.set_aspect("equal")
    factor = max(1, round(float(np.ptp(path2[:, 0])) / (2 * half)))
    ins.set_title(f"zoom ×{factor} at max error", fontsize=7)
    ins.tick_params(labelsize=6)
    ax.indicate_inset_zoom(ins, edgecolor="0.3")


# --------------------------------------------------------------------------- Fig. 8
def snake_curve(base: np.ndarray, axis: np.ndarray, tip: np.ndarray,
                samples: int = 30) -> np.ndarray:
    """A plausible SDM body from ``base`` to ``tip``, tangent to the shaft ``axis`` at the base.

    The SDM model gives only the tip; the body is drawn as the circular arc that leaves the
    base along the shaft and passes through the tip (a straight segment when the tip is on
    the axis). For the constant-curvature model this is the exact shape; for the fitted
    model it is the constant-curvature shape with the same tip. Returns (samples, 3).
    """
    base = np.asarray(base, dtype=float)
    axis = np.asarray(axis, dtype=float)
    d = np.asarray(tip, dtype=float) - base
    u = np.linspace(0.0, 1.0, samples)[:, None]
    along = float(d @ axis)
    perp = d - along * axis
    side = float(np.linalg.norm(perp))
    chord = float(np.linalg.norm(d))
    if side <= 1e-9 * max(chord, 1e-12):
        return base + u * d
    phi = math.atan2(side, along)  # angle between the shaft and the chord
    theta = 2.0 * phi  # bending angle of the arc
    radius = chord / (2.0 * math.sin(phi))
    n = perp / side
    return base + radius * (1.0 - np.cos(theta * u)) * n + radius * np.sin(theta * u) * axis


def _view(axis: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> tuple[float, float]:
    """(elev, azim) looking at the hole from outside the body, 55 degrees off its axis and
    diagonally between the hole's x and y, so no lateral direction is seen edge-on."""
    side = (e1 + e2) / math.sqrt(2.0)
    eye = -math.cos(math.radians(55.0)) * axis + math.sin(math.radians(55.0)) * side
    eye = eye / float(np.linalg.norm(eye))
    return math.degrees(math.asin(max(-1.0, min(1.0, float(eye[2]))))), math.degrees(
        math.atan2(float(eye[1]), float(eye[0])))


_CONFIGURATIONS_TITLE = "Coupled UR5 + SDM configurations along the path"


def plot_configurations(robot: Any, qs: object, out_png: str | os.PathLike[str], *, rcm: object,
                        hole_axis: object, radius: float, path_m: object = None,
                        title: str = _CONFIGURATIONS_TITLE) -> Path:
    """Paper Fig. 8 (:func:`configurations_figure`) saved to ``out_png``; returns the path."""
    out = _out_path(out_png)
    return _save(configurations_figure(robot, qs, rcm=rcm, hole_axis=hole_axis, radius=radius,
                                       path_m=path_m, title=title), out)


def configurations_figure(robot: Any, qs: object, *, rcm: object, hole_axis: object,
                          radius: float, path_m: object = None,
                          title: str = _CONFIGURATIONS_TITLE) -> Any:
    """Paper Fig. 8: arm, actuation unit and SDM at several configurations, and a zoom on the RCM.

    Left: the whole arm (D-H frame origins joined by thick lines, base at the origin), the
    actuation unit (flange -> snake base) and the SDM body for each configuration in its own
    colour, with the RCM point, the screw-hole axis and the path. Right: the RCM region,
    showing the actuation unit crossing the hole (circle of ``radius`` normal to the hole
    axis) and the snake shapes.

    Args:
        robot: A :class:`rcmsnake.robot.CoupledRobot`.
        qs: Configurations (K, 7) ([rad] x6, cable [m]), K >= 1.
        rcm: The RCM point (3,) in the world [m].
        hole_axis: Direction (3,) of the screw-hole axis, into the body.
        radius: Radius of the screw hole / RCM cylinder [m].
        path_m: Optional path (N, 3) in the world [m].
        title: Figure title.

    Returns:
        The matplotlib Figure (Agg canvas): axes 0 the whole robot, 1 the RCM region.
    """
    q_arr = _path3_like(qs)
    rcm_v = as_vector(rcm, 3, "rcm")
    axis_v = as_vector(hole_axis, 3, "hole_axis")
    norm = float(np.linalg.norm(axis_v))
    if norm < 1e-12:
        raise InputError("hole_axis must be a non-zero vector")
    axis_v = axis_v / norm
    radius = finite_scalar(radius, "radius", lo=0.0, lo_open=True, unit="m")
    path = None if path_m is None else _path3(path_m, "path_m", min_points=1) * 1e3
    try:
        states = [robot.state(q) for q in q_arr]
        frames = [robot.arm.frames(q[:6]) for q in q_arr]
    except AttributeError as err:
        raise InputError(f"robot must be a CoupledRobot (state(), arm.frames()): {err}") from None

    mm = 1e3
    rcm_mm = rcm_v * mm
    hole = HoleFrame(rcm_v, axis_v)
    e1, e2 = hole.rotation[:, 0], hole.rotation[:, 1]
    phi = np.linspace(0.0, 2.0 * math.pi, 97)[:, None]
    circle = rcm_mm + radius * mm * (np.cos(phi) * e1 + np.sin(phi) * e2)
    bodies = [snake_curve(s.snake_base, s.axis, s.tip) * mm for s in states]
    k = len(states)
    cmap = _colours(k)

    fig = _new_figure((15.0, 7.6))
    fig.suptitle(title, fontsize=12, fontweight="bold")
    elev, azim = _view(axis_v, e1, e2)

    # Left: the whole robot.
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    cloud = [np.zeros((1, 3)), rcm_mm[None]]
    for idx, (st, fr, body) in enumerate(zip(states, frames, bodies)):
        c = cmap[idx]
        joints = fr[:, :3, 3] * mm
        label = f"config {idx + 1}: cable {st.q[6] * mm:.2f} mm"
        ax.plot(*joints.T, color=c, lw=4.0, alpha=0.75, marker="o", ms=4, label=label)
        unit = np.vstack([st.axis_point, st.snake_base]) * mm
        ax.plot(*unit.T, color=c, lw=7.0, alpha=0.3, solid_capstyle="butt")
        ax.plot(*unit.T, color=c, lw=1.0)
        ax.plot(*body.T, color=c, lw=2.0)
        ax.plot(*(st.tip * mm)[:, None], color=c, marker="o", ms=4, ls="none")
        cloud += [joints, unit, body]
    ax.plot(0.0, 0.0, 0.0, marker="s", color="black", ms=8, ls="none", label="arm base")
    _hole_decor(ax, rcm_mm, axis_v, circle, 80.0, path)
    _equal_3d(ax, np.vstack(cloud))
    _label_3d(ax)
    ax.set_proj_type("ortho")
    # Look across the base -> RCM direction, so the arm is seen from its side.
    ax.view_init(elev=18.0, azim=math.degrees(math.atan2(rcm_v[1], rcm_v[0])) - 70.0)
    ax.set_title(f"whole arm: links (opaque), {robot.tool_length * mm:g} mm actuation unit "
                 "(translucent), SDM", fontsize=10)
    ax.legend(loc="upper left", fontsize=7)

    # Right: the RCM region.
    az = fig.add_subplot(1, 2, 2, projection="3d")
    zoom = [rcm_mm[None], circle]
    for idx, (st, body) in enumerate(zip(states, bodies)):
        c = cmap[idx]
        s_closest = float((rcm_v - st.axis_point) @ st.axis)
        s0 = max(0.0, s_closest - 0.03)
        unit = np.vstack([st.axis_point + s0 * st.axis, st.snake_base]) * mm
        dist = float(np.linalg.norm(st.axis_point + s_closest * st.axis - rcm_v)) * mm
        az.plot(*unit.T, color=c, lw=5.0, alpha=0.45, solid_capstyle="butt",
                label=f"config {idx + 1}: shaft {dist:.2f} mm from RCM")
        az.plot(*body.T, color=c, lw=2.5)
        az.plot(*(st.tip * mm)[:, None], color=c, marker="o", ms=5, ls="none")
        az.plot(*(st.snake_base * mm)[:, None], color=c, marker="|", ms=9, ls="none")
        zoom += [unit, body]
    _hole_decor(az, rcm_mm, axis_v, circle, 30.0, path, legend=True)
    if path is not None:
        zoom.append(path)
    _equal_3d(az, np.vstack(zoom), pad=0.05)
    _label_3d(az)
    az.set_proj_type("ortho")
    az.view_init(elev=elev, azim=azim)
    az.set_title(f"RCM region: actuation unit through the hole (ε = {radius * mm:g} mm), "
                 "SDM shapes",
                 fontsize=10)
    az.legend(loc="upper left", fontsize=7)
    return fig


def _path3_like(qs: object) -> np.ndarray:
    try:
        arr = np.asarray(qs, dtype=float)
    except (TypeError, ValueError) as err:
        raise InputError(f"qs must be a numeric (K, 7) array: {err}") from None
    if arr.ndim == 1 and arr.shape == (7,):
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 7 or arr.shape[0] < 1:
        raise InputError(f"qs must have shape (K, 7) with K >= 1, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError("qs must be finite")
    return arr


def _colours(k: int) -> list[Any]:
    from matplotlib import colormaps

    if k <= 10:
        return [colormaps["tab10"](i) for i in range(k)]
    return [colormaps["viridis"](x) for x in np.linspace(0.0, 0.9, k)]


def _hole_decor(ax: Any, rcm_mm: np.ndarray, axis: np.ndarray, circle: np.ndarray, half: float,
                path: np.ndarray | None, legend: bool = False) -> None:
    """RCM point, screw-hole circle, hole axis (``half`` mm each side) and the path."""
    line = rcm_mm + np.outer([-half, half], axis)
    ax.plot(*line.T, color="black", lw=1.0, ls="-.", label="screw-hole axis" if legend else None)
    ax.plot(*circle.T, color="black", lw=1.5, label="screw hole (ε circle)" if legend else None)
    ax.plot(*rcm_mm[:, None], marker="*", color="red", ms=12, ls="none", label="RCM")
    if path is not None:
        ax.plot(*path.T, color="0.25", lw=1.0, label="path")


# --------------------------------------------------------------------------- traces
_TIP_ERROR_TITLE = "Tip error and RCM distance over time"


def plot_tip_error(trajectory: Mapping[str, Any], out_png: str | os.PathLike[str], *,
                   rcm_radius_mm: float | None = None, title: str = _TIP_ERROR_TITLE) -> Path:
    """The tip-error figure (:func:`tip_error_figure`) saved to ``out_png``; returns the path."""
    out = _out_path(out_png)
    return _save(tip_error_figure(trajectory, rcm_radius_mm=rcm_radius_mm, title=title), out)


def tip_error_figure(trajectory: Mapping[str, Any], *, rcm_radius_mm: float | None = None,
                     title: str = _TIP_ERROR_TITLE) -> Any:
    """Tip error [mm] over time, and the exact RCM distance [mm] with the ε line below it.

    Ticks whose ``status`` is not ``"ok"`` (e.g. ``infeasible``) are marked on both panels,
    one marker style per status.

    Args:
        trajectory: Columns ``t_s``, ``tip_error_mm`` (or the tip and target columns) and
            ``rcm_dist_mm``; optional ``status``.
        rcm_radius_mm: The RCM radius ε [mm], drawn as a limit line if given.
        title: Figure title.

    Returns:
        The matplotlib Figure (Agg canvas): axes 0 the tip error, 1 the RCM distance.
    """
    t = _times(trajectory)
    n = t.shape[0]
    if _has(trajectory, "tip_error_mm"):
        err = _column(trajectory, "tip_error_mm", n)
    else:
        err = _tip_error(trajectory, _xyz(trajectory, "tip", n), n)
    dist = _column(trajectory, "rcm_dist_mm", n)
    _finite_any(err, "tip_error_mm")
    _finite_any(dist, "rcm_dist_mm")
    eps = None if rcm_radius_mm is None else finite_scalar(
        rcm_radius_mm, "rcm_radius_mm", lo=0.0, lo_open=True, unit="mm")
    status = _statuses(trajectory, n)

    fig = _new_figure((12.0, 7.0))
    fig.suptitle(title, fontsize=12, fontweight="bold")
    ax_e, ax_r = fig.subplots(2, 1, sharex=True)

    e_ok = np.isfinite(err)
    ax_e.plot(t, err, color="tab:red", lw=1.0, label="tip error")
    e_mean, e_max = float(np.mean(err[e_ok])), float(np.max(err[e_ok]))
    ax_e.axhline(e_mean, color="0.3", lw=0.8, ls="--", label=f"mean {e_mean:.3g} mm")
    i_max = int(np.flatnonzero(e_ok)[np.argmax(err[e_ok])])
    ax_e.plot(t[i_max], e_max, **{**_MAX_MARK, "ms": 10}, label=f"max {e_max:.3g} mm")
    ax_e.set_ylabel("tip error [mm]")
    ax_e.set_ylim(bottom=0.0, top=max(e_max * 1.15, 1e-6))
    ax_e.set_title("distance from the SDM tip to the target")

    d_ok = np.isfinite(dist)
    d_max = float(np.max(dist[d_ok]))
    ax_r.plot(t, dist, color="tab:blue", lw=1.0, label=f"shaft-RCM distance (max {d_max:.3g} mm)")
    top = d_max * 1.15
    if eps is not None:
        ax_r.axhline(eps, color="tab:red", lw=1.5, ls="--", label=f"ε = {eps:g} mm (limit)")
        top = max(top, eps * 1.15)
        over = d_ok & (dist > eps)
        if np.any(over):
            ax_r.plot(t[over], dist[over], ls="none", marker="x", color="tab:red", ms=5,
                      label=f"above ε ({int(over.sum())} ticks)")
    ax_r.set_ylim(bottom=0.0, top=max(top, 1e-6))
    ax_r.set_ylabel("RCM distance [mm]")
    ax_r.set_xlabel("time [s]")
    ax_r.set_title("exact distance from the RCM point to the shaft axis")

    if status is not None:
        _mark_status(ax_e, ax_r, t, err, dist, status)
    for ax in (ax_e, ax_r):
        ax.grid(True, lw=0.4, alpha=0.6)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
    return fig


_STATUS_STYLE: Sequence[tuple[str, str]] = (("v", "tab:purple"), ("s", "tab:orange"),
                                           ("D", "tab:brown"), ("P", "tab:pink"), ("X", "black"))


def _mark_status(ax_e: Any, ax_r: Any, t: np.ndarray, err: np.ndarray, dist: np.ndarray,
                 status: np.ndarray) -> None:
    """Mark the non-ok ticks on both panels, one style per status value."""
    kinds = sorted({s for s in status.tolist() if s != "ok"})
    for k, kind in enumerate(kinds):
        sel = status == kind
        marker, colour = _STATUS_STYLE[k % len(_STATUS_STYLE)]
        label = f"{kind} ({int(sel.sum())} ticks)"
        every = _markevery(int(sel.sum()), 400)
        ax_e.plot(t[sel], err[sel], ls="none", marker=marker, color=colour, ms=4, alpha=0.8,
                  markevery=every, label=label)
        ax_r.plot(t[sel], dist[sel], ls="none", marker=marker, color=colour, ms=4, alpha=0.8,
                  markevery=every, label=label)
