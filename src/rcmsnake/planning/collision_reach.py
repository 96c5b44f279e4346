"""Collision-aware reach: the lesion voxels a tip reaches with the shaft and the body in F.

This module's one job: per hole, which voxels of a lesion some configuration reaches
(the voxel centre within the cutter radius of the tip) with the rigid shaft and the SDM's
body inside the free space F (:mod:`rcmsnake.planning.freespace`, ``body_in = "lesion"``),
for the SDM and for the rigid tool, and why the others are not reached.

How a tip's collision-free configurations are searched is
:mod:`~rcmsnake.planning.collision_search`'s (:class:`CollisionSearch`, importable from here).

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
from .collision_search import CollisionSearch, ShaftDirections
from .freespace import CollisionSettings, FreeSpace
from .lesion import Lesion
from .reach import ReachLimits, TipWorkspace

if TYPE_CHECKING:  # pragma: no cover
    from ..kinematics.sdm import SDM
    from .reach import HoleReach

__all__ = ["CAUSES", "CollisionHoleReach", "CollisionReach", "CollisionSearch", "collision_reach",
           "collision_summary"]

CAUSES = ("out_of_workspace", "blocked_by_cup", "blocked_by_bone")
_ML = 1e6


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
                    cell: float = 0.5e-3) -> CollisionReach:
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
    workspaces: dict[tuple[float, bool], TipWorkspace] = {}  # per bore tilt limit (holes share it)
    for h in holes:
        local = h.hole.to_hole(points)
        space = FreeSpace(settings, h.index, h.hole, lesion, free_space=free_space, cell=cell,
                          reach=far).reach_view()
        cup_lim = settings.cup_tilt_limit(h.index)
        cup_limits = ReachLimits(limits.min_depth, limits.max_depth, min(limits.cone, cup_lim),
                                 limits.cable_lo, limits.cable_hi)

        def workspace(rigid: bool, cup_limits: ReachLimits = cup_limits) -> TipWorkspace:
            key = (cup_limits.cone, rigid)
            if key not in workspaces:
                workspaces[key] = TipWorkspace(sdm, cup_limits, rigid=rigid)
            return workspaces[key]

        cup_reach = workspace(False).within(local, cutter_radius) & h.reachable
        empty = np.zeros(len(points), dtype=bool)
        if space.channel_depth is None and free_space is None:  # the shaft cannot enter the bone
            results.append(CollisionHoleReach(h.index, empty, empty, cup_reach, h.reachable,
                                              settings.epsilon(h.index), cup_lim, 0.0, None,
                                              space.channel_message, lesion.voxel_volume))
            continue
        masks = []
        tilt = 0.0
        shafts = ShaftDirections.of(space, limits)  # one table for the SDM and the rigid tool
        cells = _TipCells.of(space, body.radius, local, cutter_radius)  # and one set of tip cells
        for rigid in (False, True):
            search = CollisionSearch(space, body, limits, rigid=rigid, shafts=shafts)  # its defaults
            tilt = search.psi_max if not rigid else tilt
            masks.append(_reach_mask(search, cells, workspace(rigid), local, cutter_radius) & cup_reach)
        results.append(CollisionHoleReach(h.index, masks[0], masks[1], cup_reach, h.reachable,
                                          settings.epsilon(h.index), cup_lim, tilt, space.channel_depth,
                                          None, lesion.voxel_volume))
    usable = tuple(h.index for h in holes if h.arm_reachable)
    by_index = {r.index: r for r in results}
    union = _greedy([by_index[i] for i in usable])
    return CollisionReach(settings, tuple(results), usable, union, (float(err.min()), float(err.max())))


@dataclass(frozen=True, eq=False)
class _TipCells:
    """The candidate tip cells of one hole, for the SDM and the rigid tool alike: the field's
    cells in F (within half a cell diagonal), within a tube radius of a point where a tube
    ball fits (the last body ball lies one radius behind the tip) and within the cutter
    radius of a lesion voxel. ``idx`` (N, 3) field indices, ``centres`` (N, 3) hole frame,
    ``depth`` (N,) the field there (deepest in F first)."""

    idx: np.ndarray
    centres: np.ndarray
    depth: np.ndarray
    h: float

    @classmethod
    def of(cls, space: FreeSpace, tube_radius: float, local: np.ndarray, cutter_radius: float) -> _TipCells:
        from scipy import ndimage
        from scipy.spatial import cKDTree

        h = float(np.max(space.cell))
        slack = 0.5 * math.sqrt(3.0) * h
        # Only the field's box around the lesion (padded by the cutter, a tube radius and a
        # cell: every cell near the lesion sees every cell of the box its test needs) --
        # a free-space mask can make the field far larger than the lesion.
        inv = np.linalg.inv(space.affine_hole)
        at = local @ inv[:3, :3].T + inv[:3, 3]
        pad = np.ceil((cutter_radius + tube_radius + slack) / np.asarray(space.cell)).astype(np.intp) + 2
        lo = np.maximum(np.floor(at.min(axis=0)).astype(np.intp) - pad, 0)
        hi = np.minimum(np.ceil(at.max(axis=0)).astype(np.intp) + pad + 1, np.array(space.shape))
        box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
        field = space.field[box]
        fits = field >= tube_radius - slack
        near_fit = ndimage.distance_transform_edt(~fits, sampling=space.cell) <= tube_radius + slack
        idx = np.argwhere(near_fit & (field >= -slack)) + lo
        centres = idx @ space.affine_hole[:3, :3].T + space.affine_hole[:3, 3]
        dist, _ = cKDTree(local).query(centres, distance_upper_bound=cutter_radius * (1 + 1e-9))
        near = np.isfinite(dist)
        idx, centres = idx[near], centres[near]
        return cls(idx, centres, space.field[tuple(idx.T)], h)


def _reach_mask(search: CollisionSearch, cells: _TipCells, ws: TipWorkspace, local: np.ndarray,
                cutter_radius: float) -> np.ndarray:
    """Lesion voxels within the cutter radius of a collision-free tip cell centre.

    Tip cells: ``cells`` inside the tip set ``ws``. Tested on every second cell per axis
    first, then the cells near a free one that could still reach an unreached voxel.
    """
    from scipy.spatial import cKDTree

    h = cells.h
    cand_idx = np.flatnonzero(ws.contains(cells.centres))
    idx, centres = cells.idx, cells.centres
    found = np.zeros(len(centres), dtype=bool)
    coarse = np.all(idx[cand_idx] % 2 == 0, axis=1)
    # Coarse cells deepest in F first, in chunks; after each chunk the cells that can no
    # longer reach an unreached voxel are dropped.
    first = cand_idx[coarse]
    first = first[np.argsort(-cells.depth[first], kind="stable")]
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
