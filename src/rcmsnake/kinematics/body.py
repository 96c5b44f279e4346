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
  ``n1`` (in the bending plane), ``n2`` (normal to it) and the tip's tangent ``t``): rings
  (:attr:`BodyModel.end_rings`, :class:`EndRing`), each of ``N`` points evenly spaced at
  radius ``rho_k`` about the axis, ``d_k`` behind the end face, each requiring ``c_k``.
  Together with the last ball they cover the tube's last R of wall and its end face exactly
  (no sagitta), on every arc up to the calibration's largest curvature ``kappa``
  (:attr:`BodyModel.kappa_max`, 1 % over the largest of 201 cables). **The proof**:

  - the last ball (centre ``B`` at ``L - R``, clearance ``c_L = R + b``) covers the wall at
    arc offsets ``|v| <= v_L = sqrt((c_L^2 - R^2) / (1 + kappa R))`` from it (the distance
    from ``B`` to the wall at offset ``v`` is ``R^2 + 4 r r' sin^2(kappa v / 2) <= R^2 +
    (1 + kappa R) v^2``, ``r = 1/kappa``, ``r' <= r + R``), and the end face's disc of radius
    ``rho_a = sqrt(c_L^2 - R^2) - off`` (``B`` lies ``R sinc(kappa R) <= R`` behind the face,
    ``off = (1 - cos kappa R) / kappa`` off its axis);
  - the rings cover the rest: the face's annulus ``rho_a <= rho <= R`` (exact: the face is
    flat in the tip's frame) and the wall from the tip back to arc length ``U = R - v_L``.
    In the tip's frame a wall point at arc length ``v`` from the tip and angle ``psi`` is
    ``(R cos psi + D, R sin psi, -t)`` with ``t = (r - R cos psi) sin(kappa v)`` in
    ``[0, T]``, ``T = U (1 + kappa R)``, and ``|D| = (1 - cos kappa v)(r - R cos psi) <=
    delta(v) = (1 - cos kappa v)(r + R)``: the straight wall's point at depth ``t`` is within
    ``delta`` of it, and ``t >= (r - R) sin(kappa v)`` bounds ``v`` by the depth
    (:func:`_delta`). Each ring covers patches: a face band ``[rho_lo, rho_hi]`` and/or a
    straight wall band ``[t_lo, t_hi]`` over every angle. The distance from ring point
    ``(rho_k, psi_k, -d_k)`` to the face point ``(rho, psi, 0)`` is ``sqrt(rho^2 + rho_k^2 -
    2 rho rho_k cos(psi - psi_k) + d_k^2)``, to the wall point ``(R, psi, -t)`` ``sqrt(R^2 +
    rho_k^2 - 2 R rho_k cos(psi - psi_k) + (d_k - t)^2)``: both grow with ``|psi - psi_k|``
    (at most ``pi / N`` to the nearest point of the ring) and are convex in ``rho``, resp.
    ``t``, so their largest over a patch is at its corners; ``c_k`` is that largest (the
    wall's plus ``delta`` of ``t_hi``, :meth:`EndRing.need`). The bands of the rings cover
    ``[rho_a, R]`` and ``[0, T]`` without gap (checked by :func:`end_cover`). So every
    point of the tube's end lies within ``c_k`` of some sample ``k``: a state whose
    samples all keep their clearances has no bone on the end's surface.

  The design (:func:`end_cover`, greedy: a rim ring, face rings inwards, wall rings
  backwards, each of the ring size and ``(rho_k, d_k)`` on a grid that covers the most per
  point) gives every end sample ``c_k - depth_k <= b``, ``depth_k = min(R - rho_k, d_k)``:
  no end ball reaches more than ``b`` beyond the straight tube, the **cover's
  conservatism** -- near the tip, the checks keep bone up to ``b`` away from the tube, never
  nearer. ``b`` is ``end_overshoot`` (:data:`END_OVERSHOOT` = 0.2 mm: 125 end samples in 6
  rings for the published 3 mm tube and the shipped calibration, ``kappa`` = 63.3 /m;
  0.45 mm: 29; 0.3 mm: 56; 0.25 mm: 80; below ~0.19 mm the greedy design does not get
  nearer). A ball that covers the sharp rim and reaches ``b`` beyond the tube covers at
  most ``2 sqrt(2) b`` of it, so the samples grow as ``1/b``. (The former single ring of
  12 points left ``b`` = 0.57 mm, which cost collision-aware reach 4 points against the
  dense sampler; 0.3 mm, the default until 0.2 mm, held a body near the lesion's wall by
  the tip 0.1 mm farther off: a sweep of the independent checker's tilted ellipsoid
  removed 29.4 % of it against 30.1 % at 0.2 mm, for 1.6 us more per controller step.)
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
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..validation import finite_scalar
from .sdm import SDM, SNAKE_LENGTH

if TYPE_CHECKING:  # pragma: no cover
    from .robot import CoupledRobot, RobotState

__all__ = ["END_OVERSHOOT", "TIP_STEP", "BodyModel", "EndRing", "arc_points", "end_cover",
           "rigid_point_jacobians"]

TIP_STEP = 1e-7
"""[m] Step of the central difference of the body samples in the tip (see the module doc)."""

def _sinc(x: np.ndarray) -> np.ndarray:
    """sin(x) / x (1 at 0)."""
    return np.sinc(np.asarray(x) / math.pi)


END_OVERSHOOT = 0.2e-3
"""[m] The end cover's default overshoot ``b`` (module doc): near the tip the checks keep
bone at most this far from the tube."""

_RING_SIZES = (1, 4, 8, 12, 16, 20, 24, 28, 32, 40, 48)  # points per ring the design tries
_GRID = 241  # ring radii and depths tried, per axis over [0, R]
_MAX_END_POINTS = 256
_MAX_RINGS = 16
_LEAST_OVERSHOOT = 0.001  # of the radius: the smallest overshoot designed for


@dataclass(frozen=True)
class EndRing:
    """One ring of end samples (module doc), in the tip's frame: ``points`` evenly spaced at
    radius ``rho`` about the axis (the first at angle ``phase``), ``depth`` behind the end
    face, each requiring ``clearance``. It covers the face's annulus ``face = (rho_lo,
    rho_hi)`` and the straight wall's band ``wall = (t_lo, t_hi)`` of depths behind the face
    (None: none of it), the wall with the curvature allowance ``delta``."""

    points: int
    rho: float
    depth: float
    clearance: float
    face: tuple[float, float] | None
    wall: tuple[float, float] | None
    delta: float
    phase: float = 0.0

    def need(self, radius: float) -> float:
        """The least clearance with which the ring covers its patches: the largest distance
        from a ring point to its patch's corners (module doc), the wall's plus ``delta``."""
        a, d, cs = self.rho, self.depth, math.cos(math.pi / self.points)
        need = 0.0
        for rho in self.face or ():
            need = max(need, math.sqrt(max(0.0, rho * rho + a * a - 2.0 * rho * a * cs + d * d)))
        for t in self.wall or ():
            wall = radius * radius + a * a - 2.0 * radius * a * cs + (d - t) ** 2
            need = max(need, math.sqrt(max(0.0, wall)) + self.delta)
        return need


def _end_geometry(radius: float, kappa: float, b: float) -> tuple[float, float, float]:
    """With the last ball's clearance ``R + b``: the straight wall's band ``T = U (1 + kappa R)``
    the rings must cover, the face's disc ``rho_a`` the last ball covers, and ``U``."""
    big_r, k = radius, kappa
    c_last = big_r + b
    v_last = math.sqrt((c_last * c_last - big_r * big_r) / (1.0 + k * big_r))
    u_end = max(0.0, big_r - v_last)
    off = 0.5 * k * big_r * big_r * float(_sinc(np.array(0.5 * k * big_r))) ** 2  # (1 - cos kR) / k
    rho_a = min(big_r, max(0.0, math.sqrt(c_last * c_last - big_r * big_r) - off))
    return u_end * (1.0 + k * big_r), rho_a, u_end


def _delta(radius: float, kappa: float, u_end: float, t_hi: float) -> float:
    """The curvature allowance of a ring covering the straight wall's depths up to ``t_hi``:
    the curved wall there lies at arc lengths ``v <= asin(t_hi kappa / (1 - kappa R)) / kappa``
    (and ``<= U``) from the tip, off the straight cylinder by ``(1 - cos kappa v)(1 / kappa + R)``
    at most (module doc)."""
    k, big_r = kappa, radius
    if k <= 0.0:
        return 0.0
    den = 1.0 - k * big_r
    v = u_end if den <= 0.0 or t_hi * k >= den else min(u_end, math.asin(max(0.0, t_hi) * k / den) / k)
    return (1.0 - math.cos(k * v)) * (1.0 / k + big_r)


def _depth_of_delta(radius: float, kappa: float, u_end: float, delta: float) -> float:
    """The largest straight depth ``t_hi`` whose allowance (:func:`_delta`) is at most ``delta``."""
    k, big_r = kappa, radius
    if delta >= _delta(radius, kappa, u_end, math.inf):
        return math.inf
    if k <= 0.0 or 1.0 - k * big_r <= 0.0:
        return math.inf if k <= 0.0 else 0.0
    x = 1.0 - delta / (1.0 / k + big_r)
    if x <= -1.0:
        return math.inf
    return (1.0 - k * big_r) / k * math.sin(min(0.5 * math.pi, math.acos(x)))


def _design(radius: float, kappa: float, b: float) -> tuple[EndRing, ...] | None:
    """Rings that cover the face's annulus ``rho_a..R`` and the wall's band ``0..T`` with
    every sample reaching at most ``b`` beyond the tube: a rim ring (the rim, the outer face
    and the first wall band), then face rings inwards and wall rings backwards, each of the
    size and the (rho, depth) of the grid that covers the most per point (greedy). None if it
    takes more than _MAX_RINGS rings or _MAX_END_POINTS points."""
    big_r = radius
    band, rho_a, u_end = _end_geometry(radius, kappa, b)
    g = np.linspace(0.0, big_r, _GRID)
    a, d = np.meshgrid(g, g, indexing="ij")
    c = np.minimum(big_r - a, d) + b  # a candidate's clearance: b beyond the tube

    def face_reach(cs: float, rho_hi: float) -> np.ndarray:
        """Per candidate, the face's lowest radius covered from rho_hi inwards (inf: none)."""
        q = c * c - d * d - a * a * (1.0 - cs * cs)
        s = np.sqrt(np.maximum(q, 0.0))
        return np.where((q >= 0.0) & (a * cs + s >= rho_hi), a * cs - s, np.inf)

    def wall_reach(cs: float, t_lo: float) -> np.ndarray:
        """Per candidate, the wall's deepest depth covered from t_lo back (-inf: none): the
        best over allowance levels ``delta`` of the band covered with that allowance, cut to
        the depths whose own allowance is at most ``delta`` (so the ring's exact need,
        EndRing.need, stays within b beyond the tube)."""
        top = _delta(radius, kappa, u_end, band)
        best = np.full(a.shape, -np.inf)
        for dl in top * np.array([1.0, 0.5, 0.25, 0.125, 0.0625, 0.0]):
            q = (c - dl) ** 2 - (big_r * big_r + a * a - 2.0 * big_r * a * cs)
            s = np.sqrt(np.maximum(q, 0.0))
            hi = np.minimum(np.where((q >= 0.0) & (d - s <= t_lo), d + s, -np.inf),
                            _depth_of_delta(radius, kappa, u_end, dl))
            best = np.maximum(best, np.where(hi > t_lo, hi, -np.inf))
        return best

    def ring(n: int, i: tuple[np.intp, ...], face: tuple[float, float] | None,
             wall: tuple[float, float] | None) -> EndRing:
        dl = _delta(radius, kappa, u_end, wall[1]) if wall is not None else 0.0
        r = EndRing(n, float(a[i]), float(d[i]), 0.0, face, wall, dl, phase=math.pi / n * (len(rings) % 2))
        return EndRing(r.points, r.rho, r.depth, r.need(big_r), face, wall, dl, r.phase)

    rings: list[EndRing] = []
    best: tuple[float, EndRing] | None = None
    for n in _RING_SIZES:  # the rim ring
        cs = math.cos(math.pi / n)
        lo, hi = face_reach(cs, big_r), wall_reach(cs, 0.0)
        score = np.where(np.isfinite(lo) & np.isfinite(hi),
                         np.minimum(big_r - lo, big_r - rho_a) + np.minimum(hi, band), -np.inf)
        i = np.unravel_index(int(np.argmax(score)), score.shape)
        if score[i] > 0.0 and (best is None or score[i] / n > best[0]):
            best = (float(score[i]) / n, ring(n, i, (max(0.0, float(lo[i])), big_r),
                                              (0.0, min(band, float(hi[i])))))
    if best is None:
        return None
    rings.append(best[1])
    cur = best[1].face[0] if best[1].face else 0.0
    while cur > rho_a:  # face rings inwards
        best = None
        for n in _RING_SIZES:
            lo = face_reach(math.cos(math.pi / n), cur)
            i = np.unravel_index(int(np.argmin(lo)), lo.shape)
            gain = cur - max(float(lo[i]), rho_a)
            if np.isfinite(lo[i]) and gain > 1e-6 * big_r and (best is None or gain / n > best[0]):
                best = (gain / n, ring(n, i, (max(0.0, float(lo[i])), cur), None))
        if best is None or len(rings) >= _MAX_RINGS:
            return None
        rings.append(best[1])
        cur = best[1].face[0] if best[1].face else 0.0
    cur = rings[0].wall[1] if rings[0].wall else 0.0
    while cur < band:  # wall rings backwards
        best = None
        for n in _RING_SIZES:
            hi = wall_reach(math.cos(math.pi / n), cur)
            i = np.unravel_index(int(np.argmax(hi)), hi.shape)
            gain = min(float(hi[i]), band) - cur
            if np.isfinite(hi[i]) and gain > 1e-6 * big_r and (best is None or gain / n > best[0]):
                best = (gain / n, ring(n, i, None, (cur, min(band, float(hi[i])))))
        if best is None or len(rings) >= _MAX_RINGS:
            return None
        rings.append(best[1])
        cur = best[1].wall[1] if best[1].wall else band
    if sum(r.points for r in rings) > _MAX_END_POINTS:
        return None
    return tuple(rings)


@functools.lru_cache(maxsize=32)
def end_cover(radius: float, kappa: float, overshoot: float) -> tuple[float, tuple[EndRing, ...]]:
    """The end samples' design (module doc) for a tube of ``radius`` [m] on arcs of curvature
    up to ``kappa`` [1/m] with every end sample reaching at most ``overshoot`` [m] beyond the
    tube: ``(b, rings)``, ``b`` the overshoot used (the given one, or 25 % larger steps of it
    until a design of at most 256 points exists) and the rings. Each ring's clearance is its
    patches' need (:meth:`EndRing.need`) and the patches cover the face's annulus ``rho_a..R``
    and the wall's band ``0..T`` (checked here: the proof's premises)."""
    big_r, k = float(radius), max(0.0, float(kappa))
    b = min(max(float(overshoot), _LEAST_OVERSHOOT * big_r), big_r)
    while True:
        rings = _design(big_r, k, b)
        if rings is not None or b >= big_r:
            break
        b = min(big_r, 1.25 * b)
    if rings is None:
        raise InputError(f"no end cover of the SDM body ({2e3 * big_r:g} mm wide, curvature up to "
                         f"{k:.1f} /m) was found")
    band, rho_a, _ = _end_geometry(big_r, k, b)
    face = sorted(r.face for r in rings if r.face is not None)
    wall = sorted(r.wall for r in rings if r.wall is not None)
    reach_face, reach_wall = big_r, 0.0
    for lo, hi in reversed(face):
        if hi < reach_face - 1e-15:
            raise AssertionError("end cover: a gap in the face")  # pragma: no cover
        reach_face = min(reach_face, lo)
    for lo, hi in wall:
        if lo > reach_wall + 1e-15:
            raise AssertionError("end cover: a gap in the wall")  # pragma: no cover
        reach_wall = max(reach_wall, hi)
    if reach_face > rho_a + 1e-15 or reach_wall < band - 1e-15:
        raise AssertionError("end cover: the face or the wall is not covered")  # pragma: no cover
    return b, rings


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
        end_overshoot: The end cover's overshoot ``b`` [m] (module doc): how far beyond the
            tube its samples may keep bone; smaller takes more end samples.

    Attributes:
        balls: Number of backbone balls.
        end_points: Number of end samples.
        end_rings: The end samples' rings (:class:`EndRing`, module doc).
        end_offsets: (end_points, 3) [m] the end samples' offsets along ``n1``, ``n2`` and the
            tangent in the tip's frame, ring by ring.
        kappa_max: The largest curvature of the arc over the cable range [1/m].
        overshoot: ``b`` [m], how far the end's clearance balls reach beyond the tube (at
            most ``end_overshoot``).
        clearances: (balls + end_points,) [m] each sample's required clearance.
    """

    def __init__(self, sdm: SDM, radius: float, *, nominal_length: float = SNAKE_LENGTH,
                 spacing: float = 1e-3, end_overshoot: float = END_OVERSHOOT) -> None:
        self.sdm = sdm
        self.radius = finite_scalar(radius, "SDM radius", lo=0.0, lo_open=True, hi=0.05, unit="m")
        self.nominal_length = finite_scalar(nominal_length, "SDM length", lo=0.0, lo_open=True, hi=1.0,
                                            unit="m")
        self.spacing = finite_scalar(spacing, "body sample spacing", lo=0.0, lo_open=True, hi=0.01, unit="m")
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
        target = finite_scalar(end_overshoot, "end_overshoot", lo=0.0, lo_open=True, hi=self.radius, unit="m")
        b, rings = end_cover(self.radius, self.kappa_max, target)
        self.end_rings = rings
        offsets, need = [], []
        for ring in rings:
            a = ring.phase + 2.0 * math.pi * np.arange(ring.points) / ring.points
            offsets.append(np.column_stack([ring.rho * np.cos(a), ring.rho * np.sin(a),
                                            np.full(ring.points, -ring.depth)]))
            need.append(np.full(ring.points, ring.clearance))
        self.end_offsets = np.vstack(offsets)
        self.end_points = len(self.end_offsets)
        self._clearance = np.concatenate([np.full(self.balls, self.radius), *need])
        self._clearance[self.balls - 1] = self.radius + b  # the last ball (module doc)
        depth = np.minimum(self.radius - np.hypot(self.end_offsets[:, 0], self.end_offsets[:, 1]),
                           -self.end_offsets[:, 2])
        self.overshoot = max(b, float(np.max(self._clearance[self.balls:] - depth)))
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
