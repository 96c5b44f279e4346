"""How much of a lesion the SDM can reach through each screw hole of the cup.

This module's one job is reachability: the set of tip positions the SDM can take through
one RCM under the scenario's limits (:class:`TipWorkspace`), and, for a lesion, which of
its voxels each hole reaches (:func:`reach`, :class:`ReachReport`).

The geometry (hole frame: origin at the RCM, +z along the hole axis). With the shaft
through the RCM at angle ``psi <= cone`` to the hole axis, the snake base at depth ``d``
past the RCM along the shaft (``min_depth <= d <= max_depth``) and the SDM bent by cable
``c`` to ``(x_b, z_b)`` in its base frame, the tip lies at distance
``r = |(x_b, d + z_b)|`` from the RCM, at angle ``beta = atan2(|x_b|, d + z_b)`` from the
shaft. The roll of the bending plane is free, and so is the shaft's azimuth: the tip can
point in every direction whose angle ``phi`` to the hole axis lies in
``[max(0, beta - cone), beta + cone]``. So the reachable tip set is a solid of revolution
about the hole axis, given in polar coordinates ``(r, phi)`` of its meridian half-plane by::

    {(r, phi) : some cable c in [cable_lo, cable_hi] with r_lo(c) <= r <= r_hi(c)
                and |phi - asin(|x_b(c)| / r)| <= cone}

with ``r_lo(c) = |(x_b, min_depth + z_b)|`` and ``r_hi(c) = |(x_b, max_depth + z_b)|``
(for a cable c and a radius r the depth is fixed: ``d = sqrt(r^2 - x_b^2) - z_b``).
:class:`TipWorkspace` computes, on rows of constant ``r`` (``row_step`` apart), the
cable intervals that satisfy the depth window (their ends found by linear interpolation
between ``cables`` samples) and the ``phi`` intervals they give; a point is tested by its
``(r, phi)``. The RCM's lateral slack (epsilon) is a safety tolerance, not reach: the
shaft passes through the hole centre.

Within the cutter radius: the distance from a point to a solid of revolution is the
distance, in the meridian half-plane ``rho >= 0``, from the point's ``(rho, z)`` to the
solid's meridian section: for points at azimuth difference ``a``,
``|p - q|^2 = rho_p^2 + rho_q^2 - 2 rho_p rho_q cos(a) + (z_p - z_q)^2`` is least at
``a = 0`` because ``rho_p, rho_q >= 0`` (also on the axis, where it does not depend on
``a``). So the cutter's reach is the section rasterised at ``cell`` and dilated in 2-D
(a Euclidean distance transform), without mirroring it across the axis.

The rigid baseline is the same computation with the SDM held straight: the cable of the
scenario's range at which the SDM's tip lies on the shaft axis (``x_b = 0``), a rigid tool
of the same length.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import InputError, RcmSnakeError, ScenarioError, UnreachableError
from ..reporting import SILENT, Reporter
from ..validation import finite_scalar
from .lesion import Lesion
from .paths import HoleFrame
from .workspace import out_of_reach_hint

if TYPE_CHECKING:  # pragma: no cover
    from ..kinematics.sdm import SDM
    from ..scenario.schema import Scenario
    from .collision_reach import CollisionReach

__all__ = ["HoleReach", "ReachLimits", "ReachReport", "TipWorkspace", "reach", "reach_summary",
           "straight_cable"]

_ML = 1e6  # [mL per m^3]


@dataclass(frozen=True)
class ReachLimits:
    """The limits that bound the tip's reach through an RCM.

    Attributes:
        min_depth, max_depth: Insertion window of the snake base past the RCM along the shaft [m].
        cone: Largest angle of the shaft to the hole axis [rad].
        cable_lo, cable_hi: Cable range [m] (within the SDM's calibrated range).
    """

    min_depth: float
    max_depth: float
    cone: float
    cable_lo: float
    cable_hi: float

    def __post_init__(self) -> None:
        lo = finite_scalar(self.min_depth, "min_depth", unit="m")
        hi = finite_scalar(self.max_depth, "max_depth", unit="m")
        if not lo < hi:
            raise InputError(f"reach limits need min_depth < max_depth, got {lo} and {hi} m")
        finite_scalar(self.cone, "cone", lo=0.0, hi=math.pi, unit="rad")
        c0 = finite_scalar(self.cable_lo, "cable_lo", unit="m")
        c1 = finite_scalar(self.cable_hi, "cable_hi", unit="m")
        if not c0 <= c1:
            raise InputError(f"reach limits need cable_lo <= cable_hi, got {c0} and {c1} m")

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> ReachLimits:
        """The insertion window, shaft cone and cable range of a scenario."""
        d = scenario.data
        ins, fx = d["insertion"], d["fixtures"]
        return cls(ins["min_depth_mm"] * 1e-3, ins["max_depth_mm"] * 1e-3, math.radians(fx["cone_max_deg"]),
                   fx["cable_min_mm"] * 1e-3, fx["cable_max_mm"] * 1e-3)


def straight_cable(sdm: SDM, cable_lo: float, cable_hi: float, samples: int = 1001) -> float:
    """The cable in [cable_lo, cable_hi] [m] at which the SDM is straight (tip x = 0), or
    the one closest to straight when no cable of the range is."""
    from scipy.optimize import brentq

    cables = np.linspace(cable_lo, cable_hi, samples)
    x = np.array([float(sdm.tip(float(c))[0]) for c in cables])
    change = np.nonzero(np.sign(x[:-1]) * np.sign(x[1:]) <= 0)[0]
    if len(change) == 0:
        return float(cables[np.argmin(np.abs(x))])
    k = int(change[np.argmin(np.abs(cables[change] - cable_lo))])  # the first root
    if x[k] == 0.0:
        return float(cables[k])
    return float(brentq(lambda c: float(sdm.tip(c)[0]), cables[k], cables[k + 1], xtol=1e-15))


class TipWorkspace:
    """The reachable tip set through one RCM: a solid of revolution about the hole axis.

    Points are given in the hole frame [m]. See the module docstring for the geometry.

    Args:
        sdm: The SDM model.
        limits: Insertion window, cone and cable range.
        rigid: Hold the SDM straight (:func:`straight_cable`): a rigid tool of its length.
        cables: Cable samples over the range (the depth window's ends between samples are
            found by linear interpolation).
        row_step: Spacing of the rows of constant distance ``r`` to the RCM [m]; a point is
            tested on its nearest row.
        cell: Raster cell of the meridian section for distances (the cutter's reach) [m].
    """

    def __init__(self, sdm: SDM, limits: ReachLimits, *, rigid: bool = False, cables: int = 1001,
                 row_step: float = 2e-5, cell: float = 5e-5) -> None:
        if not isinstance(limits, ReachLimits):
            raise InputError(f"limits must be ReachLimits, got {type(limits).__name__}")
        if isinstance(cables, bool) or not isinstance(cables, int) or cables < 2:
            raise InputError(f"cables must be an integer >= 2, got {cables!r}")
        self.row_step = finite_scalar(row_step, "row_step", lo=0.0, lo_open=True, hi=1e-3, unit="m")
        self.cell = finite_scalar(cell, "cell", lo=0.0, lo_open=True, hi=1e-3, unit="m")
        self.limits = limits
        self.rigid = bool(rigid)
        straight = straight_cable(sdm, limits.cable_lo, limits.cable_hi)
        if rigid:
            samples = np.array([straight])
        else:  # the straight cable among the samples: the rigid tool's set is a subset, exactly
            samples = np.union1d(np.linspace(limits.cable_lo, limits.cable_hi, cables), [straight])
        self.cables = samples
        tips = np.array([sdm.tip(float(c)) for c in samples])
        self._x = np.abs(tips[:, 0])
        self._z = tips[:, 2]
        self._build_rows()

    @classmethod
    def from_scenario(cls, scenario: Scenario, *, rigid: bool = False, **options: Any) -> TipWorkspace:
        """The workspace of a scenario's SDM under its limits."""
        return cls(scenario.sdm(), ReachLimits.from_scenario(scenario), rigid=rigid, **options)

    # -- the polar rows -------------------------------------------------------------------
    def _build_rows(self) -> None:
        lim = self.limits
        x, z = self._x, self._z
        r_lo = np.hypot(x, lim.min_depth + z)
        r_hi = np.hypot(x, lim.max_depth + z)
        r0, r1 = float(np.min(r_lo)), float(np.max(r_hi))
        n_rows = int(math.ceil((r1 - r0) / self.row_step)) + 1  # first and last row on the set's ends
        h = (r1 - r0) / (n_rows - 1)
        self.row_step = h
        self.r0 = r0
        r = np.linspace(r0, r1, n_rows)
        los, his, rows = [], [], []
        for start in range(0, n_rows, 512):  # rows in blocks: bounded memory
            rb = r[start:start + 512, None]
            lo, hi, row = _row_intervals(rb, x, z, r_lo, r_hi, lim)
            los.append(lo)
            his.append(hi)
            rows.append(row + start)
        lo = np.concatenate(los)
        hi = np.concatenate(his)
        row = np.concatenate(rows)
        lo, hi, row = _merge_intervals(lo, hi, row)
        self.r = r
        # Per row, up to m disjoint intervals [phi_lo, phi_hi] (NaN padded), ascending.
        counts = np.bincount(row, minlength=n_rows)
        m = max(int(counts.max()) if len(counts) else 0, 1)
        slot = np.arange(len(row)) - np.repeat(np.cumsum(counts) - counts, counts)
        self.phi_lo = np.full((n_rows, m), np.nan)
        self.phi_hi = np.full((n_rows, m), np.nan)
        self.phi_lo[row, slot] = lo
        self.phi_hi[row, slot] = hi
        # Volume of the solid: the integral over r of 2 pi r^2 (cos lo - cos hi), trapezoidal.
        caps = np.nansum(np.cos(self.phi_lo) - np.cos(self.phi_hi), axis=1)
        f = 2.0 * math.pi * r * r * caps
        self.volume = float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(r)))
        for arr in (self.r, self.phi_lo, self.phi_hi, self.cables):
            arr.setflags(write=False)
        self.r_max = float(r[-1])
        finite = np.isfinite(self.phi_hi)
        self.phi_max = float(np.max(self.phi_hi[finite])) if finite.any() else 0.0

    # -- point tests ----------------------------------------------------------------------
    def contains(self, points_hole: object) -> np.ndarray:
        """Bool per point (N, 3) [m], hole frame: the tip centre can be there."""
        rho, z = _meridian(points_hole)
        return self._contains_rz(rho, z)

    def _contains_rz(self, rho: np.ndarray, z: np.ndarray) -> np.ndarray:
        r = np.hypot(rho, z)
        phi = np.arctan2(rho, z)
        j = np.rint((r - self.r0) / self.row_step)
        ok = (j >= 0) & (j < len(self.r))
        out = np.zeros(len(r), dtype=bool)
        jj = j[ok].astype(np.intp)
        p = phi[ok, None]
        out[ok] = np.any((p >= self.phi_lo[jj]) & (p <= self.phi_hi[jj]), axis=1)
        return out

    def tip_reachable(self, points_world: object, hole: HoleFrame) -> np.ndarray:
        """Bool per world point (N, 3) [m]: the tip centre can be there through ``hole``."""
        return self.contains(hole.to_hole(np.asarray(points_world, dtype=float).reshape(-1, 3)))

    def distance(self, points_hole: object, *, limit: float, exact: bool = True) -> np.ndarray:
        """Distance [m] of each point (N, 3), hole frame, to the reachable tip set; points
        farther than ``limit`` [m] get a value above ``limit``.

        The meridian section is rasterised at ``cell`` over the points' neighbourhood and
        its distance transform gives the distance between cell centres (within about a
        cell of the true one). With ``exact``, the points within ``limit`` (plus two
        cells) get the distance to the polar rows' arcs instead, which exceeds the true
        distance by at most ``row_step / 2`` and never falls below it.
        """
        from scipy import ndimage

        limit = finite_scalar(limit, "limit", lo=0.0, unit="m")
        rho, z = _meridian(points_hole)
        out = np.full(len(rho), np.inf)
        if len(rho) == 0:
            return out
        h = self.cell
        pad = limit + 2 * h
        # The part of the section that can lie within `limit` of the points: their (rho, z)
        # box grown by `limit` (and the raster's own pad), cut to rho >= 0 and r <= r_max + pad.
        top = self.r_max + pad
        rho_lo = max(0.0, float(rho.min()) - pad)
        rho_hi = min(top, float(rho.max()) + pad)
        z_lo = max(-top, float(z.min()) - pad)
        z_hi = min(top, float(z.max()) + pad)
        if rho_hi <= rho_lo or z_hi <= z_lo:
            return out
        rho_c = rho_lo + h * (0.5 + np.arange(max(1, math.ceil((rho_hi - rho_lo) / h))))
        z_c = z_lo + h * (0.5 + np.arange(max(1, math.ceil((z_hi - z_lo) / h))))
        rr, zz = np.meshgrid(rho_c, z_c, indexing="ij")
        section = self._contains_rz(rr.ravel(), zz.ravel()).reshape(rr.shape)
        if not section.any():
            return out
        field = ndimage.distance_transform_edt(~section, sampling=h)
        # Continuous coordinates of the points in the raster (cell centres at integers).
        ci = np.clip((rho - rho_c[0]) / h, 0.0, len(rho_c) - 1)
        cj = np.clip((z - z_c[0]) / h, 0.0, len(z_c) - 1)
        inside = (rho <= rho_hi) & (z >= z_lo) & (z <= z_hi)  # rho >= rho_lo always
        out[inside] = ndimage.map_coordinates(field, np.vstack([ci[inside], cj[inside]]), order=1)
        # Points beyond the raster are farther than `limit` from every section cell in it.
        out[~inside] = np.inf
        # Near `limit`, the raster's distance (between cell centres) is replaced by the
        # distance to the rows' arcs: never below the true distance, at most row_step / 2 above.
        if exact:
            near = out <= limit + 2 * h
            if near.any():
                out[near] = self._row_distance(rho[near], z[near], limit + 2 * h)
        return out

    def _row_distance(self, rho: np.ndarray, z: np.ndarray, limit: float) -> np.ndarray:
        """Distance [m] from points (rho, z) to the arcs {r = r_j, phi in the row's intervals}
        of every row within ``limit`` of them (inf if none)."""
        r_p = np.hypot(rho, z)
        phi = np.arctan2(rho, z)
        span = int(math.ceil(limit / self.row_step)) + 1
        offsets = np.arange(-span, span + 1)
        out = np.full(len(r_p), np.inf)
        n_rows = len(self.r)
        for start in range(0, len(r_p), 2048):
            rp = r_p[start:start + 2048, None]
            ph = phi[start:start + 2048, None, None]
            j = np.rint((rp - self.r0) / self.row_step).astype(np.intp) + offsets  # (n, rows)
            valid = (j >= 0) & (j < n_rows)
            jc = np.clip(j, 0, n_rows - 1)
            lo, hi = self.phi_lo[jc], self.phi_hi[jc]  # (n, rows, m)
            gap = np.where(ph < lo, lo - ph, np.where(ph > hi, ph - hi, 0.0))  # NaN where no interval
            rj = self.r[jc][..., None]
            d2 = rp[..., None] ** 2 + rj * rj - 2.0 * rp[..., None] * rj * np.cos(gap)
            d2 = np.where(valid[..., None] & np.isfinite(d2), d2, np.inf)
            out[start:start + 2048] = np.sqrt(np.maximum(d2.min(axis=(1, 2)), 0.0))
        return out

    def within(self, points_hole: object, radius: float) -> np.ndarray:
        """Bool per point (N, 3), hole frame: within ``radius`` [m] of a reachable tip
        position (the cutter sphere of that radius can touch it)."""
        radius = finite_scalar(radius, "radius", lo=0.0, unit="m")
        pts = np.asarray(points_hole, dtype=float).reshape(-1, 3)
        out = self.contains(pts)
        rest = np.nonzero(~out)[0]
        if len(rest) == 0:
            return out
        rough = self.distance(pts[rest], limit=radius, exact=False)
        band = 3 * self.cell  # the raster's distance is this close to the true one
        out[rest[rough < radius - band]] = True
        unsure = rest[np.abs(rough - radius) <= band]
        if len(unsure):
            rho, z = _meridian(pts[unsure])
            out[unsure] = self._row_distance(rho, z, radius) <= radius
        return out

    def section(self, rho: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Bool raster of the meridian section at the given (rho, z) [m] (same shapes)."""
        rho = np.asarray(rho, dtype=float)
        z = np.asarray(z, dtype=float)
        return self._contains_rz(rho.ravel(), z.ravel()).reshape(rho.shape)


def _meridian(points_hole: object) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points_hole, dtype=float)
    if pts.ndim not in (1, 2) or pts.shape[-1] != 3:
        raise InputError(f"points must have shape (N, 3) or (3,), got {pts.shape}")
    pts = pts.reshape(-1, 3)
    if not np.all(np.isfinite(pts)):
        raise InputError("points must be finite")
    return np.hypot(pts[:, 0], pts[:, 1]), pts[:, 2]


def _row_intervals(r: np.ndarray, x: np.ndarray, z: np.ndarray, r_lo: np.ndarray, r_hi: np.ndarray,
                   lim: ReachLimits) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """phi intervals (lo, hi, row) of a block of rows ``r`` (B, 1), before merging.

    The SDM's tip curve is taken linear between cable samples. On segment k (samples k and
    k + 1, parameter t in [0, 1]) the depth window admits the row's radius where
    ``r_lo(t) <= r <= r_hi(t)``, both linear in t: a t-interval [t_a, t_b]. There beta =
    asin(x(t) / r) is monotone, so the segment gives beta in [beta(t_a), beta(t_b)] (in
    either order). Segments that join (t_b = 1, then t_a = 0) form a run along which beta
    is continuous: one interval [min beta - cone, max beta + cone] per run.
    """
    if len(x) == 1:  # one cable (the rigid tool): a segment of zero length
        x, z, r_lo, r_hi = (np.repeat(v, 2) for v in (x, z, r_lo, r_hi))
    t_a = np.zeros((len(r), len(x) - 1))
    t_b = np.ones_like(t_a)
    for lo_side, g in ((True, r_lo), (False, r_hi)):
        a, d = g[:-1], np.diff(g)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (r - a) / d  # where g(t) = r
        if lo_side:  # need g(t) <= r
            t_b = np.where(d > 0, np.minimum(t_b, t), t_b)
            t_a = np.where(d < 0, np.maximum(t_a, t), t_a)
            flat_bad = (d == 0) & (a > r)
        else:  # need g(t) >= r
            t_b = np.where(d < 0, np.minimum(t_b, t), t_b)
            t_a = np.where(d > 0, np.maximum(t_a, t), t_a)
            flat_bad = (d == 0) & (a < r)
        t_b = np.where(flat_bad, -1.0, t_b)
    feasible = t_a <= t_b
    dx = np.diff(x)
    with np.errstate(invalid="ignore"):
        b_a = np.arcsin(np.clip((x[:-1] + t_a * dx) / r, 0.0, 1.0))
        b_b = np.arcsin(np.clip((x[:-1] + t_b * dx) / r, 0.0, 1.0))
    seg_min = np.minimum(b_a, b_b)
    seg_max = np.maximum(b_a, b_b)
    n = t_a.shape[1]
    join = np.zeros_like(feasible)
    join[:, :-1] = feasible[:, :-1] & feasible[:, 1:] & (t_b[:, :-1] >= 1.0) & (t_a[:, 1:] <= 0.0)
    joined_before = np.zeros_like(feasible)
    joined_before[:, 1:] = join[:, :-1]
    row_s, k_s = np.nonzero(feasible & ~joined_before)
    row_e, k_e = np.nonzero(feasible & ~join)
    if len(row_s) == 0:
        empty = np.zeros(0)
        return empty, empty, np.zeros(0, dtype=np.intp)
    bounds = np.empty(2 * len(row_s), dtype=np.intp)
    bounds[0::2] = row_s * n + k_s
    bounds[1::2] = row_e * n + k_e + 1
    # reduceat over [start, end + 1) (a NaN appended so end + 1 is a valid index); the odd
    # slots, from one run's end to the next run's start, are dropped.
    b_min = np.minimum.reduceat(np.append(seg_min.ravel(), np.nan), bounds)[0::2]
    b_max = np.maximum.reduceat(np.append(seg_max.ravel(), np.nan), bounds)[0::2]
    lo = np.maximum(b_min - lim.cone, 0.0)
    hi = np.minimum(b_max + lim.cone, math.pi)
    return lo, hi, row_s


def _merge_intervals(lo: np.ndarray, hi: np.ndarray,
                     row: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge overlapping intervals within each row; the result is sorted by (row, lo)."""
    if len(lo) == 0:
        return lo, hi, row
    order = np.lexsort((lo, row))
    lo, hi, row = lo[order], hi[order], row[order]
    new_row = np.r_[True, row[1:] != row[:-1]]
    # Running maximum of hi within each row (a handful of intervals per row at most).
    run_hi = hi.copy()
    for i in np.nonzero(~new_row)[0]:
        run_hi[i] = max(run_hi[i], run_hi[i - 1])
    starts = new_row.copy()
    starts[1:] |= lo[1:] > run_hi[:-1]
    group = np.cumsum(starts) - 1
    out_lo = lo[starts]
    out_hi = np.full(len(out_lo), -np.inf)
    np.maximum.at(out_hi, group, hi)
    return out_lo, out_hi, row[starts]


# ------------------------------------------------------------------------------ a lesion
@dataclass(frozen=True, eq=False)
class HoleReach:
    """What one hole reaches of a lesion. Masks are over ``lesion.points()`` (read-only).

    Attributes:
        index: The hole (0 = [hole], 1... = implant.holes).
        hole: Its frame; radius: its radius epsilon [m].
        arm_reachable: The arm can put the shaft through it (the scenario's set-up solves).
        arm_message: Why not (one line), else None.
        tip_reachable: The tip centre can get to the voxel centre.
        reachable: The voxel centre lies within the cutter radius of a reachable tip position.
        rigid_reachable: The same for a rigid tool (the SDM held straight).
        workspace_volume: Volume of the reachable tip set [m^3].
        cuttable: The voxel can be cut while the cutter cuts at most the over-cut tolerance
            outside the lesion: within the cutter radius of a reachable tip position at
            least ``radius - tolerance`` inside the lesion (a subset of ``reachable``).
    """

    index: int
    hole: HoleFrame
    radius: float
    arm_reachable: bool
    arm_message: str | None
    tip_reachable: np.ndarray
    reachable: np.ndarray
    rigid_reachable: np.ndarray
    workspace_volume: float
    cuttable: np.ndarray

    def __post_init__(self) -> None:
        for name in ("tip_reachable", "reachable", "rigid_reachable", "cuttable"):
            arr = np.asarray(getattr(self, name), dtype=bool).copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def tip_reachable_fraction(self) -> float:
        return _fraction(self.tip_reachable)

    @property
    def reachable_fraction(self) -> float:
        return _fraction(self.reachable)

    @property
    def rigid_reachable_fraction(self) -> float:
        return _fraction(self.rigid_reachable)

    @property
    def cuttable_fraction(self) -> float:
        return _fraction(self.cuttable)

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "rcm_mm": [round(v, 9) for v in (self.hole.origin * 1e3).tolist()],  # no m -> mm noise
            "axis": self.hole.axis.tolist(),
            "workspace_volume_ml": self.workspace_volume * _ML,
            "tip_reachable_fraction": self.tip_reachable_fraction,
            "reachable_fraction": self.reachable_fraction,
            "rigid_reachable_fraction": self.rigid_reachable_fraction,
            "cuttable_fraction": self.cuttable_fraction,
            "arm_reachable": self.arm_reachable,
            "arm_message": self.arm_message,
        }


def _reaches_through(ws: TipWorkspace, hole: HoleFrame) -> Callable[[np.ndarray], np.ndarray]:
    """World points (N, 3) -> bool (N,): the tip centre reaches them through ``hole``."""
    return lambda p: ws.contains(hole.to_hole(p))


def _fraction(mask: np.ndarray) -> float:
    return float(np.count_nonzero(mask) / mask.size) if mask.size else 0.0


@dataclass(frozen=True, eq=False)
class ReachReport:
    """Reach of a lesion through every hole of the cup.

    Attributes:
        lesion: The lesion (fractions are of its volume; masks over ``lesion.points()``).
        cutter_radius: Radius of the cutter sphere at the tip [m].
        holes: One :class:`HoleReach` per hole, by index.
        ranking: Hole indices, best first: arm-reachable holes by reachable fraction (then
            tip-reachable fraction, then index), then the holes the arm cannot reach.
        union: Greedy order of the arm-reachable holes, each with the reachable fraction of
            the union of it and the holes before it.
        union_cuttable: The cuttable fraction of the same unions, in the same order.
        overcut_tolerance: The tolerance the cuttable masks keep [m].
        workspace, rigid_workspace: The tip sets used (the same for every hole).
        collision: Collision-aware reach (shaft and body in free space), when it is on.
    """

    lesion: Lesion
    cutter_radius: float
    holes: tuple[HoleReach, ...]
    ranking: tuple[int, ...]
    union: tuple[tuple[int, float], ...]
    workspace: TipWorkspace = field(repr=False)
    rigid_workspace: TipWorkspace = field(repr=False)
    collision: CollisionReach | None = field(default=None, repr=False)  # planning/collision_reach.py
    union_cuttable: tuple[float, ...] = ()
    overcut_tolerance: float = 0.0

    @property
    def best(self) -> HoleReach:
        """The best-ranked hole."""
        return self.holes[self.ranking[0]]

    def to_json(self) -> dict[str, Any]:
        """The content of ``reach.json`` (units in the key names)."""
        edges = np.linalg.norm(self.lesion.affine[:3, :3], axis=0) * 1e3
        voxel: float | list[float] = (float(edges[0]) if np.allclose(edges, edges[0], rtol=1e-9)
                                      else edges.tolist())
        data = {
            "lesion_volume_ml": self.lesion.volume * _ML,
            "voxel_mm": voxel,
            "cutter_radius_mm": self.cutter_radius * 1e3,
            "holes": [h.to_json() for h in self.holes],
            "ranking": list(self.ranking),
            "overcut_tolerance_mm": self.overcut_tolerance * 1e3,
            "union": [{"index": i, "reachable_fraction": f, "cuttable_fraction": c}
                      for (i, f), c in zip(self.union, self.union_cuttable)],
        }
        return self.collision.annotate(data) if self.collision is not None else data


def reach(scenario: Scenario, lesion: Lesion, *, cutter_radius: float | None = None,
          workspace: TipWorkspace | None = None, rigid_workspace: TipWorkspace | None = None,
          reporter: Reporter = SILENT, collision: bool | None = None,
          free_space: Lesion | None = None) -> ReachReport:
    """Which voxels of ``lesion`` the SDM reaches through each hole of ``scenario``'s cup.

    Args:
        scenario: Gives the SDM, the limits and the holes ([hole] and implant.holes).
        lesion: The lesion, world frame.
        cutter_radius: Cutter sphere radius [m] (default: the scenario's lesion.cutter_radius_mm).
        workspace, rigid_workspace: Precomputed tip sets of this scenario (optional).
        reporter: Receives the phase (``reach``) and the holes done (a job: it writes nothing;
            :func:`rcmsnake.outputs.write_reach` writes ``reach.json`` and the figures).
        collision: Also compute collision-aware reach (default: the scenario's
            ``collision.enabled``); see :mod:`rcmsnake.planning.collision_reach`.
        free_space: A CT free-space mask on the lesion's grid (needs collision on).

    Raises:
        UnreachableError: no hole the arm can use reaches any voxel of the lesion.
    """
    from ..scenario.schema import initial_configuration

    if not isinstance(lesion, Lesion):
        raise InputError(f"lesion must be a Lesion, got {type(lesion).__name__}")
    if cutter_radius is None:
        cutter_radius = scenario.data["lesion"]["cutter_radius_mm"] * 1e-3
    cutter_radius = finite_scalar(cutter_radius, "cutter radius", lo=0.0, lo_open=True, hi=0.02, unit="m")
    holes = scenario.holes()
    reporter.phase("reach", f"of {lesion.voxel_count} voxels through {len(holes)} hole(s)")
    ws = workspace or TipWorkspace.from_scenario(scenario)
    rigid = rigid_workspace or TipWorkspace.from_scenario(scenario, rigid=True)
    points = lesion.points()
    tolerance = scenario.data["lesion"]["overcut_tolerance_mm"] * 1e-3
    from .sweep_field import LesionField, cuttable_voxels

    lesion_field = LesionField(lesion.mask, lesion.affine)
    inside = tuple(lesion.indices.T)
    robot = scenario.robot()
    d = scenario.data
    seed = np.radians(d["robot"]["seed_joints_deg"])
    depth0 = d["insertion"]["initial_depth_mm"] * 1e-3
    cable0 = d["fixtures"]["cable_min_mm"] * 1e-3
    results = []
    for index, (hole, radius) in enumerate(holes):
        message = None
        try:
            scenario.through_hole(index)  # the hole's own consistency (radius vs margin)
            initial_configuration(robot, hole.origin, hole.axis, depth0, seed, cable0,
                                  allow_below_base=scenario.allows("below_base"))
        except RcmSnakeError as err:
            message = f"hole {index}: {err}"
        local = hole.to_hole(points)
        within = ws.within(local, cutter_radius)
        cuttable = within & cuttable_voxels(lesion_field, _reaches_through(ws, hole),
                                            cutter_radius, min(tolerance, 0.999 * cutter_radius))[inside]
        results.append(HoleReach(
            index=index, hole=hole, radius=radius, arm_reachable=message is None, arm_message=message,
            tip_reachable=ws.contains(local), reachable=within,
            rigid_reachable=rigid.within(local, cutter_radius), workspace_volume=ws.volume,
            cuttable=cuttable,
        ))
        reporter.progress(index + 1, len(holes), "holes")
    usable = [h for h in results if h.arm_reachable]
    if not usable:
        raise ScenarioError(
            f"{scenario.origin}: the {robot.arm.name} can reach none of the cup's {len(results)} holes: "
            f"{results[0].arm_message}"
        )
    if not any(h.reachable.any() for h in usable):
        raise UnreachableError(_out_of_reach_message(lesion, usable, ws, cutter_radius))
    key = {h.index: (-h.reachable_fraction, -h.tip_reachable_fraction, h.index) for h in results}
    ranking = tuple(sorted((h.index for h in usable), key=key.__getitem__)) + tuple(
        h.index for h in results if not h.arm_reachable)
    union = _greedy_union(usable)
    covered = np.zeros(len(points), dtype=bool)
    union_cuttable = []
    for i, _ in union:
        covered |= results[i].cuttable
        union_cuttable.append(_fraction(covered))
    return ReachReport(lesion, cutter_radius, tuple(results), ranking, union, ws, rigid,
                       _collision(scenario, lesion, results, cutter_radius, collision, free_space, reporter),
                       tuple(union_cuttable), tolerance)


def _collision(scenario: Scenario, lesion: Lesion, results: list[HoleReach], cutter_radius: float,
               collision: bool | None, free_space: Lesion | None,
               reporter: Reporter) -> CollisionReach | None:
    """Collision-aware reach when asked for (the argument, else the scenario), else None."""
    from .collision_reach import collision_reach
    from .freespace import CollisionSettings

    on = scenario.data["collision"]["enabled"] if collision is None else bool(collision)
    if free_space is not None and not on:
        raise InputError("a free-space mask needs collision-aware reach: pass collision=True")
    if not on:
        return None
    if free_space is not None and not isinstance(free_space, Lesion):
        raise InputError(f"free_space must be a Lesion (a voxel grid), got {type(free_space).__name__}")
    settings = CollisionSettings.from_scenario(scenario)
    reporter.phase("collision", f"shaft and body in free space through {len(results)} hole(s)")
    return collision_reach(settings, scenario.sdm(), ReachLimits.from_scenario(scenario), lesion, results,
                           cutter_radius, free_space=free_space)


def _greedy_union(usable: list[HoleReach]) -> tuple[tuple[int, float], ...]:
    covered = np.zeros_like(usable[0].reachable)
    left = list(usable)
    order = []
    while left:
        gains = [np.count_nonzero(h.reachable & ~covered) for h in left]
        best = int(np.argmax(gains))  # ties: the lower index (left keeps index order)
        h = left.pop(best)
        covered = covered | h.reachable
        order.append((h.index, _fraction(covered)))
    return tuple(order)


def _out_of_reach_message(lesion: Lesion, usable: list[HoleReach], ws: TipWorkspace,
                          cutter_radius: float) -> str:
    parts = []
    for h in usable:
        r = np.linalg.norm(h.hole.to_hole(lesion.points()), axis=1) * 1e3
        parts.append(f"hole {h.index}: {r.min():.0f}-{r.max():.0f} mm from its RCM")
    hole0 = next((h.hole for h in usable if h.index == 0), None)  # the frame of hole-frame files
    hint = "" if hole0 is None else out_of_reach_hint(
        lesion.points(), hole0, lesion.frame, lambda p: float(np.mean(ws.within(p, cutter_radius))),
        option="--frame")
    return (
        f"{lesion.source}: the lesion is entirely out of reach of every hole the arm can use "
        f"({'; '.join(parts)}); the tip reaches {ws.r0 * 1e3:.0f}-{ws.r_max * 1e3:.0f} mm from the RCM "
        f"within {math.degrees(ws.phi_max):.0f} deg of the hole axis (cutter radius "
        f"{cutter_radius * 1e3:g} mm){hint}"
    )


def reach_summary(report: ReachReport) -> str:
    """The printed table: per hole, the lesion shares reached by the SDM and by a rigid tool."""
    lines = [
        f"lesion {report.lesion.source}: {report.lesion.volume * _ML:.2f} mL, "
        f"{report.lesion.voxel_count} voxels; cutter radius {report.cutter_radius * 1e3:g} mm; "
        f"tip workspace {report.workspace.volume * _ML:.0f} mL (rigid tool "
        f"{report.rigid_workspace.volume * _ML:.0f} mL)",
        f"{'hole':>4}  {'tip reaches':>11}  {'cutter reaches':>14}  {'rigid tool':>10}  arm",
    ]
    for i in report.ranking:
        h = report.holes[i]
        lines.append(f"{h.index:>4}  {h.tip_reachable_fraction * 100:>10.1f}%  "
                     f"{h.reachable_fraction * 100:>13.1f}%  {h.rigid_reachable_fraction * 100:>9.1f}%  "
                     f"{'yes' if h.arm_reachable else 'NO: ' + str(h.arm_message)}")
    union = ", ".join(f"+{i}: {f * 100:.1f}%" for i, f in report.union)
    lines.append(f"ranking {list(report.ranking)}; union (greedy) {union}")
    if report.collision is not None:
        from .collision_reach import collision_summary

        lines.extend(collision_summary(report.collision))
    lines.append("published: Murphy 2014 SDM >98.8% vs rigid <=50% (lesion coverage); "
                 "Sefati 2021 91% vs 54% (workspace behind the cup)")
    return "\n".join(lines)
