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

The body is a tube of ``radius`` R with a flat end at the tip. For a clearance check it
is sampled as points each with a required clearance ``c_k`` (distance to bone, 1-Lipschitz):
a sample that keeps ``c_k`` keeps the ball of radius ``c_k`` about it free of bone. The
balls must cover the tube's **surface**; that suffices under the assumption that bone does
not enter the closed tube between two checked states without crossing its surface (true
for a solid bone and the controller's steps, which move the tube by far less than its
6 mm width a tick).

* **Backbone balls**: ``balls`` balls of radius R on the backbone from the snake base to
  one radius before the tip, at most ``spacing`` apart: they cover the wall to within the
  sagitta ``R - sqrt(R^2 - (spacing/2)^2)`` (0.04 mm for a 3 mm tube at 1 mm). The last one
  (arc length ``L - R``) requires ``R + b`` instead of R (below).
* **End samples** (:attr:`BodyModel.end_offsets`, fixed in the tip's frame: offsets along
  ``n1`` (in the bending plane), ``n2`` (normal to it) and the tip's tangent ``t``): a ring
  of ``end_ring`` points at radius ``rho0`` about the axis, ``d`` behind the end face, each
  requiring ``c_ring``. Together with the last ball they cover the tube's last R of wall
  and its end face exactly (no sagitta), on every arc up to the calibration's largest
  curvature ``kappa`` (:attr:`BodyModel.kappa_max`, 1 % over the largest of 201 cables):

  - the last ball (centre ``B`` at ``L - R``, clearance ``c_L = R + b``) covers the wall at
    arc offsets ``|v| <= v_L = sqrt((c_L^2 - R^2) / (1 + kappa R))`` from it (the distance
    from ``B`` to the wall at offset ``v`` is ``R^2 + 4 r r' sin^2(kappa v / 2) <= R^2 +
    (1 + kappa R) v^2``, ``r = 1/kappa``, ``r' <= r + R``), and the end face's disc of radius
    ``rho_a = sqrt(c_L^2 - R^2) - off`` (``B`` lies ``R sinc(kappa R) <= R`` behind the face,
    ``off = (1 - cos kappa R) / kappa`` off its axis);
  - the ring covers the rest: the wall from the tip back to arc length ``U = R - v_L``
    and the face's annulus ``rho_a <= rho <= R``. In the tip's frame that wall lies in the
    straight cylinder's band ``-U (1 + kappa R) <= w <= 0`` to within ``delta = (1 - cos kappa
    U)(1/kappa + R)`` radially; the ring's straight cover is checked at the patches' corners
    (the distance from a ring point to the wall ``(R, psi, w)`` grows with ``|psi - psi_k|``
    and is convex in ``w``; to the face ``(rho, psi, 0)`` convex in ``rho``), so
    ``c_ring = max over those corners + delta``.

  ``b``, ``rho0`` and ``d`` are chosen (:func:`end_cover`, a bisection on ``b`` over a grid
  of ``rho0, d``) so that every end ball reaches at most ``b`` beyond the straight tube's
  surface (``c - depth``): **the cover's conservatism** -- near the tip, the checks keep
  bone up to ``b`` away from the tube. For the published 3 mm tube and the shipped
  calibration (``kappa`` = 63.3 /m) with 12 ring points: ``b`` = 0.57 mm (see
  ``BodyModel.overshoot``). A ball covers at most ``2 sqrt(2) b`` of the end's sharp rim, so
  ``b`` falls at best as ``1/end_ring``: 16 points give 0.51 mm, 24 give 0.47 mm (0.50 mm
  for 12 on a straight tube: the curvature allowance adds the rest).
  Checked against a dense exact tube surface in ``tests/test_body.py``.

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

import functools
import math
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..validation import finite_scalar
from .sdm import SDM, SNAKE_LENGTH

if TYPE_CHECKING:  # pragma: no cover
    from .robot import CoupledRobot, RobotState

__all__ = ["TIP_STEP", "BodyModel", "arc_points", "end_cover", "rigid_point_jacobians"]

TIP_STEP = 1e-7
"""[m] Step of the central difference of the body samples in the tip (see the module doc)."""

_B_TOLERANCE = 0.001
"""The end cover's overshoot ``b`` is found to this fraction of the tube's radius."""


def _sinc(x: np.ndarray) -> np.ndarray:
    """sin(x) / x (1 at 0)."""
    return np.sinc(np.asarray(x) / math.pi)


@functools.lru_cache(maxsize=32)
def end_cover(radius: float, kappa: float, ring: int) -> tuple[float, float, float, float]:
    """The end samples' design (module doc): ``(b, rho0, d, c_ring)`` [m] for a tube of
    ``radius`` on arcs of curvature up to ``kappa`` [1/m], ``ring`` points: the least
    overshoot ``b`` (to 1e-3 of the radius) over a grid of ring radii ``rho0`` and depths
    ``d`` behind the face, and the ring's clearance."""
    big_r, k = float(radius), max(0.0, float(kappa))
    cs = math.cos(math.pi / ring)
    grid = np.linspace(0.0, big_r, 121)
    rho0, d = np.meshgrid(grid, grid, indexing="ij")
    depth = np.minimum(big_r - rho0, d)
    off = 0.5 * k * big_r * big_r * float(_sinc(np.array(0.5 * k * big_r))) ** 2  # (1 - cos kR) / k

    def ring_for(b: float) -> tuple[float, float, float, float]:
        c_last = big_r + b
        v_last = math.sqrt((c_last * c_last - big_r * big_r) / (1.0 + k * big_r))
        u_end = max(0.0, big_r - v_last)
        band = u_end * (1.0 + k * big_r)
        delta = (1.0 - math.cos(k * u_end)) * (1.0 / k + big_r) if k > 0.0 else 0.0
        rho_a = min(big_r, max(0.0, math.sqrt(c_last * c_last - big_r * big_r) - off))
        base = big_r * big_r + rho0 * rho0 - 2.0 * big_r * rho0 * cs
        need = np.maximum(np.maximum(base + d * d, base + (band - d) ** 2),
                          rho_a * rho_a + rho0 * rho0 - 2.0 * rho_a * rho0 * cs + d * d)
        c = np.sqrt(need) + delta
        over = c - depth
        i = int(np.argmin(over))
        return float(over.flat[i]), float(rho0.flat[i]), float(d.flat[i]), float(c.flat[i])

    lo, hi = 0.0, big_r
    while hi - lo > big_r * _B_TOLERANCE:
        mid = 0.5 * (lo + hi)
        if ring_for(mid)[0] <= mid:
            hi = mid
        else:
            lo = mid
    _, r0, dd, c = ring_for(hi)
    return hi, r0, dd, c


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
        end_ring: Points of the end samples' ring (module doc; >= 8).

    Attributes:
        balls: Number of backbone balls.
        end_points: Number of end samples (``end_ring``).
        end_offsets: (end_points, 3) [m] the end samples' offsets along ``n1``, ``n2`` and the
            tangent in the tip's frame.
        kappa_max: The largest curvature of the arc over the cable range [1/m].
        overshoot: ``b`` [m], how far the end's clearance balls reach beyond the tube.
        clearances: (balls + end_points,) [m] each sample's required clearance.
    """

    def __init__(self, sdm: SDM, radius: float, *, nominal_length: float = SNAKE_LENGTH,
                 spacing: float = 1e-3, end_ring: int = 12) -> None:
        self.sdm = sdm
        self.radius = finite_scalar(radius, "SDM radius", lo=0.0, lo_open=True, hi=0.05, unit="m")
        self.nominal_length = finite_scalar(nominal_length, "SDM length", lo=0.0, lo_open=True, hi=1.0,
                                            unit="m")
        self.spacing = finite_scalar(spacing, "body sample spacing", lo=0.0, lo_open=True, hi=0.01, unit="m")
        if isinstance(end_ring, bool) or not isinstance(end_ring, int) or not 8 <= end_ring <= 64:
            raise InputError(f"end_ring must be an integer in [8, 64], got {end_ring!r}")
        self.end_points = end_ring
        lo, hi = sdm.cable_range
        cables = np.linspace(lo, hi, 201)
        lengths = self.lengths(cables)
        x, z = self._tips(cables)
        # 1 % over the largest sampled: the curvature is smooth in the cable (module doc)
        self.kappa_max = 1.01 * float(np.max(2.0 * np.abs(x) / (x * x + z * z)))
        shortest = float(lengths.min())
        if shortest <= 2.0 * self.radius:
            raise InputError(
                f"the SDM body ({shortest * 1e3:.1f} mm long) must be longer than its diameter "
                f"({2e3 * self.radius:g} mm)")
        # A fixed number of balls for every cable: the longest arc at `spacing` at most.
        self.balls = int(math.ceil((float(lengths.max()) - self.radius) / self.spacing)) + 1
        # The fixed parts of one body's samples (local_samples, the control step's hot path).
        self._fractions = np.linspace(0.0, 1.0, self.balls)
        b, rho0, depth, c_ring = end_cover(self.radius, self.kappa_max, end_ring)
        self.overshoot = b
        a = 2.0 * math.pi * np.arange(end_ring) / end_ring
        self.end_offsets = np.column_stack([rho0 * np.cos(a), rho0 * np.sin(a), np.full(end_ring, -depth)])
        self._clearance = np.concatenate([np.full(self.balls, self.radius), np.full(end_ring, c_ring)])
        self._clearance[self.balls - 1] = self.radius + b  # the last ball (module doc)
        self.clearances = self._clearance
        for arr in (self._fractions, self.end_offsets, self._clearance):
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
            points (N, balls + end_points, 3) [m]: ball centres on the backbone from the
            snake base to one radius before the tip, then the end samples (tip's frame);
            clearances (balls + end_points,) [m]: each point's required distance to bone
            (:attr:`clearances`, module doc).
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
        # The end samples: the tip plus o1 n1 + o2 n2 + o3 t, n1 = (cos t, 0, -sin t), n2 = y
        # and the tangent (sin t, 0, cos t), with t the signed bending angle.
        t = (np.sign(x) * 2.0 * alpha)[:, None]
        o1, o2, o3 = (self.end_offsets[None, :, i] for i in range(3))
        ct, st = np.cos(t), np.sin(t)
        end = np.stack([x[:, None] + o1 * ct + o3 * st,
                        np.broadcast_to(o2, (len(x), self.end_points)),
                        z[:, None] - o1 * st + o3 * ct], axis=-1)
        points = np.concatenate([balls, end], axis=1)
        return points, self._clearance.copy()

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
        o = self.end_offsets
        points = np.empty((self.balls + self.end_points, 3))
        points[: self.balls, 0] = bx
        points[: self.balls, 1] = 0.0
        points[: self.balls, 2] = bz
        points[self.balls:, 0] = x + (o[:, 0] * ct + o[:, 2] * st)
        points[self.balls:, 1] = o[:, 1]
        points[self.balls:, 2] = z + (o[:, 2] * ct - o[:, 0] * st)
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
