"""What a simulation job returns: :class:`SimulationResult` and the run's set-up as a plain
value (:class:`RunSetup`), both picklable, so a worker can send them back."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..kinematics.robot import CoupledRobot
from ..planning.paths import HoleFrame
from ..scenario import Setup

__all__ = ["RunSetup", "SimulationResult"]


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
