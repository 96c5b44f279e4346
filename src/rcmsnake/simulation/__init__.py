"""Closed-loop simulation: the tick loop, the parts that plug into it, and its jobs.

- ``loop``: :func:`run_loop` (one tick: reference, sensors, controller, plant, recorders)
  and :func:`run_simulation` (the job: a scenario or a Run in, a picklable
  :class:`SimulationResult` out, no files; ``result``);
- ``run``: :class:`Run`, the parts of a run; ``parts``: :func:`build_run`, the part
  factory (from a scenario's settings); ``settling``: onto the path start;
  ``reachability``: the path's static check; ``summary``: the printed summary;
- ``plants``: the :class:`Plant` protocol, :class:`KinematicPlant`, the data SDM;
- ``mujoco_plant``: :class:`MujocoPlant`, the arm's dynamics on MuJoCo (extra ``[mujoco]``);
- ``sensing``: the tip sensor and x-ray registration; ``faults``: fault injection;
- ``recorders``: the trajectory CSV (passed in by the face), run statistics, the in-memory
  log, progress; ``metrics``: streaming statistics and a run's ``metrics.json`` figures;
- ``sweep``: :func:`run_sweep`, the sweep job.

This package writes no file and draws nothing: :mod:`rcmsnake.outputs` does.
"""

from .faults import FaultInjector
from .loop import run_loop, run_simulation
from .mujoco_plant import MujocoPlant, MujocoSettings
from .parts import build_run, make_plant
from .plants import DataSDM, JointCommand, KinematicPlant, Plant
from .reachability import check_reachable
from .recorders import COLUMNS, FigureSamples, Progress, Recorder, RunStatistics, TickRecord, TrajectoryCsv
from .result import RunSetup, SimulationResult
from .run import Run
from .sensing import Sensor, TipSensor, XraySensor

__all__ = [
    "COLUMNS", "DataSDM", "FaultInjector", "FigureSamples", "JointCommand", "KinematicPlant",
    "MujocoPlant", "MujocoSettings", "Plant", "Progress", "Recorder", "Run", "RunSetup",
    "RunStatistics", "Sensor", "SimulationResult", "TickRecord", "TipSensor", "TrajectoryCsv",
    "XraySensor", "build_run", "check_reachable", "make_plant", "run_loop", "run_simulation",
]
