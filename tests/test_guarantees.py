"""The guarantees hold in every set-up the API allows (issue 19 items 2-4, issue 18 items
8/13/14): immutable parameters changed through ``Controller.update``, the SDM's own cable
range always guarded, every backend answer checked, stale margins impossible.

Each test runs on the compiled step and on the Python path (``step_path``).
"""

from __future__ import annotations

import copy
import math
import os
import pickle

import numpy as np
import pytest

from rcmsnake.control.controller import CABLE_GUARD, EXACT_TOLERANCE, Controller, StepResult, StepStatus
from rcmsnake.control.fixtures import (
    CableLimits,
    InsertionLimits,
    JointPositionLimits,
    JointVelocityLimits,
    ShaftConeFixture,
    VirtualRCM,
    insertion_depth,
    rcm_distance,
)
from rcmsnake.control.solvers import QPSolution, get_solver
from rcmsnake.control.tasks import PostureTask, ShaftCenteringTask
from rcmsnake.errors import ImmutableError, InputError

pytestmark = pytest.mark.usefixtures("step_path")

# Episodes of the random property run; RCMSNAKE_GUARANTEE_EPISODES=500 for a long audit.
EPISODES = int(os.environ.get("RCMSNAKE_GUARANTEE_EPISODES", "10"))


def _settled(setup, ctl, steps=120):
    state = setup.robot.state(setup.q0)
    for _ in range(steps):
        state = ctl.step(state, setup.path_world[0]).state
    return state


def _fixture(ctl, kind):
    return next(f for f in ctl.fixtures if type(f) is kind)


def _swap(ctl, old, new):
    return [new if f is old else f for f in ctl.fixtures]


def _keeps_every_limit(ctl, before, res):
    """The hard guarantee of one step, against the controller's current fixtures."""
    for f in ctl.fixtures:
        m0, m1 = f.margin(before), f.margin(res.state)
        assert m1 >= min(-EXACT_TOLERANCE, m0), (f.name, m0, m1, res.status)
    speeds = _fixture(ctl, JointVelocityLimits).speeds
    assert np.all(np.abs(res.dq) <= speeds * ctl.dt * (1 + 1e-12) + 1e-15), res.status


# ------------------------------------------------------------ immutable parameters
@pytest.mark.parametrize("what, assign", [
    ("Controller.dt", lambda ctl: setattr(ctl, "dt", 1e-3)),
    ("Controller.fixtures", lambda ctl: setattr(ctl, "fixtures", list(ctl.fixtures))),
    ("Controller.tasks", lambda ctl: setattr(ctl, "tasks", ())),
    ("Controller.max_backtracks", lambda ctl: setattr(ctl, "max_backtracks", 2)),
    ("JointVelocityLimits.speeds", lambda ctl: setattr(_fixture(ctl, JointVelocityLimits), "speeds", 1.0)),
    ("JointPositionLimits.q_min", lambda ctl: setattr(_fixture(ctl, JointPositionLimits), "q_min", 0.0)),
    ("JointPositionLimits.q_max", lambda ctl: setattr(_fixture(ctl, JointPositionLimits), "q_max", 0.0)),
    ("CableLimits.hi", lambda ctl: setattr(_fixture(ctl, CableLimits), "hi", 1e-3)),
    ("VirtualRCM.radius", lambda ctl: setattr(_fixture(ctl, VirtualRCM), "radius", 1e-3)),
    ("InsertionLimits.max_depth", lambda ctl: setattr(_fixture(ctl, InsertionLimits), "max_depth", 1e-3)),
    ("ShaftConeFixture.max_angle", lambda ctl: setattr(_fixture(ctl, ShaftConeFixture), "max_angle", 0.1)),
    ("ShaftCenteringTask.gain", lambda ctl: setattr(ctl.tasks[0], "gain", 1.0)),
    ("TipPositionTask.max_step", lambda ctl: setattr(ctl.task, "max_step", 1e-4)),
    ("CoupledRobot.tool_length", lambda ctl: setattr(ctl.robot, "tool_length", 0.2)),
])
def test_assigning_a_parameter_raises_and_names_the_documented_way(make_controller, what, assign):
    ctl = make_controller()
    with pytest.raises(ImmutableError, match=r"update\(|replace\(") as info:
        assign(ctl)
    assert what in str(info.value)
    assert isinstance(info.value, AttributeError)


def _changes(ctl, state):
    """Each assignable limit, tightened around ``state`` so that the next step feels it."""
    vel, pos = _fixture(ctl, JointVelocityLimits), _fixture(ctl, JointPositionLimits)
    cable, rcm = _fixture(ctl, CableLimits), _fixture(ctl, VirtualRCM)
    ins, cone = _fixture(ctl, InsertionLimits), _fixture(ctl, ShaftConeFixture)
    q = state.q
    depth = insertion_depth(state, ins.point)
    return {
        "dt": dict(dt=ctl.dt / 8),
        "speeds": dict(fixtures=_swap(ctl, vel, vel.replace(scale=0.5))),
        "q_max": dict(fixtures=_swap(ctl, pos, pos.replace(q_max=q[:6] + 2e-4))),
        "q_min": dict(fixtures=_swap(ctl, pos, pos.replace(q_min=q[:6] - 2e-4))),
        "cable": dict(fixtures=_swap(ctl, cable, cable.replace(hi=q[6] + 2e-6))),
        "rcm_radius": dict(fixtures=_swap(ctl, rcm, rcm.replace(
            radius=rcm_distance(state, rcm.point) + 2e-4, safety_margin=1e-4))),
        "insertion": dict(fixtures=_swap(ctl, ins, ins.replace(max_depth=depth + 2e-4,
                                                                 safety_margin=5e-5))),
        "cone": dict(fixtures=_swap(ctl, cone, cone.replace(
            max_angle=cone.angle(state) + 2e-4, safety_margin=5e-5))),
    }


@pytest.mark.parametrize("name", ["dt", "speeds", "q_max", "q_min", "cable", "rcm_radius",
                                  "insertion", "cone"])
def test_update_takes_effect_from_the_next_step_as_a_new_controller_would(setup, make_controller, name):
    ctl = make_controller()
    state = _settled(setup, ctl)
    targets = [state.tip + np.array(d) for d in ((4e-3, 1e-3, 0.0), (-4e-3, 0.0, 2e-3),
                                                    (0.0, -4e-3, -2e-3))]
    before = [ctl.step(state, t) for t in targets]
    changes = _changes(ctl, state)[name]
    ctl.update(**changes)
    fresh = make_controller(**changes)
    felt = False
    for target, old in zip(targets, before):
        s = state
        for _ in range(5):  # a few steps on the new limit
            res, ref = ctl.step(s, target), fresh.step(s, target)
            assert res.status is ref.status, (res.message, ref.message)
            np.testing.assert_allclose(res.dq, ref.dq, rtol=0, atol=1e-12)
            _keeps_every_limit(ctl, s, res)
            s = res.state
        felt |= not np.allclose(ctl.step(state, target).dq, old.dq, rtol=0, atol=1e-12)
    assert felt, "the changed limit never changed a step"


def test_update_of_dt_bounds_the_speed_by_the_new_period(setup, make_controller):
    ctl = make_controller()
    state = _settled(setup, ctl)
    far = state.tip + np.array([0.02, 0.0, 0.0])
    speeds = _fixture(ctl, JointVelocityLimits).speeds
    ctl.update(dt=1e-3)
    assert ctl.dt == 1e-3
    for _ in range(20):
        res = ctl.step(state, far)
        assert np.all(np.abs(res.dq) <= speeds * 1e-3 * (1 + 1e-12))
        state = res.state


def test_update_refuses_unknown_and_invalid_parameters_and_changes_nothing(make_controller):
    ctl = make_controller()
    fixtures, dt = ctl.fixtures, ctl.dt
    with pytest.raises(InputError, match="no parameter 'speed'"):
        ctl.update(speed=1.0)
    with pytest.raises(InputError, match="dt"):
        ctl.update(dt=-1.0)
    with pytest.raises(InputError, match="unique"):
        ctl.update(fixtures=[*fixtures, fixtures[0]])
    assert ctl.fixtures is fixtures and ctl.dt == dt
    with pytest.raises(InputError, match="no parameter 'radiu'"):
        _fixture(ctl, VirtualRCM).replace(radiu=1.0)
    with pytest.raises(InputError, match="RCM safety margin"):
        _fixture(ctl, VirtualRCM).replace(radius=1e-5)  # validated like the constructor


def test_fixtures_and_tasks_are_accepted_as_lists(setup, make_controller):
    ctl = make_controller()
    as_list = Controller(setup.robot, list(ctl.fixtures), dt=ctl.dt, tasks=list(ctl.tasks))
    assert isinstance(as_list.fixtures, tuple) and isinstance(as_list.tasks, tuple)
    as_list.update(fixtures=list(ctl.fixtures), tasks=[ShaftCenteringTask(ctl.tasks[0].point)])
    assert isinstance(as_list.fixtures, tuple) and isinstance(as_list.tasks, tuple)
    with pytest.raises(InputError, match="list or tuple"):
        Controller(setup.robot, "rcm")
    with pytest.raises(InputError, match="list or tuple"):
        Controller(setup.robot, 3)


def test_a_replaced_backend_survives_update_and_is_dropped_with_a_new_solver(make_controller):
    ctl = make_controller()
    own = get_solver("daqp")
    ctl.backend = own
    assert ctl.fast_path != "compiled"  # a replaced backend runs on the Python path
    ctl.update(dt=1e-3)
    assert ctl.backend is own
    ctl.update(solver="daqp")
    assert ctl.backend is not own


def test_posture_target_stays_settable(make_controller):
    posture = PostureTask()
    posture.set_target(np.zeros(7))
    assert posture.target is not None
    with pytest.raises(ImmutableError):
        posture.weights = np.ones(7)


# ------------------------------------------------ stale margins (issue 18, finding 13)
def test_a_changed_fixture_is_seen_when_stepping_from_result_state(setup, make_controller):
    """The documented reuse of ``result.state`` after update(): the state's cached margins
    were for the old fixtures and must not be read for the new ones."""
    ctl = make_controller()
    state = _settled(setup, ctl)
    res = ctl.step(state, state.tip + np.array([1e-3, 0.0, 0.0]))
    rcm = _fixture(ctl, VirtualRCM)
    d = rcm_distance(res.state, rcm.point)
    # now the shaft is outside the new cylinder: the next step must recover
    ctl.update(fixtures=_swap(ctl, rcm, rcm.replace(radius=0.5 * d, safety_margin=0.1 * d)))
    state, statuses = res.state, []
    for _ in range(60):
        res = ctl.step(state, state.tip)
        statuses.append(res.status)
        state = res.state
    assert statuses[0] is StepStatus.RECOVERY, statuses[:3]
    assert _fixture(ctl, VirtualRCM).margin(state) >= -EXACT_TOLERANCE
    assert not all(s in (StepStatus.INFEASIBLE, StepStatus.SOLVER_FAILED) for s in statuses[-10:])


# ------------------------------------------------- the SDM's own cable range (19.2)
def _unguarded(setup, make_controller):
    """The default set-up without its CableLimits fixture."""
    return make_controller(fixtures=[f for f in setup.controller.fixtures
                                     if not isinstance(f, CableLimits)])


def test_without_cable_limits_the_controller_guards_the_calibrated_range(setup, make_controller):
    ctl = _unguarded(setup, make_controller)
    guard = ctl.fixtures[-1]
    assert guard.name == CABLE_GUARD and isinstance(guard, CableLimits)
    assert (guard.lo, guard.hi) == setup.robot.sdm.cable_range
    assert sum(isinstance(f, CableLimits) for f in make_controller().fixtures) == 1  # given: kept
    clash = _fixture(ctl, VirtualRCM).replace(name=CABLE_GUARD)
    with pytest.raises(InputError, match="guard of the SDM's cable range"):
        make_controller(fixtures=[clash])


@pytest.mark.parametrize("side", ["lo", "hi"])
def test_a_cable_reading_outside_the_range_recovers_inside(setup, make_controller, side):
    ctl = _unguarded(setup, make_controller)
    lo, hi = setup.robot.sdm.cable_range
    q = setup.q0.copy()
    q[6] = lo - 5e-6 if side == "lo" else hi + 5e-6
    state = setup.robot.state(q, measured=True)
    target = state.tip + np.array([1e-3, -1e-3, 0.0])
    worst = 0.0
    for _ in range(80):
        res = ctl.step(state, target)
        assert not res.held, res.message
        cable = float(res.state.q[6])
        worst = max(worst, lo - cable, cable - hi)
        state = res.state
    assert worst <= 5e-6  # never further out than the reading
    assert lo - EXACT_TOLERANCE <= float(state.q[6]) <= hi + EXACT_TOLERANCE  # back inside


def test_driving_the_cable_at_its_limit_never_leaves_the_range(setup, make_controller):
    ctl = _unguarded(setup, make_controller)
    lo, hi = setup.robot.sdm.cable_range
    state = _settled(setup, ctl)
    rng = np.random.default_rng(3)
    for _ in range(150):
        target = state.tip + rng.normal(size=3) * 3e-3
        res = ctl.step(state, target)
        assert lo - 1e-12 <= float(res.state.q[6]) <= hi + 1e-12, res.status
        state = res.state


# ---------------------------------------------- every backend answer checked (19.4)
class _Bad:
    """The real backend, but the answer to call number ``k`` is ``answer`` (or raised)."""

    def __init__(self, k, answer):
        self.k, self.answer, self.calls, self.real = k, answer, 0, get_solver("daqp")

    def __call__(self, P, c, G, h, lb, ub):
        self.calls += 1
        if self.calls - 1 == self.k:
            if isinstance(self.answer, BaseException):
                raise self.answer
            return self.answer
        return self.real(P, c, G, h, lb, ub)


_ANSWERS = {
    "short": QPSolution(np.zeros(6), True, "optimal", 1e-5),
    "column": QPSolution(np.zeros((7, 1)), True, "optimal", 1e-5),
    "nan": QPSolution(np.full(7, np.nan), True, "optimal", 1e-5),
    "none_x": QPSolution(None, True, "optimal", 1e-5),
    "text_x": QPSolution("seven", True, "optimal", 1e-5),
    "list_x": QPSolution([0.0] * 7, True, "optimal", 1e-5),
    "array_found": QPSolution(np.zeros(7), np.ones(2, dtype=bool), "optimal", 1e-5),
    "nan_time": QPSolution(np.zeros(7), True, "optimal", math.nan),
    "not_a_solution": None,
    "tuple": (np.zeros(7), True),
    "raises": ValueError("broken backend"),
}


def _backend_cases(setup, make_controller):
    """(controller factory, state, target) of each kind of QP a step solves: tracking, the
    hold fallback after a failed pull-back solve, recovery, the per-fixture solves that
    name conflicts, and the interior step at a zero-margin RCM."""
    ctl = make_controller()
    state = _settled(setup, ctl)
    cases = {"track": (make_controller, state, state.tip + np.array([2e-3, 0, 0]))}
    q = setup.q0.copy()
    q[6] = -5e-6  # a cable reading outside its range
    out = setup.robot.state(q, measured=True)
    cases["recovery"] = (make_controller, out, out.tip)
    vel = _fixture(ctl, JointVelocityLimits)
    crawl = vel.replace(cable_speed=1e-12)  # too slow to reduce the excess: conflicts named
    cases["conflict"] = (lambda: make_controller(replace=(crawl,)), out, out.tip)
    rcm = _fixture(ctl, VirtualRCM)
    zero = rcm.replace(safety_margin=0.0)
    z = make_controller(replace=(zero,), tasks=())
    s = setup.robot.state(setup.q0)
    side = np.cross(s.axis, (0.0, 1.0, 0.0))
    target = s.tip + 0.05 * side / np.linalg.norm(side)
    for _ in range(300):
        res = z.step(s, target)
        if res.status is StepStatus.INTERIOR:
            break
        s = res.state
    cases["interior"] = (lambda: make_controller(replace=(zero,), tasks=()), s, target)
    # a triangle inside the circle the shaft is on: rows outside, the exact margin not
    triangle = rcm.replace(sides=3, safety_margin=0.0, radius=rcm_distance(s, rcm.point) * 1.0005)
    cases["pull_back"] = (lambda: make_controller(replace=(triangle,)), s, s.tip)
    return cases


def test_no_backend_answer_escapes_step_at_any_qp(setup, make_controller):
    cases = _backend_cases(setup, make_controller)
    expected = {"track": StepStatus.OK, "recovery": StepStatus.RECOVERY,
                "conflict": StepStatus.INFEASIBLE, "interior": StepStatus.INTERIOR,
                "pull_back": StepStatus.OK}
    statuses = set(StepStatus)
    for case, (make, state, target) in cases.items():
        counter = _Bad(-1, None)
        ctl = make()
        ctl.backend = counter
        res = ctl.step(state, target)
        assert counter.calls >= 1, case
        assert res.status is expected[case], (case, res.status, res.message)
        for k in range(counter.calls + 2):  # +2: the fallback solves a failure brings
            for name, answer in _ANSWERS.items():
                ctl = make()
                ctl.backend = _Bad(k, answer)
                res = ctl.step(state, target)  # never raises
                assert isinstance(res, StepResult) and res.status in statuses, (case, k, name)
                assert res.dq.shape == (7,) and np.isfinite(res.dq).all(), (case, k, name)
                if not res.held:
                    for f in ctl.fixtures:
                        assert f.margin(res.state) >= min(-EXACT_TOLERANCE, f.margin(state)), \
                            (case, k, name, f.name)


# -------------------------------------------- compiled results (issue 18, finding 14)
def test_step_results_pickle_and_deep_copy_with_their_problem(setup, make_controller):
    ctl = make_controller()
    state = _settled(setup, ctl)
    res = ctl.step(state, state.tip + np.array([1e-3, 0.0, 0.0]))
    for clone in (pickle.loads(pickle.dumps(res)), copy.deepcopy(res), copy.copy(res)):
        assert type(clone) is StepResult or type(clone) is type(res)
        np.testing.assert_array_equal(clone.dq, res.dq)
        assert clone.status is res.status and clone.message == res.message
        np.testing.assert_array_equal(clone.state.tip, res.state.tip)
        np.testing.assert_array_equal(clone.problem.P, res.problem.P)
        assert clone.active == res.active


def test_the_problem_is_built_from_the_step_as_it_was(setup, make_controller):
    """Arrays the caller changes afterwards, and a later update, do not reach a result's
    problem (it is built on first access on the compiled path)."""
    ctl = make_controller()
    state = _settled(setup, ctl)
    target = state.tip + np.array([1e-3, 0.0, 0.0])
    tip = state.tip.copy()
    res = ctl.step(state, target, tip=tip)
    expected = ctl._step_python(state, target.copy(), tip=tip.copy()).problem
    target[:] = 0.0
    tip[:] = 0.0
    rcm = _fixture(ctl, VirtualRCM)
    ctl.update(dt=1e-3, fixtures=_swap(ctl, rcm, rcm.replace(radius=0.5 * rcm.radius)))
    problem = res.problem
    np.testing.assert_allclose(problem.target, expected.target, rtol=0, atol=0)
    np.testing.assert_allclose(problem.dx, expected.dx, rtol=0, atol=1e-15)
    np.testing.assert_allclose(problem.lb, expected.lb, rtol=0, atol=1e-15)
    np.testing.assert_allclose(problem.h, expected.h, rtol=0, atol=1e-12)
    assert problem.margins == pytest.approx(expected.margins, rel=0, abs=1e-15)


# ------------------------------------------------------------------ property run
def _tightened(f, state, rng):
    """A random changed copy of fixture ``f`` around ``state`` (often violated by it)."""
    if isinstance(f, VirtualRCM):
        r = max(rcm_distance(state, f.point), 1e-4) * rng.uniform(0.6, 1.6)
        return f.replace(radius=r, safety_margin=rng.uniform(0.0, 0.05) * r)
    if isinstance(f, InsertionLimits):
        depth = insertion_depth(state, f.point)
        return f.replace(max_depth=depth + rng.uniform(-5e-4, 2e-3), safety_margin=5e-5)
    if isinstance(f, ShaftConeFixture):
        return f.replace(max_angle=min(max(f.angle(state) + rng.uniform(-0.005, 0.05), 0.002), 1.5),
                         safety_margin=1e-4)
    if isinstance(f, JointPositionLimits):
        return f.replace(q_max=state.q[:6] + rng.uniform(-5e-4, 0.05, 6))
    if isinstance(f, CableLimits):
        lo, hi = f.lo, f.hi
        return f.replace(hi=min(max(float(state.q[6]) + rng.uniform(-5e-5, 1e-3), lo + 1e-4), hi))
    return f.replace(scale=rng.uniform(0.2, 1.0))  # JointVelocityLimits


def test_random_fixture_subsets_with_parameters_changed_mid_run_keep_every_limit(setup, make_controller):
    rng = np.random.default_rng(1901)
    base = setup.controller.fixtures
    changed = 0
    for episode in range(EPISODES):
        keep = [f for f in base if rng.random() < 0.7] or [base[0]]
        ctl = make_controller(fixtures=keep, dt=rng.uniform(2e-3, 1e-2))
        state = setup.robot.state(setup.q0)
        for k in range(36):
            if k == 18:  # one parameter changed mid-run: dt, or a random fixture tightened
                try:
                    if rng.random() < 0.25:
                        ctl.update(dt=rng.uniform(1e-3, 1e-2))
                    else:
                        old = ctl.fixtures[rng.integers(len(ctl.fixtures))]
                        ctl.update(fixtures=_swap(ctl, old, _tightened(old, state, rng)))
                    changed += 1
                except InputError:  # a random change the constructor refuses
                    pass
            target = state.tip + rng.normal(size=3) * 3e-3
            res = ctl.step(state, target)
            for f in ctl.fixtures:
                assert f.margin(res.state) >= min(-EXACT_TOLERANCE, f.margin(state)), (episode, k, f.name)
            vel = [f for f in ctl.fixtures if isinstance(f, JointVelocityLimits)]
            if vel:
                assert np.all(np.abs(res.dq) <= vel[0].speeds * ctl.dt * (1 + 1e-12) + 1e-15)
            lo, hi = setup.robot.sdm.cable_range
            assert lo - 1e-12 <= float(res.state.q[6]) <= hi + 1e-12 or res.held or \
                abs(float(res.state.q[6]) - np.clip(res.state.q[6], lo, hi)) <= \
                abs(float(state.q[6]) - np.clip(state.q[6], lo, hi))
            state = res.state
    assert changed >= 0.7 * EPISODES
