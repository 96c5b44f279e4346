"""The SDM's reachable tip set through one RCM under the scenario's limits.

This module's one job is the tip workspace (:class:`TipWorkspace`) under the insertion
window, shaft cone and cable range (:class:`ReachLimits`).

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
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import InputError
from ..validation import finite_scalar

if TYPE_CHECKING:  # pragma: no cover
    from ..kinematics.sdm import SDM
    from ..scenario.schema import Scenario
    from .paths import HoleFrame

__all__ = ["ReachLimits", "TipWorkspace", "straight_cable"]


# [m] The coarsest row step and raster cell accepted (finer by far than the tip set they sample).
_MAX_GRID_STEP = 1e-3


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
        ins, fx = scenario.settings.insertion, scenario.settings.fixtures
        return cls(ins.min_depth, ins.max_depth, fx.cone_max, fx.cable_min, fx.cable_max)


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
        self.row_step = finite_scalar(row_step, "row_step", lo=0.0, lo_open=True, hi=_MAX_GRID_STEP, unit="m")
        self.cell = finite_scalar(cell, "cell", lo=0.0, lo_open=True, hi=_MAX_GRID_STEP, unit="m")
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
        lo, hi, row = _all_row_intervals(r, x, z, r_lo, r_hi, lim)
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


def _all_row_intervals(r: np.ndarray, x: np.ndarray, z: np.ndarray, r_lo: np.ndarray, r_hi: np.ndarray,
                       lim: ReachLimits) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """phi intervals (lo, hi, row) of the rows ``r`` (R,), before merging: the compiled
    loop (``sweep_kernel``, the same operations) or :func:`_row_intervals` in blocks."""
    from . import sweep_kernel

    kernel = sweep_kernel.kernel
    if kernel is not None:
        if len(x) == 1:  # one cable (the rigid tool): a segment of zero length
            x, r_lo, r_hi = (np.repeat(v, 2) for v in (x, r_lo, r_hi))
        args = [np.ascontiguousarray(v, dtype=float) for v in (r, x, r_lo, r_hi)]
        cap = 4 * len(r)
        while True:
            lo, hi, row = np.empty(cap), np.empty(cap), np.empty(cap)
            count = kernel.row_intervals(*args, float(lim.cone), lo, hi, row)
            if count <= cap:
                return lo[:count], hi[:count], row[:count].astype(np.intp)
            cap = count
    los, his, rows = [], [], []
    for start in range(0, len(r), 512):  # rows in blocks: bounded memory
        lo, hi, row = _row_intervals(r[start:start + 512, None], x, z, r_lo, r_hi, lim)
        los.append(lo)
        his.append(hi)
        rows.append(row + start)
    return np.concatenate(los), np.concatenate(his), np.concatenate(rows)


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
