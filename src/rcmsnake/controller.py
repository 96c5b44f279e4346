"""The per-step constrained least-squares controller (paper eq. 7-10).

One step: linearise the coupled robot at ``q``, ask every fixture for its rows, solve

    min_dq  || J dq - dx ||^2 + || W dq ||^2   s.t.  G dq <= h,  lb <= dq <= ub

and verify the step on the exact nonlinear model before returning it. Building and
solving are separate: :meth:`Controller.build` returns the :class:`QPProblem` (every
block labelled by the fixture that made it) so it can be inspected without solving.

Safety is never traded for tracking:

- **track** mode: the state satisfies every fixture, so ``dq = 0`` is feasible and the
  QP always has a solution; a backend that still fails is reported (``solver_failed``)
  and the robot holds.
- **recovery** mode: the state is outside some fixture (e.g. after a disturbance). The
  tracking term is dropped; the step minimises the remaining violation, may not worsen
  any violated fixture nor leave any satisfied one. If it cannot reduce the violation,
  the status is ``infeasible`` and names the conflicting fixtures; the robot holds.
- **exact check**: the QP is a linearisation, so the new state is evaluated exactly and
  every fixture's true margin must hold (or, for one already violated, not worsen). A
  step that fails is halved, up to ``max_backtracks`` times, then dropped (hold).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import Enum
from typing import Sequence

import numpy as np

from .exceptions import InputError, RcmSnakeError
from .fixtures.base import Bounds, Constraint, Fixture, StepContext
from .robot import CoupledRobot, RobotState
from .solvers import get_solver
from .tasks import DEFAULT_WEIGHTS, ShaftCenteringTask, TipPositionTask, check_weights
from .validation import as_vector, finite_scalar

__all__ = ["Controller", "QPProblem", "StepResult", "StepStatus"]

# Rounding allowance of the exact margin check [m or rad].
EXACT_TOLERANCE = 1e-12


class StepStatus(str, Enum):
    """Outcome of one control step."""

    OK = "ok"  #: the QP step, verified on the exact model
    SCALED = "scaled"  #: the QP step shortened by the exact check
    RECOVERY = "recovery"  #: the state violated a fixture; the step reduces the violation
    INFEASIBLE = "infeasible"  #: no step keeps every fixture; holding (dq = 0)
    SOLVER_FAILED = "solver_failed"  #: the QP backend failed; holding (dq = 0)


@dataclass(frozen=True, eq=False)
class QPProblem:
    """The per-step QP ``min 1/2 dq' P dq + c' dq  s.t.  G dq <= h, lb <= dq <= ub``.

    Attributes:
        mode: ``"track"`` or ``"recovery"``.
        state: Kinematic state the problem was linearised at.
        target: Target tip position [m].
        dx: Desired tip motion of this step [m] (clamped ``target - tip``).
        R, s: Least-squares objective ``|| R dq - s ||^2`` before regularisation.
        weights: Diagonal of W.
        constraints: Row blocks, each labelled by its fixture.
        bounds: Box blocks, each labelled by its fixture.
        violated: Labels of fixtures the state already violates (exact margin < 0).
        margins: Exact margin of every fixture at ``state``, in fixture order.
        P, c, G, h, lb, ub: The assembled problem handed to the backend.
    """

    mode: str
    state: RobotState
    target: np.ndarray
    dx: np.ndarray
    R: np.ndarray
    s: np.ndarray
    weights: np.ndarray
    constraints: tuple[Constraint, ...]
    bounds: tuple[Bounds, ...]
    violated: tuple[str, ...]
    margins: tuple[float, ...]
    P: np.ndarray
    c: np.ndarray
    G: np.ndarray
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray

    def block(self, label: str) -> Constraint | Bounds:
        """The constraint or bounds block made by the fixture named ``label``."""
        for blk in (*self.constraints, *self.bounds):
            if blk.label == label:
                return blk
        raise KeyError(label)


@dataclass(frozen=True, eq=False)
class StepResult:
    """Outcome of :meth:`Controller.step`.

    Attributes:
        dq: Commanded increment (7,) ([rad] x6, [m]); zeros when holding.
        q: New configuration ``q + dq``.
        status: See :class:`StepStatus`.
        state: Kinematic state at ``q`` (reuse it as the next step's input).
        tip_error: Distance from the (estimated or measured) tip to the target before
            the step [m].
        active: Fixtures whose constraint is active at the solution.
        violated: Fixtures the state violated before the step.
        conflicting: Fixtures that prevented a safe step (infeasible steps only).
        backtracks: How often the exact check halved the step.
        message: Human-readable note for non-``ok`` steps.
        build_time, solve_time, step_time: Wall times [s].
    """

    dq: np.ndarray
    q: np.ndarray
    status: StepStatus
    state: RobotState
    tip_error: float
    active: tuple[str, ...]
    violated: tuple[str, ...]
    conflicting: tuple[str, ...]
    backtracks: int
    message: str
    build_time: float
    solve_time: float
    step_time: float

    @property
    def held(self) -> bool:
        """True when the robot did not move this step."""
        return self.status in (StepStatus.INFEASIBLE, StepStatus.SOLVER_FAILED)


class Controller:
    """Constrained differential-kinematics controller of the coupled robot.

    Args:
        robot: The coupled arm + SDM.
        fixtures: Virtual fixtures (hard constraints), each with a unique ``name``.
        dt: Control period [s].
        weights: Diagonal of W (7,): arm joints [m/rad], cable [m/m].
        max_tip_step: Largest tip displacement one step asks for [m] (None: unbounded).
        solver: QP backend name (see :func:`rcmsnake.solvers.available_solvers`). The
            resolved backend is the public attribute ``backend``, a callable
            ``(P, c, G, h, lb, ub) -> QPSolution`` that may be replaced (fault injection,
            a custom solver).
        max_backtracks: How often the exact check may halve a step before holding.
        tasks: Secondary objectives with ``residual(state) -> (R, s)``, e.g.
            :class:`~rcmsnake.tasks.ShaftCenteringTask`; weighted by their own gains.
    """

    def __init__(self, robot: CoupledRobot, fixtures: Sequence[Fixture] = (), *, dt: float = 1 / 125,
                 weights: object = DEFAULT_WEIGHTS, max_tip_step: float | None = 0.002,
                 solver: str = "daqp", max_backtracks: int = 8,
                 tasks: Sequence[ShaftCenteringTask] = ()) -> None:
        self.robot = robot
        self.fixtures = tuple(fixtures)
        names = [f.name for f in self.fixtures]
        for f in self.fixtures:
            if not isinstance(f, Fixture):
                raise InputError(f"fixtures must be Fixture objects, got {f!r}")
        if len(set(names)) != len(names):
            raise InputError(f"fixture names must be unique, got {names}")
        self.dt = finite_scalar(dt, "dt", lo=0.0, lo_open=True, unit="s")
        self.weights = check_weights(weights)
        self.weights.setflags(write=False)
        self._w2 = np.diag(self.weights**2)
        self.task = TipPositionTask(max_tip_step)
        self.solver_name = solver
        self.backend = get_solver(solver)
        if not isinstance(max_backtracks, int) or max_backtracks < 0:
            raise InputError(f"max_backtracks must be a non-negative integer, got {max_backtracks!r}")
        self.max_backtracks = max_backtracks
        self.tasks = tuple(tasks)
        self._ctx = StepContext(self.dt)

    # ------------------------------------------------------------------ build
    def _state(self, q: object) -> RobotState:
        if isinstance(q, RobotState):
            return q
        return self.robot.state(q)

    def build(self, q: object, target: object, *, tip: object = None) -> QPProblem:
        """Assemble the QP of one step at configuration ``q`` (or a :class:`RobotState`).

        Args:
            q: Configuration (7,) or a state from a previous step.
            target: Target tip position [m] (3,).
            tip: Measured tip position [m] to use instead of the model's estimate.
        """
        state = self._state(q)
        target_v = as_vector(target, 3, "target")
        tip_v = state.tip if tip is None else as_vector(tip, 3, "measured tip")
        dx = self.task.error(tip_v, target_v)
        R = state.tip_jacobian

        rows: list[Constraint] = []
        boxes: list[Bounds] = []
        for fixture in self.fixtures:
            block = fixture.constraint(state, self._ctx)
            (rows if isinstance(block, Constraint) else boxes).append(block)

        lb, ub = _intersect(boxes)
        margins = tuple(f.margin(state) for f in self.fixtures)
        violated = tuple(f.name for f, m in zip(self.fixtures, margins) if m < 0.0)
        G, h_raw = _stack(rows)
        # A row outside its bound may not get worse (bound 0), so dq = 0 is always
        # feasible. Where the fixture's exact margin still holds (linearisation error, a
        # polygon corner) that is all, and tracking goes on.
        h = np.maximum(h_raw, 0.0)

        if violated:
            mode = "recovery"
            # No tracking term: reduce the excess of the violated fixtures' rows.
            owner = np.concatenate([np.full(r.h.shape[0], r.label in violated) for r in rows]) \
                if rows else np.zeros(0, dtype=bool)
            bad = owner & (h_raw < 0.0)
            Gv = G[bad]
            hv = h_raw[bad]
            P = Gv.T @ Gv + self._w2
            c = -(Gv.T @ hv)
        else:
            mode = "track"
            R_all, s_all = R, dx
            if self.tasks:
                extra = [t.residual(state) for t in self.tasks]
                R_all = np.vstack([R] + [e[0] for e in extra])
                s_all = np.concatenate([dx] + [e[1] for e in extra])
            P = R_all.T @ R_all + self._w2
            c = -(R_all.T @ s_all)
        return QPProblem(mode, state, target_v, dx, R, dx, self.weights, tuple(rows), tuple(boxes),
                         violated, margins, P, c, G, h, lb, ub)

    # ------------------------------------------------------------------ step
    def step(self, q: object, target: object, *, tip: object = None) -> StepResult:
        """One control step from ``q`` towards ``target``; see the module docstring."""
        t0 = time.perf_counter()
        problem = self.build(q, target, tip=tip)
        t1 = time.perf_counter()
        state = problem.state
        tip_v = state.tip if tip is None else np.asarray(tip, dtype=float)
        err = float(np.linalg.norm(problem.target - tip_v))

        if (problem.lb > problem.ub).any():
            return self._hold(problem, StepStatus.INFEASIBLE, err, t0, t1, 0.0,
                              self._conflicts(problem),
                              "position boxes of several fixtures do not intersect")
        sol = self.backend(problem.P, problem.c, problem.G, problem.h, problem.lb, problem.ub)
        if not sol.found:
            if problem.mode == "recovery":
                return self._hold(problem, StepStatus.INFEASIBLE, err, t0, t1, sol.solve_time,
                                  self._conflicts(problem), f"no recovery step exists ({sol.status})")
            return self._hold(problem, StepStatus.SOLVER_FAILED, err, t0, t1, sol.solve_time, (),
                              f"QP backend {self.solver_name!r} failed on a feasible problem: {sol.status}")
        dq = np.minimum(np.maximum(sol.x, problem.lb), problem.ub)

        if problem.mode == "recovery":
            Gv_reduction = self._violation_reduction(problem, dq)
            if Gv_reduction <= 1e-12 and not self._boxes_violated(problem):
                return self._hold(problem, StepStatus.INFEASIBLE, err, t0, t1, sol.solve_time,
                                  self._conflicts(problem),
                                  "the violated fixtures cannot be relieved without leaving others")

        old_margins = problem.margins
        backtracks = 0
        failing: list[str] = []
        while True:
            q_new = state.q + dq
            try:
                new_state = self.robot.state(q_new)
            except RcmSnakeError as err_state:  # e.g. the cable left the calibrated range
                failing = [f"model: {err_state}"]
                new_state = None
            if new_state is not None:
                failing = [
                    f.name for f, m0 in zip(self.fixtures, old_margins)
                    if f.margin(new_state) < min(0.0, m0) - EXACT_TOLERANCE
                ]
                if not failing:
                    break
            if backtracks == self.max_backtracks:
                return self._hold(problem, StepStatus.INFEASIBLE, err, t0, t1, sol.solve_time,
                                  tuple(failing),
                                  f"the step failed the exact check of {', '.join(failing)} "
                                  f"after {backtracks} halvings")
            dq = 0.5 * dq
            backtracks += 1

        if problem.mode == "recovery":
            status = StepStatus.RECOVERY
        else:
            status = StepStatus.SCALED if backtracks else StepStatus.OK
        message = {
            StepStatus.OK: "",
            StepStatus.SCALED: f"step halved {backtracks} time(s) by the exact check",
            StepStatus.RECOVERY: f"recovering from {', '.join(problem.violated)}",
        }[status]
        return StepResult(dq, q_new, status, new_state, err, self._active(problem, dq), problem.violated,
                          (), backtracks, message, t1 - t0, sol.solve_time, time.perf_counter() - t0)

    # ------------------------------------------------------------------ helpers
    def _hold(self, problem: QPProblem, status: StepStatus, err: float, t0: float, t1: float,
              solve_time: float, conflicting: tuple[str, ...], message: str) -> StepResult:
        state = problem.state
        return StepResult(np.zeros(7), state.q.copy(), status, state, err, (), problem.violated,
                          conflicting, 0, message, t1 - t0, solve_time, time.perf_counter() - t0)

    @staticmethod
    def _active(problem: QPProblem, dq: np.ndarray) -> tuple[str, ...]:
        """Fixtures with a constraint active (within 1 nm / 1 nrad) at ``dq``."""
        active = []
        slack = (problem.h - problem.G @ dq).tolist()
        start = 0
        for r in problem.constraints:
            stop = start + r.h.shape[0]
            if min(slack[start:stop]) <= 1e-9:
                active.append(r.label)
            start = stop
        for b in problem.bounds:
            if (dq <= b.lb + 1e-12).any() or (dq >= b.ub - 1e-12).any():
                active.append(b.label)
        return tuple(active)

    @staticmethod
    def _violation_reduction(problem: QPProblem, dq: np.ndarray) -> float:
        """How much the step reduces the violated fixtures' rows' excess [m or rad]."""
        reduction = 0.0
        for r in problem.constraints:
            if r.label in problem.violated:
                bad = r.h < 0.0
                reduction += float(-np.sum((r.G @ dq)[bad]))
        return reduction

    @staticmethod
    def _boxes_violated(problem: QPProblem) -> bool:
        return any(b.recoverable and b.label in problem.violated for b in problem.bounds)

    def _conflicts(self, problem: QPProblem) -> tuple[str, ...]:
        """Fixtures whose removal alone makes the problem solvable (else all violated)."""
        labels = [b.label for b in (*problem.constraints, *problem.bounds)]
        conflicts = []
        for skip in labels:
            lb, ub = _intersect([b for b in problem.bounds if b.label != skip])
            if np.any(lb > ub):
                continue
            G, h = _stack([r for r in problem.constraints if r.label != skip])
            if self.backend(problem.P, problem.c, G, np.maximum(h, 0.0), lb, ub).found:
                conflicts.append(skip)
        return tuple(conflicts) if conflicts else problem.violated or tuple(labels)


def _stack(rows: Sequence[Constraint]) -> tuple[np.ndarray, np.ndarray]:
    """All rows as one (G, h); h as the fixtures gave it."""
    if not rows:
        return np.zeros((0, 7)), np.zeros(0)
    return np.vstack([r.G for r in rows]), np.concatenate([r.h for r in rows])


def _intersect(boxes: Sequence[Bounds]) -> tuple[np.ndarray, np.ndarray]:
    """Intersection of the boxes. Position-type (recoverable) boxes are clamped into the
    speed boxes, so a state outside one moves back inside as fast as allowed."""
    speed_lb = np.full(7, -np.inf)
    speed_ub = np.full(7, np.inf)
    pos_lb = np.full(7, -np.inf)
    pos_ub = np.full(7, np.inf)
    for b in boxes:
        if b.recoverable:
            np.maximum(pos_lb, b.lb, out=pos_lb)
            np.minimum(pos_ub, b.ub, out=pos_ub)
        else:
            np.maximum(speed_lb, b.lb, out=speed_lb)
            np.minimum(speed_ub, b.ub, out=speed_ub)
    return (np.maximum(speed_lb, np.minimum(pos_lb, speed_ub)),
            np.minimum(speed_ub, np.maximum(pos_ub, speed_lb)))
