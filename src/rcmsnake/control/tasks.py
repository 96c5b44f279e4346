"""The objective of the per-step problem (paper eq. 7).

``|| J dq - dx ||^2 + || W dq ||^2`` with ``dx = target - tip`` (the motion towards the
target; the paper's step 2 prints the opposite sign), optionally clamped to a largest
tip displacement per step so far targets are approached along straight, bounded steps.

Tasks are immutable values like the fixtures: ``task.replace(gain=...)`` makes a changed
copy, ``controller.update(tasks=...)`` hands it to a controller. The one exception is
:meth:`PostureTask.set_target`, the per-tick reference a step reads as it runs.
"""

from __future__ import annotations

import numpy as np

from .._frozen import Frozen
from ..errors import InputError
from ..validation import as_vector, finite_scalar
from . import kernel as _kernel

__all__ = ["DEFAULT_POSTURE_WEIGHTS", "DEFAULT_WEIGHTS", "PostureTask", "ShaftCenteringTask",
           "TipPositionTask", "check_weights"]

# W's diagonal: arm joints in [m/rad], cable in [m/m] (W dq is compared with a tip motion
# in [m]). A 1 mrad joint step moves the tip ~0.3-0.5 mm and a 1 um cable step ~1-4 um,
# so these weights are two orders below the task's own gains: both the arm and the cable
# take part, the error is still removed almost fully in one step, and the remaining
# redundancy (roll about the shaft, insertion versus bending) is resolved by least motion.
DEFAULT_WEIGHTS = (2e-3,) * 6 + (2e-2,)
# A posture task's weights, in W's units: 2.5 x W, so the planned configuration wins over
# "least motion" (the step keeps ~(W/P)^2 = 16 % of one tick's planned motion as lag) yet
# stays two orders below the tip task (a 1 mrad posture error weighs like 5 um of tip
# error), so it only chooses among the configurations that reach the tip target.
DEFAULT_POSTURE_WEIGHTS = (5e-3,) * 6 + (5e-2,)


def check_weights(weights: object) -> np.ndarray:
    """Validate the 7 diagonal weights of W (all > 0, finite)."""
    w = as_vector(weights, 7, "weights").copy()
    if np.any(w <= 0):
        raise InputError(f"weights must all be positive (W must be non-singular), got {w.tolist()}")
    return w


class TipPositionTask(Frozen):
    """Move the SDM tip towards a target position.

    Args:
        max_step: Largest tip displacement asked of one step [m]; ``None`` for none.
    """

    _how_to_change = "use controller.update(max_tip_step=...)"

    def __init__(self, max_step: float | None = 0.002) -> None:
        self.max_step = None if max_step is None else finite_scalar(
            max_step, "max_tip_step", lo=0.0, lo_open=True, unit="m")

    def error(self, tip: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The desired tip motion ``dx`` [m] of this step."""
        return _kernel.tip_motion(tip, target, self.max_step)


class ShaftCenteringTask(Frozen):
    """Soft pull of the shaft axis towards the RCM point's centre.

    Adds ``|| gain * (u + J_u dq) ||^2`` to the objective, ``u`` the offset of the shaft
    axis from ``point``. The RCM fixture alone lets the shaft drift anywhere inside its
    cylinder (a lateral slide is the cheapest motion); this uses the redundancy left after
    the tip task to keep the shaft centred in the screw hole. Dimensionless gain.
    """

    _how_to_change = ("make a changed copy with .replace(...) and hand it to the controller "
                      "with controller.update(tasks=...)")

    def __init__(self, point: object, gain: float = 0.3) -> None:
        self.point = as_vector(point, 3, "centering point").copy()
        self.point.setflags(write=False)
        self.gain = finite_scalar(gain, "centering gain", lo=0.0, lo_open=True)

    def residual(self, state) -> tuple[np.ndarray, np.ndarray]:
        """(R, s): the rows ``R dq ~= s`` this task adds to the least-squares objective."""
        closest, _, jac = state.closest_point(self.point)
        return self.gain * jac, -self.gain * (closest - self.point)


class PostureTask(Frozen):
    """Pull the configuration towards a planned one, in the redundancy the tip task leaves.

    Adds ``|| P (q + dq - q_target) ||^2`` to the objective, ``P = diag(weights)``: arm
    joints in [m/rad], cable in [m/m], like W. A sweep plan gives every waypoint a full
    configuration on one continuous branch (roll, insertion, cable, shaft direction); its
    reference sets ``target`` every tick (:meth:`set_target`), so the controller follows
    the planned branch instead of searching for a reconfiguration itself (the local
    controller alone stalls where the SDM is straight at minimum insertion). Without a
    target the task adds nothing.

    Args:
        weights: Diagonal of P (7,), each >= 0 (0 leaves that joint free).
        target: Initial target configuration (7,) ([rad] x6, [m]), or None.
    """

    _how_to_change = ("make a changed copy with .replace(...) and hand it to the controller "
                      "with controller.update(tasks=...); set_target(q) sets the target")

    def __init__(self, weights: object = DEFAULT_POSTURE_WEIGHTS, target: object = None) -> None:
        w = as_vector(weights, 7, "posture weights").copy()
        if np.any(w < 0):
            raise InputError(f"posture weights must be >= 0, got {w.tolist()}")
        w.setflags(write=False)
        self.weights = w
        self._diag = np.diag(w)
        self._diag.setflags(write=False)
        self._target: np.ndarray | None = None
        if target is not None:
            self.set_target(target)

    # set every tick (set_target): the compiled step reads it at each step, no re-packing

    @property
    def target(self) -> np.ndarray | None:
        """The current target configuration (7,), or None."""
        return self._target

    def set_target(self, q: object) -> None:
        """Set the target configuration (7,) ([rad] x6, [m]); None clears it."""
        if q is None:
            self._target = None
            return
        t = as_vector(q, 7, "posture target").copy()
        t.setflags(write=False)
        self._target = t

    def residual(self, state) -> tuple[np.ndarray, np.ndarray]:
        """(R, s): the rows ``R dq ~= s`` this task adds to the least-squares objective."""
        if self._target is None:
            return np.zeros((0, 7)), np.zeros(0)
        return self._diag, self.weights * (self._target - state.q)
