"""The figures of ``rcmsnake reach``: lesion slices per hole and a bar chart against the rigid tool.

This module's one job is drawing a :class:`~rcmsnake.planning.reach.ReachReport`; the
plumbing (lazy matplotlib, Agg canvas, atomic PNG writes) is that of :mod:`.figures`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .figures import _new_figure, _out_path, _save

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

    from ..planning.reach import HoleReach, ReachReport

__all__ = ["CAUSE_COLOURS", "PUBLISHED", "plot_reach_bars", "plot_reach_slices", "reach_slices_figure"]

PUBLISHED = (
    # (label, continuum / SDM [%], rigid [%], what was measured)
    ("Murphy 2014", 98.8, 50.0, "volumetric coverage of a complex lesion (simulation)"),
    ("Sefati 2021", 91.0, 54.0, "workspace behind the cup (cadaver)"),
)
_CLASS_COLOURS = ("white", "#d7301f", "#fdae61", "#1a9641")  # outside, unreachable, cutter, tip
# With collisions on, a voxel's class is its cause (planning/collision_reach.CAUSES) or reached.
CAUSE_COLOURS = {
    "outside": "white",
    "out_of_workspace": "#d7301f",  # red: no configuration's tip gets there (tip-only model)
    "blocked_by_cup": "#7b3294",  # purple: only with a tilt the screw hole's bore forbids
    "blocked_by_bone": "#8c6d31",  # bone brown: every configuration puts shaft or body in bone
    "reached": "#1a9641",  # green: within the cutter radius of a collision-free tip
}
_CAUSE_LABELS = {
    "reached": "reached, shaft and body in free space",
    "out_of_workspace": "out of the workspace",
    "blocked_by_cup": "blocked by the cup (bore tilt)",
    "blocked_by_bone": "blocked by bone",
}
_MAX_ROWS = 6


def plot_reach_slices(report: ReachReport, out_png: str | os.PathLike[str], *, slices: int = 4) -> Path:
    """Save :func:`reach_slices_figure` as a PNG (atomically)."""
    out = _out_path(out_png)
    return _save(reach_slices_figure(report, slices=slices), out)


def reach_slices_figure(report: ReachReport, *, slices: int = 4) -> Figure:
    """Lesion slices (one row per hole, best first; ``slices`` columns along the grid's third
    axis, hole 0's depth for a mesh) coloured by what the hole reaches: the tip centre
    (green), the cutter only (orange), nothing (red); the rigid tool's reach outlined.

    With collision-aware reach in the report (``report.collision``), the colours are those
    of :data:`CAUSE_COLOURS`: reached with shaft and body in free space, else why not (out
    of the workspace, blocked by the cup, blocked by bone), and the line outlines the rigid
    tool's collision-free reach."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    lesion = report.lesion
    idx = lesion.indices
    ks = np.unique(np.quantile(idx[:, 2], np.linspace(0.15, 0.85, slices)).round().astype(int))
    holes = [report.holes[i] for i in _row_order(report)[:_MAX_ROWS]]
    edges = np.linalg.norm(lesion.affine[:3, :3], axis=0) * 1e3
    i_lo, i_hi = idx[:, 0].min(), idx[:, 0].max()
    j_lo, j_hi = idx[:, 1].min(), idx[:, 1].max()
    aligned = _aligned_with_hole0(report)
    if aligned:  # axes in hole 0's frame
        corner = lesion.index_to_world(np.array([[i_lo, j_lo, 0]]))
        x0, y0 = report.holes[0].hole.to_hole(corner)[0, :2] * 1e3
        names = ("hole 0 x [mm]", "hole 0 y [mm]")
    else:
        x0, y0 = 0.0, 0.0
        names = ("grid axis i [mm]", "grid axis j [mm]")
    extent = (x0 - 0.5 * edges[0], x0 + (i_hi - i_lo + 0.5) * edges[0],
              y0 - 0.5 * edges[1], y0 + (j_hi - j_lo + 0.5) * edges[1])
    fig = _new_figure((2.6 * len(ks) + 1.0, 2.5 * len(holes) + 0.9))
    rule = "; shaft and body in free space" if report.collision is not None else ""
    fig.suptitle(f"What each hole reaches of the lesion ({lesion.volume * 1e6:.2f} mL, "
                 f"cutter radius {report.cutter_radius * 1e3:g} mm{rule})", fontsize=11, fontweight="bold")
    axes = np.atleast_2d(fig.subplots(len(holes), len(ks), squeeze=False))
    colours = list(CAUSE_COLOURS.values()) if report.collision is not None else list(_CLASS_COLOURS)
    cmap = ListedColormap(colours)
    shape = lesion.shape
    for row, h in enumerate(holes):
        labels, rigid_mask = _voxel_classes(report, h)
        cls = np.zeros(shape, dtype=np.int8)
        cls[tuple(idx.T)] = labels
        rigid = np.zeros(shape, dtype=bool)
        rigid[tuple(idx.T)] = rigid_mask
        for col, k in enumerate(ks):
            ax = axes[row, col]
            ax.set_label(f"hole {h.index} slice {k}")  # names the slice for checks from outside
            sl = cls[i_lo:i_hi + 1, j_lo:j_hi + 1, k].T
            ax.imshow(sl, origin="lower", cmap=cmap, vmin=0, vmax=len(colours) - 1, extent=extent,
                      interpolation="nearest")
            rg = np.pad(rigid[i_lo:i_hi + 1, j_lo:j_hi + 1, k].T, 1)  # padded: the line closes
            if rg.any():
                xs = x0 + (np.arange(rg.shape[1]) - 1) * edges[0]
                ys = y0 + (np.arange(rg.shape[0]) - 1) * edges[1]
                ax.contour(xs, ys, rg.astype(float), levels=[0.5], colors="black", linewidths=1.0)
            depth = _slice_depth(report, k)
            ax.set_title(f"hole {h.index}{_hole_note(report, h)}, {depth}", fontsize=8)
            ax.tick_params(labelsize=7)
            if col == 0:
                ax.set_ylabel(_row_label(report, h) + f"\n{names[1]}", fontsize=8)
            if row == len(holes) - 1:
                ax.set_xlabel(names[0], fontsize=8)
    if report.collision is not None:
        handles = [Patch(color=CAUSE_COLOURS[k], label=_CAUSE_LABELS[k]) for k in _CAUSE_LABELS]
        handles.append(Patch(fill=False, edgecolor="black",
                             label="rigid tool reaches collision-free (inside the line)"))
        ncol = 3
    else:
        handles = [Patch(color=_CLASS_COLOURS[3], label="tip reaches"),
                   Patch(color=_CLASS_COLOURS[2], label="within the cutter radius only"),
                   Patch(color=_CLASS_COLOURS[1], label="out of reach"),
                   Patch(fill=False, edgecolor="black", label="rigid tool reaches (inside the line)")]
        ncol = 4
    fig.legend(handles=handles, loc="outside lower center", ncol=ncol, fontsize=8, frameon=False)
    return fig


def _voxel_classes(report: ReachReport, h: HoleReach) -> tuple[np.ndarray, np.ndarray]:
    """Per lesion voxel: the colour index (into :data:`CAUSE_COLOURS` with collisions on,
    else into the tip / cutter / unreachable classes), and the rigid tool's outline mask."""
    if report.collision is None:
        return 1 + h.reachable.astype(np.int8) + h.tip_reachable.astype(np.int8), h.rigid_reachable
    ch = report.collision.hole(h.index)
    keys = list(CAUSE_COLOURS)
    labels = np.full(ch.reachable.shape, keys.index("reached"), dtype=np.int8)
    for cause, mask in ch.causes().items():  # a partition of the unreached voxels
        labels[mask] = keys.index(cause)
    return labels, ch.rigid_reachable


def _row_order(report: ReachReport) -> list[int]:
    """Best first: the tip-only ranking, or by collision-free reach (stable) with collisions on."""
    if report.collision is None:
        return list(report.ranking)
    col = report.collision
    return sorted(report.ranking, key=lambda i: -col.hole(report.holes[i].index).reachable.mean())


def _hole_note(report: ReachReport, h: HoleReach) -> str:
    if not h.arm_reachable:
        return " (arm cannot)"
    if report.collision is not None and report.collision.hole(h.index).message is not None:
        return " (no channel)"
    return ""


def _row_label(report: ReachReport, h: HoleReach) -> str:
    if report.collision is None:
        return f"reach {h.reachable_fraction * 100:.1f} %\nrigid {h.rigid_reachable_fraction * 100:.1f} %"
    ch = report.collision.hole(h.index)
    return (f"collision-free {ch.reachable.mean() * 100:.1f} %\n(tip only {h.reachable_fraction * 100:.1f} %)"
            f"\nrigid {ch.rigid_reachable.mean() * 100:.1f} %")


def _aligned_with_hole0(report: ReachReport) -> bool:
    """The lesion's grid axes are hole 0's x, y, z (a mesh lesion's grid)."""
    a = report.lesion.affine[:3, :3]
    unit = a / np.linalg.norm(a, axis=0)
    return bool(np.allclose(unit, report.holes[0].hole.rotation, atol=1e-9))


def _slice_depth(report: ReachReport, k: int) -> str:
    """The slice's depth along hole 0's axis, when the grid is aligned with hole 0's frame."""
    lesion = report.lesion
    hole0 = report.holes[0].hole
    if _aligned_with_hole0(report):
        centre = lesion.index_to_world(np.array([[0, 0, k]]))
        z = float(hole0.to_hole(centre)[0, 2]) * 1e3
        return f"z = {z:.1f} mm"
    return f"slice k = {k}"


def plot_reach_bars(report: ReachReport, out_png: str | os.PathLike[str]) -> Path:
    """Per hole: the lesion share the SDM's tip reaches, the cutter reaches, and a rigid
    tool's cutter reaches; the greedy union of the holes; the published figures beside them."""
    out = _out_path(out_png)
    fig = _new_figure((max(8.0, 1.3 * (len(report.holes) + 4)), 5.0))
    ax = fig.subplots()
    labels, tip, cut, rigid = [], [], [], []
    for h in report.holes:
        labels.append(f"hole {h.index}" + ("" if h.arm_reachable else "\n(arm cannot)"))
        tip.append(h.tip_reachable_fraction * 100)
        cut.append(h.reachable_fraction * 100)
        rigid.append(h.rigid_reachable_fraction * 100)
    x = np.arange(len(labels), dtype=float)
    w = 0.27
    ax.bar(x - w, tip, w, color="#a6d96a", label="SDM: tip reaches")
    ax.bar(x, cut, w, color="#1a9641", label="SDM: within the cutter radius")
    ax.bar(x + w, rigid, w, color="0.55", label="rigid tool (SDM straight): within the cutter radius")
    for xi, v in zip(x, cut):
        ax.text(xi, v + 1, f"{v:.1f}", ha="center", fontsize=7)
    for xi, v in zip(x + w, rigid):
        ax.text(xi, v + 1, f"{v:.1f}", ha="center", fontsize=7)
    if len(report.union) > 1:
        xu = len(labels)
        union = report.union[-1][1] * 100
        ax.bar(xu, union, w, color="#1a9641", hatch="//", edgecolor="white")
        ax.text(xu, union + 1, f"{union:.1f}", ha="center", fontsize=7)
        labels.append("union\n" + "+".join(str(i) for i, _ in report.union))
    base = len(labels)
    for n, (name, sdm, rig, _) in enumerate(PUBLISHED):
        xp = base + n + 0.3
        ax.bar(xp, sdm, w, color="#1a9641", alpha=0.35)
        ax.bar(xp + w, rig, w, color="0.55", alpha=0.35)
        ax.text(xp, sdm + 1, f"{sdm:g}", ha="center", fontsize=7)
        ax.text(xp + w, rig + 1, f"{rig:g}", ha="center", fontsize=7)
        labels.append(f"{name}\n(published)")
    ticks = list(x) + ([len(report.holes)] if len(report.union) > 1 else [])
    ticks += [base + n + 0.3 + w / 2 for n in range(len(PUBLISHED))]
    ax.set_xticks(ticks, labels, fontsize=8)
    ax.set_ylim(0, 110)
    ax.set_ylabel("share of the lesion's volume [%]")
    ax.set_title(f"Reach through each hole: lesion {report.lesion.volume * 1e6:.2f} mL, cutter radius "
                 f"{report.cutter_radius * 1e3:g} mm\npublished, for other lesions and set-ups:\n"
                 + "\n".join(f"{name}: {what}" for name, _, _, what in PUBLISHED), fontsize=9)
    ax.grid(True, axis="y", lw=0.4, alpha=0.6)
    fig.legend(loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    return _save(fig, out)
