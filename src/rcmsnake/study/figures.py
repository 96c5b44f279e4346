"""The study's summary figures (the face side: matplotlib, imported here only).

This module's one job is to draw, from the table's rows:

* ``coverage_by_parameter.png``: coverage over the cohort against each varied parameter,
  one box per value (a sampled parameter: per quintile of its values); one row of panels
  per job kind (reach: the best hole's reachable share; sweep: the achieved share);
* ``best_hole.png``: per lesion, how often each hole is the best-ranked over the designs;
* ``rigid_vs_sdm.png``: per lesion, the best hole's reachable share for the SDM and for a
  rigid tool of its length, over the designs.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RcmSnakeError
from ..viz.figures import matplotlib_figure
from .spec import StudySpec

__all__ = ["COVERAGE", "FIGURES", "require_matplotlib", "write_figures"]

# The coverage metric of each job kind (a share of the lesion's volume).
COVERAGE = {"reach": "reach.best_reachable_fraction", "sweep": "sweep.achieved_fraction"}
FIGURES = ("coverage_by_parameter.png", "best_hole.png", "rigid_vs_sdm.png")
_BINS = 5  # a parameter with more distinct values than 8 is boxed per quintile
_MAX_LEVELS = 8


def require_matplotlib() -> None:
    """Raise the install hint now, before anything runs, when matplotlib is missing."""
    try:
        matplotlib_figure()
    except RcmSnakeError:
        raise RcmSnakeError("the study's figures need matplotlib; install it with: pip install "
                            "'rcmsnake[plot]', or leave them out (study --no-plots)") from None


def _figure(figsize: tuple[float, float]) -> Any:
    """A matplotlib Figure on the Agg canvas (no pyplot: no global state, no display)."""
    Figure, Canvas = matplotlib_figure()
    fig = Figure(figsize=figsize, dpi=110, layout="constrained")
    Canvas(fig)
    return fig


def write_figures(rows: list[dict[str, Any]], spec: StudySpec, folder: Path) -> list[Path]:
    """Write the figures that the rows support into ``folder``; returns their paths."""
    written = []
    ok = [r for r in rows if r.get("status") == "ok"]
    if any(COVERAGE[k] in r for r in ok for k in spec.jobs):
        written.append(_coverage_by_parameter(ok, spec, folder / FIGURES[0]))
    reach = [r for r in ok if r.get("kind") == "reach" and "reach.best_hole" in r]
    if reach:
        written.append(_best_hole(reach, spec, folder / FIGURES[1]))
        written.append(_rigid_vs_sdm(reach, spec, folder / FIGURES[2]))
    return written


def _save(fig: Any, path: Path) -> Path:
    from ..fileio import atomic_file

    with atomic_file(path, what="figure", binary=True) as fh:
        fig.savefig(fh, format="png")
    return path


def levels(values: list[Any]) -> tuple[list[str], list[int]]:
    """Box labels and each value's box: one per distinct value, or quintiles of many numbers."""
    distinct = sorted(set(values), key=lambda v: (isinstance(v, str), v))
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in distinct)
    if numeric and len(distinct) > _MAX_LEVELS:
        arr = np.asarray(values, dtype=float)
        edges = np.quantile(arr, np.linspace(0, 1, _BINS + 1))
        index = np.clip(np.searchsorted(edges, arr, side="right") - 1, 0, _BINS - 1)
        labels = [f"{edges[i]:.3g}-{edges[i + 1]:.3g}" for i in range(_BINS)]
        return labels, [int(i) for i in index]
    labels = [f"{v:g}" if isinstance(v, float) else str(v) for v in distinct]
    return labels, [distinct.index(v) for v in values]


def _coverage_by_parameter(rows: list[dict[str, Any]], spec: StudySpec, path: Path) -> Path:
    kinds = [k for k in spec.jobs if any(COVERAGE[k] in r for r in rows)]
    params: list[str | None] = list(spec.parameters) or [None]
    fig = _figure((4.0 * len(params), 3.2 * len(kinds)))
    axes = np.atleast_2d(fig.subplots(len(kinds), len(params), squeeze=False))
    for i, kind in enumerate(kinds):
        sel = [r for r in rows if r.get("kind") == kind and COVERAGE[kind] in r]
        for j, param in enumerate(params):
            ax = axes[i, j]
            if param is None:
                groups, labels = [[100 * r[COVERAGE[kind]] for r in sel]], ["all designs"]
            else:
                values = [r.get(f"param.{param}") for r in sel]
                labels, index = levels(values)
                groups = [[100 * r[COVERAGE[kind]] for r, k in zip(sel, index) if k == b]
                          for b in range(len(labels))]
            ax.boxplot(groups, tick_labels=labels)
            ax.set_xlabel(param or "")
            ax.set_ylabel(f"{kind}: coverage [% of lesion]")
            ax.set_ylim(-2, 102)
            ax.tick_params(axis="x", labelrotation=30 if len(labels) > 4 else 0)
            ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"{spec.name}: coverage over {len(spec.lesions)} lesions")
    return _save(fig, path)


def _best_hole(rows: list[dict[str, Any]], spec: StudySpec, path: Path) -> Path:
    lesions = [s.name for s in spec.lesions]
    counts = {name: Counter(r["reach.best_hole"] for r in rows if r["lesion"] == name) for name in lesions}
    holes = sorted({h for c in counts.values() for h in c})
    fig = _figure((max(4.0, 0.6 * len(lesions) + 2), 3.4))
    ax = fig.add_subplot(1, 1, 1)
    bottom = np.zeros(len(lesions))
    for hole in holes:
        heights = np.array([counts[n].get(hole, 0) for n in lesions], dtype=float)
        ax.bar(range(len(lesions)), heights, bottom=bottom, label=f"hole {hole}")
        bottom += heights
    ax.set_xticks(range(len(lesions)), [Path(n).name for n in lesions], rotation=45, ha="right")
    ax.set_ylabel("designs with this best hole")
    ax.legend(fontsize=8)
    ax.set_title("best-ranked hole per lesion (reach)")
    return _save(fig, path)


def _rigid_vs_sdm(rows: list[dict[str, Any]], spec: StudySpec, path: Path) -> Path:
    lesions = [s.name for s in spec.lesions]
    fig = _figure((max(4.0, 0.8 * len(lesions) + 2), 3.4))
    ax = fig.add_subplot(1, 1, 1)
    for k, name in enumerate(lesions):
        sel = [r for r in rows if r["lesion"] == name]
        sdm = [100 * r["reach.best_reachable_fraction"] for r in sel]
        rigid = [100 * r["reach.best_rigid_reachable_fraction"] for r in sel]
        if not sel:
            continue
        a = ax.boxplot([sdm], positions=[3 * k], widths=0.8, patch_artist=True)
        b = ax.boxplot([rigid], positions=[3 * k + 1], widths=0.8, patch_artist=True)
        for patch in a["boxes"]:
            patch.set_facecolor("tab:blue")
        for patch in b["boxes"]:
            patch.set_facecolor("tab:gray")
    ax.set_xticks([3 * k + 0.5 for k in range(len(lesions))], [Path(n).name for n in lesions],
                  rotation=45, ha="right")
    ax.set_ylabel("best hole's reachable share [%]")
    ax.set_ylim(-2, 102)
    ax.set_title("SDM (blue) against a rigid tool (grey), over the designs")
    return _save(fig, path)
