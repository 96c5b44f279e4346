"""Property-based tests: every controller step keeps every hard guarantee, under any set-up.

Hypothesis draws whole scenarios -- the screw hole moved by up to +-50 mm and tilted by up
to 20 deg, epsilon 1-5 mm, 4-64 polygon sides, weights over four decades, with and without
the centring task -- and drives the controller towards reachable and unreachable targets
(1-100 mm away in random directions) and along short random paths. After **every** step:

- the exact RCM distance is <= epsilon;
- the cable lies inside the SDM's calibrated range and the CableLimits;
- the arm joints lie inside their limits; the insertion depth, the shaft angle and any
  wall (plane fixture) too;
- ``|dq_i| <= speed_i * dt`` (+1e-12); nothing commanded is NaN or infinite;
- a held step (``infeasible`` / ``solver_failed``) commands exactly ``dq = 0``.

Runs are deterministic (``derandomize=True``, no example database) and bounded. Each test
prints a one-line summary (``pytest -s``): scenarios and steps tried, the worst value seen.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, assume, given, settings
from hypothesis import strategies as st
from hypothesis.internal.conjecture import providers as _hypothesis_providers

from rcmsnake.control.controller import StepStatus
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
from rcmsnake.control.solvers import QPSolution
from rcmsnake.errors import CableRangeError, InputError, RcmSnakeError, ScenarioError
from rcmsnake.planning.paths import Reference
from rcmsnake.scenario.schema import load_scenario

# Every test here runs on the compiled step and again on the Python path only.
pytestmark = pytest.mark.usefixtures("step_path")

ROUNDING = 1e-12  # [m, rad]: the controller's own exact-check allowance

# Shrinking a failure re-runs whole scenarios thousands of times (minutes), so CI reports
# the failing example as generated; RCMSNAKE_SHRINK=1 shrinks it locally.
_PHASES = [Phase.explicit, Phase.reuse, Phase.generate]
if os.environ.get("RCMSNAKE_SHRINK") == "1":
    _PHASES.append(Phase.shrink)

PROPERTY_SETTINGS = {
    "derandomize": True,
    "database": None,
    "deadline": None,
    "phases": _PHASES,
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.filter_too_much],
}

BASE = load_scenario()


@contextlib.contextmanager
def _draws_independent_of_loaded_modules():
    """Draw only from Hypothesis's own constants, not the literals of the loaded modules.

    Hypothesis (>= 6.131) mixes into its draws the constants of every *local* module in
    ``sys.modules`` at draw time -- here the rcmsnake modules that earlier test files happened
    to import -- so with ``derandomize=True`` the examples still changed with the test
    order (the recovery run: 525 recovery steps alone, 398 in the full suite, 270 with every
    rcmsnake module loaded). Hypothesis has no public setting for this; its private hook is
    replaced for the run and the cache of permitted constants is cleared on both sides.
    """
    hook = getattr(_hypothesis_providers, "_get_local_constants", None)
    if hook is None:  # a Hypothesis without local constants: the draws are already fixed
        yield
        return
    cache = _hypothesis_providers.CONSTANTS_CACHE.cache
    cache.clear()
    _hypothesis_providers._get_local_constants = _hypothesis_providers.Constants
    try:
        yield
    finally:
        _hypothesis_providers._get_local_constants = hook
        cache.clear()
_DEFAULT_RCM_MM = np.array(BASE.data["hole"]["rcm_mm"])
_DEFAULT_AXIS = np.array(BASE.data["hole"]["axis"]) / np.linalg.norm(BASE.data["hole"]["axis"])


# --------------------------------------------------------------------------- bookkeeping
@dataclass
class Tally:
    """What a property test tried and the worst values it saw (printed at the end)."""

    name: str
    scenarios: int = 0
    skipped: int = 0
    steps: int = 0
    worst: dict[str, float] = field(default_factory=dict)
    statuses: dict[str, int] = field(default_factory=dict)
    stepped: int = 0  # well-formed inputs that gave a step
    refused: int = 0  # well-formed inputs refused by CableRangeError

    def see(self, key: str, value: float) -> None:
        self.worst[key] = max(self.worst.get(key, -math.inf), float(value))

    def line(self) -> str:
        worst = ", ".join(f"{k} {v:.6g}" for k, v in sorted(self.worst.items()))
        status = ", ".join(f"{k} {v}" for k, v in sorted(self.statuses.items()))
        return (f"[{self.name}] scenarios {self.scenarios} (skipped {self.skipped}), steps "
                f"{self.steps}; worst: {worst}; statuses: {status}")


@dataclass(frozen=True)
class Limits:
    """The hard limits of one set-up, read from its controller's fixtures."""

    rcm: VirtualRCM
    insertion: InsertionLimits
    cable: CableLimits
    joints: JointPositionLimits
    speed_step: np.ndarray  # per-tick |dq| limits
    cone: ShaftConeFixture
    cable_range: tuple[float, float]

    @classmethod
    def of(cls, controller) -> Limits:
        by_type = {type(f): f for f in controller.fixtures}
        return cls(by_type[VirtualRCM], by_type[InsertionLimits], by_type[CableLimits],
                   by_type[JointPositionLimits],
                   np.asarray(by_type[JointVelocityLimits].speeds) * controller.dt,
                   by_type[ShaftConeFixture], controller.robot.sdm.cable_range)


def assert_state_safe(state, lim: Limits, tally: Tally | None = None) -> None:
    """The exact hard guarantees at one state."""
    q = state.q
    assert np.all(np.isfinite(q)), f"non-finite configuration {q}"
    dist = rcm_distance(state, lim.rcm.point)
    assert dist <= lim.rcm.radius + ROUNDING, (
        f"RCM distance {dist * 1e3:.9f} mm > epsilon {lim.rcm.radius * 1e3:.9f} mm")
    lo, hi = lim.cable_range
    cable = float(q[6])
    assert lo - ROUNDING <= cable <= hi + ROUNDING, f"cable {cable} outside calibrated [{lo}, {hi}]"
    assert lim.cable.lo - ROUNDING <= cable <= lim.cable.hi + ROUNDING, (
        f"cable {cable} outside CableLimits [{lim.cable.lo}, {lim.cable.hi}]")
    assert np.all(q[:6] >= lim.joints.q_min - ROUNDING), q
    assert np.all(q[:6] <= lim.joints.q_max + ROUNDING), q
    depth = insertion_depth(state, lim.insertion.point)
    assert lim.insertion.min_depth - ROUNDING <= depth <= lim.insertion.max_depth + ROUNDING, (
        f"insertion depth {depth * 1e3:.9f} mm outside "
        f"[{lim.insertion.min_depth * 1e3}, {lim.insertion.max_depth * 1e3}] mm")
    angle = lim.cone.angle(state)
    assert angle <= lim.cone.max_angle + ROUNDING, f"shaft angle {math.degrees(angle)} deg"
    if tally is not None:
        tally.see("rcm_dist/eps", dist / lim.rcm.radius)
        tally.see("cable_past_range_m", max(lo - cable, cable - hi))
        tally.see("depth_past_limits_m", max(lim.insertion.min_depth - depth,
                                             depth - lim.insertion.max_depth))
        tally.see("shaft_angle/cone", angle / lim.cone.max_angle)


def assert_step_safe(result, q_before: np.ndarray, lim: Limits, tally: Tally | None = None,
                     fixtures=()) -> None:
    """Every hard guarantee of one step result (see the module docstring)."""
    dq = result.dq
    assert dq.shape == (7,) and np.all(np.isfinite(dq)), f"non-finite command {dq}"
    assert np.all(np.abs(dq) <= lim.speed_step + 1e-12), (
        f"|dq| {np.abs(dq).tolist()} exceeds the per-tick limits {lim.speed_step.tolist()}")
    assert isinstance(result.status, StepStatus)
    if result.held:
        assert np.array_equal(dq, np.zeros(7)), f"{result.status.value} step commands {dq}"
        assert np.array_equal(result.q, q_before)
    assert np.array_equal(result.q, q_before + dq)
    assert np.array_equal(result.state.q, result.q)
    assert_state_safe(result.state, lim, tally)
    for f in fixtures:  # every fixture, the planes included
        margin = f.margin(result.state)
        assert margin >= -ROUNDING, f"{f.name}: margin {margin!r}"
        if tally is not None and f.name.startswith("plane"):
            tally.see("wall_past_m", -margin)
    if tally is not None:
        tally.steps += 1
        tally.statuses[result.status.value] = tally.statuses.get(result.status.value, 0) + 1
        tally.see("|dq|/limit", float(np.max(np.abs(dq) / lim.speed_step)))


# --------------------------------------------------------------------------- strategies
def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _tilted_axis(tilt_deg: float, azimuth: float) -> list[float]:
    """The default hole axis tilted by ``tilt_deg`` towards ``azimuth`` about it."""
    e1 = _unit(np.cross(_DEFAULT_AXIS, [0.0, 1.0, 0.0]))
    e2 = np.cross(_DEFAULT_AXIS, e1)
    perp = math.cos(azimuth) * e1 + math.sin(azimuth) * e2
    t = math.radians(tilt_deg)
    return (math.cos(t) * _DEFAULT_AXIS + math.sin(t) * perp).tolist()


def _log_uniform(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(math.log10(lo), math.log10(hi)).map(lambda e: float(10.0**e))


def _wall(axis: list[float], rcm_mm: np.ndarray, azimuth: float, offset_mm: float,
          body: str) -> dict:
    """A side wall parallel to the hole axis, ``offset_mm`` from it towards ``azimuth``;
    the allowed side contains the axis."""
    a = _unit(np.array(axis))
    e1 = _unit(np.cross(a, [0.0, 1.0, 0.0]))
    e2 = np.cross(a, e1)
    e = math.cos(azimuth) * e1 + math.sin(azimuth) * e2
    return {"point_mm": (rcm_mm + offset_mm * e).tolist(), "normal": (-e).tolist(), "body": body}


@st.composite
def scenario_overrides(draw) -> dict:
    """Overrides of the default scenario: a random but physically sensible set-up."""
    offset = [draw(st.floats(-50.0, 50.0)) for _ in range(3)]
    rcm_mm = _DEFAULT_RCM_MM + offset
    axis = _tilted_axis(draw(st.floats(0.0, 20.0)), draw(st.floats(0.0, 2 * math.pi)))
    planes = []
    if draw(st.booleans()):
        body = draw(st.sampled_from(["tip", "snake_base"]))
        planes.append(_wall(axis, rcm_mm, draw(st.floats(0.0, 2 * math.pi)),
                            draw(st.floats(3.0, 15.0)), body))
    return {
        "hole": {
            "rcm_mm": rcm_mm.tolist(),
            "axis": axis,
            "radius_mm": draw(st.floats(1.0, 5.0)),
            "polygon_sides": draw(st.integers(4, 64)),
        },
        "insertion": {"initial_depth_mm": draw(st.floats(26.0, 54.0))},
        "robot": {"roll_deg": draw(st.floats(-180.0, 180.0))},
        "fixtures": {"planes": planes},
        "limits": {"cable_speed_mm_s": draw(st.sampled_from([1.0, 5.0, 20.0]))},
        "control": {
            "weight_arm_mm_per_rad": draw(_log_uniform(0.02, 200.0)),
            "weight_cable": draw(_log_uniform(2e-4, 2.0)),
            "centering_gain": draw(st.sampled_from([0.0, 0.3, 1.0])),
            "max_tip_step_mm": draw(st.sampled_from([0.5, 2.0, 5.0])),
            "solver": draw(st.sampled_from(["daqp", "daqp", "quadprog"])),
        },
    }


unit_vectors = st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(
    lambda v: 0.1 < math.sqrt(sum(x * x for x in v)) <= 1.0).map(lambda v: _unit(np.array(v)))

# One leg of a run: hold a far or near target, or follow a short random path.
moves = st.one_of(
    st.tuples(st.just("target"), st.floats(1.0, 100.0), unit_vectors, st.integers(10, 40)),
    st.tuples(st.just("path"), st.lists(st.tuples(st.floats(1.0, 30.0), unit_vectors),
                                        min_size=1, max_size=4),
              st.floats(1.0, 60.0), st.integers(10, 30)),
)


def _build(overrides: dict, tally: Tally):
    try:
        setup = BASE.with_overrides(**overrides).build()
    except ScenarioError:
        tally.skipped += 1
        assume(False)
    tally.scenarios += 1
    return setup


def _targets(move, tip: np.ndarray, dt: float):
    """The per-tick targets of one move, starting from the current tip."""
    if move[0] == "target":
        _, dist_mm, direction, steps = move
        target = tip + direction * dist_mm * 1e-3
        return [target] * steps
    _, legs, speed_mm_s, steps = move
    points = [tip]
    for dist_mm, direction in legs:
        points.append(points[-1] + direction * dist_mm * 1e-3)
    ref = Reference(np.array(points), speed_mm_s * 1e-3)
    return [ref.at((k + 1) * dt) for k in range(steps)]


# --------------------------------------------------------------------------- properties
@functools.cache
def run_hard_guarantees() -> Tally:
    """Random set-ups x reachable/unreachable targets and short paths: all guarantees hold."""
    tally = Tally("hard guarantees")

    @settings(max_examples=50, **PROPERTY_SETTINGS)
    @given(overrides=scenario_overrides(), plan=st.lists(moves, min_size=1, max_size=4))
    def check(overrides, plan):
        setup = _build(overrides, tally)
        controller = setup.controller
        lim = Limits.of(controller)
        state = controller.robot.state(setup.q0)
        assert_state_safe(state, lim)
        assert all(f.margin(state) >= 0.0 for f in controller.fixtures)
        budget = 60  # steps per scenario: the plan is repeated until they are used
        while budget:
            for move in plan:
                for target in _targets(move, state.tip, controller.dt):
                    if budget == 0:
                        return
                    budget -= 1
                    result = controller.step(state, target)
                    assert_step_safe(result, state.q, lim, tally, controller.fixtures)
                    state = result.state

    with _draws_independent_of_loaded_modules():
        check()
    return tally


def test_every_step_keeps_every_hard_guarantee():
    tally = run_hard_guarantees()  # shared with the README's guarantees table
    print("\n" + tally.line())
    assert tally.scenarios >= 40 and tally.steps >= 2400, tally.line()


@functools.cache
def run_faulty_solver() -> Tally:
    """The backend fails on random ticks and the measured tip is off by up to 5 mm: the
    failing ticks hold exactly (``solver_failed``, dq = 0) and nothing unsafe is commanded."""
    tally = Tally("faulty solver / measured tip")

    @settings(max_examples=25, **PROPERTY_SETTINGS)
    @given(overrides=scenario_overrides(), move=moves,
           fail=st.lists(st.booleans(), min_size=40, max_size=40),
           tip_offsets=st.lists(st.tuples(st.floats(0.0, 5.0), unit_vectors), min_size=40,
                                max_size=40))
    def check(overrides, move, fail, tip_offsets):
        setup = _build(overrides, tally)
        controller = setup.controller
        inner = controller.backend
        tick = {"k": 0}

        def flaky(P, c, G, h, lb, ub):
            if fail[tick["k"]]:
                return QPSolution(None, False, "injected", 0.0)
            return inner(P, c, G, h, lb, ub)

        controller.backend = flaky
        lim = Limits.of(controller)
        state = controller.robot.state(setup.q0)
        targets = _targets(move, state.tip, controller.dt)
        for k in range(40):
            tick["k"] = k
            mm, direction = tip_offsets[k]
            measured = state.tip + direction * mm * 1e-3
            result = controller.step(state, targets[k % len(targets)], tip=measured)
            assert_step_safe(result, state.q, lim, tally, controller.fixtures)
            if fail[k] and result.violated == ():
                assert result.status is StepStatus.SOLVER_FAILED, result.message
            state = result.state

    with _draws_independent_of_loaded_modules():
        check()
    return tally


def test_guarantees_hold_with_a_failing_solver_and_a_wrong_tip_measurement():
    tally = run_faulty_solver()  # shared with the README's guarantees table
    print("\n" + tally.line())
    assert tally.statuses.get("solver_failed", 0) > 0


@functools.cache
def run_recovery() -> Tally:
    """From a state pushed outside some fixtures (a disturbance), every step keeps each
    satisfied fixture satisfied, never worsens a violated one, reduces the total violation
    when it reports ``recovery``, and holds with dq = 0 when it reports ``infeasible``.

    The disturbances last: the drives may be slowed (``limits.speed_scale`` 0.05-1), a joint
    is kicked by 0.2-1.7 deg (the shaft leaves the RCM, the insertion or the cone), and/or the
    cable is left 0.05-1 mm beyond a tightened ``fixtures.cable_max_mm``; so many steps are
    recovery steps (measured with ``pytest -s``: 460 of 1000, in any test order, once the draws
    stopped depending on the loaded modules -- 525 alone and 398 in the full suite before;
    724 before the recovery objective capped W at the default's scale, when heavy drawn
    weights slowed recoveries down; the run
    asserts at least 400, and 50 back to tracking).
    """
    tally = Tally("recovery")

    @settings(max_examples=25, **PROPERTY_SETTINGS)
    @given(overrides=scenario_overrides(), push=st.floats(0.0, 3.0),
           direction=unit_vectors, joint=st.integers(0, 5), kick=st.floats(0.003, 0.03),
           sign=st.sampled_from([-1.0, 1.0]), move=moves,
           scale=st.sampled_from([0.05, 0.2, 0.5, 1.0]),
           cable=st.one_of(st.none(), st.tuples(st.floats(1.0, 5.0), st.floats(0.05, 1.0))),
           kick_joint=st.booleans())
    def check(overrides, push, direction, joint, kick, sign, move, scale, cable, kick_joint):
        assume(kick_joint or cable is not None)
        overrides = {**overrides, "limits": {**overrides["limits"], "speed_scale": scale}}
        if cable is not None:
            overrides["fixtures"] = {**overrides["fixtures"], "cable_max_mm": cable[0]}
        setup = _build(overrides, tally)
        controller = setup.controller
        robot = controller.robot
        lim = Limits.of(controller)
        q = setup.q0.copy()
        if kick_joint:
            q[joint] += sign * kick  # a disturbance of one joint
        if cable is not None:
            q[6] = (cable[0] + cable[1]) * 1e-3  # beyond the tightened limit
        state = robot.state(q)
        margins = [f.margin(state) for f in controller.fixtures]
        assume(min(margins) < -1e-6)  # the disturbance really left a fixture
        targets = _targets(move, state.tip + direction * push * 1e-3, controller.dt)
        for k in range(40):
            target = targets[k % len(targets)]
            margins = [f.margin(state) for f in controller.fixtures]
            result = controller.step(state, target)
            dq = result.dq
            assert np.all(np.isfinite(dq)) and np.all(np.abs(dq) <= lim.speed_step + 1e-12)
            if result.held:
                assert np.array_equal(dq, np.zeros(7))
            after = [f.margin(result.state) for f in controller.fixtures]
            for f, m0, m1 in zip(controller.fixtures, margins, after):
                assert m1 >= min(0.0, m0) - ROUNDING, (
                    f"{f.name}: margin {m0!r} -> {m1!r} ({result.status.value})")
                tally.see(f"{f.name}_worsened_by", max(0.0, min(0.0, m0) - m1))
            if result.status is StepStatus.RECOVERY:
                before = sum(min(0.0, m) for m in margins)
                assert sum(min(0.0, m) for m in after) > before, "a recovery step did not help"
                assert result.violated, "recovery without a violated fixture"
            else:
                assert result.held or not result.violated, result.status
            tally.steps += 1
            tally.statuses[result.status.value] = tally.statuses.get(result.status.value, 0) + 1
            state = result.state

    with _draws_independent_of_loaded_modules():
        check()
    return tally


def test_recovery_never_worsens_a_violated_fixture_nor_leaves_a_satisfied_one():
    tally = run_recovery()  # shared with the README's guarantees table
    print("\n" + tally.line())
    assert tally.steps >= 800, tally.line()
    assert tally.statuses.get("recovery", 0) >= 400, tally.line()
    # ... and recoveries end: the runs get back to tracking
    assert tally.statuses.get("ok", 0) + tally.statuses.get("scaled", 0) >= 50, tally.line()


_garbage = st.one_of(
    st.just(None), st.text(max_size=5), st.booleans(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=8),
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).map(
        lambda v: v[:2] + [float("nan")]),
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).map(
        lambda v: v[:1] + [float("inf")] + v[2:]),
    st.lists(st.lists(st.floats(-1, 1), min_size=3, max_size=3), min_size=2, max_size=2),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
)


def test_bad_inputs_raise_the_packages_own_error_never_a_command():
    """Garbage targets, measured tips and configurations: an RcmSnakeError (never a
    numpy/daqp exception, never a NaN command)."""
    setup = BASE.build()
    controller = setup.controller
    tally = Tally("bad inputs (steps = bad inputs tried)")

    @settings(max_examples=120, **PROPERTY_SETTINGS)
    @given(where=st.sampled_from(["target", "tip", "q"]), value=_garbage)
    def check(where, value):
        good_target = setup.path_world[0]
        args = {"q": setup.q0, "target": good_target, "tip": None}
        args[where] = value
        try:
            as_array = np.asarray(value, dtype=float)
            well_formed = as_array.shape == ((7,) if where == "q" else (3,)) and np.all(
                np.isfinite(as_array))
        except (TypeError, ValueError):
            well_formed = False
        if where == "tip" and value is None:
            well_formed = True
        if well_formed:
            # a valid vector: a step; only a q whose cable lies beyond the calibrated range
            # (more than the 0.1 mm read as encoder noise) is refused, by CableRangeError
            lo, hi = controller.robot.sdm.cable_range
            cable = float(np.asarray(args["q"], dtype=float)[6])
            if where == "q" and not lo - 1e-4 <= cable <= hi + 1e-4:
                tally.refused += 1
                with pytest.raises(CableRangeError):
                    controller.step(args["q"], args["target"], tip=args["tip"])
                return
            tally.stepped += 1
            result = controller.step(args["q"], args["target"], tip=args["tip"])
            assert np.all(np.isfinite(result.dq)) and np.all(np.isfinite(result.q))
            return
        tally.steps += 1
        with pytest.raises(RcmSnakeError) as info:
            controller.step(args["q"], args["target"], tip=args["tip"])
        assert isinstance(info.value, InputError), repr(info.value)

    with _draws_independent_of_loaded_modules():
        check()
    print("\n" + tally.line() + f"; well-formed: {tally.stepped} stepped, {tally.refused} refused")
    assert tally.steps >= 60


def test_well_formed_inputs_give_a_step_or_refuse_an_out_of_range_cable():
    """Finite vectors of the right shape anywhere (joints +-3 rad, the cable 2 mm below to
    3 mm above its calibrated range, targets and measured tips up to 0.5 m away): the step
    runs and commands something finite, except that a cable beyond the range (by more than
    the 0.1 mm read as encoder noise) is refused with CableRangeError. No other error."""
    setup = BASE.build()
    controller = setup.controller
    lo, hi = controller.robot.sdm.cable_range
    tally = Tally("well-formed inputs")

    @settings(max_examples=150, **PROPERTY_SETTINGS)
    @given(joints=st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6),
           cable=st.floats(lo - 0.002, hi + 0.003),
           target=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
           tip=st.one_of(st.none(), st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3)))
    def check(joints, cable, target, tip):
        q = np.array([*joints, cable])
        tip0 = controller.robot.tip_position(setup.q0)
        target_v = tip0 + np.array(target)
        tip_v = None if tip is None else tip0 + np.array(tip)
        tally.steps += 1
        if not lo - 1e-4 <= cable <= hi + 1e-4:
            tally.refused += 1
            with pytest.raises(CableRangeError):
                controller.step(q, target_v, tip=tip_v)
            return
        tally.stepped += 1
        result = controller.step(q, target_v, tip=tip_v)
        assert np.all(np.isfinite(result.dq)) and np.all(np.isfinite(result.q))
        if result.held:
            assert np.array_equal(result.dq, np.zeros(7))
        tally.statuses[result.status.value] = tally.statuses.get(result.status.value, 0) + 1

    with _draws_independent_of_loaded_modules():
        check()
    print("\n" + tally.line() + f"; {tally.stepped} stepped, {tally.refused} refused")
    assert tally.stepped >= 50 and tally.refused >= 20, (tally.stepped, tally.refused)


@functools.cache
def run_liveness() -> Tally:
    """Liveness (best effort, but a permanent hold is a defect): push the tip towards an
    unreachable target until the fixtures stop it, then ask for the path start, which the
    set-up reached at the outset. The controller must get there, not hold for ever at the
    fixture boundary it was stopped on.
    """
    tally = Tally("liveness")

    @settings(max_examples=20, **PROPERTY_SETTINGS)
    @given(overrides=scenario_overrides(), dist=st.floats(40.0, 100.0), direction=unit_vectors)
    def check(overrides, dist, direction):
        setup = _build(overrides, tally)
        controller = setup.controller
        state = controller.robot.state(setup.q0)
        far = state.tip + direction * dist * 1e-3
        for _ in range(60):
            state = controller.step(state, far).state
        home = controller.robot.state(setup.q0).tip  # where the set-up started: reachable
        held = 0
        for _ in range(400):
            result = controller.step(state, home)
            held += result.held
            state = result.state
        error = float(np.linalg.norm(state.tip - home))
        tally.steps += 460
        tally.see("final_error_mm", error * 1e3)
        assert error < 1e-4, (
            f"stuck {error * 1e3:.3f} mm from a reachable target after 400 ticks, {held} of them "
            f"held; last: {result.status.value}: {result.message}; margins "
            + ", ".join(f"{f.name} {f.margin(state):.3g}" for f in controller.fixtures))

    with _draws_independent_of_loaded_modules():
        check()
    return tally


def test_after_an_unreachable_target_a_reachable_one_is_reached_again():
    tally = run_liveness()  # shared with the README's guarantees table
    print("\n" + tally.line())



# ------------------------------------------- closed loop: MuJoCo, lag, noise, mid-run changes
# Issue 19: random fixture subsets, parameters changed mid-run, the MuJoCo plant with lag
# and joint noise up to the premise (plants.joint_noise_premise; README "Safety and
# guarantees"). After every tick:
# the commanded configuration keeps every limit of the controller in force (cable inside
# the SDM's calibrated range whatever the fixtures), a held step commands dq = 0, and the
# plant's *true* shaft stays within epsilon. RCMSNAKE_HEAVY=N runs 8N times the examples.
HEAVY = int(os.environ.get("RCMSNAKE_HEAVY", "0") or 0)
_OPTIONAL = ("insertion", "cable", "joint_position", "cone")  # rcm and speeds always kept


def _controller_with(controller, **changes):
    """``controller`` with some parameters changed from the next step on: through
    ``Controller.update`` where the controller has it, else as a fresh controller built
    from the same settings."""
    if hasattr(controller, "update"):
        controller.update(**changes)
        return controller
    from rcmsnake.control.controller import Controller

    settings = dict(fixtures=controller.fixtures, dt=controller.dt, weights=controller.weights,
                    max_tip_step=controller.task.max_step, solver=controller.solver_name,
                    max_backtracks=controller.max_backtracks, tasks=controller.tasks,
                    pull_back=controller.pull_back)
    settings.update(changes)
    return Controller(controller.robot, **settings)


def _speed_limits(controller) -> np.ndarray:
    speeds = [f for f in controller.fixtures if isinstance(f, JointVelocityLimits)]
    return np.asarray(speeds[0].speeds) * controller.dt


@functools.cache
def run_closed_loop_mujoco() -> Tally:
    pytest.importorskip("mujoco")
    from rcmsnake.simulation.loop import build_run
    from rcmsnake.simulation.plants import JointCommand, joint_noise_premise

    tally = Tally("closed loop, MuJoCo, lag + noise, mid-run changes")

    @settings(max_examples=6 * max(1, 8 * HEAVY), **PROPERTY_SETTINGS)
    @given(keep=st.lists(st.booleans(), min_size=len(_OPTIONAL), max_size=len(_OPTIONAL)),
           lag=st.integers(0, 3), noise_fraction=st.sampled_from([0.0, 0.5, 1.0]),
           seed=st.integers(0, 2**16), plan_from=st.sampled_from(["command", "encoder"]),
           change_at=st.integers(10, 100),
           change=st.sampled_from(["speed_scale", "weights", "max_backtracks", "pull_back",
                                   "insertion_band", "centering_off"]))
    def check(keep, lag, noise_fraction, seed, plan_from, change_at, change):
        # joint noise up to the premise under which the true shaft keeps epsilon
        start = BASE.build()
        noise = noise_fraction * joint_noise_premise(
            start.robot.state(start.q0), start.hole.origin,
            BASE.data["hole"]["safety_margin_mm"] * 1e-3, lag)
        scenario = BASE.with_overrides(
            path={"speed_mm_s": 20.0},
            plant={"arm": "mujoco", "lag_ticks": lag, "joint_noise_rad": noise, "seed": seed,
                   "mujoco": {"plan_from": plan_from}})
        run = build_run(scenario)
        ctl = run.controller
        kept = [f for f in ctl.fixtures
                if f.name not in _OPTIONAL or keep[_OPTIONAL.index(f.name)]]
        ctl = _controller_with(ctl, fixtures=kept)
        plant, rcm, eps = run.plant, run.setup.hole.origin, run.setup.radius
        lo, hi = ctl.robot.sdm.cable_range
        state = ctl.robot.state(plant.predicted_q(), measured=True)
        tally.scenarios += 1
        for k in range(150 * max(1, HEAVY)):
            if k == change_at:
                ctl = _controller_with(ctl, **_mid_run_change(ctl, change))
            step = ctl.step(state, run.reference.at((k + 1) * ctl.dt))
            tally.steps += 1
            tally.statuses[step.status.value] = tally.statuses.get(step.status.value, 0) + 1
            assert np.all(np.isfinite(step.dq))
            if step.held:  # holds exactly where it planned from
                assert not step.dq.any() and np.array_equal(step.q, state.q), step.message
            assert np.all(np.abs(step.dq) <= _speed_limits(ctl) + 1e-12), step.dq
            q = step.q
            assert lo - ROUNDING <= q[6] <= hi + ROUNDING, f"cable {q[6]} outside [{lo}, {hi}]"
            for f in ctl.fixtures:
                if isinstance(f, JointPositionLimits):
                    assert np.all(q[:6] >= f.q_min - ROUNDING) and np.all(q[:6] <= f.q_max + ROUNDING)
            for f, m0 in zip(ctl.fixtures, step.problem.margins if step.problem else ()):
                assert f.margin(step.state) >= min(-ROUNDING, m0), (f.name, step.status)
            plant.apply(JointCommand(step.q, step.dq, ctl.dt))
            true_dist = rcm_distance(plant.true_state(), rcm)
            tally.see("true_rcm_dist/eps", true_dist / eps)
            assert true_dist <= eps, (
                f"true RCM distance {true_dist * 1e3:.4f} mm > epsilon {eps * 1e3} mm "
                f"(lag {lag}, noise {noise}, {plan_from}, tick {k})")
            state = ctl.robot.state(plant.predicted_q(), measured=True)

    with _draws_independent_of_loaded_modules():
        check()
    return tally


def _mid_run_change(ctl, change: str) -> dict:
    """One parameter change of a running controller (as a user tunes it mid-run)."""
    if change == "speed_scale":  # the speed limits halved
        fixtures = [JointVelocityLimits(ctl.robot, cable_speed=float(f.speeds[6]), scale=0.5)
                    if isinstance(f, JointVelocityLimits) else f for f in ctl.fixtures]
        return {"fixtures": fixtures}
    if change == "weights":
        return {"weights": np.asarray(ctl.weights) * 10.0}
    if change == "max_backtracks":
        return {"max_backtracks": 0}
    if change == "pull_back":
        return {"pull_back": 1.0}
    if change == "insertion_band":  # a 1.6 mm insertion safety band
        fixtures = [InsertionLimits(f.point, f.min_depth, f.max_depth, safety_margin=1.6e-3)
                    if isinstance(f, InsertionLimits) else f for f in ctl.fixtures]
        return {"fixtures": fixtures}
    return {"tasks": ()}


def test_closed_loop_mujoco_with_lag_noise_and_mid_run_changes_keeps_the_hard_guarantees():
    tally = run_closed_loop_mujoco()
    print("\n" + tally.line())
    assert tally.steps >= 6 * 150
