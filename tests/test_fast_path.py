"""The compiled step and the Python path run the same kernels, so they agree bit for bit.

Both paths call :mod:`rcmsnake.control.kernel` (one source, compiled by Cython where it was
built): the kinematics of every :class:`RobotState`, every built-in fixture's rows and
margin, the objective. What differs is only the driver of a step's common case
(:class:`~rcmsnake.control.kernel.Step` against :meth:`Controller._step_python`). So every
comparison here runs both on the same input and asserts *exact* equality: ``dq``, the new
configuration and state, the status, halvings and message. The compiled path must really
have run (a :class:`CompiledStepResult`), and a fallback really have fallen back.

A fixture or task written in Python (here, in this file) runs inside the compiled step
through its Python methods; ``test_a_fixture_defined_in_a_test_runs_on_the_fast_path``
proves it. ``test_the_kernel_file_as_python_gives_the_compiled_bits`` runs the kernel's
source file uncompiled (as an install without Cython does) against the extension.

The module skips (with the reason) when the kernel is not compiled or the compiled step is
switched off with ``RCMSNAKE_FAST=0``.
"""

from __future__ import annotations

import importlib.util
import math
import sys

import numpy as np
import pytest

from rcmsnake.control import compiled, kernel
from rcmsnake.control.compiled import CompiledStepResult
from rcmsnake.control.controller import StepResult, StepStatus
from rcmsnake.control.fixtures import (
    Constraint,
    Fixture,
    InsertionLimits,
    PlaneFixture,
    ShaftConeFixture,
    VirtualRCM,
)
from rcmsnake.control.tasks import ShaftCenteringTask
from rcmsnake.errors import ImmutableError, InputError
from rcmsnake.kinematics.robot import CoupledRobot
from rcmsnake.kinematics.sdm import ConstantCurvatureSDM, SDMModel
from rcmsnake.planning.paths import Reference

pytestmark = [
    pytest.mark.skipif(not compiled.available(), reason="kernel not compiled (no Cython or C "
                       "compiler at install): every step runs on the Python path"),
    pytest.mark.skipif(compiled.available() and not compiled.enabled(),
                       reason="compiled step switched off (RCMSNAKE_FAST=0): every step runs on the "
                       "Python path"),
]

STATE_FIELDS = ("q", "tip", "axis", "axis_point", "snake_base", "tip_jacobian", "arm_jacobian")


class Tally:
    def __init__(self) -> None:
        self.compiled = 0
        self.statuses: dict[str, int] = {}
        self.halvings = 0
        self.pull_backs = 0

    def __str__(self) -> str:
        return (f"{self.compiled} compiled steps, statuses {self.statuses}, {self.halvings} halved, "
                f"{self.pull_backs} with pull-back rows")


def agree(ctl, state, target, tip=None, tally: Tally | None = None, *,
          expect_compiled: bool | None = True):
    """Step both paths from ``state``; assert they agree exactly; return the controller's
    result. ``expect_compiled``: whether the step must have run compiled (None: either)."""
    fast = ctl.step(state, target, tip=tip)
    ref = ctl._step_python(state, target, tip=tip)
    if expect_compiled is not None:
        assert isinstance(fast, CompiledStepResult) is expect_compiled, (fast.status, fast.message)
    assert fast.dq.tolist() == ref.dq.tolist()
    assert fast.q.tolist() == ref.q.tolist()
    assert fast.status is ref.status
    assert fast.backtracks == ref.backtracks
    assert fast.message == ref.message
    assert fast.violated == ref.violated and fast.conflicting == ref.conflicting
    assert fast.tip_error == ref.tip_error
    for name in STATE_FIELDS:
        assert getattr(fast.state, name).tolist() == getattr(ref.state, name).tolist(), name
    if not fast.held:
        assert fast.state.cached_margins(ctl.fixtures) == ref.state.cached_margins(ctl.fixtures)
    assert fast.state.working_set == ref.state.working_set  # the next step's DAQP start
    if tally is not None:
        tally.compiled += isinstance(fast, CompiledStepResult)
        tally.statuses[fast.status.value] = tally.statuses.get(fast.status.value, 0) + 1
        tally.halvings += fast.backtracks > 0
        if not fast.held and (ref.problem.h < ref.problem.h_hold).any():
            tally.pull_backs += 1
    return fast


def test_the_compiled_step_is_built_and_used(setup):
    assert compiled.available() and compiled.enabled() and kernel.COMPILED
    assert kernel.__file__.endswith((".so", ".pyd")), kernel.__file__
    assert setup.controller.fast_path == "compiled"


def _settled(setup, ctl, steps=150):
    state = setup.robot.state(setup.q0)
    for _ in range(steps):
        state = ctl.step(state, setup.path_world[0]).state
    return state


def test_path_steps_agree(setup, make_controller):
    ctl = make_controller()
    ref = Reference(setup.path_world, setup.speed * 4)
    state, tally = _settled(setup, ctl), Tally()
    for k in range(int(ref.duration / ctl.dt) + 1):
        state = agree(ctl, state, ref.at((k + 1) * ctl.dt), tally=tally).state
    print(f"\npath steps: {tally}")
    assert tally.compiled >= 600


def test_far_target_halving_and_pull_back_steps_agree(setup, make_controller, unit):
    """Random targets 1-100 mm away, as in the randomized safety test: clamped far steps,
    halvings by the exact check, and rows the state is slightly outside (pull-back)."""
    rng = np.random.default_rng(31)
    tally = Tally()
    for ctl in (make_controller(), make_controller(tasks=()), make_controller(max_tip_step=None)):
        tip0 = setup.robot.tip_position(setup.q0)
        state = setup.robot.state(setup.q0)
        for _ in range(25):
            if rng.uniform() < 0.3:
                state = setup.robot.state(setup.q0)
            target = tip0 + unit(rng) * 10 ** rng.uniform(-3, -1)
            for _ in range(int(rng.integers(5, 30))):
                res = agree(ctl, state, target, tally=tally, expect_compiled=None)
                state = res.state
    print(f"\nfar targets: {tally}")
    assert tally.halvings >= 5 and tally.pull_backs >= 5
    assert tally.compiled >= 0.95 * sum(tally.statuses.values())


def test_a_halving_step_runs_compiled(setup, make_controller):
    """A wall right ahead of the tip with no safety margin: the linearised step stops at
    the wall, the exact tip passes it, and the exact check halves the step."""
    ctl = make_controller()
    state = _settled(setup, ctl)
    found = 0
    rng = np.random.default_rng(5)
    for _ in range(40):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        wall = PlaneFixture(state.tip + 3e-4 * n, -n, safety_margin=0.0, name="wall")
        wctl = make_controller(add=[wall])
        res = agree(wctl, state, state.tip + 2e-3 * n, expect_compiled=None)
        found += isinstance(res, CompiledStepResult) and res.backtracks > 0
    assert found >= 3


def test_a_pull_back_step_runs_compiled(setup, make_controller):
    """The shaft inside the RCM's circle but outside its polygon (rows with h < 0): the
    step asks part of the excess back."""
    ctl = make_controller()
    state = _settled(setup, ctl)
    rcm = next(f for f in ctl.fixtures if isinstance(f, VirtualRCM))
    offset = np.cross(state.axis, [1.0, 0.0, 0.0])
    offset *= 2.5e-3 / np.linalg.norm(offset)
    small = VirtualRCM(rcm.point + offset, rcm.radius, sides=8, safety_margin=0.7 * rcm.radius,
                       name=rcm.name)
    pctl = make_controller(replace=[small])
    problem = pctl.build(state, state.tip)
    assert (problem.h < problem.h_hold).any() and not problem.violated
    res = agree(pctl, state, state.tip + np.array([5e-4, 0.0, 0.0]))
    assert res.status in (StepStatus.OK, StepStatus.SCALED)


def test_measured_tip_array_and_plain_state_inputs_agree(setup, make_controller):
    ctl = make_controller()
    state = _settled(setup, ctl)
    target = state.tip + np.array([1e-3, -5e-4, 2e-4])
    measured = state.tip + np.array([2e-5, 0.0, -1e-5])
    agree(ctl, state, target, tip=measured)
    agree(ctl, state.q.copy(), target)  # an array: CoupledRobot.state(q, measured=True)
    plain = setup.robot.state(state.q.copy())  # a Python RobotState
    agree(ctl, plain, target)
    q_reading = state.q.copy()
    q_reading[6] = -5e-5  # a cable reading just below the range, no cable fixture: recovering
    nocable = make_controller(fixtures=[f for f in ctl.fixtures if f.name != "cable"])
    agree(nocable, q_reading, target, expect_compiled=None)


def test_other_models_and_fixtures_agree(setup, make_controller, ur5_robot):
    """The constant-curvature SDM, a roll, a snake-base plane, a tilted cone, 4- and
    64-sided polygons, no length limit, several centring tasks."""
    robot = CoupledRobot(setup.robot.arm, ConstantCurvatureSDM(), tool_length=0.28, roll=0.3)
    from rcmsnake.control.controller import Controller

    base = setup.controller
    st0 = robot.state(setup.q0)
    rcm_point = st0.axis_point + 0.25 * st0.axis
    n = np.cross(st0.axis, [0.0, 0.0, 1.0])
    fixtures = [
        VirtualRCM(rcm_point, 4e-3, sides=4),
        VirtualRCM(rcm_point, 5e-3, sides=64, name="rcm64"),
        InsertionLimits(rcm_point, 0.02, 0.06),
        ShaftConeFixture(st0.axis + [0.05, 0.0, 0.0], math.radians(25)),
        PlaneFixture(st0.snake_base - 0.01 * n, n, body="snake_base", name="base_wall"),
        PlaneFixture(st0.tip + 0.004 * n, -n, name="tip_wall"),
        *[f for f in base.fixtures if f.name in ("cable", "joint_position", "joint_velocity")],
    ]
    for name in ("cable", "joint_position", "joint_velocity"):
        assert any(f.name == name for f in fixtures)
    ctl = Controller(robot, fixtures, dt=base.dt, max_tip_step=None,
                     tasks=[ShaftCenteringTask(rcm_point, 0.3),
                            ShaftCenteringTask(rcm_point + 0.01 * st0.axis, 0.1)])
    assert ctl.fast_path == "compiled"
    rng = np.random.default_rng(8)
    state, tally = robot.state(setup.q0), Tally()
    for _ in range(8):
        target = st0.tip + rng.normal(size=3) * 3e-3
        for _ in range(15):
            state = agree(ctl, state, target, tally=tally, expect_compiled=None).state
    print(f"\nother models: {tally}")
    assert tally.compiled >= 100


def test_posture_task_steps_agree(setup, make_controller):
    """The sweep's PostureTask: no target, then a target set every step (read live)."""
    from rcmsnake.control.tasks import PostureTask

    posture = PostureTask()
    ctl = make_controller(tasks=(*setup.controller.tasks, posture))
    assert ctl.fast_path == "compiled"
    ref = Reference(setup.path_world, setup.speed * 4)
    state, tally = _settled(setup, ctl), Tally()
    plan_q = state.q.copy()
    for k in range(300):
        if k == 100:
            posture.set_target(plan_q)
        elif k > 100:
            plan_q = plan_q + np.r_[np.full(6, 1e-4), 1e-6]
            posture.set_target(plan_q)
        if k == 250:
            posture.set_target(None)
        state = agree(ctl, state, ref.at((k + 1) * ctl.dt), tally=tally).state
    print(f"\nposture steps: {tally}")
    heavier = posture.replace(weights=posture.weights * 2)  # an immutable value: a new task
    ctl.update(tasks=[heavier if t is posture else t for t in ctl.tasks])  # re-packed
    assert ctl.fast_path == "compiled"
    heavier.set_target(plan_q)
    agree(ctl, state, ref.at(1.0))


# ------------------------------------------------------------------- fallbacks
def _python_everywhere(ctl, setup, reason_part):
    assert reason_part in ctl.fast_path, ctl.fast_path
    state = setup.robot.state(setup.q0)
    target = setup.robot.tip_position(setup.q0) + np.array([1e-3, 0.0, 0.0])
    res = agree(ctl, state, target, expect_compiled=False)
    assert type(res) is StepResult


def test_other_backends_run_on_the_python_path(setup, make_controller):
    _python_everywhere(make_controller(solver="quadprog"), setup, "solver 'quadprog'")
    replaced = make_controller()
    inner = replaced.backend
    replaced.backend = lambda *args: inner(*args)
    _python_everywhere(replaced, setup, "backend was replaced")
    replaced.backend = inner  # the controller's own again: compiled again
    assert replaced.fast_path == "compiled"


def test_switching_the_compiled_step_off(setup, make_controller):
    ctl = make_controller()
    try:
        compiled.set_enabled(False)
        _python_everywhere(ctl, setup, "switched off")
    finally:
        compiled.set_enabled(True)
    assert ctl.fast_path == "compiled"


def test_uncovered_steps_fall_back_step_by_step(setup, make_controller):
    robot = setup.robot
    tip = robot.tip_position(setup.q0)
    # recovery: the shaft off the RCM
    st0 = robot.state(setup.q0)
    rcm = next(f for f in setup.controller.fixtures if isinstance(f, VirtualRCM))
    off = np.cross(st0.axis, [1.0, 0.0, 0.0])
    off *= 6e-3 / np.linalg.norm(off)
    ctl = make_controller(replace=[VirtualRCM(rcm.point + off, rcm.radius, name=rcm.name)])
    res = agree(ctl, setup.q0, tip, expect_compiled=False)
    assert res.status is StepStatus.RECOVERY
    # conflicts: disjoint planes are infeasible and named by the Python path
    n = np.array([1.0, 0.0, 0.0])
    ctl = make_controller(add=[PlaneFixture(tip + 1e-3 * n, n, name="planeA"),
                               PlaneFixture(tip, -n, name="planeB")])
    res = agree(ctl, setup.q0, tip, expect_compiled=False)
    assert res.status is StepStatus.INFEASIBLE and set(res.conflicting) == {"planeA", "planeB"}
    # halvings exhausted: the Python path decides (it holds and names the fixture, or takes
    # its interior step)
    ctl = make_controller(add=[PlaneFixture(tip + 2e-4 * n, -n, safety_margin=0.0, name="wall")],
                          max_backtracks=0)
    rng = np.random.default_rng(3)
    exhausted = 0
    for _ in range(30):
        target = tip + 2e-3 * n + rng.normal(size=3) * 1e-3
        res = agree(ctl, setup.q0, target, expect_compiled=None)
        if res.status in (StepStatus.INFEASIBLE, getattr(StepStatus, "INTERIOR", None)):
            assert type(res) is StepResult  # handed to the Python path
            exhausted += 1
    assert exhausted >= 1


def test_invalid_inputs_raise_the_python_paths_errors(setup, make_controller):
    ctl = make_controller()
    tip = setup.robot.tip_position(setup.q0)
    bad_q = setup.q0.copy()
    bad_q[2] = np.nan
    with pytest.raises(InputError, match="finite"):
        ctl.step(bad_q, tip)
    with pytest.raises(InputError, match="target"):
        ctl.step(setup.q0, np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(InputError, match="shape"):
        ctl.step(setup.q0, tip[:2])
    far = setup.q0.copy()
    far[6] = 0.05
    from rcmsnake.errors import CableRangeError

    with pytest.raises(CableRangeError):
        ctl.step(far, tip)
    # lists are accepted as the Python path accepts them
    agree(ctl, setup.q0.tolist(), tip.tolist(), expect_compiled=False)


# ------------------------------------------------------------------- results
def test_problem_and_active_are_built_on_request(setup, make_controller):
    ctl = make_controller()
    state = _settled(setup, ctl)
    target = state.tip + np.array([2e-3, 1e-3, 0.0])
    fast = ctl.step(state, target)
    assert isinstance(fast, CompiledStepResult) and "_problem" not in fast.__dict__
    ref = ctl._step_python(state, target)
    p, r = fast.problem, ref.problem
    for name in ("P", "c", "G", "h", "lb", "ub", "h_hold", "dx", "R"):
        np.testing.assert_array_equal(getattr(p, name), getattr(r, name), err_msg=name)
    assert p.margins == r.margins and p.mode == r.mode
    assert fast.active == ref.active
    assert fast.problem is p  # built once
    import dataclasses

    assert dataclasses.replace(fast, problem=None).problem is None
    assert dataclasses.replace(fast, message="x").problem is p


def test_changed_parameters_are_repacked(setup, make_controller):
    # A fixture of its own: the one of the shared set-up must not leave this test tightened.
    shared = next(f for f in setup.controller.fixtures if isinstance(f, VirtualRCM))
    rcm = VirtualRCM(shared.point, shared.radius, sides=shared.sides, safety_margin=shared.safety_margin)
    ctl = make_controller(replace=(rcm,))
    state = _settled(setup, ctl)
    target = state.tip + np.array([3e-3, 0.0, 0.0])
    agree(ctl, state, target)
    tighter = rcm.replace(radius=0.9 * rcm.radius)
    ctl.update(max_tip_step=5e-4, max_backtracks=3, pull_back=0.25,
               fixtures=[tighter if f is rcm else f for f in ctl.fixtures])
    assert ctl.fast_path == "compiled"
    res = agree(ctl, state, target)
    assert np.linalg.norm(res.state.tip - state.tip) < 6e-4
    with pytest.raises(ValueError):
        rcm.point[0] = 1.0  # parameters' arrays are read-only
    with pytest.raises(ImmutableError, match=r"replace"):
        rcm.radius = 1.0  # parameters are immutable values


# ------------------------------------------------- Python fixtures on the fast path
class _Ball(Fixture):
    """A fixture written in Python only: the tip stays within ``radius`` of ``centre``,
    linearised as one row; it counts its calls."""

    def __init__(self, centre, radius, name="ball"):
        self.centre = np.asarray(centre, dtype=float)
        self.radius = float(radius)
        self.name = name
        self._calls = [0, 0]

    def constraint(self, state, ctx):
        self._calls[0] += 1
        d = state.tip - self.centre
        n = d / max(float(np.linalg.norm(d)), 1e-12)
        return Constraint(self.name, (n @ state.tip_jacobian)[None, :],
                          np.array([self.radius - 1e-4 - float(np.linalg.norm(d))]))

    def margin(self, state):
        self._calls[1] += 1
        return self.radius - float(np.linalg.norm(state.tip - self.centre))


class _SlimRCM(VirtualRCM):
    """A built-in fixture with a changed margin: its rows stay the kernel's."""

    def margin(self, state):
        return super().margin(state) - 1e-4


class _Centre(ShaftCenteringTask):
    """A task subclass: its residual runs through Python."""

    def residual(self, state):
        R, s = super().residual(state)
        return 0.5 * R, 0.5 * s


def test_a_fixture_defined_in_a_test_runs_on_the_fast_path(setup, make_controller):
    ctl0 = make_controller()
    state = _settled(setup, ctl0)
    ball = _Ball(state.tip, 4e-3)
    ctl = make_controller(add=[ball])
    assert ctl.fast_path == "compiled"
    ref = Reference(setup.path_world, setup.speed * 4)
    before = ctl._kernel.compiled_steps
    tally = Tally()
    for k in range(120):
        state = agree(ctl, state, ref.at((k + 1) * ctl.dt), tally=tally, expect_compiled=None).state
    print(f"\nPython fixture: {tally}")
    assert ctl._kernel.compiled_steps - before == tally.compiled >= 100
    assert ball._calls[0] >= 2 * tally.compiled  # its rows, on both paths
    assert ball._calls[1] >= 2 * tally.compiled  # its margins, in both exact checks
    assert any(isinstance(k, kernel.PythonFixture) for k in ctl._kernel.fixture_kernels)


def test_overridden_built_ins_and_python_tasks_run_on_the_fast_path(setup, make_controller):
    rcm = next(f for f in setup.controller.fixtures if isinstance(f, VirtualRCM))
    slim = _SlimRCM(rcm.point, rcm.radius, name=rcm.name)
    ctl = make_controller(replace=[slim], tasks=[_Centre(rcm.point)])
    assert ctl.fast_path == "compiled"
    kinds = [type(k).__name__ for k in ctl._kernel.fixture_kernels]
    assert kinds[[f.name for f in ctl.fixtures].index(rcm.name)] == "PythonFixture"
    assert [type(t).__name__ for t in ctl._kernel.task_kernels] == ["PythonTask"]
    state, tally = _settled(setup, ctl, steps=40), Tally()
    for _ in range(40):
        target = state.tip + np.array([2e-4, -1e-4, 5e-5])
        state = agree(ctl, state, target, tally=tally, expect_compiled=None).state
    assert tally.compiled >= 35


# ---------------------------------------------- the kernel file, run as Python
def _kernel_as_python():
    """kernel.py executed as plain Python with the no-Cython shim (as an install without
    Cython runs it), under another module name."""
    path = kernel.__file__.rsplit("/", 1)[0] + "/kernel.py"
    spec = importlib.util.spec_from_file_location("rcmsnake.control._kernel_as_python", path)
    module = importlib.util.module_from_spec(spec)
    saved = sys.modules.get("cython")
    sys.modules["cython"] = None  # `import cython` fails: the shim is used
    try:
        spec.loader.exec_module(module)
    finally:
        if saved is None:
            sys.modules.pop("cython", None)
        else:
            sys.modules["cython"] = saved
    assert not module.COMPILED
    return module


@pytest.mark.parametrize("model", ["bernstein", "constant-curvature"])
def test_the_kernel_file_as_python_gives_the_compiled_bits(setup, model):
    """Kinematics, every built-in fixture's rows and margin and the objective, from the
    extension and from its source file run as Python: equal bit for bit."""
    py = _kernel_as_python()
    sdm = SDMModel.default() if model == "bernstein" else ConstantCurvatureSDM()
    robot = CoupledRobot(setup.robot.arm, sdm, roll=0.2)
    params = py.RobotParams(*robot._params.__reduce__()[1])
    st0 = robot.state(setup.q0)
    point = st0.axis_point + 0.25 * st0.axis
    n = np.cross(st0.axis, [0.0, 0.0, 1.0])
    fixtures = [VirtualRCM(point, 5e-3, sides=12), InsertionLimits(point, 0.02, 0.06),
                ShaftConeFixture(st0.axis + [0.05, 0.0, 0.0], math.radians(25)),
                PlaneFixture(st0.snake_base - 0.01 * n, n, body="snake_base"),
                PlaneFixture(st0.tip + 0.004 * n, -n, name="tip_wall"),
                *setup.controller.fixtures[2:]]
    # each kernel and its twin of the Python module, from the same constructor arguments
    twins = [(f._kernel, getattr(py, type(f._kernel).__name__)(*f._kernel.__reduce__()[1]))
             for f in fixtures]
    centre_c = kernel.CenteringKernel(point, 0.3)
    centre_p = py.CenteringKernel(point, 0.3)
    w2 = np.diag(np.linspace(1e-5, 4e-4, 7))
    lo, hi = sdm.cable_range
    rng = np.random.default_rng(20)
    for _ in range(60):
        q = setup.q0 + np.r_[rng.normal(size=6) * 0.05, 0.0]
        q[6] = rng.uniform(lo, hi)
        a = robot.state(q)
        b = params.state(q, py.RobotState)
        for name in STATE_FIELDS:
            assert getattr(a, name).tolist() == getattr(b, name).tolist(), name
        assert a.axis_jacobian().tolist() == b.axis_jacobian().tolist()
        for k_c, k_p in twins:
            x, y = kernel.block(k_c, a, 0.008), py.block(k_p, b, 0.008)
            assert x[0] == y[0] and x[1].tolist() == y[1].tolist() and x[2].tolist() == y[2].tolist()
            if x[0] > 0:
                assert kernel.block_keys(k_c, x[0]).tolist() == py.block_keys(k_p, y[0]).tolist()
            assert k_c.margin(a) == k_p.margin(b)
        dx = rng.normal(size=3) * 1e-3
        P1, c1 = kernel.objective(a, dx, w2, [centre_c])
        P2, c2 = py.objective(b, dx, w2, [centre_p])
        assert P1.tolist() == P2.tolist() and c1.tolist() == c2.tolist()
