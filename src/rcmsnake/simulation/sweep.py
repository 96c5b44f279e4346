"""``rcmsnake sweep``: plan a sweep of a lesion through one or more holes, execute it
closed loop, prove what it removed.

One call of :func:`run_sweep`:

1. the reach of the lesion through every hole (:func:`rcmsnake.planning.reach.reach`);
2. the holes (:func:`plan_holes`): ``"auto"`` ranks every usable hole by its plan's lanes
   (what they sweep before they are executed; ties: less wrist turn), executes the best
   (and the next while an executed plan sweeps less than the next hole's lanes), takes
   the executed plan that sweeps most, then re-plans the others for what is left and
   adds the one that removes most, while a hole adds at least
   ``[lesion] min_hole_gain`` of the lesion; ``N`` keeps hole N;
3. every hole's plan (a *segment*) is executed by the scenario's run loop: its plant,
   sensing, faults and limits, the controller with the scenario's tasks plus a
   :class:`~rcmsnake.control.tasks.PostureTask` whose target the sweep's reference sets
   every tick. Each segment starts at its plan's first configuration (the tool is
   withdrawn and re-inserted between holes, outside the body, not simulated);
4. coverage: the share of the lesion swept by the cutter sphere on the plant's **true**
   tip on every tick with the cutter on (transits do not cut), recomputed from the
   trajectory with the same :func:`~rcmsnake.planning.sweep.swept_volume` as the plan's
   own share (:mod:`.sweep_report`).

:func:`run_sweep` is a job: it returns a :class:`SweepResult` and writes nothing. The face
(:mod:`rcmsnake.outputs.sweeps`) writes its files: ``path.csv`` (the planned tip
waypoints of every segment, world frame, mm), ``trajectory.csv`` (:class:`SweepCsv`: as
``simulate`` plus ``phase`` (cut / transit) and ``hole``; times run on across segments),
``metrics.json``, ``coverage.json``, ``lesion.npz`` (mask, affine in mm, world frame,
per-voxel ``removed_at_s`` and ``reachable``), the figures and the viewer.
"""

from __future__ import annotations

import csv
import weakref
from bisect import bisect_right
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..control.controller import Controller
from ..control.tasks import PostureTask
from ..errors import ScenarioError, UnreachableError
from ..planning.lesion import Lesion
from ..planning.sweep import (
    KIND_TRANSIT,
    LesionField,
    SweepEstimate,
    SweepPlan,
    estimate_sweep,
    plan_sweep,
    swept_volume,
)
from ..planning.sweep_collision import check_sweep_settings
from ..reporting import SILENT, Reporter
from ..scenario.schema import Scenario
from . import loop
from .loop import build_run, run_loop, run_metrics, standard_recorders, with_parts
from .plants import Plant
from .recorders import COLUMNS, FigureSamples, Recorder, TickRecord, csv_rows
from .sensing import Sensor
from .sweep_collision import BodyTicks, cause_grid, collision_coverage, collision_masks, left_causes
from .sweep_report import COVERAGE_KEYS, Segment, coverage_report, sweep_summary

__all__ = ["COVERAGE_KEYS", "SWEEP_COLUMNS", "Segment", "SweepCsv", "SweepLog", "SweepResult", "plan_holes",
           "run_sweep", "sweep_summary"]

SWEEP_COLUMNS = (*COLUMNS, "phase", "hole")
"""``trajectory.csv`` of a sweep: ``simulate``'s columns, the tick's phase (``cut`` or
``transit``: the cutter off) and the hole of its segment."""


RANK_TIE = 0.0005
"""Holes whose lanes sweep within this share of the lesion of each other tie: the lanes'
sweep is the executed plan's to the links and fillets (measured: within 0.04 % of the
lesion), so closer than this the estimate cannot tell them apart; the one that turns the
wrist less is executed first."""


@dataclass(frozen=True, eq=False)
class SweepResult:
    """What a sweep produced.

    Attributes:
        coverage: The content of ``coverage.json`` (:data:`COVERAGE_KEYS`).
        metrics: The content of ``metrics.json`` (the runs', as ``simulate``, plus the plans').
        plan: The first segment's plan; plans: every segment's, in execution order.
        segments: Every segment's run (:class:`~rcmsnake.simulation.sweep_report.Segment`).
        lesion: The lesion.
        removed_at: When each voxel was first cut by the true tip [s] (inf: never), grid shape;
            times run on across segments.
        planned_removed_at: The same for the planned paths.
        reachable: Voxels within the cutter radius of a reachable tip position through a
            hole used (grid shape); cuttable: the same within the over-cut tolerance.
        samples: Every segment's logged columns, as ``SimulationResult.samples`` (every
            tick, or an evenly thinned subset of at most 20000 rows on very long sweeps;
            ``t_s`` runs on across segments as in ``trajectory.csv``) plus ``hole`` (int
            array: the segment's hole) and ``cut`` (bool array: the cutter was on).
        tip_errors: Every tick's tip error [m]; times: every tick's time [s] (all segments).
        out_dir: Where the outputs went (None if not written).
        component: Every lesion voxel's part (grid shape, int16): ``k`` is
            ``coverage["components"][k - 1]``, 0 outside the lesion (None: a result from
            before parts were labelled).
        segment: The segment whose true tip cut each voxel first (grid shape, int8): ``k``
            is ``coverage["holes_used"][k - 1]``, 0 never cut (None: as ``component``).
        left_cause: With collisions on, why each lesion voxel not removed was left (grid
            shape, int8): ``k`` is the ``k``-th key of ``coverage["collision"]["left"]``
            (``out_of_workspace``, ``blocked_by_cup``, ``blocked_by_bone``, with ``body_in =
            "cleared"`` ``blocked_by_uncut_lesion``, then ``not_cut``), 0 removed or outside
            the lesion (None: no collisions).
    """

    coverage: dict[str, Any]
    metrics: dict[str, Any]
    plan: SweepPlan
    plans: tuple[SweepPlan, ...]
    segments: tuple[Segment, ...]
    lesion: Lesion
    removed_at: np.ndarray
    planned_removed_at: np.ndarray
    reachable: np.ndarray
    cuttable: np.ndarray
    samples: dict[str, Any]
    tip_errors: np.ndarray
    times: np.ndarray
    out_dir: Path | None = None
    component: np.ndarray | None = None
    segment: np.ndarray | None = None
    left_cause: np.ndarray | None = None


class _PhaseOf:
    """The phase of the plan at a time: True (cut) unless on a transit segment."""

    def __init__(self, plan: SweepPlan) -> None:
        self.times = plan.times.tolist()
        self.transit = (plan.kinds == KIND_TRANSIT).tolist()
        self._i = 0  # the segment of the last query: a run's times only grow

    def cutting(self, t: float) -> bool:
        times, i = self.times, self._i
        if not (times[i] <= t and (i + 1 == len(times) or t < times[i + 1])):
            i = self._i = min(max(bisect_right(times, t) - 1, 0), len(times) - 1)
        return not self.transit[i]

    def cutting_many(self, ts: np.ndarray) -> np.ndarray:
        """:meth:`cutting` at many times (bool array)."""
        times = np.asarray(self.times)
        i = np.clip(np.searchsorted(times, ts, side="right") - 1, 0, len(self.times) - 1)
        return ~np.asarray(self.transit, dtype=bool)[i]


class TipPath:
    """Recorder: the true tip of every tick, its error and its phase (for the swept volume)."""

    def __init__(self, start: np.ndarray, phase: _PhaseOf) -> None:
        self.tips: list[np.ndarray] = [np.asarray(start, dtype=float)]
        self.times: list[float] = [0.0]
        self.errors: list[float] = []
        self.cut: list[bool] = []
        self._phase = phase

    def record(self, rec: TickRecord) -> None:
        self.tips.append(rec.true_state.tip)
        self.times.append(rec.t)
        self.errors.append(rec.tip_error)
        # The tick's reference lay on a transit for part of the tick at most: the phase of
        # the interval's start decides (the cutter is switched at waypoints).
        self.cut.append(self._phase.cutting(rec.t - 0.5 * (rec.t - self.times[-2])))

    def record_block(self, block) -> None:
        t = block.t
        prev = np.concatenate(([self.times[-1]], t[:-1]))
        self.tips.extend(block.tip.copy())
        self.times.extend(t.tolist())
        self.errors.extend(block.tip_error.tolist())
        self.cut.extend(self._phase.cutting_many(t - 0.5 * (t - prev)).tolist())

    def close(self) -> None:
        pass


class SweepLog(FigureSamples):
    """The in-memory log of a whole sweep (:attr:`SweepResult.samples`): every segment's
    rows as :class:`SweepCsv` writes them (times run on), each with its hole and phase,
    thinned over the sweep's ticks as ``run_simulation``'s log is over a run's."""

    def __init__(self, limit: int) -> None:
        super().__init__(limit)
        self.k = 0  # ticks of the sweep so far (a segment's ``rec.k`` restarts at 0)
        self.holes: list[int] = []
        self.cuts: list[bool] = []
        self.offset, self.hole = 0.0, 0
        self.tips: TipPath | None = None  # set by segment(), before the segment's first tick

    def segment(self, offset: float, hole: int, tips: TipPath) -> SweepLog:
        self.offset, self.hole, self.tips = offset, hole, tips
        return self

    def record(self, rec: TickRecord) -> None:
        k, self.k = self.k, self.k + 1
        if k % self.stride:
            return
        cut = _segment_tips(self).cut[-1]
        row = rec.row
        self.rows.append((round(rec.t + self.offset, 9), *row[1:]) if self.offset else row)
        self.qs.append(rec.true_state.q)
        self.holes.append(self.hole)
        self.cuts.append(cut)
        if len(self.rows) >= self.limit:
            self.rows, self.qs = self.rows[::2], self.qs[::2]
            self.holes, self.cuts = self.holes[::2], self.cuts[::2]
            self.stride *= 2

    def record_block(self, block) -> None:
        n = block.n
        ks = self.k + np.arange(n)
        self.k += n
        cuts = _segment_tips(self).cut[-n:] if n else []
        self._keep(block, ks, self.offset, (self.holes, [self.hole] * n), (self.cuts, cuts))

    def arrays(self) -> dict[str, Any]:
        out = super().arrays()
        out["hole"] = np.array(self.holes, dtype=np.int16)
        out["cut"] = np.array(self.cuts, dtype=bool)
        return out


def _segment_tips(recorder: SweepLog | SweepCsv) -> TipPath:
    if recorder.tips is None:
        raise RuntimeError(f"{type(recorder).__name__}.segment() must be called before a segment's ticks")
    return recorder.tips


class SweepCsv:
    """``trajectory.csv`` of a sweep (:data:`SWEEP_COLUMNS`), all segments in one file.

    A *segment-aware* recorder: :func:`run_sweep` calls ``segment(offset, hole, tips)`` on
    every recorder that has it before each segment (``close`` ends a segment and only
    flushes; :meth:`finish` closes the file)."""

    def __init__(self, path: Path, block: int = 1024) -> None:
        self._fh = open(path, "w", newline="", encoding="utf-8")
        csv.writer(self._fh).writerow(SWEEP_COLUMNS)
        self._block = block
        self._rows: list[tuple] = []
        self._tail: list[str] = []
        self.offset, self.hole = 0.0, 0
        self.tips: TipPath | None = None  # set by segment(), before the segment's first tick

    def segment(self, offset: float, hole: int, tips: TipPath) -> SweepCsv:
        self.offset, self.hole, self.tips = offset, hole, tips
        return self

    def record(self, rec: TickRecord) -> None:
        row = rec.row
        self.add_row((round(rec.t + self.offset, 9), *row[1:]) if self.offset else row,
                     _segment_tips(self).cut[-1])

    def record_block(self, block) -> None:
        n = block.n
        cuts = _segment_tips(self).cut[-n:] if n else []
        self._flush()  # rows of record() first
        self._fh.write(block.csv(self.offset, [f",{'cut' if c else 'transit'},{self.hole}" for c in cuts]))

    def add_row(self, row: tuple, cut: bool) -> None:
        """One row of :data:`~rcmsnake.simulation.recorders.COLUMNS` and its phase."""
        self._rows.append(row)
        self._tail.append(f",{'cut' if cut else 'transit'},{self.hole}")
        if len(self._rows) >= self._block:
            self._flush()

    def _flush(self) -> None:
        if not self._rows:
            return
        lines = csv_rows(self._rows).splitlines()
        self._fh.write("".join(f"{line}{tail}\r\n" for line, tail in zip(lines, self._tail)))
        self._rows.clear()
        self._tail.clear()

    def close(self) -> None:
        """Per segment: flush (the file stays open for the next segment)."""
        self._flush()

    def finish(self) -> None:
        if not self._fh.closed:
            try:
                self._flush()
            finally:
                self._fh.close()


def select_hole(scenario: Scenario, lesion: Lesion, hole: int | str, field: LesionField | None = None, *,
                free_space: Lesion | None = None):
    """(hole index or "auto", the reach report): the hole exists and is usable (``field``:
    the lesion's signed distance field, if the caller has it; ``free_space``: a CT
    free-space mask for collision-aware reach).

    Raises:
        ScenarioError: no such hole, or the arm cannot use it.
        UnreachableError: nothing of the lesion is reachable through it.
    """
    from ..planning.reach import reach

    if hole != "auto":
        scenario.hole_table(hole)  # raises for a hole that does not exist
    report = reach(scenario, lesion, lesion_field=field, free_space=free_space)
    if hole == "auto":
        return "auto", report
    index = int(hole)
    h = report.holes[index]
    if not h.arm_reachable:
        raise ScenarioError(h.arm_message or f"the arm cannot use hole {index}")
    if not h.reachable.any():
        raise UnreachableError(
            f"{lesion.source}: no part of the lesion is within reach through hole {index} "
            f"(best-ranked hole: {report.ranking[0]})")
    return index, report


def plan_holes(scenario: Scenario, lesion: Lesion, field: LesionField, hole: int | str, report, *,
               speed: float | None = None, free_space: Lesion | None = None) -> list[SweepPlan]:
    """The plans of the holes to use, in order (see the module docstring).

    ``"auto"`` ranks the usable holes by their plans' lanes before executing them
    (:func:`~rcmsnake.planning.sweep.estimate_sweep`: what the lanes sweep; within
    :data:`RANK_TIE` of the lesion of the best, less wrist turn first) and executes the
    best; every other hole whose lanes would sweep more than the executed plans, by more
    than :data:`RANK_TIE` (lanes were left out), is executed too. Of the executed plans,
    the one that sweeps most goes first (ties: less wrist travel). Then the holes whose
    lanes would add most of what is left are re-planned for it in turn, and the first that
    adds at least ``min_hole_gain`` of the lesion is added, until none does.
    """
    if hole != "auto":
        return [plan_sweep(scenario, field, hole_index=int(hole), speed=speed, free_space=free_space)]
    gain_min = float(scenario.settings.lesion.min_hole_gain)
    mask = lesion.mask
    total = max(1, int(np.count_nonzero(mask)))
    slack = RANK_TIE * total
    estimates: dict[int, SweepEstimate] = {}
    errors = []
    for i in report.ranking:
        h = report.holes[i]
        if not h.arm_reachable or not h.reachable.any():
            continue
        try:
            estimates[i] = estimate_sweep(scenario, field, hole_index=i, speed=speed, free_space=free_space)
        except UnreachableError as err:
            errors.append(str(err))
    if not estimates:
        raise UnreachableError(f"{lesion.source}: " + "; ".join(errors))
    est = {i: e.cut & mask for i, e in estimates.items()}
    n_est = {i: int(np.count_nonzero(c)) for i, c in est.items()}
    best_n = max(n_est.values())
    # Ranked by the lanes' sweep; within RANK_TIE of the best, by less wrist turn.
    ranked = sorted(estimates, key=lambda i: (0, estimates[i].wrist_turn, -n_est[i]) if n_est[i] >= best_n - slack
                    else (1, -n_est[i], estimates[i].wrist_turn))

    def travel(p: SweepPlan) -> float:
        return float(np.abs(np.diff(p.q[:, 5])).sum())

    executed: dict[int, tuple[SweepPlan, np.ndarray]] = {}
    for i in ranked:
        done = [(int(np.count_nonzero(c)), -travel(p)) for p, c in executed.values()]
        if done and max(done)[0] >= n_est[i] - slack:
            continue  # its lanes would not sweep more than a plan already executed
        try:
            plan = estimates[i].plan()
        except UnreachableError as err:
            errors.append(str(err))
            continue
        executed[i] = (plan, _planned(field, plan) & mask)
    if not executed:
        raise UnreachableError(f"{lesion.source}: " + "; ".join(errors))
    first = max(executed, key=lambda i: (int(np.count_nonzero(executed[i][1])), -travel(executed[i][0])))
    order, covered = [executed[first][0]], executed[first][1].copy()
    left = [i for i in estimates if i != first]
    while left:
        # The estimate: each hole's lanes; the chosen one is re-planned for what is left.
        left.sort(key=lambda i: -int(np.count_nonzero(est[i] & ~covered)))
        added = False
        for i in list(left):
            if np.count_nonzero(est[i] & ~covered) < gain_min * total or gain_min * total == 0 and \
                    not np.count_nonzero(est[i] & ~covered):
                break
            left.remove(i)
            try:
                plan = plan_sweep(scenario, field, hole_index=i, speed=speed, todo=mask & ~covered,
                                  free_space=free_space)
            except UnreachableError:
                continue
            new = _planned(field, plan) & mask & ~covered
            if np.count_nonzero(new) >= max(gain_min * total, 1):
                order.append(plan)
                covered |= new
                added = True
                break
        if not added:
            break
    return order


_PLANNED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def planned_removed_at(field: LesionField, plan: SweepPlan) -> np.ndarray:
    """When the planned path first cuts each voxel [s from the plan's start] (cached per plan:
    the hole sequence and the coverage both need it)."""
    if plan not in _PLANNED:
        _PLANNED[plan] = swept_volume(field, plan.points, plan.times, plan.cutter_radius, plan.cutting)
    return _PLANNED[plan]


def _planned(field: LesionField, plan: SweepPlan) -> np.ndarray:
    return np.isfinite(planned_removed_at(field, plan))


def run_sweep(scenario: Scenario, lesion: Lesion, *, hole: int | str = "auto",
              speed: float | None = None, plant: Plant | Callable[..., Plant] | None = None,
              sensors: Sequence[Sensor] | None = None, recorders: Sequence[Recorder] = (),
              reporter: Reporter = SILENT, free_space: Lesion | None = None) -> SweepResult:
    """The sweep job: plan, execute and measure a sweep of ``lesion`` (see the module
    docstring); it writes nothing.

    The cutter radius, spacing, over-cut tolerance and ``min_hole_gain`` are the
    scenario's ``[lesion]`` keys (override them with ``scenario.with_overrides(lesion={...})``);
    ``speed`` [m/s] overrides ``path.speed_mm_s``. ``plant`` (a Plant, or a function of the
    built :class:`~rcmsnake.simulation.loop.Run` returning one: each segment starts at its
    plan's first configuration), ``sensors`` and ``recorders`` are as for
    ``run_simulation``, for every segment (a recorder's ``close`` ends a segment; one with
    a ``segment(offset, hole, tips)`` method is told each segment first); ``reporter``
    receives the phases (reach, planning, settling, simulating, coverage).
    ``free_space``: a CT free-space mask on the lesion's grid (needs ``[collision] enabled``).

    With ``[collision] enabled`` every segment's controller runs the free-space fixture of
    its plan's F; with ``body_in = "cleared"`` the sweep is the growing cavity of
    :mod:`.sweep_cavity` (waves through one hole, each planned and held in what the true
    tip has removed so far).

    Raises:
        ScenarioError, UnreachableError, InputError.
    """
    check_sweep_settings(scenario, free_space)  # [collision] a sweep cannot plan with: refused first
    reporter.phase("reach", f"of {lesion.voxel_count} voxels through {scenario.hole_count} hole(s)")
    field = LesionField.of(lesion)  # one value for reach and every plan
    which, report = select_hole(scenario, lesion, hole, field, free_space=free_space)
    reporter.phase("planning", "through " + ("the usable holes" if which == "auto" else f"hole {which}"))
    segments: list[Segment] = []
    log = SweepLog(loop._SAMPLE_LIMIT)
    body = BodyTicks() if scenario.settings.collision.enabled else None  # the bone check's ticks
    recorders = (*recorders, body) if body is not None else tuple(recorders)
    clock = [0.0]

    def execute(plan: SweepPlan) -> Segment:
        sc, run = _segment_run(scenario, plan, plant, sensors)
        tips = TipPath(run.plant.true_state().tip, _PhaseOf(plan))
        for rec in (log, *recorders):
            if hasattr(rec, "segment"):
                rec.segment(clock[0], plan.hole_index, tips)
            if hasattr(rec, "use_controller"):  # e.g. SweepBodyCsv: the segment's body model
                rec.use_controller(run.controller)
        reporter.phase("simulating", f"hole {plan.hole_index}: {run.ticks} ticks at "
                       f"{1.0 / run.controller.dt:g} Hz")
        stats, samples, standard = standard_recorders(run, reporter, tips, log, *recorders)
        # The sweep keeps its own log (SweepLog, all segments): the run's is not needed.
        run_loop(run, [r for r in standard if r is not samples])
        metrics = run_metrics(sc, run, stats)
        seg = Segment(plan, metrics, np.array(tips.tips), np.array(tips.times) + clock[0],
                      np.array(tips.errors), np.array(tips.cut, dtype=bool), run.ticks)
        segments.append(seg)
        clock[0] += run.ticks * run.controller.dt
        return seg

    c = scenario.settings.collision
    stop = None
    if c.enabled and c.body_in == "cleared":
        from .sweep_cavity import cavity_waves

        index = which if which != "auto" else _first_usable(report)
        plans, stop = cavity_waves(scenario, field, index, execute, speed=speed, free_space=free_space,
                                   reporter=reporter)
    else:
        plans = plan_holes(scenario, lesion, field, which, report, speed=speed, free_space=free_space)
        reporter.phase("settling", "onto each plan's start")
        for plan in plans:
            execute(plan)
    reporter.phase("coverage", "swept volume of the true tip")
    bone_masks = collision_masks(lesion, field, report, segments) if body is not None else None
    rep = coverage_report(scenario, lesion, field, report, segments,
                          free_cuttable=None if bone_masks is None else bone_masks["free"])
    left_cause = None
    if body is not None and bone_masks is not None:
        causes = left_causes(bone_masks, lesion.mask, rep.removed_at)
        bone = collision_coverage(scenario, lesion, field, report, segments, rep.removed_at, body, bone_masks,
                                  causes)
        if bone is not None:
            left_cause = cause_grid(causes)
            if stop is not None:
                bone["waves"] = {"count": len(plans), "stopped": stop}
            rep.coverage["collision"] = bone
    metrics = dict(segments[0].metrics)
    metrics["path_kind"] = "sweep"
    for key in ("ticks", "duration_s", "infeasible_ticks", "rcm_exceeded_ticks"):
        metrics[key] = sum(s.metrics[key] for s in segments)
    for key in ("rcm_dist_max_mm", "tip_error_max_mm", "joint_speed_max_fraction"):
        metrics[key] = max(s.metrics[key] for s in segments)
    metrics["path_length_mm"] = sum(s.plan.length for s in segments) * 1e3
    metrics["segments"] = [{k: v for k, v in s.metrics.items() if k != "scenario"} for s in segments]
    metrics["sweep"] = {"holes": [_plan_metrics(p) for p in plans], "reach": report.to_json(),
                        "skipped_lanes": sum(p.skipped_lanes for p in plans)}
    errors = np.concatenate([s.errors for s in segments])
    times = np.concatenate([s.times[1:] for s in segments])
    # The admissible grids served the coverage; the result stays small (it may be pickled).
    plans = [replace(p, admissible=None) for p in plans]
    # The true tip paths served it too: the log (samples) and tip_errors keep the rest; the
    # log's phases are the segments' (cut) when it is complete.
    empty = np.zeros((0, 3))
    segments = [replace(s, plan=p, tips=empty, times=s.times[[0, -1]], errors=np.zeros(0))
                for s, p in zip(segments, plans)]
    return SweepResult(rep.coverage, metrics, plans[0], tuple(plans), tuple(segments), lesion,
                       rep.removed_at, rep.planned_removed_at, rep.reachable, rep.cuttable,
                       log.arrays(), errors, times, component=rep.component,
                       segment=rep.segment, left_cause=left_cause)


def _first_usable(report) -> int:
    """The best-ranked hole the arm can use and that reaches some of the lesion."""
    for i in report.ranking:
        h = report.holes[i]
        if h.arm_reachable and h.reachable.any():
            return int(i)
    raise UnreachableError("no hole reaches any part of the lesion")


def _segment_run(scenario: Scenario, plan: SweepPlan, plant=None, sensors=None):
    """The scenario's run through the plan's hole, starting at the plan's first
    configuration; with the plan's bone model, its controller keeps the shaft and the body
    in the plan's F (the free-space fixture on the bone model's distance)."""
    from ..control.fixtures.freespace import FreeSpaceFixture
    from ..planning.sweep_collision import FIXTURE_SAFETY, bone_of

    sc = scenario.through_hole(plan.hole_index)
    setup = sc.build()
    base = setup.controller
    posture = PostureTask()
    controller = Controller(setup.robot, base.fixtures, dt=base.dt, weights=base.weights,
                            max_tip_step=base.task.max_step, solver=base.solver_name,
                            max_backtracks=base.max_backtracks, tasks=(*base.tasks, posture))
    bone = bone_of(plan)
    if bone is not None:  # the plan's F (a wave's: the cavity so far), handed by the documented call
        from ..control.controller import CABLE_GUARD

        fixture = FreeSpaceFixture(bone.distance, setup.robot, bone.body, shaft_radius=bone.shaft_radius,
                                   safety_margin=FIXTURE_SAFETY)
        controller.update(fixtures=[*(f for f in controller.fixtures if f.name != CABLE_GUARD), fixture])
    run = build_run(sc, reference=plan.reference(posture, base.dt),
                    setup=replace(setup, controller=controller, q0=plan.q[0].copy()))
    return sc, with_parts(run, plant=plant, sensors=sensors)


def _plan_metrics(plan: SweepPlan) -> dict[str, Any]:
    from ..planning.sweep import KIND_NAMES

    seg = np.linalg.norm(np.diff(plan.points, axis=0), axis=1)
    kinds = plan.kinds[:-1]
    return {
        "hole_index": plan.hole_index, "layers": plan.layers, "lanes": plan.lanes,
        "skipped_lanes": plan.skipped_lanes, "transits": len(plan.transits),
        "link_budget_hits": plan.link_budget_hits, "waypoints": int(plan.points.shape[0]),
        "speed_mm_s": plan.speed * 1e3, "wrist_range_deg": np.degrees([plan.q[:, 5].min(),
                                                                        plan.q[:, 5].max()]).tolist(),
        "path_length_by_kind_mm": {name: float(seg[kinds == k].sum() * 1e3)
                                   for k, name in enumerate(KIND_NAMES)},
    }
