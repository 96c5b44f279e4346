"""``rcmsnake sweep``: plan a sweep of a lesion, execute it closed loop, prove what it removed.

One call of :func:`run_sweep`:

1. the reach of the lesion through every hole (:func:`rcmsnake.planning.reach.reach`) picks
   the hole (``"auto"``: the best-ranked) and gives the per-voxel ``reachable`` mask;
2. :func:`~rcmsnake.planning.sweep.plan_sweep` plans the executable sweep;
3. the scenario's run loop executes it: the scenario's plant, sensing, faults and limits,
   the controller with the scenario's tasks plus a
   :class:`~rcmsnake.control.tasks.PostureTask` whose target the sweep's reference sets
   every tick. The robot starts at the plan's first configuration (the SDM is brought to
   the lesion with the cutter off; the approach is not part of the sweep);
4. coverage: the share of the lesion swept by the cutter sphere on the plant's **true**
   tip (every tick), recomputed from the trajectory with the same
   :func:`~rcmsnake.planning.sweep.swept_volume` as the plan's own share.

:func:`run_sweep` is a job: it returns a :class:`SweepResult` and writes nothing. The face
(:mod:`rcmsnake.outputs.sweeps`) writes its files: ``path.csv`` (the planned tip
waypoints, world frame, mm), ``trajectory.csv`` (as ``simulate``), ``metrics.json``,
``coverage.json``, ``lesion.npz`` (mask, affine in mm, world frame, per-voxel
``removed_at_s`` and ``reachable``), the figures ``sweep_coverage.png`` and
``sweep_tip_error.png`` and the viewer.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..control.controller import Controller
from ..control.tasks import PostureTask
from ..errors import ScenarioError, UnreachableError
from ..planning.lesion import Lesion
from ..planning.sweep import KIND_NAMES, LesionField, SweepPlan, plan_sweep, swept_volume
from ..reporting import SILENT, Reporter
from ..scenario.schema import Scenario
from .loop import build_run, run_loop, run_metrics, standard_recorders, with_parts
from .plants import Plant
from .recorders import Recorder, TickRecord
from .sensing import Sensor

__all__ = ["COVERAGE_KEYS", "SweepResult", "run_sweep", "sweep_summary"]

COVERAGE_KEYS = (
    "hole_index", "cutter_radius_mm", "spacing_mm", "overcut_tolerance_mm", "lesion_volume_ml",
    "reachable_fraction", "planned_fraction", "achieved_fraction", "overcut_ml",
    "missed_reachable_ml", "path_length_mm", "duration_s", "ticks", "tip_error_p50_mm",
    "tip_error_p95_mm", "tip_error_max_mm", "infeasible_ticks", "rcm_dist_max_mm",
)
_ML = 1e6  # m^3 -> mL


@dataclass(frozen=True, eq=False)
class SweepResult:
    """What a sweep produced.

    Attributes:
        coverage: The content of ``coverage.json`` (:data:`COVERAGE_KEYS`).
        metrics: The content of ``metrics.json`` (the run's, as ``simulate``, plus the plan's).
        plan: The executed plan.
        lesion: The lesion.
        removed_at: When each voxel was first cut by the true tip [s] (inf: never), grid shape.
        planned_removed_at: The same for the planned path.
        reachable: Voxels within the cutter radius of a reachable tip position (grid shape).
        samples: The run's logged columns (thinned), as ``SimulationResult.samples``.
        tip_errors: Every tick's tip error [m]; times: every tick's time [s].
        out_dir: Where the outputs went (None if not written).
    """

    coverage: dict[str, Any]
    metrics: dict[str, Any]
    plan: SweepPlan
    lesion: Lesion
    removed_at: np.ndarray
    planned_removed_at: np.ndarray
    reachable: np.ndarray
    samples: dict[str, Any]
    tip_errors: np.ndarray
    times: np.ndarray
    out_dir: Path | None = None


class TipPath:
    """Recorder: the true tip of every tick and its error (for the swept volume)."""

    def __init__(self, start: np.ndarray) -> None:
        self.tips: list[np.ndarray] = [np.asarray(start, dtype=float)]
        self.times: list[float] = [0.0]
        self.errors: list[float] = []

    def record(self, rec: TickRecord) -> None:
        self.tips.append(rec.true_state.tip)
        self.times.append(rec.t)
        self.errors.append(rec.tip_error)

    def close(self) -> None:
        pass


def select_hole(scenario: Scenario, lesion: Lesion, hole: int | str):
    """(hole index, the reach report) for ``hole``: an index or ``"auto"`` (the best-ranked).

    Raises:
        ScenarioError: no such hole, or the arm cannot use it.
        UnreachableError: nothing of the lesion is reachable through it.
    """
    from ..planning.reach import reach

    if hole != "auto":
        scenario.hole_table(hole)  # raises for a hole that does not exist
    report = reach(scenario, lesion)
    index = report.ranking[0] if hole == "auto" else int(hole)
    h = report.holes[index]
    if not h.arm_reachable:
        raise ScenarioError(h.arm_message or f"the arm cannot use hole {index}")
    if not h.reachable.any():
        raise UnreachableError(
            f"{lesion.source}: no part of the lesion is within reach through hole {index} "
            f"(best-ranked hole: {report.ranking[0]})")
    return index, report


def run_sweep(scenario: Scenario, lesion: Lesion, *, hole: int | str = "auto",
              speed: float | None = None, plant: Plant | Callable[..., Plant] | None = None,
              sensors: Sequence[Sensor] | None = None, recorders: Sequence[Recorder] = (),
              reporter: Reporter = SILENT) -> SweepResult:
    """The sweep job: plan, execute and measure a sweep of ``lesion`` (see the module
    docstring); it writes nothing.

    The cutter radius, spacing and over-cut tolerance are the scenario's ``[lesion]`` keys
    (override them with ``scenario.with_overrides(lesion={...})``); ``speed`` [m/s]
    overrides ``path.speed_mm_s``. ``plant`` (a Plant, or a function of the built
    :class:`~rcmsnake.simulation.loop.Run` returning one: the run starts at the plan's first
    configuration), ``sensors`` and ``recorders`` are as for ``run_simulation``;
    ``reporter`` receives the phases (reach, planning, settling, simulating, coverage).

    Raises:
        ScenarioError, UnreachableError, InputError.
    """
    reporter.phase("reach", f"of {lesion.voxel_count} voxels through {scenario.hole_count} hole(s)")
    index, report = select_hole(scenario, lesion, hole)
    field = LesionField(lesion.mask, lesion.affine)
    reporter.phase("planning", f"the sweep through hole {index}")
    plan = plan_sweep(scenario, field, hole_index=index, speed=speed)
    sc = scenario.through_hole(index)
    setup = sc.build()
    base = setup.controller
    posture = PostureTask()
    controller = Controller(setup.robot, base.fixtures, dt=base.dt, weights=base.weights,
                            max_tip_step=base.task.max_step, solver=base.solver_name,
                            max_backtracks=base.max_backtracks, tasks=(*base.tasks, posture))
    reference = plan.reference(posture)
    reporter.phase("settling", "onto the plan's start")
    run = build_run(sc, reference=reference, setup=replace(setup, controller=controller,
                                                           q0=plan.q[0].copy()))
    run = with_parts(run, plant=plant, sensors=sensors)

    reachable = np.zeros(lesion.shape, dtype=bool)
    idx = lesion.indices
    reachable[tuple(idx.T)] = report.holes[index].reachable

    def execute() -> SweepResult:
        tip_path = TipPath(run.plant.true_state().tip)
        reporter.phase("simulating", f"{run.ticks} ticks at {1.0 / run.controller.dt:g} Hz")
        stats, samples, standard = standard_recorders(run, reporter, tip_path, *recorders)
        run_loop(run, standard)
        reporter.phase("coverage", "swept volume of the true tip")
        metrics = run_metrics(sc, run, stats)
        metrics["path_kind"] = "sweep"
        tips, times = np.array(tip_path.tips), np.array(tip_path.times)
        errors = np.array(tip_path.errors)
        removed = swept_volume(field, tips, times, plan.cutter_radius)
        planned = swept_volume(field, plan.points, plan.times, plan.cutter_radius)
        coverage = _coverage(plan, lesion, field, removed, planned, reachable, errors, metrics, run.ticks)
        metrics["sweep"] = {
            "layers": plan.layers, "lanes": plan.lanes, "skipped_lanes": plan.skipped_lanes,
            "waypoints": int(plan.points.shape[0]), "speed_mm_s": plan.speed * 1e3,
            "path_length_by_kind_mm": _length_by_kind(plan),
            "reach": report.to_json(),
        }
        return SweepResult(coverage, metrics, plan, lesion, removed, planned, reachable,
                           samples.arrays(), errors, times[1:])

    return execute()


def _coverage(plan: SweepPlan, lesion: Lesion, field: LesionField, removed: np.ndarray,
              planned: np.ndarray, reachable: np.ndarray, errors: np.ndarray,
              metrics: dict[str, Any], ticks: int) -> dict[str, Any]:
    mask = lesion.mask
    count = max(1, int(np.count_nonzero(mask)))
    vox = lesion.voxel_volume
    cut, cut_plan = np.isfinite(removed), np.isfinite(planned)
    overcut = cut & ~mask & (field.sdf < -plan.overcut_tolerance)
    e = errors * 1e3 if errors.size else np.zeros(1)
    return {
        "hole_index": plan.hole_index,
        "cutter_radius_mm": plan.cutter_radius * 1e3,
        "spacing_mm": plan.spacing * 1e3,
        "overcut_tolerance_mm": plan.overcut_tolerance * 1e3,
        "lesion_volume_ml": lesion.volume * _ML,
        "reachable_fraction": float(np.count_nonzero(reachable & mask) / count),
        "planned_fraction": float(np.count_nonzero(cut_plan & mask) / count),
        "achieved_fraction": float(np.count_nonzero(cut & mask) / count),
        "overcut_ml": float(np.count_nonzero(overcut) * vox * _ML),
        "missed_reachable_ml": float(np.count_nonzero(reachable & mask & ~cut) * vox * _ML),
        "path_length_mm": plan.length * 1e3,
        "duration_s": float(metrics["duration_s"]),
        "ticks": int(ticks),
        "tip_error_p50_mm": float(np.percentile(e, 50)),
        "tip_error_p95_mm": float(np.percentile(e, 95)),
        "tip_error_max_mm": float(e.max()),
        "infeasible_ticks": int(metrics["infeasible_ticks"]),
        "rcm_dist_max_mm": float(metrics["rcm_dist_max_mm"]),
    }


def _length_by_kind(plan: SweepPlan) -> dict[str, float]:
    seg = np.linalg.norm(np.diff(plan.points, axis=0), axis=1)
    kinds = plan.kinds[1:]
    return {name: float(seg[kinds == k].sum() * 1e3) for k, name in enumerate(KIND_NAMES)}


def sweep_summary(result: SweepResult) -> str:
    """The printed summary: the coverage figures against the targets."""
    c = result.coverage
    ratio = c["achieved_fraction"] / c["reachable_fraction"] if c["reachable_fraction"] else math.nan
    lines = [
        f"sweep through hole {c['hole_index']}: lesion {c['lesion_volume_ml']:.2f} mL, cutter "
        f"{c['cutter_radius_mm']:g} mm, spacing {c['spacing_mm']:.2f} mm, path {c['path_length_mm']:.0f} mm, "
        f"{c['duration_s']:.1f} s ({c['ticks']} ticks)",
        f"  reachable {100 * c['reachable_fraction']:.1f} %   planned {100 * c['planned_fraction']:.1f} %   "
        f"achieved {100 * c['achieved_fraction']:.1f} %   (achieved / reachable {ratio:.3f}, target >= 0.97)",
        f"  over-cut {c['overcut_ml'] * 1e3:.1f} mm^3 "
        f"({100 * c['overcut_ml'] / c['lesion_volume_ml']:.2f} % of the lesion, target <= 1 %)   "
        f"missed reachable {c['missed_reachable_ml'] * 1e3:.0f} mm^3",
        f"  tip error p50 {c['tip_error_p50_mm']:.4f} / p95 {c['tip_error_p95_mm']:.4f} / max "
        f"{c['tip_error_max_mm']:.4f} mm (target p95 <= 0.2)   infeasible ticks {c['infeasible_ticks']}   "
        f"RCM distance max {c['rcm_dist_max_mm']:.3f} mm",
    ]
    # "infeasible ticks 0" alone hid a run whose plant left the RCM tolerance (e.g. a MuJoCo
    # arm too weak to follow): the controller was in recovery, not infeasible.
    eps = result.metrics.get("rcm_radius_mm", math.inf)
    recovery = result.metrics.get("status_counts", {}).get("recovery", 0)
    if c["rcm_dist_max_mm"] > eps or recovery:
        lines.append(f"  WARNING: the true shaft axis came {c['rcm_dist_max_mm']:.3f} mm from the RCM point "
                     f"(epsilon {eps:g} mm); {recovery} ticks in recovery")
    return "\n".join(lines)
