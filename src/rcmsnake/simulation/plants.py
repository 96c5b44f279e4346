"""The robot the controller drives: the :class:`Plant` protocol and its simulated plants.

A plant is whatever turns joint commands into motion, at the control rate: today's
:class:`KinematicPlant`, the MuJoCo arm, or (later) a real UR5 streamed over RTDE. The run
loop sees only the protocol: it reads the encoders, streams one :class:`JointCommand` per
tick, asks what to plan from (a Smith predictor over commands in flight) and, in
simulation, the true state for the log. A real-time driver keeps the control period
inside ``apply`` (ur_rtde's ``initPeriod`` / ``servoJ`` / ``waitPeriod``).

- :class:`DataSDM` is a "truth" SDM: a smoothing spline through the raw calibration
  samples (sweeps averaged per cable value), not the fitted eq. 3 model. Driving it with
  the fitted model shows the model's error in the tracking results.
- :class:`KinematicPlant` applies commanded increments within the joint speed and position limits,
  with optional lag, joint noise, cable backlash (a dead band between the cable motor and
  the SDM) and stuck-cable faults. Its encoders report the arm joints and the cable
  *motor* position; the SDM bends with the effective cable after the dead band.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..calibration.fit import CalibrationData
from ..control.compiled import clip, state_function
from ..errors import CalibrationError, InputError
from ..kinematics.robot import CoupledRobot, RobotState
from ..validation import as_vector, finite_scalar

__all__ = ["DataSDM", "JointCommand", "KinematicPlant", "Plant", "joint_noise_premise"]

# How many standard deviations of the plant's unseen per-tick deviation the premise keeps
# inside the safety margin (Gaussian noise has no hard bound; 5 std: ~6e-7 per tick).
PREMISE_STDS = 5.0


@dataclass(frozen=True, eq=False, init=False)
class JointCommand:
    """One tick's command to the robot.

    Attributes:
        q_target: Joint target (7,) ([rad] x6, [m]): the configuration the controller planned
            from plus ``dq`` — what a position-streaming driver (servoJ) sends.
        dq: The increment (7,) from the planning configuration.
        dt: The control period it is meant for [s]; ``dq / dt`` is the joint velocity a
            servo may feed forward.
    """

    q_target: np.ndarray
    dq: np.ndarray
    dt: float

    def __init__(self, q_target: np.ndarray, dq: np.ndarray, dt: float) -> None:
        d = self.__dict__  # once per tick: skip the frozen dataclass's guarded setattr
        d["q_target"], d["dq"], d["dt"] = q_target, dq, dt

    @classmethod
    def increment(cls, q_plan: object, dq: object, dt: float) -> JointCommand:
        """The command that moves ``dq`` from the planning configuration ``q_plan``."""
        step = as_vector(dq, 7, "command dq")
        return cls(as_vector(q_plan, 7, "planning q") + step, step, dt)


def joint_noise_premise(state: RobotState, rcm_point: object, safety_margin: float,
                        lag_ticks: int = 0) -> float:
    """The largest per-tick joint noise std [rad] under which the RCM holds on the plant's
    true state (README, "Safety and guarantees").

    The controller keeps the shaft of the state it plans from inside the polygon at
    ``epsilon - safety_margin``; the true shaft differs from it by the noise the plan has
    not seen: one tick's, plus one per tick of lag on a plant that applies increments
    (the kinematic plant; MuJoCo's servo moves to absolute targets, so its unseen noise is
    one tick's at any lag). Its RMS at the RCM is ``||J_c||_F sigma sqrt(lag + 1)``, J_c
    the arm columns of the closest point's Jacobian; the premise keeps ``PREMISE_STDS`` of
    it inside the margin: ``sigma <= margin / (5 ||J_c||_F sqrt(lag + 1))``. At the
    default set-up (``||J_c||_F`` = 0.84 m, margin 0.1 mm): 2.4e-5 rad without lag,
    1.2e-5 rad at lag 3.
    """
    point = as_vector(rcm_point, 3, "RCM point")
    margin = finite_scalar(safety_margin, "safety_margin", lo=0.0, unit="m")
    if not isinstance(lag_ticks, int) or lag_ticks < 0:
        raise InputError(f"lag_ticks must be a non-negative integer, got {lag_ticks!r}")
    _, _, jac = state.closest_point(point)
    spread = float(np.sqrt(np.sum(np.asarray(jac)[:, :6] ** 2)))
    if spread == 0.0:
        return float("inf")
    return margin / (PREMISE_STDS * spread * float(np.sqrt(lag_ticks + 1)))


@runtime_checkable
class Plant(Protocol):
    """What the run loop needs of a robot, simulated or real.

    Attributes:
        robot: The plant's own kinematics (a simulated plant's SDM may differ from the
            controller's model).
        dt: Control period [s].
    """

    robot: CoupledRobot
    dt: float

    def read(self) -> np.ndarray:
        """Encoder readings (7,): the arm joints [rad] and the cable motor [m]."""
        ...

    def apply(self, command: JointCommand, *, cable_stuck: bool = False) -> None:
        """Carry out one tick's command (a real-time driver also keeps the period here).
        ``cable_stuck`` is fault injection: a simulated plant's cable does not move."""
        ...

    def predicted_q(self) -> np.ndarray:
        """The configuration the controller should plan from: the encoders plus the
        commands still in flight (a Smith predictor); the encoders where none are."""
        ...

    def true_state(self) -> RobotState:
        """The plant's true kinematic state, for the log (simulated plants)."""
        ...


@dataclass(frozen=True, eq=False)
class DataSDM:
    """SDM tip from a smoothing spline through calibration samples (snake-base frame).

    Samples at the same cable value (the sweeps) are averaged first; each coordinate is
    then a smoothing spline of the cable with its penalty chosen by generalised
    cross-validation (:func:`scipy.interpolate.make_smoothing_spline`). Same interface
    as :class:`~rcmsnake.sdm.SDMModel`; the range is the data's cable range.
    """

    data: CalibrationData
    _x: Any = field(init=False, repr=False)
    _z: Any = field(init=False, repr=False)
    _dx: Any = field(init=False, repr=False)
    _dz: Any = field(init=False, repr=False)
    _range: tuple[float, float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        from scipy.interpolate import make_smoothing_spline

        # Splines are fitted in mm: the GCV penalty search is not scale-free in practice
        # (in metres it over-smooths to a straight line).
        cable = np.round(self.data.cable * 1e3, 6)
        levels, inverse = np.unique(cable, return_inverse=True)
        if levels.shape[0] < 8:
            raise CalibrationError("a data-driven SDM needs samples at 8 or more cable values")
        counts = np.bincount(inverse)
        mean_x = np.bincount(inverse, self.data.tip_x * 1e3) / counts
        mean_z = np.bincount(inverse, self.data.tip_z * 1e3) / counts
        sx = make_smoothing_spline(levels, mean_x)
        sz = make_smoothing_spline(levels, mean_z)
        object.__setattr__(self, "_x", sx)
        object.__setattr__(self, "_z", sz)
        object.__setattr__(self, "_dx", sx.derivative())
        object.__setattr__(self, "_dz", sz.derivative())
        object.__setattr__(self, "_range", (float(levels[0]) * 1e-3, float(levels[-1]) * 1e-3))

    @property
    def cable_range(self) -> tuple[float, float]:
        """Calibrated cable range (lo, hi) [m]."""
        return self._range

    def _clamped_mm(self, cable: float) -> float:
        c = finite_scalar(cable, "cable", unit="m")
        lo, hi = self._range
        return min(max(c, lo), hi) * 1e3

    def tip(self, cable: float) -> np.ndarray:
        """Tip position [m]; cables outside the data range are held at its ends (a real
        cable cannot be pushed below slack nor pulled past its stop)."""
        c = self._clamped_mm(cable)
        return np.array([float(self._x(c)), 0.0, float(self._z(c))]) * 1e-3

    def tip_derivative(self, cable: float) -> np.ndarray:
        """d tip / d cable [m/m]; zero outside the data range, where the tip is held."""
        c = finite_scalar(cable, "cable", unit="m")
        lo, hi = self._range
        if not lo <= c <= hi:
            return np.zeros(3)
        c *= 1e3
        return np.array([float(self._dx(c)), 0.0, float(self._dz(c))])

    def tip_and_derivative(self, cable: float) -> tuple[np.ndarray, np.ndarray]:
        return self.tip(cable), self.tip_derivative(cable)


class KinematicPlant:
    """A simulated coupled robot whose drives move as commanded, within their limits.

    Args:
        robot: The plant's kinematics (its SDM may differ from the controller's).
        q0: Initial configuration (7,).
        speed_limits: Per-tick speed limits ([rad/s] x6, [m/s]) the drives enforce.
        dt: Control period [s].
        backlash: Cable dead band [m] between motor and SDM (0: none).
        joint_noise: Std of Gaussian noise on each applied arm joint increment [rad].
        cable_noise: Std of Gaussian noise on each applied cable increment [m].
        lag_ticks: Commands take effect this many ticks late.
        seed: Seed of the noise generator.
    """

    def __init__(self, robot: CoupledRobot, q0: object, *, speed_limits: object, dt: float,
                 backlash: float = 0.0, joint_noise: float = 0.0, cable_noise: float = 0.0,
                 lag_ticks: int = 0, seed: int = 0) -> None:
        self.robot = robot
        self.q = as_vector(q0, 7, "plant q0").copy()  # encoder readings (cable = motor)
        self.speed = as_vector(speed_limits, 7, "plant speed limits").copy()
        self.speed.setflags(write=False)  # its per-tick box is cached below
        self.dt = finite_scalar(dt, "dt", lo=0.0, lo_open=True, unit="s")
        self.backlash = finite_scalar(backlash, "backlash", lo=0.0, unit="m")
        self.joint_noise = finite_scalar(joint_noise, "joint_noise", lo=0.0, unit="rad")
        self.cable_noise = finite_scalar(cable_noise, "cable_noise", lo=0.0, unit="m")
        if not isinstance(lag_ticks, int) or lag_ticks < 0:
            raise InputError(f"lag_ticks must be a non-negative integer, got {lag_ticks!r}")
        self._queue: deque[np.ndarray] = deque([np.zeros(7)] * lag_ticks)
        self._rng = np.random.default_rng(seed)
        self.cable_effective = float(self.q[6])
        self._lo = robot.q_min
        self._hi = robot.q_max
        self._state_of = state_function(robot)  # robot.state, compiled where it can be
        self._state_robot = robot
        self._box: tuple = (None, None, None, None)  # (speed, dt, -limit, limit)

    def read(self) -> np.ndarray:
        """Encoder readings (7,): the arm joints and the cable *motor*."""
        return self.q.copy()

    def apply(self, command: JointCommand, *, cable_stuck: bool = False) -> None:
        """Move by the command's increment (after ``lag_ticks``), speed- and position-limited."""
        self._queue.append(np.asarray(command.dq, dtype=float))
        step = self._queue.popleft()
        speed, dt, low, limit = self._box
        if speed is not self.speed or dt != self.dt:
            limit = self.speed * self.dt
            low = -limit
            self._box = (self.speed, self.dt, low, limit)
        step = clip(step, low, limit)  # np.clip's values, in one call
        if self.joint_noise:
            step[:6] += self._rng.normal(0.0, self.joint_noise, 6)
        if self.cable_noise:
            step[6] += self._rng.normal(0.0, self.cable_noise)
        if cable_stuck:
            step[6] = 0.0
        self.q = clip(self.q, self._lo, self._hi, step)  # np.clip(self.q + step, lo, hi)
        # Dead band: the SDM's cable follows the motor only once the slack is taken up.
        half = 0.5 * self.backlash
        motor = self.q.item(6)
        if motor - self.cable_effective > half:
            self.cable_effective = motor - half
        elif self.cable_effective - motor > half:
            self.cable_effective = motor + half

    def predicted_q(self) -> np.ndarray:
        """Encoder readings plus the commands still in flight (what the robot will reach
        once the lag has passed, if it does as commanded)."""
        if not self._queue:
            return self.q.copy()
        q = self.q + np.sum(self._queue, axis=0)
        return np.clip(q, self._lo, self._hi)

    def true_q(self) -> np.ndarray:
        """Configuration with the effective cable (what the SDM really bends with)."""
        q = self.q.copy()
        lo, hi = self.robot.sdm.cable_range
        q[6] = min(max(self.cable_effective, lo), hi)
        return q

    def true_state(self) -> RobotState:
        """The plant's true kinematic state."""
        if self.robot is not self._state_robot:  # the robot was swapped
            self._state_of = state_function(self.robot)
            self._state_robot = self.robot
        return self._state_of(self.true_q())

