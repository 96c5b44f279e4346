"""Fault injection, configured from the scenario's ``[faults]``: one part of the run loop.

Three kinds, each on chosen control ticks:

- **solver outages**: the QP backend reports failure (the controller must hold);
- **sensor jumps**: the tip measurement jumps by ``sensor_jump_mm`` in a random direction
  (the sensor's gate must reject it);
- **a stuck cable**: the plant's cable does not move although commanded.

The loop asks the injector at fixed points of a tick; each fault that fires is tagged in
that tick's status (``ok+solver_fault``, ...).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import numpy as np

from ..control.controller import Controller
from ..control.solvers import QPSolution

if TYPE_CHECKING:  # pragma: no cover
    from ..scenario.settings import FaultSettings

__all__ = ["FaultInjector"]


def _failing_solver(P, c, G, h, lb, ub) -> QPSolution:
    """A QP backend that always reports failure (an injected outage)."""
    return QPSolution(None, False, "injected solver failure", 0.0)


class FaultInjector:
    """Which faults fire on which tick.

    Args:
        solver_fail_ticks: Ticks on which the QP backend fails.
        sensor_jump_ticks: Ticks on which the tip measurement jumps.
        sensor_jump: Size of a jump [m].
        cable_stick_ticks: ``[start, stop)`` tick ranges in which the cable is stuck.
    """

    def __init__(self, *, solver_fail_ticks: Sequence[int] = (), sensor_jump_ticks: Sequence[int] = (),
                 sensor_jump: float = 0.0, cable_stick_ticks: Sequence[Sequence[int]] = ()) -> None:
        self.solver_fail_ticks = frozenset(solver_fail_ticks)
        self.sensor_jump_ticks = frozenset(sensor_jump_ticks)
        self.sensor_jump_size = float(sensor_jump)
        self.cable_stick_ticks = tuple((int(a), int(b)) for a, b in cable_stick_ticks)
        self._controller: Controller | None = None
        self._backend: Any = None

    @classmethod
    def from_settings(cls, faults: FaultSettings) -> FaultInjector:
        """From a scenario's ``settings.faults`` (its values checked with the scenario)."""
        return cls(solver_fail_ticks=faults.solver_fail_ticks, sensor_jump_ticks=faults.sensor_jump_ticks,
                   sensor_jump=faults.sensor_jump, cable_stick_ticks=faults.cable_stick_ticks)

    @contextmanager
    def installed(self, controller: Controller) -> Iterator[None]:
        """Let :meth:`before_step` swap ``controller.backend`` for a failing one on outage
        ticks, for the duration of a run; the backend is restored afterwards. (Only outage
        ticks run with a replaced backend, so the others keep the compiled step.)"""
        self._controller = controller
        self._backend = controller.backend
        try:
            yield
        finally:
            if controller.backend is not self._backend:
                controller.backend = self._backend
            self._controller = self._backend = None

    def before_step(self, k: int, tags: list[str]) -> None:
        """Arm this tick's solver outage, if any."""
        fail = k in self.solver_fail_ticks
        controller = self._controller
        if controller is not None:
            wanted = _failing_solver if fail else self._backend
            if controller.backend is not wanted:
                controller.backend = wanted
        if fail:
            tags.append("solver_fault")

    def sensor_jump(self, k: int, rng: np.random.Generator) -> np.ndarray | None:
        """This tick's jump of a tip measurement [m], drawn from the sensor's generator."""
        if k not in self.sensor_jump_ticks:
            return None
        jump = rng.normal(size=3)
        return jump / np.linalg.norm(jump) * self.sensor_jump_size

    def cable_stuck(self, k: int, tags: list[str]) -> bool:
        """Is the plant's cable stuck this tick?"""
        stuck = bool(self.cable_stick_ticks) and any(a <= k < b for a, b in self.cable_stick_ticks)
        if stuck:
            tags.append("cable_stuck")
        return stuck
