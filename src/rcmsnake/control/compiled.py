"""The compiled control step: :meth:`Controller.step`'s common case, compiled from the same
source as the Python path.

:mod:`rcmsnake.control.kernel` holds the step's arithmetic once -- kinematics
(:class:`~rcmsnake.kinematics.robot.RobotState`), every built-in fixture's rows and margin,
the objective with its tasks -- and :class:`~rcmsnake.control.kernel.Step`, the common case
of a step (track mode, no fixture violated, one DAQP solve, the exact check with its
halvings). ``setup.py`` compiles that file with Cython (pure-Python mode) where Cython and
a C compiler are there; elsewhere the same file runs as Python. The Python path
(:meth:`Controller._step_python`, the reference, which also runs recovery, interior steps,
solver fallbacks and conflicts) calls the same kernels, so both paths agree bit for bit by
construction, not by replaying rounding.

:func:`pack` makes a controller's :class:`~rcmsnake.control.kernel.Step` on its first step
(and again after :meth:`Controller.update` or an assigned backend). Every fixture and task
runs in it: a built-in one through its compiled kernel, any other (e.g. one defined in a
test) through its Python ``constraint``/``margin`` (``residual``) methods, called from the
compiled step. What stays on the Python path: another QP backend than the controller's
own ``"daqp"``, a robot that is not a :class:`CoupledRobot`, or ``RCMSNAKE_FAST=0``
(:attr:`Controller.fast_path` says why). A step that leaves the common case returns to the
Python path, step by step.

DAQP is called through its C API (``daqp_quadprog``, declared by DAQP's own headers; see
``control/daqp_c.h``), compiled into the kernel from the C sources of the installed daqp
release (``setup.py`` fetches them: daqp's wheels ship no C header or ``.pxd``), with the
Python path's settings, so both paths run the same DAQP code on the same arrays. Where the
build had no DAQP sources, or the installed daqp is another release than the one compiled
in, the step calls daqp's Python binding (``daqp.solve``) instead: :func:`daqp_mode`.

``RCMSNAKE_FAST=0`` in the environment (or :func:`set_enabled`) runs every step on the
Python path.
"""

from __future__ import annotations

import os
from dataclasses import fields
from typing import cast

import numpy as np

from ..kinematics.robot import CABLE_READING_SLACK, CoupledRobot, RobotState
from ..kinematics.sdm import CABLE_TOLERANCE
from . import controller as _controller
from . import kernel as _kernel
from . import solvers as _solvers
from .controller import EXACT_TOLERANCE, StepResult, StepStatus
from .fixtures.base import Fixture
from .tasks import PostureTask, ShaftCenteringTask, TipPositionTask

__all__ = ["CompiledStepResult", "available", "clip", "csv_block", "csv_matrix", "daqp_mode", "enabled",
           "geometry", "pack", "set_enabled", "state_function"]

_enabled = os.environ.get("RCMSNAKE_FAST", "1").strip() != "0"
_MAX_HALVINGS_MESSAGES = 64


def available() -> bool:
    """True when :mod:`rcmsnake.control.kernel` was compiled (else it runs as Python)."""
    return bool(_kernel.COMPILED)


def enabled() -> bool:
    """True unless the compiled step was switched off (``RCMSNAKE_FAST=0``, :func:`set_enabled`)."""
    return _enabled


def set_enabled(flag: bool) -> None:
    """Switch the compiled step on or off for every controller (from its next step)."""
    global _enabled
    _enabled = bool(flag)
    _controller._SWITCH[0] += 1  # every controller re-packs before its next step


def daqp_mode() -> str:
    """How the step (and the Python path's ``"daqp"`` backend) reaches DAQP: ``"C <version>"``
    (DAQP's C API, compiled into the kernel from that daqp release's sources), or
    ``"python (<why>)"`` (``daqp.solve``)."""
    return _solvers.daqp_c()[1]


class CompiledStepResult(StepResult):
    """A :class:`StepResult` of the compiled step; ``problem`` is built on first access by
    the Python path's :meth:`Controller.build` at the step's state, target and tip (with the
    controller as it was at the step)."""

    @property
    def problem(self):
        d = self.__dict__
        lazy = d.get("_lazy")
        if lazy is not None:
            controller, state, target, tip = lazy
            d["_problem"] = controller.build(state, target, tip=tip)
            del d["_lazy"]
        return d.get("_problem")

    @problem.setter
    def problem(self, value) -> None:  # an explicit problem (dataclasses.replace) wins
        self.__dict__.pop("_lazy", None)
        self.__dict__["_problem"] = value

    def __reduce__(self):
        # Pickled (and copied) as a plain StepResult, its problem built now.
        return (_plain_result, ({f.name: getattr(self, f.name) for f in fields(StepResult)},))


def _plain_result(values: dict) -> StepResult:
    """The StepResult of a CompiledStepResult's fields (see CompiledStepResult.__reduce__)."""
    return StepResult(**values)


def _fixture_kernel(f: Fixture, ctx) -> object:
    """The compiled kernel of a built-in fixture, else its Python methods wrapped."""
    kern = getattr(f, "_kernel", None)
    if kern is not None and type(f)._uses_kernel():
        return kern
    return _kernel.PythonFixture(f, ctx)


def _task_kernel(task: object) -> object:
    if type(task) is ShaftCenteringTask:
        return _kernel.CenteringKernel(task.point, task.gain)
    if type(task) is PostureTask and not np.count_nonzero(task._diag - np.diag(task.weights)):
        return _kernel.PostureKernel(task, task.weights)
    return _kernel.PythonTask(task)


def pack(controller, snapshot=None) -> tuple[object | None, str]:
    """The compiled step of ``controller``'s current set-up, or None and why it has none."""
    if not available():
        return None, "python: the kernel is not compiled (no Cython or C compiler at install)"
    if not _enabled:
        return None, "python: switched off (RCMSNAKE_FAST=0 or set_enabled(False))"
    if controller.solver_name != "daqp":
        return None, f"python: solver {controller.solver_name!r} (compiled: 'daqp')"
    if controller.backend is not controller._native_backend:
        return None, "python: the backend was replaced"
    if not isinstance(controller.robot, CoupledRobot):
        return None, f"python: robot of type {type(controller.robot).__name__}"
    if type(controller.task) is not TipPositionTask:
        return None, f"python: tip task of type {type(controller.task).__name__}"
    fixtures = controller.fixtures
    if len(fixtures) > 64:
        return None, "python: more than 64 fixtures"
    mb = controller.max_backtracks
    if not isinstance(mb, int) or not 0 <= mb < 2**31:
        return None, f"python: max_backtracks {mb!r}"
    import daqp

    ctx = controller._ctx
    messages = tuple(f"step halved {n} time(s) by the exact check"
                     for n in range(_MAX_HALVINGS_MESSAGES))
    step = _kernel.Step(controller.robot, [_fixture_kernel(f, ctx) for f in fixtures],
                        [_task_kernel(t) for t in controller.tasks], fixtures, controller.dt,
                        controller._w2, controller.task.max_step, float(controller.pull_back), mb,
                        EXACT_TOLERANCE, CABLE_READING_SLACK, CABLE_TOLERANCE, daqp.solve,
                        {"primal_tol": _solvers._DAQP_PRIMAL_TOL}, _solvers.daqp_c()[0] is not None,
                        CompiledStepResult, RobotState, StepStatus.OK, StepStatus.SCALED, messages,
                        snapshot)
    return step, "compiled"


def state_function(robot: CoupledRobot, *, measured: bool = False):
    """``robot.state(q, measured=measured)`` as a function of ``q``: a float64 7-vector the
    model accepts goes straight to the kernel's kinematics (compiled or not: one source);
    anything else to ``robot.state``, which checks it and names the problem."""
    slack = CABLE_READING_SLACK if measured else CABLE_TOLERANCE
    params = getattr(robot, "_params", None)
    if not isinstance(params, _kernel.RobotParams) or type(robot).state is not CoupledRobot.state:
        return lambda q: robot.state(q, measured=measured)
    state_of = params.state_of

    def state(q: object) -> RobotState:
        st = state_of(q, slack)
        return robot.state(q, measured=measured) if st is None else cast(RobotState, st)

    return state


def geometry(state: RobotState, target: np.ndarray, point: np.ndarray,
             hole_axis: np.ndarray | None) -> tuple[float, float, float, float]:
    """(|tip - target|, the shaft axis's distance from ``point``, the insertion depth past
    ``point``, the shaft's angle to ``hole_axis`` or NaN) [m, rad], by the kernels the
    fixtures use."""
    return _kernel.geometry(state, target, point, hole_axis)


def clip(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, add: np.ndarray | None = None) -> np.ndarray:
    """``np.minimum(np.maximum(x + add, lo), hi)`` (``add`` optional) as a new array, in one
    call for the plant's 7-vectors where the kernel is compiled; numpy elsewhere."""
    if available():
        try:
            return _kernel.clip(x, lo, hi, add)
        except (TypeError, ValueError):
            pass
    return np.minimum(np.maximum(x if add is None else x + add, lo), hi)


def csv_matrix(times: list[float], values: np.ndarray, statuses: list[str],
               tails: list[str] | None = None) -> str | None:
    """The rows ``(times[i], *values[i], statuses[i])`` (then ``tails[i]``) as
    :func:`csv_block` writes them, from the columns, in one call where the kernel is
    compiled; None elsewhere (the caller builds the rows)."""
    return cast("str | None", _kernel.csv_matrix(times, values, statuses, tails))


def csv_block(rows: list[tuple]) -> str | None:
    """Log rows of floats ending in a status string as ``csv.writer`` writes them with each
    float formatted ``%.9g`` (the tick log's format), in one call where the kernel is
    compiled; None elsewhere, or when a row holds anything else (the caller formats those
    with the csv module: the same text)."""
    return cast("str | None", _kernel.csv_block(rows))
