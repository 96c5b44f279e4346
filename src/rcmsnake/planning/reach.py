"""How much of a lesion the SDM can reach through each screw hole of the cup.

This module's one job is a lesion's reach: which of its voxels each hole reaches
(:func:`reach`, :class:`HoleReach`, :class:`ReachReport`), from the set of tip positions
the SDM can take through one RCM under the scenario's limits
(:class:`~rcmsnake.planning.tip_workspace.TipWorkspace`, whose names stay importable
from here).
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
from .tip_workspace import ReachLimits, TipWorkspace, straight_cable
from .workspace import out_of_reach_hint

if TYPE_CHECKING:  # pragma: no cover
    from ..scenario.schema import Scenario
    from .collision_reach import CollisionReach
    from .sweep_field import LesionField

__all__ = ["HoleReach", "ReachLimits", "ReachReport", "TipWorkspace", "controller_limits", "reach",
           "reach_summary", "straight_cable"]

_ML = 1e6  # [mL per m^3]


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
            outside the lesion and the controller keeps its safety margins to the limits:
            within the cutter radius of a tip position at least ``radius - tolerance``
            inside the lesion that the tip reaches with the shaft cone and the insertion
            window narrowed by the controller's own margins (:func:`controller_limits`; a
            subset of ``reachable``, which is the exact tip set's).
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


def controller_limits(scenario: Scenario) -> ReachLimits:
    """The scenario's reach limits narrowed by the safety margins its controller keeps: the
    shaft-cone fixture's linearised row stays ``safety_margin`` (0.1 deg) inside the cone and
    the insertion fixture's rows 0.1 mm inside the window, so the true tip never settles in
    the band between (only a step's linearisation error, microns, enters it); the cable box
    is exact. The cuttable set is measured on these limits: what this controller can cut."""
    from ..control.fixtures.cone import ShaftConeFixture
    from ..control.fixtures.insertion import InsertionLimits

    lim = ReachLimits.from_scenario(scenario)
    cone = ins = 0.0
    for f in scenario.fixtures(scenario.robot(), scenario.hole()):
        if isinstance(f, ShaftConeFixture):
            cone = max(cone, float(f.safety_margin))
        elif isinstance(f, InsertionLimits):
            ins = max(ins, float(f.safety_margin))
    return ReachLimits(lim.min_depth + ins, lim.max_depth - ins, max(lim.cone - cone, 0.0),
                       lim.cable_lo, lim.cable_hi)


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
          free_space: Lesion | None = None, lesion_field: LesionField | None = None) -> ReachReport:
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
        lesion_field: The lesion's signed distance field (``LesionField.of(lesion)``), if the
            caller has it (a sweep computes it once for reach and its plans).

    Raises:
        UnreachableError: no hole the arm can use reaches any voxel of the lesion.
    """
    from ..scenario.schema import initial_configuration

    if not isinstance(lesion, Lesion):
        raise InputError(f"lesion must be a Lesion, got {type(lesion).__name__}")
    if cutter_radius is None:
        cutter_radius = scenario.settings.lesion.cutter_radius
    cutter_radius = finite_scalar(cutter_radius, "cutter radius", lo=0.0, lo_open=True, hi=0.02, unit="m")
    holes = scenario.holes()
    reporter.phase("reach", f"of {lesion.voxel_count} voxels through {len(holes)} hole(s)")
    ws = workspace or TipWorkspace.from_scenario(scenario)
    rigid = rigid_workspace or TipWorkspace.from_scenario(scenario, rigid=True)
    # The cuttable set's tip set: the controller's margins to the cone and the insertion.
    ws_cut = TipWorkspace(scenario.sdm(), controller_limits(scenario))
    points = lesion.points()
    tolerance = scenario.settings.lesion.overcut_tolerance
    from .sweep_field import LesionField, cuttable_voxels

    if lesion_field is None:
        lesion_field = LesionField.of(lesion)
    elif not lesion_field.fits(lesion):
        raise InputError("the signed distance field given to reach is not the lesion's (another grid or mask)")
    inside = tuple(lesion.indices.T)
    robot = scenario.robot()
    st = scenario.settings
    seed = np.array(st.robot.seed_joints)
    depth0 = st.insertion.initial_depth
    cable0 = st.fixtures.cable_min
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
        cuttable = ws_cut.within(local, cutter_radius) & cuttable_voxels(
            lesion_field, _reaches_through(ws_cut, hole), cutter_radius,
            min(tolerance, 0.999 * cutter_radius))[inside]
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

    on = scenario.settings.collision.enabled if collision is None else bool(collision)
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
