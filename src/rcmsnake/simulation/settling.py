"""Settling: the phase before tracking, which brings the model's tip from the initial
set-up (shaft through the RCM, SDM straight) onto the reference's start, the reference held
still. It is not part of a run's statistics."""

from __future__ import annotations

import numpy as np

from ..control.controller import Controller
from ..errors import UnreachableError

__all__ = ["SETTLE_TOLERANCE", "settle"]

SETTLE_TOLERANCE = 1e-6  # [m] the tip this close to the path start is settled


def settle(controller: Controller, q0: np.ndarray, target: np.ndarray,
           max_ticks: int) -> tuple[np.ndarray, int]:
    """Step ``controller`` from ``q0`` with ``target`` held until the tip is within
    :data:`SETTLE_TOLERANCE` of it: the settled configuration and the ticks it took.

    Raises:
        UnreachableError: a step held, or the tip is still away after ``max_ticks``.
    """
    state = controller.robot.state(q0)
    for k in range(max_ticks):
        result = controller.step(state, target)
        state = result.state
        if result.held:
            raise UnreachableError(
                f"settling onto the path start stopped at tick {k}: {result.status.value} "
                f"({result.message})"
            )
        if float(np.linalg.norm(state.tip - target)) < SETTLE_TOLERANCE:
            return state.q, k + 1
    err = float(np.linalg.norm(state.tip - target)) * 1e3
    raise UnreachableError(
        f"the tip cannot reach the path start {np.round(target * 1e3, 2).tolist()} mm within "
        f"{max_ticks} ticks under the fixtures (still {err:.3f} mm away)"
    )
