"""The compiled step agrees with the Python path; whatever it does not cover falls back.

Every comparison runs both paths on the same input, in the same process: ``controller.step``
(compiled where covered) against ``controller._step_python`` (the reference). They must agree
exactly on ``dq`` (to 1e-12; bit for bit while ``compiled.formulas_exact()``), the status, the
halvings, the message and the new state (its kinematics bit for bit, for both SDM models;
``tests/test_compiled_hardening.py``); the compiled path must really have run (a
:class:`CompiledStepResult`), and a fallback really have fallen back. Bit identity holds
within one process only: the C step reproduces the rounding of the numpy kernels that the
same process selected for its CPU; nothing here compares with numbers made on another machine.

The module skips (with the reason) when the compiled step is not built or is switched off
with ``RCMSNAKE_FAST=0``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rcmsnake.control import compiled
from rcmsnake.control.compiled import CompiledStepResult, KernelState
from rcmsnake.control.controller import StepResult, StepStatus
from rcmsnake.control.fixtures import (
    Constraint,
    Fixture,
    InsertionLimits,
    PlaneFixture,
    ShaftConeFixture,
    VirtualRCM,
    insertion_depth,
    rcm_distance,
)
from rcmsnake.control.tasks import ShaftCenteringTask
from rcmsnake.errors import ImmutableError, InputError
from rcmsnake.kinematics.robot import CoupledRobot
from rcmsnake.kinematics.sdm import ConstantCurvatureSDM
from rcmsnake.planning.paths import Reference

# Every test here compares the compiled step with the Python path, so none has a meaning
# without it: skip (CI separately fails when the extension was not built; see .ci/run).
pytestmark = [
    pytest.mark.skipif(not compiled.available(), reason="compiled extension not built (no C compiler at "
                       "install): every step runs on the Python path"),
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
    """Step both paths from ``state``; assert they agree; return the controller's result.
    ``expect_compiled``: whether the step must have run compiled (None: either)."""
    fast = ctl.step(state, target, tip=tip)
    ref = ctl._step_python(state, target, tip=tip)
    if expect_compiled is not None:
        assert isinstance(fast, CompiledStepResult) is expect_compiled, (fast.status, fast.message)
    np.testing.assert_allclose(fast.dq, ref.dq, rtol=0, atol=1e-12)
    if compiled.formulas_exact():  # bit for bit while numpy's product rounding is reproduced
        assert fast.dq.tolist() == ref.dq.tolist()
    np.testing.assert_array_equal(fast.q, ref.q)
    assert fast.status is ref.status
    assert fast.backtracks == ref.backtracks
    assert fast.message == ref.message
    assert fast.violated == ref.violated and fast.conflicting == ref.conflicting
    assert fast.tip_error == pytest.approx(ref.tip_error, rel=1e-15, abs=1e-18)
    for name in STATE_FIELDS:
        np.testing.assert_array_equal(getattr(fast.state, name), getattr(ref.state, name), err_msg=name)
    if not fast.held:
        assert fast.state.cached_margins(ctl.fixtures) == ref.state.cached_margins(ctl.fixtures)
    if tally is not None:
        tally.compiled += isinstance(fast, CompiledStepResult)
        tally.statuses[fast.status.value] = tally.statuses.get(fast.status.value, 0) + 1
        tally.halvings += fast.backtracks > 0
        if not fast.held and (ref.problem.h < ref.problem.h_hold).any():
            tally.pull_backs += 1
    return fast


def _settled(setup, ctl, steps=150):
    state = setup.robot.state(setup.q0)
    for _ in range(steps):
        state = ctl.step(state, setup.path_world[0]).state
    return state


def test_the_compiled_step_is_built_and_used(setup):
    assert compiled.available() and compiled.enabled()
    assert setup.controller.fast_path == "compiled"
    assert compiled.daqp_mode() == "c-api"  # the installed daqp's C API passed the checks
    assert compiled.formulas_exact()  # numpy's rounding is reproduced on this machine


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
class _Tether(Fixture):
    def __init__(self, centre, radius):
        self.centre, self.radius, self.name = np.asarray(centre, float), radius, "tether"

    def constraint(self, state, ctx):
        return Constraint(self.name, np.zeros((1, 7)), np.array([1.0]))

    def margin(self, state):
        return self.radius - float(np.linalg.norm(state.tip - self.centre))


class _MyRCM(VirtualRCM):
    """A subclass may change a margin: it is not the built-in fixture."""


class _Task(ShaftCenteringTask):
    pass


def _python_everywhere(ctl, setup, reason_part):
    assert reason_part in ctl.fast_path, ctl.fast_path
    state = setup.robot.state(setup.q0)
    target = setup.robot.tip_position(setup.q0) + np.array([1e-3, 0.0, 0.0])
    res = agree(ctl, state, target, expect_compiled=False)
    assert type(res) is StepResult


def test_unsupported_set_ups_run_on_the_python_path(setup, make_controller):
    tip = setup.robot.tip_position(setup.q0)
    rcm = next(f for f in setup.controller.fixtures if isinstance(f, VirtualRCM))
    _python_everywhere(make_controller(add=[_Tether(tip, 1.0)]), setup, "fixture 'tether'")
    _python_everywhere(make_controller(replace=[_MyRCM(rcm.point, rcm.radius, name=rcm.name)]),
                       setup, "_MyRCM")
    _python_everywhere(make_controller(tasks=[_Task(rcm.point)]), setup, "task of type _Task")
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


def test_kernel_states_are_robot_states(setup, make_controller):
    ctl = make_controller()
    state = _settled(setup, ctl)
    assert type(state) is KernelState
    ref = setup.robot.state(state.q.copy())
    for name in STATE_FIELDS:
        np.testing.assert_array_equal(getattr(state, name), getattr(ref, name))
        assert not getattr(state, name).flags.writeable
    np.testing.assert_array_equal(state.flange, ref.flange)
    np.testing.assert_array_equal(state.axis_jacobian(), ref.axis_jacobian())
    point = setup.hole.origin
    for a, b in zip(state.closest_point(point), ref.closest_point(point)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(state.depth_jacobian(point), ref.depth_jacobian(point))
    assert rcm_distance(state, point) == rcm_distance(ref, point)
    assert insertion_depth(state, point) == insertion_depth(ref, point)
    assert state.cached_margins(ctl.fixtures) == tuple(f.margin(ref) for f in ctl.fixtures)
    assert state.cached_margins(tuple(ctl.fixtures)[:2]) is None
    with pytest.raises(TypeError):
        KernelState(setup.robot, state.q)
    import copy
    import pickle

    for clone in (pickle.loads(pickle.dumps(state)), copy.deepcopy(state), copy.copy(state)):
        assert type(clone) is type(ref)
        for name in STATE_FIELDS:
            np.testing.assert_array_equal(getattr(clone, name), getattr(ref, name))
        np.testing.assert_array_equal(clone.closest_point(point)[2], ref.closest_point(point)[2])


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
        rcm.point[0] = 1.0  # packed arrays are read-only
    with pytest.raises(ImmutableError, match=r"replace"):
        rcm.radius = 1.0  # parameters are immutable values


def test_daqp_through_its_python_api_gives_the_same_steps(setup, make_controller):
    ctl = make_controller()
    state = _settled(setup, ctl)
    kernel, _ = compiled.pack(ctl)
    spec = compiled._pack_robot(ctl.robot)
    assert kernel.direct
    from rcmsnake.control import _compiled

    specs = [(compiled._KINDS[k], rows, params, compiled._rcm_formulas(rows) if k == "rcm" else ())
             for k, rows, params in (f._pack(ctl._ctx) for f in ctl.fixtures)]
    objective = (ctl._w2.ravel().tolist(), ctl.task.max_step,
                 [(0, t.point.tolist(), None, t.gain) for t in ctl.tasks],
                 ctl.pull_back, ctl.max_backtracks, 1e-12, 1e-9, 1e-4)
    via_python = _compiled.Kernel(spec, specs, objective, compiled._objective_formulas(), ctl.fixtures, False)
    assert not via_python.direct
    ref = Reference(setup.path_world, setup.speed * 4)
    for k in range(200):
        target = ref.at((k + 1) * ctl.dt)
        a = kernel.step(ctl, state, target, None)
        b = via_python.step(ctl, state, target, None)
        assert a.dq.tolist() == b.dq.tolist() and a.status is b.status
        state = a.state


def test_a_failed_daqp_check_falls_back_to_its_python_api(setup, make_controller, monkeypatch):
    ctl = make_controller()
    state = _settled(setup, ctl)
    target = state.tip + np.array([1e-3, 0.0, 0.0])
    try:
        monkeypatch.setattr(compiled, "_settings_match", lambda *args: False)
        assert not compiled._probe_daqp()  # unbound: kernels now call daqp.solve
        kernel, _ = compiled.pack(ctl)
        assert not kernel.direct
        a = kernel.step(ctl, state, target, None)
        assert a.dq.tolist() == ctl._step_python(state, target).dq.tolist()
    finally:
        monkeypatch.undo()
        assert compiled._probe_daqp()  # bound again for the other tests
    assert compiled.pack(ctl)[0].direct


def test_an_unchecked_daqp_release_is_probed_in_a_child_process(monkeypatch, tmp_path):
    monkeypatch.setenv("RCMSNAKE_CACHE", str(tmp_path))  # no verdict cached yet
    monkeypatch.setattr(compiled, "_CHECKED_RELEASES", frozenset())
    calls = []
    real_run = compiled.subprocess.run

    def run(*args, **kwargs):
        calls.append(args)
        return real_run(*args, **kwargs)

    monkeypatch.setattr(compiled.subprocess, "run", run)
    assert compiled._bind_daqp() == "c-api"
    assert len(calls) == 1


def test_compiled_state_function_and_geometry(setup, sdm):
    from rcmsnake.calibration.fit import read_calibration_csv
    from rcmsnake.simulation.plants import DataSDM

    robot = setup.robot
    rng = np.random.default_rng(4)
    f = compiled.state_function(robot, measured=True)
    from importlib import resources

    with resources.as_file(resources.files("rcmsnake") / "data/sdm_calibration.csv") as p:
        data_robot = CoupledRobot(robot.arm, DataSDM(read_calibration_csv(p)), robot.tool_length)
    g = compiled.state_function(data_robot)
    cone = next(x for x in setup.controller.fixtures if isinstance(x, ShaftConeFixture))
    for _ in range(20):
        q = setup.q0 + rng.normal(size=7) * 0.02
        q[6] = rng.uniform(0.0, 0.007)
        for fn, rob, measured in ((f, robot, True), (g, data_robot, False)):
            a, b = fn(q), rob.state(q, measured=measured)
            assert type(a) is KernelState
            for name in STATE_FIELDS:
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
            target = q[:3] * 0.0 + setup.path_world[0]
            point = setup.hole.origin
            assert compiled.geometry(a, target, point, cone.hole_axis) == (
                float(np.linalg.norm(b.tip - target)), rcm_distance(b, point), insertion_depth(b, point),
                cone.angle(b))
    bad = setup.q0.copy()
    bad[6] = 0.02
    with pytest.raises(Exception, match="calibrated range"):
        f(bad)


def test_csv_blocks_are_written_as_the_csv_module_writes_them(tmp_path):
    import csv

    from rcmsnake.simulation.recorders import COLUMNS, TrajectoryCsv

    rng = np.random.default_rng(11)
    specials = [0.0, -0.0, math.inf, -math.inf, math.nan, 1e-300, 5e-324, 1.7976931348623157e308,
                123456789.0, 0.1, 1e-5, np.float64(2.0) / 3.0]
    rows = [tuple(rng.normal(size=16) * 10.0 ** rng.uniform(-12, 12, 16)) + ("ok",) for _ in range(200)]
    rows += [tuple(specials + [1.0] * 4) + ("scaled+sensor_rejected",),
             tuple([1.0] * 16) + ('odd,"status"',)]  # one csv must quote: the Python fallback

    class Rec:
        def __init__(self, row):
            self.row = row

    path = tmp_path / "t.csv"
    log = TrajectoryCsv(path, block=64)
    for row in rows:
        log.record(Rec(row))
    log.close()
    expected = tmp_path / "e.csv"
    with open(expected, "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(COLUMNS)
        for row in rows:
            writer.writerow([f"{v:.9g}" if isinstance(v, float) else v for v in row])
    assert path.read_bytes() == expected.read_bytes()
    assert compiled.csv_block(rows[:-1]) is not None and compiled.csv_block(rows[-1:]) is None


def test_hand_made_kernel_objects_raise_instead_of_crashing(setup, make_controller):
    from rcmsnake.control import _compiled

    ctl = make_controller()
    tip = setup.robot.tip_position(setup.q0)
    hollow = KernelState.__new__(KernelState)  # no kernel quantities behind it
    with pytest.raises(AttributeError):
        ctl.step(hollow, tip)
    with pytest.raises(TypeError):
        compiled.geometry(hollow, tip, tip, None)
    with pytest.raises(RuntimeError):
        _compiled.Kernel.__new__(_compiled.Kernel).step(ctl, setup.q0, tip, None)
    kernel, _ = compiled.pack(ctl)
    with pytest.raises(RuntimeError):
        kernel.__init__(*[None] * 6)
