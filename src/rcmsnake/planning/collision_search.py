"""Collision-free tip positions through one hole: the search of collision-aware reach.

This module's one job is :class:`CollisionSearch`: for a tip position, whether some
configuration puts it there with the rigid shaft and the SDM's body inside the free space F
(:mod:`rcmsnake.planning.freespace`); :mod:`~rcmsnake.planning.collision_reach` runs it over
a lesion.

**The family of configurations of a tip.** A configuration is the shaft's direction ``u``
through the RCM (2), the snake base's depth ``d`` along it, the cable ``c`` and the roll of
the bending plane about the shaft: five parameters for a 3-D tip, so the configurations
that put the tip at ``q`` (hole frame) form a 2-D family. For a cable ``c`` (tip
``(x_b, z_b)`` in the snake-base frame), ``|q| = |(x_b, d + z_b)|`` fixes the depth
``d = sqrt(|q|^2 - x_b^2) - z_b`` and the angle ``beta = asin(|x_b| / |q|)`` between the shaft
and ``q``; the shaft lies on the cone of half-angle ``beta`` about ``q``, at an angle
``gamma`` about it, and the bending plane is the plane of ``u`` and ``q`` (the roll follows).
So the family is ``(c, gamma)``: ``u = cos(beta) q^ + sin(beta) w(gamma)``, with the body
bending towards ``e = sin(beta) q^ - cos(beta) w``, ``w(gamma) = cos(gamma) a + sin(gamma) b``
(``a`` the direction from ``q`` towards the hole axis, ``b = q^ x a``). The shaft tilt is
``cos(psi) = cos(beta) cos(theta_q) + sin(beta) sin(theta_q) cos(gamma)``, so the tilt limit
``psi <= psi_max`` is an interval of gamma about 0, solved in closed form. The rigid tool
(the SDM held straight, ``x_b = 0``) has a 0-D family: ``u = q^``.

**The search.** Tip positions are tested on the free-space field's cells (0.5 mm): every
cell centre within the cutter radius of a lesion voxel, in F, and inside the tip set the
cup allows (:class:`~rcmsnake.planning.reach.TipWorkspace` with the cone cut to the bore's
tilt limit). For each, the cables of a fine table (401, the straight one among them) whose
depth lies in the window and whose ``beta`` lets some ``gamma`` meet the tilt limit are
taken (at most ``cables_per_tip`` = 64 of them, evenly spread), each with the gamma interval
sampled so that no body point moves more than ``gamma_step`` [m] between samples. A
configuration is collision-free when every shaft ball (from the cup's outer face to the
snake base) and every body sample (kinematics/body.py) keeps its clearance in F's distance
field. The tilt limit ``psi_max`` is the cone, the bore's limit and the largest tilt at
which any shaft at the minimum depth is free (found on a 0.1 deg grid, plus one step):
beyond it no configuration is free, so the search does not sample there. Cells are tested
coarse first (every second cell per axis), then only those still needed: within the cutter
radius of a voxel no free tip reaches yet.

**Compiled.** :meth:`CollisionSearch.free_tips` runs the kernel of
:mod:`~rcmsnake.planning.collision_kernel` (``_collision.c``) when it is built: the same
configurations by the same formulas, tip by tip, stopping at a tip's first free
configuration and at a configuration's first sample short of its clearance. The numpy path
(:meth:`CollisionSearch.free_tips_python`, vectorised in stages over many configurations)
stays the reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..kinematics.body import BodyModel
from . import collision_kernel
from .freespace import FreeSpace
from .reach import ReachLimits, straight_cable

__all__ = ["CollisionSearch", "ShaftDirections"]

_SHAFT_SPACING = 1e-3  # [m] shaft balls: a 3 mm shaft's wall covered to 0.04 mm

@dataclass(frozen=True, eq=False)
class ShaftDirections:
    """The free shaft directions of one hole at the minimum depth: an explicit value that the
    SDM's and the rigid tool's searches of a hole share (:meth:`of`).

    Attributes:
        table: (tilts, azimuths) bool, a direction near one whose shaft from the cup's
            outer face to the minimum depth is free (grown by a grid step).
        psi_step, az_step: The grid's steps [rad].
        tilt_limit: Largest tilt [rad] at which such a shaft is free, plus a step (capped by
            the cone and the bore's limit); 0 when none is.
        key: What it was built from (the hole, face, minimum depth, cone, bore limit, shaft
            radius and the field's shape), checked by the search that is given it.
    """

    table: np.ndarray
    psi_step: float
    az_step: float
    tilt_limit: float
    key: tuple[float, ...]

    @staticmethod
    def _key(space: FreeSpace, limits: ReachLimits) -> tuple[float, ...]:
        s = space.settings
        return (float(space.index), space.half_thickness, limits.min_depth, limits.cone,
                s.cup_tilt_limit(space.index), s.shaft_radius, *map(float, space.shape))

    @classmethod
    def of(cls, space: FreeSpace, limits: ReachLimits, step: float = math.radians(0.1),
           azimuths: int = 360) -> ShaftDirections:
        """Largest tilt (on a ``step`` grid, plus a step) at which a shaft at the minimum
        depth is free for some azimuth; deeper shafts have more balls, so no larger tilt."""
        from scipy import ndimage

        s = space.settings
        face = space.half_thickness
        top = min(limits.cone, s.cup_tilt_limit(space.index))
        psis = np.arange(0.0, top + step, step)
        az = np.linspace(0.0, 2 * math.pi, azimuths, endpoint=False)
        depth = np.linspace(face, limits.min_depth, max(2, int(math.ceil(
            (limits.min_depth - face) / _SHAFT_SPACING)) + 1))
        ca, sa = np.cos(az), np.sin(az)
        table = np.zeros((len(psis), azimuths), dtype=bool)
        for i, psi in enumerate(psis):  # a tilt at a time: (azimuths, balls, 3), cache-sized
            u = np.stack([math.sin(psi) * ca, math.sin(psi) * sa, np.full_like(az, math.cos(psi))], 1)
            table[i] = np.all(space.clearance(depth[None, :, None] * u[:, None, :]) >= s.shaft_radius, axis=1)
        free_rows = np.flatnonzero(table.any(axis=1))
        best = float(psis[free_rows[-1]]) if len(free_rows) else -1.0
        # The free shaft directions, grown by a grid step (azimuth wraps): a direction far from
        # every free one on the grid is not free.
        grown = ndimage.binary_dilation(np.concatenate([table[:, -1:], table, table[:, :1]], axis=1),
                                        structure=np.ones((3, 3), dtype=bool))[:, 1:-1]
        grown[0] = grown[: min(2, len(grown))].any(axis=0).any()  # psi = 0: one direction
        grown.setflags(write=False)
        return cls(grown, step, 2 * math.pi / azimuths, min(top, best + step) if best >= 0 else 0.0,
                   cls._key(space, limits))


class CollisionSearch:
    """Collision-free tip positions through one hole (see the module doc).

    Args:
        space: The hole's free space and distance field.
        body: The SDM's body model.
        limits: Insertion window, cone, cable range.
        rigid: The rigid tool (the SDM held straight).
        cables: Cable table size; cables_per_tip: most cables tried per tip (the defaults
            are reach's: against a search 10x denser in cables and gamma, they miss 0.3 % of
            the free tips near a lesion, 24 of 401 missed 0.65 %, 24 of 201 0.9 %).
        gamma_step: Largest move of a body point between gamma samples [m].
        max_gammas: Most gamma samples per cable.
        shafts: The hole's free shaft directions (:meth:`ShaftDirections.of` of the same
            space and limits; the SDM's and the rigid tool's searches share it); None: built.
    """

    def __init__(self, space: FreeSpace, body: BodyModel, limits: ReachLimits, *, rigid: bool = False,
                 cables: int = 401, cables_per_tip: int = 64, gamma_step: float = 0.25e-3,
                 max_gammas: int = 32, shafts: ShaftDirections | None = None) -> None:
        self.space, self.body, self.limits, self.rigid = space, body, limits, rigid
        s = space.settings
        self.shaft_radius = s.shaft_radius
        self.face = space.half_thickness  # the cup's outer face: the shaft is in bone beyond
        self.cup_limit = s.cup_tilt_limit(space.index)
        straight = straight_cable(body.sdm, limits.cable_lo, limits.cable_hi)
        if rigid:
            table = np.array([straight])
        else:
            table = np.union1d(np.linspace(limits.cable_lo, limits.cable_hi, cables), [straight])
        tips = np.array([body.sdm.tip(float(c)) for c in table])
        self.cables = table
        self.tx, self.tz = tips[:, 0], tips[:, 2]
        if rigid:
            self.tx = np.zeros(1)  # exactly straight
        pts, clear = body.samples_from_tips(self.tx, self.tz)
        self.body_points = pts  # (J, K, 3), base frame, bending towards +x when tx > 0
        # Mirrored so that every body bends towards +e (e: from the shaft towards the tip).
        self.body_points[..., 0] *= np.where(self.tx < 0, -1.0, 1.0)[:, None]
        self.body_clearance = clear
        self.cables_per_tip = cables_per_tip
        self.gamma_step = gamma_step
        self.max_gammas = max_gammas
        self.n_shaft = int(math.ceil((limits.max_depth - self.face) / _SHAFT_SPACING)) + 1
        if shafts is None:
            shafts = ShaftDirections.of(space, limits)
        elif shafts.key != ShaftDirections._key(space, limits):
            raise InputError("the shaft directions were built for another hole, free space or limits")
        self.shafts = shafts
        self.psi_max = min(limits.cone, self.cup_limit, shafts.tilt_limit)
        # The kernel's inputs, built once (C-contiguous, typed).
        balls = body.balls
        first = [0, balls - 1, balls]
        spread = list(range(2, balls - 1, 4))
        rest = [i for i in range(self.body_points.shape[1]) if i not in first and i not in spread]
        self._stages = (first, spread, rest)
        self._order = np.array(first + spread + rest, dtype=np.int64)
        self._shaft_frac = np.linspace(1.0, 0.0, self.n_shaft)
        self._to_index = np.ascontiguousarray(space.field_to_index[:3], dtype=float)

    def _shaft_free_direction(self, u: np.ndarray) -> np.ndarray:
        """Bool per shaft direction (N, 3): near a direction whose shaft at the minimum depth is free."""
        sh = self.shafts
        psi = np.arccos(np.clip(u[:, 2], -1.0, 1.0))
        i = np.minimum(np.rint(psi / sh.psi_step).astype(np.intp), len(sh.table) - 1)
        j = np.rint(np.arctan2(u[:, 1], u[:, 0]) / sh.az_step).astype(np.intp) % sh.table.shape[1]
        return sh.table[i, j]

    # -- configurations ------------------------------------------------------------------
    def _families(self, q: np.ndarray) -> tuple[np.ndarray, ...]:
        """Configurations of tips q (N, 3): per config the tip's row, the cable's row, the
        depth, u, e (N_cfg,) / (N_cfg, 3); in a round-robin order per tip."""
        lim = self.limits
        r = np.linalg.norm(q, axis=1)
        qh = q / np.maximum(r, 1e-12)[:, None]
        cos_t = np.clip(qh[:, 2], -1.0, 1.0)
        sin_t = np.sqrt(np.maximum(1.0 - cos_t**2, 0.0))
        ax = np.abs(self.tx)
        q2 = r[:, None] ** 2 - (ax * ax)[None, :]
        with np.errstate(invalid="ignore"):
            d = np.sqrt(q2) - self.tz[None, :]
        tip_i, cab_j = np.nonzero((q2 > 0) & (d >= lim.min_depth) & (d <= lim.max_depth))
        # The cone about the tip direction must meet the tilt limit: |theta - beta| <= psi_max.
        theta_q = np.arccos(cos_t)
        beta_p = np.arcsin(np.clip(ax[cab_j] / r[tip_i], 0.0, 1.0))
        fit = np.abs(theta_q[tip_i] - beta_p) <= self.psi_max + 1e-12
        tip_i, cab_j = tip_i[fit], cab_j[fit]
        # Spread at most cables_per_tip of each tip's admissible cables.
        if len(tip_i) == 0:
            empty = np.zeros(0, dtype=np.intp)
            return empty, empty, np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        counts = np.bincount(tip_i, minlength=len(q))
        rank = np.arange(len(tip_i)) - np.repeat(np.cumsum(counts) - counts, counts)
        n_i = counts[tip_i]
        take = np.minimum(n_i, self.cables_per_tip)
        keep = (rank * take) // n_i != ((rank - 1) * take) // n_i  # evenly spaced picks
        keep |= rank == 0
        tip_i, cab_j = tip_i[keep], cab_j[keep]
        dd = d[tip_i, cab_j]
        sb = ax[cab_j] / r[tip_i]
        bb = np.arcsin(np.clip(sb, 0.0, 1.0))
        cb = np.sqrt(np.maximum(1.0 - sb * sb, 0.0))
        den = sb * sin_t[tip_i]
        with np.errstate(divide="ignore", invalid="ignore"):
            kappa = (math.cos(self.psi_max) - cb * cos_t[tip_i]) / den
        gm = np.where(den > 1e-12, np.arccos(np.clip(kappa, -1.0, 1.0)), math.pi)
        reach_far = dd * np.sin(bb) + np.abs(self.tx[cab_j]) + 1e-3
        n_g = np.clip(np.ceil(2 * gm * reach_far / self.gamma_step).astype(np.intp) + 1, 1, self.max_gammas)
        n_g = np.where(gm < 1e-12, 1, n_g)
        rep = np.repeat(np.arange(len(tip_i)), n_g)
        k = np.arange(len(rep)) - np.repeat(np.cumsum(n_g) - n_g, n_g)
        full = gm[rep] >= math.pi - 1e-12
        ng = n_g[rep].astype(float)
        frac = np.where(ng > 1, k / np.maximum(ng - 1, 1), 0.5)
        gamma = np.where(full, 2 * math.pi * k / ng, -gm[rep] + 2 * gm[rep] * frac)
        ti, cj = tip_i[rep], cab_j[rep]
        # The frame about q: a towards the axis (any normal on the axis itself), b = q^ x a.
        qv = qh[ti]
        zhat = np.array([0.0, 0.0, 1.0])
        a = zhat[None, :] - qv[:, 2:3] * qv
        na = np.linalg.norm(a, axis=1)
        a_fallback = np.cross(qv, [0.0, 1.0, 0.0])
        a = np.where((na > 1e-9)[:, None], a / np.maximum(na, 1e-12)[:, None], a_fallback)
        a /= np.linalg.norm(a, axis=1)[:, None]
        b = np.cross(qv, a)
        w = np.cos(gamma)[:, None] * a + np.sin(gamma)[:, None] * b
        sbv, cbv = np.sin(bb[rep])[:, None], np.cos(bb[rep])[:, None]
        u = cbv * qv + sbv * w
        e = sbv * qv - cbv * w
        # Round-robin order per tip (tips' configs interleaved: diverse ones first); shaft
        # directions that are not free at the minimum depth are dropped.
        keep = self._shaft_free_direction(u)
        ti, cj, k, u, e = ti[keep], cj[keep], k[keep], u[keep], e[keep]
        order = np.lexsort((np.mod(k * 0.6180339887 + cj * 0.7548776662, 1.0), ti))
        return ti[order], cj[order], d[ti, cj][order], u[order], e[order]

    def _free(self, cj: np.ndarray, d: np.ndarray, u: np.ndarray, e: np.ndarray) -> np.ndarray:
        """Bool per configuration: every shaft ball and body sample keeps its clearance."""
        ok = np.ones(len(d), dtype=bool)
        if len(d) == 0:
            return ok
        v = np.cross(u, e)
        # Stages: the snake base, the last ball and a rim point first (they fail most
        # often), then a spread of balls, then the rest; the shaft last.
        live = np.arange(len(d))
        for g in self._stages:
            if len(live) == 0 or not g:
                continue
            bp = self.body_points[cj[live]][:, g]
            pts = ((d[live, None] + bp[..., 2])[..., None] * u[live, None]
                   + bp[..., 0:1] * e[live, None] + bp[..., 1:2] * v[live, None])
            good = np.all(self.space.clearance(pts) >= self.body_clearance[g][None, :], axis=1)
            ok[live[~good]] = False
            live = live[good]
        frac = self._shaft_frac
        for sl in (slice(0, None, 6), slice(None)):
            if len(live) == 0:
                break
            f = frac[sl]
            s = self.face + (d[live, None] - self.face) * f[None, :]
            pts = s[..., None] * u[live, None]
            good = np.all(self.space.clearance(pts) >= self.shaft_radius, axis=1)
            ok[live[~good]] = False
            live = live[good]
        return ok

    def free_tips(self, q: np.ndarray, chunk: int = 2048, per_round: int = 8) -> np.ndarray:
        """Bool per hole-frame tip (N, 3): some configuration of the family puts the tip
        there with the shaft and the body in F.

        The compiled kernel (:data:`~rcmsnake.planning.collision_kernel.kernel`) tests the
        same configurations with the same formulas, stopping at a tip's first free one;
        without it, :meth:`free_tips_python`.
        """
        q = np.ascontiguousarray(np.asarray(q, dtype=float).reshape(-1, 3))
        k = collision_kernel.kernel
        if k is None:
            return self.free_tips_python(q, chunk, per_round)
        out = np.zeros(len(q), dtype=np.uint8)
        sp = self.space
        ch = math.nan if sp.channel_depth is None else float(sp.channel_depth)
        lim = self.limits
        c = np.ascontiguousarray
        k.free_tips(out, q, c(self.tx, dtype=float), c(self.tz, dtype=float),
                    c(self.body_points, dtype=float), c(self.body_clearance, dtype=float),
                    self._order, self._shaft_frac,
                    c(self.shafts.table, dtype=np.uint8), c(sp.field, dtype=float), self._to_index,
                    (lim.min_depth, lim.max_depth, self.psi_max, self.gamma_step, self.face,
                     self.shaft_radius, ch, float(sp.channel_radius), self.shafts.psi_step,
                     self.shafts.az_step),
                    (int(self.cables_per_tip), int(self.max_gammas)))
        return out.astype(bool)

    def free_tips_python(self, q: np.ndarray, chunk: int = 2048, per_round: int = 8) -> np.ndarray:
        """:meth:`free_tips` in numpy (the reference): each chunk's configurations in a
        round-robin order per tip, tested ``per_round`` per tip at a time in stages."""
        q = np.asarray(q, dtype=float).reshape(-1, 3)
        out = np.zeros(len(q), dtype=bool)
        for start in range(0, len(q), chunk):
            ti, cj, d, u, e = self._families(q[start:start + chunk])
            if len(ti) == 0:
                continue
            counts = np.bincount(ti, minlength=min(chunk, len(q) - start))
            rank = np.arange(len(ti)) - np.repeat(np.cumsum(counts) - counts, counts)
            found = np.zeros(len(counts), dtype=bool)
            for r0 in range(0, int(rank.max()) + 1, per_round):
                sel = np.flatnonzero((rank >= r0) & (rank < r0 + per_round))
                sel = sel[~found[ti[sel]]]
                if len(sel) == 0:
                    if found[counts > 0].all():
                        break
                    continue
                good = self._free(cj[sel], d[sel], u[sel], e[sel])
                found[ti[sel[good]]] = True
            out[start:start + len(counts)] = found
        return out
