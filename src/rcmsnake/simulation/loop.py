"""Closed-loop runs: the tick loop, and ``simulate``, which builds its parts from a scenario.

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

The parts are built by :func:`build_run` from a scenario; any of them can be replaced, so
a user's plant, sensor or recorder runs through the same loop.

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

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ..calibration.fit import read_calibration_csv
from ..control.compiled import geometry, state_function
from ..control.controller import Controller
from ..control.fixtures import JointVelocityLimits, ShaftConeFixture
from ..errors import ScenarioError, UnreachableError
from ..kinematics.robot import CoupledRobot
from ..planning.paths import HoleFrame, Reference
from ..planning.workspace import out_of_reach_hint, unreachable_points
from ..reporting import SILENT, Reporter
from ..scenario import Scenario, Setup
from .faults import FaultInjector
from .metrics import comparison_table
from .plants import DataSDM, JointCommand, KinematicPlant, Plant
from .recorders import COLUMNS, FigureSamples, Progress, Recorder, RunStatistics, TickRecord
from .sensing import Sensor, TipSensor, XraySensor

__all__ = ["COLUMNS", "Run", "RunSetup", "SimulationResult", "build_run", "check_reachable",
           "run_loop", "run_simulation", "summary"]

_SAMPLE_LIMIT = 20000  # rows kept in memory (the result's log); a streamed CSV has every row
_SETTLE_TOLERANCE = 1e-6  # [m]
MAX_TICKS = 100_000_000  # ~9 days at 125 Hz


class TipReference(Protocol):
    """Where the tip should be: ``at(t)`` [m] for t in [0, duration] [s]; ``points`` (N, 3)
    the path's vertices (figures, reachability), ``length`` [m]."""

    # Read-only (properties): a Reference exposes them so, and nothing here assigns them.
    @property
    def points(self) -> np.ndarray: ...
    @property
    def length(self) -> float: ...
    @property
    def duration(self) -> float: ...

    def at(self, t: float) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class RunSetup:
    """The set-up of a run as a plain value: what the figures and the viewer need of it.

    :class:`~rcmsnake.scenario.Setup` without its controller (whose solver callbacks and
    compiled kernel do not pickle), plus the control period.

    Attributes:
        robot: The controller's robot model.
        hole: The hole frame (RCM point, axis); radius: its tolerance epsilon [m].
        q0: The set-up's initial configuration; path_world: the scenario's path (N, 3) [m];
        path_lines: its file's line numbers (or None); speed: [m/s]; dt: control period [s].
    """

    robot: CoupledRobot
    hole: HoleFrame
    radius: float
    q0: np.ndarray
    path_world: np.ndarray
    path_lines: list[int] | None
    speed: float
    dt: float

    @classmethod
    def of(cls, setup: Setup) -> RunSetup:
        return cls(setup.robot, setup.hole, setup.radius, setup.q0, setup.path_world, setup.path_lines,
                   setup.speed, setup.controller.dt)


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """What a run produced: plain values that pickle (a job's result).

    Attributes:
        metrics: The figures of ``metrics.json``.
        samples: The logged columns (every row, or an evenly thinned subset of at most
            20000 rows on very long runs), numeric columns as arrays, ``status`` as a list.
        setup: The robot, hole and path of the run (:class:`RunSetup`).
        out_dir: Where the outputs were written (None if not written).
    """

    metrics: dict[str, Any]
    samples: dict[str, Any]
    setup: RunSetup
    out_dir: Path | None = None

    @property
    def complete_log(self) -> bool:
        """``samples`` holds every tick (so ``trajectory.csv`` can be written from it)."""
        return len(self.samples["t_s"]) == self.metrics["ticks"]


@dataclass(eq=False)
class Run:
    """The parts of one closed-loop run (see the module docstring); replace any of them.

    Attributes:
        setup: Robot model, controller, hole and path of the scenario.
        plant: What the commands drive.
        reference: The tip reference of the tracking phase.
        ticks: Control ticks of the tracking phase.
        sensors: Tip sensors, in priority order (the last measurement of a tick wins).
        faults: Fault injection (none by default).
        settle_ticks: Ticks the settling phase took.
    """

    setup: Setup
    plant: Plant
    reference: TipReference
    ticks: int
    sensors: Sequence[Sensor] = ()
    faults: FaultInjector = field(default_factory=FaultInjector)
    settle_ticks: int = 0

    @property
    def controller(self) -> Controller:
        return self.setup.controller


def run_loop(run: Run, recorders: Sequence[Recorder] = ()) -> None:
    """Run the tracking phase of ``run``; every recorder sees every tick, and is closed at
    the end (also when a part raises)."""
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


def build_run(scenario: Scenario, *, reference: TipReference | None = None,
              setup: Setup | None = None) -> Run:
    """The parts of a scenario's run, settled onto the reference's start.

    Args:
        scenario: The scenario.
        reference: The tip reference (default: the scenario's path at its speed).
        setup: ``scenario.build()`` if already built.

    Raises:
        ScenarioError / UnreachableError: the scenario cannot be run.
    """
    setup = scenario.build() if setup is None else setup
    d = scenario.data
    if reference is None:
        check_reachable(scenario, setup)
        reference = Reference(setup.path_world, setup.speed)
    else:  # the scenario's own path was checked by build()
        scenario.check_run_length(reference.duration, "the tip reference")
    controller = setup.controller
    dt = controller.dt
    ticks = _tick_count(reference.duration / dt,
                        f"{scenario.origin}: the path's duration (length / path.speed_mm_s)")
    settle_max = _tick_count(d["path"]["settle_max_s"] / dt, f"{scenario.origin}: path.settle_max_s")
    q_start, settle_ticks = _settle(controller, setup.q0, reference.at(0.0), settle_max)
    plant = make_plant(scenario, setup, q_start)
    faults = FaultInjector.from_scenario(d["faults"])
    sensors: list[Sensor] = []
    sensing = d["sensing"]
    if sensing["xray_period_s"] > 0:  # before the tip sensor: a tip measurement wins
        rng = np.random.default_rng(d["plant"]["seed"] + 2)
        sensors.append(XraySensor(sensing["xray_period_s"], sensing["xray_latency_s"],
                                  sensing["xray_error_mm"] * 1e-3, sensing["gate_mm"] * 1e-3, rng, dt,
                                  bias_prior=sensing["xray_bias_prior_mm"] * 1e-3,
                                  backlash_prior=sensing["xray_backlash_prior_mm"] * 1e-3))
    if sensing["tip_sensor"]:
        rng = np.random.default_rng(d["plant"]["seed"] + 1)
        sensors.append(TipSensor(sensing["tip_noise_mm"] * 1e-3, sensing["gate_mm"] * 1e-3, rng, faults))
    return Run(setup, plant, reference, ticks, tuple(sensors), faults, settle_ticks)


def make_plant(scenario: Scenario, setup: Setup, q_start: np.ndarray) -> Plant:
    """The scenario's plant (``[plant]``), starting at ``q_start``."""
    pl = scenario.data["plant"]
    common = dict(speed_limits=controller_speed_limits(setup.controller), dt=setup.controller.dt,
                  backlash=pl["backlash_mm"] * 1e-3, joint_noise=pl["joint_noise_rad"],
                  cable_noise=pl["cable_noise_mm"] * 1e-3, lag_ticks=pl["lag_ticks"], seed=pl["seed"])
    robot = _plant_robot(scenario, setup.robot)
    if pl["arm"] == "mujoco":
        from .mujoco_plant import MujocoPlant, MujocoSettings

        return MujocoPlant(robot, q_start, settings=MujocoSettings.from_table(pl["mujoco"]), **common)
    return KinematicPlant(robot, q_start, **common)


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


def with_parts(run: Run, *, plant: Plant | Callable[[Run], Plant] | None = None,
               sensors: Sequence[Sensor] | None = None) -> Run:
    """``run`` with its plant and / or sensors replaced (None keeps the run's).

    ``plant`` may be a function of the run returning the plant, for runs whose start the
    caller does not know in advance (a sweep starts at its plan's first configuration).
    """
    if plant is not None:
        part: Plant = plant(run) if callable(plant) and not hasattr(plant, "apply") else plant  # type: ignore[assignment]
        run = replace(run, plant=part)
    if sensors is not None:
        run = replace(run, sensors=tuple(sensors))
    return run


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


def run_metrics(scenario: Scenario, run: Run, stats: RunStatistics) -> dict[str, Any]:
    """``metrics.json``: the run's statistics and its set-up."""
    setup, d = run.setup, scenario.data
    rcm = setup.hole.origin
    m = stats.metrics()
    m["rcm_radius_mm"] = setup.radius * 1e3
    m.update(
        ticks=run.ticks, settle_ticks=run.settle_ticks, control_rate_hz=1.0 / run.controller.dt,
        path_kind=d["path"]["kind"], path_length_mm=run.reference.length * 1e3,
        duration_s=run.ticks * run.controller.dt, rcm_point_mm=(rcm * 1e3).tolist(),
        hole_axis=setup.hole.axis.tolist(), tool_length_mm=setup.robot.tool_length * 1e3,
        arm=setup.robot.arm.name, sdm_calibration=d["robot"]["sdm_calibration"],
        plant=d["plant"]["model"], solver=run.controller.solver_name, scenario=d,
    )
    plant_metrics = getattr(run.plant, "metrics", None)
    if callable(plant_metrics):  # a plant's own figures, e.g. the MuJoCo arm's physics time
        m["plant_arm"] = plant_metrics()
    return m


def controller_speed_limits(controller: Controller) -> np.ndarray:
    """The speed limits [rad/s x6, m/s] of the controller's velocity fixture (inf if none)."""
    for f in controller.fixtures:
        if isinstance(f, JointVelocityLimits):
            return np.array(f.speeds)
    return np.full(7, np.inf)


def _tick_count(periods: float, what: str) -> int:
    """``ceil(periods)`` (at least 1), refusing a run too long to be meant."""
    if not math.isfinite(periods) or periods > MAX_TICKS:
        raise ScenarioError(
            f"{what} at control.rate_hz makes {periods:.3g} control ticks (at most "
            f"{MAX_TICKS:.0e}): check the units of the speed, the rate and the path"
        )
    return max(1, int(math.ceil(periods)))


def _plant_robot(scenario: Scenario, robot: CoupledRobot) -> CoupledRobot:
    if scenario.data["plant"]["model"] == "controller":
        return robot
    name = scenario.data["plant"]["calibration_csv"]
    if name == "default":
        with resources.as_file(resources.files("rcmsnake") / "data/sdm_calibration.csv") as p:
            data = read_calibration_csv(p)
    else:
        data = read_calibration_csv(name)
    return CoupledRobot(robot.arm, DataSDM(data), robot.tool_length, robot.roll)


def check_reachable(scenario: Scenario, setup: Setup) -> None:
    """Raise UnreachableError naming the first path point the SDM cannot reach."""
    d = scenario.data
    cone = math.radians(d["fixtures"]["cone_max_deg"])
    points_hole = setup.hole.to_hole(setup.path_world)

    def unreachable(points: np.ndarray) -> np.ndarray:
        return unreachable_points(
            setup.robot.sdm, points, min_depth=d["insertion"]["min_depth_mm"] * 1e-3,
            max_depth=d["insertion"]["max_depth_mm"] * 1e-3, cone=cone, radius=setup.radius,
            cable_lo=d["fixtures"]["cable_min_mm"] * 1e-3, cable_hi=d["fixtures"]["cable_max_mm"] * 1e-3,
        )

    bad = unreachable(points_hole)
    if bad.size:
        i = int(bad[0])
        p = np.round(points_hole[i] * 1e3, 2).tolist()
        path = d["path"]
        if setup.path_lines is not None:
            where = f"{path['file']}: line {setup.path_lines[i]}"
        else:
            where = f"{scenario.origin}: built-in path '{path['kind']}', point {i + 1}"
        raise UnreachableError(
            f"{where}: point {p} mm (hole frame) cannot be reached by the SDM through the hole (insertion "
            f"{d['insertion']['min_depth_mm']}-{d['insertion']['max_depth_mm']} mm, cone "
            f"{d['fixtures']['cone_max_deg']} deg); {bad.size} of {len(points_hole)} points are "
            "out of reach" + (out_of_reach_hint(setup.path_world, setup.hole, setup.path_frame,
                                                lambda p: 1.0 - unreachable(p).size / len(p),
                                                option="--path-frame")
                              if bad.size == len(points_hole) else "")
        )


def _settle(controller: Controller, q0: np.ndarray, target: np.ndarray,
            max_ticks: int) -> tuple[np.ndarray, int]:
    state = controller.robot.state(q0)
    for k in range(max_ticks):
        result = controller.step(state, target)
        state = result.state
        if result.held:
            raise UnreachableError(
                f"settling onto the path start stopped at tick {k}: {result.status.value} "
                f"({result.message})"
            )
        if float(np.linalg.norm(state.tip - target)) < _SETTLE_TOLERANCE:
            return state.q, k + 1
    err = float(np.linalg.norm(state.tip - target)) * 1e3
    raise UnreachableError(
        f"the tip cannot reach the path start {np.round(target * 1e3, 2).tolist()} mm within "
        f"{max_ticks} ticks under the fixtures (still {err:.3f} mm away)"
    )


def summary(result: SimulationResult) -> str:
    """The printed summary: this run beside the paper."""
    m = result.metrics
    head = (f"{m['arm']} + SDM, path '{m['path_kind']}' ({m['path_length_mm']:.0f} mm, "
            f"{m['duration_s']:.1f} s at {m['control_rate_hz']:.0f} Hz, {m['ticks']} ticks), "
            f"plant: {m['plant']}")
    if "plant_arm" in m:
        arm = m["plant_arm"]
        head += f", arm: {arm['arm']} (physics {arm['physics_time_median_us']:.0f} us/tick)"
    return head + "\n" + comparison_table(m, m["path_kind"]) + run_warnings(m)


def run_warnings(m: dict[str, Any]) -> str:
    """Lines that flag a run whose plant left the RCM tolerance or needed recovery steps
    (empty when neither happened)."""
    lines = []
    if m.get("rcm_exceeded_ticks"):
        lines.append(f"WARNING: the plant's shaft left the RCM tolerance (epsilon {m['rcm_radius_mm']:g} mm) "
                     f"on {m['rcm_exceeded_ticks']} ticks, up to {m['rcm_dist_max_mm']:.3f} mm")
    recovery = m.get("status_counts", {}).get("recovery", 0)
    if recovery:
        lines.append(f"WARNING: {recovery} ticks were recovery steps (the state was outside a fixture)")
    return "".join("\n" + line for line in lines)
