"""The figures of ``rcmsnake sweep``: what each segment and each part removed, what was left
and why, and the tip error.

This module's one job is drawing a :class:`~rcmsnake.simulation.sweep.SweepResult` (its
arrays and its ``coverage``: it computes nothing the job did not); the plumbing (lazy
matplotlib, Agg canvas, atomic PNG writes) is that of :mod:`.figures`.
"""

from __future__ import annotations

import os
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .figures import _new_figure, _out_path, _save

if TYPE_CHECKING:  # pragma: no cover
    from ..simulation.sweep import SweepResult

__all__ = ["CAUSE_COLOURS", "LEFT_COLOURS", "PART_COLOURS", "SEGMENT_COLOURS", "coverage_classes",
           "left_classes", "plot_sweep_coverage", "plot_sweep_tip_error", "sweep_coverage_figure"]

SEGMENT_COLOURS = ("#1a9641", "#2b83ba", "#e08214", "#35978f", "#8c510a", "#c51b7d")
"""Removed voxels, by the segment (hole) whose true tip removed them; cycled."""
PART_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf")
"""The parts (components), cycled: removed in the colour, left in its pale tint."""
LEFT_COLOURS = {"out_of_reach": "#bdbdbd", "not_cuttable": "#fcbba1", "not_cut": "#d7301f",
                "overcut": "#7b3294"}
"""What was not removed (upper row) without collisions, by the job's own voxel sets: out of
reach of every hole used, reachable but not cuttable within the over-cut tolerance,
cuttable but not removed; and the cutter's over-cut outside the lesion."""
CAUSE_COLOURS = {"out_of_workspace": "#bdbdbd", "blocked_by_cup": "#fdb863", "blocked_by_bone": "#8c6d31",
                 "blocked_by_uncut_lesion": "#fa9fb5", "not_cut": "#d7301f"}
"""What was not removed (upper row and the bar) with collisions on, by the job's bone-aware
cause (``SweepResult.left_cause``, ``coverage["collision"]["left"]``)."""
_CAUSE_LABELS = {"out_of_workspace": "out of the workspace", "blocked_by_cup": "blocked by the cup",
                 "blocked_by_bone": "blocked by bone",
                 "blocked_by_uncut_lesion": "blocked by uncut lesion (body in the cavity only)",
                 "not_cut": "collision-free cuttable, not cut"}
_TIP_LEFT = ("out_of_reach", "not_cuttable", "not_cut")
_TIP_LABELS = {"out_of_reach": "out of reach", "not_cuttable": "reachable, not cuttable",
               "not_cut": "cuttable, not removed"}
_TINT = 0.62  # a left voxel of a part: its colour this far towards white
_MAX_PARTS_LISTED = 10


def _tint(colour: str) -> tuple[float, float, float]:
    from matplotlib.colors import to_rgb

    c = np.array(to_rgb(colour))
    return tuple(c + (1.0 - c) * _TINT)


def _segment_ends(result: SweepResult) -> np.ndarray:
    """Each segment's last tick time [s] (times run on across segments)."""
    segs = getattr(result, "segments", ())
    if not segs:
        return np.array([np.inf])
    return np.array([float(s.times[-1]) for s in segs])


def left_classes(result: SweepResult) -> tuple[str, ...]:
    """What the coverage figure's left classes 1..L are (:func:`coverage_classes`): with
    collisions on, the job's bone-aware causes (the keys of ``coverage["collision"]["left"]``,
    :data:`CAUSE_COLOURS`); else, or for a result without ``left_cause``, the tip-only sets
    (:data:`LEFT_COLOURS`)."""
    bone = result.coverage.get("collision")
    if getattr(result, "left_cause", None) is not None and bone and isinstance(bone.get("left"), dict):
        return tuple(bone["left"])
    return _TIP_LEFT


def coverage_classes(result: SweepResult) -> dict[str, np.ndarray]:
    """The voxel classes the coverage figure draws, grid shape (int16), from the job's arrays;
    L = ``len(left_classes(result))``:

    * ``segment``: 0 outside the lesion and not over-cut; 1..L left, as
      :func:`left_classes` names them: without collisions 1 out of reach, 2 reachable, not
      cuttable, 3 cuttable, not removed; with collisions the job's cause
      (``result.left_cause``); L + 1 over-cut (outside the lesion, beyond the tolerance);
      ``L + 2 + s`` removed by segment ``s`` (its true tip, the first segment to reach the
      voxel);
    * ``part``: 0 outside; ``2p - 1`` removed, ``2p`` left, of part ``p`` (1.., as
      ``coverage["components"]``; all 0 when the result has no part labels).
    """
    from ..planning.sweep import LesionField

    lesion = result.lesion
    mask = lesion.mask
    removed = result.removed_at
    cut = np.isfinite(removed)
    seg = np.zeros(mask.shape, dtype=np.int16)
    names = left_classes(result)
    n_left = len(names)
    if names is _TIP_LEFT:
        reachable = result.reachable
        cuttable = getattr(result, "cuttable", None)
        cuttable = reachable if cuttable is None else cuttable
        seg[mask & ~cut & ~reachable] = 1
        seg[mask & ~cut & reachable & ~cuttable] = 2
        seg[mask & ~cut & cuttable] = 3
    else:  # the job's cause of every voxel left
        left = mask & ~cut
        seg[left] = np.asarray(result.left_cause)[left]
    field = LesionField(mask, lesion.affine)
    seg[cut & ~mask & (field.sdf < -result.plan.overcut_tolerance)] = n_left + 1
    by = getattr(result, "segment", None)
    if by is not None:  # the job's record of the segment that cut each voxel first
        seg[mask & cut] = n_left + 1 + by[mask & cut]
    else:
        ends = _segment_ends(result)
        which = np.minimum(np.searchsorted(ends, removed[mask & cut], side="left"), len(ends) - 1)
        seg[mask & cut] = n_left + 2 + which
    part = np.zeros(mask.shape, dtype=np.int16)
    labels = getattr(result, "component", None)
    if labels is not None:
        on = mask & (labels > 0)
        part[on] = 2 * labels[on] - np.where(cut[on], 1, 0)
    return {"segment": seg, "part": part}


def _segment_label(k: int, h: dict[str, Any]) -> str:
    return (f"segment {k + 1}: hole {h['hole_index']}, {h['achieved_ml']:.3f} mL removed, "
            f"{h['ticks']} ticks ({h.get('transit_ticks', 0)} transit)")


def _part_label(k: int, p: dict[str, Any]) -> str:
    free = p.get("collision_free_cuttable_ml")
    if free is not None:  # collisions on: the bone-aware volume (the removed may exceed it a
        # little: it counts every voxel the cutter reached)
        head = (f"part {k + 1}: {p['achieved_ml']:.3f} mL removed, {free:.3f} mL collision-free "
                f"cuttable ({p['volume_ml']:.3f} mL)")
    else:
        head = (f"part {k + 1}: {p['achieved_ml']:.3f} of {p['cuttable_ml']:.3f} mL cuttable removed "
                f"({p['volume_ml']:.3f} mL)")
    if p.get("reason"):
        return head + "\n" + textwrap.fill("LEFT: " + str(p["reason"]), 58)
    return head + f", hole {p['hole_index']}"


def sweep_coverage_figure(result: SweepResult, *, slices: int = 4) -> Any:
    """Lesion slices along the grid's third axis, two rows, and a legend column:

    * upper row, **by segment**: each removed voxel in its segment's colour
      (:data:`SEGMENT_COLOURS`), what was left by the job's sets (:data:`LEFT_COLOURS`;
      with collisions on, by its bone-aware cause, :data:`CAUSE_COLOURS`), the planned tip
      path near the slice (cutting: solid, in the segment's colour;
      transit, cutter off: dashed black);
    * lower row, **by part** (component): removed in the part's colour, left in its tint
      (:data:`PART_COLOURS`), every transit between parts whole, projected on the slice, dashed;
    * the legend lists every segment (hole, mL removed, ticks) and every part (removed of
      cuttable, or the reason it was left), and, for a collision-aware run, a bar of the
      volume left by cause (``coverage["collision"]["left"]``).

    Each slice's axes is labelled ``"segment k K"`` / ``"part k K"`` (K its grid index).
    """
    from matplotlib.colors import ListedColormap
    from matplotlib.legend_handler import HandlerTuple
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    lesion = result.lesion
    c = result.coverage
    mask = lesion.mask
    classes = coverage_classes(result)
    holes = c.get("holes_used") or [{"hole_index": c["hole_index"], "achieved_ml": c["achieved_fraction"]
                                     * c["lesion_volume_ml"], "ticks": c["ticks"]}]
    parts = c.get("components") or []
    n_seg, n_part = len(holes), len(parts)
    seg_colours = [SEGMENT_COLOURS[k % len(SEGMENT_COLOURS)] for k in range(n_seg)]
    part_colours = [PART_COLOURS[k % len(PART_COLOURS)] for k in range(n_part)]
    left_names = left_classes(result)
    by_cause = left_names is not _TIP_LEFT
    left_colours = [(CAUSE_COLOURS if by_cause else LEFT_COLOURS)[k] for k in left_names]
    seg_cmap = ListedColormap(["white", *left_colours, LEFT_COLOURS["overcut"], *seg_colours])
    part_list: list[Any] = ["white"]
    for col in part_colours:
        part_list += [col, _tint(col)]
    part_cmap = ListedColormap(part_list)

    idx = lesion.indices
    ks = np.unique(np.quantile(idx[:, 2], np.linspace(0.12, 0.88, slices)).round().astype(int))
    pad = int(np.ceil(c["cutter_radius_mm"] / (1e3 * float(np.linalg.norm(lesion.affine[:3, 0]))))) + 1
    i_lo, i_hi = max(idx[:, 0].min() - pad, 0), min(idx[:, 0].max() + pad, mask.shape[0] - 1)
    j_lo, j_hi = max(idx[:, 1].min() - pad, 0), min(idx[:, 1].max() + pad, mask.shape[1] - 1)
    edges = np.linalg.norm(lesion.affine[:3, :3], axis=0) * 1e3
    extent = (-0.5 * edges[0], (i_hi - i_lo + 0.5) * edges[0],
              -0.5 * edges[1], (j_hi - j_lo + 0.5) * edges[1])
    from ..planning.sweep import LesionField

    field = LesionField(mask, lesion.affine)
    plans = getattr(result, "plans", (result.plan,))
    path_idx = [field.index(p.points) for p in plans]
    cutting = [np.append(p.cutting, False) for p in plans]  # per point: the piece leaving it cuts

    fig = _new_figure((2.35 * len(ks) + 4.3, 5.4))
    ratio = c.get("achieved_over_cuttable")
    tip_cut = 100 * c.get("cuttable_fraction", c["reachable_fraction"])
    bone_c = c.get("collision")
    if bone_c and bone_c.get("collision_free_cuttable_fraction") is not None:  # the bone-aware share
        ratio = bone_c.get("achieved_over_collision_free_cuttable")
        of = (f"collision-free cuttable {100 * bone_c['collision_free_cuttable_fraction']:.1f} %, "
              f"achieved/collision-free cuttable {'—' if ratio is None else f'{ratio:.3f}'}; tip only "
              f"{tip_cut:.1f} %")
    else:
        of = f"cuttable {tip_cut:.1f} %, achieved/cuttable {'—' if ratio is None else f'{ratio:.3f}'}"
    fig.suptitle(f"Sweep through hole {'+'.join(str(h['hole_index']) for h in holes)}: removed "
                 f"{100 * c['achieved_fraction']:.1f} % of {c['lesion_volume_ml']:.2f} mL ({of}), "
                 f"{n_part} part(s), "
                 f"{len(c.get('transits', []))} transit(s), over-cut {c['overcut_ml'] * 1e3:.1f} mm³",
                 fontsize=9.5, fontweight="bold")
    grid = fig.add_gridspec(2, len(ks) + 1, width_ratios=[1.0] * len(ks) + [1.9])
    rows = (("segment", seg_cmap, len(left_names) + 1 + n_seg), ("part", part_cmap, 2 * n_part))
    for row, (name, cmap, vmax) in enumerate(rows):
        img = classes[name]
        for column, k in enumerate(ks):
            ax = fig.add_subplot(grid[row, column])
            ax.set_label(f"{name} k {int(k)}")
            ax.imshow(img[i_lo:i_hi + 1, j_lo:j_hi + 1, k].T, origin="lower", cmap=cmap, vmin=0,
                      vmax=max(vmax, 1), extent=extent, interpolation="nearest")
            for pi, on_cut in zip(path_idx, cutting):
                # upper row: the path near the slice; lower row: every transit whole, projected
                near = np.abs(pi[:, 2] - k) < 0.5 if row == 0 else np.ones(len(pi), dtype=bool)
                px = (pi[:, 0] - i_lo) * edges[0]
                py = (pi[:, 1] - j_lo) * edges[1]
                if row == 0:
                    on = near & on_cut
                    ax.plot(np.where(on, px, np.nan), np.where(on, py, np.nan), color="black", lw=0.35)
                off = ~on_cut
                off = near & (off | np.r_[False, off[:-1]])  # a transit's pieces with their last point
                if off.any():
                    ax.plot(np.where(off, px, np.nan), np.where(off, py, np.nan), color="black", lw=0.7,
                            ls=(0, (2.5, 1.5)))
            if row == 0:
                ax.set_title(f"slice k = {k}", fontsize=8)
            if row == 1:
                ax.set_xlabel("grid axis i [mm]", fontsize=7.5)
            if column == 0:
                ax.set_ylabel(f"by {name}\ngrid axis j [mm]", fontsize=7.5)
            ax.tick_params(labelsize=6.5)

    side = fig.add_subplot(grid[:, -1])
    side.axis("off")
    seg_handles: list[Any] = [Patch(color=col, label=_segment_label(k, h))
                   for k, (col, h) in enumerate(zip(seg_colours, holes))]
    bone = c.get("collision")
    if by_cause:  # the job's bone-aware cause of each voxel left
        seg_handles += [Patch(color=col, label="left: " + _CAUSE_LABELS.get(k, k))
                        for k, col in zip(left_names, left_colours)]
    else:  # the tip-only sets (a result with a collision block but no left_cause: say so)
        tip = " (tip only: bone below)" if bone else ""
        seg_handles += [Patch(color=col, label="left: " + _TIP_LABELS[k] + tip)
                        for k, col in zip(left_names, left_colours)]
    seg_handles += [Patch(color=LEFT_COLOURS["overcut"], label="over-cut"),
                    Line2D([], [], color="black", lw=0.6, label="planned path, cutting"),
                    Line2D([], [], color="black", lw=0.9, ls=(0, (2.5, 1.5)),
                           label="transit, cutter off (lower row: whole, projected)")]
    first = side.legend(handles=seg_handles, loc="upper left", fontsize=6.8, title="segments (holes)",
                        title_fontsize=7.5, frameon=False, borderaxespad=0.0)
    first._legend_box.align = "left"
    side.add_artist(first)
    shown = parts[:_MAX_PARTS_LISTED]
    part_handles: list[Any] = [(Patch(color=col), Patch(color=_tint(col)))
                               for col in part_colours[:len(shown)]]
    part_labels = [_part_label(k, p) for k, p in enumerate(shown)]
    if n_part > len(shown):
        rest = parts[len(shown):]
        part_handles.append(Patch(color="white"))
        part_labels.append(f"… {len(rest)} more part(s), {sum(p['volume_ml'] for p in rest):.3f} mL "
                           "(coverage.json)")
    second = side.legend(part_handles, part_labels, handler_map={tuple: HandlerTuple(ndivide=None, pad=0.0)},
                         loc="center left", bbox_to_anchor=(0.0, 0.38 if bone else 0.3),
                         fontsize=6.8, title="parts (components): removed / left (pale)", title_fontsize=7.5,
                         frameon=False, borderaxespad=0.0)
    second._legend_box.align = "left"
    if bone and isinstance(bone.get("left"), dict):
        bar = side.inset_axes([0.02, 0.02, 0.96, 0.07])
        left = bone["left"]
        x = 0.0
        for key, entry in left.items():  # every cause the job gives, in its order
            v = float(entry.get("ml", 0.0)) if isinstance(entry, dict) else 0.0
            bar.barh(0, v, left=x, color=CAUSE_COLOURS.get(key, "black"),
                     label=f"{_CAUSE_LABELS.get(key, key)} {v:.3f} mL")
            x += v
        bar.set_yticks([])
        bar.set_xlim(0, max(x, 1e-9))
        bar.tick_params(labelsize=6.5)
        bar.set_xlabel("left, by cause (bone-aware) [mL]", fontsize=7)
        bar.legend(loc="lower left", bbox_to_anchor=(0.0, 1.15), fontsize=6.5, frameon=False, ncol=1,
                   borderaxespad=0.0)
    return fig


def plot_sweep_coverage(result: SweepResult, out_png: str | os.PathLike[str], *, slices: int = 4) -> Path:
    """:func:`sweep_coverage_figure` saved to ``out_png``; returns the path written."""
    out = _out_path(out_png)
    return _save(sweep_coverage_figure(result, slices=slices), out)


def plot_sweep_tip_error(result: SweepResult, out_png: str | os.PathLike[str]) -> Path:
    """The true tip's distance from the reference along the sweep, with its p95 and the
    0.2 mm target."""
    out = _out_path(out_png)
    c = result.coverage
    t = result.times
    e = result.tip_errors * 1e3
    if t.size > 40000:  # the envelope of the thinned curve: max per bin
        bins = np.linspace(t[0], t[-1], 20001)
        which = np.clip(np.searchsorted(bins, t) - 1, 0, 19999)
        peak = np.full(20000, np.nan)
        np.fmax.at(peak, which, e)
        t, e = 0.5 * (bins[1:] + bins[:-1]), peak
    fig = _new_figure((8.0, 3.0))
    ax = fig.subplots()
    ax.plot(t, e, lw=0.6, color="#2c7bb6", label="tip error")
    ax.axhline(c["tip_error_p95_mm"], color="#fdae61", lw=1.0, ls="--",
               label=f"p95 {c['tip_error_p95_mm']:.4f} mm")
    ax.axhline(0.2, color="#d7301f", lw=1.0, ls=":", label="target p95 0.2 mm")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("tip error [mm]")
    ax.set_ylim(0.0, max(0.22, float(np.nanmax(e)) * 1.1 if np.size(e) else 0.22))
    ax.set_title(f"Tip error along the sweep: p50 {c['tip_error_p50_mm']:.4f}, max "
                 f"{c['tip_error_max_mm']:.4f} mm; {c['infeasible_ticks']} infeasible of {c['ticks']} ticks",
                 fontsize=9)
    ax.legend(fontsize=8, loc="upper right")
    return _save(fig, out)
