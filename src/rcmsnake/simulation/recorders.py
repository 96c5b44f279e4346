"""Recorders: each sees one immutable :class:`TickRecord` per tick and owns its output.

- :class:`TrajectoryCsv` writes ``trajectory.csv`` in blocks (the face passes it into a job
  to stream a long run's log; a job never opens a file itself);
- :class:`RunStatistics` keeps the running statistics behind ``metrics.json``;
- :class:`FigureSamples` keeps a bounded, evenly thinned copy of the log for the figures;
- :class:`Progress` reports the run's progress to a reporter (the face draws the bar).

A recorder is any object with ``record(rec)`` and ``close()``; the loop calls ``close()``
once at the end of a run, also when it fails. A recorder that also has
``record_block(block)`` takes a :class:`TickBlock` -- many ticks as arrays, what the
compiled tick loop (:mod:`.tickloop`) hands over -- with the same effect as
``record`` on each of its ticks; a run whose recorders all have it may take that loop.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..control.compiled import csv_block, csv_matrix, geometry
from ..control.controller import StepResult, StepStatus
from ..control.fixtures import ShaftConeFixture
from ..kinematics.robot import RobotState
from ..reporting import Reporter
from .metrics import RunningStats, TimeHistogram

__all__ = ["COLUMNS", "FigureSamples", "Progress", "Recorder", "RunStatistics", "TickBlock", "TickRecord",
           "TrajectoryCsv"]

COLUMNS = (
    "t_s", "q1_rad", "q2_rad", "q3_rad", "q4_rad", "q5_rad", "q6_rad", "cable_mm",
    "tip_x_mm", "tip_y_mm", "tip_z_mm", "target_x_mm", "target_y_mm", "target_z_mm",
    "tip_error_mm", "rcm_dist_mm", "status",
)
FAULT_EVENTS = ("solver_fault", "sensor_jump", "sensor_rejected", "cable_stuck")


class _once:
    """``functools.cached_property`` without its lock (Python 3.11 takes one on every first
    access, a cost per tick here): the value is stored in the instance on first access."""

    def __init__(self, fn) -> None:
        self.fn = fn
        self.name = fn.__name__
        self.__doc__ = fn.__doc__

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        value = obj.__dict__[self.name] = self.fn(obj)
        return value


@dataclass(frozen=True, eq=False, init=False)
class TickRecord:
    """What happened on one control tick (world frame, SI units).

    Attributes:
        k: Tick index (0-based); the tick ends at ``t = (k + 1) * dt``.
        t: Time at the end of the tick [s].
        target: Tip reference at ``t`` [m].
        step: The controller's step.
        encoders: The plant's encoder readings after the tick (7,).
        true_state: The plant's true state after the tick.
        tip_error: Distance of the true tip from the target [m].
        rcm_distance: Exact distance of the true shaft axis from the RCM point [m].
        tags: Events of the tick (faults, sensor decisions), in the order they happened.
    """

    k: int
    t: float
    target: np.ndarray
    step: StepResult
    encoders: np.ndarray
    true_state: RobotState
    tip_error: float
    rcm_distance: float
    tags: tuple[str, ...]

    def __init__(self, k: int, t: float, target: np.ndarray, step: StepResult, encoders: np.ndarray,
                 true_state: RobotState, tip_error: float, rcm_distance: float,
                 tags: tuple[str, ...]) -> None:
        # Once per tick: the fields go straight into the instance (a frozen dataclass's own
        # __init__ pays a guarded setattr per field).
        d = self.__dict__
        d["k"], d["t"], d["target"], d["step"], d["encoders"] = k, t, target, step, encoders
        d["true_state"], d["tip_error"], d["rcm_distance"], d["tags"] = (true_state, tip_error,
                                                                         rcm_distance, tags)

    @_once
    def status(self) -> str:
        """The log's status: the step's status, then the tags (``ok+sensor_rejected``)."""
        status = self.step.status.value
        return "+".join((status, *self.tags)) if self.tags else status

    @_once
    def row(self) -> tuple:
        """The log row in :data:`COLUMNS` order and units (mm for lengths, rad for joints)."""
        q0, q1, q2, q3, q4, q5, cable = self.true_state.q.tolist()
        x, y, z = self.true_state.tip.tolist()
        tx, ty, tz = self.target.tolist()
        return (round(self.t, 9), q0, q1, q2, q3, q4, q5, cable * 1e3, x * 1e3, y * 1e3, z * 1e3,
                tx * 1e3, ty * 1e3, tz * 1e3, self.tip_error * 1e3, self.rcm_distance * 1e3,
                self.status)


@dataclass(frozen=True, eq=False)
class TickBlock:
    """Consecutive ticks ``k0 .. k0 + n - 1`` of a run as arrays (world frame, SI units):
    what the compiled tick loop hands its recorders instead of one :class:`TickRecord` a
    tick. Row ``i`` holds what tick ``k0 + i``'s record holds; no tick of a block has tags
    (the compiled loop runs without sensors and faults).

    Attributes:
        k0: The first tick's index.
        t: Times at the end of the ticks (n,) [s].
        tip: The true tips (n, 3) [m]; target: the targets (n, 3) [m].
        tip_error, rcm_distance: As :class:`TickRecord`'s (n,) [m].
        depth, angle: The true state's insertion depth past ``point`` [m] and its shaft's
            angle to ``axis`` [rad] (NaN: ``axis`` None), as ``geometry`` gives them.
        point, axis: What ``depth`` and ``angle`` were measured against.
        step_time: The steps' times (n,) [s].
        q: The true configurations (n, 7); encoders: the encoders after each tick (n, 7).
        codes: Each tick's step status (n,), an index into ``statuses``.
        statuses: The step statuses the codes index (:class:`StepStatus` members).
    """

    k0: int
    t: np.ndarray
    tip: np.ndarray
    target: np.ndarray
    tip_error: np.ndarray
    rcm_distance: np.ndarray
    depth: np.ndarray
    angle: np.ndarray
    point: np.ndarray
    axis: np.ndarray | None
    step_time: np.ndarray
    q: np.ndarray
    encoders: np.ndarray
    codes: np.ndarray
    statuses: tuple[StepStatus, ...]

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    def status_names(self, sel: np.ndarray | None = None) -> list[str]:
        """The log's status of each tick (or of ticks ``sel``): the step's status's value."""
        names = [s.value for s in self.statuses]
        codes = self.codes if sel is None else self.codes[sel]
        return [names[c] for c in codes.tolist()]

    def _columns(self, sel: np.ndarray | None, offset: float) -> tuple[list[float], np.ndarray]:
        """The log's times (rounded, ``offset`` [s] added first) and its other numbers (k, 15)."""
        q, tip, target = self.q, self.tip, self.target
        err, rcm, t = self.tip_error, self.rcm_distance, self.t
        if sel is not None:
            q, tip, target, err, rcm, t = q[sel], tip[sel], target[sel], err[sel], rcm[sel], t[sel]
        body = np.column_stack((q[:, :6], q[:, 6:] * 1e3, tip * 1e3, target * 1e3, err[:, None] * 1e3,
                                rcm[:, None] * 1e3))
        ts = t.tolist()
        times = [round(x + offset, 9) for x in ts] if offset else [round(x, 9) for x in ts]
        return times, body

    def rows(self, sel: np.ndarray | None = None, offset: float = 0.0) -> list[tuple]:
        """Log rows in :data:`COLUMNS` order (``TickRecord.row``'s values: the same
        products), of every tick or of ticks ``sel``; ``offset`` [s] added to the times
        before they are rounded (a sweep's later segments)."""
        times, body = self._columns(sel, offset)
        return list(zip(times, *body.T.tolist(), self.status_names(sel)))  # the tuples built in C

    def csv(self, offset: float = 0.0, tails: list[str] | None = None) -> str:
        """Every tick's log row as ``csv_rows`` writes :meth:`rows` (then ``tails[i]``
        before each line's end): formatted in one compiled call where it can be."""
        times, body = self._columns(None, offset)
        text = csv_matrix(times, body, self.status_names(), tails)
        if text is not None:
            return text
        lines = csv_rows(self.rows(None, offset))
        if tails is None:
            return lines
        return "".join(f"{line}{tail}\r\n" for line, tail in zip(lines.splitlines(), tails))


@runtime_checkable
class Recorder(Protocol):
    def record(self, rec: TickRecord) -> None: ...
    def close(self) -> None: ...


def csv_rows(rows: list[tuple]) -> str:
    """Log rows as CSV lines, each ending in ``\\r\\n``, numbers in ``%.9g``: a block at a
    time by the compiled kernel where it can, else by the csv module (the same text; the
    kernel declines rows whose status the csv module must quote)."""
    text = csv_block(rows)
    if text is None:  # e.g. a status the csv module must quote
        out = io.StringIO(newline="")
        csv.writer(out).writerows([[f"{v:.9g}" if isinstance(v, float) else v for v in row] for row in rows])
        text = out.getvalue()
    return text


class TrajectoryCsv:
    """``trajectory.csv``: one row per tick (:data:`COLUMNS`), written every ``block`` rows
    (numbers in ``%.9g``, formatted a block at a time by the compiled kernel where it can)."""

    def __init__(self, path: Path, block: int = 1024) -> None:
        self._fh = open(path, "w", newline="", encoding="utf-8")
        csv.writer(self._fh).writerow(COLUMNS)
        self._block = block
        self._rows: list[tuple] = []

    def record(self, rec: TickRecord) -> None:
        self.add_row(rec.row)

    def record_block(self, block: TickBlock) -> None:
        self._flush()  # rows of record() first
        self._fh.write(block.csv())

    def add_row(self, row: tuple) -> None:
        """One log row in :data:`COLUMNS` order (as ``TickRecord.row``)."""
        self._rows.append(row)
        if len(self._rows) >= self._block:
            self._flush()

    def _flush(self) -> None:
        if not self._rows:
            return
        self._fh.write(csv_rows(self._rows))
        self._rows.clear()

    def close(self) -> None:
        if self._fh.closed:
            return
        try:
            self._flush()
        finally:
            self._fh.close()


class RunStatistics:
    """The running statistics of a run (constant memory), the figures of ``metrics.json``.

    Each tick's values are buffered and folded into the statistics a block of ticks at a
    time (numpy; :meth:`metrics` and :meth:`close` fold the rest): the statistics'
    attributes are current after them.

    Args:
        rcm: The RCM point [m] (for the insertion depth).
        cone: The controller's cone fixture (its exact shaft angle), or None.
        speed_step: Per-tick speed limits (7,) (speed x dt) the joint speed fraction is taken of.
        encoders: The encoder readings before the first tick.
        radius: The RCM tolerance epsilon [m]: ticks whose true shaft axis lies farther from
            the RCM point are counted (``rcm_exceeded_ticks``; a plant that strays beyond the
            controller's reach, e.g. a too slow servo).
    """

    _BLOCK = 4096  # ticks buffered before their statistics are folded in at once (numpy)

    def __init__(self, rcm: np.ndarray, cone: ShaftConeFixture | None, speed_step: np.ndarray,
                 encoders: np.ndarray, *, radius: float = math.inf) -> None:
        self.rcm = rcm
        self.radius = radius
        self.rcm_exceeded = 0
        self.cone = cone
        self.speed_step = np.asarray(speed_step, dtype=float)
        self._q_prev = encoders.copy()
        self.tip_error, self.rcm_distance, self.cable = RunningStats(), RunningStats(), RunningStats()
        self.depth, self.shaft_angle, self.speed_fraction = RunningStats(), RunningStats(), RunningStats()
        self.step_time = TimeHistogram()
        self.status_counts: dict[str, int] = {}
        self.events = dict.fromkeys(FAULT_EVENTS, 0)
        self.infeasible = 0
        self.ticks = 0
        # Per tick: t, tip error, RCM distance, true cable, depth, shaft angle, step time; the
        # encoders.
        self._rows: list[tuple[float, ...]] = []
        self._encoders: list[np.ndarray] = []
        self._exact_cone = cone is not None and type(cone) is ShaftConeFixture

    def record(self, rec: TickRecord) -> None:
        status = rec.step.status
        self.ticks += 1
        counts = self.status_counts
        counts[status] = counts.get(status, 0) + 1  # keyed by the member until metrics()
        if status is StepStatus.INFEASIBLE or status is StepStatus.SOLVER_FAILED:
            self.infeasible += 1
        for tag in rec.tags:
            self.events[tag] = self.events.get(tag, 0) + 1
        true_state = rec.true_state
        cone = self.cone
        exact_cone = self._exact_cone
        _, _, depth, angle = geometry(true_state, rec.target, self.rcm,
                                      cone.hole_axis if cone is not None and exact_cone else None)
        if cone is not None and not exact_cone:
            angle = cone.angle(true_state)
        self._rows.append((rec.t, rec.tip_error, rec.rcm_distance, float(true_state.q[6]), depth, angle,
                           rec.step.step_time))
        self._encoders.append(rec.encoders)
        if len(self._rows) >= self._BLOCK:
            self._fold()

    def accepts_block(self, point: np.ndarray, axis: np.ndarray | None) -> bool:
        """Whether blocks measured against ``point`` and ``axis`` give this recorder's
        depth and angle (its RCM point; its cone's exact axis, or no cone)."""
        if not np.array_equal(self.rcm, point):
            return False
        if self.cone is None:
            return True
        return self._exact_cone and axis is not None and np.array_equal(self.cone.hole_axis, axis)

    def record_block(self, block: TickBlock) -> None:
        """Many ticks at once (as :meth:`record` on each)."""
        if not self.accepts_block(block.point, block.axis):
            raise ValueError("RunStatistics: a block measured against another RCM point or hole axis")
        self._fold()
        n = block.n
        if n == 0:
            return
        self.ticks += n
        counts = self.status_counts
        codes, first, count = np.unique(block.codes, return_index=True, return_counts=True)
        for j in np.argsort(first, kind="stable").tolist():  # in order of appearance, as record()
            status = block.statuses[int(codes[j])]
            counts[status] = counts.get(status, 0) + int(count[j])
            if status is StepStatus.INFEASIBLE or status is StepStatus.SOLVER_FAILED:
                self.infeasible += int(count[j])
        self._fold_arrays(block.t, block.tip_error, block.rcm_distance, block.q[:, 6], block.depth,
                          block.angle, block.step_time, block.encoders)

    def _fold(self) -> None:
        """The buffered ticks into the running statistics, a block at a time."""
        if not self._rows:
            return
        t, err, rcm, cable, depth, angle, step_time = np.array(self._rows, dtype=float).T
        q = np.array(self._encoders, dtype=float)
        self._rows, self._encoders = [], []
        self._fold_arrays(t, err, rcm, cable, depth, angle, step_time, q)

    def _fold_arrays(self, t: np.ndarray, err: np.ndarray, rcm: np.ndarray, cable: np.ndarray,
                     depth: np.ndarray, angle: np.ndarray, step_time: np.ndarray, q: np.ndarray) -> None:
        self.tip_error.add_many(err, t)
        self.rcm_distance.add_many(rcm, t)
        self.rcm_exceeded += int(np.count_nonzero(rcm > self.radius))
        self.cable.add_many(cable)
        self.depth.add_many(depth)
        if self.cone is not None:
            self.shaft_angle.add_many(angle)
        # max |dq_i| / limit_i per tick, as np.max(np.abs(...) / ...) gives it
        prev = np.vstack((self._q_prev[None, :], q[:-1]))
        self.speed_fraction.add_many(np.max(np.abs(q - prev) / self.speed_step, axis=1))
        self._q_prev = q[-1].copy()
        self.step_time.add_many(step_time)

    def close(self) -> None:
        self._fold()

    def metrics(self) -> dict[str, Any]:
        """The tracking and safety figures [mm, deg] (the run's other metrics come from its set-up)."""
        self._fold()
        return {
            "tip_error_mean_mm": self.tip_error.mean * 1e3,
            "tip_error_std_mm": self.tip_error.std * 1e3,
            "tip_error_max_mm": self.tip_error.max * 1e3,
            "tip_error_max_at_s": self.tip_error.max_at,
            "rcm_dist_max_mm": self.rcm_distance.max * 1e3,
            "rcm_dist_mean_mm": self.rcm_distance.mean * 1e3,
            "rcm_exceeded_ticks": self.rcm_exceeded,
            "cable_min_mm": self.cable.min * 1e3,
            "cable_max_mm": self.cable.max * 1e3,
            "insertion_min_mm": self.depth.min * 1e3,
            "insertion_max_mm": self.depth.max * 1e3,
            "shaft_angle_max_deg": math.degrees(self.shaft_angle.max) if self.shaft_angle.n else None,
            "joint_speed_max_fraction": self.speed_fraction.max,
            "infeasible_ticks": self.infeasible,
            "status_counts": {getattr(k, "value", k): n for k, n in self.status_counts.items()},
            "fault_events": self.events,
            "step_time_median_us": self.step_time.quantile(0.5) * 1e6,
            "step_time_p95_us": self.step_time.quantile(0.95) * 1e6,
        }


class FigureSamples:
    """Keeps every ``stride``-th row, doubling the stride when full: bounded memory."""

    def __init__(self, limit: int = 20000) -> None:
        self.limit = limit
        self.stride = 1
        self.rows: list[tuple] = []
        self.qs: list[np.ndarray] = []

    def record(self, rec: TickRecord) -> None:
        if rec.k % self.stride:
            return
        self.rows.append(rec.row)
        self.qs.append(rec.true_state.q)
        if len(self.rows) >= self.limit:
            self.rows = self.rows[::2]
            self.qs = self.qs[::2]
            self.stride *= 2

    def record_block(self, block: TickBlock) -> None:
        ks = block.k0 + np.arange(block.n)
        self._keep(block, ks, 0.0)

    def _keep(self, block: TickBlock, ks: np.ndarray, offset: float, *extra: tuple[list, list]) -> None:
        """The block's ticks whose index in ``ks`` is a multiple of the stride, thinned as
        :meth:`record` thins them (``extra``: more (kept list, the block's values) pairs)."""
        sel = np.flatnonzero(ks % self.stride == 0)
        while sel.size:
            room = self.limit - len(self.rows)  # record() thins when the rows reach the limit
            take = sel[:room]
            self.rows.extend(block.rows(take, offset))
            self.qs.extend(block.q[take].copy())
            for kept, values in extra:
                kept.extend(values[i] for i in take.tolist())
            if len(self.rows) < self.limit:
                break
            self.rows = self.rows[::2]
            self.qs = self.qs[::2]
            for kept, _ in extra:
                kept[:] = kept[::2]
            self.stride *= 2
            rest = sel[room:]
            sel = rest[ks[rest] % self.stride == 0]

    def close(self) -> None:
        pass

    def arrays(self) -> dict[str, Any]:
        """The kept rows by column: numeric columns as arrays, ``status`` as a list; ``q`` (K, 7)."""
        out: dict[str, Any] = {}
        cols = list(zip(*self.rows)) if self.rows else [()] * len(COLUMNS)
        for name, col in zip(COLUMNS, cols):
            out[name] = list(col) if name == "status" else np.array(col, dtype=float)
        out["q"] = np.array(self.qs) if self.qs else np.zeros((0, 7))
        return out


class Progress:
    """Forwards the run's progress to a :class:`~rcmsnake.reporting.Reporter`, once per
    whole percent (``progress(done, total, "ticks")``); the face draws it."""

    def __init__(self, total: int, reporter: Reporter) -> None:
        self.total = total
        self.reporter = reporter
        self.last = -1

    def record(self, rec: TickRecord) -> None:
        done = rec.k + 1
        pct = 100 * done // self.total
        if pct != self.last:
            self.last = pct
            self.reporter.progress(done, self.total, "ticks")

    def record_block(self, block: TickBlock) -> None:
        done = block.k0 + 1 + np.arange(block.n)
        pct = 100 * done // self.total
        first = np.flatnonzero(np.diff(pct, prepend=self.last))  # each whole percent's first tick
        for i in first.tolist():
            self.last = int(pct[i])
            self.reporter.progress(int(done[i]), self.total, "ticks")

    def close(self) -> None:
        pass
