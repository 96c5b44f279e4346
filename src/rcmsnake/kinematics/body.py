"""The SDM's body between the snake base and the tip: a constant-curvature arc.

This module's one job is the shape of the bending SDM, for the collision checks. The
fitted SDM model (:mod:`rcmsnake.kinematics.sdm`) gives only the tip ``(x_b, z_b)`` in the
snake-base frame (bending plane x-z). The body is modelled as the circular arc tangent to
the shaft (the base frame's +z) at the snake base and passing through the modelled tip:
curvature ``kappa = 2 x_b / (x_b^2 + z_b^2)``, half-turn ``alpha = atan2(|x_b|, z_b)`` (the
chord's angle to the shaft), total bending angle ``theta = 2 alpha`` and length
``L = |tip| alpha / sin(alpha)`` (``|tip|`` when straight). The arc bends towards the tip's
side, so every backbone point has the sign of ``x_b``.

Its error, checkable against the device: the real SDM is 35 mm long and inextensible, but
the arc through the modelled tip has its own length. Over the shipped calibration's cable
range (0-7 mm) the arc is 34.05-37.15 mm long: -0.95 to +2.15 mm off the SDM's 35 mm
(:meth:`BodyModel.length_error`, tested in ``tests/test_body.py``). The fitted tip itself
is exact; the arc's shape between base and tip is the model's assumption (the SDM bends
less uniformly than an arc when pulled hard, which is where the length grows).

The body is a tube of ``radius``. For a clearance check it is sampled as balls of the
tube's radius on the backbone from the snake base to one radius before the tip (the balls
lie inside the flat-ended tube), plus points on the rim of the tube's flat end at the tip,
which need clearance >= 0. Balls ``spacing`` apart cover the tube's wall to within
``r - sqrt(r^2 - (spacing/2)^2)`` (0.04 mm for a 3 mm tube at 1 mm).

The body Jacobian (:meth:`BodyModel.world_samples`, for the controller's free-space
fixture): each sample is rigid to the snake base for the six arm joints
(``v = v_f + w x (p - f)``, exact) and moves with the cable through the tip. Its cable
column is ``R_base (dp/dx_b dx_b/dc + dp/dz_b dz_b/dc)``: the tip's derivative is the SDM
model's own (analytic), the sample's derivative in the tip a central difference of
:meth:`BodyModel.samples_from_tips` with a ``TIP_STEP`` = 1e-7 m step, whose error is about
``h^2 |d3p| / 6 + eps |p| / h``: below 1e-8 relative (tested against a finite difference
of the world samples in q, ``tests/test_freespace_fixture.py``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..validation import finite_scalar
from .sdm import SDM, SNAKE_LENGTH

if TYPE_CHECKING:  # pragma: no cover
    from .robot import CoupledRobot, RobotState

__all__ = ["TIP_STEP", "BodyModel", "arc_points", "rigid_point_jacobians"]

TIP_STEP = 1e-7
"""[m] Step of the central difference of the body samples in the tip (see the module doc)."""


def _sinc(x: np.ndarray) -> np.ndarray:
    """sin(x) / x (1 at 0)."""
    return np.sinc(np.asarray(x) / math.pi)


def arc_points(tip_x: np.ndarray, tip_z: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """Points of the arc tangent to +z at the origin through ``(tip_x, tip_z)`` [m], at
    ``fractions`` (K,) of its length, in the x-z plane: shape (N, K, 3).

    Stable for straight arcs: ``x(s) = s (1 - cos phi) / phi``, ``z(s) = s sin(phi) / phi``
    with ``phi = theta s / L``.
    """
    x = np.asarray(tip_x, dtype=float).reshape(-1, 1)
    z = np.asarray(tip_z, dtype=float).reshape(-1, 1)
    f = np.asarray(fractions, dtype=float).reshape(1, -1)
    alpha = np.arctan2(np.abs(x), z)
    length = np.hypot(x, z) / _sinc(alpha)
    phi = 2.0 * alpha * f
    s = length * f
    px = np.sign(x) * s * 0.5 * phi * _sinc(0.5 * phi) ** 2  # (1 - cos phi) / phi = phi/2 sinc^2(phi/2)
    pz = s * _sinc(phi)
    return np.stack([px, np.zeros_like(px), pz], axis=-1)


class BodyModel:
    """The SDM's backbone (a constant-curvature arc, see the module doc) and its samples.

    Args:
        sdm: The SDM model (tip in the snake-base frame).
        radius: Radius of the SDM tube [m] (3 mm for the published device).
        nominal_length: The SDM's length [m], the reference of :meth:`length_error`.
        spacing: Largest spacing of the backbone balls [m].
        rim_points: Points on the rim of the tube's end at the tip.
    """

    def __init__(self, sdm: SDM, radius: float, *, nominal_length: float = SNAKE_LENGTH,
                 spacing: float = 1e-3, rim_points: int = 8) -> None:
        self.sdm = sdm
        self.radius = finite_scalar(radius, "SDM radius", lo=0.0, lo_open=True, hi=0.05, unit="m")
        self.nominal_length = finite_scalar(nominal_length, "SDM length", lo=0.0, lo_open=True, hi=1.0,
                                            unit="m")
        self.spacing = finite_scalar(spacing, "body sample spacing", lo=0.0, lo_open=True, hi=0.01, unit="m")
        if isinstance(rim_points, bool) or not isinstance(rim_points, int) or rim_points < 3:
            raise InputError(f"rim_points must be an integer >= 3, got {rim_points!r}")
        self.rim_points = rim_points
        lo, hi = sdm.cable_range
        lengths = self.lengths(np.linspace(lo, hi, 201))
        shortest = float(lengths.min())
        if shortest <= 2.0 * self.radius:
            raise InputError(
                f"the SDM body ({shortest * 1e3:.1f} mm long) must be longer than its diameter "
                f"({2e3 * self.radius:g} mm)")
        # A fixed number of balls for every cable: the longest arc at `spacing` at most.
        self.balls = int(math.ceil((float(lengths.max()) - self.radius) / self.spacing)) + 1
        # The fixed parts of one body's samples (local_samples, the control step's hot path).
        self._fractions = np.linspace(0.0, 1.0, self.balls)
        a = 2.0 * math.pi * np.arange(self.rim_points) / self.rim_points
        self._rim_cos, self._rim_sin = np.cos(a), np.sin(a)
        self._clearance = np.concatenate([np.full(self.balls, self.radius), np.zeros(self.rim_points)])
        for arr in (self._fractions, self._rim_cos, self._rim_sin, self._clearance):
            arr.setflags(write=False)

    def _tips(self, cables: object) -> tuple[np.ndarray, np.ndarray]:
        c = np.atleast_1d(np.asarray(cables, dtype=float))
        tips = np.array([self.sdm.tip(float(v)) for v in c]).reshape(-1, 3)
        return tips[:, 0], tips[:, 2]

    def lengths(self, cables: object) -> np.ndarray:
        """Arc length [m] of the body at each cable [m]."""
        x, z = self._tips(cables)
        return np.hypot(x, z) / _sinc(np.arctan2(np.abs(x), z))

    def length_error(self, cables: object) -> np.ndarray:
        """Arc length minus the SDM's nominal length [m], per cable: the model's error
        against the inextensible device."""
        return self.lengths(cables) - self.nominal_length

    def bending_angles(self, cables: object) -> np.ndarray:
        """Signed bending angle of the tip's tangent to the shaft [rad], per cable."""
        x, z = self._tips(cables)
        return 2.0 * np.sign(x) * np.arctan2(np.abs(x), z)

    def backbone(self, cables: object, samples: int = 36) -> np.ndarray:
        """Backbone points (N, samples, 3) [m] from the snake base to the tip, snake-base frame."""
        x, z = self._tips(cables)
        return arc_points(x, z, np.linspace(0.0, 1.0, samples))

    def samples_from_tips(self, tip_x: np.ndarray, tip_z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clearance samples of bodies with tips ``(tip_x, tip_z)`` (N,) [m], snake-base frame.

        Returns:
            points (N, balls + rim_points, 3) [m]: ball centres on the backbone from the
            snake base to one radius before the tip, then the end's rim at the tip;
            clearances (balls + rim_points,) [m]: each point's required distance to bone
            (the radius for balls, 0 for the rim).
        """
        x = np.asarray(tip_x, dtype=float).reshape(-1)
        z = np.asarray(tip_z, dtype=float).reshape(-1)
        alpha = np.arctan2(np.abs(x), z)
        length = np.hypot(x, z) / _sinc(alpha)
        f_end = (length - self.radius) / length  # (N,)
        f = np.linspace(0.0, 1.0, self.balls)[None, :] * f_end[:, None]
        # arc_points per row: fractions differ per body, so evaluate the formula directly.
        theta = 2.0 * alpha[:, None]
        phi = theta * f
        s = length[:, None] * f
        bx = np.sign(x)[:, None] * s * 0.5 * phi * _sinc(0.5 * phi) ** 2
        bz = s * _sinc(phi)
        balls = np.stack([bx, np.zeros_like(bx), bz], axis=-1)
        # The rim: the tip plus radius * (cos a n1 + sin a n2), n1 = (cos t, 0, -sin t) and
        # n2 = y, with t the signed bending angle (tangent (sin t, 0, cos t)).
        t = np.sign(x) * 2.0 * alpha
        a = 2.0 * math.pi * np.arange(self.rim_points) / self.rim_points
        ca, sa = np.cos(a)[None, :], np.sin(a)[None, :]
        rim = np.stack([x[:, None] + self.radius * ca * np.cos(t)[:, None],
                        self.radius * np.broadcast_to(sa, (len(x), self.rim_points)),
                        z[:, None] - self.radius * ca * np.sin(t)[:, None]], axis=-1)
        points = np.concatenate([balls, rim], axis=1)
        clearance = np.concatenate([np.full(self.balls, self.radius), np.zeros(self.rim_points)])
        return points, clearance

    def local_samples(self, tip_x: float, tip_z: float) -> tuple[np.ndarray, np.ndarray]:
        """The samples of one body with tip ``(tip_x, tip_z)`` [m] (snake-base frame): as
        :meth:`samples_from_tips` for one tip (to rounding), in closed form with scalar
        arithmetic for the control step's exact check. ``x = (2 L / theta) sin^2(theta f / 2)``
        and ``z = (L / theta) sin(theta f)`` at the fraction ``f`` of the arc (``s / phi`` is
        ``L / theta``), ``z = L f`` when straight."""
        x, z = float(tip_x), float(tip_z)
        alpha = math.atan2(abs(x), z)
        chord = math.hypot(x, z)
        length = chord * alpha / math.sin(alpha) if alpha > 0.0 else chord
        f = self._fractions * ((length - self.radius) / length)
        theta = 2.0 * alpha
        if theta > 0.0:
            half = np.sin(0.5 * theta * f)
            bx = math.copysign(2.0 * length / theta, x) * half * half
            bz = (length / theta) * np.sin(theta * f)
        else:
            bx = np.zeros_like(f)
            bz = length * f
        t = math.copysign(theta, x)
        ct, st = math.cos(t), math.sin(t)
        r = self.radius
        points = np.empty((self.balls + self.rim_points, 3))
        points[: self.balls, 0] = bx
        points[: self.balls, 1] = 0.0
        points[: self.balls, 2] = bz
        points[self.balls:, 0] = x + (r * ct) * self._rim_cos
        points[self.balls:, 1] = r * self._rim_sin
        points[self.balls:, 2] = z - (r * st) * self._rim_cos
        return points, self._clearance

    def sample_tip_derivatives(self, tip_x: float, tip_z: float, step: float = TIP_STEP
                               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The samples of the body with tip ``(tip_x, tip_z)`` [m] (snake-base frame) and their
        derivatives in the tip: ``(points (K, 3), clearances (K,), dp/dx_b (K, 3),
        dp/dz_b (K, 3))``, the derivatives by a central difference of ``step`` [m]
        (:meth:`local_samples`)."""
        x, z = float(tip_x), float(tip_z)
        pts, clearance = self.local_samples(x, z)
        inv = 0.5 / step
        d_dx = (self.local_samples(x + step, z)[0] - self.local_samples(x - step, z)[0]) * inv
        d_dz = (self.local_samples(x, z + step)[0] - self.local_samples(x, z - step)[0]) * inv
        return pts, clearance, d_dx, d_dz

    def world_samples(self, robot: CoupledRobot, state: RobotState, *, jacobians: bool = True
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The body's clearance samples at ``state`` in the world and their Jacobians:
        ``(points (K, 3) [m], clearances (K,) [m], jacobians (K, 3, 7))`` with
        ``jacobians[k] = d points[k] / d q`` (see the module doc for its error; None
        without ``jacobians``).

        ``robot`` is the state's robot (its roll); the cable is clamped to the calibrated
        range as the state's tip is.
        """
        lo, hi = robot.sdm.cable_range
        cable = min(max(float(state.q[6]), lo), hi)
        tip, dtip = robot.sdm.tip_and_derivative(cable)
        cr, sr = math.cos(robot.roll), math.sin(robot.roll)
        base = state.flange[:3, :3] @ np.array(((cr, -sr, 0.0), (sr, cr, 0.0), (0.0, 0.0, 1.0)))
        if not jacobians:
            pts, clearance = self.local_samples(float(tip[0]), float(tip[2]))
            return state.snake_base + pts @ base.T, clearance, None
        local, clearance, d_dx, d_dz = self.sample_tip_derivatives(float(tip[0]), float(tip[2]))
        points = state.snake_base + local @ base.T
        jac = rigid_point_jacobians(state, points)
        jac[:, :, 6] = (d_dx * float(dtip[0]) + d_dz * float(dtip[2])) @ base.T
        return points, clearance, jac


def rigid_point_jacobians(state: RobotState, points: np.ndarray) -> np.ndarray:
    """Linear Jacobians (K, 3, 7) of world points (K, 3) rigidly attached to the flange at
    ``state``: ``J[:, :, j] = v_j + w_j x (p - f)`` for the arm joints, a zero cable column."""
    jac_arm = state.arm_jacobian
    offsets = np.asarray(points, dtype=float).reshape(-1, 3) - state.axis_point
    out = np.zeros((offsets.shape[0], 3, 7))
    w = jac_arm[3:]  # (3, 6): joint j's angular velocity; w_j x r row by row
    rx, ry, rz = offsets[:, 0:1], offsets[:, 1:2], offsets[:, 2:3]
    out[:, 0, :6] = jac_arm[0] + w[1] * rz - w[2] * ry
    out[:, 1, :6] = jac_arm[1] + w[2] * rx - w[0] * rz
    out[:, 2, :6] = jac_arm[2] + w[0] * ry - w[1] * rx
    return out
