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
from ..errors import InputError
from ..validation import as_vector, finite_scalar, not_millimetres
from .arm import DHArm, skew
from .sdm import CABLE_TOLERANCE, SDM

__all__ = ["CABLE_READING_SLACK", "CoupledRobot", "RobotState", "skew"]

# [m] A tool longer than this (the UR10's reach is 1.3 m) is a length given in mm, not metres.
MAX_TOOL_LENGTH = 2.0
# How far a measured cable may lie outside the calibrated range and still be read [m].
CABLE_READING_SLACK = 1e-4


class RobotState:
    """Kinematic quantities of one configuration, computed once and shared by all users.

    Attributes (world frame, SI units):
        q: The 7-vector configuration.
        flange: Flange pose (4, 4) (a property, built on request).
        arm_jacobian: Arm geometric Jacobian at the flange (6, 6), rows [linear; angular].
        axis_point: Flange origin, a point of the shaft axis [m].
        axis: Unit direction of the shaft axis (flange z), pointing towards the snake.
        snake_base: Snake base position [m].
        tip: SDM tip position [m].
        tip_jacobian: Linear tip Jacobian (3, 7).
    """

    __slots__ = (
        "q", "arm_jacobian", "axis_point", "axis", "snake_base", "tip", "tip_jacobian",
        "_rot", "_cols", "_rates", "_axis_jacobian", "_closest", "_margins",
    )

    def __init__(self, robot: CoupledRobot, q: np.ndarray) -> None:
        # Scalar arithmetic throughout, a few arrays built at the end: this runs once or
        # twice per control tick and small numpy operations cost microseconds each.
        self.q = q
        qs = q.tolist()
        chain = robot.arm.chain(qs[:6])
        r, (px, py, pz) = chain[-1]
        lo, hi = robot.sdm.cable_range
        tip_local, dtip_local = robot.sdm.tip_and_derivative(min(max(qs[6], lo), hi))
        cr, sr = robot._roll_cs
        length = robot.tool_length
        tx, tz = float(tip_local[0]), float(tip_local[2])
        dx, dz = float(dtip_local[0]), float(dtip_local[2])
        # SDM tip in flange coordinates: roll about the shaft, then the tool offset.
        fx, fy, fz = cr * tx, sr * tx, length + tz
        ox = r[0] * fx + r[1] * fy + r[2] * fz
        oy = r[3] * fx + r[4] * fy + r[5] * fz
        oz = r[6] * fx + r[7] * fy + r[8] * fz
        ex, ey, ez = px + ox, py + oy, pz + oz  # tip
        gx, gy, gz = cr * dx, sr * dx, dz  # d tip / d cable, flange coordinates
        jv0, jv1, jv2, jw0, jw1, jw2, t0, t1, t2 = ([] for _ in range(9))
        cols = []
        for ri, pi in chain[:-1]:
            zx, zy, zz = ri[2], ri[5], ri[8]
            ax, ay, az = px - pi[0], py - pi[1], pz - pi[2]
            bx, by, bz = ex - pi[0], ey - pi[1], ez - pi[2]
            jv0.append(zy * az - zz * ay)
            jv1.append(zz * ax - zx * az)
            jv2.append(zx * ay - zy * ax)
            jw0.append(zx)
            jw1.append(zy)
            jw2.append(zz)
            t0.append(zy * bz - zz * by)
            t1.append(zz * bx - zx * bz)
            t2.append(zx * by - zy * bx)
            cols.append((jv0[-1], jv1[-1], jv2[-1], zx, zy, zz))
        t0.append(r[0] * gx + r[1] * gy + r[2] * gz)
        t1.append(r[3] * gx + r[4] * gy + r[5] * gz)
        t2.append(r[6] * gx + r[7] * gy + r[8] * gz)
        self.arm_jacobian = np.array(jv0 + jv1 + jv2 + jw0 + jw1 + jw2).reshape(6, 6)
        self.tip_jacobian = np.array(t0 + t1 + t2).reshape(3, 7)
        self._rot = r
        self._cols = cols  # per arm joint: flange linear velocity and joint axis (floats)
        self._rates: list[tuple[float, float, float]] | None = None
        self.axis_point = np.array((px, py, pz))
        self.axis = np.array((r[2], r[5], r[8]))
        self.snake_base = np.array((px + length * r[2], py + length * r[5], pz + length * r[8]))
        self.tip = np.array((ex, ey, ez))
        self._axis_jacobian: np.ndarray | None = None
        self._closest: tuple[list[float], tuple[np.ndarray, float, np.ndarray]] | None = None
        self._margins: tuple[tuple, tuple[float, ...]] | None = None

    def cache_margins(self, fixtures: tuple, margins: tuple[float, ...]) -> None:
        """Remember the exact margins of ``fixtures`` (a tuple) at this state."""
        self._margins = (fixtures, margins)

    def cached_margins(self, fixtures: tuple) -> tuple[float, ...] | None:
        """The margins remembered for this very tuple of fixtures, else None."""
        if self._margins is not None and self._margins[0] is fixtures:
            return self._margins[1]
        return None

    @property
    def flange(self) -> np.ndarray:
        """Flange pose (4, 4) in the world."""
        out = np.eye(4)
        out[:3, :3] = np.reshape(self._rot, (3, 3))
        out[:3, 3] = self.axis_point
        return out

    def point_jacobian(self, offset: np.ndarray) -> np.ndarray:
        """Linear Jacobian (3, 7) of a point rigidly attached to the flange.

        ``offset`` is the point minus the flange origin, in world coordinates [m].
        The cable column is zero.
        """
        jac = self.arm_jacobian
        out = np.zeros((3, 7))
        out[:, :6] = jac[:3] - skew(offset) @ jac[3:]
        return out

    def _axis_rates(self) -> list[tuple[float, float, float]]:
        """d(axis)/dq_i = z_i x axis for the six arm joints, as float triples (cached)."""
        if self._rates is None:
            ax, ay, az = self._rot[2], self._rot[5], self._rot[8]
            self._rates = [(zy * az - zz * ay, zz * ax - zx * az, zx * ay - zy * ax)
                           for _, _, _, zx, zy, zz in self._cols]
        return self._rates

    def axis_jacobian(self) -> np.ndarray:
        """Jacobian (3, 7) of the shaft direction: d(axis) = omega x axis (cached)."""
        if self._axis_jacobian is None:
            out = np.zeros((3, 7))
            out[:, :6] = np.array(self._axis_rates()).T
            self._axis_jacobian = out
        return self._axis_jacobian

    def depth_jacobian(self, point: np.ndarray) -> np.ndarray:
        """Gradient (7,) of ``axis . (flange origin - point)``: how the depth of the shaft
        past ``point`` (fixed in the world) changes with q."""
        ax, ay, az = self._rot[2], self._rot[5], self._rot[8]
        px, py, pz = point.tolist()
        fx, fy, fz = self.axis_point.tolist()
        wx, wy, wz = fx - px, fy - py, fz - pz
        grad = [ax * vx + ay * vy + az * vz + wx * dx + wy * dy + wz * dz
                for (vx, vy, vz, _, _, _), (dx, dy, dz) in zip(self._cols, self._axis_rates())]
        grad.append(0.0)
        return np.array(grad)

    def closest_point(self, point: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        """Closest point of the shaft axis to ``point``, its arc length from the flange, and
        the (3, 7) Jacobian of that closest point (``point`` fixed in the world).

        The last result is cached: the RCM fixture and the centering task ask for the same.
        """
        key = point.tolist()
        if self._closest is not None and self._closest[0] == key:
            return self._closest[1]
        ax, ay, az = self._rot[2], self._rot[5], self._rot[8]
        fx, fy, fz = self.axis_point.tolist()
        wx, wy, wz = fx - key[0], fy - key[1], fz - key[2]
        s = -(ax * wx + ay * wy + az * wz)
        closest = np.array((fx + s * ax, fy + s * ay, fz + s * az))
        # closest = f + s a, s = -a.w:  dc = v + s da - a (a.v + w.da)
        c0, c1, c2 = [], [], []
        for (vx, vy, vz, _, _, _), (dx, dy, dz) in zip(self._cols, self._axis_rates()):
            t = ax * vx + ay * vy + az * vz + wx * dx + wy * dy + wz * dz
            c0.append(vx + s * dx - ax * t)
            c1.append(vy + s * dy - ay * t)
            c2.append(vz + s * dz - az * t)
        jac = np.array(c0 + [0.0] + c1 + [0.0] + c2 + [0.0]).reshape(3, 7)
        self._closest = (key, (closest, s, jac))
        return closest, s, jac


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
