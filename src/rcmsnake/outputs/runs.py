"""The face of a closed-loop run: its files, figures and viewer, and :func:`simulate`.

The job (:func:`rcmsnake.simulation.loop.run_simulation`) returns a
:class:`~rcmsnake.simulation.loop.SimulationResult` and writes nothing; this module
writes it:

- :func:`simulate` runs the job into an :class:`~.directory.OutputDirectory`, streaming
  ``trajectory.csv`` through a :class:`~rcmsnake.simulation.recorders.TrajectoryCsv`
  recorder (every tick, constant memory: also a 10^6-tick run), then writes
  ``metrics.json``, the figures and the viewer (:func:`write_outputs`);
- :func:`write_simulation` writes a result that came back from elsewhere (a worker): its
  ``trajectory.csv`` from the result's log, which holds every tick up to 20000 ticks.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..provenance import scenario_inputs
from ..reporting import SILENT, Reporter
from ..scenario import Scenario
from ..simulation.freespace_run import body_recorders
from ..simulation.loop import run_simulation
from ..simulation.parts import build_run
from ..simulation.plants import Plant
from ..simulation.recorders import COLUMNS, Recorder, TrajectoryCsv
from ..simulation.result import SimulationResult
from ..simulation.run import Run
from ..simulation.sensing import Sensor
from .directory import OutputDirectory, write_json

__all__ = ["OUTPUT_FILES", "require_outputs", "simulate", "write_figures", "write_outputs",
           "write_simulation", "write_trajectory_csv"]

OUTPUT_FILES = ("trajectory.csv", "metrics.json", "fig7_tracking.png", "fig8_configurations.png",
                "tip_error.png", "viewer.html", "body.csv")
"""The files of a run's output directory."""


def simulate(scenario: Scenario, *, out_dir: str | os.PathLike[str] | None = None, plots: bool = True,
             viewer: bool = True, progress: bool = False, run: Run | None = None, plant: Plant | None = None,
             sensors: Sequence[Sensor] | None = None, recorders: Sequence[Recorder] = (),
             reporter: Reporter | None = None) -> SimulationResult:
    """Run a scenario (the job :func:`~rcmsnake.simulation.loop.run_simulation`) and write
    ``trajectory.csv``, ``metrics.json``, the figures (``plots``) and the interactive
    ``viewer.html`` (``viewer``) to ``out_dir`` (nothing is written without it).

    Args:
        run, plant, sensors, recorders: Your parts (see ``run_simulation``): a run with
            them gets the same outputs as a scenario's.
        progress: Show the phases and a progress bar on stderr (or pass ``reporter``).

    Raises:
        ScenarioError / UnreachableError: the scenario cannot be run (nothing written).
    """
    reporter = _reporter(progress, reporter)
    if out_dir is None:
        return run_simulation(scenario, run=run, plant=plant, sensors=sensors, recorders=recorders,
                              reporter=reporter)
    physics = ("mujoco",) if scenario.settings.plant.arm == "mujoco" else ()
    # every missing extra, in one message, before the run
    require_outputs(plots=plots, viewer=viewer, parts=physics, reporter=reporter)
    if run is None:  # a scenario that cannot be run is refused before out_dir is looked at
        reporter.phase("settling", "onto the path start")
        run = build_run(scenario)
    inputs = scenario_inputs(scenario)
    outputs = OutputDirectory(out_dir, known=OUTPUT_FILES, inputs=[p for _, p in inputs])
    with outputs as tmp:
        log = TrajectoryCsv(tmp / "trajectory.csv")
        body = body_recorders(run.controller, tmp)  # body.csv with a free-space fixture
        try:
            result = run_simulation(scenario, run=run, plant=plant, sensors=sensors,
                                    recorders=(log, *body, *recorders), reporter=reporter)
        finally:
            log.close()  # also when the run failed before its loop
            for b in body:
                b.close()
        for b in body:  # metrics.json: the least clearance body.csv logged
            result.metrics["free_space"] = b.summary()
        write_outputs(result, tmp, plots=plots, viewer=viewer, name=Path(out_dir).resolve().name,
                      reporter=reporter, inputs=inputs)
    return replace(result, out_dir=Path(out_dir))


def write_simulation(result: SimulationResult, out_dir: str | os.PathLike[str], *, plots: bool = True,
                     viewer: bool = True, reporter: Reporter = SILENT,
                     inputs: Iterable[tuple[str, str | os.PathLike[str]]] = ()) -> Path:
    """Write a run's output directory from its result alone, whole or not at all
    (``metrics.json``'s provenance names the ``inputs``, (role, path), e.g.
    ``provenance.scenario_inputs(scenario)``).

    Raises:
        InputError: the result's log was thinned (a run of more than 20000 ticks): stream
            its ``trajectory.csv`` instead (``simulate(..., out_dir=...)``).
        ScenarioError: ``out_dir`` cannot be replaced (see OutputDirectory).
    """
    require_outputs(plots=plots, viewer=viewer)
    inputs = list(inputs)
    with OutputDirectory(out_dir, known=OUTPUT_FILES, inputs=[p for _, p in inputs]) as tmp:
        write_trajectory_csv(tmp / "trajectory.csv", result.samples, result.metrics["ticks"])
        write_outputs(result, tmp, plots=plots, viewer=viewer, name=Path(out_dir).resolve().name,
                      reporter=reporter, inputs=inputs)
    return Path(out_dir)


def write_trajectory_csv(path: Path, samples: dict[str, Any], ticks: int) -> None:
    """``trajectory.csv`` from a result's log (``samples`` of a run of ``ticks`` ticks), as
    the streaming recorder writes it.

    Raises:
        InputError: the log does not hold every tick.
    """
    s = samples
    if len(s["t_s"]) != ticks:
        raise InputError(
            f"the run's log holds {len(s['t_s'])} of its {ticks} ticks (thinned): its trajectory.csv "
            "must be streamed during the run (simulate(..., out_dir=...) or a TrajectoryCsv recorder)")
    numeric = np.column_stack([s[c] for c in COLUMNS[:-1]]).tolist() if len(s["t_s"]) else []
    csv = TrajectoryCsv(path)
    try:
        for row, status in zip(numeric, s["status"]):
            csv.add_row((*row, status))
    finally:
        csv.close()


def write_outputs(result: SimulationResult, directory: Path, *, plots: bool = True,
                  viewer: bool = False, name: str | None = None, reporter: Reporter = SILENT,
                  inputs: Iterable[tuple[str, str | os.PathLike[str]]] = ()) -> None:
    """Write ``metrics.json`` (its provenance naming the ``inputs``, (role, path)) and
    (optionally) the figures and the viewer (titled ``name``; without three.js, a line on
    stderr says how to get it) of a run into ``directory`` (which already holds its
    ``trajectory.csv``)."""
    reporter.phase("writing", "metrics.json")
    write_json(directory / "metrics.json", result.metrics, inputs=inputs)
    if plots:
        reporter.phase("figures", "fig7_tracking.png, fig8_configurations.png, tip_error.png")
        write_figures(result, directory)
    if viewer:
        from ..viz.viewer import write_viewer_or_explain

        reporter.phase("viewer", "viewer.html")
        write_viewer_or_explain(directory, name=name)


def write_figures(result: SimulationResult, directory: Path) -> None:
    """Fig. 7, Fig. 8 and the tip-error figure of a run."""
    from ..viz.figures import plot_configurations, plot_tip_error, plot_tracking

    s = result.samples
    setup = result.setup
    rcm = setup.hole.origin
    plot_tracking(s, setup.path_world * 1e3, directory / "fig7_tracking.png", rcm_mm=rcm * 1e3)
    qs = s["q"]
    if len(qs):
        picks = np.unique(np.linspace(0, len(qs) - 1, 5).round().astype(int))
        plot_configurations(setup.robot, qs[picks], directory / "fig8_configurations.png", rcm=rcm,
                            hole_axis=setup.hole.axis, radius=setup.radius, path_m=setup.path_world)
    plot_tip_error(s, directory / "tip_error.png", rcm_radius_mm=setup.radius * 1e3)


def require_outputs(*, plots: bool, viewer: bool, parts: Iterable[str] = (),
                    reporter: Reporter = SILENT) -> None:
    """Check, before a run, that the figures', the viewer's and any other ``parts``'
    packages are installed: one error names every missing one (:func:`rcmsnake.extras.require`).
    three.js is not needed here: a run that cannot get it writes all but the viewer."""
    from ..extras import require

    parts = tuple(parts)
    if plots or viewer:
        names = [name for name, wanted in (("matplotlib", plots), ("the viewer's packages", viewer))
                 if wanted]
        reporter.phase("checking", " and ".join(names))
    require(*(("figures",) if plots else ()), *(("viewer",) if viewer else ()), *parts)
    if viewer:  # the packages are there: check that the arm meshes are in them
        from ..viz.viewer import require_viewer

        require_viewer()


def _reporter(progress: bool, reporter: Reporter | None) -> Reporter:
    if reporter is not None:
        return reporter
    if progress:
        from .feedback import StderrReporter

        return StderrReporter()
    return SILENT
