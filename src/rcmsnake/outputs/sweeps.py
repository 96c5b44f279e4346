"""The face of a sweep: its files, figures and viewer, and :func:`sweep`.

The job (:func:`rcmsnake.simulation.sweep.run_sweep`) returns a
:class:`~rcmsnake.simulation.sweep.SweepResult` and writes nothing. :func:`sweep` runs it
into an output directory (``trajectory.csv`` streamed during the run) and writes the rest;
:func:`write_sweep` writes a result that came back from elsewhere (a worker).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ..planning.lesion import Lesion
from ..planning.paths import write_path_csv
from ..provenance import scenario_inputs
from ..reporting import SILENT, Reporter
from ..scenario import Scenario
from ..simulation.plants import Plant
from ..simulation.recorders import Recorder
from ..simulation.sensing import Sensor
from ..simulation.freespace_run import SweepBodyCsv
from ..simulation.sweep import SweepCsv, SweepResult, run_sweep
from .directory import OutputDirectory, write_json
from .runs import _reporter, require_outputs

__all__ = ["KNOWN_FILES", "SWEEP_FILES", "sweep", "write_sweep", "write_sweep_files",
           "write_sweep_lesion_npz"]

SWEEP_FILES = ("path.csv", "trajectory.csv", "metrics.json", "coverage.json", "lesion.npz",
               "sweep_coverage.png", "sweep_tip_error.png")
# What may be in an output directory a sweep replaces: its files, the viewer's page and,
# with collisions on, body.csv (every tick's body samples, as simulate's).
KNOWN_FILES = (*SWEEP_FILES, "viewer.html", "body.csv")


def sweep(scenario: Scenario, lesion: Lesion, *, hole: int | str = "auto", speed: float | None = None,
          out_dir: str | os.PathLike[str] | None = None, plots: bool = True, viewer: bool = True,
          progress: bool = False, plant: Plant | Callable[..., Plant] | None = None,
          sensors: Sequence[Sensor] | None = None, recorders: Sequence[Recorder] = (),
          reporter: Reporter | None = None, free_space: Lesion | None = None) -> SweepResult:
    """Run the sweep job (:func:`~rcmsnake.simulation.sweep.run_sweep`; same arguments) and
    write its outputs (:data:`SWEEP_FILES` and ``viewer.html``) to ``out_dir``, whole or not
    at all (nothing is written without it).

    Raises:
        ScenarioError, UnreachableError, InputError: nothing is written.
    """
    reporter = _reporter(progress, reporter)
    if out_dir is None:
        return run_sweep(scenario, lesion, hole=hole, speed=speed, plant=plant, sensors=sensors,
                         recorders=recorders, reporter=reporter, free_space=free_space)
    inputs: list[tuple[str, str | os.PathLike[str]]] = [*scenario_inputs(scenario), ("lesion", lesion.source)]
    if free_space is not None:
        inputs.append(("free space", free_space.source))
    outputs = OutputDirectory(out_dir, known=KNOWN_FILES, inputs=[p for _, p in inputs])
    require_outputs(plots=plots, viewer=viewer)  # before any work (silent: the CLI has said so)
    with outputs as tmp:
        log = SweepCsv(tmp / "trajectory.csv")  # every segment, with its phase and hole
        # [collision]: body.csv, every tick's shaft and body samples (as simulate writes it)
        body = SweepBodyCsv(tmp / "body.csv") if scenario.settings.collision.enabled else None
        try:
            result = run_sweep(scenario, lesion, hole=hole, speed=speed, plant=plant, sensors=sensors,
                               recorders=(log, *recorders, *([body] if body is not None else [])),
                               reporter=reporter, free_space=free_space)
        finally:
            log.finish()  # also when planning failed before the loop
            if body is not None:
                body.finish()
        if body is not None:  # metrics.json: the least clearance body.csv logged
            result.metrics["free_space"] = body.summary()
        write_sweep_files(result, tmp, plots=plots, viewer=viewer, name=Path(out_dir).resolve().name,
                          reporter=reporter, inputs=inputs)
    return replace(result, out_dir=Path(out_dir))


def write_sweep(result: SweepResult, out_dir: str | os.PathLike[str], *, plots: bool = True,
                viewer: bool = True, reporter: Reporter = SILENT,
                inputs: Iterable[tuple[str, str | os.PathLike[str]]] = ()) -> Path:
    """Write a sweep's output directory from its result alone (``trajectory.csv`` from its
    log, every segment, as streamed), whole or not at all; the JSON files' provenance names
    the lesion and the other ``inputs`` (role, path).

    Raises:
        InputError: the result's log is thinned (a very long sweep: stream it instead).
    """
    inputs = [("lesion", result.lesion.source), *inputs]
    outputs = OutputDirectory(out_dir, known=KNOWN_FILES, inputs=[p for _, p in inputs])
    require_outputs(plots=plots, viewer=viewer)
    with outputs as tmp:
        _write_sweep_csv(tmp / "trajectory.csv", result)
        write_sweep_files(result, tmp, plots=plots, viewer=viewer, name=Path(out_dir).resolve().name,
                          reporter=reporter, inputs=inputs)
    return Path(out_dir)


def _write_sweep_csv(path: Path, result: SweepResult) -> None:
    """``trajectory.csv`` of a sweep from its log (every segment), as :class:`SweepCsv` streams it."""
    from ..errors import InputError
    from ..simulation.recorders import COLUMNS

    s, ticks = result.samples, result.coverage["ticks"]
    if len(s["t_s"]) != ticks:
        raise InputError(
            f"the sweep's log holds {len(s['t_s'])} of its {ticks} ticks (thinned): its trajectory.csv "
            "must be streamed during the run (sweep(..., out_dir=...) or a SweepCsv recorder)")
    numeric = np.column_stack([s[c] for c in COLUMNS[:-1]]).tolist() if len(s["t_s"]) else []
    log = SweepCsv(path)
    try:
        for row, status, cut, hole in zip(numeric, s["status"], s["cut"].tolist(), s["hole"].tolist()):
            log.hole = hole
            log.add_row((*row, status), cut)
    finally:
        log.finish()


def write_sweep_files(result: SweepResult, directory: Path, *, plots: bool = True, viewer: bool = True,
                      name: str | None = None, reporter: Reporter = SILENT,
                      inputs: Iterable[tuple[str, str | os.PathLike[str]]] = ()) -> None:
    """``path.csv``, ``metrics.json``, ``coverage.json``, ``lesion.npz``, the figures and the
    viewer of a sweep into ``directory`` (which already holds its ``trajectory.csv``)."""
    reporter.phase("writing", "path.csv, metrics.json, coverage.json, lesion.npz")
    plans = getattr(result, "plans", (result.plan,))
    # One polyline per hole: the hole column tells them apart (simulate --path refuses more than one).
    write_path_csv(directory / "path.csv", np.vstack([p.points for p in plans]), frame="world",
                   holes=np.concatenate([np.full(len(p.points), p.hole_index) for p in plans]))
    write_json(directory / "metrics.json", result.metrics, inputs=inputs)
    write_json(directory / "coverage.json", result.coverage, inputs=inputs)
    write_sweep_lesion_npz(directory / "lesion.npz", result)
    if plots:
        from ..viz.sweep import plot_sweep_coverage, plot_sweep_tip_error

        reporter.phase("figures", "sweep_coverage.png, sweep_tip_error.png")
        plot_sweep_coverage(result, directory / "sweep_coverage.png")
        plot_sweep_tip_error(result, directory / "sweep_tip_error.png")
    if viewer:
        from ..viz.viewer import write_viewer_or_explain

        reporter.phase("viewer", "viewer.html")
        write_viewer_or_explain(directory, name=name)


def write_sweep_lesion_npz(path: Path, result: SweepResult) -> None:
    """``lesion.npz``: the mask, its affine in mm (world frame), per-voxel ``removed_at_s``,
    ``reachable``, ``cuttable``, ``component`` (each lesion voxel's part, 1.. as
    ``coverage.json``'s ``components``, 0 outside the lesion), ``segment`` (the segment
    that cut each voxel first, 1.. as ``holes_used``, 0 never cut) and, with collisions on,
    ``left_cause`` (why a voxel was left, 1.. as the keys of ``coverage.json``'s
    ``collision.left``, 0 removed or outside the lesion)."""
    affine_mm = np.array(result.lesion.affine, dtype=float)
    affine_mm[:3, :] *= 1e3
    extra: dict[str, Any] = {}
    for key in ("component", "segment", "cuttable", "left_cause"):  # None: an older rcmsnake's
        # result (left_cause: also a sweep without collisions)
        value = getattr(result, key, None)
        if value is not None:
            extra[key] = value
    with open(path, "wb") as fh:
        np.savez_compressed(fh, mask=result.lesion.mask, affine=affine_mm, frame=np.array("world"),
                            removed_at_s=result.removed_at, reachable=result.reachable, **extra)
