"""The figures of ``rcmsnake sweep``: removed against missed volume, and the tip error.

This module's one job is drawing a :class:`~rcmsnake.simulation.sweep.SweepResult`; the
plumbing (lazy matplotlib, Agg canvas, atomic PNG writes) is that of :mod:`.figures`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .figures import _new_figure, _out_path, _save

if TYPE_CHECKING:  # pragma: no cover
    from ..simulation.sweep import SweepResult

__all__ = ["plot_sweep_coverage", "plot_sweep_tip_error"]

# outside, removed, missed (reachable), missed (out of reach), over-cut
_COLOURS = ("white", "#1a9641", "#d7301f", "#bdbdbd", "#7b3294")


def plot_sweep_coverage(result: SweepResult, out_png: str | os.PathLike[str], *, slices: int = 4) -> Path:
    """Lesion slices along the grid's third axis (hole 0's depth for a mesh lesion), each
    voxel coloured by what the sweep did: removed by the true tip (green), missed although
    reachable (red), out of reach (grey), cut beyond the over-cut tolerance outside the
    lesion (purple); the planned tip path near each slice drawn in black."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    out = _out_path(out_png)
    lesion = result.lesion
    c = result.coverage
    mask = lesion.mask
    cut = np.isfinite(result.removed_at)
    cls = np.zeros(mask.shape, dtype=np.int8)
    cls[mask & cut] = 1
    cls[mask & ~cut & result.reachable] = 2
    cls[mask & ~cut & ~result.reachable] = 3
    from ..planning.sweep import LesionField

    field = LesionField(mask, lesion.affine)
    cls[cut & ~mask & (field.sdf < -result.plan.overcut_tolerance)] = 4
    idx = lesion.indices
    ks = np.unique(np.quantile(idx[:, 2], np.linspace(0.12, 0.88, slices)).round().astype(int))
    pad = int(np.ceil(c["cutter_radius_mm"] / (1e3 * float(np.linalg.norm(lesion.affine[:3, 0]))))) + 1
    i_lo, i_hi = max(idx[:, 0].min() - pad, 0), min(idx[:, 0].max() + pad, mask.shape[0] - 1)
    j_lo, j_hi = max(idx[:, 1].min() - pad, 0), min(idx[:, 1].max() + pad, mask.shape[1] - 1)
    edges = np.linalg.norm(lesion.affine[:3, :3], axis=0) * 1e3
    extent = (-0.5 * edges[0], (i_hi - i_lo + 0.5) * edges[0],
              -0.5 * edges[1], (j_hi - j_lo + 0.5) * edges[1])
    plans = getattr(result, "plans", (result.plan,))
    points = np.vstack([p.points for p in plans])
    # per point: the segment leaving it has the cutter on
    cutting = np.concatenate([np.append(p.cutting, False) for p in plans])
    path_idx = field.index(points)
    fig = _new_figure((2.7 * len(ks) + 0.6, 3.5))
    ratio = c["achieved_fraction"] / c["reachable_fraction"] if c["reachable_fraction"] else float("nan")
    holes = "+".join(str(h["hole_index"]) for h in c.get("holes_used", [{"hole_index": c["hole_index"]}]))
    fig.suptitle(f"Sweep through hole {holes} ({len(c.get('components', []))} part(s), "
                 f"{len(c.get('transits', []))} transit(s)): removed {100 * c['achieved_fraction']:.1f} % of "
                 f"{c['lesion_volume_ml']:.2f} mL (reachable {100 * c['reachable_fraction']:.1f} %, "
                 f"achieved/reachable {ratio:.3f}), over-cut {c['overcut_ml'] * 1e3:.1f} mm³",
                 fontsize=10, fontweight="bold")
    axes = np.atleast_1d(fig.subplots(1, len(ks), squeeze=False)[0])
    cmap = ListedColormap(_COLOURS)
    for ax, k in zip(axes, ks):
        ax.imshow(cls[i_lo:i_hi + 1, j_lo:j_hi + 1, k].T, origin="lower", cmap=cmap, vmin=0, vmax=4,
                  extent=extent, interpolation="nearest")
        near = np.abs(path_idx[:, 2] - k) < 0.5
        if near.any():
            px = (path_idx[:, 0] - i_lo) * edges[0]
            py = (path_idx[:, 1] - j_lo) * edges[1]
            on = near & cutting
            ax.plot(np.where(on, px, np.nan), np.where(on, py, np.nan), color="black", lw=0.4)
            off = near & ~cutting
            ax.plot(np.where(off, px, np.nan), np.where(off, py, np.nan), color="#2c7bb6", lw=0.6, ls="--")
        ax.set_title(f"slice k = {k}", fontsize=8)
        ax.set_xlabel("grid axis i [mm]", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].set_ylabel("grid axis j [mm]", fontsize=8)
    handles = [Patch(color=_COLOURS[1], label="removed"), Patch(color=_COLOURS[2], label="missed, reachable"),
               Patch(color=_COLOURS[3], label="out of reach"), Patch(color=_COLOURS[4], label="over-cut"),
               Patch(color="black", label="planned tip path, cutting (near the slice)"),
               Patch(color="#2c7bb6", label="transit, cutter off")]
    fig.legend(handles=handles, loc="outside lower center", ncol=6, fontsize=8, frameon=False)
    return _save(fig, out)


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
