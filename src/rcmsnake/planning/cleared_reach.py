"""Collision-aware reach under ``body_in = "cleared"``: what a growing cavity can reach.

This module's one job is the bound that a growing-cavity sweep (the body only where the
cutter has been, :mod:`rcmsnake.simulation.sweep_cavity`) cannot beat, on the same 2-D
family of configurations as collision-aware reach (:mod:`.collision_reach`).

**The definition.** With ``F0 = cavity inside the cup ∪ bore ∪ channel ∪ free-space
mask``, ``L`` the lesion, ``r`` the cutter radius and, for a set ``R`` of cutter centres
(tip positions), the cavity ``C(R) = F0 ∪ ((R ⊕ B_r) ∩ L)`` (the cutter removes lesion,
not bone), let ``Φ(R)`` be the tip cells (the field's cells within the cutter radius of a
lesion voxel) at which some configuration of the 2-D family puts the tip with the shaft and
the body inside ``C(R)``. ``Φ`` is monotone (a larger cavity frees more), so the rounds
``R_0 = ∅, R_{k+1} = Φ(R_k)`` grow to its least fixpoint ``R* = Φ(R*)``. **Cleared reach** is
the share of the lesion's voxels within ``r`` of ``R*``.

**Why it bounds every growing-cavity sweep.** Let a sweep cut at tips ``p_1, p_2, ...``,
the body at ``p_i`` inside ``F0 ∪ ⋃_{j<i} B(p_j, r) ∩ L``. If every ``p_j`` (``j < i``) lies in
``R*`` then that cavity lies in ``C(R*)``, so ``p_i ∈ Φ(R*) = R*``; by induction every tip the
sweep cuts at is in ``R*``, and every voxel it removes lies within ``r`` of ``R*``. Cleared
reach is therefore at most the static (``body_in = "lesion"``) collision-aware reach, whose
F contains every ``C(R)``.

**How it is computed** (:func:`cleared_reach`): round ``k`` builds ``F`` with the cavity of
``R_k`` (:class:`~rcmsnake.planning.freespace.FreeSpace` with a
:class:`~rcmsnake.planning.freespace.Cavity`: its cells are those whose whole cube lies in
a ball, so ``F`` lies inside ``C(R_k)``) and tests, with collision-aware reach's search
(:class:`~rcmsnake.planning.collision_search.CollisionSearch`), the candidate tip cells not
yet in ``R_k`` (in F's field near where a tube ball fits, within the cutter radius of a
lesion voxel, inside the tip set the bore's tilt allows). A round that adds no cell is
the fixpoint (``converged``); at most ``max_rounds`` rounds. The tests check the fixpoint
(one more round adds nothing), the inclusion in the static reach, and that a sweep's cut
stays within it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..kinematics.body import BodyModel
from .collision_search import CollisionSearch
from .freespace import Cavity, CollisionSettings, FreeSpace
from .lesion import Lesion
from .tip_workspace import ReachLimits, TipWorkspace

__all__ = ["ClearedReach", "cleared_reach"]


@dataclass(frozen=True, eq=False)
class ClearedReach:
    """Cleared reach of one hole (see the module doc).

    Attributes:
        index: The hole.
        reachable: Per lesion voxel (``lesion.points()`` order): within the cutter radius of
            ``R*``.
        tips: ``R*``: the tip cell centres [m], hole frame (M, 3).
        rounds: Tip cells added per round (the last 0 when converged).
        converged: The last round added nothing (``R*`` is a fixpoint).
    """

    index: int
    reachable: np.ndarray
    tips: np.ndarray
    rounds: tuple[int, ...]
    converged: bool

    @property
    def fraction(self) -> float:
        return float(self.reachable.mean()) if self.reachable.size else 0.0


def _candidates(space: FreeSpace, r_tube: float, local: np.ndarray, radius: float,
                ws: TipWorkspace) -> np.ndarray:
    """Tip cell centres (hole frame) that may hold a free tip: in F's field, within a tube
    radius of where a tube ball fits, within the cutter radius of a lesion voxel, in the
    tip set (as collision-aware reach's search)."""
    from scipy import ndimage
    from scipy.spatial import cKDTree

    h = float(np.max(space.cell))
    slack = 0.5 * math.sqrt(3.0) * h
    fits = space.field >= r_tube - slack
    if not fits.any():
        return np.zeros((0, 3))
    near_fit = ndimage.distance_transform_edt(~fits, sampling=space.cell) <= r_tube + slack
    idx = np.argwhere(near_fit & (space.field >= -slack))
    centres = idx @ space.affine_hole[:3, :3].T + space.affine_hole[:3, 3]
    dist, _ = cKDTree(local).query(centres, distance_upper_bound=radius * (1 + 1e-9))
    centres = centres[np.isfinite(dist)]
    return centres[ws.contains(centres)] if centres.shape[0] else centres


def cleared_reach(settings: CollisionSettings, sdm, limits: ReachLimits, lesion: Lesion, hole, index: int,
                  cutter_radius: float, *, free_space: Lesion | None = None, cell: float = 0.5e-3,
                  cables: int = 401, max_rounds: int = 40, rigid: bool = False) -> ClearedReach:
    """Cleared reach of ``lesion`` through hole ``index`` (frame ``hole``), see the module doc
    (``rigid``: of the rigid tool, the SDM held straight, under the same rules).

    Raises:
        InputError: a bad value, a free-space mask on another grid.
    """
    from scipy.spatial import cKDTree

    if not isinstance(settings, CollisionSettings):
        raise InputError(f"settings must be CollisionSettings, got {type(settings).__name__}")
    if not (math.isfinite(cutter_radius) and cutter_radius > 0.0):
        raise InputError(f"cutter radius must be positive, got {cutter_radius!r}")
    if isinstance(max_rounds, bool) or not isinstance(max_rounds, int) or max_rounds < 1:
        raise InputError(f"max_rounds must be a positive integer, got {max_rounds!r}")
    body = BodyModel(sdm, settings.sdm_radius, nominal_length=settings.sdm_length)
    lo, hi = sdm.cable_range
    far = limits.max_depth + float(body.lengths(np.linspace(lo, hi, 201)).max()) + cutter_radius + 0.01
    local = hole.to_hole(lesion.points())
    cone = min(limits.cone, settings.cup_tilt_limit(index))
    cup_limits = ReachLimits(limits.min_depth, limits.max_depth, cone, limits.cable_lo, limits.cable_hi)
    ws = TipWorkspace(sdm, cup_limits, rigid=bool(rigid))
    tips = np.zeros((0, 3))
    rounds: list[int] = []
    converged = False
    for _ in range(max_rounds):
        cavity = Cavity(hole.to_world(tips) if tips.shape[0] else np.zeros((0, 3)), cutter_radius,
                        within_lesion=True)
        space = FreeSpace(settings, index, hole, lesion, free_space=free_space, cell=cell, reach=far,
                          cavity=cavity).reach_view()
        if space.channel_depth is None and free_space is None:  # the shaft cannot enter the bone
            converged = True
            rounds.append(0)
            break
        cand = _candidates(space, body.radius, local, cutter_radius, ws)
        if tips.shape[0] and cand.shape[0]:
            d, _ = cKDTree(tips).query(cand, distance_upper_bound=1e-9)
            cand = cand[~np.isfinite(d)]
        search = CollisionSearch(space, body, limits, rigid=bool(rigid), cables=cables)
        new = cand[search.free_tips(cand)] if cand.shape[0] else cand
        rounds.append(int(new.shape[0]))
        if new.shape[0] == 0:
            converged = True
            break
        tips = np.vstack((tips, new))
    reachable = np.zeros(local.shape[0], dtype=bool)
    if tips.shape[0]:
        d, _ = cKDTree(tips).query(local, distance_upper_bound=cutter_radius * (1 + 1e-9))
        reachable = np.isfinite(d)
    tips.setflags(write=False)
    reachable.setflags(write=False)
    return ClearedReach(index, reachable, tips, tuple(rounds), converged)
