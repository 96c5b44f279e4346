"""Liveness at limits: a reachable target never leaves the robot held at a limit while a
safe step exists (issue 9, part 5).

The audit's case: with ``hole.safety_margin_mm = 0`` the RCM polygon touches the circle
of radius epsilon. Driven sideways without the centering task, the shaft reaches the
circle; there every tracking step fails the exact check after all halvings (the exact
margin curves outward), and before the interior step the robot held there for good,
~40 mm from its target, although moving the shaft slightly towards the hole centre
raises the margin with every limit kept.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rcmsnake.control.controller import EXACT_TOLERANCE, Controller, StepStatus
from rcmsnake.control.fixtures import (
    CableLimits,
    InsertionLimits,
    JointPositionLimits,
    JointVelocityLimits,
    ShaftConeFixture,
    VirtualRCM,
    insertion_depth,
)
from rcmsnake.control.solvers import QPSolution
from rcmsnake.scenario.schema import load_scenario

# Every test here runs on the compiled step and again on the Python path only.
pytestmark = pytest.mark.usefixtures("step_path")


@pytest.fixture(scope="module")
def zero_margin():
    """The default set-up with an RCM polygon of safety margin 0 and no centering task."""
    setup = load_scenario().with_overrides(hole={"safety_margin_mm": 0.0}).build()
    base = setup.controller
    ctl = Controller(setup.robot, base.fixtures, dt=base.dt, weights=base.weights,
                     max_tip_step=base.task.max_step, max_backtracks=base.max_backtracks, tasks=())
    return setup, ctl


def _sideways_target(setup, axis_dir):
    st0 = setup.robot.state(setup.q0)
    side = np.cross(st0.axis, axis_dir)
    return st0, st0.tip + 0.05 * side / np.linalg.norm(side)


def _safe_step_towards_centre(ctl, state):
    """The audit's probe: move the shaft axis a little towards the RCM centre (least motion
    through the arm, tip free). Returns the new state if it raises the RCM margin and keeps
    every fixture, else None."""
    rcm = next(f for f in ctl.fixtures if f.name == "rcm")
    closest, _, jac = state.closest_point(rcm.point)
    u = closest - rcm.point
    for scale in (1e-3, 1e-2, 1e-1):
        dq = np.linalg.lstsq(jac, -scale * u, rcond=None)[0]
        trial = ctl.robot.state(state.q + dq)
        margins = [f.margin(trial) for f in ctl.fixtures]
        if rcm.margin(trial) > rcm.margin(state) and min(margins) >= -EXACT_TOLERANCE:
            return trial
    return None


@pytest.mark.parametrize("axis_dir", [(0.0, 1.0, 0.0), (1.0, 0.0, 0.0)])
def test_no_long_hold_streak_at_the_rcm_limit_with_zero_margin(zero_margin, axis_dir):
    setup, ctl = zero_margin
    st0, target = _sideways_target(setup, axis_dir)
    state, streak, longest, interior = st0, 0, 0, 0
    for _ in range(300):
        res = ctl.step(state, target)
        for f, m0 in zip(ctl.fixtures, res.problem.margins):
            assert f.margin(res.state) >= min(-EXACT_TOLERANCE, m0), (f.name, res.status)
        if res.held:
            streak += 1
            longest = max(longest, streak)
            # Holding is allowed only where no safe step exists.
            assert _safe_step_towards_centre(ctl, state) is None, (
                f"held ({res.message}) although moving the shaft towards the hole centre is safe")
        else:
            streak = 0
        interior += res.status is StepStatus.INTERIOR
        state = res.state
    assert longest <= 2, f"held {longest} ticks in a row"
    assert interior > 0  # the case does reach the limit
    # It keeps moving: the tip ends near the target (the old controller stalled ~40 mm off).
    assert np.linalg.norm(state.tip - target) < 0.005


def test_interior_step_raises_the_failing_margin_and_keeps_every_limit(zero_margin):
    """At a state where the plain step fails after every halving, the step is an interior
    one: the RCM margin rises and every other fixture keeps its margin."""
    setup, ctl = zero_margin
    st0, target = _sideways_target(setup, (0.0, 1.0, 0.0))
    state = st0
    for _ in range(300):
        res = ctl.step(state, target)
        if res.status is StepStatus.INTERIOR:
            break
        state = res.state
    else:
        pytest.fail("the drive never reached a state whose steps all fail the exact check")
    rcm = next(f for f in ctl.fixtures if f.name == "rcm")
    assert res.backtracks == ctl.max_backtracks
    assert "rcm" in res.message
    assert rcm.margin(res.state) > rcm.margin(state)
    for f in ctl.fixtures:
        assert f.margin(res.state) >= min(-EXACT_TOLERANCE, f.margin(state)), f.name
    speeds = next(f for f in ctl.fixtures if f.name == "joint_velocity").speeds
    assert np.all(np.abs(res.dq) <= speeds * ctl.dt + 1e-15)


# ------------------------------------------------------------------ issue 19, finding 5
# Five more ways the controller used to hold for good while a safe step existed. Each runs
# on the compiled step and on the Python path (the compiled step hands interior steps,
# recoveries and solver failures to the Python path). A hold streak of more than
# MAX_STREAK ticks fails; every step keeps every fixture (no limit traded for liveness).
MAX_STREAK = 3


def _controller(*, hole_margin=1e-4, insertion_margin=1e-4, rate=125.0, max_backtracks=8,
                weights=None, cable=(0.0, 7e-3), speed_scale=1.0):
    """The default set-up's fixtures with the given margins and settings, no centring task."""
    setup = load_scenario().with_overrides(control={"rate_hz": rate}).build()
    robot, hole = setup.robot, setup.hole
    fixtures = [
        VirtualRCM(hole.origin, 5e-3, sides=16, safety_margin=hole_margin),
        InsertionLimits(hole.origin, 0.025, 0.055, safety_margin=insertion_margin),
        CableLimits(robot, *cable),
        JointPositionLimits(robot),
        JointVelocityLimits(robot, cable_speed=5e-3, scale=speed_scale),
        ShaftConeFixture(hole.axis, math.radians(30.0)),
    ]
    ctl = Controller(robot, fixtures, dt=1.0 / rate,
                     weights=setup.controller.weights if weights is None else weights,
                     max_backtracks=max_backtracks)
    return setup, ctl


def _drive(ctl, state, target, ticks):
    """Step towards ``target``; every step keeps every fixture. Returns the longest hold
    streak, the statuses seen and the final state."""
    streak = longest = 0
    statuses: dict[str, int] = {}
    for _ in range(ticks):
        res = ctl.step(state, target)
        for f, m0 in zip(ctl.fixtures, res.problem.margins):
            assert f.margin(res.state) >= min(-EXACT_TOLERANCE, m0), (f.name, res.status, res.message)
        if res.held:
            assert not res.dq.any()
            streak += 1
            longest = max(longest, streak)
        else:
            streak = 0
        statuses[res.status.value] = statuses.get(res.status.value, 0) + 1
        state = res.state
    return longest, statuses, state


def test_no_hold_at_the_corner_of_two_zero_margin_limits():
    """Hole margin 0 and insertion margin 0: the shaft on the RCM circle and the snake base
    at the deepest insertion. The old interior step kept the insertion row (zero slack)
    but crossed its curvature, failed the exact check and held 343 of 400 ticks."""
    setup, ctl = _controller(hole_margin=0.0, insertion_margin=0.0)
    st0 = setup.robot.state(setup.q0)
    side = np.cross(st0.axis, (0.0, -1.0, 0.0))
    target = st0.tip + 0.05 * side / np.linalg.norm(side) + 0.02 * st0.axis
    longest, statuses, _ = _drive(ctl, st0, target, 400)
    assert longest <= MAX_STREAK, (longest, statuses)
    assert statuses.get("interior", 0) > 0  # the case does reach the corner


def _at_the_deepest_insertion(setup, ctl):
    """The default start moved along the shaft onto the exact max-depth limit, the shaft
    kept through the RCM point (Gauss-Newton on depth and closest point)."""
    rcm, ins = ctl.fixtures[0], ctl.fixtures[1]
    state = setup.robot.state(setup.q0)
    for _ in range(6):
        closest, _, jc = state.closest_point(rcm.point)
        A = np.vstack([state.depth_jacobian(ins.point), jc])
        b = np.concatenate([[ins.max_depth - insertion_depth(state, ins.point)], rcm.point - closest])
        state = setup.robot.state(state.q + np.linalg.lstsq(A, b, rcond=None)[0])
    assert abs(ins.margin(state)) < 1e-12 and rcm.margin(state) > 4.9e-3
    return state


def test_no_hold_at_an_exact_limit_inside_a_wide_safety_band():
    """Insertion band 1.6 mm at 50 Hz, slow joints (1.8 deg/s): the state at the exact
    limit lies 1.6 mm inside the band's row. The pull-back asks 0.8 mm in one tick (more
    than the speed allows), the no-worse fallback slides along the limit and fails the
    exact check by curvature, and the old interior step asked the same 0.8 mm again: held
    300 of 300 ticks. A 1 um step inward is safe."""
    setup, ctl = _controller(insertion_margin=1.6e-3, rate=50.0, speed_scale=0.01)
    state = _at_the_deepest_insertion(setup, ctl)
    target = state.tip + 0.01 * np.cross(state.axis, (0.0, 1.0, 0.0))
    longest, statuses, end = _drive(ctl, state, target, 300)
    assert longest <= MAX_STREAK, (longest, statuses)
    assert np.linalg.norm(end.tip - target) < 1e-3  # and it gets there (was 10 mm off)


def test_no_hold_with_max_backtracks_zero():
    """``max_backtracks = 0``: a step whose linearisation error exceeds its rows' slack
    used to hold (the interior QP's least motion was dq = 0: the rows had slack), 193 of
    200 ticks on the way to this target. It is re-solved with the rows tightened."""
    setup, ctl = _controller(max_backtracks=0)
    st0 = setup.robot.state(setup.q0)
    direction = np.random.default_rng(0).normal(size=3)
    target = st0.tip + 0.02 * direction / np.linalg.norm(direction)
    longest, statuses, _ = _drive(ctl, st0, target, 200)
    assert longest <= MAX_STREAK, (longest, statuses)


@pytest.mark.parametrize("cable_weight", [2.0, 20.0, 200.0])
def test_recovery_finishes_a_tiny_excess_under_a_heavy_cable_weight(cable_weight):
    """A cable reading 4.9e-12 m below a CableLimits minimum, cable weight 100-10000x the
    default: the recovery step cut only a fraction of the excess (the weight dominated
    its objective), below the old absolute 1e-12 progress test, and held for good
    (weights 20 and 200: 50 of 50 ticks)."""
    weights = np.array([2e-3] * 6 + [cable_weight])
    setup, ctl = _controller(weights=weights, cable=(1e-3, 6e-3))
    st0 = setup.robot.state(setup.q0)
    cable = next(f for f in ctl.fixtures if f.name == "cable")
    for excess in (4.9e-12, 5e-9, 1e-6):
        q = st0.q.copy()
        q[6] = 1e-3 - excess
        state = setup.robot.state(q, measured=True)
        longest, statuses, end = _drive(ctl, state, st0.tip + np.array([0.005, 0.0, 0.0]), 40)
        assert longest <= MAX_STREAK, (excess, longest, statuses)
        assert cable.margin(end) >= -EXACT_TOLERANCE, excess  # the recovery finished


def test_a_failing_daqp_falls_back_to_quadprog(monkeypatch):
    """DAQP reporting cycling (exit flag -2) on every problem, as it did on an
    ill-conditioned one (arm weights 500x below the default): the controller's own DAQP
    backend hands the same problem to quadprog, whose answer is checked like any other
    (the exact check included), instead of reporting ``solver_failed`` on every tick."""
    import daqp

    from rcmsnake.control import solvers

    calls = []

    def cycling(*args, **kwargs):
        calls.append(1)
        return np.zeros(7), 0.0, -2, {}

    # Both paths call daqp.solve (not the DAQP C code compiled into the kernel, which a
    # Python patch cannot reach); the compiled step fails and hands the step to the Python path.
    monkeypatch.setattr(solvers, "daqp_c", lambda: (None, "python (test: DAQP cycles)"))
    monkeypatch.setattr(daqp, "solve", cycling)
    weights = np.array([4e-6] * 6 + [2e-2])
    setup, ctl = _controller(weights=weights)
    st0 = setup.robot.state(setup.q0)
    res = ctl.step(st0, st0.tip + np.array([0.002, 0.0, 0.0]))
    assert calls, "the injected DAQP failure was not reached"
    assert res.status is StepStatus.OK, res.message
    assert res.dq.any()
    longest, statuses, end = _drive(ctl, st0, st0.tip + np.array([0.01, 0.0, 0.0]), 30)
    assert longest == 0 and "solver_failed" not in statuses
    assert np.linalg.norm(end.tip - (st0.tip + np.array([0.01, 0.0, 0.0]))) < 1e-6
    # a replaced backend (fault injection, a custom solver) gets no fallback: its failure holds
    ctl.backend = lambda *a: QPSolution(None, False, "injected", 0.0)
    assert ctl.step(st0, st0.tip + np.array([0.002, 0.0, 0.0])).status is StepStatus.SOLVER_FAILED


def _ill_conditioned_qp():
    """A QP shaped like a step's (3-row task, arm weights 500x below the default, a
    polygon of rows with zero and tiny slacks, a speed box), cond(P) ~ 6e10, on which
    DAQP reports "infeasible" although it is feasible (quadprog solves it, dq = 0 is
    feasible): draw 6909 of the seeded search that found it."""
    rng = np.random.default_rng(0)
    w2 = np.array([4e-6] * 6 + [2e-2]) ** 2
    for _ in range(6910):
        R = rng.normal(size=(3, 7)) * rng.choice([0.3, 1.0])
        c = -R.T @ rng.normal(size=3) * 1e-3
        m = rng.integers(2, 19)
        base = rng.normal(size=(2, 7))
        G = np.vstack([math.cos(t) * base[0] + math.sin(t) * base[1]
                       for t in np.linspace(0, 2 * math.pi, m, endpoint=False)]) * 0.3
        h = np.abs(rng.normal(size=m)) * rng.choice([0.0, 1e-6, 1e-3], size=m)
    return R.T @ R + np.diag(w2), c, G, h


def test_the_fallback_solves_an_ill_conditioned_problem_daqp_gives_up_on():
    import dataclasses

    P, c, G, h = _ill_conditioned_qp()
    box = np.full(7, 0.02)
    setup, ctl = _controller(weights=np.array([4e-6] * 6 + [2e-2]))
    st0 = setup.robot.state(setup.q0)
    problem = dataclasses.replace(ctl.build(st0, st0.tip), P=P, c=c, G=G, h=h, h_hold=h,
                                  lb=-box, ub=box)
    sol = ctl._solve(problem, h)
    assert sol.found, sol.status  # DAQP alone: "infeasible" (on this problem, this machine)
    x = np.asarray(sol.x)
    assert np.all(G @ x <= h + 1e-12) and np.all(np.abs(x) <= box + 1e-12)
    # it is the optimum: no feasible point has a lower objective than quadprog's
    from rcmsnake.control.solvers import get_solver

    ref = get_solver("quadprog")(P, c, G, h, -box, box)
    objective = lambda v: 0.5 * v @ P @ v + c @ v  # noqa: E731
    assert objective(x) <= objective(ref.x) + 1e-12
