"""The growing-cavity sweep (``[collision] body_in = "cleared"``): the body follows the cutter.

This module's one job is the order of a sweep in which the shaft and the SDM's body may be
only where the cutter has already been: in ``F_k = cavity inside the cup ∪ bore ∪ channel ∪
free-space mask ∪ what the true tip has removed so far``. The sweep runs in **waves**
through one hole, cut outward from the channel's end:

1. wave ``k`` is planned (:func:`~rcmsnake.planning.sweep.plan_sweep`, its bone model made
   with the :class:`~rcmsnake.planning.freespace.Cavity` cut so far) for the lesion not yet
   removed: every waypoint's configuration keeps the shaft and the body in ``F_k``;
2. it is executed closed loop, its controller holding the free-space fixture of ``F_k``
   (a fixture is an immutable value: each wave's controller is handed the wave's fixture
   by ``Controller.update``, the grown F a new value), so the guarantee is the controller's: on every
   ok / scaled tick the body's samples keep clearance >= 0 in ``F_k``;
3. the cavity grows by the cutter balls about the **true** tip of every cutting tick of
   the wave (thinned to one every ``THIN`` of path: dropping a ball only shrinks the
   cavity, so ``F_{k+1}`` stays inside what was removed), and the next wave is planned.

``F_k`` lies inside the cavity of every tick of wave ``k`` (its cells are those whose
whole cube lies inside a cutter ball of an earlier tick), so the body of every executed
tick is inside what the cutter had removed before it. The waves stop when a wave cannot be
planned (nothing left that a configuration in ``F_k`` reaches: its reason is kept), when a
wave removes nothing new, or after ``MAX_WAVES``. Between waves the tool goes from one
wave's last configuration to the next wave's first without cutting; like the change of
hole between segments, that move is not simulated.

What the cavity cannot reach this way is reported by cause in ``coverage.json``
(``collision.left.blocked_by_uncut_lesion``: collision-free cuttable with the body
through uncut lesion, not by the growing cavity).

Whether the cavity grows at all is the geometry's: the tube's end is a disk of the tube's
radius about the tip, the cutter a ball about it, so a tube wider than the cutter never
fits in what the cutter has cut beyond the channel (the published 6 mm tube with a 4 mm
burr: the waves stop after the first, which cuts what the tip reaches with the body in
the channel).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..errors import UnreachableError
from ..planning.freespace import Cavity
from ..planning.sweep import SweepPlan, plan_sweep, swept_volume
from ..reporting import SILENT, Reporter

__all__ = ["MAX_WAVES", "THIN", "cavity_waves", "thin_path"]

MAX_WAVES = 12
"""At most this many waves (each is planned and executed in full)."""
THIN = 1e-4
"""[m] The cavity keeps one cut tip position every this much of the tip's path."""


def thin_path(tips: np.ndarray, step: float = THIN) -> np.ndarray:
    """Tip positions (N, 3) thinned to one every ``step`` [m] of path (the first kept)."""
    tips = np.asarray(tips, dtype=float).reshape(-1, 3)
    if tips.shape[0] <= 2:
        return tips
    along = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(tips, axis=0), axis=1))))
    keep = np.ones(tips.shape[0], dtype=bool)
    keep[1:] = np.diff(np.floor(along / step)) > 0
    return tips[keep]


def cavity_waves(scenario: Any, field: Any, hole_index: int, execute: Callable[[SweepPlan], Any], *,
                 speed: float | None = None, free_space: Any = None,
                 reporter: Reporter = SILENT) -> tuple[list[SweepPlan], str]:
    """Plan and execute (``execute(plan) -> Segment``) the waves through ``hole_index``
    (see the module doc): the plans executed, in order, and why the waves stopped.

    Raises:
        UnreachableError: not even the first wave can be planned (nothing of the lesion is
            reachable with the body in the bore, the channel and the mask).
    """
    radius = float(scenario.settings.lesion.cutter_radius)
    mask = np.asarray(field.mask, dtype=bool)
    cavity = Cavity(np.zeros((0, 3)), radius)
    removed = np.zeros(mask.shape, dtype=bool)
    plans: list[SweepPlan] = []
    stop = ""
    for wave in range(MAX_WAVES):
        todo = mask & ~removed
        if not todo.any():
            stop = "nothing left"
            break
        reporter.phase("planning", f"wave {wave + 1} of the growing cavity through hole {hole_index}")
        try:
            plan = plan_sweep(scenario, field, hole_index=hole_index, speed=speed, todo=todo,
                              free_space=free_space, cavity=cavity)
        except UnreachableError as err:
            if not plans:
                raise UnreachableError(f"{err} (body_in = \"cleared\": the shaft and the body only in the "
                                       "bore, the channel and what the cutter has removed)") from None
            stop = str(err)
            break
        plans.append(plan)
        seg = execute(plan)
        cut = np.asarray(seg.cut, dtype=bool)
        tips = np.asarray(seg.tips)[1:][cut]
        done = swept_volume(field, seg.tips, seg.times, radius, cut)
        gained = np.isfinite(done) & mask & ~removed
        removed |= np.isfinite(done) & mask
        cavity = cavity.grown(thin_path(tips))
        if not gained.any():
            stop = "a wave removed nothing new"
            break
    else:
        stop = f"the wave limit ({MAX_WAVES})"
    return plans, stop
