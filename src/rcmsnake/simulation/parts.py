"""The part factory: a scenario's :class:`~rcmsnake.simulation.run.Run` -- plant, sensors,
faults and the tip reference, settled onto the reference's start -- from its settings."""

from __future__ import annotations

import math
from importlib import resources
from typing import Any

import numpy as np

from ..calibration.fit import read_calibration_csv
from ..control.controller import Controller
from ..control.fixtures import JointVelocityLimits
from ..errors import ScenarioError
from ..kinematics.robot import CoupledRobot
from ..planning.paths import Reference
from ..scenario import Scenario, Setup
from .faults import FaultInjector
from .freespace_run import with_free_space
from .plants import DataSDM, KinematicPlant, Plant
from .reachability import check_reachable
from .run import Run, TipReference
from .sensing import Sensor, TipSensor, XraySensor
from .settling import settle

__all__ = ["MAX_TICKS", "build_run", "controller_speed_limits", "make_plant"]

MAX_TICKS = 100_000_000  # ~9 days at 125 Hz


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
    if setup is None:  # [collision]: the free-space fixture (simulation/freespace_run.py)
        setup = with_free_space(scenario, scenario.build())
    st = scenario.settings
    if reference is None:
        check_reachable(scenario, setup)
        reference = Reference(setup.path_world, setup.speed)
    else:  # the scenario's own path was checked by build()
        scenario.check_run_length(reference.duration, "the tip reference")
    controller = setup.controller
    dt = controller.dt
    ticks = _tick_count(reference.duration / dt,
                        f"{scenario.origin}: the path's duration (length / path.speed_mm_s)")
    settle_max = _tick_count(st.path.settle_max / dt, f"{scenario.origin}: path.settle_max_s")
    q_start, settle_ticks = settle(controller, setup.q0, reference.at(0.0), settle_max)
    plant = make_plant(scenario, setup, q_start)
    faults = FaultInjector.from_settings(st.faults)
    sensors: list[Sensor] = []
    sensing = st.sensing
    if sensing.xray_period > 0:  # before the tip sensor: a tip measurement wins
        rng = np.random.default_rng(st.plant.seed + 2)
        sensors.append(XraySensor(sensing.xray_period, sensing.xray_latency, sensing.xray_error,
                                  sensing.gate, rng, dt, bias_prior=sensing.xray_bias_prior,
                                  backlash_prior=sensing.xray_backlash_prior))
    if sensing.tip_sensor:
        rng = np.random.default_rng(st.plant.seed + 1)
        sensors.append(TipSensor(sensing.tip_noise, sensing.gate, rng, faults))
    return Run(setup, plant, reference, ticks, tuple(sensors), faults, settle_ticks)


def make_plant(scenario: Scenario, setup: Setup, q_start: np.ndarray) -> Plant:
    """The scenario's plant (``[plant]``), starting at ``q_start``."""
    pl = scenario.settings.plant
    common: dict[str, Any] = dict(
        speed_limits=controller_speed_limits(setup.controller), dt=setup.controller.dt,
        backlash=pl.backlash, joint_noise=pl.joint_noise, cable_noise=pl.cable_noise,
        lag_ticks=pl.lag_ticks, seed=pl.seed)
    robot = _plant_robot(scenario, setup.robot)
    if pl.arm == "mujoco":
        from .mujoco_plant import MujocoPlant

        return MujocoPlant(robot, q_start, settings=pl.mujoco, **common)
    return KinematicPlant(robot, q_start, **common)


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
    if scenario.settings.plant.model == "controller":
        return robot
    name = scenario.settings.plant.calibration_csv
    if name == "default":
        with resources.as_file(resources.files("rcmsnake") / "data/sdm_calibration.csv") as p:
            data = read_calibration_csv(p)
    else:
        data = read_calibration_csv(name)
    return CoupledRobot(robot.arm, DataSDM(data), robot.tool_length, robot.roll)
