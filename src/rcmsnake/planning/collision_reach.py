"""Collision-aware reach: the lesion voxels a tip reaches with the shaft and the body in F.

This module's one job: per hole, which voxels of a lesion some configuration reaches
(the voxel centre within the cutter radius of the tip) with the rigid shaft and the SDM's
body inside the free space F (:mod:`rcmsnake.planning.freespace`, ``body_in = "lesion"``),
for the SDM and for the rigid tool, and why the others are not reached.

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
taken (at most ``cables_per_tip`` of them, evenly spread), each with the gamma interval
sampled so that no body point moves more than ``gamma_step`` [m] between samples. A
configuration is collision-free when every shaft ball (from the cup's outer face to the
snake base) and every body sample (kinematics/body.py) keeps its clearance in F's distance
field. The tilt limit ``psi_max`` is the cone, the bore's limit and the largest tilt at
which any shaft at the minimum depth is free (found on a 0.1 deg grid, plus one step):
beyond it no configuration is free, so the search does not sample there. Cells are tested
coarse first (every second cell per axis), then only those still needed: within the cutter
radius of a voxel no free tip reaches yet.

**The causes** of an unreached voxel nest as successive rules: ``out_of_workspace`` (not
reached by the tip-only model), ``blocked_by_cup`` (reached tip-only, not within the bore's
tilt limit: the tip set with the cone cut to it), ``blocked_by_bone`` (within the bore's
tilt, but every configuration puts the shaft or the body into bone).

Checked against an independent dense sampler (tests/dense_collision.py: tips sampled in
the cutter ball, the whole (cable, roll) family on a grid, the tube's surface points
tested for membership in F without the distance field).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import InputError
from ..kinematics.body import BodyModel
from .freespace import CollisionSettings, FreeSpace
from .lesion import Lesion
from .reach import ReachLimits, TipWorkspace, straight_cable

if TYPE_CHECKING:  # pragma: no cover
    from ..kinematics.sdm import SDM
    from .reach import HoleReach

__all__ = ["CAUSES", "CollisionHoleReach", "CollisionReach", "CollisionSearch", "collision_reach",
           "collision_summary"]

CAUSES = ("out_of_workspace", "blocked_by_cup", "blocked_by_bone")
_ML = 1e6
_SHAFT_SPACING = 1e-3  # [m] shaft balls: a 3 mm shaft's wall covered to 0.04 mm


class CollisionSearch:
    """Collision-free tip positions through one hole (see the module doc).

    Args:
        space: The hole's free space and distance field.
        body: The SDM's body model.
        limits: Insertion window, cone, cable range.
        rigid: The rigid tool (the SDM held straight).
        cables: Cable table size; cables_per_tip: most cables tried per tip.
        gamma_step: Largest move of a body point between gamma samples [m].
        max_gammas: Most gamma samples per cable.
    """

    def __init__(self, space: FreeSpace, body: BodyModel, limits: ReachLimits, *, rigid: bool = False,
                 cables: int = 201, cables_per_tip: int = 24, gamma_step: float = 0.25e-3,
                 max_gammas: int = 32) -> None:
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
        self.psi_max = min(limits.cone, self.cup_limit, self._shaft_tilt_limit())

    # -- the shaft's tilt limit -------------------------------------------------------------
    def _shaft_tilt_limit(self, step: float = math.radians(0.1), azimuths: int = 360) -> float:
        """Largest tilt [rad] (on a ``step`` grid, plus a step) at which a shaft at the minimum
        depth is free for some azimuth; deeper shafts have more balls, so no larger tilt."""
        top = min(self.limits.cone, self.cup_limit)
        psis = np.arange(0.0, top + step, step)
        az = np.linspace(0.0, 2 * math.pi, azimuths, endpoint=False)
        s = np.linspace(self.face, self.limits.min_depth, max(2, int(math.ceil(
            (self.limits.min_depth - self.face) / _SHAFT_SPACING)) + 1))
        from scipy import ndimage

        best = -1.0
        table = np.zeros((len(psis), azimuths), dtype=bool)
        for i, psi in enumerate(psis):
            sp, cp = math.sin(psi), math.cos(psi)
            u = np.stack([sp * np.cos(az), sp * np.sin(az), np.full_like(az, cp)], 1)
            c = self.space.clearance(s[None, :, None] * u[:, None, :])
            table[i] = np.all(c >= self.shaft_radius, axis=1)
            if table[i].any():
                best = psi
        # The free shaft directions, grown by a grid step (azimuth wraps): a direction far from
        # every free one on the grid is not free.
        grown = ndimage.binary_dilation(np.concatenate([table[:, -1:], table, table[:, :1]], axis=1),
                                        structure=np.ones((3, 3), dtype=bool))[:, 1:-1]
        grown[0] = grown[: min(2, len(grown))].any(axis=0).any()  # psi = 0: one direction
        self._shaft_table, self._psi_step, self._az_step = grown, step, 2 * math.pi / azimuths
        return min(top, best + step) if best >= 0 else 0.0

    def _shaft_free_direction(self, u: np.ndarray) -> np.ndarray:
        """Bool per shaft direction (N, 3): near a direction whose shaft at the minimum depth is free."""
        psi = np.arccos(np.clip(u[:, 2], -1.0, 1.0))
        i = np.minimum(np.rint(psi / self._psi_step).astype(np.intp), len(self._shaft_table) - 1)
        j = np.rint(np.arctan2(u[:, 1], u[:, 0]) / self._az_step).astype(np.intp) % self._shaft_table.shape[1]
        return self._shaft_table[i, j]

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
        k = self.body_points.shape[1]
        balls = self.body.balls
        # Stages: the snake base, the last ball and a rim point first (they fail most
        # often), then a spread of balls, then the rest; the shaft last.
        first = [0, balls - 1, balls]
        spread = list(range(2, balls - 1, 4))
        rest = [i for i in range(k) if i not in first and i not in spread]
        live = np.arange(len(d))
        for g in (first, spread, rest):
            if len(live) == 0 or not g:
                continue
            bp = self.body_points[cj[live]][:, g]
            pts = ((d[live, None] + bp[..., 2])[..., None] * u[live, None]
                   + bp[..., 0:1] * e[live, None] + bp[..., 1:2] * v[live, None])
            good = np.all(self.space.clearance(pts) >= self.body_clearance[g][None, :], axis=1)
            ok[live[~good]] = False
            live = live[good]
        frac = np.linspace(1.0, 0.0, self.n_shaft)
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
        there with the shaft and the body in F."""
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


# ------------------------------------------------------------------------------ results
@dataclass(frozen=True, eq=False)
class CollisionHoleReach:
    """Collision-aware reach of one hole. Masks over ``lesion.points()`` (read-only).

    Attributes:
        index: The hole.
        reachable: Within the cutter radius of a collision-free SDM tip.
        rigid_reachable: The same for the rigid tool.
        cup_reachable: Within the cutter radius of the tip set under the bore's tilt limit
            (bone ignored).
        tip_reachable_any: The tip-only model's ``reachable`` (the hole's HoleReach).
        epsilon: The RCM tolerance the bore leaves [m]; cup_tilt_limit [rad];
        tilt_limit: The search's tilt limit [rad] (cone, bore, free shaft at min depth).
        channel_depth: End of the channel along the axis [m] (None: no channel).
        message: Why the hole reaches nothing collision-free (no channel), else None.
    """

    index: int
    reachable: np.ndarray
    rigid_reachable: np.ndarray
    cup_reachable: np.ndarray
    tip_reachable_any: np.ndarray
    epsilon: float
    cup_tilt_limit: float
    tilt_limit: float
    channel_depth: float | None
    message: str | None
    voxel_volume: float

    def __post_init__(self) -> None:
        for name in ("reachable", "rigid_reachable", "cup_reachable", "tip_reachable_any"):
            arr = np.asarray(getattr(self, name), dtype=bool).copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def causes(self) -> dict[str, np.ndarray]:
        """Unreached voxels by cause (masks; they partition the unreached ones)."""
        return _causes(self.tip_reachable_any, self.cup_reachable, self.reachable)

    def to_json(self) -> dict[str, Any]:
        return {
            "collision_free_reachable_fraction": _fraction(self.reachable),
            "collision_free_rigid_reachable_fraction": _fraction(self.rigid_reachable),
            "unreachable": _cause_json(self.causes(), self.voxel_volume),
            "collision": {
                "epsilon_mm": self.epsilon * 1e3,
                "cup_tilt_limit_deg": math.degrees(self.cup_tilt_limit),
                "tilt_limit_deg": math.degrees(self.tilt_limit),
                "channel_depth_mm": None if self.channel_depth is None else self.channel_depth * 1e3,
                "message": self.message,
            },
        }


@dataclass(frozen=True, eq=False)
class CollisionReach:
    """Collision-aware reach of every hole, and of their union.

    Attributes:
        settings: The collision geometry.
        holes: One :class:`CollisionHoleReach` per hole given (in their order).
        usable: Indices of the holes the arm can use (the union is over these).
        union: Greedy order of the usable holes with the cumulative collision-free fraction.
        body_length_error: (min, max) arc length minus the SDM's length over the cable range [m].
    """

    settings: CollisionSettings
    holes: tuple[CollisionHoleReach, ...]
    usable: tuple[int, ...]
    union: tuple[tuple[int, float], ...]
    body_length_error: tuple[float, float]

    def hole(self, index: int) -> CollisionHoleReach:
        """The result of hole ``index``."""
        for h in self.holes:
            if h.index == index:
                return h
        raise InputError(f"no collision-aware result for hole {index!r}")

    def union_masks(self) -> dict[str, np.ndarray]:
        hs = [self.hole(i) for i in self.usable]
        any_ = np.zeros_like(self.holes[0].reachable)
        out = {"reachable": any_.copy(), "rigid_reachable": any_.copy(), "cup_reachable": any_.copy(),
               "tip_reachable_any": any_.copy()}
        for h in hs:
            for k in out:
                out[k] |= getattr(h, k)
        return out

    def to_json(self) -> dict[str, Any]:
        """The union's part of ``reach.json`` (the holes' parts: :meth:`annotate`)."""
        m = self.union_masks()
        s = self.settings
        return {
            "collision_free_reachable_fraction": _fraction(m["reachable"]),
            "collision_free_rigid_reachable_fraction": _fraction(m["rigid_reachable"]),
            "unreachable": _cause_json(_causes(m["tip_reachable_any"], m["cup_reachable"], m["reachable"]),
                                       self.holes[0].voxel_volume),
            "union": [{"index": i, "collision_free_reachable_fraction": f} for i, f in self.union],
            "geometry": {
                "sdm_diameter_mm": 2e3 * s.sdm_radius, "sdm_length_mm": s.sdm_length * 1e3,
                "shaft_diameter_mm": 2e3 * s.shaft_radius, "body_in": s.body_in,
                "reach_body_in": "lesion",
                "channel_diameter_mm": 2e3 * s.channel_radius, "cup_thickness_mm": s.cup_thickness * 1e3,
                "bore_diameter_mm": [2e3 * r for r in s.bore_radii],
                "body_length_error_mm": [v * 1e3 for v in self.body_length_error],
            },
        }

    def annotate(self, data: dict[str, Any]) -> dict[str, Any]:
        """Add the collision keys to a ``reach.json`` dict: per hole and ``collision`` (union)."""
        for entry in data["holes"]:
            entry.update(self.hole(entry["index"]).to_json())
        data["collision"] = self.to_json()
        return data


def _fraction(mask: np.ndarray) -> float:
    return float(np.count_nonzero(mask) / mask.size) if mask.size else 0.0


def _causes(tip: np.ndarray, cup: np.ndarray, free: np.ndarray) -> dict[str, np.ndarray]:
    return {"out_of_workspace": ~tip, "blocked_by_cup": tip & ~cup, "blocked_by_bone": tip & cup & ~free}


def _cause_json(causes: dict[str, np.ndarray], voxel_volume: float) -> dict[str, Any]:
    return {k: {"ml": int(np.count_nonzero(m)) * voxel_volume * _ML, "fraction": _fraction(m)}
            for k, m in causes.items()}


# ------------------------------------------------------------------------------ the job
def collision_reach(settings: CollisionSettings, sdm: SDM, limits: ReachLimits, lesion: Lesion,
                    holes: list[HoleReach], cutter_radius: float, *, free_space: Lesion | None = None,
                    cell: float = 0.5e-3, quick_cables: int = 401) -> CollisionReach:
    """Collision-aware reach of ``lesion`` through each of ``holes`` (their tip-only
    results, from :func:`~rcmsnake.planning.reach.reach`).

    Raises:
        InputError: a free-space mask on another grid, a given channel that misses the lesion.
    """
    if not isinstance(settings, CollisionSettings):
        raise InputError(f"settings must be CollisionSettings, got {type(settings).__name__}")
    body = BodyModel(sdm, settings.sdm_radius, nominal_length=settings.sdm_length)
    lo, hi = sdm.cable_range
    err = body.length_error(np.linspace(lo, hi, 201))
    points = lesion.points()
    far = limits.max_depth + float(body.lengths(np.linspace(lo, hi, 201)).max()) + cutter_radius + 0.01
    results = []
    for h in holes:
        local = h.hole.to_hole(points)
        space = FreeSpace(settings, h.index, h.hole, lesion, free_space=free_space, cell=cell, reach=far)
        cup_lim = settings.cup_tilt_limit(h.index)
        cup_limits = ReachLimits(limits.min_depth, limits.max_depth, min(limits.cone, cup_lim),
                                 limits.cable_lo, limits.cable_hi)
        cup_ws = TipWorkspace(sdm, cup_limits)
        cup_reach = cup_ws.within(local, cutter_radius) & h.reachable
        empty = np.zeros(len(points), dtype=bool)
        if space.channel_depth is None and free_space is None:  # the shaft cannot enter the bone
            results.append(CollisionHoleReach(h.index, empty, empty, cup_reach, h.reachable,
                                              settings.epsilon(h.index), cup_lim, 0.0, None,
                                              space.channel_message, lesion.voxel_volume))
            continue
        masks = []
        tilt = 0.0
        for rigid in (False, True):
            search = CollisionSearch(space, body, limits, rigid=rigid, cables=quick_cables)
            tilt = search.psi_max if not rigid else tilt
            ws = cup_ws if not rigid else TipWorkspace(sdm, cup_limits, rigid=True)
            masks.append(_reach_mask(search, space, ws, local, cutter_radius) & cup_reach)
        results.append(CollisionHoleReach(h.index, masks[0], masks[1], cup_reach, h.reachable,
                                          settings.epsilon(h.index), cup_lim, tilt, space.channel_depth,
                                          None, lesion.voxel_volume))
    usable = tuple(h.index for h in holes if h.arm_reachable)
    by_index = {r.index: r for r in results}
    union = _greedy([by_index[i] for i in usable])
    return CollisionReach(settings, tuple(results), usable, union, (float(err.min()), float(err.max())))


def _reach_mask(search: CollisionSearch, space: FreeSpace, ws: TipWorkspace, local: np.ndarray,
                cutter_radius: float) -> np.ndarray:
    """Lesion voxels within the cutter radius of a collision-free tip cell centre.

    Tip cells: in F, within the cutter radius of a lesion voxel, inside the tip set and
    within a tube radius of a point where a tube ball fits (the last body ball lies one
    radius behind the tip). Tested on every second cell per axis first, then the cells
    near a free one that could still reach an unreached voxel.
    """
    from scipy import ndimage
    from scipy.spatial import cKDTree

    h = float(np.max(space.cell))
    slack = 0.5 * math.sqrt(3.0) * h
    r_t = search.body.radius
    fits = space.field >= r_t - slack
    near_fit = ndimage.distance_transform_edt(~fits, sampling=space.cell) <= r_t + slack
    idx = np.argwhere(near_fit & (space.field >= -slack))
    centres = idx @ space.affine_hole[:3, :3].T + space.affine_hole[:3, 3]
    dist, _ = cKDTree(local).query(centres, distance_upper_bound=cutter_radius * (1 + 1e-9))
    cand = np.isfinite(dist)
    cand[cand] = ws.contains(centres[cand])
    cand_idx = np.flatnonzero(cand)
    found = np.zeros(len(centres), dtype=bool)
    coarse = np.all(idx[cand_idx] % 2 == 0, axis=1)
    # Coarse cells deepest in F first, in chunks; after each chunk the cells that can no
    # longer reach an unreached voxel are dropped.
    first = cand_idx[coarse]
    first = first[np.argsort(-space.field[tuple(idx[first].T)], kind="stable")]
    reached = np.zeros(len(local), dtype=bool)
    chunk = 2048
    while len(first):
        head, first = first[:chunk], first[chunk:]
        ok = search.free_tips(centres[head])
        found[head] = ok
        if ok.any():
            reached |= _within(local, centres[head[ok]], cutter_radius)
            if reached.all():
                break
            if len(first):
                dn, _ = cKDTree(local[~reached]).query(centres[first],
                                                       distance_upper_bound=cutter_radius * (1 + 1e-9))
                first = first[np.isfinite(dn)]
    rest = cand_idx[~coarse]
    if found.any() and (~reached).any() and len(rest):
        # Refine next to the free coarse cells (within a coarse step), where the free set's
        # boundary lies, for the cells that could still reach an unreached voxel.
        near_free = cKDTree(centres[found]).query(centres[rest], distance_upper_bound=2.0 * h * 1.001)[0]
        rest = rest[np.isfinite(near_free)]
        if len(rest):
            dn, _ = cKDTree(local[~reached]).query(centres[rest],
                                                   distance_upper_bound=cutter_radius * (1 + 1e-9))
            rest = rest[np.isfinite(dn)]
            found[rest] = search.free_tips(centres[rest])
            reached |= _within(local, centres[rest[found[rest]]], cutter_radius)
    return reached


def _within(local: np.ndarray, tips: np.ndarray, radius: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    if len(tips) == 0:
        return np.zeros(len(local), dtype=bool)
    d, _ = cKDTree(tips).query(local, distance_upper_bound=radius * (1 + 1e-9))
    return np.isfinite(d)


def _greedy(hs: list[CollisionHoleReach]) -> tuple[tuple[int, float], ...]:
    if not hs:
        return ()
    covered = np.zeros_like(hs[0].reachable)
    left = list(hs)
    order = []
    while left:
        gains = [np.count_nonzero(h.reachable & ~covered) for h in left]
        h = left.pop(int(np.argmax(gains)))
        covered = covered | h.reachable
        order.append((h.index, _fraction(covered)))
    return tuple(order)


def collision_summary(report: CollisionReach) -> list[str]:
    """The printed lines of collision-aware reach: per hole and the union."""
    s = report.settings
    lines = [f"collision-aware (shaft and body in free space, body through the lesion; SDM "
             f"{2e3 * s.sdm_radius:g} mm, channel {2e3 * s.channel_radius:g} mm):",
             f"{'hole':>4}  {'SDM':>6}  {'rigid':>6}  {'no workspace':>12}  {'cup':>6}  {'bone':>6}"]
    for h in report.holes:
        c = {k: _fraction(m) for k, m in h.causes().items()}
        note = f"  {h.message}" if h.message else ""
        lines.append(f"{h.index:>4}  {_fraction(h.reachable) * 100:>5.1f}%  "
                     f"{_fraction(h.rigid_reachable) * 100:>5.1f}%"
                     f"  {c['out_of_workspace'] * 100:>11.1f}%  {c['blocked_by_cup'] * 100:>5.1f}%"
                     f"  {c['blocked_by_bone'] * 100:>5.1f}%{note}")
    m = report.union_masks()
    lines.append(f"union {_fraction(m['reachable']) * 100:.1f}% "
                 f"(rigid {_fraction(m['rigid_reachable']) * 100:.1f}%)")
    return lines
