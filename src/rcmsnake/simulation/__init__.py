"""Closed-loop simulation: the tick loop, the parts that plug into it, and its jobs.

- ``loop``: :func:`run_loop` (one tick: reference, sensors, controller, plant, recorders),
  :func:`build_run` (the parts from a scenario) and :func:`run_simulation` (the job: a
  scenario or a Run in, a picklable :class:`SimulationResult` out, no files);
- ``plants``: the :class:`Plant` protocol, :class:`KinematicPlant`, the data SDM;
- ``mujoco_plant``: :class:`MujocoPlant`, the arm's dynamics on MuJoCo (extra ``[mujoco]``);
- ``sensing``: the tip sensor and x-ray registration; ``faults``: fault injection;
- ``recorders``: the trajectory CSV (passed in by the face), run statistics, the in-memory
  log, progress; ``metrics``: streaming statistics;
- ``sweep``: :func:`run_sweep`, the sweep job.

This package writes no file and draws nothing: :mod:`rcmsnake.outputs` does.
"""

from .faults import FaultInjector
from .loop import (
    COLUMNS,
    Run,
    RunSetup,
    SimulationResult,
    build_run,
    check_reachable,
    make_plant,
    run_loop,
    run_simulation,
)
from .mujoco_plant import MujocoPlant, MujocoSettings
from .plants import DataSDM, JointCommand, KinematicPlant, Plant
from .recorders import FigureSamples, Progress, Recorder, RunStatistics, TickRecord, TrajectoryCsv
from .sensing import Sensor, TipSensor, XraySensor

__all__ = [
    "COLUMNS", "DataSDM", "FaultInjector", "FigureSamples", "JointCommand", "KinematicPlant",
    "MujocoPlant", "MujocoSettings", "Plant", "Progress", "Recorder", "Run", "RunSetup",
    "RunStatistics", "Sensor", "SimulationResult", "TickRecord", "TipSensor", "TrajectoryCsv",
    "XraySensor", "build_run", "check_reachable", "make_plant", "run_loop", "run_simulation",
]
