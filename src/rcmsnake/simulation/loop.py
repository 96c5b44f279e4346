"""Closed-loop runs: the tick loop, and the simulation job that runs it with its recorders.

A run has two phases. **Settling** brings the model's tip from the initial set-up (shaft
through the RCM, SDM straight) onto the reference's start with the reference held still;
it is not part of the statistics. **Tracking** moves the reference along at the
scenario's speed. One tick of :func:`run_loop`:

1. the reference gives the target at the end of the tick;
2. the sensors may measure the tip (the last measurement wins), the fault injector arms
   its faults;
3. the controller computes one step from its planning state;
4. the plant carries out the command;
5. the planning state for the next tick comes from the plant's prediction (encoders plus
   commands in flight: a Smith predictor);
6. every recorder sees the tick's :class:`~rcmsnake.simulation.recorders.TickRecord`,
   built from the plant's *true* state (the RCM distance is exact on it).

The parts (:class:`~rcmsnake.simulation.run.Run`) are built by
:func:`~rcmsnake.simulation.parts.build_run` from a scenario; any of them can be replaced, so
a user's plant, sensor or recorder runs through the same loop. Settling
(:mod:`~rcmsnake.simulation.settling`), the path's reachability check
(:mod:`~rcmsnake.simulation.reachability`), the metrics (:mod:`~rcmsnake.simulation.metrics`)
and the printed summary (:mod:`~rcmsnake.simulation.summary`) have their own modules; their
names stay importable from here.

:func:`run_simulation` is the *job*: a scenario (or a :class:`Run`) in, a
:class:`SimulationResult` out — metrics and the logged columns as arrays, small and
picklable, so a worker can return it. It writes no file and draws nothing; the face
(:mod:`rcmsnake.outputs`: the CLI's ``simulate``, a study's writer) writes
``trajectory.csv``, ``metrics.json``, the figures and the viewer from it. A long run's
every-tick log does not fit a result (the in-memory log is thinned beyond 20000 rows),
so the face streams ``trajectory.csv`` by passing a
:class:`~rcmsnake.simulation.recorders.TrajectoryCsv` recorder into the job.
"""

from __future__ import annotations

from collections.abc import Sequence

from ..control.compiled import geometry, state_function
from ..control.fixtures import ShaftConeFixture
from ..reporting import SILENT, Reporter
from ..scenario import Scenario
from .metrics import run_metrics
from .parts import MAX_TICKS, build_run, controller_speed_limits, make_plant
from .plants import JointCommand, Plant
from .reachability import check_reachable
from .recorders import COLUMNS, FigureSamples, Progress, Recorder, RunStatistics, TickRecord
from .result import RunSetup, SimulationResult
from .run import Run, TipReference, with_parts
from .sensing import Sensor
from .summary import run_warnings, summary
from . import tickloop
from .tickloop import loop_path

__all__ = ["COLUMNS", "MAX_TICKS", "Run", "RunSetup", "SimulationResult", "TipReference", "build_run",
           "check_reachable", "controller_speed_limits", "loop_path", "make_plant", "run_loop", "run_metrics",
           "run_simulation", "run_warnings", "standard_recorders", "summary", "with_parts"]

_SAMPLE_LIMIT = 20000  # rows kept in memory (the result's log); a streamed CSV has every row


def run_loop(run: Run, recorders: Sequence[Recorder] = ()) -> None:
    """Run the tracking phase of ``run``; every recorder sees every tick, and is closed at
    the end (also when a part raises). The common set-up runs in the compiled tick loop
    (:mod:`.tickloop`, its recorders fed in blocks; :func:`loop_path` says which loop a run
    takes), anything else tick by tick here, with the same results."""
    if tickloop.loop_path(run, recorders) == "compiled":  # the common set-up, in C (tickloop.py)
        try:
            tickloop.run_compiled(run, recorders)
        finally:
            for recorder in recorders:
                recorder.close()
        return
    controller, plant, reference, faults = run.controller, run.plant, run.reference, run.faults
    robot, dt, rcm = controller.robot, controller.dt, run.setup.hole.origin
    planning_state = state_function(robot, measured=True)  # robot.state(q, measured=True)
    state = planning_state(plant.read())
    try:
        with faults.installed(controller):
            for k in range(run.ticks):
                t = (k + 1) * dt
                target = reference.at(t)
                tags: list[str] = []
                tip = None
                for sensor in run.sensors:
                    measured = sensor.measure(k, t, plant, state, tags)
                    if measured is not None:
                        tip = measured
                faults.before_step(k, tags)
                step = controller.step(state, target, tip=tip)
                stuck = faults.cable_stuck(k, tags)
                plant.apply(JointCommand(step.q, step.dq, dt), cable_stuck=stuck)
                true_state = plant.true_state()
                q_plan = plant.predicted_q()
                if plant.robot is robot and q_plan.tolist() == step.q.tolist():
                    state = step.state  # the plant did exactly as commanded
                else:
                    state = planning_state(q_plan)
                tip_error, rcm_dist, _, _ = geometry(true_state, target, rcm, None)
                record = TickRecord(k, t, target, step, plant.read(), true_state, tip_error,
                                    rcm_dist, tuple(tags))
                for recorder in recorders:
                    recorder.record(record)
    finally:
        for recorder in recorders:
            recorder.close()


def run_simulation(scenario: Scenario, *, run: Run | None = None, plant: Plant | None = None,
                   sensors: Sequence[Sensor] | None = None, recorders: Sequence[Recorder] = (),
                   reporter: Reporter = SILENT) -> SimulationResult:
    """The simulation job: run a scenario closed loop and return its result (no files).

    Args:
        scenario: The scenario (its metrics describe it).
        run: The parts to run (default: ``build_run(scenario)``), e.g. with your plant or sensors.
        plant, sensors: Replace the run's plant / sensors (a plant should start at the
            settled configuration, ``build_run(scenario).plant.read()``).
        recorders: Extra recorders, e.g. a
            :class:`~rcmsnake.simulation.recorders.TrajectoryCsv` the face streams to disk;
            they see every tick after the standard ones and are closed at the end.
        reporter: Receives the phases (``settling``, ``simulating``) and the progress.

    Raises:
        ScenarioError / UnreachableError: the scenario cannot be run.
    """
    if run is None:
        reporter.phase("settling", "onto the path start")
        run = build_run(scenario)
    run = with_parts(run, plant=plant, sensors=sensors)
    reporter.phase("simulating", f"{run.ticks} ticks at {1.0 / run.controller.dt:g} Hz")
    stats, samples, standard = standard_recorders(run, reporter, *recorders)
    run_loop(run, standard)
    return SimulationResult(run_metrics(scenario, run, stats), samples.arrays(), RunSetup.of(run.setup))


def standard_recorders(run: Run, reporter: Reporter = SILENT, *extra: Recorder
                       ) -> tuple[RunStatistics, FigureSamples, list[Recorder]]:
    """A run's statistics, its in-memory log and their recorders: the two, any ``extra``
    ones, and the progress (to ``reporter``) last."""
    controller = run.controller
    stats = RunStatistics(run.setup.hole.origin,
                          next((f for f in controller.fixtures if isinstance(f, ShaftConeFixture)), None),
                          controller_speed_limits(controller) * controller.dt, run.plant.read(),
                          radius=run.setup.radius)
    samples = FigureSamples(_SAMPLE_LIMIT)
    recorders: list[Recorder] = [stats, samples, *extra]
    if reporter is not SILENT:
        recorders.append(Progress(run.ticks, reporter))
    return stats, samples, recorders
