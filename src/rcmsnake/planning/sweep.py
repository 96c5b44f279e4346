"""Sweeps that remove a lesion: an executable tool path through one screw hole.

This module's one job is planning. :func:`plan_sweep` turns a lesion (a voxel mask in
the world frame) and a scenario into a :class:`SweepPlan`: tip waypoints, a full
configuration ``q`` (7,) for every waypoint on one continuous branch, and the time of
every waypoint. :func:`swept_volume` measures what a tip path removes (the planned one
and, after a run, the plant's true one, with the same function).

**Where the cutter may go.** The cutter is a sphere of radius ``r`` on the tip. Its
centre may lie where the lesion's signed distance (positive inside, measured on the
voxel grid) is at least ``r - overcut_tolerance``, so it never cuts more than the
tolerance outside the lesion, and where the tip is reachable with the shaft through the
hole's centre, inside every limit by :class:`~rcmsnake.planning.throughhole.Margins`.
This is the *admissible* set.

**The pattern.** Layers normal to the hole axis; in each layer, **rings about the hole
axis** (lanes are circles and arcs, never straight lines through the axis: on the
outward branch the roll about the shaft follows the tip's azimuth, and a lane across the
axis would need a half-turn of roll in no time), then the layer's **contour** (the
boundary of the admissible set, which cleans the ends of the arcs). Rings and layers
form a hexagonal lattice in the (distance from the axis, depth) half-plane: lane
spacing ``a``, layer spacing ``a sqrt(3) / 2``, alternate layers shifted by ``a / 2``,
which a sphere of radius ``a / sqrt(3)`` covers without gaps. The default
``a = 0.95 sqrt(3) r`` leaves 5 % for the voxel grid and tracking.

**Components.** The admissible set can split (at a neck thinner than the cutter, or
across separate parts of a lesion); every connected component is planned, the one that
can cut most of the lesion first (:mod:`.sweep_components`), with its own layers (a full
layer where it is thinner than the spacing; :mod:`.sweep_lattice`), and lanes at the
set's own depths wherever the layers leave cuttable voxels uncut (:mod:`.sweep_cover`).

**Order, links and transits** (:mod:`.sweep_order`, :mod:`.sweep_links`). In a component,
layers from shallow to deep (from the entry outward), the path starting on the first
piece it can go on from (a probe link or transit to the nearest other piece: a start
where no link or transit can leave would skip every later piece); in a layer the nearest
lane next (closed lanes start where the wrist is at +-pi and run in the direction that
unwinds the roll). A link between lanes is straight when that stays admissible and clear
of the axis, else the shortest admissible grid path (A*), shortened, else about the axis
where that stays admissible; corners are rounded by a fillet (``0.25 a``) where
it stays admissible. Between components, and wherever no link exists or the wrist would
wind past its range, a **transit** with the cutter off (inside the reach and a free
space, turning about the axis the way that unwinds the wrist). Pieces that still cannot
be executed are listed (:attr:`SweepPlan.skipped`) with their reason.

**Executable.** Every waypoint gets the outward-branch configuration whose cable
maximises the log-barrier of its margins (plus a continuity term), and arm joints from
Newton's method seeded by the previous waypoint (:mod:`.sweep_path`); a joint jump
between neighbours is an error, not a silent reconfiguration. The plan is then time-scaled: each segment takes
the longer of its length at the sweep speed and its largest joint motion at 80 % of
that joint's speed limit.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..control.tasks import PostureTask
from ..errors import InputError, UnreachableError
from ..validation import finite_scalar
from .lesion import Lesion
from .sweep_collision import register as register_bone
from .sweep_collision import sweep_bone
from .sweep_components import Components, components
from .sweep_cover import complete
from .sweep_field import LesionField, swept_volume
from .sweep_lattice import (
    _SAMPLE,
    KIND_CONTOUR,
    KIND_LANE,
    KIND_LINK,
    KIND_NAMES,
    KIND_TRANSIT,
    Admissible,
    _circular_runs,
    _LayerSampler,
    _Piece,
    _runs,
    component_layers,
)
from .sweep_links import FreeSpace, Linker, TransitPlanner
from .sweep_order import order_and_link
from .sweep_path import JOINT_LIMIT_MARGIN, SPEED_HEADROOM, PathBuilder, time_scale
from .throughhole import Margins, ThroughHoleModel

__all__ = [
    "KIND_CONTOUR", "KIND_LANE", "KIND_LINK", "KIND_NAMES", "KIND_TRANSIT", "JOINT_LIMIT_MARGIN",
    "LesionField", "SPACING_FACTOR", "SPEED_HEADROOM", "SweepEstimate", "SweepPlan", "SweepReference",
    "derived_spacing", "estimate_sweep", "plan_sweep", "swept_volume",
]

SPACING_FACTOR = 0.95
"""Derived lane spacing = ``SPACING_FACTOR * sqrt(3) * cutter radius``."""
PLAN_MARGIN = 5e-5  # [m] the admissible set keeps this inside the over-cut bound
# [m] Along the reach boundary the cutter cuts a full radius beyond its centres, so the
# contours there are kept close enough that the scallop between two of them is at most this
# deep (a fifth of a 0.5 mm voxel): ``2 sqrt(r^2 - (r - d)^2)`` apart (1.25 mm for r = 2 mm).
REACH_SCALLOP = 1e-4


def derived_spacing(cutter_radius: float) -> float:
    """The default lane spacing [m] for a cutter radius [m] (see the module docstring)."""
    return SPACING_FACTOR * math.sqrt(3.0) * cutter_radius


# ----------------------------------------------------------------------------- the plan
@dataclass(frozen=True, eq=False)
class SweepPlan:
    """An executable sweep.

    Attributes:
        points: Tip waypoints in the world [m] (N, 3).
        q: The configuration of every waypoint (N, 7) ([rad] x6, [m]), one branch.
        times: When the tip is at each waypoint [s] (N,), from 0.
        kinds: What the segment from each waypoint to the next belongs to (N,): 0 lane (ring
            or arc), 1 contour, 2 link, 3 transit (the cutter off).
        hole_index: The hole the sweep goes through.
        cutter_radius, spacing, overcut_tolerance: [m].
        speed: The sweep speed [m/s] (slower where a joint needs it).
        layers, lanes: How many layers and lanes (rings, arcs, contours) the plan has.
        skipped_lanes: Pieces (lanes, contours) that could not be executed and were left out.
        components: One entry per component of the admissible set, largest first:
            ``{"label", "admissible_voxels", "lanes", "skipped", "reason"}`` (reason: why it
            was left out entirely, else None).
        skipped: One entry per piece left out: ``{"component", "points" (hole frame, M x 3),
            "reason"}``.
        transits: One entry per transit: ``{"from", "to"}`` (component labels), ``length``
            [m], ``first``/``last`` (its waypoints).
        link_budget_hits: Link searches that gave up (a transit took their place).
        admissible: The admissible components on the lesion's grid (labels per voxel); None
            in a sweep result's plans (dropped once the coverage is computed).
    """

    points: np.ndarray
    q: np.ndarray
    times: np.ndarray
    kinds: np.ndarray
    hole_index: int
    cutter_radius: float
    spacing: float
    overcut_tolerance: float
    speed: float
    layers: int
    lanes: int
    skipped_lanes: int = 0
    components: tuple = ()
    skipped: tuple = ()
    transits: tuple = ()
    link_budget_hits: int = 0
    admissible: Components | None = field(default=None, repr=False)
    _cum: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("points", "q", "times", "kinds"):
            getattr(self, name).setflags(write=False)
        cum = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(self.points, axis=0), axis=1))))
        cum.setflags(write=False)
        object.__setattr__(self, "_cum", cum)

    @property
    def length(self) -> float:
        """Tip path length [m]."""
        return float(self._cum[-1])

    @property
    def cutting(self) -> np.ndarray:
        """Per segment (N - 1,): the cutter is on (everything but transits)."""
        return self.kinds[:-1] != KIND_TRANSIT

    @property
    def duration(self) -> float:
        """Time the sweep takes [s]."""
        return float(self.times[-1])

    def reference(self, posture: PostureTask | None = None, dt: float | None = None) -> SweepReference:
        """The plan as a run's tip reference; it sets ``posture``'s target every tick.
        ``dt``: the run's tick [s], if known (the targets of whole blocks of ticks are
        then interpolated at once, with the same formulas)."""
        return SweepReference(self, posture, dt)


class SweepReference:
    """A timed tip reference that also carries the planned configuration.

    ``at(t)`` returns the tip target at ``t`` (linear between waypoints) and, if a
    :class:`~rcmsnake.control.tasks.PostureTask` was given, sets its target to the
    planned configuration at ``t`` (linear between waypoints): the run loop needs no
    special case for sweeps.

    With ``dt`` given, a time on the tick grid ``(k + 1) * dt`` is served from a block of
    ``_BLOCK`` ticks interpolated at once (numpy over the block, operation for operation
    the scalar formulas below, so the values are the same); any other time is
    interpolated alone. The targets it returns are read-only.
    """

    _BLOCK = 4096

    def __init__(self, plan: SweepPlan, posture: PostureTask | None = None, dt: float | None = None) -> None:
        self.plan = plan
        self.posture = posture
        self.points = plan.points
        self.length = plan.length
        self.duration = plan.duration
        self._times = plan.times.tolist()
        self.dt = None if dt is None else finite_scalar(dt, "tick", lo=0.0, lo_open=True, unit="s")
        # The block served last: its first tick, tip targets and configurations.
        self._block: tuple[int, np.ndarray | None, np.ndarray | None] = (-1, None, None)
        if posture is not None:
            posture.set_target(plan.q[0])

    def _locate(self, t: float) -> tuple[int, float]:
        times = self._times
        if t <= 0.0:
            return 0, 0.0
        if t >= times[-1]:
            return len(times) - 1, 0.0
        i = bisect_right(times, t) - 1
        span = times[i + 1] - times[i]
        return i, (t - times[i]) / span if span > 0 else 0.0

    def _interpolate(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip targets (M, 3) and configurations (M, 7) at times ``ts``, as :meth:`_locate`
        and the scalar formulas give them one at a time."""
        times = self.plan.times
        n = times.shape[0]
        i = np.clip(np.searchsorted(times, ts, side="right") - 1, 0, n - 1)
        nxt = np.minimum(i + 1, n - 1)
        span = times[nxt] - times[i]
        inside = (ts > 0.0) & (ts < times[-1]) & (span > 0)
        f = np.where(inside, (ts - times[i]) / np.where(span > 0, span, 1.0), 0.0)
        i = np.where(ts >= times[-1], n - 1, np.where(ts <= 0.0, 0, i))
        nxt = np.minimum(i + 1, n - 1)
        p, q = self.plan.points, self.plan.q
        fc = f[:, None]
        moving = (f != 0.0)[:, None]
        tips = np.where(moving, p[i] + fc * (p[nxt] - p[i]), p[i])
        qs = np.where(moving, q[i] + fc * (q[nxt] - q[i]), q[i])
        tips.setflags(write=False)
        qs.setflags(write=False)
        return tips, qs

    def tick_targets(self, first: int, n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Tip targets (n, 3) and planned configurations (n, 7) of ticks ``first .. first +
        n - 1`` (times ``(k + 1) * dt``): what :meth:`at` returns and sets on them, for the
        compiled tick loop (which feeds the posture target itself)."""
        if self.dt is None or dt != self.dt:
            raise ValueError(f"tick_targets: the reference's tick is {self.dt}, not {dt}")
        return self._interpolate((np.arange(first, first + n) + 1) * self.dt)

    def at(self, t: float) -> np.ndarray:
        """Tip target (3,) [m] at ``t`` [s] (clamped to the ends)."""
        t = float(t)
        if self.dt is not None and t > 0.0:
            k = int(round(t / self.dt)) - 1
            if k >= 0 and (k + 1) * self.dt == t:  # on the tick grid: from its block
                first, tips, qs = self._block
                if tips is None or qs is None or not first <= k < first + self._BLOCK:
                    first = k
                    tips, qs = self._interpolate((np.arange(k, k + self._BLOCK) + 1) * self.dt)
                    self._block = (first, tips, qs)
                if self.posture is not None:
                    self.posture.set_target(qs[k - first])
                return tips[k - first]
        i, f = self._locate(t)
        p, q = self.plan.points, self.plan.q
        if f == 0.0:
            if self.posture is not None:
                self.posture.set_target(q[i])
            return p[i].copy()
        if self.posture is not None:
            self.posture.set_target(q[i] + f * (q[i + 1] - q[i]))
        return p[i] + f * (p[i + 1] - p[i])


# ----------------------------------------------------------------------------- planning
def plan_sweep(scenario, lesion, *, hole_index: int = 0, cutter_radius: float | None = None,
               spacing: float | None = None, overcut_tolerance: float | None = None,
               speed: float | None = None, margins: Margins | None = None,
               todo: np.ndarray | None = None, free: FreeSpace | None = None,
               free_space: Lesion | None = None, cavity=None) -> SweepPlan:
    """Plan a sweep of ``lesion`` through hole ``hole_index`` (see the module docstring).

    Args:
        scenario: The scenario (robot, limits, holes).
        lesion: Any object with ``mask`` (I, J, K) bool and ``affine`` (4, 4) index ->
            world [m], e.g. :class:`~rcmsnake.planning.lesion.Lesion`.
        hole_index: 0 = ``[hole]``, 1.. = ``implant.holes``.
        cutter_radius, spacing, overcut_tolerance: [m]; None: the scenario's ``[lesion]``
            keys (spacing 0 there: derived from the cutter radius).
        speed: Sweep speed [m/s]; None: ``path.speed_mm_s``.
        todo: Voxels (the lesion's grid) still to remove (default: the whole lesion): lanes
            and components that would cut none of them are not planned (a later hole of a
            sequence). The over-cut bound is always the whole lesion's.
        free: Where transits may go (hole frame points -> bool); default: everywhere.
        free_space, cavity: ``[collision]`` on: a CT free-space mask (lesion grid), and for
            ``body_in = "cleared"`` what the cutter has removed so far
            (:class:`~rcmsnake.planning.freespace.Cavity`; None: nothing yet).

    Raises:
        InputError: a bad value.
        UnreachableError: no part of the lesion can be swept through this hole.
    """
    return estimate_sweep(scenario, lesion, hole_index=hole_index, cutter_radius=cutter_radius,
                          spacing=spacing, overcut_tolerance=overcut_tolerance, speed=speed,
                          margins=margins, todo=todo, free_space=free_space, cavity=cavity).plan(free)


@dataclass(frozen=True, eq=False)
class SweepEstimate:
    """A sweep's lanes before they are executed: what the plan through a hole will sweep if
    every lane is executed, at a fraction of the plan's cost (no configurations, no links).
    :func:`estimate_sweep` makes it; :meth:`plan` executes it (the same plan as
    :func:`plan_sweep`).

    Attributes:
        hole_index: The hole.
        lanes: How many lanes.
        cut: The lesion grid's voxels the lanes sweep (bool, grid shape), the cutter sphere
            along every lane (links and transits not counted); computed on first use.
        wrist_turn: The azimuth about the hole axis the lanes turn through [rad] (the roll
            follows the azimuth: the lanes' share of the plan's wrist travel).
    """

    hole_index: int
    lanes: int
    _stage: dict = field(repr=False)

    @cached_property
    def _swept(self) -> tuple[np.ndarray, float]:
        st = self._stage
        pieces = [piece for _, layers in st["layered"] for pcs in layers for piece in pcs]
        return _lanes_swept(st["g"].field, st["setup"].hole, pieces, st["r"])

    @property
    def cut(self) -> np.ndarray:
        return self._swept[0]

    @property
    def wrist_turn(self) -> float:
        return self._swept[1]

    def plan(self, free: FreeSpace | None = None) -> SweepPlan:
        """The executable plan of these lanes (``free``: as for :func:`plan_sweep`)."""
        return _execute(free=free, **self._stage)


def estimate_sweep(scenario, lesion, *, hole_index: int = 0, cutter_radius: float | None = None,
                   spacing: float | None = None, overcut_tolerance: float | None = None,
                   speed: float | None = None, margins: Margins | None = None,
                   todo: np.ndarray | None = None, free_space: Lesion | None = None,
                   cavity=None) -> SweepEstimate:
    """The lanes of the sweep through hole ``hole_index`` and what they sweep
    (:class:`SweepEstimate`); the arguments and errors of :func:`plan_sweep`."""
    d = scenario.settings.lesion
    r = finite_scalar(d.cutter_radius if cutter_radius is None else cutter_radius,
                      "cutter radius", lo=0.0, lo_open=True, unit="m")
    tol = finite_scalar(d.overcut_tolerance if overcut_tolerance is None
                        else overcut_tolerance, "over-cut tolerance", lo=0.0, unit="m")
    if spacing is None:
        spacing = d.spacing or derived_spacing(r)
    a = finite_scalar(spacing, "spacing", lo=0.0, lo_open=True, unit="m")
    v = finite_scalar(scenario.settings.path.speed if speed is None else speed,
                      "sweep speed", lo=0.0, lo_open=True, unit="m/s")
    if tol >= r:
        raise InputError(f"the over-cut tolerance ({tol * 1e3:g} mm) must be below the cutter radius "
                         f"({r * 1e3:g} mm)")
    sc = scenario.through_hole(hole_index)
    setup = sc.build()
    hole = setup.hole
    field_ = lesion if isinstance(lesion, LesionField) else LesionField(lesion.mask, lesion.affine)
    voxel = float(field_.spacing.min())
    if a < voxel:
        # Lanes closer than a voxel cannot change the coverage measured on the grid, and the
        # plan's size grows as 1/a^2: a spacing in metres (0.0024) would plan for hours.
        raise InputError(f"the lane spacing ({a * 1e3:g} mm) must be at least the lesion's voxel "
                         f"edge ({voxel * 1e3:g} mm); spacing_mm is in mm")
    if todo is not None:
        todo = np.asarray(todo, dtype=bool)
        if todo.shape != field_.mask.shape:
            raise InputError(f"todo must have the lesion grid's shape {field_.mask.shape}, got {todo.shape}")
    model = ThroughHoleModel.from_scenario(sc, setup.robot, hole, margins or Margins())
    clearance = 0.25 * a
    inner = r - tol + PLAN_MARGIN
    bone = sweep_bone(scenario, lesion if isinstance(lesion, Lesion) else None, field_, hole_index, model,
                      cutter_radius=r, inner=inner, free_space=free_space,
                      cavity=cavity)  # [collision] on: cuts the cone to the bore
    g = Admissible(field_, model, hole, inner, clearance, bound=r - tol)
    reach = g.reach
    if bone is not None:  # shaft and body in F: cutter centres, cables and transits
        g.reach = bone.restrict(reach)
    # Components and what each can cut are the cuttable set's (the over-cut bound without
    # the plan's margin): a grid whose signed distances fall on the bound (1 mm voxels:
    # 1.5 mm exactly) is cuttable, and sweep_cover's lanes may go there.
    # The margin table (the model's own sign) is kept for the coverage's plannable band,
    # which is defined with the default margins.
    parts = components(field_, g.reach, hole, r - tol, r,
                       margin=reach if (margins or Margins()) == Margins() else None)
    if parts.count == 0:
        raise UnreachableError(
            f"no part of the lesion can be swept through hole {hole_index}: no point at least "
            f"{(r - tol) * 1e3:.2f} mm inside the lesion (cutter radius {r * 1e3:g} mm less the "
            f"over-cut tolerance {tol * 1e3:g} mm) is reachable with the shaft through the hole"
            + (", with the shaft and the SDM's body in free space (blocked by bone)" if bone else ""))
    centres_hole = hole.to_hole(field_.centres(parts.labels > 0))
    grid_step = min(2.5e-4, 0.5 * float(field_.spacing.min()))
    pad = 4 * grid_step + 0.5 * a
    sampler = _LayerSampler(g, centres_hole[:, :2].min(axis=0) - pad,
                            centres_hole[:, :2].max(axis=0) + pad, grid_step)
    skin = 2.2 * math.sqrt(r * r - (r - tol) ** 2)
    # Boundary-following contour levels along the reach boundary (sweep_lattice); not in a
    # collision-aware sweep, whose reach margin holds the body's clearance too.
    reach_gap = 2.0 * math.sqrt(r * r - (r - min(REACH_SCALLOP, r)) ** 2)
    far = bone.far(voxel) if bone is not None else None  # bone bounds the set inside the lesion
    wanted = _Wanted(field_, hole, todo, r) if todo is not None else None
    layered: list[tuple[int, list[list[_Piece]]]] = []
    info: dict[int, dict] = {}
    for label in range(1, parts.count + 1):
        info[label] = {"label": label, "admissible_voxels": int(parts.sizes[label]),
                       "cuttable_voxels": int(parts.removable[label]), "lanes": 0, "skipped": 0,
                       "reason": None}
        if wanted is not None and not wanted.near_component(parts, label):
            info[label]["reason"] = "nothing of it is left to remove"
            continue
        layers = component_layers(sampler, parts, label, hole, a=a, clearance=clearance, skin=skin, far=far,
                                  reach_gap=reach_gap if bone is None else None)
        if not layers and bone is not None:  # a free island too small for a lane: one dab
            layers = bone.dab(g, parts, label)
        if wanted is not None:
            layers = [kept for kept in (wanted.filter(p) for p in layers) if kept]
        # What the lattice leaves uncut gets lanes at the set's own depths (sweep_cover).
        layers = complete(layers, g, parts, label, hole, radius=r, a=a, todo=todo,
                          to_boundary=bone is None)
        if not layers:
            info[label]["reason"] = "no lane fits in it"
            continue
        layered.append((label, layers))
    if not layered:
        raise UnreachableError(f"no part of the lesion can be swept through hole {hole_index}")
    stage = dict(hole_index=hole_index, r=r, tol=tol, a=a, v=v, setup=setup, model=model, g=g,
                 parts=parts, clearance=clearance, layered=layered, info=info, bone=bone,
                 reach=reach)
    return SweepEstimate(hole_index, sum(len(pcs) for _, layers in layered for pcs in layers), stage)


def _lanes_swept(field_: LesionField, hole, pieces: list[_Piece], radius: float) -> tuple[np.ndarray, float]:
    """The voxels the cutter sweeps along every piece (one swept-volume call, the cutter off
    between pieces) and the azimuth the pieces turn through [rad]."""
    pts, on, turn = [], [], 0.0
    for piece in pieces:
        p = np.vstack((piece.points, piece.points[:1])) if piece.closed else piece.points
        pts.append(p)
        on.append(np.concatenate(([False], np.ones(p.shape[0] - 1, dtype=bool))))
        if p.shape[0] > 1:
            turn += float(np.abs(np.diff(np.unwrap(np.arctan2(p[:, 1], p[:, 0])))).sum())
    path = np.vstack(pts)
    cutting = np.concatenate(on)[1:]
    removed = swept_volume(field_, hole.to_world(path), np.arange(path.shape[0], dtype=float), radius, cutting)
    return np.isfinite(removed), turn


def _execute(*, hole_index, r, tol, a, v, setup, model, g, parts, clearance, layered, info,
             free: FreeSpace | None, bone=None, reach=None) -> SweepPlan:
    """The plan of an estimate's lanes: order, links, transits, configurations, timing
    (``bone``: the collision-aware sweep's bone model, ``reach`` the margin without it)."""
    user_free = free
    if bone is not None:  # transits stay where a collision-free configuration exists
        free = bone.free if free is None else (lambda p, f=free: np.asarray(f(p), dtype=bool) & bone.free(p))
    info = {k: dict(c) for k, c in info.items()}  # an estimate may be executed more than once
    hole = setup.hole
    builder = PathBuilder(model, setup.q0)
    # About the axis, with bone: the reach and the cutter off bone; each waypoint's
    # configuration is checked exactly by the builder (SweepBone.link_reach).
    turn_reach = None if bone is None else bone.link_reach(reach)
    linker = Linker(g, a, turn_reach=turn_reach)
    transit = TransitPlanner(model, clearance, free, reach=g.reach if reach is None else reach,
                             turn=None if turn_reach is None else (turn_reach, user_free))
    order = order_and_link(_open_start(layered, g, linker, transit), g, a, builder, linker, transit)
    for sk in order.skipped:
        info[sk.component]["skipped"] += 1
    for label, n in order.lanes_by_component.items():
        info[label]["lanes"] = n
        if n == 0:
            reasons = [sk.reason for sk in order.skipped if sk.component == label]
            info[label]["reason"] = reasons[-1] if reasons else "no lane could be executed"
    if not order.lanes:
        raise UnreachableError(f"no lane of the sweep through hole {hole_index} can be executed: "
                               f"{builder.last_error}")
    path, kinds, q = builder.arrays()
    times = time_scale(path, q, v, _speed_limits(setup.controller))
    skipped = tuple({"component": sk.component, "points": hole.to_world(sk.points), "reason": sk.reason}
                    for sk in order.skipped)
    transits = tuple({"from": t.source, "to": t.target, "length": t.length, "first": t.first, "last": t.last}
                     for t in order.transits)
    plan = SweepPlan(hole.to_world(path), q, times, kinds, hole_index, r, a, tol, v,
                     sum(len(layers) for _, layers in layered), order.lanes, len(order.skipped),
                     tuple(info[k] for k in sorted(info)), skipped, transits, linker.budget_hits, parts)
    if bone is not None:
        register_bone(plan, bone, reach)
    return plan


def _open_start(layered: list[tuple[int, list[list[_Piece]]]], g: Admissible, linker: Linker,
                transit: TransitPlanner, probes: int = 40) -> list[tuple[int, list[list[_Piece]]]]:
    """The pieces in their order (the entry outward: shallow layers first), but starting on
    the first piece of the first component the path can go on from: one whose end some
    link or transit joins to the nearest other piece. A path that starts where it cannot
    go on (a piece ending where the set about the axis is too narrow for links, or where
    no collision-free configuration lets a transit start) skips every later piece
    (measured: one lane of 316 on a deep convex lesion the channel opens into). The
    first ``probes`` pieces are tried; the order is unchanged when the first one can go
    on or none can."""
    from .sweep_order import _axial_dab

    if not layered:
        return layered
    label, layers = layered[0]
    flat = [(i, j, piece) for i, pieces in enumerate(layers) for j, piece in enumerate(pieces)]
    if len(flat) < 2:
        return layered
    for n, (i, j, piece) in enumerate(flat[:probes]):
        if piece.axial:
            options = _axial_dab(piece, None, g)
            ends = [options[0][-1]] if options else []
        else:
            ends = [piece.points[-1], piece.points[0]] if not piece.closed else [piece.points[0]]
        rest = [p for k, (_, _, p) in enumerate(flat) if k != n]
        if not any(_goes_on(end, rest, linker, transit) for end in ends):
            continue
        if n == 0:
            return layered
        first = [piece, *layers[i][:j], *layers[i][j + 1:]]
        return [(label, [first, *layers[:i], *layers[i + 1:]]), *layered[1:]]
    return layered


def _goes_on(end: np.ndarray, rest: list[_Piece], linker: Linker, transit: TransitPlanner) -> bool:
    """Some link or transit joins ``end`` to the nearest of ``rest`` (either end of it)."""
    from .sweep_order import _nearest

    piece = rest[_nearest(rest, end)]
    targets = [piece.points[0]] if piece.closed or piece.axial else [piece.points[0], piece.points[-1]]
    for q in targets:
        if linker.link(end, q, axis=not piece.axial) is not None or transit.plan(end, q) is not None:
            return True
    return False


class _Wanted:
    """The voxels still to remove: which pieces would cut any of them."""

    def __init__(self, field_: LesionField, hole, todo: np.ndarray, radius: float) -> None:
        from scipy.spatial import cKDTree

        self.hole, self.radius = hole, radius
        pts = hole.to_hole(field_.centres(todo)) if todo.any() else np.zeros((0, 3))
        self.tree = cKDTree(pts) if pts.shape[0] else None

    def _near(self, pts: np.ndarray) -> np.ndarray:
        if self.tree is None:
            return np.zeros(pts.shape[0], dtype=bool)
        return np.isfinite(self.tree.query(pts, distance_upper_bound=self.radius)[0])

    def near_component(self, parts, label: int) -> bool:
        return bool(self._near(parts.voxels_hole(label, self.hole)).any())

    def filter(self, pieces: list[_Piece]) -> list[_Piece]:
        out = []
        for piece in pieces:
            near = self._near(piece.points)
            if near.all():
                out.append(piece)
            elif near.any():
                # The runs that cut something left, grown by a cutter radius each way.
                grow = max(1, int(math.ceil(self.radius / _SAMPLE)))
                m = near.shape[0]
                wide = np.convolve(near.astype(int), np.ones(2 * grow + 1, dtype=int))[grow:grow + m] > 0
                for run in (_circular_runs(wide) if piece.closed else _runs(wide)):
                    if len(run) >= 2 or piece.points.shape[0] == 1:
                        out.append(_Piece(piece.points[run], False, piece.kind, piece.axial))
        return out


def _speed_limits(controller) -> np.ndarray:
    from ..control.fixtures import JointVelocityLimits

    for f in controller.fixtures:
        if isinstance(f, JointVelocityLimits):
            return np.array(f.speeds)
    return np.full(7, np.inf)
