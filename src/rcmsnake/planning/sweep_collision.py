"""Collision-aware sweeps: the cutter centres, configurations and transits that keep the
shaft and the SDM's body in the free space F.

This module's one job is the bone model of a sweep through one hole (:class:`SweepBone`),
used by :func:`rcmsnake.planning.sweep.plan_sweep` when ``[collision] enabled``:

* **The branch.** The sweep's configurations are the outward branch of
  :class:`~rcmsnake.planning.throughhole.ThroughHoleModel` (the bending plane holds the
  hole axis and the tip; the roll follows the tip's azimuth): one configuration per cable,
  the ``gamma = 0`` member of collision-aware reach's 2-D family
  (:mod:`.collision_reach`), the one of least shaft tilt. Its cone is cut to the bore's
  tilt limit (:meth:`~rcmsnake.planning.freespace.CollisionSettings.cup_tilt_limit`).
* **The clearance of a configuration** (:meth:`SweepBone.clearance`): the least, over the
  body's samples (kinematics/body.py: balls of the tube's radius on the constant-curvature
  backbone, the rim of its end) and the shaft's balls (every 1 mm from the cup's outer
  face to the snake base), of the distance to bone (the controller's, below) less the
  sample's required clearance. ``>= 0``: shaft and body in F. Its loop over the samples
  is the free-space distance's (``FreeSpaceDistance.configurations``, compiled with the
  fixture), which stops at the first sample below the caller's floor; numpy where that
  is not built (the reference, tested to agree).
* **The admissible cutter centres** (:meth:`SweepBone.margin`): the reach margin of the
  plan is cut by ``max over cables min(reach margin of the cable, clearance) - margin``
  (the planner's margin against the interpolation, ``BONE_MARGIN_VOXELS``), tabulated on the
  lesion's voxel grid near the cutter-centre region and interpolated trilinearly; where
  that lies near the margin (``EXACT_BAND_VOXELS``), the best clearance searched at the
  point less the path builder's ``WAYPOINT_MARGIN`` (:meth:`SweepBone.clear_term`), so the
  set's boundary is the exact one; and,
  unless ``[collision] allow_bone_cut``, by the cutter sphere's distance to bone: its
  centre keeps ``r + PLAN_MARGIN`` from bone, so the cutter never touches it.
* **Each waypoint's cable** (:meth:`SweepBone.cable_score`, the hook of
  :meth:`~rcmsnake.planning.throughhole.ThroughHoleModel.choose_cables`): only cables
  whose configuration is collision-free (clearance >= ``WAYPOINT_MARGIN``, every 4th of
  the model's table) may be chosen, with a log-barrier on the clearance added to the
  margins' score; where none is clear but the clearest came within ``_REFINE_BELOW``, the
  cables beside it are tried too; a waypoint with none gets no cable, and its piece is
  cut there (:mod:`.sweep_order`: the parts with a cable are executed, the waypoints
  without are listed with the reason).
* **Transits** stay where a collision-free configuration exists (:meth:`SweepBone.free`,
  the planner's ``free``); a component that no such transit reaches is left, blocked by
  bone. **Links and transits about the axis** (:meth:`SweepBone.link_reach`) hold the
  builder's own check at each of their points (:meth:`SweepBone.configuration_clear`),
  which are the builder's waypoints: the plan admits only what the builder executes.
* **The cutter and bone** are measured against ``bone_space``: F with the lesion free
  (with a cavity, the cutter still cuts uncut lesion; only the body may not pass it).

* **The distance** is the controller's (:class:`~rcmsnake.control.fixtures.freespace.FreeSpaceDistance`:
  exact in the cup's wall and the channel, the certified field elsewhere), so a
  configuration the plan calls clear is one the sweep's free-space fixture admits.

``body_in = "cleared"`` (the growing cavity, :mod:`rcmsnake.simulation.sweep_cavity`): the
bone model is made with a :class:`~rcmsnake.planning.freespace.Cavity`, what the cutter has
removed so far; the lesion is then not free for the shaft and the body, only
``cavity (inside the cup) ∪ bore ∪ channel ∪ mask ∪ removed``.
"""

from __future__ import annotations

import math
import weakref
from typing import Any

import numpy as np

from ..errors import InputError
from ..kinematics.body import BodyModel
from .freespace import Cavity, CollisionSettings, FreeSpace, _trilinear
from .lesion import Lesion
from .throughhole import ThroughHoleModel

__all__ = ["BONE_MARGIN_VOXELS", "EXACT_BAND_VOXELS", "FIXTURE_SAFETY", "SweepBone", "bone_of", "check_sweep_settings",
           "sweep_bone"]

BONE_MARGIN_VOXELS = 0.05
"""The admissible set keeps a clearance of this many lesion voxels (``SweepBone.bone_margin``:
0.025 mm at 0.5 mm voxels): the table is interpolated on the voxel grid, and its error
scales with the grid. At 0.5 mm voxels it overestimates the exact best clearance by up to
0.023 mm at the 99th percentile of points near the set's boundary (0.058 mm at most; the
example lesion, 20 000 points): where the path builder's exact check then refuses a
waypoint, its piece is cut there, not dropped (:mod:`.sweep_order`), so the margin trades a
sliver of refused waypoints against the set's size (benchmarks/bench_collision_branch.py
measures what each margin costs). At 1 mm voxels a fixed 0.025 mm was too little: a growing
cavity's waves (benchmarks/bench_cavity.py) removed 49 % of a ball against 73 % at 0.05 mm.
Near the set's boundary the exact value now decides (``EXACT_BAND_VOXELS``), so this margin
only places the band about the interpolant."""
EXACT_BAND_VOXELS = 0.5
"""Where the table's interpolant, less ``BONE_MARGIN_VOXELS``, lies within this many lesion
voxels of 0 (0.25 mm at 0.5 mm voxels), the admissible set's clearance term is the best
clearance searched at the point (:meth:`SweepBone.best_clearance`) less ``WAYPOINT_MARGIN``
(:meth:`SweepBone.clear_term`), so the set's boundary is the exact one and not the
interpolant's, and it asks there what the path builder's own check asks. The builder checks
every ``_CABLE_STRIDE``-th cable, the search every one about its best, so at the set's
fringe the builder refuses a few more waypoints (their pieces are cut there): 28 of a pocket
open to the hole (tests/test_collision_sweep.py). A search over the builder's cables only
kept its transits from necks of the set: the example lesion's sweep then left 42 pieces
that no transit reached and removed 0.794 of the family cuttable volume. Measured at 0.5 mm
voxels, on points within 0.3 mm of the margin (20 000 drawn from the cutter-centre region
of the cohort's tilted pancake, ellipsoid and pocket): the interpolant lay up to 0.088 mm
above the exact value and up to 0.131 mm below it (0.197 mm at one point of the test's
draws, tests/test_collision_sweep.py), so a band of 0.25 mm holds every point whose side of
the margin the interpolant was seen to get wrong; the interpolated boundary kept 24-29 of
346-1032 admissible points of those draws out and let 3-11 inadmissible ones in.
The error scales with the grid, so the band is in voxels like ``BONE_MARGIN_VOXELS``. What
it moves in the sweeps is in the README (collision-aware sweeps)."""
WAYPOINT_MARGIN = 1e-5
"""[m] A waypoint's configuration keeps this clearance: 6-25x the sweep's tracking error at
p95 (0.0004-0.0017 mm on the cohort)."""
FIXTURE_SAFETY = 5e-6
"""[m] The safety margin of a sweep's free-space fixture (its linearised rows keep a sample this
far inside; the fixture's default is 0.1 mm): half ``WAYPOINT_MARGIN``, so a planned
configuration lies outside the band where the rows push the body off the wall, and tracking
keeps it there. With the default, a waypoint clear by 0.05-0.1 mm was pushed off: a 21 mL
blob's start (tip on it to 3e-12 mm) drifted 1.2 um away and its settling never converged.
The exact check with halvings, not this margin, holds the guarantee."""
_SHAFT_SPACING = 1e-3  # [m] shaft balls (a 3 mm shaft's wall covered to 0.04 mm)
_FLOOR = -2e-3  # [m] the table's value where it is not computed (blocked)
_CABLE_STRIDE = 4  # every 4th cable of the model's table is checked per waypoint
_REFINE_BELOW = 1e-3  # [m] a waypoint whose clearest checked cable misses its margin by less tries the cables beside it
_TABLE_STRIDE = 16  # every 16th for the table of the admissible set, then refined about the best
_TABLE_CAP = 1e-3  # [m] the table's search stops at a cable this clear (deep inside the set)
F_CELL = 0.5e-3 / 3
"""[m] The cell edge of a sweep's F (a third of the lesion's 0.5 mm voxel) where the grid fits
``F_CELL_BUDGET``, else the finest coarser split that does (a 21 mL blob's: half the voxel):
the controller's distance (the certified field) lies up to 0.26 cell below the exact
distance next to a wall and less farther off (planning/freespace.py), so the finer the cells
the nearer a lesion's wall the body may come (benchmarks/bench_collision_branch.py measures
what that still costs); a third of a voxel is ~20 million cells and ~8 s more on the
example than half a voxel."""
F_CELL_BUDGET = 24_000_000  # cells (the lesion grid's limit is 33.5 million)
CAVITY_CELL = 2.5e-4
"""[m] The cell edge of a growing cavity's F (``body_in = "cleared"``, rebuilt every wave): half
the lesion's 0.5 mm voxel; what the cavity's cells (whole cubes inside a cutter ball: half a
diagonal, 0.22 mm) take off the cutter's radius."""
_BONES: dict[int, SweepBone] = {}


def bone_of(plan: Any) -> SweepBone | None:
    """The bone model a plan was made with (None: collisions off); kept by its waypoint
    array, so a copy of the plan (``dataclasses.replace``) finds it too."""
    return _BONES.get(id(plan.points))


def register(plan: Any, bone: SweepBone, reach: Any) -> None:
    """Keep ``bone`` for ``plan`` (while its waypoints live), with the plan's reach margin
    without bone (for the causes)."""
    bone.reach_without_bone = reach
    key = id(plan.points)
    _BONES[key] = bone
    weakref.finalize(plan.points, _BONES.pop, key, None)
    # The planner's reasons, said with the bone model's cause.
    words = {"no transit reaches it inside the reach":
             "blocked by bone: no transit reaches it with the shaft and the SDM's body in free space",
             "a waypoint is out of reach":
             "blocked by bone: a waypoint has no cable that keeps the shaft and the SDM's body in free space"}
    for entry in (*getattr(plan, "components", ()), *getattr(plan, "skipped", ())):
        if entry.get("reason") in words:
            entry["reason"] = words[entry["reason"]]


class SweepBone:
    """The bone model of a sweep through one hole (see the module doc).

    Args:
        settings: The collision geometry.
        index: The hole's index.
        model: The plan's through-hole model; its cone is cut to the bore's tilt limit and
            its cable choice gets this model's hook.
        lesion: The lesion (world frame, its grid is F's).
        field: The plan's lesion field (the signed distance of the admissible set).
        cutter_radius, inner: [m]; inner: the lesion margin of the admissible set.
        allow_bone_cut: The cutter may touch bone (within the over-cut tolerance).
        free_space: A CT free-space mask on the lesion's grid (other voids).
        cavity: The growing cavity (``body_in = "cleared"``): only what it holds of the
            lesion is free. None: the whole lesion is.
    """

    def __init__(self, settings: CollisionSettings, index: int, model: ThroughHoleModel, lesion: Lesion,
                 field: Any, *, cutter_radius: float, inner: float, allow_bone_cut: bool = False,
                 cell: float = F_CELL, free_space: Lesion | None = None,
                 cavity: Cavity | None = None) -> None:
        from ..control.fixtures.freespace import FreeSpaceDistance

        self.settings, self.index, self.model = settings, index, model
        self.hole = model.hole
        self.cutter_radius, self.inner, self.allow_bone_cut = cutter_radius, inner, bool(allow_bone_cut)
        sdm = model.robot.sdm
        self.body = BodyModel(sdm, settings.sdm_radius, nominal_length=settings.sdm_length)
        lo, hi = sdm.cable_range
        far = model.max_depth + float(self.body.lengths(np.linspace(lo, hi, 41)).max()) + 0.01
        if cavity is not None:
            cell = max(cell, CAVITY_CELL)
        self.space = FreeSpace(settings, index, self.hole, lesion, cell=cell, reach=far,
                               free_space=free_space, cavity=cavity, cell_budget=F_CELL_BUDGET)
        self.free_space, self.cavity = free_space, cavity
        # Bone (for the cutter) is what is not free with the lesion free: the cavity's F.
        self.bone_space = self.space if cavity is None else FreeSpace(
            settings, index, self.hole, lesion, reach=far, free_space=free_space)
        # The controller's distance (exact cup and channel, the certified field).
        self.distance = FreeSpaceDistance(self.space, settings.shaft_radius)
        self.cup_limit = settings.cup_tilt_limit(index)
        self.tip_cone = model.cone
        model.cone = min(model.cone, self.cup_limit)  # the bore's tilt limit
        self.face = self.space.half_thickness
        self.shaft_radius = settings.shaft_radius
        self.n_shaft = int(math.ceil((model.max_depth - self.face) / _SHAFT_SPACING)) + 1
        pts, clear = self.body.samples_from_tips(model.xb, model.zb)
        self._body_pts = np.ascontiguousarray(pts, dtype=float)  # (K, S, 3) snake-base frame
        self._body_clear = np.ascontiguousarray(clear, dtype=float)  # (S,)
        # clearance()'s two stages: first the samples that fail most often (the snake base,
        # the middle and last ball, every other end sample; three shaft balls), then the rest.
        balls, n_body = self.body.balls, pts.shape[1]
        first = np.array(sorted({0, balls // 2, balls - 1, *range(balls, n_body, 2)}), dtype=np.int64)
        self._body_order = np.concatenate((first, np.setdiff1d(np.arange(n_body), first))).astype(np.int64)
        self._n_first_body = int(first.size)
        self._shaft_frac = np.concatenate(([0.3, 0.6, 0.9], np.linspace(0.0, 1.0, self.n_shaft)))
        self._n_first_shaft = 3
        self._fast = self.distance.compiled  # the compiled loop, else the numpy path (the reference)
        self._sub = np.zeros(len(model.cables), dtype=bool)
        self._sub[::_CABLE_STRIDE] = True
        self._sub[-1] = True
        # The table of the admissible margin, on the lesion field's grid.
        self.field = field
        self.bone_margin = BONE_MARGIN_VOXELS * float(np.max(field.spacing))  # [m] the set's clearance
        self.exact_band = EXACT_BAND_VOXELS * float(np.max(field.spacing))  # [m] clear_term's exact band
        self.reach_without_bone: Any = None  # the plan's reach margin before the bone term (register)
        self._table = self._tabulate()
        model.cable_score = self.cable_score

    # -- configurations ----------------------------------------------------------------
    def clearance(self, points_hole: np.ndarray, cable_rows: np.ndarray,
                  floor: object = -np.inf) -> np.ndarray:
        """Clearance [m] (>= 0: in F) of the outward-branch configurations putting the tip
        at ``points_hole`` (N, 3) with the model's cables ``cable_rows`` (N,) (indices into
        ``model.cables``); NaN where the cable cannot reach the point. The value is exact
        where it is at least ``floor`` (scalar or (N,)); below, it is some value between
        the exact one and ``floor`` (the search stops early: the snake base, the middle and
        last ball, every other end sample and three shaft balls are tried first). Where
        it is built, the loop of ``FreeSpaceDistance.configurations`` runs (it stops at the
        first sample below the floor); else numpy, in those two stages."""
        p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
        j = np.asarray(cable_rows, dtype=np.intp).reshape(-1)
        floor = np.broadcast_to(np.asarray(floor, dtype=float), (p.shape[0],))
        out = np.full(p.shape[0], np.nan)
        if p.shape[0] == 0:
            return out
        rho = np.linalg.norm(p, axis=1)
        theta = np.arccos(np.clip(p[:, 2] / np.maximum(rho, 1e-12), -1.0, 1.0))
        phi = np.arctan2(p[:, 1], p[:, 0])
        xb, zb = self.model.xb[j], self.model.zb[j]
        q2 = rho * rho - xb * xb
        ok = q2 > 0
        length = np.sqrt(np.maximum(q2, 0.0))
        s = length - zb
        psi = theta - np.arctan2(xb, length)
        az = np.column_stack((np.cos(phi), np.sin(phi), np.zeros_like(phi)))
        zhat = np.array([0.0, 0.0, 1.0])
        d = np.sin(psi)[:, None] * az + np.cos(psi)[:, None] * zhat
        e = np.cos(psi)[:, None] * az - np.sin(psi)[:, None] * zhat
        y = np.cross(d, e)
        live = np.flatnonzero(ok)
        if live.size and self._fast:  # the compiled loop (FreeSpaceDistance.configurations)
            frame = np.column_stack((s[live], d[live], e[live], y[live]))
            out[live] = self.distance.configurations(
                self._body_pts, self._body_clear, j[live], frame, self._body_order, self._n_first_body,
                self._shaft_frac, self._n_first_shaft, self.face, self.shaft_radius, floor[live])
            return out
        worst = np.full(p.shape[0], np.inf)
        bp = self._body_pts
        n_first, n_first_shaft = self._n_first_body, self._n_first_shaft
        # Stage 1: the samples that fail most often; stage 2: the rest, for the survivors.
        stages = ((self._body_order[:n_first], self._shaft_frac[:n_first_shaft]),
                  (self._body_order[n_first:], self._shaft_frac[n_first_shaft:]))
        for gb, gs in stages:
            if live.size == 0:
                break
            b = bp[j[live]][:, gb]  # (n, G, 3)
            pts = ((s[live, None] + b[..., 2])[..., None] * d[live, None] + b[..., 0:1] * e[live, None]
                   + b[..., 1:2] * y[live, None])
            c = np.min(self._distance(pts) - self._body_clear[gb][None, :], axis=1)
            t = self.face + (s[live, None] - self.face) * gs[None, :]
            c = np.minimum(c, np.min(self._distance(t[..., None] * d[live, None]) - self.shaft_radius,
                                     axis=1))
            worst[live] = np.minimum(worst[live], c)
            live = live[worst[live] >= floor[live]]
        out[ok] = worst[ok]
        return out

    def _distance(self, points_hole: np.ndarray) -> np.ndarray:
        p = np.asarray(points_hole, dtype=float)
        return self.distance.distance_hole(p.reshape(-1, 3)).reshape(p.shape[:-1])

    def cable_score(self, points_hole: np.ndarray, score: np.ndarray, per_round: int = 4,
                    wanted: int = 3) -> np.ndarray:
        """The hook of ``choose_cables``: ``score`` (n, K) of the margins per point and cable
        of the model's table -> the score with collision. The checked cables (every
        ``_CABLE_STRIDE``-th) are tried in the order of their score, ``per_round`` per
        point at a time, until ``wanted`` are clear of bone (clearance >= WAYPOINT_MARGIN):
        those keep their score plus a log-barrier on the clearance, every other cable gets
        -inf (a point with none: no cable). A point where none of them is clear, but the
        clearest came within ``_REFINE_BELOW`` of it, also tries the cables between that
        one and its checked neighbours (the clearance can change by more than its margin
        between two checked cables where the body is nearly straight at the channel's end)."""
        p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
        out = np.full(score.shape, -np.inf)
        masked = np.where(self._sub[None, :], score, -np.inf)
        order = np.argsort(-masked, axis=1, kind="stable")
        n_cand = np.count_nonzero(np.isfinite(masked), axis=1)
        found = np.zeros(p.shape[0], dtype=np.intp)
        best_c = np.full(p.shape[0], -np.inf)
        best_k = np.zeros(p.shape[0], dtype=np.intp)
        scale = self.settings.channel_clearance or 1e-3

        def accept(i: np.ndarray, k: np.ndarray) -> None:
            c = self.clearance(p[i], k, floor=WAYPOINT_MARGIN - _REFINE_BELOW)  # exact where it decides
            good = np.isfinite(c) & (c >= WAYPOINT_MARGIN)
            out[i[good], k[good]] = score[i[good], k[good]] + 0.5 * np.log(
                np.minimum(c[good] - WAYPOINT_MARGIN + 1e-6, scale) / scale)
            np.add.at(found, i[good], 1)
            cv = np.where(np.isfinite(c), c, -np.inf)
            for j in np.flatnonzero(cv > best_c[i]):  # few per call: the clearest cable per point
                if cv[j] > best_c[i[j]]:
                    best_c[i[j]], best_k[i[j]] = cv[j], k[j]

        for r0 in range(0, int(n_cand.max(initial=0)), per_round):
            act = np.flatnonzero((found < wanted) & (n_cand > r0))
            if act.size == 0:
                break
            ranks = np.arange(r0, r0 + per_round)
            i = np.repeat(act, per_round)
            rk = np.tile(ranks, act.size)
            keep = rk < n_cand[i]
            i, rk = i[keep], rk[keep]
            accept(i, order[i, rk])
        miss = np.flatnonzero((found == 0) & (best_c >= WAYPOINT_MARGIN - _REFINE_BELOW))
        if miss.size:
            offs = np.array([d for d in range(1 - _CABLE_STRIDE, _CABLE_STRIDE) if d])
            k = (best_k[miss][:, None] + offs[None, :]).reshape(-1)
            i = np.repeat(miss, offs.size)
            ok = (k >= 0) & (k < score.shape[1])
            i, k = i[ok], k[ok]
            ok = np.isfinite(score[i, k])
            if ok.any():
                accept(i[ok], k[ok])
        return out

    def best_clearance(self, points_hole: np.ndarray, stride: int = _TABLE_STRIDE,
                       chunk: int = 4096, refine: bool = True) -> np.ndarray:
        """A lower bound of max over the model's cables of min(the cable's reach margin, its
        clearance) [m] per point (N,), exact below ``_TABLE_CAP`` (the search stops at a
        cable that reaches it) and above ``_FLOOR`` (-2 mm: deeper in bone, ``_FLOOR``);
        -inf where no cable reaches.

        Every ``stride``-th cable is tried, in the order of the reach margin (one whose
        margin cannot beat the best so far is skipped); then the search **refines** about
        each point's best: the cables ``stride/2, stride/4, .., 1`` rows to either side of
        the best so far, which moves to the better one. Where the value is unimodal in the
        cable between two tried cables (as on the lesions measured: on 400 collision-free
        tips of the example lesion the refined search gives the full table's maximum at
        every one), this is the maximum over every cable; elsewhere a lower bound (a value
        any tried cable attains), so the admissible set it gives is never too large.
        ``refine=False``: the tried cables only."""
        p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
        n_cab = len(self.model.cables)
        rows = np.arange(n_cab)[::stride]
        out = np.full(p.shape[0], -np.inf)
        rho = np.linalg.norm(p, axis=1)
        theta = np.arccos(np.clip(p[:, 2] / np.maximum(rho, 1e-12), -1.0, 1.0))
        steps = []
        st = stride // 2 if refine else 0
        while st >= 1:
            steps.append(st)
            st //= 2
        for a in range(0, p.shape[0], chunk):
            sl = slice(a, a + chunk)
            pts = p[sl]
            full = self.model._table(rho[sl], theta[sl])[2]  # (n, every cable)
            reach = full[:, ::stride]
            order = np.argsort(-reach, axis=1, kind="stable")
            best = np.full(reach.shape[0], -np.inf)
            best_k = np.zeros(reach.shape[0], dtype=np.intp)
            ar = np.arange(reach.shape[0])
            for r in range(len(rows)):
                k = order[:, r]
                rv = reach[ar, k]
                act = np.flatnonzero((rv > np.maximum(best, _FLOOR)) & (best < _TABLE_CAP))
                if act.size == 0:
                    break
                self._raise_best(pts, best, best_k, act, rows[k[act]], rv[act])
            for st in steps:  # the refinement about the best (module doc)
                for sign in (-1, 1):
                    k = best_k + sign * st
                    act = np.flatnonzero((best > _FLOOR) & (best < _TABLE_CAP) & (k >= 0) & (k < n_cab))
                    if act.size == 0:
                        continue
                    rv = full[act, k[act]]
                    act, rv = act[rv > best[act]], rv[rv > best[act]]
                    if act.size == 0:
                        continue
                    self._raise_best(pts, best, best_k, act, k[act], rv)
            out[sl] = np.where(np.isfinite(best), np.maximum(best, _FLOOR), best)
        return out

    def _raise_best(self, pts: np.ndarray, best: np.ndarray, best_k: np.ndarray, act: np.ndarray,
                    cables: np.ndarray, reach: np.ndarray) -> None:
        """One step of :meth:`best_clearance`'s search: the points ``act`` with the cable rows
        ``cables`` (their reach margins ``reach``) raise ``best`` (and ``best_k``, the cable)
        where min(reach margin, clearance) beats it."""
        c = self.clearance(pts[act], cables, floor=np.maximum(best[act], _FLOOR))
        v = np.minimum(reach, np.where(np.isfinite(c), c, -np.inf))
        up = v > best[act]
        best[act[up]] = v[up]
        best_k[act[up]] = cables[up]

    def _tabulate(self) -> np.ndarray:
        """The best clearance on the lesion field's voxel centres near the cutter-centre
        region (lesion margin >= inner - 2 voxels), ``_FLOOR`` elsewhere."""
        f = self.field
        near = f.sdf >= self.inner - 2.0 * float(f.spacing.max())
        table = np.full(f.sdf.shape, _FLOOR)
        if near.any():
            centres = self.hole.to_hole(f.centres(near))
            v = self.best_clearance(centres)
            table[near] = np.maximum(v, _FLOOR)  # -inf (no cable) too
        return table

    # -- the planner's sets ----------------------------------------------------------------
    def tabulated(self, points_hole: np.ndarray) -> np.ndarray:
        """The tabulated best clearance [m] at hole-frame points (trilinear)."""
        p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
        idx = self.field.index(self.hole.to_world(p))
        return _trilinear(self._table, idx, outside=_FLOOR)

    def clear_term(self, points_hole: np.ndarray) -> np.ndarray:
        """Whether some configuration keeps shaft and body clear [m] (>= 0: yes): the table's
        interpolant less ``bone_margin`` (the margin against its error); where that lies
        within ``EXACT_BAND_VOXELS`` of 0, the best clearance searched at the point
        (:meth:`best_clearance`) less ``WAYPOINT_MARGIN``, what the path builder's own check
        of a waypoint asks. So the admissible set's boundary is the exact one (module doc)."""
        p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
        out = self.tabulated(p) - self.bone_margin
        band = np.flatnonzero(np.abs(out) < self.exact_band)
        if band.size:
            out[band] = np.maximum(self.best_clearance(p[band]), _FLOOR) - WAYPOINT_MARGIN
        return out

    def margin(self, points_hole: np.ndarray) -> np.ndarray:
        """The admissible set's bone term [m] (>= 0: a cutter centre the plan may use)."""
        p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
        out = self.clear_term(p)
        if not self.allow_bone_cut:
            from .sweep import PLAN_MARGIN

            out = np.minimum(out, self.bone_space.clearance(p) - self.cutter_radius - PLAN_MARGIN)
        return out

    def restrict(self, reach):
        """The plan's reach margin cut by :meth:`margin` (hole-frame points -> [m])."""
        def restricted(points_hole: np.ndarray) -> np.ndarray:
            p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
            out = np.asarray(reach(p), dtype=float).copy()
            ok = out >= 0.0
            if ok.any():
                out[ok] = np.minimum(out[ok], self.margin(p[ok]))
            return out
        return restricted

    def configuration_clear(self, points_hole: np.ndarray) -> np.ndarray:
        """Bool per hole-frame point (N, 3): the path builder's own check of a waypoint --
        some checked cable (every ``_CABLE_STRIDE``-th, inside every margin) puts the tip
        there with a configuration clear by ``WAYPOINT_MARGIN`` (:meth:`cable_score` through
        ``model.choose_cables``, which gives NaN exactly where none is)."""
        p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
        if p.shape[0] == 0:
            return np.zeros(0, dtype=bool)
        return np.isfinite(self.model.choose_cables(p))

    def cutter_centres(self) -> np.ndarray:
        """World voxel centres (M, 3) of the lesion field that the plan's lesion rule admits
        as cutter centres (lesion margin >= ``inner``), the cutter sphere kept
        ``r + PLAN_MARGIN`` off bone unless ``allow_bone_cut``: where a bound on what the
        whole family could cut is searched (simulation/sweep_collision.py)."""
        f = self.field
        near = f.sdf >= self.inner
        if not near.any():
            return np.zeros((0, 3))
        world = f.centres(near)
        if not self.allow_bone_cut:
            from .sweep import PLAN_MARGIN

            keep = self.bone_space.clearance(self.hole.to_hole(world)) >= self.cutter_radius + PLAN_MARGIN
            world = world[keep]
        return world

    def family_search(self, space: FreeSpace | None = None) -> Any:
        """Collision-aware reach's search over the whole 2-D family (cable, gamma) through
        this hole, with the plan's insertion window and cable range and the hole's cone
        (the bore's tilt limit is the search's own), on ``space`` (default: the static F,
        ``bone_space``, with reach's field: the family bound is collision-aware reach's)."""
        from .collision_search import CollisionSearch
        from .reach import ReachLimits

        m = self.model
        limits = ReachLimits(m.min_depth, m.max_depth, self.tip_cone, m.cable_lo, m.cable_hi)
        return CollisionSearch(self.bone_space.reach_view() if space is None else space, self.body, limits)

    def link_reach(self, reach):
        """The reach term of a link or transit about the axis: ``reach`` (the plan's margin
        without bone) cut by the cutter's distance to bone (unless ``allow_bone_cut``) and
        by the path builder's exact check of every point's configuration
        (:meth:`configuration_clear`), not the table of :meth:`margin`: the table (on the
        voxel centres, interpolated, less its margin) splits a set about the axis narrower
        than a voxel into islands the configurations themselves join. The points of a path about
        the axis are its waypoints (``about_axis`` samples them 0.25 mm and 2 deg apart,
        inside the builder's 0.5 mm and 5 deg), so a path this admits is one the builder
        executes: planned with the builder's check, not refused by it after. The callers
        need every point; the exact check runs only when the other terms hold at all."""
        def link(points_hole: np.ndarray) -> np.ndarray:
            p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
            out = np.asarray(reach(p), dtype=float).copy()
            if not self.allow_bone_cut:
                from .sweep import PLAN_MARGIN

                ok = out >= 0.0
                cutter = self.bone_space.clearance(p[ok]) - self.cutter_radius - PLAN_MARGIN
                out[ok] = np.minimum(out[ok], cutter)
            if out.size and bool(np.all(out >= 0.0)):
                out[~self.configuration_clear(p)] = -WAYPOINT_MARGIN
            return out
        return link

    def free(self, points_hole: np.ndarray) -> np.ndarray:
        """Where a transit's tip may go (hole frame (N, 3) -> bool): a collision-free
        configuration exists there (:meth:`clear_term`)."""
        return self.clear_term(points_hole) >= 0.0

    @staticmethod
    def far(voxel: float) -> float:
        """How far [m] a level between two of the lattice's levels may bulge out beyond both
        their contours before its far parts are swept, with bone: where the bone term bounds
        the admissible set inside the lesion, what the layers miss is lesion left uncut (not
        the over-cut band), so a bulge of a voxel is swept."""
        return float(voxel)

    def dab(self, g: Any, parts: Any, label: int) -> list:
        """The layers of a component too small for a lane (a free island of the bone
        term): one dab at its voxel centre deepest in the admissible set; [] if none."""
        from .sweep_lattice import KIND_LANE, _Piece

        pts = parts.voxels_hole(label, self.hole)
        if pts.shape[0] == 0:
            return []
        v = g(pts)
        k = int(np.argmax(v))
        if not v[k] >= 0.0:
            return []
        axial = bool(math.hypot(pts[k, 0], pts[k, 1]) < g.axis_clearance)
        return [[_Piece(pts[k:k + 1].copy(), False, KIND_LANE, axial)]]

    def admissible_points(self, with_bone: bool = True, step: float | None = None) -> np.ndarray:
        """World points (M, 3) of the plan's admissible set (lesion margin, the reach within
        the bore's tilt, and with ``with_bone`` the bone term) on a grid of half the voxel
        edge over the cutter-centre region: what the lanes may use, finer than the voxels."""
        f = self.field
        h = float(f.spacing.min()) if step is None else step
        near = f.sdf >= self.inner - float(f.spacing.max())
        if not near.any():
            return np.zeros((0, 3))
        idx = np.argwhere(near).astype(float)
        k = max(1, int(round(float(f.spacing.min()) / h)))
        offs = (np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5) / k - 0.5
        fine = (idx[:, None, :] + offs[None]).reshape(-1, 3)
        world = fine @ f.affine[:3, :3].T + f.affine[:3, 3]
        ok = f.distance(world) >= self.inner
        hole_pts = self.hole.to_hole(world[ok])
        reach = self.reach_without_bone
        g = np.asarray(reach(hole_pts), dtype=float)
        keep = g >= 0.0
        if with_bone and keep.any():
            keep[keep] = self.margin(hole_pts[keep]) >= 0.0
        return world[ok][keep]


def check_sweep_settings(scenario: Any, free_space: Lesion | None = None) -> None:
    """Refuse, before any work, the collision settings a sweep cannot plan with (one line):
    a free-space mask without collisions, or not a voxel grid."""
    c = scenario.settings.collision
    if free_space is not None and not c.enabled:
        raise InputError(f"{scenario.origin}: a free-space mask needs [collision] enabled (--collision)")
    if free_space is not None and not isinstance(free_space, Lesion):
        raise InputError(f"free_space must be a Lesion (a voxel grid), got {type(free_space).__name__}")
    if c.enabled:
        CollisionSettings.from_scenario(scenario)  # cross-key checks (a body wider than the bore)


def sweep_bone(scenario: Any, lesion: Lesion | None, field: Any, hole_index: int, model: ThroughHoleModel, *,
               cutter_radius: float, inner: float, free_space: Lesion | None = None,
               cavity: Cavity | None = None) -> SweepBone | None:
    """The bone model of a plan through ``hole_index`` when the scenario's ``[collision]``
    is enabled, else None. F's grid is the lesion's (None: the field's mask and affine).
    With ``body_in = "cleared"`` only the ``cavity`` (None: nothing cut yet) of the lesion is
    free."""
    c = scenario.settings.collision
    if not c.enabled:
        return None
    settings = CollisionSettings.from_scenario(scenario)
    if lesion is None:
        lesion = Lesion(np.asarray(field.mask), field.affine, "lesion")
    if settings.body_in == "cleared" and cavity is None:
        cavity = Cavity(np.zeros((0, 3)), cutter_radius)
    if settings.body_in != "cleared":
        cavity = None
    return SweepBone(settings, hole_index, model, lesion, field, cutter_radius=cutter_radius, inner=inner,
                     allow_bone_cut=c.allow_bone_cut, free_space=free_space, cavity=cavity)
