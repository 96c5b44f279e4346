"""The coupled 7-DoF robot: a D-H arm, a rigid actuation unit and the SDM (paper eq. 5-6).

Configuration ``q = [theta_1 .. theta_6, cable]``: six arm joints in [rad] and the SDM
cable pull in [m]. Frames:

- flange: the arm's last D-H frame;
- shaft: the actuation unit is a straight rigid tube along the flange z axis; its axis
  is the line through the flange origin with direction flange z (the RCM acts on it);
- snake base: ``T_flange @ Tz(tool_length) @ Rz(roll)``; the SDM bends in its x-z plane;
- tip: ``p_base + R_base @ sdm.tip(cable)`` (eq. 5).

Angular velocity convention (paper eq. 5): the tip's angular velocity is the snake
base's, so the cable column of the 6x7 Jacobian has a zero angular part. Only the linear
rows are used for position control.
"""

from __future__ import annotations

import math

import numpy as np

from .._frozen import Frozen
from ..control import kernel as _kernel
from ..errors import InputError
from ..validation import as_vector, finite_scalar, not_millimetres
from .arm import DHArm, skew
from .sdm import CABLE_TOLERANCE, SDM, ConstantCurvatureSDM, SDMModel

__all__ = ["CABLE_READING_SLACK", "CoupledRobot", "RobotState", "skew"]

# [m] A tool longer than this (the UR10's reach is 1.3 m) is a length given in mm, not metres.
MAX_TOOL_LENGTH = 2.0
# How far a measured cable may lie outside the calibrated range and still be read [m].
CABLE_READING_SLACK = 1e-4


# The state's quantities and derived Jacobians are computed by the control step's kernel
# (one source for the Python path and the compiled step): see rcmsnake.control.kernel.
RobotState = _kernel.RobotState


class CoupledRobot(Frozen):
    """A D-H arm carrying the SDM on a rigid actuation unit (paper Fig. 3).

    Args:
        arm: The serial arm (e.g. ``UR5()``).
        sdm: The SDM model (``SDMModel`` or ``ConstantCurvatureSDM``).
        tool_length: Flange to snake base along the flange z axis in [m] (the paper's
            30 cm actuation unit).
        roll: Rotation of the SDM bending plane about the shaft axis in [rad].

    An immutable value (its attributes cannot be assigned once made): ``robot.replace(
    tool_length=...)`` makes a changed copy, ``controller.update(robot=...)`` hands it to a
    controller.
    """

    dof = 7
    _how_to_change = ("make a changed copy with .replace(...) and hand it to the controller "
                      "with controller.update(robot=...)")

    def __init__(self, arm: DHArm, sdm: SDM, tool_length: float = 0.30, roll: float = 0.0) -> None:
        if arm.dof != 6:
            raise InputError(f"the coupled robot needs a 6-joint arm, {arm.name} has {arm.dof}")
        tool_length = finite_scalar(tool_length, "tool_length", lo=0.0, lo_open=True, unit="m")
        not_millimetres(tool_length, "tool_length", hi=MAX_TOOL_LENGTH)
        roll = finite_scalar(roll, "roll", unit="rad")
        self.arm = arm
        self.sdm = sdm
        self.tool_length = float(tool_length)
        self.roll = float(roll)
        self._roll_cs = (math.cos(self.roll), math.sin(self.roll))
        self._params = _robot_params(self)

    def check_q(self, q: object, slack: float = CABLE_TOLERANCE) -> np.ndarray:
        """Validate a configuration: shape (7,), finite, cable inside the SDM's range
        (widened by ``slack`` [m])."""
        qv = as_vector(q, 7, "configuration q").copy()  # never alias the caller's array
        lo, hi = self.sdm.cable_range
        cable = float(qv[6])
        if not lo - slack <= cable <= hi + slack:
            # Delegate the message to the SDM so there is one wording for the range.
            self.sdm.tip(cable)
        return qv

    @property
    def q_min(self) -> np.ndarray:
        """Lower position limits of all 7 joints ([rad] x6, [m])."""
        return np.append(self.arm.q_min, self.sdm.cable_range[0])

    @property
    def q_max(self) -> np.ndarray:
        """Upper position limits of all 7 joints ([rad] x6, [m])."""
        return np.append(self.arm.q_max, self.sdm.cable_range[1])

    def state(self, q: object, *, measured: bool = False) -> RobotState:
        """All kinematic quantities at ``q``, computed once.

        ``measured=True`` is for encoder readings: a cable up to ``CABLE_READING_SLACK``
        outside the calibrated range (reading noise at a limit) is accepted, the SDM is
        evaluated at the nearest calibrated cable, and ``q`` keeps the reading, so the
        cable fixture sees the excursion and the controller recovers from it.
        """
        if not measured:
            return RobotState(self, self.check_q(q))
        return RobotState(self, self.check_q(q, CABLE_READING_SLACK))

    def snake_base_pose(self, q: object) -> np.ndarray:
        """Pose (4, 4) of the snake base frame in the world."""
        qv = self.check_q(q)
        flange = self.arm.fk(qv[:6])
        cr, sr = self._roll_cs
        tool = np.array(
            [[cr, -sr, 0.0, 0.0], [sr, cr, 0.0, 0.0], [0.0, 0.0, 1.0, self.tool_length], [0, 0, 0, 1.0]]
        )
        return flange @ tool

    def tip_position(self, q: object) -> np.ndarray:
        """SDM tip position in the world [m] (eq. 5)."""
        return self.state(q).tip

    def position_jacobian(self, q: object) -> np.ndarray:
        """Linear tip Jacobian (3, 7): d tip / d q."""
        return self.state(q).tip_jacobian

    def jacobian(self, q: object) -> np.ndarray:
        """Combined Jacobian (6, 7) of eq. 6, rows [linear; angular] of the tip.

        The angular rows are the arm's (omega_tip = omega_base, paper eq. 5): the cable
        column's angular part is zero.
        """
        st = self.state(q)
        out = np.zeros((6, 7))
        out[:3] = st.tip_jacobian
        out[3:, :6] = st.arm_jacobian[3:]
        return out

    def shaft_axis(self, q: object) -> tuple[np.ndarray, np.ndarray]:
        """The shaft axis as (point, unit direction): the flange origin and flange z."""
        st = self.state(q)
        return st.axis_point.copy(), st.axis.copy()

    def closest_point_on_shaft(self, q: object, point: object) -> np.ndarray:
        """Closest point of the (infinite) shaft axis to ``point`` [m]."""
        return self.state(q).closest_point(as_vector(point, 3, "point"))[0]

    def closest_point_jacobian(self, q: object, point: object) -> np.ndarray:
        """Jacobian (3, 6) of the shaft's closest point to a fixed ``point`` w.r.t. the arm joints."""
        return self.state(q).closest_point(as_vector(point, 3, "point"))[2][:, :6]


def _robot_params(robot: CoupledRobot) -> _kernel.RobotParams:
    """The robot's parameters as the kernel's kinematics read them."""
    arm, sdm = robot.arm, robot.sdm
    params: tuple[object, ...]
    if type(sdm) is SDMModel and len(sdm._hot.horner) <= 64:
        hot = sdm._hot
        kind, params = 0, (hot.inv_length, float(hot.n_minus_1), [w for w, _ in hot.horner],
                           [dw for _, dw in hot.horner], list(hot.sines))
    elif type(sdm) is ConstantCurvatureSDM:
        kind, params = 1, (sdm.length, sdm.tendon_offset)
    else:  # any other SDM: evaluated through its tip_and_derivative
        kind, params = 2, ()
    lo, hi = sdm.cable_range
    cr, sr = robot._roll_cs
    return _kernel.RobotParams(arm._d, arm._a, arm._ca, arm._sa, robot.tool_length, cr, sr, lo, hi,
                               kind, params, sdm)
