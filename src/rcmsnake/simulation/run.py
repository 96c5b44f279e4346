"""The parts of one closed-loop run (:class:`Run`) and the tip reference it follows.

A run is a value of replaceable parts -- set-up, plant, reference, sensors, faults -- that
:func:`~rcmsnake.simulation.loop.run_loop` ticks; :func:`~rcmsnake.simulation.parts.build_run`
builds one from a scenario, :func:`with_parts` swaps a plant or the sensors.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from ..control.controller import Controller
from ..scenario import Setup
from .faults import FaultInjector
from .plants import Plant
from .sensing import Sensor

__all__ = ["Run", "TipReference", "with_parts"]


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
