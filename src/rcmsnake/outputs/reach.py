"""The face of a reach: ``reach.json`` and its figures (the job is
:func:`rcmsnake.planning.reach.reach`, which returns a ReachReport and writes nothing)."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

from ..errors import DataFileError
from ..planning.reach import ReachReport
from ..provenance import provenance
from ..reporting import SILENT, Reporter
from .directory import OutputDirectory

__all__ = ["REACH_FILES", "write_reach"]

REACH_FILES = ("reach.json", "reach_slices.png", "reach_holes.png")
"""The files ``rcmsnake reach`` writes into its output directory."""


def write_reach(report: ReachReport, out_dir: str | os.PathLike[str], *, plots: bool = True,
                reporter: Reporter = SILENT,
                inputs: Iterable[tuple[str, str | os.PathLike[str]]] = ()) -> Path:
    """Write ``reach.json`` (and the figures) into ``out_dir``, whole or not at all.

    Through :class:`~.directory.OutputDirectory`: an existing ``out_dir`` holding files
    other than :data:`REACH_FILES`, or the lesion file, is refused (ScenarioError).
    ``reach.json``'s provenance names the lesion and the other ``inputs`` (role, path).
    """
    out = Path(out_dir)
    files = [("lesion", report.lesion.source), *inputs]
    try:
        with OutputDirectory(out, known=REACH_FILES, inputs=[p for _, p in files]) as tmp:
            reporter.phase("writing", "reach.json")
            with open(tmp / "reach.json", "w", encoding="utf-8") as fh:
                json.dump({**report.to_json(), "provenance": provenance(files)}, fh, indent=2,
                          allow_nan=False)
                fh.write("\n")
            if plots:
                from ..viz.reach import plot_reach_bars, plot_reach_slices

                reporter.phase("figures", "reach_slices.png, reach_holes.png")
                plot_reach_slices(report, tmp / "reach_slices.png")
                plot_reach_bars(report, tmp / "reach_holes.png")
    except OSError as err:
        raise DataFileError(f"{out}: cannot write the reach outputs: {err.strerror or err}") from None
    return out
