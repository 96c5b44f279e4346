"""The per-step constrained least-squares controller (paper eq. 7-10).

One step: linearise the coupled robot at ``q``, ask every fixture for its rows, solve

    min_dq  || J dq - dx ||^2 + || W dq ||^2   s.t.  G dq <= h,  lb <= dq <= ub

and verify the step on the exact nonlinear model before returning it. Building and
solving are separate: :meth:`Controller.build` returns the :class:`QPProblem` (every
block labelled by the fixture that made it) so it can be inspected without solving.

Safety is never traded for tracking:

- **track** mode: the state satisfies every fixture. A linearised row the state is
  slightly outside (a polygon corner, one step's linearisation error) asks for a part
  (``pull_back``) of its excess back; should that be infeasible, the row only may not get
  worse, so ``dq = 0`` is always feasible. A backend that still fails is reported
  (``solver_failed``) and the robot holds.
- **recovery** mode: the state is outside some fixture's exact limit (e.g. after a
  disturbance). The tracking term is dropped; the step minimises the remaining
  violation, may not worsen any violated fixture nor leave any satisfied one. If it
  cannot reduce the violation, the status is ``infeasible``, ``conflicting`` names the
  violated fixtures and those whose removal would let the violation shrink, and the
  robot holds.
- **exact check**: the QP is a linearisation, so the new state is evaluated exactly and
  every fixture's true margin must hold (or, for one already violated, not worsen). A
  step that fails is halved, up to ``max_backtracks`` times.
- **interior step** (liveness at a limit): when every halving still fails, the robot
  does not simply hold. At a limit with no linearisation slack (e.g. an RCM polygon with
  ``safety_margin = 0``: the state sits on the circle, the curvature of the exact margin
  pushes every tracking step out) holding would repeat forever although a step away from
  the limit exists. Two verified steps are tried first (status ``interior``): the
  tracking QP re-solved with the failing fixtures' rows tightened by twice the shortfall
  the exact check saw (a few rounds; this is what moves on with ``max_backtracks = 0``),
  then the least motion (``min || W dq ||``) that moves the failing fixtures' rows
  ``INTERIOR_STEPS`` inward *from where the state is* (never the pull-back's ask, which
  inside a wide safety band can be more than a tick allows) while no other row may get
  worse; a second fixture whose exact check that step fails (a corner of two limits) is
  moved off too, and the least motion is taken only if the failing fixtures' exact
  margins rise. A limit is never traded: if no such step passes, the robot holds
  (``infeasible``).
- **solver fallback**: when the controller's own DAQP backend fails (its dual active set
  can cycle on an ill-conditioned problem), the same problem goes to quadprog and its
  answer is checked like any other. A replaced backend gets no fallback.

The compiled step hands every interior step, recovery and solver failure to the Python
path, so these modes behave the same on both paths.

:meth:`Controller.step` first tries the compiled step (:mod:`rcmsnake.control.compiled`),
which covers the built-in robot models, fixtures and tasks and gives the same results;
whatever it does not cover runs on the Python path below, which is the reference.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from .._frozen import Frozen
from ..errors import InputError, RcmSnakeError
from ..kinematics.robot import CoupledRobot, RobotState
from ..validation import as_vector, finite_scalar
from . import kernel as _kernel
from .fixtures.base import Bounds, Constraint, Fixture, StepContext
from .fixtures.cable import CableLimits
from .solvers import QPSolution, get_solver
from .tasks import DEFAULT_WEIGHTS, PostureTask, ShaftCenteringTask, TipPositionTask, check_weights

__all__ = ["Controller", "QPProblem", "StepResult", "StepStatus"]

# A fixture counts as violated when its exact margin is below -EXACT_TOLERANCE [m or rad]
# (rounding allowance); the exact check uses the same threshold.
EXACT_TOLERANCE = 1e-12
# Weight of the violation rows in a recovery step's objective, against W's 2e-3..2e-2:
# high enough that a step asks back all but ~1e-6 of the excess, low enough that P stays
# well conditioned for every backend.
RECOVERY_GAIN = 10.0
# A recovery step's regularisation uses W scaled down so its largest entry is at most this
# (the default cable weight): the cut then stays ~all of the excess whatever the weights.
RECOVERY_WEIGHT_CAP = 2e-2
# How far [m or rad] an interior step asks the failing fixtures' rows to move inward,
# tried in turn: small enough that one step's linearisation error (~ its square) is
# negligible, large enough to leave room for the next tracking step.
INTERIOR_STEPS = (1e-6, 1e-5, 1e-4)
# How often an interior step re-solves after its exact check failed (each time tightening
# the rows of the fixtures that failed by what the exact check saw).
INTERIOR_ROUNDS = 4
# A recovery step must cut the violated rows' total excess by this fraction of it.
RECOVERY_PROGRESS = 1e-6
# The backend a failing DAQP hands the same problem to.
FALLBACK_SOLVER = "quadprog"


class StepStatus(str, Enum):
    """Outcome of one control step."""

    OK = "ok"  #: the QP step, verified on the exact model
    SCALED = "scaled"  #: the QP step shortened by the exact check
    INTERIOR = "interior"  #: every halving failed at a limit; a re-solved or inward step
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
        R: Tip Jacobian of the objective ``|| R dq - dx ||^2`` before regularisation.
        weights: Diagonal of W.
        constraints: Row blocks, each labelled by its fixture.
        bounds: Box blocks, each labelled by its fixture.
        violated: Labels of fixtures the state already violates (exact margin < 0).
        margins: Exact margin of every fixture at ``state``, in fixture order.
        P, c, G, h, lb, ub: The assembled problem handed to the backend.
        h_hold: Row bounds of the fallback in which no row may get worse (dq = 0 feasible).
        recovery_G, recovery_h: Rows whose excess a recovery step reduces (``G dq <= h``
            with ``h < 0``); empty in track mode.
        keys: Each row's key (int64, (m,)): the position of the fixture that made it times
            ``kernel.KEY_FIXTURE``, plus the row's key in that fixture; the warm start
            (README, "Each step starts DAQP where the last one ended"). None: no warm start.
    """

    mode: str
    state: RobotState
    target: np.ndarray
    dx: np.ndarray
    R: np.ndarray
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
    h_hold: np.ndarray
    recovery_G: np.ndarray
    recovery_h: np.ndarray
    keys: np.ndarray | None = None

    def block(self, label: str) -> Constraint | Bounds:
        """The constraint or bounds block made by the fixture named ``label``."""
        blocks: tuple[Constraint | Bounds, ...] = (*self.constraints, *self.bounds)
        for blk in blocks:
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
        active: Fixtures whose constraint is active at the solution (computed on request).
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
    violated: tuple[str, ...]
    conflicting: tuple[str, ...]
    backtracks: int
    message: str
    build_time: float
    solve_time: float
    step_time: float
    problem: QPProblem | None = field(default=None, repr=False)

    @property
    def active(self) -> tuple[str, ...]:
        """Fixtures with a constraint active (within 1 nm / 1 nrad) at ``dq``."""
        if self.problem is None or self.held:
            return ()
        return _active(self.problem, self.dq)

    @property
    def held(self) -> bool:
        """True when the robot did not move this step."""
        return self.status in (StepStatus.INFEASIBLE, StepStatus.SOLVER_FAILED)


# Bumped by compiled.set_enabled: the process-wide switch of the compiled step, the one
# setting every controller shares; each controller re-packs when it changed.
_SWITCH = [0]

# The name of the cable-range guard a controller adds when no CableLimits is given.
CABLE_GUARD = "cable_range"


class Controller(Frozen):
    """Constrained differential-kinematics controller of the coupled robot.

    Args:
        robot: The coupled arm + SDM.
        fixtures: Virtual fixtures (hard constraints), each with a unique ``name``; a
            list or a tuple (kept as a tuple).
        dt: Control period [s].
        weights: Diagonal of W (7,): arm joints [m/rad], cable [m/m].
        max_tip_step: Largest tip displacement one step asks for [m] (None: unbounded).
        solver: QP backend name (see :func:`rcmsnake.solvers.available_solvers`). The
            resolved backend is the public attribute ``backend``, a callable
            ``(P, c, G, h, lb, ub) -> QPSolution`` that may be replaced (fault injection,
            a custom solver); every answer it gives is checked (an error, or anything but
            a finite 7-vector, counts as no solution).
        max_backtracks: How often the exact check may halve a step before holding.
        pull_back: Fraction of a linearised row's excess to remove per step when the
            state is slightly outside the row but inside the fixture's exact limit
            (a polygon corner, or a step's linearisation error), in (0, 1].
        tasks: Secondary objectives with ``residual(state) -> (R, s)``, e.g.
            :class:`~rcmsnake.control.tasks.ShaftCenteringTask` or
            :class:`~rcmsnake.control.tasks.PostureTask`; weighted by their own gains.

    The SDM's calibrated cable range is always a hard limit: without a
    :class:`~rcmsnake.control.fixtures.CableLimits` among ``fixtures`` the controller adds
    one for the model's own range, named ``"cable_range"`` (it is then the last of
    :attr:`fixtures`).

    The parameters are fixed once the controller is made: assigning ``dt``, ``fixtures``,
    ``tasks``, ... raises :class:`~rcmsnake.errors.ImmutableError`. :meth:`update` changes
    them, validated as here, from the next step on, on both paths. Only ``backend`` may be
    assigned. A step runs compiled when :attr:`fast_path` says so (see
    :mod:`rcmsnake.control.compiled`).
    """

    _assignable = frozenset({"backend"})
    _how_to_change = "use controller.update(...) (e.g. controller.update(dt=..., fixtures=...))"
    _UPDATABLE = ("robot", "fixtures", "dt", "weights", "max_tip_step", "solver",
                  "max_backtracks", "tasks", "pull_back")

    def __init__(self, robot: CoupledRobot, fixtures: Sequence[Fixture] = (), *, dt: float = 1 / 125,
                 weights: object = DEFAULT_WEIGHTS, max_tip_step: float | None = 0.002,
                 solver: str = "daqp", max_backtracks: int = 8,
                 tasks: Sequence[ShaftCenteringTask | PostureTask] = (), pull_back: float = 0.5) -> None:
        self.robot = robot
        fixtures = _as_tuple(fixtures, "fixtures")
        for f in fixtures:
            if not isinstance(f, Fixture):
                raise InputError(f"fixtures must be Fixture objects, got {f!r}")
        given = fixtures
        if not any(isinstance(f, CableLimits) for f in fixtures):
            # The SDM is never driven where it was not calibrated, guarded or not.
            if any(f.name == CABLE_GUARD for f in fixtures):
                raise InputError(f"the fixture name {CABLE_GUARD!r} is the controller's own "
                                 f"guard of the SDM's cable range (added when no CableLimits "
                                 f"is given): rename that fixture, or give a CableLimits")
            fixtures += (CableLimits(robot, name=CABLE_GUARD),)
        names = [f.name for f in fixtures]
        if len(set(names)) != len(names):
            raise InputError(f"fixture names must be unique, got {names}")
        self.fixtures = fixtures
        self.dt = finite_scalar(dt, "dt", lo=0.0, lo_open=True, unit="s")
        self.weights = check_weights(weights)
        self.weights.setflags(write=False)
        self._w2 = np.diag(self.weights**2)
        self._recovery_scale = min(1.0, (RECOVERY_WEIGHT_CAP / float(self.weights.max()))**2)
        self.task = TipPositionTask(max_tip_step)
        self.solver_name = solver
        self._backend = get_solver(solver)
        self._native_backend = self._backend  # the compiled step solves as this one does
        if isinstance(max_backtracks, bool) or not isinstance(max_backtracks, int) or max_backtracks < 0:
            raise InputError(f"max_backtracks must be a non-negative integer, got {max_backtracks!r}")
        self.max_backtracks = max_backtracks
        self.tasks = _as_tuple(tasks, "tasks")
        for t in self.tasks:
            if not callable(getattr(t, "residual", None)):
                raise InputError(f"tasks need a residual(state) method, got {t!r}")
        self.pull_back = finite_scalar(pull_back, "pull_back", lo=0.0, lo_open=True, hi=1.0)
        self._ctx = StepContext(self.dt)
        from .compiled import _task_kernel  # (the kernels of the tasks, as the step packs them)

        self._task_kernels = [_task_kernel(t) for t in self.tasks]
        # what update() starts from: the arguments as given (the cable guard is added again)
        self._settings = dict(fixtures=given, dt=dt, weights=weights, max_tip_step=max_tip_step,
                              solver=solver, max_backtracks=max_backtracks, tasks=self.tasks,
                              pull_back=pull_back)
        self._kernel: Any = None  # a compiled kernel, or None: the Python path
        self._kernel_reason = "not packed yet"
        self._packed_at = -1  # packed on the first step
        self._snapshot: Controller | None = None

    @property
    def backend(self):
        """The QP backend: ``(P, c, G, h, lb, ub) -> QPSolution``; assignable. Assigning
        one other than the controller's own runs every step on the Python path."""
        return self._backend

    @backend.setter
    def backend(self, value) -> None:
        if not callable(value):
            raise InputError(f"a QP backend must be callable, got {value!r}")
        self._backend = value
        self._packed_at = -1  # re-pack: the compiled step solves with the native backend only

    def update(self, **changes: object) -> None:
        """Change parameters from the next step on, validated as the constructor validates
        them, on both paths: any of ``robot``, ``fixtures``, ``dt``, ``weights``,
        ``max_tip_step``, ``solver``, ``max_backtracks``, ``tasks``, ``pull_back``.

        E.g. ``controller.update(dt=1e-3)``, or a tightened limit:
        ``controller.update(fixtures=[rcm.replace(radius=4e-3) if f is rcm else f for f in
        controller.fixtures])``. A replaced ``backend`` is kept unless ``solver`` changes.
        The cable-range guard the controller added is added again when the new fixtures
        have no :class:`CableLimits`. On error nothing changes.
        """
        unknown = [k for k in changes if k not in self._UPDATABLE]
        if unknown:
            raise InputError(f"Controller.update: no parameter {', '.join(map(repr, unknown))}; "
                             f"it takes {', '.join(self._UPDATABLE)}")
        settings: dict[str, Any] = {**self._settings, "robot": self.robot, **changes}
        fresh = type(self)(**settings)
        replaced = self._backend is not self._native_backend and "solver" not in changes
        keep = self._backend
        for name, value in fresh.__dict__.items():
            if name != "_frozen":  # (its _init_args too: replace() starts from the new ones)
                object.__setattr__(self, name, value)
        if replaced:
            self._backend = keep
        self._packed_at = -1

    # ------------------------------------------------------------------ build
    def _state(self, q: object) -> RobotState:
        if isinstance(q, RobotState):
            return q
        return self.robot.state(q, measured=True)

    def build(self, q: object, target: object, *, tip: object = None) -> QPProblem:
        """Assemble the QP of one step at configuration ``q`` (or a :class:`RobotState`).

        Args:
            q: Configuration (7,) or a state from a previous step.
            target: Target tip position [m] (3,).
            tip: Measured tip position [m] to use instead of the model's estimate.
        """
        state = self._state(q)
        # copies: the problem outlives the step, the caller may reuse its arrays
        target_v = as_vector(target, 3, "target").copy()
        tip_v = state.tip if tip is None else as_vector(tip, 3, "measured tip").copy()
        dx = self.task.error(tip_v, target_v)
        rows: list[Constraint] = []
        boxes: list[Bounds] = []
        positions: list[int] = []
        for position, fixture in enumerate(self.fixtures):
            block = fixture.constraint(state, self._ctx)
            if isinstance(block, Constraint):
                rows.append(block)
                positions.append(position)
            else:
                boxes.append(block)
        keys = _row_keys(rows, positions)
        margins = state.cached_margins(self.fixtures)
        if margins is None:
            margins = tuple(f.margin(state) for f in self.fixtures)
        # "not >=" also counts a NaN margin (a broken fixture) as violated
        violated = tuple(f.name for f, m in zip(self.fixtures, margins)
                         if not m >= -EXACT_TOLERANCE)
        return self._assemble(state, target_v, dx, tuple(rows), tuple(boxes), violated, margins,
                              keys)

    def _assemble(self, state: RobotState, target: np.ndarray, dx: np.ndarray,
                  rows: tuple[Constraint, ...], boxes: tuple[Bounds, ...],
                  violated: tuple[str, ...], margins: tuple[float, ...],
                  keys: np.ndarray | None = None) -> QPProblem:
        lb, ub, box_G, box_h = _intersect(boxes, violated)
        G, h_raw = _stack(rows)
        if violated:
            owner = np.concatenate([np.full(r.h.shape[0], r.label in violated) for r in rows]) \
                if rows else np.zeros(0, dtype=bool)
        else:
            owner = np.zeros(h_raw.shape[0], dtype=bool)
        outside = h_raw < 0.0
        if outside.any():
            # Rows of violated fixtures may not get worse; rows the state is only slightly
            # outside ask for part of the excess back; the fallback lets neither get worse.
            h_hold = np.where(outside, 0.0, h_raw)
            h = np.where(outside & ~owner, self.pull_back * h_raw, h_hold)
        else:
            h = h_hold = h_raw
        R = state.tip_jacobian
        if violated:
            mode = "recovery"
            bad = owner & outside
            rec_G = np.vstack((G[bad], box_G))
            rec_h = np.concatenate((h_raw[bad], box_h))
            # A high gain makes the regularisation negligible: the whole excess is asked
            # back, as far as the speed and the other fixtures allow.
            # W is capped at the default's scale (its ratios kept), so that heavy weights
            # cannot shrink the step's cut to a fraction of the excess (with a cable weight
            # 1000x the default the cut was 1/5 and a 4.9e-12 m excess never finished).
            P = RECOVERY_GAIN**2 * (rec_G.T @ rec_G) + self._w2 * self._recovery_scale
            c = -RECOVERY_GAIN**2 * (rec_G.T @ rec_h)
        else:
            mode = "track"
            rec_G, rec_h = np.zeros((0, 7)), np.zeros(0)
            # the kernel's objective, the compiled step's own (tasks through their kernels)
            P, c = _kernel.objective(state, dx, self._w2, self._task_kernels)
        return QPProblem(mode, state, target, dx, R, self.weights, rows, boxes, violated,
                         margins, P, c, G, h, lb, ub, h_hold, rec_G, rec_h, keys)

    # ------------------------------------------------------------------ step
    def _solve(self, problem: QPProblem, h: np.ndarray, P: np.ndarray | None = None,
               c: np.ndarray | None = None) -> QPSolution:
        """The backend's answer to the problem with row bounds ``h`` (and, if given, the
        objective ``P``, ``c``); any error, or an answer that is not a finite 7-vector, is
        reported as no solution (the step then holds).

        When the controller's own DAQP backend fails (DAQP's dual active set can cycle, or
        call a feasible problem infeasible, when P is ill-conditioned), the same problem
        goes to quadprog (a core dependency through qpsolvers) and its answer is checked
        the same way; "infeasible" is taken as it is where dq = 0 is not feasible either
        (a pull-back ask). A replaced backend (a custom solver, fault injection) gets no
        fallback: its failure is the answer."""
        P = problem.P if P is None else P
        c = problem.c if c is None else c
        native = self.solver_name == "daqp" and self.backend is self._native_backend
        if native and problem.keys is not None:
            # the controller's own DAQP starts from the working set the state carries
            start = _kernel.start_flags(problem.state, problem.keys)
            sol = _checked(self.backend, P, c, problem.G, h, problem.lb, problem.ub, start)
        else:
            sol = self._checked_solve(P, c, problem.G, h, problem.lb, problem.ub)
        if sol.found or not native:
            return sol
        if sol.status == "infeasible" and not _zero_is_feasible(problem, h):
            return sol  # e.g. a pull-back ask more than one tick allows: may well be right
        second = _checked(_fallback_backend(), P, c, problem.G, h, problem.lb, problem.ub)
        if not second.found:
            return QPSolution(None, False, f"{sol.status}; {FALLBACK_SOLVER}: {second.status}",
                              sol.solve_time + second.solve_time)
        return QPSolution(second.x, True, f"{sol.status}; solved by {FALLBACK_SOLVER}",
                          sol.solve_time + second.solve_time)

    def _checked_solve(self, P: np.ndarray, c: np.ndarray, G: np.ndarray, h: np.ndarray,
                       lb: np.ndarray, ub: np.ndarray) -> QPSolution:
        """The backend's answer to one QP, checked, for every QP a step solves. Any error, an
        answer that is not a :class:`QPSolution`, or a solution that is not a finite
        7-vector counts as no solution (the step then holds or tries its fallback); a
        solve time that is not a finite number >= 0 counts as 0."""
        return _checked(self.backend, P, c, G, h, lb, ub)

    def step(self, q: object, target: object, *, tip: object = None) -> StepResult:
        """One control step from ``q`` towards ``target``; see the module docstring.

        Args:
            q: Configuration (7,) or the state of a previous step (``result.state``).
            target: Target tip position [m] (3,).
            tip: Measured tip position [m] to track from instead of the model's estimate.
        """
        if self._packed_at != _SWITCH[0]:
            self._pack_kernel()
        kernel = self._kernel
        if kernel is not None:
            # The snapshot: a compiled result's lazy problem is built from the controller as
            # it was at this step, whatever update() does later.
            result = kernel.step(q, target, tip)
            if result is not None:
                return result
        return self._step_python(q, target, tip=tip)

    @property
    def fast_path(self) -> str:
        """``"compiled"`` when steps run compiled (falling back step by step to the Python
        path where they leave what it covers), else why they all run on the Python path."""
        if self._packed_at != _SWITCH[0]:
            self._pack_kernel()
        return "compiled" if self._kernel is not None else self._kernel_reason

    def _pack_kernel(self) -> None:
        import copy

        from . import compiled

        at = _SWITCH[0]
        snapshot = copy.copy(self)
        object.__setattr__(snapshot, "_kernel", None)
        object.__setattr__(snapshot, "_snapshot", None)
        self._snapshot = snapshot
        self._kernel, self._kernel_reason = compiled.pack(self, snapshot)
        self._packed_at = at

    def _step_python(self, q: object, target: object, *, tip: object = None) -> StepResult:
        """The reference step (see the module docstring)."""
        t0 = time.perf_counter()
        problem = self.build(q, target, tip=tip)
        t1 = time.perf_counter()
        state = problem.state
        tip_v = state.tip if tip is None else np.asarray(tip, dtype=float)
        err = _kernel.distance3(*problem.target.tolist(), *tip_v.tolist())

        broken = self._non_finite(problem)
        if broken:
            return self._hold(problem, StepStatus.INFEASIBLE, err, t0, t1, 0.0, broken,
                              f"fixture(s) {', '.join(broken)} made non-finite rows or margins")
        if (problem.lb > problem.ub).any():
            return self._hold(problem, StepStatus.INFEASIBLE, err, t0, t1, 0.0,
                              self._conflicts(problem),
                              "position boxes of several fixtures do not intersect")
        sol = self._solve(problem, problem.h)
        solve_time = sol.solve_time
        if not sol.found and problem.h is not problem.h_hold and (problem.h < problem.h_hold).any():
            sol = self._solve(problem, problem.h_hold)  # no pull-back: dq = 0 is feasible
            solve_time += sol.solve_time
        working = sol.working if problem.keys is not None else None
        if not sol.found or sol.x is None:
            return self._hold(problem, StepStatus.SOLVER_FAILED, err, t0, t1, solve_time, (),
                              f"QP backend {self.solver_name!r} failed on a feasible problem: "
                              f"{sol.status}")
        dq = np.minimum(np.maximum(sol.x, problem.lb), problem.ub)

        if problem.mode == "recovery" and not _reduces(problem, dq):
            return self._hold(problem, StepStatus.INFEASIBLE, err, t0, t1, solve_time,
                              self._conflicts(problem),
                              "the violated fixtures cannot be relieved without leaving others")

        backtracks = 0
        while True:
            q_new = state.q + dq
            failing = self._exact_failures(problem.margins, q_new, state.q)
            if isinstance(failing, RobotState):
                new_state = failing
                _kernel.keep_working_set(new_state, problem.keys, working)  # the next start
                break
            if backtracks == self.max_backtracks:
                interior = self._interior_step(problem, failing)
                if interior is not None:
                    dq, new_state, extra, how = interior
                    return StepResult(dq, new_state.q, StepStatus.INTERIOR, new_state, err,
                                      problem.violated, (), backtracks,
                                      f"the step failed the exact check of {', '.join(failing)} "
                                      f"after {backtracks} halvings; {how}",
                                      t1 - t0, solve_time + extra, time.perf_counter() - t0,
                                      problem)
                return self._hold(problem, StepStatus.INFEASIBLE, err, t0, t1, solve_time,
                                  failing,
                                  f"the step failed the exact check of {', '.join(failing)} "
                                  f"after {backtracks} halvings")
            dq = 0.5 * dq
            backtracks += 1

        if problem.mode == "recovery":
            status = StepStatus.RECOVERY
            message = f"recovering from {', '.join(problem.violated)}"
        elif backtracks:
            status = StepStatus.SCALED
            message = f"step halved {backtracks} time(s) by the exact check"
        else:
            status, message = StepStatus.OK, ""
        return StepResult(dq, q_new, status, new_state, err, problem.violated, (), backtracks,
                          message, t1 - t0, solve_time, time.perf_counter() - t0, problem)

    def _interior_step(self, problem: QPProblem, failing: tuple[str, ...]
                       ) -> tuple[np.ndarray, RobotState, float, str] | None:
        """A verified step for a track-mode state whose step failed the exact check of the
        ``failing`` fixtures after every halving (see the module docstring); None if none
        passes. Returns ``(dq, new state, solve time, how)``.

        Two kinds, tried in turn:

        1. *tightened*: the tracking QP re-solved with the failing fixtures' rows tightened
           by the shortfall the exact check saw (twice it, accumulated over
           ``INTERIOR_ROUNDS`` re-solves). It covers a step whose linearisation error
           exceeded its rows' slack, e.g. every step with ``max_backtracks = 0``.
        2. *inward*: the least motion ``min || W dq ||`` that moves the failing fixtures'
           rows ``delta`` (``INTERIOR_STEPS``) inward from where the state is -- never
           the pull-back's ask, which inside a wide safety band is far more than one tick
           can do -- while no other row may get worse. A fixture whose exact check such a
           step fails (a second limit at a corner, whose row the step kept but whose
           curvature it crossed) has its rows moved inward too, and the step is
           re-solved. It is taken only if the originally failing fixtures' exact margins
           rise, so repeated interior steps climb away from the limit.
        """
        if problem.mode != "track" or not problem.constraints:
            return None
        names = [f.name for f in self.fixtures]
        if any(n not in names for n in failing):  # e.g. the model's cable range: no rows
            return None
        labels = np.concatenate([np.full(r.h.shape[0], r.label, dtype=object)
                                 for r in problem.constraints])
        owned = {n: labels == n for n in names}
        if not any(owned[n].any() for n in failing):
            return None
        margins0 = problem.margins
        spent = 0.0

        def attempt(h: np.ndarray, P: np.ndarray, c: np.ndarray):
            nonlocal spent
            sol = self._solve(problem, h, P, c)
            spent += sol.solve_time
            if not sol.found or sol.x is None:
                return None
            dq = np.minimum(np.maximum(sol.x, problem.lb), problem.ub)
            if not dq.any():
                return None
            return dq, self._exact_failures(margins0, problem.state.q + dq, problem.state.q)

        def shortfall(state_or_names, dq) -> dict[str, float]:
            """How far each failing fixture's exact margin fell below what it must keep."""
            trial = self.robot.state(problem.state.q + dq, measured=True)
            out = {}
            for i, f in enumerate(self.fixtures):
                if f.name in state_or_names:
                    need = min(-EXACT_TOLERANCE, margins0[i])
                    out[f.name] = max(need - f.margin(trial), EXACT_TOLERANCE)
            return out

        # 1. the tracking step, its failing rows tightened by what the exact check saw
        h = problem.h_hold.copy()
        outcome = attempt(problem.h, problem.P, problem.c)
        if outcome is None and problem.h is not problem.h_hold:
            outcome = attempt(h, problem.P, problem.c)
        for _ in range(INTERIOR_ROUNDS):
            if outcome is None:
                break
            dq, checked = outcome
            if isinstance(checked, RobotState):
                return dq, checked, spent, "re-solved with its rows tightened"
            if any(n not in names for n in checked):
                break
            try:
                cut = shortfall(checked, dq)
            except RcmSnakeError:
                break
            for n, e in cut.items():
                h[owned[n]] -= 2.0 * e
            outcome = attempt(h, problem.P, problem.c)

        # 2. the least motion into the interior of the failing fixtures
        zero = np.zeros(7)
        index = [names.index(n) for n in failing]
        for delta in INTERIOR_STEPS:
            pushed = set(failing)
            for _ in range(INTERIOR_ROUNDS):
                h = problem.h_hold.copy()
                for n in pushed:
                    h[owned[n]] -= delta  # delta inward from the state, bounded
                outcome = attempt(h, self._w2, zero)
                if outcome is None:
                    break
                dq, checked = outcome
                if isinstance(checked, RobotState):
                    margins = checked.cached_margins(self.fixtures)
                    if margins is not None and all(margins[i] > margins0[i] for i in index):
                        return dq, checked, spent, "stepped into its interior"
                    break
                grown = set(checked) - pushed
                if not grown or any(n not in names for n in grown):
                    break
                pushed |= grown  # a second limit's curvature: move off it too
        return None

    def _exact_failures(self, old_margins: tuple[float, ...], q_new: np.ndarray,
                        old_q: np.ndarray | None = None) -> RobotState | tuple[str, ...]:
        """The new state if every fixture's exact margin holds (or, where it was violated,
        does not worsen); else the names of the fixtures that fail.

        The new cable must lie inside the SDM's calibrated range, unless the old one
        (``old_q``) was already outside: then, like a reading, a little outside is allowed
        while it recovers (a cable fixture's margin must not worsen, checked below).
        """
        lo, hi = self.robot.sdm.cable_range
        recovering = old_q is not None and not lo <= float(old_q[6]) <= hi
        try:
            new_state = self.robot.state(q_new, measured=recovering)
        except RcmSnakeError as err:  # e.g. the cable left the model's calibrated range
            return (f"model: {err}",)
        margins = tuple(f.margin(new_state) for f in self.fixtures)
        failing = tuple(f.name for f, m, m0 in zip(self.fixtures, margins, old_margins)
                        if not m >= min(-EXACT_TOLERANCE, m0))  # a NaN margin fails
        if failing:
            return failing
        new_state.cache_margins(self.fixtures, margins)  # the next step's build reuses them
        return new_state

    # ------------------------------------------------------------------ helpers
    def _non_finite(self, problem: QPProblem) -> tuple[str, ...]:
        """Fixtures whose rows, bounds or margin hold NaN (G must be finite; h, lb, ub may
        be infinite). Sums are the fast test (a NaN, or an inf in G, spoils them; so would
        opposite infinities in one vector, which no sane fixture makes); culprits are
        named only on failure."""
        if (math.isfinite(problem.G.sum()) and not math.isnan(problem.h.sum())
                and not math.isnan(problem.lb.sum()) and not math.isnan(problem.ub.sum())
                and all(m == m for m in problem.margins)):
            return ()
        bad = {r.label for r in problem.constraints
               if not np.isfinite(r.G).all() or np.isnan(r.h).any()}
        bad |= {b.label for b in problem.bounds if np.isnan(b.lb).any() or np.isnan(b.ub).any()}
        bad |= {f.name for f, m in zip(self.fixtures, problem.margins) if m != m}
        return tuple(f.name for f in self.fixtures if f.name in bad)
    def _hold(self, problem: QPProblem, status: StepStatus, err: float, t0: float, t1: float,
              solve_time: float, conflicting: tuple[str, ...], message: str) -> StepResult:
        state = problem.state
        return StepResult(np.zeros(7), state.q.copy(), status, state, err, problem.violated,
                          conflicting, 0, message, t1 - t0, solve_time, time.perf_counter() - t0,
                          problem)

    def _conflicts(self, problem: QPProblem) -> tuple[str, ...]:
        """The violated fixtures, and each other fixture whose removal alone would let the
        step reduce the violation (or, for disjoint boxes, make them intersect)."""
        blockers = []
        for f in self.fixtures:
            if f.name in problem.violated:
                continue
            rows = tuple(r for r in problem.constraints if r.label != f.name)
            boxes = tuple(b for b in problem.bounds if b.label != f.name)
            if len(rows) + len(boxes) == len(problem.constraints) + len(problem.bounds):
                continue  # this fixture contributed nothing
            trial = self._assemble(problem.state, problem.target, problem.dx, rows, boxes,
                                   problem.violated, problem.margins)
            if (trial.lb > trial.ub).any():
                continue
            if (problem.lb > problem.ub).any():
                blockers.append(f.name)
                continue
            sol = self._solve(trial, trial.h_hold)
            if sol.found and sol.x is not None and _reduces(trial, np.minimum(np.maximum(sol.x, trial.lb),
                                                                               trial.ub)):
                blockers.append(f.name)
        return problem.violated + tuple(blockers)


def _as_tuple(items: object, what: str) -> tuple:
    """A list, tuple or other iterable of parameters as a tuple (a str is refused)."""
    if isinstance(items, (str, bytes)):
        raise InputError(f"{what} must be a list or tuple, got a string")
    try:
        return tuple(items)  # type: ignore[arg-type]
    except TypeError:
        raise InputError(f"{what} must be a list or tuple, got {type(items).__name__}") from None


_MINUS_INF = np.full(7, -np.inf)
_PLUS_INF = np.full(7, np.inf)
for _constant in (_MINUS_INF, _PLUS_INF):
    _constant.setflags(write=False)


_FALLBACK: list = []  # the fallback backend, resolved when DAQP first fails


def _fallback_backend():
    if not _FALLBACK:
        _FALLBACK.append(get_solver(FALLBACK_SOLVER))
    return _FALLBACK[0]


def _zero_is_feasible(problem: QPProblem, h: np.ndarray) -> bool:
    """Does ``dq = 0`` satisfy the rows ``h`` and the box (so "infeasible" is wrong)?"""
    return bool((h >= 0.0).all() and (problem.lb <= 0.0).all() and (problem.ub >= 0.0).all())


def _checked(backend, P, c, G, h, lb, ub, start=None) -> QPSolution:
    """``backend``'s answer to one QP, checked (see :meth:`Controller._checked_solve`);
    ``start``: the warm start, for the controller's own DAQP backend only."""
    try:
        sol = backend(P, c, G, h, lb, ub) if start is None else backend(P, c, G, h, lb, ub,
                                                                         start=start)
    except Exception as err:  # a replaceable backend: whatever it raises, no solution
        return QPSolution(None, False, f"backend error: {type(err).__name__}: {err}", 0.0)
    if not isinstance(sol, QPSolution):
        return QPSolution(None, False, f"backend returned a {type(sol).__name__}, not a "
                          f"QPSolution", 0.0)
    t = sol.solve_time
    if isinstance(t, (int, float)) and math.isfinite(t) and t >= 0.0:
        t = float(t)
    else:
        t = 0.0
    try:
        found = bool(sol.found)
        status = str(sol.status)
        x = None if not found or sol.x is None else np.asarray(sol.x, dtype=float)
    except Exception:  # e.g. an array as `found`, or an x numpy cannot read
        return QPSolution(None, False, "backend returned an unreadable answer", t)
    if not found:
        return QPSolution(None, False, status, t)
    if x is None or x.shape != (7,) or not np.isfinite(x).all():
        return QPSolution(None, False, "backend returned no finite 7-vector", t)
    working = getattr(sol, "working", None)
    if working is not None:
        working = np.asarray(working, dtype=np.intc)
        if working.shape != (7 + G.shape[0],):
            working = None
    return QPSolution(x, True, status, t, working)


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


def _reduces(problem: QPProblem, dq: np.ndarray) -> bool:
    """Does ``dq`` reduce the recovery rows' total excess by a meaningful amount?"""
    if problem.recovery_h.shape[0] == 0:
        return False
    excess = float(-problem.recovery_h.sum())
    reduction = float(-(problem.recovery_G @ dq).sum())
    # Relative progress, so that an excess of a few 1e-12 m can finish (an absolute 1e-12
    # floor once stalled a recovery 4.9e-12 m outside); 1e-15 stays above rounding.
    return reduction > max(RECOVERY_PROGRESS * excess, 1e-15)


def _row_keys(rows: Sequence[Constraint], positions: Sequence[int]) -> np.ndarray:
    """The QP's row keys (:attr:`QPProblem.keys`) of ``rows`` made by the fixtures at
    ``positions``: a block's ``keys``, else its rows' indices."""
    return _kernel.row_keys([r.h.shape[0] for r in rows], list(positions), [r.keys for r in rows])


def _stack(rows: Sequence[Constraint]) -> tuple[np.ndarray, np.ndarray]:
    """All rows as one (G, h); h as the fixtures gave it."""
    if not rows:
        return np.zeros((0, 7)), np.zeros(0)  # fresh: DAQP refuses read-only buffers
    if len(rows) == 1:
        return rows[0].G, rows[0].h
    return np.vstack([r.G for r in rows]), np.concatenate([r.h for r in rows])


def _intersect(boxes: Sequence[Bounds], violated: tuple[str, ...]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Intersect the boxes into (lb, ub), and the recovery rows of violated ones.

    Speed boxes bound the step. A position-type (recoverable) box the state lies outside
    only forbids moving further out; the recovery rows ``G dq <= h`` (h < 0) ask to move
    back inside, as far as the speed and the other fixtures allow.
    """
    speed_lb = _MINUS_INF.copy()
    speed_ub = _PLUS_INF.copy()
    pos_lb = _MINUS_INF.copy()
    pos_ub = _PLUS_INF.copy()
    for b in boxes:
        if b.recoverable:
            np.maximum(pos_lb, b.lb, out=pos_lb)
            np.minimum(pos_ub, b.ub, out=pos_ub)
        else:
            np.maximum(speed_lb, b.lb, out=speed_lb)
            np.minimum(speed_ub, b.ub, out=speed_ub)
    lb = np.maximum(speed_lb, np.minimum(pos_lb, 0.0))
    ub = np.minimum(speed_ub, np.maximum(pos_ub, 0.0))
    # Position boxes of several fixtures that do not intersect: no step can satisfy both.
    disjoint = pos_lb > pos_ub
    if disjoint.any():
        lb = np.where(disjoint, pos_lb, lb)
        ub = np.where(disjoint, pos_ub, ub)
    if not violated:
        return lb, ub, np.zeros((0, 7)), np.zeros(0)
    below = pos_lb > EXACT_TOLERANCE
    above = pos_ub < -EXACT_TOLERANCE
    eye = np.eye(7)
    G = np.vstack((-eye[below], eye[above]))
    h = np.concatenate((-pos_lb[below], pos_ub[above]))
    return lb, ub, G, h
